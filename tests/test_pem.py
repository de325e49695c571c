"""The prediction-error (Kalman) fit (identification/pem.py).

(a) On a linear plant (a mass on a spring: a friction model whose force is σ times the
    displacement, defined here) the extended Kalman predictor is the exact Kalman filter, so its
    negative log-likelihood must equal the dense Gaussian one of the log, written here from the
    equations: the joint covariance of y under the linear state-space model (velocity-Verlet
    substeps of m ẍ = u − u_0 − n − F − b ẋ, F' = F + σ Δx; y = x/q + e).
(b) On an independent-simulator log at 1 kHz with 0.05 N of logged-force noise the fit recovers σ
    and F_C within its 95 % intervals and the slow-log targets (slow).
(c) The innovation tests' size: white Gaussian innovations pass at the stated rate, and a
    residual that follows the displacement since reversal is refused.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from identification import pem

jax.config.update("jax_enable_x64", True)


class SpringParams(NamedTuple):
    sigma: jax.Array
    f_c: jax.Array


class SpringState(NamedTuple):
    force: jax.Array


@dataclasses.dataclass(frozen=True)
class Spring:
    """A linear spring as a friction model: F' = F + σ Δx (f_c unused)."""

    name: str = "spring"

    @staticmethod
    def params(sigma, f_c):
        return SpringParams(jnp.asarray(sigma), jnp.asarray(f_c))

    def init(self, params, force0):
        return SpringState(jnp.asarray(force0))

    def update(self, params, state, dx, dt):
        return SpringState(state.force + params.sigma * dx)

    def force(self, params, state):
        return state.force


def _substep_np(z, ui, sigma, m, b, h):
    """One velocity-Verlet substep of the linear plant, z = (x [m], v [m/s], F [N])."""
    x, v, F = z
    k = 0.5 * h / m
    v_half = v + k * (ui - F - b * v)
    x1 = x + h * v_half
    F1 = F + sigma * (x1 - x)
    v1 = (v_half + k * (ui - F1)) / (1.0 + k * b)
    return np.stack([x1, v1, F1])


def _dense_nll(y, u, p, s2, q, fs, substeps, sampled, m0, P0):
    """½ (log det Σ + rᵀ Σ⁻¹ r) of y [counts] under the linear model, from its joint Gaussian law.

    The state is an affine function of ξ = (z0 (3, physical), n_0 … n_{N-1}): propagated exactly
    (the substep is linear, so its action on an affine state is the substep of each column)."""
    sigma, _, m, b, u0 = p
    N = y.size
    h = 1.0 / fs / substeps
    dim = 3 + N
    T = np.diag([q, q * fs, 1.0])  # scaled -> physical
    # state: mean (3,) and coefficients (3, dim) on ξ
    mean = T @ m0[:3]
    coef = np.zeros((3, dim))
    coef[:, :3] = np.eye(3)
    cov_xi = np.zeros((dim, dim))
    cov_xi[:3, :3] = T @ P0[:3, :3] @ T
    cov_xi[3:, 3:] = s2 * np.eye(N)
    mu, L = np.zeros(N), np.zeros((N, dim))
    for k in range(N):
        mu[k] = mean[0] / q
        L[k] = coef[0] / q
        if k == N - 1:
            break
        # the plant got u_k - u0 - n_k (zoh), or that linearly to u_{k+1} - u0 - n_{k+1} (sampled)
        ua_mean, ub_mean = u[k] - u0, u[k + 1] - u0
        ua_coef, ub_coef = np.zeros(dim), np.zeros(dim)
        ua_coef[3 + k] = -1.0
        ub_coef[3 + k + 1] = -1.0
        for i in range(substeps):
            frac = (i + 0.5) / substeps if sampled else 0.0
            ui_mean = ua_mean + frac * (ub_mean - ua_mean)
            ui_coef = ua_coef + frac * (ub_coef - ua_coef)
            new_mean = _substep_np(mean, ui_mean, sigma, m, b, h)
            # the substep is linear and homogeneous in (state, input): applied to every column of ξ's coefficients at once
            mean, coef = new_mean, _substep_np(coef, ui_coef, sigma, m, b, h)
    Sigma = L @ cov_xi @ L.T + np.eye(N) / 12.0
    r = y - mu
    sign, logdet = np.linalg.slogdet(Sigma)
    assert sign > 0
    return 0.5 * (logdet + r @ np.linalg.solve(Sigma, r))


