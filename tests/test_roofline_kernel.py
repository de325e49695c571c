"""The hand-vectorised roofline kernel (benchmarks/roofline_kernel.py, Numba) against the engine.

Held to the bounds the independent NumPy reference is held to (tests/test_montecarlo.py): with an
ideal encoder final positions within 1e-15 m and identical settling samples; with the 61 pm encoder,
where one last-bit difference of exp or sin can flip a count, final positions within two counts on
90 % of trials (the NumPy reference itself has some trials 2-3 counts away over a few hundred:
the dynamics amplify a last-bit difference into a different count), settling samples equal in at
least 97 % (measured 99.0-100 % for both, seeds 11-13, 256 trials, both controllers) and a mean
difference below 0.05 ms (measured at most 0.005 ms); the test applies these bounds to both.

The compiled kernel needs Numba (the ``bench`` extra); without it those tests are skipped (``-ra``
lists the skip) and the same kernel code runs uncompiled on 4 trials
(:func:`test_uncompiled_kernel_agrees_with_the_engine`, always run), so the kernel's logic is
checked wherever the ``test`` extra alone is installed.
"""

import functools
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import roofline_kernel as rk  # noqa: E402
from niasa_jax.config import load_config  # noqa: E402
from niasa_jax.engine.batch import build_study, run_trials, sample_params  # noqa: E402
from niasa_jax.engine.reference_numpy import simulate_numpy  # noqa: E402

needs_numba = pytest.mark.skipif(not rk.HAVE_NUMBA, reason="compiled roofline kernel: Numba is in the bench extra only "
                                 "(the uncompiled kernel's agreement test ran)")
N = 256 if rk.HAVE_NUMBA else 4  # engine trials: without Numba only the uncompiled kernel's 4 are compared
Q = 61e-12


def _statistical_bounds(got, eng, name):
    within = np.mean(np.abs(got["final_position"] - eng["final_position"]) < 2 * Q)
    same = np.mean(got["settle_index"] == eng["settle_index"])
    mean_ms = np.mean(np.abs(got["settle_index"] - eng["settle_index"]) / 8.0)
    assert within >= 0.9 and same >= 0.97 and mean_ms < 0.05, (name, within, same, mean_ms)


@functools.lru_cache(maxsize=None)
def _engine_run(controller, q):
    """The engine on N trials of a 0.4 s record (seed 11), with the study and the sampled parameters
    (the first trials do not depend on N: trial i draws from fold_in(key(seed), i)):
    shared by the compiled and the uncompiled kernel's tests (one engine compilation)."""
    cfg = load_config(overrides={"sim": {"record_s": 0.4}, "stage": {"encoder_resolution_m": q}})
    tol = np.asarray(cfg["sim"]["tolerances_nm"], dtype=float) * 1e-9  # all six bands
    study, dyn = build_study(cfg, controller)
    idx = np.arange(N)
    eng = run_trials(study, dyn, tol, 11, idx)
    p, _ = sample_params(study, dyn, 11, idx)
    return study, tol, eng, p


@pytest.mark.parametrize("controller", ["pid", "niasa"])
def test_uncompiled_kernel_agrees_with_the_engine(controller):
    """The kernel's own code run as plain Python (no Numba, no FMA) on the first 4 of the engine's
    trials: ideal encoder to rounding level, 61 pm encoder within two counts and the same settling
    samples (measured: all equal, positions within 0.3 counts)."""
    n = 4
    for q in (0.0, Q):
        study, tol, eng_all, p_all = _engine_run(controller, q)
        eng = {k: v[:n] for k, v in eng_all.items()}
        p = jax.tree.map(lambda a: a[:n] if np.ndim(a) and np.shape(a)[0] == N else a, p_all)
        ker = rk.simulate_kernel(p, tol, study.n_steps, study.substeps, controller, lanes=n, python=True)
        assert ker["settle_index"].shape == (n, len(tol))
        assert np.mean(eng["settle_index"] < study.n_steps) > 0.6  # most bands reached: settling is compared
        if q == 0.0:
            np.testing.assert_allclose(ker["final_position"], eng["final_position"], rtol=0, atol=1e-15)
            np.testing.assert_array_equal(ker["settle_index"], eng["settle_index"])
            np.testing.assert_allclose(ker["final_error"], eng["final_error"], rtol=0, atol=1e-15)
            np.testing.assert_allclose(ker["peak_overshoot"], eng["peak_overshoot"], rtol=0, atol=1e-15)
            np.testing.assert_array_equal(ker["reversals"], eng["reversals"])
        else:
            assert np.max(np.abs(ker["final_position"] - eng["final_position"])) < 2 * Q
            # 24 (trial, band) pairs: at most 2 may differ by a flipped count (see the module docstring)
            assert np.mean(ker["settle_index"] == eng["settle_index"]) >= 0.9


