"""niasa_jax.models.structure against references written here from the equations.

The continuous-time matrices are built in NumPy from the equations of motion (mass, damping and
stiffness matrices for the two-mass model, the modal equations, the current loop), discretised by
``scipy.signal.cont2discrete`` (ZOH) and stepped in a NumPy loop; closed-form step responses check
the equations themselves.  Target (issue 23): the linear plant within 1e-9 relative over a move.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.signal import cont2discrete

from niasa_jax.engine.simulate import PlantState, StageParams, plant_substep
from niasa_jax.models import structure as S
from niasa_jax.models.friction import NoFriction

TS = 1.0 / 8000.0
H = TS / 4
M = 1.8


def reference_matrices(kind: str, *, m=M, b=0.0, modes=(), m_l=0.0, k=0.0, c=0.0, enc_load=False,
                       fric_load=False, loop=0, f_c=0.0, z_c=2 ** -0.5):
    """(A, B, C) from the equations; C rows: encoder position, friction position."""
    if kind == "two_mass":
        mm = np.diag([m - m_l, m_l])
        kk = np.array([[k, -k], [-k, k]])
        cc = np.array([[c, -c], [-c, c]])
        side = 1 if fric_load else 0
        cc[side, side] += b
        minv = np.linalg.inv(mm)
        a_mech = np.block([[np.zeros((2, 2)), np.eye(2)], [-minv @ kk, -minv @ cc]])
        e_m = minv @ np.array([1.0, 0.0])  # motor force on the motor
        e_f = minv @ -np.eye(2)[side]
        # reorder (x_M, x_L, v_M, v_L) -> (x_M, v_M, x_L, v_L)
        perm = [0, 2, 1, 3]
        a_mech = a_mech[np.ix_(perm, perm)]
        g_m = np.concatenate([np.zeros(2), e_m])[perm]
        g_f = np.concatenate([np.zeros(2), e_f])[perm]
        c_enc = np.eye(4)[2 if enc_load else 0]
        c_fric = np.eye(4)[2 if fric_load else 0]
    else:
        n = 2 + 2 * len(modes)
        a_mech = np.zeros((n, n))
        a_mech[0, 1], a_mech[1, 1] = 1.0, -b / m
        g_m = np.zeros(n)
        g_m[1] = 1.0 / m
        c_enc = np.zeros(n)
        c_fric = np.zeros(n)
        c_enc[0] = c_fric[0] = 1.0
        for i, (f, z, pe, pm) in enumerate(modes):
            w = 2 * np.pi * f
            j = 2 + 2 * i
            a_mech[j, j + 1] = 1.0
            a_mech[j + 1, j] = -w * w
            a_mech[j + 1, j + 1] = -2 * z * w
            g_m[j + 1] = pm / m
            c_enc[j], c_fric[j] = pe, pm
        g_f = -g_m
    nm = a_mech.shape[0]
    n = nm + loop
    a = np.zeros((n, n))
    a[:nm, :nm] = a_mech
    bmat = np.zeros((n, 2))
    bmat[:nm, 1] = g_f
    wc = 2 * np.pi * f_c
    if loop == 0:
        bmat[:nm, 0] = g_m
    elif loop == 1:
        a[:nm, nm] = g_m
        a[nm, nm] = -wc
        bmat[nm, 0] = wc
    else:
        a[:nm, nm] = g_m
        a[nm, nm + 1] = 1.0
        a[nm + 1, nm] = -wc * wc
        a[nm + 1, nm + 1] = -2 * z_c * wc
        bmat[nm + 1, 0] = wc * wc
    cmat = np.vstack([np.pad(c_enc, (0, loop)), np.pad(c_fric, (0, loop))])
    return a, bmat, cmat


def move_inputs(n_servo: int, substeps: int = 4, seed: int = 0):
    """A cycloidal 5 mm / 154 ms acceleration command held per servo period, plus a small seeded
    random part, and a friction force per substep (held over it)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_servo) * TS
    dur = 0.154
    acc = np.where(t < dur, 2 * np.pi * 5e-3 / dur ** 2 * np.sin(2 * np.pi * t / dur), 0.0)
    u = M * acc + 0.05 * rng.standard_normal(n_servo)
    u_sub = np.repeat(u, substeps)
    f_sub = 0.6 * np.tanh(np.repeat(np.gradient(acc), substeps) * 1e3) + 0.01 * rng.standard_normal(n_servo * substeps)
    return u_sub, f_sub


discretise = jax.jit(S.discretise, static_argnums=0)  # one compilation per config (expm: ~1.5 s CPU each)
init = jax.jit(S.init, static_argnums=0)
continuous = jax.jit(S.continuous, static_argnums=0)


def run_structure(config, params, s0, u_sub, f_sub):
    plant = discretise(config, params, H)
    return (plant, *(np.asarray(v) for v in _scan(plant, s0, u_sub, f_sub)))