@pytest.mark.parametrize("timing", ["zoh", "sampled"])
def test_linear_plant_nll_is_the_dense_gaussian_likelihood(timing):
    rng = np.random.default_rng(5)
    fs, q, N = 1000.0, 1e-9, 60
    p0 = np.array([2e5, 1.0, 1.8, 3.0, 0.02])  # σ [N/m], (f_c unused), m, b, u0: a 53 Hz mass-spring
    t = np.arange(N) / fs
    u = 0.5 * np.sin(2 * np.pi * 20 * t) + 0.1 * rng.standard_normal(N)
    # any positions: the likelihood identity holds for every y; a smooth response plus quantisation-size scatter
    pos = 1e-6 * np.sin(2 * np.pi * 20 * t + 0.3) + q * rng.uniform(-0.5, 0.5, N)
    m0 = np.array([0.0, 0.4, 0.05, 0.0])
    P0 = np.diag([1.0 / 12.0, 2.0, 0.01, 0.0]) + 0.001 * np.ones((4, 4)) * np.outer([1, 1, 1, 0], [1, 1, 1, 0])
    spec, maps, data = pem.make_problem(pos, u, fs, q, p0, 0.03, force_timing=timing, friction=Spring(), substeps=8, m0=m0, P0=P0)
    y = (pos - pos[0]) / q
    for theta in (np.zeros(6), np.array([0.1, 0.0, -0.05, 0.7, -0.3, 0.5])):
        du = np.asarray(maps.du)
        p = np.array([p0[0] * math.exp(theta[0]), p0[1], p0[2] * math.exp(theta[2]), p0[3] + du[3] * theta[3], p0[4] + du[4] * theta[4]])
        s2 = 0.03**2 * math.exp(theta[5])
        P0s = P0.copy()
        P0s[3, 3] = s2
        want = _dense_nll(y, u, p, s2, q, fs, 8, timing == "sampled", m0, P0s)
        got = float(pem.neg_log_likelihood(spec, maps, jnp.asarray(theta), data))
        assert abs(got - want) <= 1e-9 * abs(want), (timing, theta, got, want)


def test_innovation_checks_have_their_size_and_power():
    rng = np.random.default_rng(11)
    n, reps = 4000, 200
    y = np.cumsum(np.where(rng.random(n) < 0.01, rng.normal(0, 50, n), 0.0))  # a stepping encoder
    passed = 0
    for _ in range(reps):
        passed += pem.ljung_box(rng.standard_normal(n), pem.WHITENESS_LAGS)[1] >= pem.CHECK_ALPHA
    # the whiteness test's size is 1 %: 200 white draws pass 198 on average; below 190 is a 1e-4 event
    assert passed >= 190
    # a residual that follows the displacement since the last reversal (lost motion) is refused
    disp = pem.displacement_since_reversal(y)
    e = rng.standard_normal(n) + 0.2 * np.concatenate([[0.0], disp[:-1]]) / disp.std()
    chk = pem.innovation_checks(e, np.ones(n), np.ones(n), y)
    assert not chk["cross_displacement_since_reversal"]["passed"]


def test_displacement_since_reversal_against_a_hand_trace():
    y = np.array([0, 1, 2, 3, 2.5, 2, 1, 0, 0.5, 1, 2.5])
    want = np.array([0, 1, 2, 3, -0.5, -1, -2, -3, 0.5, 1, 2.5])
    # the reversal at 3 is confirmed at 1 (more than one count back), the displacement then counts from 3
    got = pem.displacement_since_reversal(y, hysteresis=1.0)
    assert np.allclose(got[[0, 1, 2, 3, 6, 7, 10]], want[[0, 1, 2, 3, 6, 7, 10]])


