r"""A stage with structure: flexible modes or a motor/load pair, and a current loop, discretised exactly.

The paper's plant is one rigid mass, $m\ddot x = u - F_r - b\dot x$.  This module adds, each optional
(static structure in :class:`StructureConfig`, numbers in :class:`StructureParams`):

- **structural modes in modal form** on top of the rigid mass (``modes = n``): mode $i$ with
  frequency $f_i$ [Hz] ($\omega_i = 2\pi f_i$), damping ratio $\zeta_i$, and participations
  $\phi_{m,i}$ at the motor (where the motor force and the friction act) and $\phi_{e,i}$ at the
  encoder, mass-normalised on the total mass $m$:

  $$m\ddot x_r = F_m - F_r - b\dot x_r, \qquad
    \ddot q_i + 2\zeta_i\omega_i\dot q_i + \omega_i^2 q_i = \phi_{m,i}\,(F_m - F_r)/m,$$

  $$x_{enc} = x_r + \textstyle\sum_i \phi_{e,i} q_i, \qquad x_{fric} = x_r + \sum_i \phi_{m,i} q_i,$$

  so that the force-to-encoder transfer function is
  $1/(m s^2) + \sum_i \phi_{e,i}\phi_{m,i} / (m(s^2 + 2\zeta_i\omega_i s + \omega_i^2))$;
  $\phi_e\phi_m < 0$ gives a non-collocated (anti-phase) mode;
- **a two-mass motor/load model** (``two_mass``): motor mass $m - m_L$ and load mass $m_L$ coupled by
  a spring $k$ and a damper $c$; the motor force acts on the motor, friction and the viscous term
  on the motor (guides) or the load (``friction_on_load``), the encoder reads the motor or the load
  (``encoder_on_load``):

  $$(m - m_L)\ddot x_M = F_m - k(x_M - x_L) - c(\dot x_M - \dot x_L) - [\text{motor side}](F_r + b\dot x_M),$$
  $$m_L\ddot x_L = k(x_M - x_L) + c(\dot x_M - \dot x_L) - [\text{load side}](F_r + b\dot x_L);$$

- **a current loop** between the controller's command $u$ and the motor force $F_m$ (``current_loop``
  = 0: $F_m = u$; 1: $\dot F_m = \omega_c(u - F_m)$; 2: $\ddot F_m = \omega_c^2(u - F_m) -
  2\zeta_c\omega_c\dot F_m$), bandwidth $f_c$ [Hz], $\omega_c = 2\pi f_c$ (first order: the −3 dB
  frequency; second order with $\zeta_c = 1/\sqrt 2$: too).

**Discretisation.**  The linear part $\dot s = A s + B\,[u, F_r]^T$ is discretised by zero-order hold
at the plant substep $h$: $s_{k+1} = A_d s_k + B_d [u_k, F_{r,k}]^T$ with
$\begin{bmatrix}A_d & B_d\\ 0 & I\end{bmatrix} = \exp\!\Big(h\begin{bmatrix}A & B\\ 0 & 0\end{bmatrix}\Big)$,
computed once per trial's parameters (:func:`discretise`), not per step.  It is exact for inputs
held over the substep: the command is (the controller's output is held over the servo period);
the friction force is held too — taken at the substep's start, the friction state then advanced by
the model's exact update along the contact's increment, as the rigid plant does.  (The rigid
plant's velocity-Verlet averages the friction force of the substep's two ends; held friction is
first order in the friction's change over a substep, an error that the substep count controls.)

**Coordinates** as in :mod:`niasa_jax.engine.simulate`: every position is relative to the move's
target.  State layout (:class:`StructureState` ``s``): modal ``[x_r, v_r, q_1, q̇_1, …]``, two-mass
``[x_M, v_M, x_L, v_L]``, then the current loop's ``[F_m]`` or ``[F_m, Ḟ_m]``.

With no mode and no current loop (the default config) the plant is the rigid mass and :func:`step`
agrees with the engine's velocity-Verlet substep to rounding when the friction force is constant
over the substep (both exact then; ``tests/test_structure.py`` measures the difference).  Written for
one trial (the engine vmaps).  In a study: the ``[structure]`` section
(:class:`niasa_jax.config.study.StructureSection`), run by :func:`niasa_jax.engine.simulate.structure_substep`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import jax.scipy.linalg

from .friction.base import Array


@dataclass(frozen=True)
class StructureConfig:
    """Static structure of the plant: changing a field recompiles, changing a number does not."""

    modes: int = 0  # structural modes in modal form on the rigid mass (ignored with two_mass)
    two_mass: bool = False  # motor/load model instead of rigid mass + modes
    encoder_on_load: bool = False  # two-mass: the encoder reads the load (else the motor)
    friction_on_load: bool = False  # two-mass: friction and viscous term act on the load (else the motor)
    current_loop: int = 0  # order of the current loop between command and force: 0 (none), 1 or 2

    def __post_init__(self) -> None:
        if self.current_loop not in (0, 1, 2):
            raise ValueError(f"StructureConfig.current_loop: expected 0, 1 or 2, got {self.current_loop!r}")
        if self.modes < 0:
            raise ValueError(f"StructureConfig.modes: expected a count >= 0, got {self.modes!r}")

    @property
    def mechanical_states(self) -> int:
        return 4 if self.two_mass else 2 + 2 * self.modes

    @property
    def states(self) -> int:
        return self.mechanical_states + self.current_loop


class StructureParams(NamedTuple):
    mass: Array  # total moving mass m [kg] (two-mass: motor m − m_L plus load m_L)
    viscous: Array  # viscous coefficient b [N s/m] (on the rigid body, or on the friction side)
    mode_frequency: Array  # f_i [Hz], shape [modes]
    mode_damping: Array  # ζ_i [-], shape [modes]
    mode_encoder: Array  # participation φ_e,i at the encoder [-], shape [modes]
    mode_motor: Array  # participation φ_m,i at the motor (force and friction) [-], shape [modes]
    load_mass: Array  # m_L [kg] (two-mass)
    coupling_stiffness: Array  # spring k between motor and load [N/m] (two-mass)
    coupling_damping: Array  # damper c between motor and load [N s/m] (two-mass)
    current_bandwidth: Array  # f_c [Hz] (current loop)
    current_damping: Array  # ζ_c [-] (second-order current loop)


def structure_params(mass: Array, viscous: Array = 0.0, *, mode_frequency: Sequence[float] | Array = (),
                     mode_damping: Sequence[float] | Array = (), mode_encoder: Sequence[float] | Array = (),
                     mode_motor: Sequence[float] | Array = (), load_mass: Array = 0.0,
                     coupling_stiffness: Array = 0.0, coupling_damping: Array = 0.0,
                     current_bandwidth: Array = 0.0, current_damping: Array = 2.0 ** -0.5) -> StructureParams:
    """A :class:`StructureParams` with the unused fields at neutral values (floats in the default dtype)."""
    dt = jnp.result_type(float)
    a = lambda v: jnp.asarray(v, dt)  # noqa: E731
    f, z, pe, pm = (a(v).reshape(-1) for v in (mode_frequency, mode_damping, mode_encoder, mode_motor))
    if len({int(v.shape[0]) for v in (f, z, pe, pm)}) != 1:
        raise ValueError("structure_params: mode_frequency, mode_damping, mode_encoder, mode_motor must have one length")
    return StructureParams(a(mass), a(viscous), f, z, pe, pm, a(load_mass), a(coupling_stiffness),
                           a(coupling_damping), a(current_bandwidth), a(current_damping))


class ContinuousPlant(NamedTuple):
    a: Array  # A [n, n]
    b: Array  # B [n, 2]: columns command u [N] and friction force F_r [N]
    c_encoder: Array  # encoder position row [n]
    c_friction: Array  # friction-contact position row [n]
    c_friction_velocity: Array  # friction-contact velocity row [n]


class StructurePlant(NamedTuple):
    """The plant discretised at the substep h: what :func:`step` needs, computed once per trial."""

    ad: Array  # A_d [n, n]
    bd: Array  # B_d [n, 2]: command, friction
    c_encoder: Array  # [n]
    c_friction: Array  # [n]
    c_friction_velocity: Array  # [n]


class StructureState(NamedTuple):
    s: Array  # plant state [n] (layout in the module docstring)


def continuous(config: StructureConfig, p: StructureParams) -> ContinuousPlant:
    """$(A, B, C)$ of the linear part (equations in the module docstring)."""
    dt = jnp.result_type(p.mass)
    n, nm = config.states, config.mechanical_states
    a = jnp.zeros((n, n), dt)
    b = jnp.zeros((n, 2), dt)
    # g: the column through which the motor force F_m drives the mechanics (divided by the masses).
    g = jnp.zeros((n,), dt)
    ce = jnp.zeros((n,), dt)
    cf = jnp.zeros((n,), dt)
    cv = jnp.zeros((n,), dt)
    if config.two_mass:
        m_l = p.load_mass
        m_m = p.mass - m_l
        k, c = p.coupling_stiffness, p.coupling_damping
        a = a.at[0, 1].set(1.0).at[2, 3].set(1.0)
        a = a.at[1, 0].set(-k / m_m).at[1, 1].set(-c / m_m).at[1, 2].set(k / m_m).at[1, 3].set(c / m_m)
        a = a.at[3, 0].set(k / m_l).at[3, 1].set(c / m_l).at[3, 2].set(-k / m_l).at[3, 3].set(-c / m_l)
        fi, fm = (2, m_l) if config.friction_on_load else (0, m_m)
        a = a.at[fi + 1, fi + 1].add(-p.viscous / fm)
        b = b.at[fi + 1, 1].set(-1.0 / fm)
        g = g.at[1].set(1.0 / m_m)
        ce = ce.at[2 if config.encoder_on_load else 0].set(1.0)
        cf = cf.at[fi].set(1.0)
        cv = cv.at[fi + 1].set(1.0)
    else:
        inv_m = 1.0 / p.mass
        a = a.at[0, 1].set(1.0).at[1, 1].set(-p.viscous * inv_m)
        g = g.at[1].set(inv_m)
        ce = ce.at[0].set(1.0)
        cf = cf.at[0].set(1.0)
        cv = cv.at[1].set(1.0)
        for i in range(config.modes):
            q, w = 2 + 2 * i, 2.0 * jnp.pi * p.mode_frequency[i]
            a = a.at[q, q + 1].set(1.0).at[q + 1, q].set(-w * w).at[q + 1, q + 1].set(-2.0 * p.mode_damping[i] * w)
            g = g.at[q + 1].set(p.mode_motor[i] * inv_m)
            ce = ce.at[q].set(p.mode_encoder[i])
            cf = cf.at[q].set(p.mode_motor[i])
            cv = cv.at[q + 1].set(p.mode_motor[i])
        b = b.at[:, 1].set(-g)  # friction acts where the motor force does
    if config.current_loop == 0:
        b = b.at[:, 0].set(g)
    else:
        wc = 2.0 * jnp.pi * p.current_bandwidth
        a = a.at[:, nm].add(g)  # F_m drives the mechanics
        if config.current_loop == 1:
            a = a.at[nm, nm].set(-wc)
            b = b.at[nm, 0].set(wc)
        else:
            a = a.at[nm, nm + 1].set(1.0).at[nm + 1, nm].set(-wc * wc).at[nm + 1, nm + 1].set(-2.0 * p.current_damping * wc)
            b = b.at[nm + 1, 0].set(wc * wc)
    return ContinuousPlant(a, b, ce, cf, cv)


def _balance(m: Array, sweeps: int = 8) -> Array:
    """Diagonal ``d`` (powers of two: exact) with ``m d / d^T`` balanced (Parlett–Reinsch, off-diagonal
    row and column 1-norms equalised).  The augmented matrix mixes metres, m/s and newtons
    (ω_c² h ≈ 5e3 next to h ≈ 3e-5); balanced, ``jax.scipy.linalg.expm`` is as accurate as SciPy's
    (4e-11 relative error unbalanced on tests/test_structure.py's modal case, 1e-16 balanced)."""
    n = m.shape[0]
    off = jnp.abs(m) * (1.0 - jnp.eye(n, dtype=m.dtype))

    def one(it: Array, d: Array) -> Array:
        i = it % n
        scaled = off * d[None, :] / d[:, None]
        c, r = jnp.sum(scaled[:, i]), jnp.sum(scaled[i, :])
        ok = (c > 0) & (r > 0)
        f = jnp.exp2(jnp.round(0.5 * jnp.log2(jnp.where(ok, r, 1.0) / jnp.where(ok, c, 1.0))))
        return d.at[i].multiply(f)

    # The carry is built from m itself so that under shard_map it varies over the trial axis as m does.
    return jax.lax.fori_loop(0, sweeps * n, one, jnp.ones_like(jnp.diagonal(m)))


def zoh(a: Array, b: Array, h: Array) -> tuple[Array, Array]:
    r"""$(A_d, B_d)$ of $\dot s = As + Bw$ with $w$ held over $h$: one matrix exponential of the
    augmented matrix, balanced by an exact diagonal similarity first (:func:`_balance`)."""
    n, m = a.shape[0], b.shape[1]
    aug = jnp.zeros((n + m, n + m), a.dtype).at[:n, :n].set(a).at[:n, n:].set(b) * h
    d = _balance(aug)
    e = jax.scipy.linalg.expm(aug * d[None, :] / d[:, None]) * d[:, None] / d[None, :]
    return e[:n, :n], e[:n, n:]


def discretise(config: StructureConfig, p: StructureParams, h: Array) -> StructurePlant:
    """The plant at the substep ``h`` [s] (zero-order hold), once per trial's parameters."""
    cp = continuous(config, p)
    ad, bd = zoh(cp.a, cp.b, jnp.asarray(h, cp.a.dtype))
    return StructurePlant(ad, bd, cp.c_encoder, cp.c_friction, cp.c_friction_velocity)


def init(config: StructureConfig, p: StructureParams, position: Array, force: Array) -> StructureState:
    """At rest with the encoder at ``position`` [m], the motor force ``force`` [N] holding the friction
    force ``force`` (the static deflection this implies: the two-mass spring when friction is on the load)."""
    dt = jnp.result_type(p.mass)
    position = jnp.asarray(position, dt)
    force = jnp.asarray(force, dt)
    s = jnp.zeros((config.states,), dt)
    if config.two_mass:
        # The spring carries the held force when friction is on the load: x_M − x_L = F/k.
        d = force / p.coupling_stiffness if config.friction_on_load else jnp.zeros_like(force)
        x_load = position - d if not config.encoder_on_load else position
        s = s.at[0].set(x_load + d).at[2].set(x_load)
    else:
        s = s.at[0].set(position)  # motor force and friction both act at the motor: modes undeflected
    if config.current_loop:
        s = s.at[config.mechanical_states].set(force)
    return StructureState(s)


def step(plant: StructurePlant, state: StructureState, force: Array, friction_force: Array) -> StructureState:
    """One substep: the command ``force`` [N] and the friction force [N] held over it (exact for both)."""
    return StructureState(plant.ad @ state.s + plant.bd[:, 0] * force + plant.bd[:, 1] * friction_force)


def encoder_position(plant: StructurePlant, state: StructureState) -> Array:
    """The position the encoder reads [m] (relative to the target; before quantisation and noise)."""
    return plant.c_encoder @ state.s


def friction_position(plant: StructurePlant, state: StructureState) -> Array:
    """The position of the friction contact [m]: its increments drive the friction model's update."""
    return plant.c_friction @ state.s


def friction_velocity(plant: StructurePlant, state: StructureState) -> Array:
    """The velocity of the friction contact [m/s]."""
    return plant.c_friction_velocity @ state.s
