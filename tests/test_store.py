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



def test_the_filter_null_on_disk_equals_the_in_memory_one(monkeypatch):
    """structure.null_residual of a disk-backed log (a window at a time: the segments' cuts, the low-passed
    path, the Dahl force from the branch starts, the differences across window edges) against its whole-array
    form on the same log in memory: bit for bit, on a log with two gaps (three segments: one longer than a
    low-pass block, one shorter, one spanning several windows; windows of 1,000 samples straddling the cuts)."""
    from identification import inverse_dynamics as M
    from identification import structure as S

    monkeypatch.setattr(M, "LOWPASS_BLOCK", 2048)
    monkeypatch.setattr(S, "NULL_WINDOW", 1000)
    rng = np.random.default_rng(3)
    fs, n = 8000.0, 12_000
    t = np.arange(n) / fs
    t[5_000:] += 0.01  # gaps: segments 0:5000, 5000:5300, 5300:12000
    t[5_300:] += 0.02
    k = np.arange(n)
    x = 2e-6 * np.sin(2 * np.pi * k / 1500.0) + 1e-7 * np.sin(2 * np.pi * k / 97.0)
    x = np.round(x / 5e-9) * 5e-9  # an encoder of 5 nm counts
    force = 0.5 * np.tanh(np.gradient(x) * 1e6) + 0.01 * rng.normal(size=n)
    segs = ((0, 5_000), (5_000, 5_300), (5_300, n))
    p = np.array([8e6, 0.6, 1.8, 5.0, 0.02])
    mem_prep = M.prepare(t, x, force, segments=segs, sample_rate_hz=fs, cutoff_hz=1200.0)
    e_mem, info_mem = S.null_residual(mem_prep, p)
    monkeypatch.setattr(store, "STORE_SAMPLES", 1000)
    disk_prep = M.prepare(store.copy(t), store.copy(x), store.copy(force), segments=segs, sample_rate_hz=fs, cutoff_hz=1200.0)
    assert store.is_mapped(disk_prep.traj.disp) and np.array_equal(disk_prep.traj.disp, mem_prep.traj.disp)
    e_disk, info_disk = S.null_residual(disk_prep, p)
    assert store.is_mapped(e_disk) and not store.is_mapped(e_mem)
    assert info_disk == info_mem == {"path_cutoff_hz": 0.45 * fs}
    assert np.max(np.abs(e_mem)) > 0.1 and np.array_equal(e_disk, e_mem)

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

    for mod, name in ((F, "WINDOW"), (moments, "WINDOW"), (S, "CHECK_BLOCK"), (M, "LOWPASS_BLOCK"), (store, "WINDOW"),
                      (S, "NULL_WINDOW")):
        monkeypatch.setattr(mod, name, 4096)

    monkeypatch.setattr(F, "STREAM_SAMPLES", 1000)

    mem = identify(str(EXAMPLE))
    monkeypatch.setattr(store, "STORE_SAMPLES", 1000)
    disk = identify(str(EXAMPLE))
    assert not store.is_mapped(mem.prepared[0].traj.force) and store.is_mapped(disk.prepared[0].traj.force)
    assert mem.document["fit"]["drive"]["candidates"] and "model_check" in mem.document["diagnostics"]
    # the shift verdict's filter null formed in both (structure.null_residual: whole arrays in memory, a window at a
    # time on disk), at the same cutoff
    assert mem.document["diagnostics"]["model_check"]["filter_null"] == {"path_cutoff_hz": 0.45 * mem.prepared[0].sample_rate_hz}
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


# ----------------------------------------------------------------------------------------------
# the bootstrap of a long log (per-move sums, a window at a time) and the whole-array options

#: relative tolerance of the windowed bootstrap's replicates against the whole-array ones (the same
#: draws; its sums taken in another order; measured on the example log: 2.8e-13 at most)
BOOT_REL = 1e-9


def _bootstrap_pair(prep, p, mask, window, n_rep, iterations):
    """The whole-array and the windowed bootstrap (seed 0), and the windowed linearisation."""
    from identification.report import bootstrap_deltas, bootstrap_deltas_windowed, linearise

    whole = linearise(prep, p, mask)
    windowed = linearise(prep, p, mask, window=window)
    assert whole["J"] is not None and windowed["J"] is None  # the two paths
    a = bootstrap_deltas(whole, prep.blocks, n_rep=n_rep, seed=0, iterations=iterations)
    b = bootstrap_deltas_windowed(windowed, n_rep=n_rep, seed=0, iterations=iterations)
    return a, b, windowed


def _gauss_newton_replicates(prep, lin, n_rep, seed, iterations):
    """The bootstrap written out (a slow NumPy loop, one replicate at a time): each replicate's
    sample weights from ``bootstrap_weights`` (the draws of the whole-array bootstrap), r and J at
    its Δu from the whole-array linearisation's compiled pass, the ridge of bootstrap_deltas."""
    import jax.numpy as jnp

    from identification.intervals import bootstrap_weights
    from identification.inverse_dynamics import residuals
    from identification.report import _residuals_and_jacobian

    p_hat, du, idx = jnp.asarray(lin["p_of"](jnp.zeros(len(lin["idx"])))), jnp.asarray(lin["du"]), tuple(lin["idx"])
    k = len(idx)
    out = []
    for wb in bootstrap_weights(prep.blocks, n_rep, seed):
        d = np.zeros(k)
        for _ in range(iterations):
            r, J = (np.asarray(v) for v in _residuals_and_jacobian(jnp.asarray(d), p_hat, du, prep.traj, idx, residuals))
            A, g = J.T @ (wb[:, None] * J), J.T @ (wb * r)
            d = d - np.linalg.solve(A + 1e-12 * np.trace(A) / k * np.eye(k), g)
        out.append(d)
    return np.array(out)


