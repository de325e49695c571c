"""Fleet runs: many processes, bounded memory, checkpoints, per-trial streaming, float32 vs float64.

The reference for every exact comparison is the in-memory engine path
(:func:`niasa_jax.engine.fleet.run_study` keeping every field + :func:`summarize`), which keeps every per-trial field.
"""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from niasa_jax.cli import main as cli_main
from niasa_jax.config import load_config
from niasa_jax.errors import NiasaError
from niasa_jax.engine.fleet import (ALL_FIELDS, Checkpoint, load_per_trial, precision_agreement, run_identity, run_study,
                                    split_indices, summarize_compact)
from niasa_jax.engine.batch import RESULT_FIELDS, INFO_FIELDS, reduction_pct, summarize

ROOT = Path(__file__).resolve().parents[1]
SHORT = "[sim]\nrecord_s = 0.3\n"  # 2400 servo periods: 100 nm … 10 nm bands settle, 3 nm mostly not


def short_cfg(**sim):
    return load_config(overrides={"sim": {"record_s": 0.3, **sim}})


def reference_json(cfg, controllers, n, seed):
    """What the single-process in-memory path reports: controllers and reduction_pct."""
    res = run_study(cfg, controllers, n, seed, keep_trials=ALL_FIELDS)
    s = {c: summarize(res["per_trial"][c], res["tolerances_nm"]) for c in controllers}
    return json.loads(json.dumps({"controllers": s, "reduction_pct": reduction_pct(s["pid"], s["niasa"])})), res


def cli_env(devices=1):
    env = dict(os.environ)
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    env["JAX_PLATFORMS"] = "cpu"
    return env


def niasa_cmd(*args):
    return [sys.executable, "-m", "niasa_jax.cli", "montecarlo", *map(str, args)]


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_split_indices_cover_the_trials_in_order():
    for n, p in [(10, 3), (2, 5), (1000, 7)]:
        parts = [split_indices(n, p, i) for i in range(p)]
        np.testing.assert_array_equal(np.concatenate(parts), np.arange(n))
        assert max(map(len, parts)) - min(map(len, parts)) <= 1
    with pytest.raises(NiasaError):
        split_indices(10, 2, 2)


