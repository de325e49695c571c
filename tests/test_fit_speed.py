"""What makes identify fast without changing its numbers: the branch increments padded to a bucket
of the log's length (logs of one length share every compiled program), the vectorised σ guess and
per-move sums (same floating-point operations as the loops they replace: equal bit for bit, against
those loops written here), and one compiled LM program for every batch shape and warm start."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import independent_sim as S
from identification import inverse_dynamics as M
from identification.fit import DAHL, FitOptions, _halfway_sigmas, compiled_lm, reversal_starts
from identification.intervals import _block_gram, _block_sums


def _walk(seed: int, n: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = np.cumsum(rng.normal(0, 20e-9, n) * (rng.uniform(size=n) < 0.7))
    return 61e-12 * np.round((x + 0.05) / 61e-12)


def test_branch_increments_padded_to_the_length_bucket_forces_unchanged():
    x1, x2 = _walk(0, 3000), _walk(1, 3000)
    x2[1000:1400] = x2[1000]  # a dwell: fewer branches, the same length
    b1, b2 = M.branches(x1), M.branches(x2)
    n_br = [int(b[1].max()) + 1 for b in (b1, b2)]
    assert n_br[0] != n_br[1]  # the data differ in branch count ...
    assert b1[3].shape == b2[3].shape == (M.branch_bucket(3000, max(n_br)),)  # ... the shape does not
    assert np.all(b1[3][n_br[0]:] == 0.0) and np.all(b2[3][n_br[1]:] == 0.0)
    dx, branch, disp, bdx = b1
    f = np.asarray(M.dahl_force_branches(jnp.asarray(bdx), jnp.asarray(branch), jnp.asarray(disp), 8e6, 0.62))
    f_exact = np.asarray(M.dahl_force_branches(jnp.asarray(bdx[:n_br[0]]), jnp.asarray(branch), jnp.asarray(disp), 8e6, 0.62))
    assert np.array_equal(f, f_exact)  # padding branches change no force, bit for bit
    np.testing.assert_allclose(f, S.dahl_branch_forces(x1, 8e6, 0.62), atol=1e-10)
    assert M.branch_bucket(1_000_000, 196_609) == 524_288 and M.branch_bucket(1_000_000, 600_000) == 1_048_576


def _halfway_loop(fr, drive, ks, ss, es, fc):
    """The σ guess's half-way rule reversal by reversal (the loop the vectorised code replaced)."""
    sig = []
    for k, s, e in zip(ks, ss, es):
        f0 = fr[k - 1]
        hit = np.nonzero(s * (fr[k:e] - f0) >= 0.5 * (fc - s * f0))[0]
        if hit.size:
            dxh = s * (drive[k + hit[0]] - drive[k - 1])
            if dxh > 0:
                sig.append(fc * math.log(2.0) / dxh)
    return np.array(sig)


def test_halfway_sigmas_equal_the_loop_bit_for_bit():
    rng = np.random.default_rng(3)
    for _ in range(40):
        n = int(rng.integers(10, 2000))
        drive = np.cumsum(rng.normal(size=n) * (rng.random(n) < 0.7))
        fr = rng.normal(size=n)
        fc = float(rng.random() + 0.1)
        st, d = reversal_starts(drive)
        ends = np.append(st[1:], n)
        ok = (st >= 1) & (rng.random(st.size) < 0.6)
        a = _halfway_loop(fr, drive, st[ok], d[ok], ends[ok], fc)
        b = _halfway_sigmas(fr, drive, st[ok], d[ok], ends[ok], fc)
        assert a.shape == b.shape and np.array_equal(a, b)


def test_block_sums_equal_add_at_bit_for_bit():
    rng = np.random.default_rng(4)
    for t in range(20):
        n, k = int(rng.integers(1, 3000)), int(rng.integers(1, 6))
        inv = rng.integers(0, int(rng.integers(1, 25)), n)
        _, inv = np.unique(np.sort(inv) if t % 2 else inv, return_inverse=True)
        J = rng.normal(size=(n, k))
        for X in (J, J[:, :, None] * J[:, None, :]):
            ref = np.zeros((inv.max() + 1,) + X.shape[1:])
            np.add.at(ref, inv, X)
            assert np.array_equal(_block_sums(inv, X), ref)
        assert np.array_equal(_block_gram(inv, J), ref)  # the last ref: the per-move J_g^T J_g


def _reversals_loop(x: np.ndarray, h: float) -> list[int]:
    """The sample-by-sample play operator of ``identification.mcap.count_reversals`` (its docstring)."""
    out, direction, extreme = [], 0, x[0]
    for i, v in enumerate(x.tolist()):
        if direction >= 0 and v > extreme:
            extreme = v
            if direction == 0 and v - x[0] > h:
                direction = 1
        elif direction <= 0 and v < extreme:
            extreme = v
            if direction == 0 and x[0] - v > h:
                direction = -1
        if direction == 1 and extreme - v > h:
            out.append(i)
            direction, extreme = -1, v
        elif direction == -1 and v - extreme > h:
            out.append(i)
            direction, extreme = 1, v
    return out


