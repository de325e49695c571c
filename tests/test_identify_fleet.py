"""Fleets and drift (identification.fleet, issue 24): four machines from the independent simulator
(tests/independent_sim.py), one with twice the others' σ; and one log whose σ doubles half way."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from scipy import stats

import independent_sim as S
from identification import fleet
from identification.mcap import write_log
from niasa_jax.config.plant import read_nominal, read_plants

SIGMAS = (6.3e6, 6.3e6, 6.3e6, 12.6e6)  # machine m3: its friction drifted (σ doubled)
F_C = 0.71
# cheap but complete fits: one start, the drive at the derivative cutoff (0.15 x 8 kHz), no probes,
# no structure check; every log has the same length, so the fit compiles once for all of them
OPTIONS = {"starts": 1, "approximation": False, "model_check": False, "drive_cutoff_hz": 1200.0}


@pytest.fixture(scope="module")
def machines(tmp_path_factory):
    """Four logs of one schedule (6 settle-and-dwell moves, 10,700 samples, 8 kHz); m3 starts where
    m0 ends, so that m0 followed by m3 is one continuous log whose σ steps half way."""
    folder = tmp_path_factory.mktemp("fleet")
    sched = S.settle_and_dwell(np.random.default_rng(3), n_moves=6, dwell_s=0.1)
    results = []
    for i, sigma in enumerate(SIGMAS):
        x0 = 0.05 if i < 3 else float(results[0]["command"][-1])
        res = S.simulate(S.Truth(sigma=sigma, f_c=F_C, mass=1.8, substeps=32, force_noise_std=0.01, x0=x0), sched, 10 + i)
        write_log(folder / f"m{i}.mcap", res["t"], res["position"], res["force"], res["command"], metadata=res["metadata"],
                  t0_ns=i * 10**9)
        results.append(res)
    (folder / "zz-broken.mcap").write_bytes(b"not an MCAP file")  # a fleet goes on past a log it cannot read
    return folder, results


@pytest.fixture(scope="module")
def fleet_run(machines, tmp_path_factory):
    folder, _ = machines
    out = tmp_path_factory.mktemp("fleet-out")
    return out, fleet.identify_fleet([folder], out, options=OPTIONS)


def test_fleet_flags_the_machine_whose_sigma_doubled(fleet_run):
    out, summary = fleet_run
    rows = {r["name"]: r for r in summary["machines"]}
    assert sorted(rows) == ["m0", "m1", "m2", "m3", "zz-broken"]
    broken = rows["zz-broken"]
    assert broken["status"] == "failed" and not broken["usable"] and "\n" not in broken["error"] and "zz-broken" in broken["error"]
    assert not (out / "zz-broken.json").exists()
    for i, sigma in enumerate(SIGMAS):
        r = rows[f"m{i}"]
        assert r["usable"] and r["status"] == "fitted", r
        assert abs(r["parameters"]["sigma"]["value"] / sigma - 1) < 0.01, r["parameters"]["sigma"]
        assert abs(r["parameters"]["f_c"]["value"] / F_C - 1) < 0.005, r["parameters"]["f_c"]
    assert summary["flagged"] == ["m3"]
    assert rows["m3"]["flags"] == {"sigma": "above"}
    if sys.platform.startswith("linux"):  # each fit's process and its memory after the fit (what shows a worker's growth)
        pm = rows["m0"]["process"]
        assert pm["pid"] == os.getpid() and 0 < pm["rss_mb"] <= pm["peak_rss_mb"]
    # the band against scipy's median absolute deviation (scale "normal" = 1.4826) of ln sigma
    ls = np.log([rows[f"m{i}"]["parameters"]["sigma"]["value"] for i in range(4)])
    s = stats.median_abs_deviation(ls, scale="normal")
    lo, hi = summary["spread"]["sigma"]["band"]
    assert math.log(lo) == pytest.approx(np.median(ls) - 3 * s, abs=1e-12)
    assert math.log(hi) == pytest.approx(np.median(ls) + 3 * s, abs=1e-12)
    assert summary["spread"]["sigma"]["n"] == 4
    # fleet.json: the --nominal block is the fleet's medians, --plant reads the four machines
    doc = json.loads((out / "fleet.json").read_text())
    assert {p.source for p in read_plants(out / "fleet.json")} == {f"{out / 'fleet.json'}[log {i}]" for i in range(4)}
    sig = sorted(p.friction["sigma_N_per_m"] for p in read_plants(out / "fleet.json"))
    assert sig == sorted(r["parameters"]["sigma"]["value"] for r in summary["machines"] if r["usable"])
    assert read_nominal(out / "fleet.json")["sigma_hat_N_per_m"] == pytest.approx(np.median(np.exp(ls)), rel=1e-12)
    assert doc["fleet"]["flagged"] == ["m3"]
    # each machine's own nominal is a single-log identify document --plant reads as before
    assert read_plants(out / "m3.json")[0].friction["sigma_N_per_m"] == rows["m3"]["parameters"]["sigma"]["value"]


def test_fleet_rerun_reuses_the_nominals_and_the_key_follows_bytes_and_options(fleet_run, machines):
    out, summary = fleet_run
    folder, _ = machines
    again = fleet.identify_fleet([folder], out, options=OPTIONS)
    assert [r["status"] for r in again["machines"]] == ["reused"] * 4 + ["failed"]  # the broken log is tried again
    assert [r.get("parameters") for r in again["machines"]] == [r.get("parameters") for r in summary["machines"]]
    sha = fleet.file_sha256(str(folder / "m0.mcap"))
    base = fleet.task_key(sha, OPTIONS, None)
    assert fleet.task_key(sha, dict(OPTIONS, starts=2), None) != base
    assert fleet.task_key(sha, OPTIONS, (0, 100)) != base
    assert fleet.task_key(fleet.file_sha256(str(folder / "m1.mcap")), OPTIONS, None) != base


def test_fleet_too_small_has_no_band():
    row = {"usable": True, "parameters": {p: {"value": v, "ci95": [0.9 * v, 1.1 * v], "identified": True}
                                          for p, v in (("sigma", 1e6), ("f_c", 0.5))}}
    summary = fleet.fleet_summary([dict(row, name="a"), dict(row, name="b")])
    assert summary["spread"]["sigma"]["band"] is None and summary["flagged"] == []


def test_window_series_shows_the_step_in_sigma(machines, tmp_path, fleet_run):
    _, results = machines
    a, b = results[0], results[3]
    n = len(a["t"])
    T = 1.0 / 8000.0
    path = tmp_path / "step.mcap"
    write_log(path, np.arange(2 * n) * T, *(np.concatenate([a[k], b[k]]) for k in ("position", "force", "command")),
              metadata=a["metadata"])
    series = fleet.identify_drift([path], tmp_path / "drift", window_s=(n - 0.5) * T, options=OPTIONS)
    w0, w1 = series["windows"]
    assert (w0["window"], w1["window"]) == ([0, n], [n, 2 * n])
    for w, sigma in ((w0, SIGMAS[0]), (w1, SIGMAS[3])):
        lo, hi = w["parameters"]["sigma"]["ci95"]
        assert lo <= sigma <= hi, (w["name"], lo, hi, sigma)
        lo, hi = w["parameters"]["f_c"]["ci95"]
        assert lo <= F_C <= hi, (w["name"], lo, hi)
        assert w["usable"]
    assert w1["changed"] == ["sigma"] and series["baseline"] == w0["name"]
    assert w1["t_mid_s"] == pytest.approx(1.5 * n * T, rel=1e-3)
    doc = json.loads((tmp_path / "drift" / "drift.json").read_text())
    assert [w["name"] for w in doc["drift"]["windows"]] == ["step.w000", "step.w001"]


def test_bad_fleet_options_are_one_line(machines, tmp_path, capsys):
    from niasa_jax.cli import main

    folder, _ = machines
    for extra, words in ((["--pooled"], "--pooled does not apply"), (["--window", "-1"], "--window must be a positive"),
                         (["--window", "nan"], "--window must be a positive"), (["--window", "1e-300"], "fewer than 1000 samples")):
        assert main(["identify", str(folder), "--out", str(tmp_path / "x"), *extra]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and words in err[0], err
    (tmp_path / "file").write_text("")
    assert main(["identify", str(folder), "--out", str(tmp_path / "file")]) == 2
    assert "is a file" in capsys.readouterr().err
    assert main(["identify", str(tmp_path / "nothing-here"), "--fleet", "--out", str(tmp_path / "y")]) == 2
    # a log that cannot be read is a failed row, the fleet is written, and the exit status says it is incomplete
    only_broken = tmp_path / "broken-fleet"
    only_broken.mkdir()
    (only_broken / "b.mcap").write_bytes(b"not an MCAP file")
    assert main(["identify", str(only_broken), "--out", str(tmp_path / "z"), "--no-plot", "--quiet"]) == 2
    assert [r["status"] for r in json.loads((tmp_path / "z" / "fleet.json").read_text())["fleet"]["machines"]] == ["failed"]
    assert "no such file or folder" in capsys.readouterr().err


@pytest.mark.slow  # two spawned processes import JAX and compile the fit on their own (~30 s on 2 cores)
def test_two_processes_give_the_same_per_log_results_as_one(machines, fleet_run, tmp_path, capsys):
    from niasa_jax.cli import main

    folder, _ = machines
    _, one = fleet_run
    out = tmp_path / "two"
    # exit status 2: the fixture's unreadable log is a failed row (the fleet is incomplete), named on one line
    assert main(["identify", str(folder), "--out", str(out), "--num-processes", "2", "--starts", "1", "--no-approximation",
                 "--no-model-check", "--drive-cutoff-hz", "1200", "--quiet"]) == 2
    cap = capsys.readouterr()
    assert "m3" in cap.out and "(zz-broken)" in cap.err
    doc = json.loads((out / "fleet.json").read_text())
    two = {r["name"]: r.get("parameters") for r in doc["fleet"]["machines"]}
    assert two == {r["name"]: r.get("parameters") for r in one["machines"]} and len(two) == 5
    assert (out / "fleet.png").stat().st_size > 0


# A child process: two 6 MB blocks freed below a live small one (not at the heap's top, so not
# trimmed) after an 8 MB block freed first, which raises glibc's dynamic mmap threshold above
# 6 MB; prints how much of the 12 MB stays resident.
_HEAP_CHILD = """
import ctypes
libc = ctypes.CDLL(None)
libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
libc.free.argtypes, libc.memset.argtypes = [ctypes.c_void_p], [ctypes.c_void_p, ctypes.c_int, ctypes.c_size_t]
rss = lambda: int(next(l for l in open('/proc/self/status') if l.startswith('VmRSS')).split()[1]) / 1024
MB = 1 << 20
p = libc.malloc(8 * MB); libc.memset(p, 1, 8 * MB); libc.free(p)
r0 = rss()
a, b, pin = libc.malloc(6 * MB), libc.malloc(6 * MB), libc.malloc(64)
libc.memset(a, 1, 6 * MB); libc.memset(b, 1, 6 * MB); libc.free(a); libc.free(b)
print(rss() - r0)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc and /proc/self/status")
def test_worker_processes_return_freed_log_arrays_as_the_command_does(monkeypatch):
    """The fleet's workers are spawned interpreters: the command's mallopt (large blocks mapped, so
    a freed log array leaves the resident set) reaches them through the environment; without it a
    1,000,000-sample fit left ~230 MB resident in each worker (benchmarks/identify_fleet.py)."""
    from niasa_jax.cli.commands.identify import MMAP_THRESHOLD_BYTES, large_arrays_mapped

    monkeypatch.delenv("MALLOC_MMAP_THRESHOLD_", raising=False)

    def child() -> float:
        return float(subprocess.run([sys.executable, "-c", _HEAP_CHILD], env=dict(os.environ), capture_output=True, text=True,
                                    check=True).stdout)

    before = child()
    large_arrays_mapped()
    assert os.environ["MALLOC_MMAP_THRESHOLD_"] == str(MMAP_THRESHOLD_BYTES)
    after = child()
    assert before > 10.0, before  # the reference: glibc's default keeps the freed blocks resident
    assert after < 1.0, after