def test_two_processes_give_the_single_process_numbers(tmp_path):
    """Two jax.distributed processes on 127.0.0.1 (gloo), one host device each; process 0 writes."""
    cfgfile = tmp_path / "short.toml"
    cfgfile.write_text(SHORT)
    port = free_port()
    out = tmp_path / "two.json"
    procs = [subprocess.Popen(niasa_cmd("--trials", 700, "--seed", 4, "--config", cfgfile, "--quiet", "--out",
                                        out if i == 0 else tmp_path / "not-written.json",
                                        "--coordinator", f"127.0.0.1:{port}", "--num-processes", 2, "--process-id", i),
                              env=cli_env(1), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
             for i in range(2)]
    try:
        logs = [p.communicate(timeout=120)[0].decode() for p in procs]
    finally:
        for p in procs:
            p.kill()
    assert all(p.returncode == 0 for p in procs), logs
    assert not (tmp_path / "not-written.json").exists()  # only process 0 writes
    got = json.loads(out.read_text())
    ref, _ = reference_json(short_cfg(), ["pid", "niasa"], 700, 4)
    assert got["controllers"] == ref["controllers"]
    assert got["reduction_pct"] == ref["reduction_pct"]
    assert got["processes"]["count"] == 2 and got["trials"] == 700


def test_compact_statistics_equal_summarize_on_full_arrays(tmp_path):
    cfg = short_cfg(chunk_size=512)
    ref, full = reference_json(cfg, ["pid", "niasa"], 1300, 2)
    got = run_study(cfg, ["pid", "niasa"], 1300, 2, checkpoint=tmp_path / "ck", keep_trials=True)
    for c in ("pid", "niasa"):
        for k in ("settle_time", "settle_index"):
            np.testing.assert_array_equal(got["per_trial"][c][k], full["per_trial"][c][k])
        assert json.loads(json.dumps(summarize_compact(got["per_trial"][c], got["tolerances_nm"]))) == ref["controllers"][c]
    # read back from the checkpoint with one chunk lost: the same arrays, only that chunk computed
    (tmp_path / "ck" / "niasa-000001.npz").unlink()
    again = run_study(cfg, ["pid", "niasa"], 1300, 2, checkpoint=tmp_path / "ck", keep_trials=True)
    assert again["chunks"]["computed"] == 1 and again["chunks"]["reused"] == got["chunks"]["computed"] - 1
    # its rate counts the one computed chunk (1300 - 1024 trials), not the chunks read back, over the run time
    # without compilation
    assert again["trial_steps_per_s"] * again["run_seconds"] == pytest.approx(276 * again["n_steps"], rel=1e-12)
    for c in ("pid", "niasa"):
        for k in ("settle_time", "settle_index"):
            np.testing.assert_array_equal(again["per_trial"][c][k], full["per_trial"][c][k])


def test_streamed_per_trial_files_equal_the_in_memory_results(tmp_path):
    cfg = short_cfg(chunk_size=512)
    res = run_study(cfg, ["niasa"], 1500, 9, keep_trials=ALL_FIELDS)
    run_study(cfg, ["niasa"], 1500, 9, per_trial=tmp_path / "pt", keep_trials=True)
    files = sorted((tmp_path / "pt").glob("niasa-*.npz"))
    assert len(files) == 2 and not list((tmp_path / "pt").glob(".*"))  # 2 chunks of 1024, no temp files left
    got = load_per_trial(tmp_path / "pt", "niasa")
    np.testing.assert_array_equal(got["index"], np.arange(1500))
    for k in RESULT_FIELDS + INFO_FIELDS:
        np.testing.assert_array_equal(got[k], res["per_trial"]["niasa"][k], err_msg=k)


def test_resume_into_a_new_per_trial_directory_recomputes_what_it_lacks(tmp_path):
    """A chunk counts as finished only if its per-trial file is there too: a resumed run that is
    asked to stream per-trial results recomputes (identically) the chunks whose files it lacks."""
    cfg = short_cfg(chunk_size=512)
    ck = tmp_path / "ck"
    first = run_study(cfg, ["niasa"], 1500, 9, checkpoint=ck, keep_trials=True)
    assert first["chunks"] == {"computed": 2, "reused": 0, "size": 1024}
    second = run_study(cfg, ["niasa"], 1500, 9, checkpoint=ck, per_trial=tmp_path / "pt", keep_trials=True)
    assert second["chunks"]["computed"] == 2 and second["chunks"]["reused"] == 0
    got = load_per_trial(tmp_path / "pt", "niasa")
    np.testing.assert_array_equal(got["index"], np.arange(1500))
    np.testing.assert_array_equal(got["settle_index"], first["per_trial"]["niasa"]["settle_index"])
    third = run_study(cfg, ["niasa"], 1500, 9, checkpoint=ck, per_trial=tmp_path / "pt", keep_trials=True)
    assert third["chunks"]["computed"] == 0 and third["chunks"]["reused"] == 2 and third["trial_steps_per_s"] is None
    np.testing.assert_array_equal(third["per_trial"]["niasa"]["settle_time"], first["per_trial"]["niasa"]["settle_time"])


def test_checkpoint_of_another_run_is_refused(tmp_path, capsys):
    ck = tmp_path / "ck"
    cfgfile = tmp_path / "short.toml"
    cfgfile.write_text("[sim]\nrecord_s = 0.2\n")
    assert cli_main(["montecarlo", "--trials", "64", "--config", str(cfgfile), "--quiet", "--checkpoint", str(ck)]) == 0
    assert (ck / "manifest.json").exists()
    capsys.readouterr()
    assert cli_main(["montecarlo", "--trials", "64", "--seed", "1", "--config", str(cfgfile), "--quiet",
                     "--checkpoint", str(ck)]) == 2
    err = capsys.readouterr().err
    assert "different run" in err and "seed" in err and str(ck) in err
    cfg = load_config(cfgfile)
    for ident in (run_identity(cfg, ["pid", "niasa"], 65, 0), run_identity(cfg, ["pid"], 64, 0),
                  run_identity(load_config(cfgfile, {"sim": {"precision": "float32"}}), ["pid", "niasa"], 64, 0),
                  run_identity(load_config(cfgfile, {"controller": {"kp_N_per_m": 7e5}}), ["pid", "niasa"], 64, 0)):
        with pytest.raises(NiasaError, match="different run"):
            Checkpoint(ck, ident, json.loads((ck / "manifest.json").read_text())["layout"])
    # chunk_size changes no number; another slice of the same run's trials is another layout: refused with its own message
    with pytest.raises(NiasaError, match="chunk layout"):
        run_study(load_config(cfgfile, {"sim": {"chunk_size": 4096}}), ["pid", "niasa"], 64, 0, checkpoint=ck,
                  indices=np.arange(32, 64), keep_trials=True)


def test_killed_run_resumes_from_its_checkpoint_with_the_same_numbers(tmp_path):
    """SIGKILL after the first chunk files appear; the rerun computes only the missing chunks."""
    cfgfile = tmp_path / "short.toml"
    cfgfile.write_text(SHORT)
    ck = tmp_path / "ck"
    out = tmp_path / "resumed.json"
    args = ("--trials", 4096, "--seed", 3, "--config", cfgfile, "--chunk-size", 512, "--checkpoint", ck, "--out", out,
            "--quiet")
    p = subprocess.Popen(niasa_cmd(*args), env=cli_env(1), cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        t0 = time.time()
        while not list(ck.glob("*.npz")) and p.poll() is None and time.time() - t0 < 120:
            time.sleep(0.005)
        os.kill(p.pid, signal.SIGKILL)
        p.wait(timeout=30)
    finally:
        p.kill()
    assert p.returncode == -signal.SIGKILL, "the run ended before it could be killed"
    done = {f.name: f.stat().st_mtime_ns for f in ck.glob("*.npz")}
    assert 1 <= len(done) < 16, done  # 2 controllers x 8 chunks of 512
    assert not out.exists()
    r = subprocess.run(niasa_cmd(*args), env=cli_env(1), cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr
    got = json.loads(out.read_text())
    assert got["checkpoint"]["reused"] == len(done) and got["checkpoint"]["computed"] == 16 - len(done)
    assert {f.name: f.stat().st_mtime_ns for f in ck.glob("*.npz") if f.name in done} == done  # not rewritten
    ref, _ = reference_json(short_cfg(), ["pid", "niasa"], 4096, 3)
    assert got["controllers"] == ref["controllers"] and got["reduction_pct"] == ref["reduction_pct"]


@pytest.mark.slow  # a documented, strict expected failure: 16 s of the default suite that can only ever fail
@pytest.mark.xfail(strict=True, reason=(
    "not met, and not reachable by any simulation that is not bit-identical to the float64 engine: with the 61 pm "
    "encoder the settling time moves by more than a servo period under tiny changes (float64 with the mass changed "
    "by one ulp agrees with float64 on 98.8 % of PID trials at 3 nm; fed the float32-rounded parameters, on 90 % "
    "(PID) / 83 % (NIASA); float32 itself 90 % / 83 %); see docs/fleet.md and benchmarks/sensitivity.py"))
def test_float32_settling_times_agree_with_float64():
    """The float32 criterion: within one servo period (125 µs) of float64 for >= 99.9 % of trials at every
    tolerance >= 3 nm.  1000 trials (both controllers): at most one mismatch per controller and band.
    Strict xfail: it fails today (measured); it turns red the day a float32 path meets it."""
    cfg = load_config()
    res = precision_agreement(cfg, ["pid", "niasa"], 1000, 0)
    bad = {(c, t): a for c, per in res["agreement"].items() for t, a in per.items() if a["mismatches"] > 1}
    assert not bad, bad


def test_float32_band_means_agree_with_float64_statistically():
    """What float32 can be held to (the trial-by-trial criterion above is out of reach): over 10,000
    NIASA trials with the 61 pm encoder, the float32 - float64 difference of the mean settling time is
    within 3 paired standard errors at every band, and the settled fractions are equal.  Measured:
    |z| <= 1.6 (3 nm: +0.09 ms, z = +1.5).  With the play operator's rounding-decided ties (min_step
    0, the code before control/play.py) the same run gives z = +4.6 / +5.7 / +6.4 at 3 / 5 / 10 nm."""
    cfg = load_config(overrides={"sim": {"record_s": 0.5}})  # NIASA settles every trial within it
    res = precision_agreement(cfg, ["niasa"], 10000, 0)
    a, b = (res[p]["per_trial"]["niasa"]["settle_time"].astype(float) for p in ("float64", "float32"))
    np.testing.assert_array_equal(np.isfinite(a).mean(0), np.isfinite(b).mean(0))
    assert np.isfinite(a).mean() > 0.999
    z = {}
    for j, t in enumerate(res["float64"]["tolerances_nm"]):
        ok = np.isfinite(a[:, j]) & np.isfinite(b[:, j])
        d = b[ok, j] - a[ok, j]
        z[t] = d.mean() / (d.std(ddof=1) / np.sqrt(ok.sum()))
    assert all(abs(v) < 3 for v in z.values()), z


def test_float32_agrees_with_float64_without_encoder_quantisation():
    """Regression test for the float32 profile (profiles.Cycloidal): with an ideal encoder the dynamics
    contract and float32 arithmetic is what separates the precisions.  Measured on these 1000 trials:
    at most 5 mismatches per band (NIASA at 3 nm; PID 2); 63 for NIASA at 3 nm before the float32 profile fix.  This
    is not the 99.9 % criterion (see the xfail above): 99 % is asserted."""
    cfg = load_config(overrides={"stage": {"encoder_resolution_m": 0.0}})
    res = precision_agreement(cfg, ["pid", "niasa"], 1000, 0)
    counts = {(c, t): a["mismatches"] for c, per in res["agreement"].items() for t, a in per.items()}
    assert max(counts.values()) <= 10, counts
    assert all(a["mismatches"] == 0 for t, a in res["agreement"]["pid"].items() if float(t) >= 10), counts
