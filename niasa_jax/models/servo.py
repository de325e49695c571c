r"""Servo effects a real loop has and the paper's simulations leave out, each off by default.

- **Computational delay** (``delay``): the force computed from sample $k$ is applied from sample
  $k+1$ on (one servo period of transport delay: read, compute, write at the next interrupt).
  Before the first sample the amplifier holds the initial integral (the force holding the stage).
- **DAC / force quantisation** (``quantise``): the applied force is $\Delta_u\,\mathrm{round}(u/\Delta_u)$,
  $\Delta_u$ = ``force_lsb`` [N] (a 16-bit DAC over ±20 N: 0.61 mN).
- **Force ripple** (``ripple``): $A \sin(2\pi x_{abs}/p)$ [N] added to the motor force, periodic in
  the absolute position with period $p$ (magnet pitch, cogging); in target coordinates the phase is
  $2\pi x_{target}/p$, computed on the host in float64.
- **Floor vibration** (``vibration``): a band-limited disturbance force, a random-phase multisine
  $\sum_j a_j \sin(\omega_j t + \varphi_j)$ of :data:`VIBRATION_COMPONENTS` components with
  frequencies uniform in the band, uniform phases (the trial's own key) and $a_j = A\sqrt{2/J}$, so
  its RMS is $A$ and its spectrum lies exactly inside the band.

Ripple and vibration are forces on the moving mass, evaluated at each plant substep's ends
(position and time) inside the velocity-Verlet step; delay and quantisation act on the command once
per servo period.  Which effects exist is static (:class:`ServoEffects`, part of
:class:`niasa_jax.engine.simulate.SimConfig`); the numbers are a :class:`ServoParams` pytree.  With every
flag off the simulator runs exactly the code it runs without this module (tested bit for bit).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from .friction.base import Array

VIBRATION_COMPONENTS = 16


@dataclass(frozen=True)
class ServoEffects:
    """Static structure: which servo effects the simulation includes (each off by default)."""

    delay: bool = False
    quantise: bool = False
    ripple: bool = False
    vibration: bool = False

    @property
    def any(self) -> bool:
        return self.delay or self.quantise or self.ripple or self.vibration


class ServoParams(NamedTuple):
    force_lsb: Array  # DAC force quantum Δ_u [N]
    ripple_amplitude: Array  # A [N]
    ripple_wavenumber: Array  # 2π/p [rad/m]
    ripple_phase: Array  # 2π x_target/p mod 2π [rad]
    vibration_amplitude: Array  # a_j [N], shape [J]
    vibration_omega: Array  # ω_j [rad/s], shape [J]
    vibration_phase: Array  # φ_j [rad], shape [J]


class ServoState(NamedTuple):
    pending: Array  # the force computed at the previous sample, applied now (delay) [N]


def servo_params(key: jax.Array, *, force_lsb: Array, ripple_amplitude: Array, ripple_period: Array, target: Array,
                 vibration_rms: Array, band_low_hz: Array, band_high_hz: Array) -> ServoParams:
    """The numbers of one trial; the vibration's frequencies and phases are drawn from ``key``.
    ``target`` is the move's absolute target [m] (host precision, for the ripple's phase)."""
    dt = jnp.result_type(float)
    kf, kp = jax.random.split(key)
    k_r = 2.0 * jnp.pi / jnp.asarray(ripple_period, dt)
    f = band_low_hz + (band_high_hz - band_low_hz) * jax.random.uniform(kf, (VIBRATION_COMPONENTS,), dtype=dt)
    a = jnp.full((VIBRATION_COMPONENTS,), jnp.sqrt(2.0 / VIBRATION_COMPONENTS), dt) * vibration_rms
    return ServoParams(jnp.asarray(force_lsb, dt), jnp.asarray(ripple_amplitude, dt), k_r,
                       jnp.mod(k_r * jnp.asarray(target, dt), 2.0 * jnp.pi), a, 2.0 * jnp.pi * f,
                       2.0 * jnp.pi * jax.random.uniform(kp, (VIBRATION_COMPONENTS,), dtype=dt))


def init(effects: ServoEffects, params: ServoParams | None, force0: Array) -> ServoState | None:
    """The servo state before the first sample: the amplifier holds ``force0`` [N] (delay only)."""
    if not effects.delay:
        return None
    return ServoState(pending=_dac(effects, params, jnp.asarray(force0)))


def _dac(effects: ServoEffects, params: ServoParams | None, u: Array) -> Array:
    if not effects.quantise:
        return u
    assert params is not None  # quantise on: servo_params made them
    return params.force_lsb * jnp.round(u * (1.0 / params.force_lsb))


def command(effects: ServoEffects, params: ServoParams | None, state: ServoState | None,
            u: Array) -> tuple[Array, ServoState | None]:
    """(force applied over this servo period [N], new state) for the command ``u`` [N]."""
    u = _dac(effects, params, u)
    if not effects.delay:
        return u, state
    assert state is not None  # delay on: init made it
    return state.pending, ServoState(pending=u)


def external_force(effects: ServoEffects, params: ServoParams | None) -> Callable[[Array, Array], Array] | None:
    """``f(x, t)`` [N]: ripple at position ``x`` (relative to the target) plus vibration at time
    ``t`` [s], or None when neither is on (the plant then sees the command alone)."""
    if not (effects.ripple or effects.vibration):
        return None
    assert params is not None  # ripple or vibration on: servo_params made them

    def force(x: Array, t: Array) -> Array:
        out: Any = 0.0
        if effects.ripple:
            out = out + params.ripple_amplitude * jnp.sin(params.ripple_wavenumber * x + params.ripple_phase)
        if effects.vibration:
            out = out + jnp.sum(params.vibration_amplitude * jnp.sin(params.vibration_omega * t + params.vibration_phase))
        return out

    return force
