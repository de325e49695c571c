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


# ------------------------------------------------------------------------------------------------
# effects of real machines (issue 21): the same solve_ivp reference, and closed forms


def _level(p, v):
    """The Dahl level L(v) of the module docstring: F_C+ or F_C- by the sign of v, times g(v)."""
    fcn = p["f_c_negative"] if p["f_c_negative"] > 0 else p["f_c"]
    base = p["f_c"] if v >= 0 else fcn
    return base * (1.0 + (p["stribeck_ratio"] - 1.0) * math.exp(-((v / p["stribeck_v_s"]) ** 2)))


def _dahl_levels_rhs(p, v, z):
    (F,) = z
    if v == 0:
        return F, [0.0]
    s = math.copysign(1.0, v)
    return F, [p["sigma"] * v * (1.0 - s * F / _level(p, v))]  # dF/dx = σ(1 − F/(s L)), i = 1


def _ivp_two_mass_period(law, xp, state, u, dist, p, T, n_sub, act_lag):
    """The compliant drive's closed loop between samples by DOP853: y = [x, v, x_m, v_m, F, f_a]."""
    x, v, fz, fa, xm, vm = state
    k, c, beta = p["transmission_stiffness"], p["transmission_damping"], 0.5 * p["backlash"]

    def f(t, y):
        x_, v_, xm_, vm_, F, fa_ = y
        d = xm_ - x_
        gap = max(abs(d) - beta, 0.0)
        ft = k * math.copysign(gap, d) + (c * (vm_ - v_) if gap > 0 else 0.0)
        force = fa_ if act_lag else u
        _, (dF,) = _dahl_levels_rhs(p, v_, (F,))
        return [v_, (ft - F - p["viscous"] * v_) / p["mass"], vm_, (force + dist - ft) / p["motor_mass"], dF,
                (u - fa_) / act_lag if act_lag else 0.0]

    sol = solve_ivp(f, (0.0, T), [x, v, xm, vm, fz, fa], method="DOP853", rtol=1e-12, atol=[1e-16, 1e-13, 1e-16, 1e-13, 1e-13, 1e-13])
    y = sol.y[:, -1]
    return y[0], y[1], y[4], y[5], y[2], y[3]


EFFECTS = {
    "asymmetric": dict(f_c_negative=0.9),
    "stribeck": dict(stribeck_ratio=1.5, stribeck_v_s=2e-3),
    "compliant_motor_encoder": dict(transmission_stiffness=5e7, transmission_damping=300.0, motor_mass=0.6, mass=1.2,
                                    encoder_side="motor"),
    "load_cell": dict(transmission_stiffness=2e8, transmission_damping=300.0, motor_mass=0.6, mass=1.2, load_cell=True,
                      force_timing="sampled"),
}
BACKLASH = dict(transmission_stiffness=2e8, transmission_damping=300.0, motor_mass=0.6, mass=1.2, backlash=100e-9,
                encoder_side="motor", load_cell=True, force_timing="sampled")


@pytest.mark.parametrize("kind", list(EFFECTS))
def test_effects_agree_with_solve_ivp(kind):
    tr = S.Truth(substeps=32, encoder=0.0, **EFFECTS[kind])
    sch = _short_schedule()
    ours = S.simulate(tr, sch, 1)
    compliant = tr.transmission_stiffness > 0
    ivp = S.simulate(tr, sch, 1, plant_period=_ivp_two_mass_period if compliant else _ivp_period(_dahl_levels_rhs, 1))
    x, xr = ours["true_position"] - tr.x0, ivp["true_position"] - tr.x0
    assert np.max(np.abs(x)) > 30e-6  # the moves happened
    tol = 5e-12
    assert np.max(np.abs(x - xr)) < tol, np.max(np.abs(x - xr))
    if compliant:
        xm, xmr = ours["motor_position"] - tr.x0, ivp["motor_position"] - tr.x0
        assert np.max(np.abs(xm - xmr)) < tol, np.max(np.abs(xm - xmr))
        assert np.max(np.abs(xm - x)) > 1e-8  # the spring did deflect
    assert np.max(np.abs(ours["friction_force"] - ivp["friction_force"])) < 2e-5
    assert np.max(np.abs(ours["force"] - ivp["force"])) < 2e-5