@needs_numba
@pytest.mark.parametrize("controller", ["pid", "niasa"])
def test_kernel_agrees_with_the_engine_like_the_numpy_reference(controller):
    for q in (0.0, Q):
        study, tol, eng, p = _engine_run(controller, q)
        ker = rk.simulate_kernel(p, tol, study.n_steps, study.substeps, controller)
        if q == 0.0:
            np.testing.assert_allclose(ker["final_position"], eng["final_position"], rtol=0, atol=1e-15)
            np.testing.assert_array_equal(ker["settle_index"], eng["settle_index"])
            np.testing.assert_allclose(ker["final_error"], eng["final_error"], rtol=0, atol=1e-15)
            np.testing.assert_allclose(ker["peak_overshoot"], eng["peak_overshoot"], rtol=0, atol=1e-15)
            np.testing.assert_array_equal(ker["reversals"], eng["reversals"])
        else:  # the same statistical bounds for the kernel and for the NumPy reference, on the same trials
            ref = simulate_numpy(p, tol, study.n_steps, study.substeps, controller)
            for name, got in (("kernel", ker), ("numpy", ref)):
                _statistical_bounds(got, eng, name)


@needs_numba
def test_kernel_float32_runs_and_settles_like_float64():
    """The float32 kernel (the roofline's float32 column) simulates the same trials: per band, the paired
    float32 − float64 difference of the mean settling time within 3 standard errors (the statistical
    criterion float32 is held to, tests/test_fleet.py)."""
    cfg = load_config(overrides={"sim": {"record_s": 0.4}})
    tol = np.asarray(cfg["sim"]["tolerances_nm"], dtype=float) * 1e-9
    study, dyn = build_study(cfg, "niasa")
    p, _ = sample_params(study, dyn, 3, np.arange(N))
    r64 = rk.simulate_kernel(p, tol, study.n_steps, study.substeps, "niasa")
    r32 = rk.simulate_kernel(p, tol, study.n_steps, study.substeps, "niasa", dtype=np.float32)
    settled = (r64["settle_index"] < study.n_steps) & (r32["settle_index"] < study.n_steps)
    for j in range(len(tol)):
        ok = settled[:, j]
        assert ok.mean() > 0.9
        d = (r32["settle_index"][ok, j] - r64["settle_index"][ok, j]).astype(float)
        se = d.std(ddof=1) / np.sqrt(ok.sum())
        assert abs(d.mean()) <= 3 * se if se > 0 else d.mean() == 0, (j, d.mean(), se)


def test_op_count_follows_the_kernel_structure():
    """Counted on the kernel's own code: one exp per plant substep (+1 for NIASA's model), and each
    extra substep or band adds the same number of operations."""
    base = {c: rk.count_ops(c) for c in ("pid", "niasa")}
    assert base["pid"]["exp"] == 4 and base["niasa"]["exp"] == 5
    more = rk.count_ops("niasa", substeps=6)
    per_substep = (more["flops"] - base["niasa"]["flops"]) / 2
    assert more["exp"] == 7 and per_substep == rk.count_ops("niasa", substeps=5)["flops"] - base["niasa"]["flops"]
    bands = rk.count_ops("niasa", n_bands=7)
    assert bands["compare"] - base["niasa"]["compare"] == 1 and bands["flops"] == base["niasa"]["flops"]
    # the exp: 13 Horner steps (26 flops), the range reduction (5) and the scaling by 2^n (1)
    assert base["niasa"]["flops_per_exp"] == 32
