"""The independent log simulator (tests/independent_sim.py) is a trustworthy truth: its RK4 plant
with exact friction updates agrees with a fine-tolerance ``scipy.integrate.solve_ivp`` of the same
closed loop between samples, for each friction law and both force timings."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

import independent_sim as S


def _short_schedule():
    # a 40 um move, a 25 um move back (a reversal from sliding), and a 300 nm move (pre-rolling)
    rows = [(0.002, 0.0, 40e-6, 0.012), (0.03, 40e-6, -25e-6, 0.010), (0.055, 15e-6, 300e-9, 0.004)]
    return S._schedule(rows, 0.075)


def _ivp_period(rhs_friction, n_state):
    """A plant_period for S.simulate integrating [x, v, friction state..., actuator force] with
    DOP853 at rtol 1e-12 over the servo period, the motor force constant (ZOH) or lagged."""

    def period(law, xp, state, u, dist, p, T, n_sub, act_lag):
        x, v, fz, fa = state
        z0 = list(fz) if isinstance(fz, tuple) else [fz]

        def f(t, y):
            x_, v_, *z, fa_ = y
            force = fa_ if act_lag else u
            fr, dz = rhs_friction(p, v_, z)
            return [v_, (force + dist - fr - p["viscous"] * v_) / p["mass"], *dz, (u - fa_) / act_lag if act_lag else 0.0]

        sol = solve_ivp(f, (0.0, T), [x, v, *z0, fa], method="DOP853", rtol=1e-12, atol=[1e-16, 1e-13] + [1e-13] * n_state + [1e-13])
        y = sol.y[:, -1]
        z = tuple(y[2:2 + n_state])
        return y[0], y[1], (z if n_state > 1 else z[0]), y[-1]

    return period


def _dahl_rhs(p, v, z):
    (F,) = z
    s = math.copysign(1.0, v) if v != 0 else 0.0
    y = max(1.0 - s * F / p["f_c"], 0.0)
    dFdt = p["sigma"] * v * y ** p["shape"]  # dF/dt = (dF/dx) v, eq. 2
    return F, [dFdt]


def _lugre_rhs(p, v, z):
    (zz, _) = z
    g = p["f_c"] + (p["f_c"] * p["lugre_stribeck_ratio"] - p["f_c"]) * math.exp(-((v / p["lugre_v_s"]) ** 2))
    zdot = v - p["sigma"] * abs(v) * zz / g
    F = p["sigma"] * zz + p["lugre_sigma1"] * zdot + p["lugre_sigma2"] * v
    return F, [zdot, 0.0]


@pytest.mark.parametrize("kind", ["dahl", "dahl_shape", "lugre", "sampled"])
def test_agrees_with_solve_ivp(kind):
    truth = dict(friction="dahl", substeps=32, encoder=0.0)
    rhs, n_state = _dahl_rhs, 1
    if kind == "dahl_shape":
        truth["shape"] = 2.0
    elif kind == "lugre":
        truth.update(friction="lugre", sigma=4e6, lugre_sigma1=200.0)
        rhs, n_state = _lugre_rhs, 2
    elif kind == "sampled":
        truth.update(force_timing="sampled", actuator_tau_s=1.0 / 8000)
    tr = S.Truth(**truth)
    sch = _short_schedule()
    ours = S.simulate(tr, sch, 1)
    if kind == "lugre":
        # the LuGre force depends on the state and on v; the ivp state carries z only (the second
        # slot is a dummy): rebuild (z, F) after each period for the comparison of friction force
        ivp = S.simulate(tr, sch, 1, plant_period=_lugre_period())
    else:
        ivp = S.simulate(tr, sch, 1, plant_period=_ivp_period(rhs, n_state))
    x, xr = ours["true_position"] - tr.x0, ivp["true_position"] - tr.x0
    assert np.max(np.abs(x)) > 30e-6  # the moves happened
    # positions agree to a few picometres on a 40 um move; forces to micronewtons
    assert np.max(np.abs(x - xr)) < 5e-12, np.max(np.abs(x - xr))
    assert np.max(np.abs(ours["force"] - ivp["force"])) < 2e-5
    assert np.max(np.abs(ours["friction_force"] - ivp["friction_force"])) < 2e-5 * tr.f_c / 0.62


def _lugre_period():
    base = _ivp_period(_lugre_rhs, 2)

    def period(law, xp, state, u, dist, p, T, n_sub, act_lag):
        x, v, (z, _), fa = base(law, xp, state, u, dist, p, T, n_sub, act_lag)
        F, _ = _lugre_rhs(p, v, (z, 0.0))
        return x, v, (z, F), fa

    return period


def test_maxwell_slip_elements_and_virgin_curve():
    k, f = S.maxwell_elements(8e6, 0.62, 8)
    assert k.sum() == pytest.approx(8e6) and f.sum() == pytest.approx(0.62) and np.all(np.diff(f / k) > 0)
    law = S.MaxwellLaw(8e6, 0.62, 8, batch=1)  # the NumPy path; the one-trial path is checked below
    z = law.init(1)
    # virgin curve: initial slope sigma, saturation at F_C, piecewise linear in between
    assert law.force(z, 1e-12) == pytest.approx(8e6 * 1e-12)
    assert law.force(z, 1e-3) == pytest.approx(0.62)
    # a reversal from saturation: the curve back has twice the virgin displacement scale (Masing)
    zs = law.advance(z, 1e-3, 0.0, 0.0)
    d = f / k
    for dd in d:
        assert law.force(zs, -2 * dd) == pytest.approx(0.62 - 2 * law.force(z, dd), rel=1e-9)
    one = S.MaxwellLaw(8e6, 0.62, 8, None)  # Python floats for a single trial: the same law
    z1 = one.advance(one.init(None), 1e-3, 0.0, 0.0)
    for dd in np.concatenate([d, -d, -2 * d]):
        assert one.force(z1, dd) == pytest.approx(float(law.force(zs, dd)[0]), rel=1e-12, abs=1e-15)


def test_encoder_and_pid_by_hand():
    """Three servo samples recomputed by hand: encoder rounding of the absolute position, the PID
    of the module docstring, the logged force = command + offset + noise."""
    tr = S.Truth(force_offset=0.05, substeps=32)
    rows = [(0.0, 0.0, 1e-6, 0.001)]
    res = S.simulate(tr, S._schedule(rows, 0.0005), 3)
    T = 1 / 8000
    q = 61e-12
    integral, prev = 0.0, 0.0
    for k in range(3):
        meas = q * round(res["true_position"][k] / q)
        assert res["position"][k] == meas
        e = res["command"][k] - meas
        integral += T * tr.ki * e
        u = tr.kp * e + tr.kd / T * (e - prev) + integral
        prev = e
        assert res["force"][k] == pytest.approx(u + 0.05, rel=1e-12, abs=1e-15)


def test_batch_equals_single_trials():
    rng = np.random.default_rng(0)
    schs = [S.settle_and_dwell(rng, n_moves=1, dwell_s=0.01), S.micro_moves(rng, n_moves=2, dwell_s=0.01)]
    truths = [S.Truth(substeps=32, force_noise_std=0.01), S.Truth(sigma=16e6, mass=1.2, substeps=32, disturbance_std=0.005,
                                                                   disturbance_tau_s=1e-3, viscous=3.0)]
    batch = S.simulate(truths, schs, [5, 6])
    for i in range(2):
        one = S.simulate(truths[i], schs[i], [5, 6][i])
        bi = S.trial(batch, i)
        assert bi["t"].size == one["t"].size
        np.testing.assert_allclose(bi["true_position"], one["true_position"], rtol=0, atol=1e-15)
        np.testing.assert_array_equal(bi["position"], one["position"])
        np.testing.assert_allclose(bi["force"], one["force"], rtol=1e-12, atol=1e-12)


def test_dahl_law_batch_mixing_unit_and_other_shapes_equals_each_alone():
    """A batch with i = 1 and i = 2 trials (the power law divides by 1 - i): each trial's force is its
    own law's, with no warning (the model-choice benchmark once got a broken i = 1 log this way)."""
    import warnings

    mixed = S.DahlLaw(np.array([8e6, 8e6, 5e6]), np.array([0.62, 0.62, 0.5]), np.array([1.0, 2.0, 0.5]), np)
    F, d = np.array([0.1, -0.3, 0.2]), np.array([3e-8, 5e-8, -2e-8])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        got = mixed.force(F, d)
    for j, (s, f, i) in enumerate(((8e6, 0.62, 1.0), (8e6, 0.62, 2.0), (5e6, 0.5, 0.5))):
        assert got[j] == pytest.approx(S.DahlLaw(s, f, i, np).force(F[j], d[j]), rel=1e-12)