def test_backlash_open_loop_agrees_with_solve_ivp():
    """Lost motion, open loop (a closed loop hunting in the gap is too sensitive to compare
    trajectories: 1e-15 m differences at a contact grow to tens of nm): a motor force of +3 N then
    −3 N, from the middle of a 100 nm gap; RK4 of the compliant drive against DOP853, period by
    period, through the contacts (the contact damping switches on there, which RK4 steps across)."""
    tr = S.Truth(**{**BACKLASH, "load_cell": False})
    p = {f: getattr(tr, f) for f in ("viscous", "transmission_stiffness", "transmission_damping", "motor_mass", "mass", "backlash",
                                      "sigma", "f_c", "f_c_negative", "stribeck_ratio", "stribeck_v_s")}
    p.update(minv=1 / tr.mass, mminv=1 / tr.motor_mass, half_gap=0.5 * tr.backlash)
    law = S.DahlLaw(tr.sigma, tr.f_c, 1.0, S.SCALAR)
    T = 1 / 8000

    def run(n_sub):
        a = b = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        gaps, worst = [], 0.0
        for k in range(120):
            u = 3.0 if k < 60 else -3.0
            a = S.rk4_two_mass_period(law, S.SCALAR, a, u, 0.0, p, T, n_sub, 0.0)
            b = _ivp_two_mass_period(law, S.SCALAR, b, u, 0.0, p, T, n_sub, 0.0)
            worst = max(worst, abs(a[0] - b[0]), abs(a[4] - b[4]))
            gaps.append(a[4] - a[0])
        return a, gaps, worst

    a, gaps, worst = run(64)
    assert max(gaps) > 0.5 * tr.backlash and min(gaps) < -0.5 * tr.backlash  # both contacts were made
    assert abs(a[0]) > 50e-6  # the load moved
    # measured 0.47 nm on 58 um of travel at 64 substeps: the contacts make RK4 first order, so
    # 4x the substeps cut it ~4x (0.13 nm), which the reference's own error could not do
    assert worst < 1e-9, worst
    assert run(256)[2] < 0.4 * worst


def test_asymmetric_and_stribeck_levels_closed_forms():
    """The Dahl law's levels: sliding ends at +F_C+ and −F_C−; the slope just after a reversal from
    −F_C− is σ(1 + F_C−/F_C+); at a constant speed the level is F_C(1 + (F_S/F_C − 1)e^{−(v/v_s)²})."""
    sigma, fp, fn = 8e6, 0.62, 0.9
    law = S.DahlLaw(sigma, fp, 1.0, S.SCALAR, f_c_negative=fn)
    assert law.force(0.0, 1e-3, 0.0) == pytest.approx(fp, rel=1e-12)
    assert law.force(0.0, -1e-3, 0.0) == pytest.approx(-fn, rel=1e-12)
    d = 1e-12
    assert (law.force(-fn, d, 0.0) + fn) / d == pytest.approx(sigma * (1 + fn / fp), rel=1e-5)
    assert (law.force(fp, -d, 0.0) - fp) / -d == pytest.approx(sigma * (1 + fp / fn), rel=1e-5)
    st = S.DahlLaw(sigma, fp, 1.0, np, stribeck_ratio=1.5, stribeck_v_s=2e-3)
    for v in (0.0, 1e-3, 2e-3, 1e-2):
        assert st.force(np.float64(0.0), 1e-3, v) == pytest.approx(fp * (1 + 0.5 * math.exp(-((v / 2e-3) ** 2))), rel=1e-12)
        assert st.force(np.float64(0.0), -1e-3, v) == pytest.approx(-fp * (1 + 0.5 * math.exp(-((v / 2e-3) ** 2))), rel=1e-12)
    # the closed loop: at the end of a long move the friction sits at the level of its direction
    rows = [(0.002, 0.0, 200e-6, 0.02), (0.05, 200e-6, -200e-6, 0.02)]
    res = S.simulate(S.Truth(substeps=32, f_c_negative=fn), S._schedule(rows, 0.09), 1)
    t = res["t"]
    assert res["friction_force"][np.searchsorted(t, 0.02)] == pytest.approx(fp, rel=1e-6)
    assert res["friction_force"][np.searchsorted(t, 0.068)] == pytest.approx(-fn, rel=1e-6)