@jax.jit
def _scan(plant, s0, u_sub, f_sub):
    def body(state, w):
        nxt = S.step(plant, state, w[0], w[1])
        return nxt, (S.encoder_position(plant, nxt), S.friction_position(plant, nxt), nxt.s)

    _, (enc, fric, states) = jax.lax.scan(body, s0, jnp.stack([u_sub, f_sub], axis=1))
    return enc, fric, states


def run_reference(a, bmat, cmat, s0, u_sub, f_sub):
    ad, bd, *_ = cont2discrete((a, bmat, cmat, np.zeros((2, 2))), H, method="zoh")
    s = np.array(s0, dtype=float)
    out = np.empty((len(u_sub), len(s)))
    w = np.stack([u_sub, f_sub], axis=1)
    for i in range(len(u_sub)):
        s = ad @ s + bd @ w[i]
        out[i] = s
    return ad, bd, out, out @ cmat.T


SLOW = {"two_mass_motor"}  # the third case: slow suite (each config compiles its own matrix exponential)
CASES = {
    # two modes (collocated 800 Hz, anti-phase 2.3 kHz) and a second-order 2 kHz current loop
    "modal": (S.StructureConfig(modes=2, current_loop=2),
              dict(mass=M, viscous=3.0, mode_frequency=[800.0, 2300.0], mode_damping=[0.02, 0.005],
                   mode_encoder=[0.3, -0.15], mode_motor=[0.5, 0.2], current_bandwidth=2000.0, current_damping=0.6),
              dict(b=3.0, modes=[(800.0, 0.02, 0.3, 0.5), (2300.0, 0.005, -0.15, 0.2)], loop=2, f_c=2000.0, z_c=0.6)),
    # motor/load, encoder and friction on the load, first-order 1.5 kHz current loop
    "two_mass": (S.StructureConfig(two_mass=True, encoder_on_load=True, friction_on_load=True, current_loop=1),
                 dict(mass=M, viscous=2.0, load_mass=0.6, coupling_stiffness=2e7, coupling_damping=40.0,
                      current_bandwidth=1500.0),
                 dict(kind="two_mass", b=2.0, m_l=0.6, k=2e7, c=40.0, enc_load=True, fric_load=True, loop=1, f_c=1500.0)),
    "two_mass_motor": (S.StructureConfig(two_mass=True),
                       dict(mass=M, viscous=0.5, load_mass=1.0, coupling_stiffness=5e6, coupling_damping=10.0),
                       dict(kind="two_mass", b=0.5, m_l=1.0, k=5e6, c=10.0)),
}


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n in SLOW else n for n in sorted(CASES)])
def test_move_matches_scipy_zoh(name):
    config, kw, ref_kw = CASES[name]
    params = S.structure_params(**kw)
    ref_kw = dict(ref_kw)
    a, bmat, cmat = reference_matrices(ref_kw.pop("kind", "modal"), **ref_kw)
    u_sub, f_sub = move_inputs(1600)  # 0.2 s: the move and its first 46 ms of settling, 6400 substeps
    s0 = init(config, params, -5e-3, 0.3)
    plant, enc, fric, states = run_structure(config, params, s0, jnp.asarray(u_sub), jnp.asarray(f_sub))
    ad, bd, ref_states, ref_out = run_reference(a, bmat, cmat, np.asarray(s0.s), u_sub, f_sub)
    # the discrete matrices: within 1e-13 of the largest entry (of each input column for B_d)
    assert np.abs(np.asarray(plant.ad) - ad).max() <= 1e-13 * np.abs(ad).max()
    assert (np.abs(np.asarray(plant.bd) - bd).max(axis=0) <= 1e-13 * np.abs(bd).max(axis=0)).all()
    for got, ref in ((enc, ref_out[:, 0]), (fric, ref_out[:, 1])):
        assert np.abs(got - ref).max() <= 1e-9 * np.abs(ref).max()
    # every state component, relative to its own range over the move (mode coordinates, spring
    # deflection and current states are much smaller than the rigid-body position)
    scale = np.abs(ref_states).max(axis=0)
    assert (np.abs(states - ref_states).max(axis=0) <= 1e-9 * scale).all()


def test_two_mass_init_is_at_rest_with_the_held_force():
    config, kw, _ = CASES["two_mass"]
    params = S.structure_params(**kw)
    cp = continuous(config, params)
    s0 = init(config, params, -5e-3, 0.3)
    plant = discretise(config, params, H)
    assert float(S.encoder_position(plant, s0)) == -5e-3
    ds = np.asarray(cp.a) @ np.asarray(s0.s) + np.asarray(cp.b) @ np.array([0.3, 0.3])
    assert np.abs(ds).max() <= 1e-12 * 0.3 / 0.6  # all derivatives zero (accelerations against F/m)


def test_first_order_current_loop_step_closed_form():
    """Rigid mass behind F_m' = ω_c(u − F_m), a step u: x = u/m (t²/2 − t/ω_c + (1 − e^{−ω_c t})/ω_c²)."""
    config = S.StructureConfig(current_loop=1)
    params = S.structure_params(M, current_bandwidth=1000.0)
    u, n = 2.0, 800
    _, enc, _, states = run_structure(config, params, init(config, params, 0.0, 0.0),
                                      jnp.full(n, u), jnp.zeros(n))
    t = H * np.arange(1, n + 1)
    wc = 2 * np.pi * 1000.0
    x = u / M * (t ** 2 / 2 - t / wc - np.expm1(-wc * t) / wc ** 2)
    assert np.abs(enc - x).max() <= 1e-12 * np.abs(x).max()
    np.testing.assert_allclose(states[:, 2], -u * np.expm1(-wc * t), rtol=1e-12)