def test_count_reversals_and_the_blocked_product_equal_the_loops_bit_for_bit():
    from identification.mcap import count_reversals
    from identification import structure

    rng = np.random.default_rng(5)
    for t in range(30):  # quantised walks (one-count chatter, dwells, long branches) and hysteresis 0 ... 3 counts
        x = _walk(t, int(rng.integers(1, 6000)))
        h = float(rng.choice([0.0, 61e-12, 1.5 * 61e-12, 3 * 61e-12]))
        n, idx = count_reversals(x, h)
        assert n == idx.size and idx.tolist() == _reversals_loop(x, h)
    J, B = rng.normal(size=(9000, 5)), rng.normal(size=(5, 11))
    assert np.array_equal(structure.tall_matmul(J, B), J @ B)  # the blocked product: the same bits as one call


def test_one_compiled_lm_for_warm_starts_and_other_masks():
    opts = FitOptions()
    a = compiled_lm(DAHL, opts)
    assert compiled_lm(DAHL, dataclasses.replace(opts, starts=1)) is a  # fit_logs(start_from=...)
    assert compiled_lm(DAHL, dataclasses.replace(opts, fit=("sigma", "f_c"), fixed=(("mass", 1.8),), verbose=True)) is a
    assert compiled_lm(DAHL, dataclasses.replace(opts, max_iter=7)) is not a  # what the iteration reads


def _prep(seed: int, n: int = 6000, sigma: float = 8e6):
    from niasa_jax.studies.logsim import simulate_log

    d = simulate_log(8, seed, sigma=sigma, force_noise_std=0.01)
    sl = slice(0, n)
    return M.prepare(d["t"][sl], d["position"][sl], d["force"][sl], quantum_m=61e-12, sample_rate_hz=8000.0)


@pytest.mark.slow
def test_equal_length_logs_and_warm_starts_compile_once():
    """Two logs of one length (other σ, other branch count) and a warm-started refit run the program
    the first fit compiled; the batch's results equal each log fitted alone (a start is fitted alone
    either way)."""
    from identification.fit import fit_logs

    with jax.enable_x64(True):
        p1, p2 = _prep(1), _prep(2, sigma=5e6)
        assert p1.traj.branch_dx.shape == p2.traj.branch_dx.shape
        opts = FitOptions(max_iter=123)  # a program no other test compiled
        (r1,) = fit_logs([p1], opts)
        assert r1.compile_seconds > 0
        (r2,) = fit_logs([p2], opts)
        both = fit_logs([p1, p2], opts)
        again = fit_logs([p2], opts, start_from=[r2.params])
        assert r2.compile_seconds == both[0].compile_seconds == again[0].compile_seconds == 0.0
        for a, b in zip((r1, r2), both):
            assert np.array_equal(a.params, b.params) and a.objective == b.objective


def test_natural_params_equal_the_op_by_op_parameter_map_bit_for_bit():
    """fit.natural_params (the host map with XLA's exp in one program) against to_params evaluated op
    by op in JAX, as the fit's result was formed: equal bit for bit, fixed entries included."""
    from identification.fit import Scale, natural_params, to_params

    rng = np.random.default_rng(4)
    for trial in range(40):
        theta = rng.normal(0.0, 3.0, 5) * (10.0 ** rng.integers(-3, 2))
        scale = Scale(*(np.float64(v) for v in rng.uniform(1e-3, 1e7, 8)))
        mask = rng.uniform(size=5) < 0.8
        fixed = rng.normal(size=5)
        ref = np.asarray(jnp.stack(to_params(jnp.asarray(theta), Scale(*(jnp.asarray(x) for x in scale)), jnp.asarray(mask),
                                             jnp.asarray(fixed))))
        np.testing.assert_array_equal(natural_params(theta, scale, mask, fixed), ref, err_msg=str(trial))


def test_prepare_with_a_memo_equals_prepare_without_it_bit_for_bit():
    """prepare's memo (the low-passed position at the derivative cutoff kept across one log's
    prepares): the first drive, a wider drive and the first again, and a probe's other cutoff, each
    equal to a prepare without the memo in every array."""
    import os

    from identification.api import prepare_log
    from identification.mcap.read import load_log

    log = load_log(os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "data", "example.mcap"))
    fc = 0.15 * log.sample_rate_hz
    memo: dict = {}
    for c, d in ((fc, fc), (fc, 1.5 * fc), (fc * 4 / 3, fc * 2), (fc, fc)):
        got, ref = prepare_log(log, cutoff_hz=c, drive_cutoff_hz=d, memo=memo), prepare_log(log, cutoff_hz=c, drive_cutoff_hz=d)
        for name in got.traj._fields:
            a, b = getattr(got.traj, name), getattr(ref.traj, name)
            assert (a is None and b is None) or np.array_equal(np.asarray(a), np.asarray(b)), (c, d, name)
        assert np.array_equal(got.drive, ref.drive) and np.array_equal(got.blocks, ref.blocks)
    assert len(memo) == 1  # the first derivative cutoff's only