def test_load_cell_logs_the_transmission_force_and_its_own_noise():
    """Without noise the logged force is F_t(t_k) (+ offset) exactly, F_t = k dz(x_m − x) + c(ẋ_m − ẋ) in
    contact and 0 inside the gap; the cell's noise is its own stream with the stated std."""
    kw = BACKLASH
    sch = S.settle_and_dwell(np.random.default_rng(2), n_moves=2, dwell_s=0.02)
    clean = S.simulate(S.Truth(substeps=32, force_offset=0.05, **kw), sch, 4)
    d = clean["motor_position"] - clean["true_position"]
    beta = 0.5 * kw["backlash"]
    gap = np.maximum(np.abs(d) - beta, 0.0)
    ft = kw["transmission_stiffness"] * np.copysign(gap, d) + kw["transmission_damping"] * (clean["motor_velocity"] - clean["velocity"]) * (gap > 0)
    # F_t recomputed from the absolute positions (x0 = 5 cm: 7e-18 m resolution, x k = 2e8 N/m)
    np.testing.assert_allclose(clean["force"], ft + 0.05, rtol=0, atol=1e-8)
    assert np.any(gap == 0) and np.all(clean["force"][gap == 0] == 0.05)  # the gap: no force passes
    assert np.max(np.abs(d)) > beta  # and contact was made
    assert clean["metadata"]["stage"]["force_timing"] == "sampled"
    assert clean["metadata"]["stage"]["moving_mass_kg"] == str(kw["mass"])  # the cell sees the load only
    noisy = S.simulate(S.Truth(substeps=32, force_offset=0.05, load_cell_noise_std=0.02, **kw), sch, 4)
    e = noisy["force"] - clean["force"]  # the same plant (the cell does not act on it): its noise alone
    np.testing.assert_array_equal(noisy["true_position"], clean["true_position"])
    assert np.std(e) == pytest.approx(0.02, rel=0.05) and abs(np.mean(e)) < 4 * 0.02 / math.sqrt(e.size)


def test_two_mass_free_oscillation_closed_form():
    """No friction, no force, a deflected spring: momentum is conserved and the relative motion
    oscillates at ω = √(k(1/m_m + 1/m)) (RK4 of the compliant drive, one servo period at a time)."""
    k, mm, ml = 5e7, 0.6, 1.2
    p = {"minv": 1 / ml, "mminv": 1 / mm, "viscous": 0.0, "transmission_stiffness": k, "transmission_damping": 0.0, "half_gap": 0.0}
    law = S.DahlLaw(1e-6, 1e-12, 1.0, S.SCALAR)  # friction of 1e-12 N: none
    state = (0.0, 0.0, 0.0, 0.0, 1e-6, 0.0)
    T, n = 1 / 8000, 400
    rel, mom = [], []
    for _ in range(n):
        state = S.rk4_two_mass_period(law, S.SCALAR, state, 0.0, 0.0, p, T, 32, 0.0)
        rel.append(state[4] - state[0])
        mom.append(mm * state[5] + ml * state[1])
    rel = np.array(rel)
    assert np.max(np.abs(mom)) < 1e-12
    w = math.sqrt(k * (1 / mm + 1 / ml))
    tk = T * np.arange(1, n + 1)
    # RK4's phase error, (ωh)^5/120 per substep at ωh = 0.044: 1.7e-5 rad over 12,800 substeps, 17 pm on 1 um
    np.testing.assert_allclose(rel, 1e-6 * np.cos(w * tk), rtol=0, atol=3e-11)