@pytest.fixture(scope="module")
def noisy_1khz_log(tmp_path_factory):
    """An independent-simulator log at a 1 kHz servo (PID at rate/50), 8 settle-and-dwell moves,
    0.05 N of logged-force noise, written as MCAP."""
    sys.path.insert(0, os.path.dirname(__file__))
    import independent_sim as S

    from identification import write_log

    wn = 2 * math.pi * 1000.0 / 50
    kp = 1.8 * wn**2
    truth = S.Truth(substeps=32, sigma=8e6, f_c=0.62, mass=1.8, servo_rate=1000.0, force_noise_std=0.05,
                    kp=kp, kd=2 * 0.6 * math.sqrt(kp * 1.8), ki=kp / 0.1)
    res = S.simulate(truth, S.settle_and_dwell(np.random.default_rng([3, 7]), n_moves=8), 3)
    path = str(tmp_path_factory.mktemp("pem") / "noisy_1khz.mcap")
    write_log(path, res["t"], res["position"], res["force"], res["command"], metadata=res["metadata"])
    return truth, res, path


@pytest.mark.slow
def test_independent_simulator_1khz_noisy_log_recovers_sigma_and_f_c(noisy_1khz_log):
    truth, res, _ = noisy_1khz_log
    start = np.array([8e6 * 0.85, 0.62 * 1.05, 1.8 * 1.03, 0.0, 0.0])
    spec, maps, data = pem.make_problem(res["position"], res["force"], 1000.0, truth.encoder, start, 0.04)
    r = pem.fit_pem(spec, maps, data)
    assert r.converged
    lo, hi = r.ci95["sigma"]
    assert lo <= 8e6 <= hi and abs(r.params[0] / 8e6 - 1) <= 0.03, (r.params, r.ci95["sigma"])
    lo, hi = r.ci95["f_c"]
    assert lo <= 0.62 <= hi and abs(r.params[1] / 0.62 - 1) <= 0.01, (r.params, r.ci95["f_c"])
    assert abs(r.noise_std_N / 0.05 - 1) <= 0.05
    # the force noise dithers the stage over many counts: the innovations are white as the model says (a 1 % test)
    assert r.checks["whiteness"]["passed"], r.checks


@pytest.mark.slow
def test_identify_method_prediction_error(noisy_1khz_log):
    """``identify(method="prediction_error")``: the Kalman fit's values and verdict replace the
    inverse-dynamics ones; σ and F_C identified exactly where its innovation tests pass and the
    intervals are within the slow-log targets."""
    from identification import identify

    _, _, path = noisy_1khz_log
    doc = identify(path, method="prediction_error").document
    assert doc["method"] == "prediction_error" and "inverse_dynamics" in doc
    ps, blk = doc["parameters"], doc["prediction_error"]
    assert abs(ps["sigma"]["value"] / 8e6 - 1) <= 0.03 and abs(ps["f_c"]["value"] / 0.62 - 1) <= 0.01
    widths_ok = ps["sigma"]["rel_half_width"] <= 0.03 and ps["f_c"]["rel_half_width"] <= 0.01
    assert doc["nominal"]["usable"] == bool(blk["checks"]["passed"] and blk["fit"]["converged"] and widths_ok)


def test_a_wide_interval_does_not_hide_failed_innovation_tests():
    """A parameter refused by two checks says both (EMPS at 1 kHz: sigma's interval too wide AND the
    innovations not white; the reason named only the first)."""
    from identification.pem import verdict_of

    assert verdict_of([]) == {"identified": True}
    v = verdict_of([("interval_width", "95% interval too wide (relative half-width 0.0409 > 0.03)"),
                    ("innovations", "model does not explain the log (whiteness p 0)")])
    assert v["identified"] is False
    assert v["failed_checks"] == ["prediction_error.interval_width", "prediction_error.innovations"]
    assert v["reason"] == ("prediction error: 95% interval too wide (relative half-width 0.0409 > 0.03); "
                           "model does not explain the log (whiteness p 0)")
