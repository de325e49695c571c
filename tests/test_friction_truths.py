"""The friction truths the controller does not assume (issue 12), each against a fine-step reference.

- dahl_position (σ, F_C along the travel) against ``solve_ivp`` of the x-dependent Dahl ODE;
- GMS (Maxwell-slip with a Stribeck curve) against a 1000×-substepped slow loop of its rules, and
  equal to the elastoplastic Maxwell-slip when F_S = F_C;
- LuGre with σ1 = 0, no Stribeck and no viscous term equals Dahl (element and closed loop).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from helpers import trial_params
from niasa_jax.models.control import NIASA
from niasa_jax.models.friction import GMS, Dahl, DahlPosition, LuGre, MaxwellSlip, gms_params, maxwell_slip_like_dahl
from niasa_jax.models.friction.dahl_position import random_profile_params
from niasa_jax.engine.simulate import SimConfig, simulate

SIGMA, FC = 8e6, 0.62


def _profile_np(p, x):
    k = np.asarray(p.wavenumber)
    xs = float(p.sigma) * (1 + float(p.sigma_amplitude) * np.sum(np.asarray(p.sigma_weight) * np.sin(k * x + np.asarray(p.sigma_phase))))
    xf = float(p.f_c) * (1 + float(p.f_c_amplitude) * np.sum(np.asarray(p.f_c_weight) * np.sin(k * x + np.asarray(p.f_c_phase))))
    return xs, xf


def _position_params(seed=3, wavelengths=(0.2e-3, 1e-3), x0=-2e-4):
    return random_profile_params(jax.random.key(seed), SIGMA, FC, sigma_amplitude=0.5, f_c_amplitude=0.3,
                                 wavelength_min=wavelengths[0], wavelength_max=wavelengths[1], n_components=4,
                                 target=0.0731, x0=x0)


def _scipy_position(p, path, f0):
    """dF/dx = σ(x)(1 − s F/F_C(x)) along each monotone segment of ``path`` (LSODA, tight tolerances)."""
    f, out = f0, []
    for a, b in zip(path[:-1], path[1:]):
        s = np.sign(b - a)

        def rhs(x, F):
            sig, fc = _profile_np(p, x)
            return [sig * (1 - s * F[0] / fc)]

        def jac(x, F):
            sig, fc = _profile_np(p, x)
            return [[-s * sig / fc]]

        f = solve_ivp(rhs, (a, b), [f], rtol=1e-12, atol=1e-14, method="LSODA", jac=jac).y[0, -1]
        out.append(f)
    return np.array(out)


def _model_position(p, path, f0, step):
    m = DahlPosition()
    run = jax.jit(lambda st, dxs: jax.lax.scan(lambda c, dx: (m.update(p, c, dx, 1e-4), None), st, dxs)[0])
    st = m.init(p, jnp.asarray(f0))
    out = []
    for a, b in zip(path[:-1], path[1:]):
        n = max(1, int(np.ceil(abs(b - a) / step)))
        st = run(st, jnp.full(n, (b - a) / n))
        out.append(float(st.force))
    assert float(st.position) == pytest.approx(path[-1], abs=1e-12)  # its own sum of increments
    return np.array(out)


def test_dahl_position_matches_solve_ivp():
    # The default profile (wavelengths 5 - 50 mm): a 5 mm slide, a reversal into pre-rolling, small
    # wiggles, a slide back; 2 µm increments (the largest plant substep of the paper's move, 65 mm/s
    # over 1/32 ms) are accurate to 1e-8 of F_C.
    p = _position_params(wavelengths=(5e-3, 50e-3), x0=-5e-3)
    path = np.array([-5e-3, 0.0, -3e-7, -2.9e-7, -3.2e-7, 1e-6])
    ref = _scipy_position(p, path, 0.1)
    assert np.max(np.abs(_model_position(p, path, 0.1, 2e-6) - ref)) < 1e-8 * FC
    # In pre-rolling with 1 nm increments (where NIASA settles) it hits the reference's own precision.
    pre = np.array([-5e-3, -5e-3 + 3e-7, -5e-3 + 1e-7, -5e-3 + 2.5e-7, -5e-3 + 0.5e-7])
    ref = _scipy_position(p, pre, -0.3)
    assert np.max(np.abs(_model_position(p, pre, -0.3, 1e-9) - ref)) < 3e-11


def test_dahl_position_converges_on_a_rough_profile():
    """Wavelengths of 0.2 - 1 mm, ±50 % σ, ±30 % F_C (far rougher than a bearing): still 1e-5 N at
    2 µm, and the error falls with the increment (second order in pre-rolling; in sliding the
    error is the change of the lag g'/λ over a step, first order with the small factor 1/λ)."""
    p = _position_params()
    path = np.array([-2e-4, 1e-4, 0.97e-4, 1.3e-4, 1.28e-4, -3e-4, -2.999e-4, 0.0])
    ref = _scipy_position(p, path, 0.1)
    errs = [np.max(np.abs(_model_position(p, path, 0.1, step) - ref)) for step in (2e-6, 0.5e-6)]
    assert errs[0] < 1e-5 and errs[1] < errs[0] / 3


def test_dahl_position_profile_is_seeded_bounded_and_in_target_coordinates():
    p = _position_params(5)
    q = _position_params(5)
    r = _position_params(6)
    assert all(np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(p, q))
    assert not np.array_equal(np.asarray(p.sigma_phase), np.asarray(r.sigma_phase))
    xs = np.linspace(-0.1, 0.1, 2001)
    sig = np.array([_profile_np(p, x)[0] for x in xs])
    assert sig.min() >= SIGMA * 0.5 - 1e-3 and sig.max() <= SIGMA * 1.5 + 1e-3
    assert sig.max() - sig.min() > 0.3 * SIGMA  # it does vary
    # The same absolute profile seen from two targets: σ(x_rel; target) = σ(x_rel + target; 0).
    a = random_profile_params(jax.random.key(7), SIGMA, FC, sigma_amplitude=0.3, f_c_amplitude=0.1,
                              wavelength_min=5e-3, wavelength_max=5e-2, n_components=3, target=0.0612)
    b = random_profile_params(jax.random.key(7), SIGMA, FC, sigma_amplitude=0.3, f_c_amplitude=0.1,
                              wavelength_min=5e-3, wavelength_max=5e-2, n_components=3, target=0.0)
    for x in (-3e-3, 0.0, 1e-6):
        np.testing.assert_allclose(_profile_np(a, x), _profile_np(b, x + 0.0612), rtol=1e-12)


def test_dahl_position_stays_bounded_for_any_increment():
    """Unconditional stability: any increment lands between the force and the two end levels ±F_C."""
    p = _position_params()
    m = DahlPosition()
    st = m.init(p, jnp.asarray(0.5))
    for dx in (1.0, -1.0, 1e-3, -5e-2, 3e-9):
        f_before, fc_before = float(st.force), float(st.f_c)
        st = m.update(p, st, jnp.asarray(dx), 1.0)
        assert abs(float(st.force)) <= max(abs(f_before), fc_before, float(st.f_c)) * (1 + 1e-12)
        assert float(st.f_c) == pytest.approx(_profile_np(p, float(st.position))[1], rel=1e-12)


def _gms_slow(p, segments, f0, n_fine=1000):
    """The GMS rules integrated with n_fine explicit substeps per constant-velocity segment."""
    k, alpha = np.asarray(p.stiffness), np.asarray(p.alpha)
    fc, fs, vs, C = (float(v) for v in (p.f_c, p.f_s, p.v_s, p.attraction))
    f = alpha * f0
    slip = np.zeros(len(k), bool)
    out = []
    for dx, dt in segments:
        v, s = dx / dt, np.sign(dx)
        sv = fc + (fs - fc) * np.exp(-(abs(v) / vs) ** 2)
        lvl = alpha * sv
        h = dt / n_fine
        for _ in range(n_fine):
            for j in range(len(k)):
                if slip[j] and s * f[j] > 0 or s * f[j] >= lvl[j]:
                    slip[j] = True
                    f[j] += h * C * (s * alpha[j] - f[j] / sv)  # slip law: sgn(v) C (α − |F|/s(v))
                else:
                    f[j] += k[j] * v * h
                    slip[j] = s * f[j] >= lvl[j]
                    if slip[j]:
                        f[j] = s * lvl[j]
        out.append(f.sum())
    return np.array(out)


def test_gms_matches_fine_substepped_loop():
    p = gms_params(SIGMA, FC, 6, stribeck_ratio=1.4, v_s=1e-3, attraction=60.0)
    # (dx, dt): slide fast (level F_C), slow down (level rises towards F_S: slipping elements follow
    # it with lag s/C), reverse into pre-rolling, slide the other way at varying speeds.
    segs = [(2e-6, 1e-4), (1e-6, 5e-3), (5e-8, 5e-3), (-1e-7, 1e-3), (-3e-6, 1e-4), (-2e-6, 1e-3),
            (-1e-7, 1e-2), (4e-8, 1e-3)]
    m = GMS()
    st = m.init(p, jnp.asarray(0.3))
    got = []
    for dx, dt in segs:
        st = m.update(p, st, jnp.asarray(dx), jnp.asarray(dt))
        got.append(float(m.force(p, st)))
    # The explicit reference is first order in its substep: 1000 substeps per segment are within
    # 3e-5 N, 4000 four times closer.
    err = [np.max(np.abs(np.array(got) - _gms_slow(p, segs, 0.3, n))) for n in (1000, 4000)]
    assert err[0] < 3e-5 and 3.5 < err[0] / err[1] < 4.5
    # The Stribeck curve is there: slowing down raised the force above F_C (towards F_S = 1.4 F_C).
    assert got[2] > 1.05 * FC and got[0] < 1.001 * FC


def test_gms_without_stribeck_is_maxwell_slip():
    gp = gms_params(SIGMA, FC, 8, stribeck_ratio=1.0)
    mp = maxwell_slip_like_dahl(jnp.asarray(SIGMA), jnp.asarray(FC), 8)
    g, ms = GMS(), MaxwellSlip()
    gs, mss = g.init(gp, jnp.asarray(-0.2)), ms.init(mp, jnp.asarray(-0.2))
    rng = np.random.default_rng(0)
    for dx in rng.normal(0, 60e-9, 300):
        gs, mss = g.update(gp, gs, jnp.asarray(dx), 1.25e-4 / 4), ms.update(mp, mss, jnp.asarray(dx), 1.25e-4 / 4)
        assert float(g.force(gp, gs)) == pytest.approx(float(ms.force(mp, mss)), rel=1e-12, abs=1e-15)


def test_lugre_without_damping_stribeck_or_viscous_term_is_dahl():
    lp = LuGre.params(SIGMA, FC, sigma1=0.0, sigma2=0.0, stribeck_ratio=1.0)
    dp = Dahl.params(SIGMA, FC)
    lm, dm = LuGre(), Dahl()
    ls, ds = lm.init(lp, jnp.asarray(0.4)), dm.init(dp, jnp.asarray(0.4))
    rng = np.random.default_rng(1)
    for dx in rng.normal(0, 100e-9, 300):
        dt = rng.uniform(1e-5, 1e-3)
        ls, ds = lm.update(lp, ls, jnp.asarray(dx), jnp.asarray(dt)), dm.update(dp, ds, jnp.asarray(dx), dt)
        assert float(lm.force(lp, ls)) == pytest.approx(float(dm.force(dp, ds)), rel=1e-12, abs=1e-14)
    # The whole closed loop too (NIASA, quantised encoder, 8 kHz): same settling, same trajectory.
    tol = jnp.asarray([3e-9, 10e-9])
    res = {}
    for name, model, fp in (("dahl", Dahl(), dp), ("lugre", LuGre(), lp)):
        cfg = SimConfig(friction=model, controller=NIASA(), n_steps=2400)
        res[name] = jax.jit(lambda p: simulate(cfg, p, tol))(trial_params("niasa", friction=fp, q=0.0))[0]
    np.testing.assert_allclose(res["lugre"].final_position, res["dahl"].final_position, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(res["lugre"].settle_index, res["dahl"].settle_index)
