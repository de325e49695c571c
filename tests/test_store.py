"""A long log on disk (identification.store): the log and its prepared copy in disk-backed columns
give the same arrays and the same identify result, bit for bit, as the in-memory arrays (the
threshold lowered so that the example log is "long"); what a pass leaves resident is a window.

References: the in-memory path itself, which the golden identify case pins bit for bit
(tests/test_golden.py); the kernel's own resident-set count (/proc/self/status) for the pages."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from identification import store

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "data" / "example.mcap"


def _rss_file_kb() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("RssFile:"):
                return int(line.split()[1])
    pytest.skip("no RssFile in /proc/self/status")


def test_a_disk_backed_column_holds_its_values_and_hands_its_pages_back(monkeypatch):
    monkeypatch.setattr(store, "STORE_SAMPLES", 1000)
    n = 4_000_000  # 32 MB
    x = store.empty(n)
    assert store.is_mapped(x) and not store.is_mapped(np.empty(10))
    ref = np.arange(n, dtype=np.float64) * 0.5
    before = _rss_file_kb()
    x[:] = ref
    assert _rss_file_kb() - before > 20_000  # written pages are resident ...
    store.release()
    assert _rss_file_kb() - before < 2_000  # ... until handed back; the values stay in the file
    assert np.array_equal(x, ref)
    assert np.array_equal(store.copy(ref), ref) and store.is_mapped(store.copy(ref))
    assert np.array_equal(store.take(x, np.arange(0, n, 7)), ref[::7])
    assert store.total(np.ones(n)) == n and np.array_equal(store.zeros(n), np.zeros(n))
    monkeypatch.setattr(store, "STORE_SAMPLES", 1 << 30)  # a short log: ordinary arrays
    assert not store.is_mapped(store.empty(10)) and not store.is_mapped(store.copy(ref))
    monkeypatch.setattr(store, "STORE_SAMPLES", 1000)
    monkeypatch.setenv("NIASA_STORE_DIR", "/nonexistent/dir")  # where the columns cannot go: one line naming it
    from niasa_jax.errors import NiasaError

    with pytest.raises(NiasaError, match="NIASA_STORE_DIR.*/nonexistent/dir.*expected a writable directory"):
        store.empty(n)


def test_the_prepared_log_on_disk_equals_the_in_memory_one(monkeypatch):
    """Every array of prepare (all drives, both force timings) and of the log itself: the same bits
    from disk-backed columns (windows of 4,096 samples) as from ordinary arrays."""
    from identification.api import prepare_log
    from identification.mcap.read import load_log

    monkeypatch.setattr(store, "WINDOW", 4096)
    cases = [dict(), dict(drive_cutoff_hz=1800.0), dict(drive="play"), dict(drive="smooth_play"), dict(drive="raw"),
             dict(force_timing="sampled")]
    mem_log = load_log(EXAMPLE)
    mem = [prepare_log(mem_log, **c) for c in cases]
    monkeypatch.setattr(store, "STORE_SAMPLES", 1000)
    disk_log = load_log(EXAMPLE)
    assert store.is_mapped(disk_log.position) and store.is_mapped(disk_log.t)
    for f in ("t", "position", "force", "command"):
        assert np.array_equal(getattr(mem_log, f), getattr(disk_log, f)), f
    for c, a in zip(cases, mem):
        b = prepare_log(disk_log, **c)
        assert store.is_mapped(b.traj.velocity) and store.is_mapped(b.traj.disp) and store.is_mapped(b.blocks)
        for f in ("dx", "branch", "disp", "velocity", "acceleration", "force", "weight"):
            assert np.array_equal(getattr(a.traj, f), getattr(b.traj, f)), (c, f)
        # the branch increments: the same, padded on a finer grid (zeros: no sample belongs to a padding branch)
        used = int(a.traj.branch[-1]) + 1
        assert np.array_equal(a.traj.branch_dx[:used], b.traj.branch_dx[:used]) and not np.any(b.traj.branch_dx[used:])
        assert np.array_equal(a.drive, b.drive) and np.array_equal(a.blocks, b.blocks), c
        assert a.quantum_m == b.quantum_m


def _strip(doc):
    """The identify document without its timings."""
    if isinstance(doc, dict):
        return {k: _strip(v) for k, v in doc.items() if "seconds" not in k}
    if isinstance(doc, list):
        return [_strip(v) for v in doc]
    return doc


@pytest.mark.slow  # ~30 s: two whole identifies of the example log, streamed and windowed
def test_identify_on_disk_equals_identify_in_memory_bit_for_bit(monkeypatch):
    """The whole identify JSON of the example log run on the long-log path (streamed LM fit,
    windowed checks, blocked sums: windows of 4,096 samples), its columns disk-backed or not: every
    number equal (the same operations in the same order)."""
    from identification import fit as F
    from identification import moments
    from identification import structure as S
    from identification import inverse_dynamics as M
    from identification.api import identify

    for mod, name in ((F, "WINDOW"), (moments, "WINDOW"), (S, "CHECK_BLOCK"), (M, "LOWPASS_BLOCK"), (store, "WINDOW")):
        monkeypatch.setattr(mod, name, 4096)
    monkeypatch.setattr(F, "STREAM_SAMPLES", 1000)
    mem = identify(str(EXAMPLE))
    monkeypatch.setattr(store, "STORE_SAMPLES", 1000)
    disk = identify(str(EXAMPLE))
    assert not store.is_mapped(mem.prepared[0].traj.force) and store.is_mapped(disk.prepared[0].traj.force)
    assert mem.document["fit"]["drive"]["candidates"] and "model_check" in mem.document["diagnostics"]
    assert json.dumps(_strip(disk.document), sort_keys=True) == json.dumps(_strip(mem.document), sort_keys=True)


def test_the_log_checks_on_disk_equal_the_in_memory_ones(monkeypatch):
    """Time order, period, gaps and finiteness of a long log a window at a time: the same results
    and the same messages (a log with gaps, jittered steps, repeats and steps back, NaNs)."""
    from niasa_jax.errors import NiasaError
    from identification.mcap import checks

    rng = np.random.default_rng(5)
    n = 30_000
    steps = 125_000 + rng.integers(-3, 4, n - 1)
    steps[[100, 9_000, 25_000]] = [400_000, 1_000_000, 300_000]  # three gaps
    good = np.concatenate([[10**9], 10**9 + np.cumsum(steps)]).astype(np.int64)
    bad = good.copy()
    bad[[5_000, 20_000]] = bad[[4_999, 19_000]]  # a repeat and a step back
    vals = rng.normal(size=n)
    vals[[7_000, 29_999]] = [np.nan, np.inf]

    def run():
        out = [checks.sample_period_ns(good), checks.sample_period_ns(good[:-1])]  # odd and even step counts
        out.append(checks.find_gaps(good, out[0], 1.5, int(good[0])))
        for f in (lambda: checks.check_increasing("x.mcap", "/t", bad), lambda: checks.check_finite("x.mcap", "/t", "p", vals, good, int(good[0]))):
            with pytest.raises(NiasaError) as e:
                f()
            out.append(str(e.value))
        checks.check_increasing("x.mcap", "/t", good)
        return out

    mem = run()
    monkeypatch.setattr(store, "STORE_SAMPLES", 1000)
    monkeypatch.setattr(store, "WINDOW", 4096)
    assert run() == mem
    assert len(mem[2][0]) == 3 and "1 repeated and 1 going backwards" in mem[3] and "2 non-finite" in mem[4]


def test_gauss_newton_interval_from_disk_backed_residuals_equals_in_memory(monkeypatch):
    from identification.intervals import gauss_newton_cov_moments

    rng = np.random.default_rng(6)
    n = 200_000
    r = np.convolve(rng.normal(size=n), np.ones(5) / 5, mode="same")  # correlated: κ > 1
    w = (rng.random(n) > 0.1).astype(np.float64)
    A = rng.normal(size=(5, 5))
    H = A @ A.T + np.eye(5)
    mem = gauss_newton_cov_moments(H, r * w, w)
    monkeypatch.setattr(store, "STORE_SAMPLES", 1000)
    rd, wd = store.copy(r * w), store.copy(w)
    assert store.is_mapped(rd) and store.is_mapped(store.used(rd, wd))
    disk = gauss_newton_cov_moments(H, rd, wd)
    assert np.array_equal(disk[0], mem[0]) and disk[1] == mem[1] and mem[1] > 2.0


def test_a_long_logs_report_figure_from_its_windowed_prediction(monkeypatch, tmp_path):
    """The figure's predicted force and Dahl force of a long log, window by window into disk-backed
    columns: equal to the whole-array predict_force and branch-wise Dahl force (the fitted model's,
    from the refined branch starts) to rounding; the figure is written."""
    import jax.numpy as jnp

    from identification import fit as F
    from identification.api import prepare_log
    from identification.inverse_dynamics import ModelParams, dahl_force_branches, predict_force
    from identification.mcap.read import load_log
    from identification.moments import windowed_prediction
    from identification.report import plot_report

    p = np.array([8.0e6, 0.62, 1.8, 0.01, 1e-4])
    monkeypatch.setattr(store, "STORE_SAMPLES", 1000)
    prep = prepare_log(load_log(EXAMPLE))
    pred, fric = windowed_prediction(prep, p, window=4096)
    assert store.is_mapped(pred)
    tr = {f: (None if getattr(prep.traj, f) is None else np.asarray(getattr(prep.traj, f))) for f in prep.traj._fields}  # branch_reset: None on one log
    mp = ModelParams(*(jnp.asarray(v) for v in p))
    whole = np.asarray(predict_force(mp, type(prep.traj)(**tr)))
    branchwise = np.asarray(dahl_force_branches(tr["branch_dx"], tr["branch"], tr["disp"], mp.sigma, mp.f_c))
    np.testing.assert_allclose(pred, whole, rtol=0, atol=1e-12 * np.max(np.abs(whole)))
    np.testing.assert_allclose(fric, branchwise, rtol=0, atol=1e-12 * p[1])
    monkeypatch.setattr(F, "STREAM_SAMPLES", 1000)
    plot_report(str(tmp_path / "r.png"), [("example", prep, p)])
    assert (tmp_path / "r.png").stat().st_size > 10_000