def test_windowed_bootstrap_equals_gauss_newton_refits_on_a_short_log():
    """A synthetic log of 2,000 samples (20 moves from the velocity) in windows of 256: the
    replicates of the per-move sums (two steps: the first from the per-move moments, the second
    re-evaluated window by window) equal each replicate's weighted Gauss–Newton refit written out
    in NumPy with the whole-array bootstrap's draws (the same seed); another seed draws others."""
    from identification import inverse_dynamics as M
    from identification.report import bootstrap_deltas_windowed, linearise

    t = np.arange(2000) / 1000.0
    x = 1e-3 * np.sin(2 * np.pi * 3 * t)
    rng = np.random.default_rng(2)
    f = 2.0 * np.gradient(np.gradient(x, t), t) + 0.5 * np.tanh(np.cos(2 * np.pi * 3 * t) * 50) + 0.01 * rng.normal(size=t.size)
    prep = M.prepare(t, x, f, quantum_m=1e-9)
    p = np.array([2e5, 0.5, 2.0, 0.0, 0.0])
    mask = np.array([True, True, True, False, False])
    whole = linearise(prep, p, mask)
    lin = linearise(prep, p, mask, window=256)
    assert lin["J"] is None  # the windowed path
    ref = _gauss_newton_replicates(prep, whole, 4, 0, 2)
    b = bootstrap_deltas_windowed(lin, n_rep=4, seed=0, iterations=2)
    assert b.shape == (4, 3) and np.all(np.isfinite(ref)) and np.ptp(ref, axis=0).min() > 0
    np.testing.assert_allclose(b, ref, rtol=BOOT_REL, atol=BOOT_REL * np.max(np.abs(ref)))
    one = bootstrap_deltas_windowed(lin, n_rep=4, seed=0, iterations=1)
    assert not np.allclose(one, b)  # the second step moved them
    assert not np.allclose(bootstrap_deltas_windowed(lin, n_rep=4, seed=1, iterations=1), one)


@pytest.mark.slow  # ~15 s: the example log's fit, both linearisations, 8 replicates each way
def test_windowed_bootstrap_equals_the_whole_array_one_on_the_example_log():
    """The example log (40,913 samples, windows of 4,096: 10, the last partial) at its fitted
    optimum: the 8 replicates of three Gauss–Newton steps each, whole-array against per-move sums
    a window at a time, within BOOT_REL."""
    from identification.api import prepare_log
    from identification.fit import FitOptions, fit_logs
    from identification.mcap.read import load_log

    prep = prepare_log(load_log(EXAMPLE))
    opts = FitOptions(starts=1)
    p = np.asarray(fit_logs([prep], opts)[0].params)
    a, b, _ = _bootstrap_pair(prep, p, opts.fit_mask(), 4096, n_rep=8, iterations=3)
    assert np.all(np.isfinite(a)) and np.ptp(a, axis=0).min() > 0
    np.testing.assert_allclose(b, a, rtol=BOOT_REL, atol=BOOT_REL * np.max(np.abs(a)))


def test_pooled_and_models_refuse_a_long_log_in_one_line(monkeypatch):
    """--pooled and --models hold the logs whole: over the long-log threshold they refuse before any
    fit, one line naming the option, the samples and what to do instead."""
    from niasa_jax.errors import NiasaError
    from identification.api import identify

    monkeypatch.setattr(store, "STORE_SAMPLES", 30_000)  # the example log (40,913 samples) is long
    with pytest.raises(NiasaError) as e:
        identify([str(EXAMPLE), str(EXAMPLE)], pooled=True)
    msg = str(e.value)
    assert msg.startswith("--pooled: the logs have 81,826 samples, more than the 30,000") and "without --pooled" in msg
    assert "\n" not in msg
    with pytest.raises(NiasaError) as e:
        identify(str(EXAMPLE), models="dahl,lugre")
    msg = str(e.value)
    assert msg.startswith("--models: the log has 40,913 samples, more than the 30,000") and "--window" in msg and "\n" not in msg


def test_one_long_log_threshold_for_the_store_and_the_command():
    """The command's malloc setting reads a long log by its file size: the store's sample threshold
    times the bytes a sample takes in the example log's file (within 10 %)."""
    import os

    from niasa_jax.cli.commands import identify as cmd

    assert cmd.LARGE_LOGS_BYTES == store.STORE_SAMPLES * store.FILE_BYTES_PER_SAMPLE
    from identification.mcap.read import load_log

    per_sample = os.path.getsize(EXAMPLE) / load_log(EXAMPLE).t.size
    assert abs(per_sample / store.FILE_BYTES_PER_SAMPLE - 1) < 0.1, per_sample
