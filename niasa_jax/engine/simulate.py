r"""One move-and-settle trial: a single ``lax.scan`` over servo periods.

Plant (eq. 3 plus a viscous term): $m\ddot x = u - F_r - b\dot x$, with the motor force $u$ held
over each servo period (zero-order hold) and saturated at ±``force_limit``.  Each servo period is
split into ``substeps`` velocity-Verlet steps; the friction state is advanced by the model's exact
update along each substep's straight-line increment (never explicit Euler on the stiff friction ODE):

    v½ = v + h/2 · (u − F(z) − b v)/m
    x' = x + h v½
    z' = friction.update(z, x' − x, h)
    v' = v½ + h/2 · (u − F(z') − b v')/m      (implicit in v': one division)

Verlet is second order, symplectic and stable for $\omega h < 2$ where $\omega = \sqrt{k_{max}/m}$ is
the pre-rolling resonance (≈ 4.2 krad/s for 2σ = 32 N/µm on 1.8 kg); :func:`check_substeps`
refuses $\omega h > 0.5$.  With no friction and $b = 0$ it is exact for the piecewise-constant force.

**Coordinates.**  Every position is relative to the move's target (``x − x_target``): the error
during settling is then a small number with full relative precision, which is what lets the same
code run in float32 (NOTES.md, numerical traps).  The encoder quantises the *absolute* position to a
grid of pitch ``q``; in target coordinates that is $q(\mathrm{round}(\xi/q + \varphi) - \varphi)$ with
the target's grid phase $\varphi = (x_{target}/q) \bmod 1$ computed on the host in float64.

**Structure** (``SimConfig.structure``, issue 23): with a
:class:`niasa_jax.models.structure.StructureConfig` the substep is instead the exact zero-order-hold
step of the linear plant (modes, a motor/load pair, a current loop), discretised once per trial
before the scan, with the friction force held over the substep at the friction contact and its
state advanced by the model's exact update along the contact's increment
(:func:`structure_substep`); the encoder reads the configured side.  With ``structure=None`` (the
default) none of it is traced: the program is the rigid plant's, bit for bit.

At servo sample $k$ ($t_k = k T_s$): measure, compute $u_k$ (feedback + acceleration feedforward
``ff_mass · a_ref``), update the settling metrics with $e_k = r_k - x_{meas,k}$, then integrate the
plant to $t_{k+1}$.  Written for one trial; :mod:`niasa_jax.engine.batch` vmaps it.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from ..models import servo as servo_mod
from ..models import shaping as shaping_mod
from ..models import structure as structure_mod
from ..models.control import NIASA
from ..models.control.play import MIN_STEP_COUNTS
from ..models.friction import Dahl
from ..models.friction.base import Array
from .metrics import SettleMetrics, finish_metrics, init_metrics, update_metrics
from . import remat as remat_mod
from ..models.profiles import Cycloidal
from ..models.servo import ServoEffects


class StageParams(NamedTuple):
    mass: Array  # moving mass m [kg]
    viscous: Array  # viscous coefficient b [N s/m]
    force_limit: Array  # motor force saturation [N]
    encoder_resolution: Array  # encoder quantum q [m]; 0 = no quantisation
    encoder_phase: Array  # (x_target / q) mod 1 [-]
    noise_std: Array  # measurement noise standard deviation [m] (used when SimConfig.noise)


class TrialParams(NamedTuple):
    """Everything numeric about one trial (a pytree of scalars; vmapped over trials)."""

    stage: StageParams
    friction: Any  # parameters of SimConfig.friction (the true plant friction)
    controller: Any  # parameters of SimConfig.controller
    distance: Array  # signed move distance D = x_target − x_start [m]
    duration: Array  # move duration T [s]
    ff_mass: Array  # mass used by the acceleration feedforward [kg]; 0 turns it off
    friction0: Array  # initial true friction force [N]
    integral0: Array  # initial integral term [N] (holds friction0 at rest)
    model_force0: Array  # initial nominal-model friction force F̂0 [N] (NIASA)
    direction0: Array  # initial branch direction of the controller's model (±1)
    servo_period: Array  # T_s [s]
    noise_key: Array  # uint32[2] PRNG key data for measurement noise
    servo: Any = None  # niasa_jax.models.servo.ServoParams when SimConfig.servo has an effect on
    structure: Any = None  # niasa_jax.models.structure.StructureParams when SimConfig.structure is set
    shaping: Any = None  # niasa_jax.models.shaping.ShapingParams when SimConfig.shaping is set


@dataclass(frozen=True)
class SimConfig:
    """Static structure of a simulation: changing any field recompiles, changing a number does not."""

    friction: Any = field(default_factory=Dahl)
    controller: Any = field(default_factory=NIASA)
    profile: Any = field(default_factory=Cycloidal)
    n_steps: int = 4000  # servo periods simulated (move + settling record)
    substeps: int = 4  # plant substeps per servo period
    noise: bool = False  # add Gaussian measurement noise before quantisation
    unroll: int = 1  # lax.scan unroll factor (speed only; results identical)
    servo: ServoEffects = field(default_factory=ServoEffects)  # delay, DAC quantum, ripple, vibration (all off)
    straight_through: bool = False  # encoder quantiser differentiated as the identity (niasa_jax.studies.tune)
    remat: int = 0  # reverse-mode AD: 0 store every step, 1 recompute each step, S > 1 checkpoint S-step segments (engine/remat.py)
    materialise: bool = False  # encoder reading and force computed once per servo period (CPU speed only; same bits)
    structure: Any = None  # niasa_jax.models.structure.StructureConfig; None = the rigid mass (Verlet substeps)
    shaping: Any = None  # niasa_jax.models.shaping.ShapingConfig; None = the controller's command as it is


class PlantState(NamedTuple):
    position: Array  # x − x_target [m] (with structure: where the encoder is, before quantisation)
    velocity: Array  # [m/s] (with structure: the friction contact's)
    friction: Any  # friction-model state
    structure: Any = None  # niasa_jax.models.structure.StructureState with SimConfig.structure, else None


class Carry(NamedTuple):
    plant: PlantState
    controller: Any
    metrics: SettleMetrics
    servo: Any = None  # niasa_jax.models.servo.ServoState (computational delay only)
    shaping: Any = None  # niasa_jax.models.shaping.ShapingState (SimConfig.shaping only)


class TraceStep(NamedTuple):
    t: Array  # [s]
    reference: Array  # commanded position relative to target [m]
    position: Array  # true position relative to target [m]
    measurement: Array  # encoder position relative to target [m]
    force: Array  # motor force u [N]
    friction_force: Array  # true friction force F_r [N]
    velocity: Array  # [m/s]


def measure(x: Array, stage: StageParams, noise: Array | None = None, straight_through: bool = False) -> Array:
    """Encoder reading relative to the target: quantised absolute position (see module docstring).

    ``straight_through``: the same value, but differentiated as if the quantiser were the identity
    (its true derivative is 0 almost everywhere; see :mod:`niasa_jax.studies.tune`)."""
    if noise is not None:
        x = x + noise
    q = stage.encoder_resolution
    q_safe = jnp.where(q > 0, q, 1.0)
    quantised = q_safe * (jnp.round(x * (1.0 / q_safe) + stage.encoder_phase) - stage.encoder_phase)
    if straight_through:
        return x + jax.lax.stop_gradient(jnp.where(q > 0, quantised, x) - x)
    return jnp.where(q > 0, quantised, x)


def computed_once(x: Array, token: Array) -> Array:
    """``x`` itself, computed once into memory rather than inside every XLA:CPU fusion that reads it.

    XLA's CPU fusion copies a cheap elementwise producer into each consuming loop: the encoder
    reading and the motor force of a servo period were recomputed inside every substep's fusions
    and the metrics' (PID float64: 674 vector operations per two servo periods without this, 562
    with it; ``python benchmarks/hlo_counts.py``).  A conditional is not fusible, so its operand is
    computed once and its result read back.  ``token > 0`` always holds (the servo period [s]); the
    other branch, never taken, returns NaN only because a conditional with two identical branches
    is simplified away.  The arithmetic is unchanged, so are the bits (tests/test_montecarlo.py).
    Elsewhere than on CPU it is ``x`` (on a GPU a conditional on a device value waits for the host),
    and so it is, in effect, when ``token`` is a compile-time constant (the conditional is folded) or
    batched under ``vmap`` (it becomes a select, fused like any other op).
    """
    def barrier(a: Array, t: Array) -> Array:
        return jax.lax.cond(t > 0, lambda b: b, lambda b: jnp.full_like(b, jnp.nan), a)

    return jax.lax.platform_dependent(x, token, cpu=barrier, default=lambda a, t: a)


def plant_substep(friction_model: Any, fparams: Any, stage: StageParams, state: PlantState, u: Array,
                  h: Array, external: Any = None, t: Array = 0.0) -> PlantState:
    """One velocity-Verlet substep of m ẍ = u − F_r − b ẋ with the exact friction update.

    ``external(x, t)``: an extra force [N] (servo ripple/vibration, :mod:`niasa_jax.models.servo`) taken at
    the substep's start (x, t) and end (x', t + h); None adds nothing."""
    # Loop-invariant factors are grouped so that XLA hoists them out of the time loop (no division
    # per substep).
    m, b = stage.mass, stage.viscous
    kick = 0.5 * h / m
    f0 = friction_model.force(fparams, state.friction)
    u0 = u if external is None else u + external(state.position, t)
    v_half = state.velocity + kick * (u0 - f0 - b * state.velocity)
    x_new = state.position + h * v_half
    z_new = friction_model.update(fparams, state.friction, x_new - state.position, h)
    f1 = friction_model.force(fparams, z_new)
    u1 = u if external is None else u + external(x_new, t + h)
    # The viscous part of the closing half-kick is implicit in v' (trapezoidal): keeps the scheme
    # second order with b > 0.
    v_new = (v_half + kick * (u1 - f1)) * (1.0 / (1.0 + kick * b))
    return PlantState(x_new, v_new, z_new)


def structure_substep(friction_model: Any, fparams: Any, plant: structure_mod.StructurePlant, state: PlantState,
                      u: Array, h: Array, external: Any = None, t: Array = 0.0) -> PlantState:
    """One exact zero-order-hold substep of the structured plant (:mod:`niasa_jax.models.structure`).

    The command ``u`` (plus ``external`` at the encoder position and the substep's start) and the
    friction force at the substep's start are held over it; the friction state is then advanced by
    the model's exact update along the friction contact's increment $c_f(s' - s)$."""
    f0 = friction_model.force(fparams, state.friction)
    u0 = u if external is None else u + external(state.position, t)
    s = state.structure
    s_new = structure_mod.step(plant, s, u0, f0)
    dx = plant.c_friction @ (s_new.s - s.s)
    z_new = friction_model.update(fparams, state.friction, dx, h)
    return PlantState(structure_mod.encoder_position(plant, s_new), structure_mod.friction_velocity(plant, s_new),
                      z_new, s_new)


def initial_carry(config: SimConfig, p: TrialParams, tolerances: Array) -> Carry:
    x0 = -p.distance
    fz = config.friction.init(p.friction, p.friction0)
    if config.structure is None:
        plant = PlantState(x0, jnp.zeros_like(x0), fz)
    else:  # at rest, the encoder at x0, the motor force holding the initial friction force
        plant = PlantState(x0, jnp.zeros_like(x0), fz,
                           structure_mod.init(config.structure, p.structure, x0, p.friction0))
    meas0 = measure(x0, p.stage)
    ref0 = config.profile(jnp.zeros_like(x0), p.distance, p.duration).position
    ctrl = config.controller.init(p.controller, ref0 - meas0, meas0, p.integral0, p.model_force0, p.direction0)
    shp = None if config.shaping is None else shaping_mod.init(config.shaping, p.shaping, p.integral0)
    return Carry(plant, ctrl, init_metrics(tolerances, x0), servo_mod.init(config.servo, p.servo, p.integral0), shp)


def simulate(config: SimConfig, p: TrialParams, tolerances: Array, trace: bool = False):
    """Simulate one trial.

    Args:
        config: static structure (models, step counts).
        p: the trial's numbers.
        tolerances: settling bands [m], shape [K].
        trace: also return per-servo-sample :class:`TraceStep` arrays of length ``n_steps``.

    Returns:
        ``(result, trace)`` where ``result`` is a :class:`niasa_jax.engine.metrics.SettleResult` and
        ``trace`` is ``None`` unless requested.
    """
    dt = p.servo_period
    h = dt / config.substeps
    k_end = jnp.ceil(p.duration / dt - 1e-9).astype(jnp.int32)  # first sample at/after profile end
    direction = jnp.sign(p.distance)
    reversal_width = 2.0 * jnp.where(p.stage.encoder_resolution > 0, p.stage.encoder_resolution, 1e-12)
    reversal_min_step = MIN_STEP_COUNTS * p.stage.encoder_resolution
    key = jax.random.wrap_key_data(p.noise_key) if config.noise else None
    external = servo_mod.external_force(config.servo, p.servo)  # None when ripple and vibration are off
    once = (lambda x: computed_once(x, dt)) if config.materialise else (lambda x: x)
    if config.structure is None:
        substep = functools.partial(plant_substep, config.friction, p.friction, p.stage)
    else:  # A_d, B_d once per trial, outside the time loop
        substep = functools.partial(structure_substep, config.friction, p.friction,
                                    structure_mod.discretise(config.structure, p.structure, h))

    def body(carry: Carry, k: Array):
        t = k.astype(dt.dtype) * dt
        ref = config.profile(t, p.distance, p.duration)
        noise = (p.stage.noise_std * jax.random.normal(jax.random.fold_in(key, k), dtype=dt.dtype)  # type: ignore[arg-type]
                 if config.noise else None)  # (key is set exactly when config.noise)
        meas = once(measure(carry.plant.position, p.stage, noise, config.straight_through))
        u_fb, ctrl = config.controller.step(p.controller, carry.controller, ref.position, meas, dt)
        shp = carry.shaping
        if config.shaping is not None:  # loop shaping and the feedforward beyond the mass term
            u_fb, shp = shaping_mod.shape(config.shaping, p.shaping, shp, u_fb)
            jerk = ((config.profile(t + dt, p.distance, p.duration).acceleration - ref.acceleration) / dt
                    if config.shaping.jerk else jnp.zeros_like(t))
            u_fb = u_fb + shaping_mod.feedforward(config.shaping, p.shaping, ref.velocity, jerk)
        u = jnp.clip(u_fb + p.ff_mass * ref.acceleration, -p.stage.force_limit, p.stage.force_limit)
        u, servo_state = servo_mod.command(config.servo, p.servo, carry.servo, u)  # identity when off
        u = once(u)
        metrics = update_metrics(carry.metrics, k, k >= k_end, ref.position - meas, direction * meas,
                                 meas, reversal_width, reversal_min_step, tolerances)
        plant = carry.plant
        for j in range(config.substeps):
            plant = substep(plant, u, h, external, t + j * h)
        out = None
        if trace:
            out = TraceStep(t, ref.position, carry.plant.position, meas, u,
                            config.friction.force(p.friction, carry.plant.friction), carry.plant.velocity)
        return Carry(plant, ctrl, metrics, servo_state, shp), out

    carry0 = initial_carry(config, p, tolerances)
    steps = jnp.arange(config.n_steps, dtype=jnp.int32)
    carry, traces = remat_mod.scan(body, carry0, steps, int(config.remat), unroll=config.unroll)
    # The error at the last sample is the controller's prev_error (every controller keeps e_k).
    return finish_metrics(carry.metrics, carry.plant.position, carry.controller.prev_error, config.n_steps, dt,
                          p.duration, k_end), traces
