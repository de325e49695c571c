"""Friction models against fine-step scipy integrations of their ODEs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from niasa_jax.models.friction import Dahl, DahlShape, MaxwellSlip, dahl_shape_step, dahl_step, maxwell_slip_like_dahl

SIGMA, FC = 8e6, 0.62


def path():
    """A back-and-forth displacement with small and large excursions [m]."""
    pts = np.array([0.0, 300e-9, 250e-9, 400e-9, -100e-9, -60e-9, -700e-9, -20e-9])
    return pts


def scipy_dahl(pts, f0, shape):
    """Integrate eq. 2, dF/dx = σ(1 − s F/F_C)^i, along each monotone segment with tight tolerances."""
    f = f0
    out = [f]
    for a, b in zip(pts[:-1], pts[1:]):
        s = np.sign(b - a)

        def rhs(x, F):
            y = max(1.0 - s * F[0] / FC, 0.0)
            return [s * SIGMA * y**shape]

        sol = solve_ivp(rhs, (0.0, abs(b - a)), [f], rtol=1e-12, atol=1e-15, method="DOP853")
        f = sol.y[0, -1]
        out.append(f)
    return np.array(out)


def compose(step, pts, f0, n_sub):
    f = f0
    out = [f]
    for a, b in zip(pts[:-1], pts[1:]):
        for dx in np.full(n_sub, (b - a) / n_sub):
            f = float(step(f, dx))
        out.append(f)
    return np.array(out)


@pytest.mark.parametrize("n_sub", [1, 7])
def test_dahl_unit_shape_matches_scipy(n_sub):
    ref = scipy_dahl(path(), 0.1, 1.0)
    got = compose(lambda f, dx: dahl_step(f, dx, SIGMA, FC), path(), 0.1, n_sub)
    # Exact closed form: independent of how the monotone segments are split.
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-10)


@pytest.mark.parametrize("shape", [0.5, 2.0, 3.0])
def test_dahl_general_shape_matches_scipy(shape):
    ref = scipy_dahl(path(), -0.2, shape)
    got = compose(lambda f, dx: dahl_shape_step(f, dx, SIGMA, FC, shape), path(), -0.2, 5)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-9)


def test_general_shape_at_one_equals_closed_form():
    for dx in [1e-9, -3e-8, 5e-7]:
        a = float(dahl_shape_step(0.3, dx, SIGMA, FC, 1.0 + 1e-7))
        b = float(dahl_step(0.3, dx, SIGMA, FC))
        assert abs(a - b) < 1e-6


def test_dahl_branch_restart_keeps_force_continuous_and_bounded():
    f = 0.0
    m = Dahl()
    p = Dahl.params(SIGMA, FC)
    s = m.init(p, jnp.asarray(0.0))
    for dx in [3e-6, -3e-6, 3e-6]:  # saturate, reverse, reverse
        s = m.update(p, s, jnp.asarray(dx), 1e-4)
    assert abs(float(s.force) - FC) < 1e-12  # 3 µm is 39 pre-rolling lengths F_C/σ: saturated
    # Just after a reversal from saturation the tangent stiffness is 2σ (eqs. 22/23).
    assert float(m.stiffness(p, s, jnp.asarray(-1.0))) == pytest.approx(2 * SIGMA, rel=1e-6)
    assert float(m.stiffness(p, s, jnp.asarray(1.0))) == pytest.approx(0.0, abs=SIGMA * 1e-6)
    del f


def test_dahl_zero_increment_is_identity():
    for f in [-0.62, -0.1, 0.0, 0.4]:
        assert float(dahl_step(f, 0.0, SIGMA, FC)) == f
        assert float(dahl_shape_step(f, 0.0, SIGMA, FC, 2.0)) == f


def test_maxwell_slip_virgin_curve_close_to_dahl_and_params():
    p = maxwell_slip_like_dahl(jnp.asarray(SIGMA), jnp.asarray(FC), 16)
    assert float(jnp.sum(p.stiffness)) == pytest.approx(SIGMA, rel=1e-12)
    assert float(jnp.sum(p.break_force)) == pytest.approx(FC, rel=1e-12)
    m = MaxwellSlip()
    s = m.init(p, jnp.asarray(0.0))
    xs = np.linspace(0, 5 * FC / SIGMA, 200)
    fs = []
    for dx in np.diff(xs, prepend=0.0):
        s = m.update(p, s, jnp.asarray(dx), 1e-4)
        fs.append(float(m.force(p, s)))
    dahl = FC * (1 - np.exp(-SIGMA * xs / FC))
    assert np.max(np.abs(np.array(fs) - dahl)) < 0.08 * FC  # same headline shape, not the same model
    assert fs[-1] == pytest.approx(FC, rel=1e-9)


def test_dahl_jit_and_grad():
    g = jax.grad(lambda sig: dahl_step(0.1, 50e-9, sig, FC))(SIGMA)
    eps = 1.0
    fd = (float(dahl_step(0.1, 50e-9, SIGMA + eps, FC)) - float(dahl_step(0.1, 50e-9, SIGMA - eps, FC))) / (2 * eps)
    assert float(g) == pytest.approx(fd, rel=1e-6)
    _ = DahlShape()


def test_lugre_matches_scipy_along_a_piecewise_linear_path():
    """Exact per constant-velocity segment: compare z and F with solve_ivp of the LuGre ODE."""
    from niasa_jax.models.friction import LuGre

    m = LuGre()
    p = LuGre.params(SIGMA, FC, sigma1=300.0, stribeck_ratio=1.3, v_s=1e-3)
    # segments (dx [m], dt [s]): slow pre-sliding, fast sliding, reversal
    segs = [(50e-9, 1e-3), (2e-6, 1e-3), (-300e-9, 2e-3), (-5e-6, 0.5e-3)]
    z = 0.0
    s = m.init(p, jnp.asarray(0.0))
    for dx, dt in segs:
        v = dx / dt
        g = FC + (1.3 * FC - FC) * np.exp(-(v / 1e-3) ** 2)
        sol = solve_ivp(lambda t, zz: [v - SIGMA * abs(v) / g * zz[0]], (0, dt), [z], rtol=1e-12, atol=1e-18,
                        method="DOP853")
        z_ref = sol.y[0, -1]
        zdot_mean = (z_ref - z) / dt
        f_ref = SIGMA * z_ref + 300.0 * zdot_mean
        s = m.update(p, s, jnp.asarray(dx), jnp.asarray(dt))
        assert float(s.z) == pytest.approx(z_ref, rel=1e-9, abs=1e-18)
        assert float(m.force(p, s)) == pytest.approx(f_ref, rel=1e-8, abs=1e-12)
        z = z_ref
