"""No run lost to an output problem (issue 14, item 2).

Before the fix, ``niasa montecarlo --trials 10 --out /proc/nope/x.json`` ran the whole simulation and
then died at the write with a traceback.  Now every output location is checked before anything is
simulated — here proven by import tracing: the command exits before JAX is even imported — and a
write that fails at the end puts the result into a fallback file whose path is printed."""

import errno
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

import figcheck
from niasa_jax import io_utils
from niasa_jax.engine import fleet
from niasa_jax.cli import main as cli_main
from niasa_jax.config import load_config
from niasa_jax.engine.batch import summarize
from niasa_jax.engine.fleet import ALL_FIELDS, run_study

ROOT = Path(__file__).resolve().parents[1]


def run_traced(args, cwd):
    """``niasa ARGS`` in a fresh interpreter: (exit code, stderr lines, whether JAX got imported)."""
    code = ("import sys\nfrom niasa_jax.cli import main\n"
            "try:\n    rc = main(sys.argv[1:])\nexcept SystemExit as e:\n    rc = e.code\n"
            "print('JAX' if 'jax' in sys.modules else 'NOJAX')\nsys.exit(rc)\n")
    r = subprocess.run([sys.executable, "-c", code, *args], cwd=cwd, capture_output=True, text=True, timeout=120)
    return r.returncode, r.stderr.strip().splitlines(), r.stdout.strip().splitlines()[-1]


def test_unusable_output_locations_are_refused_before_anything_runs(tmp_path):
    afile = tmp_path / "a-file"
    afile.write_text("x")
    (tmp_path / "a-dir").mkdir()
    cases = [
        ("--out", "/proc/nope/x.json", "cannot create directory '/proc/nope'"),
        ("--out", str(afile / "x.json"), "is not a directory"),
        ("--out", str(tmp_path / "a-dir"), "is a directory"),
        ("--out", "/proc/x.json", "cannot write in '/proc'"),
        ("--plot", "/proc/nope/fig.png", "cannot create directory"),
        ("--plot", str(tmp_path / "fig.xyz"), "suffix '.xyz'"),
        ("--trace-plot", str(afile / "t.png"), "is not a directory"),
        ("--per-trial", "/proc/nope", "cannot create directory '/proc/nope'"),
        ("--per-trial", str(afile), "is not a directory"),
        ("--checkpoint", "/proc", "cannot write in '/proc'"),
        ("--checkpoint", str(afile / "ck"), "is not a directory"),
    ]
    for option, path, why in cases:
        rc, err, jax_imported = run_traced(["montecarlo", "--trials", "10", option, path], tmp_path)
        assert rc == 2 and len(err) == 1, (option, path, err)
        assert err[0].startswith("niasa: error: ") and option in err[0] and path in err[0] and why in err[0], err
        assert jax_imported == "NOJAX", (option, path)  # refused before any simulation could start
    for cmd in (["demo", "--out", "/proc/nope"], ["paper", "--out", "/proc/nope"]):
        rc, err, _ = run_traced(cmd, tmp_path)
        assert rc == 2 and len(err) == 1 and "/proc/nope" in err[0], (cmd, err)


@pytest.fixture
def short(tmp_path):
    f = tmp_path / "short.toml"
    f.write_text("[sim]\nrecord_s = 0.2\n")
    return f


def _reference(cfg_file, n, seed):
    res = run_study(load_config(cfg_file), ["pid", "niasa"], n, seed, keep_trials=ALL_FIELDS)
    return json.loads(json.dumps({c: summarize(res["per_trial"][c], res["tolerances_nm"]) for c in ("pid", "niasa")}))


def test_a_write_that_fails_at_the_end_leaves_the_result_in_a_fallback_file(tmp_path, short, capsys, monkeypatch):
    """The disk fills up between the check and the end: one line per failed output, exit 2, and the
    JSON and the plot are in fallback files (here in the temporary directory) with the full result."""
    target_json, target_png = tmp_path / "out" / "r.json", tmp_path / "out" / "fig.png"
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    real_json, real_fig = io_utils.write_json_atomic, io_utils.savefig_atomic

    def full_disk(path):
        if Path(path) in (target_json, target_png):
            raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(io_utils, "write_json_atomic", lambda p, obj: (full_disk(p), real_json(p, obj)))
    import niasa_jax.plots.settling as plots

    monkeypatch.setattr(plots, "savefig_atomic", lambda fig, p, **kw: (full_disk(p), real_fig(fig, p, **kw)))
    rc = cli_main(["montecarlo", "--trials", "32", "--seed", "2", "--config", str(short), "--quiet",
                   "--out", str(target_json), "--plot", str(target_png)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 2, err
    assert not target_json.exists() and not target_png.exists()
    saved = {}
    for line, option in zip(err, ("--out", "--plot")):
        assert line.startswith(f"niasa: error: could not write {option} ") and "No space left on device" in line
        saved[option] = Path(line.split("the result is in '")[1].split("'")[0])
        assert saved[option].parent == tmp_path / "tmp"
    doc = json.loads(saved["--out"].read_text())
    assert doc["trials"] == 32 and doc["controllers"] == _reference(short, 32, 2)
    assert figcheck.png_check(saved["--plot"]) == (round(130 * 4.2), round(130 * 6.4))  # Fig. 10, whole


def test_a_per_trial_write_that_fails_during_the_run_costs_only_that_output(tmp_path, short, capsys, monkeypatch):
    def fail(*a, **k):
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(fleet, "write_per_trial_chunk", fail)
    out = tmp_path / "r.json"
    rc = cli_main(["montecarlo", "--trials", "32", "--seed", "2", "--config", str(short), "--quiet",
                   "--out", str(out), "--per-trial", str(tmp_path / "pt")])
    err = [line for line in capsys.readouterr().err.strip().splitlines() if line.startswith("niasa: error")]
    assert rc == 2 and len(err) == 1 and "--per-trial" in err[0] and "Input/output error" in err[0]
    doc = json.loads(out.read_text())
    assert doc["controllers"] == _reference(short, 32, 2) and doc["output_errors"]
    assert np.isfinite(doc["reduction_pct"]["100"])
