"""The hand-vectorised roofline kernel (benchmarks/roofline_kernel.py, Numba) against the engine.

Held to the bounds the independent NumPy reference is held to (tests/test_montecarlo.py): with an
ideal encoder final positions within 1e-15 m and identical settling samples; with the 61 pm encoder,
where one last-bit difference of exp or sin can flip a count, final positions within two counts on
90 % of trials (the NumPy reference itself has some trials 2-3 counts away over a few hundred:
the dynamics amplify a last-bit difference into a different count), settling samples equal in at
least 75 % and a median difference below 1 ms; the test applies these bounds to both.
Runs when the ``bench`` extra (Numba) is installed, skipped otherwise.
"""

import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("numba")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import roofline_kernel as rk  # noqa: E402
from niasa_jax.config import load_config  # noqa: E402
from niasa_jax.engine.batch import build_study, run_trials, sample_params  # noqa: E402
from niasa_jax.engine.reference_numpy import simulate_numpy  # noqa: E402

N = 256
Q = 61e-12


@pytest.mark.parametrize("controller", ["pid", "niasa"])
def test_kernel_agrees_with_the_engine_like_the_numpy_reference(controller):
    for q in (0.0, Q):
        cfg = load_config(overrides={"sim": {"record_s": 0.4}, "stage": {"encoder_resolution_m": q}})
        tol = np.asarray(cfg["sim"]["tolerances_nm"], dtype=float) * 1e-9  # all six bands
        study, dyn = build_study(cfg, controller)
        idx = np.arange(N)
        eng = run_trials(study, dyn, tol, 11, idx)
        p, _ = sample_params(study, dyn, 11, idx)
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
                within = np.mean(np.abs(got["final_position"] - eng["final_position"]) < 2 * Q)
                same = np.mean(got["settle_index"] == eng["settle_index"])
                median_ms = np.median(np.abs(got["settle_index"] - eng["settle_index"]) / 8.0)
                assert within >= 0.9 and same >= 0.75 and median_ms < 1.0, (name, within, same, median_ms)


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