def test_mode_step_closed_form():
    """A step force on rigid mass + one mode: x_enc = F t²/2m + φ_e φ_m F/(mω²) (1 − e^{−ζωt}(cos ω_d t + ζ/√(1−ζ²) sin ω_d t))."""
    config = S.StructureConfig(modes=1)
    f, z, pe, pm = 1200.0, 0.03, 0.4, 0.7
    params = S.structure_params(M, mode_frequency=[f], mode_damping=[z], mode_encoder=[pe], mode_motor=[pm])
    u, n = 1.5, 1000
    _, enc, fric, _ = run_structure(config, params, init(config, params, 0.0, 0.0), jnp.full(n, u), jnp.zeros(n))
    t = H * np.arange(1, n + 1)
    w = 2 * np.pi * f
    wd = w * np.sqrt(1 - z * z)
    mode = u / (M * w * w) * (1 - np.exp(-z * w * t) * (np.cos(wd * t) + z / np.sqrt(1 - z * z) * np.sin(wd * t)))
    rigid = u * t ** 2 / (2 * M)
    assert np.abs(enc - (rigid + pe * pm * mode)).max() <= 1e-12 * np.abs(rigid).max()
    assert np.abs((fric - enc) - (pm - pe) * pm * mode).max() <= 1e-9 * np.abs(pm * mode).max()


class ConstFrictionParams(NamedTuple):
    force: jax.Array


class ConstFrictionState(NamedTuple):
    force: jax.Array


@dataclass(frozen=True)
class ConstFriction:
    """A friction force that stays at its initial value: Verlet's end-point average is then the held force."""

    name: str = "const"

    def init(self, params, force0):
        return ConstFrictionState(jnp.asarray(force0))

    def update(self, params, state, dx, dt):
        return state

    def force(self, params, state):
        return state.force


@pytest.mark.parametrize("friction", [0.0, 0.45])
def test_no_structure_equals_the_rigid_verlet_step(friction):
    """Default config: the engine's velocity-Verlet substep (exact for a constant force and b = 0)
    and the ZOH step agree to rounding over a move.  Bound asserted: the rounding a sum of 6400
    substeps may accumulate, n·eps·max|x| (7e-15 m here); measured in the module docstring."""
    u_sub, _ = move_inputs(1600)
    stage = StageParams(jnp.asarray(M), jnp.asarray(0.0), jnp.asarray(20.0), jnp.asarray(0.0), jnp.asarray(0.0),
                        jnp.asarray(0.0))
    model = NoFriction() if friction == 0.0 else ConstFriction()
    fp = NoFriction.params() if friction == 0.0 else ConstFrictionParams(jnp.asarray(friction))

    def verlet(state, u):
        nxt = plant_substep(model, fp, stage, state, u, jnp.asarray(H))
        return nxt, (nxt.position, nxt.velocity)

    p0 = PlantState(jnp.asarray(-5e-3), jnp.asarray(0.0), model.init(fp, jnp.asarray(friction)))
    _, (xv, vv) = jax.jit(lambda p, u: jax.lax.scan(verlet, p, u))(p0, jnp.asarray(u_sub))
    config = S.StructureConfig()
    params = S.structure_params(M)
    _, enc, _, states = run_structure(config, params, init(config, params, -5e-3, friction),
                                      jnp.asarray(u_sub), jnp.full(len(u_sub), friction))
    xv, vv = np.asarray(xv), np.asarray(vv)
    bound = len(u_sub) * np.finfo(float).eps
    print(f"rigid vs ZOH, friction {friction} N: max |dx| {np.abs(enc - xv).max():.3g} m, "
          f"max |dv| {np.abs(states[:, 1] - vv).max():.3g} m/s of {np.abs(vv).max():.3g}")
    assert np.abs(enc - xv).max() <= bound * np.abs(xv).max()
    assert np.abs(states[:, 1] - vv).max() <= bound * np.abs(vv).max()


def test_modes_eigenvalues_and_config_errors():
    config, kw, _ = CASES["modal"]
    cp = continuous(config, S.structure_params(**kw))
    eig = np.linalg.eigvals(np.asarray(cp.a))
    for f, z in ((800.0, 0.02), (2300.0, 0.005)):
        w = 2 * np.pi * f
        target = -z * w + 1j * w * np.sqrt(1 - z * z)
        assert np.abs(eig - target).min() <= 1e-9 * w
    with pytest.raises(ValueError, match="current_loop"):
        S.StructureConfig(current_loop=3)
    with pytest.raises(ValueError, match="one length"):
        S.structure_params(M, mode_frequency=[100.0], mode_damping=[])
