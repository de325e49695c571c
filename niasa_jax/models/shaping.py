r"""Loop shaping on the controller's command, and feedforward beyond the mass term (``[shaping]``, off by default).

The feedback command $u_{fb}$ of the controller (PID or PID + NIASA) passes, in this order, through

- a **first-order low-pass** (``lowpass``): $y_k = y_{k-1} + \alpha (u_k - y_{k-1})$,
  $\alpha = 1 - e^{-2\pi f_{lp} T_s}$;
- a **notch** (``notch``): the bilinear transform, prewarped at $\omega = 2\pi f_n$, of
  $(s^2 + 2\zeta_z\omega s + \omega^2)/(s^2 + 2\zeta_p\omega s + \omega^2)$, realised in direct
  form II transposed;

then the feedforward is added to it: the mass term $s_m\,\hat m\,a_{ref}$ of the engine (``[feedforward]``,
its mass scaled by ``feedforward_mass_scale`` $s_m$), **velocity** $k_v v_{ref}$ and **jerk**
$k_j (a_{ref}(t + T_s) - a_{ref}(t))/T_s$ (``velocity``, ``jerk``).  Both filters start at rest at
the initial command (the force holding the stage), so a still stage stays still.

Which parts exist is static (:class:`ShapingConfig`, part of
:class:`niasa_jax.engine.simulate.SimConfig`; ``None`` there: the simulator runs exactly the code it
runs without this module); the numbers are a :class:`ShapingParams` pytree.  The same filter, as
$(b, a)$ in $z^{-1}$, is what :mod:`niasa_jax.studies.margins` multiplies the controller by
(:func:`transfer`).  ``niasa tune --shaping`` tunes these numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax.numpy as jnp

from .friction.base import Array


@dataclass(frozen=True)
class ShapingConfig:
    """Static structure: which filters and feedforward terms are in the loop."""

    lowpass: bool = False
    notch: bool = False
    velocity: bool = False
    jerk: bool = False


class ShapingParams(NamedTuple):
    lowpass_alpha: Array  # α = 1 − exp(−2π f_lp T_s) [-]
    notch_b: Array  # [3] numerator in z⁻¹ (a0 = 1)
    notch_a: Array  # [2] denominator a1, a2
    mass_scale: Array  # s_m: multiplies the acceleration feedforward's mass [-]
    velocity_gain: Array  # k_v [N s/m]
    jerk_gain: Array  # k_j [N s³/m] = [kg s]


class ShapingState(NamedTuple):
    lowpass: Array  # the low-pass output y_{k−1} [N]
    notch: Array  # [2] direct form II transposed states [N]


def lowpass_alpha(frequency_hz: Any, servo_period: Any) -> Any:
    """α = 1 − e^{−2π f T_s} of the first-order low-pass (NumPy or JAX numbers)."""
    return 1.0 - jnp.exp(-2.0 * jnp.pi * frequency_hz * servo_period)


def _notch_terms(w: Any, k: Any, zeta_zero: Any, zeta_pole: Any) -> tuple[tuple[Any, Any, Any], tuple[Any, Any], Any]:
    """The bilinear notch's numerator terms (b0, b1, b2), denominator terms (a1, a2) and a0, before
    the division by a0; ω [rad/s], k = ω / tan(ω T_s / 2) (prewarping).  Plain arithmetic, so the
    traced filter and the host-float :func:`transfer` share it."""
    return ((k * k + 2.0 * zeta_zero * w * k + w * w, 2.0 * (w * w - k * k), k * k - 2.0 * zeta_zero * w * k + w * w),
            (2.0 * (w * w - k * k), k * k - 2.0 * zeta_pole * w * k + w * w), k * k + 2.0 * zeta_pole * w * k + w * w)


def notch_coefficients(frequency_hz: Any, zeta_zero: Any, zeta_pole: Any, servo_period: Any) -> tuple[Any, Any]:
    """(b [3], a [a1, a2]) of the prewarped bilinear notch (module docstring)."""
    w = 2.0 * jnp.pi * frequency_hz
    k = w / jnp.tan(w * servo_period / 2.0)
    nb, na, a0 = _notch_terms(w, k, zeta_zero, zeta_pole)
    return jnp.stack(nb) / a0, jnp.stack(na) / a0


def shaping_params(servo_period: Any, *, lowpass_hz: Any, notch_hz: Any, notch_zeta_zero: Any, notch_zeta_pole: Any,
                   mass_scale: Any, velocity_gain: Any, jerk_gain: Any) -> ShapingParams:
    """The numbers from the ``[shaping]`` keys (a filter whose frequency is 0 gets neutral numbers;
    it is out of the loop by :class:`ShapingConfig` anyway)."""
    dt = jnp.result_type(float)
    ts = jnp.asarray(servo_period, dt)
    f_n = jnp.asarray(notch_hz, dt)
    b, a = notch_coefficients(jnp.where(f_n > 0, f_n, 1.0), jnp.asarray(notch_zeta_zero, dt),
                              jnp.asarray(notch_zeta_pole, dt), ts)
    return ShapingParams(lowpass_alpha(jnp.asarray(lowpass_hz, dt), ts), b, a, jnp.asarray(mass_scale, dt),
                         jnp.asarray(velocity_gain, dt), jnp.asarray(jerk_gain, dt))


def init(config: ShapingConfig, params: ShapingParams, u0: Array) -> ShapingState:
    """Both filters at rest with input and output ``u0`` [N]."""
    b, a = params.notch_b, params.notch_a
    u0 = jnp.asarray(u0)
    return ShapingState(lowpass=u0, notch=jnp.stack([u0 * (1.0 - b[0]), u0 * (b[2] - a[1])]))


def shape(config: ShapingConfig, params: ShapingParams, state: ShapingState, u: Array) -> tuple[Array, ShapingState]:
    """(the filtered feedback command [N], new state)."""
    y_lp, nst = state.lowpass, state.notch
    if config.lowpass:
        y_lp = y_lp + params.lowpass_alpha * (u - y_lp)
        u = y_lp
    if config.notch:
        b, a = params.notch_b, params.notch_a
        y = b[0] * u + nst[0]
        nst = jnp.stack([b[1] * u - a[0] * y + nst[1], b[2] * u - a[1] * y])
        u = y
    return u, ShapingState(y_lp, nst)


def feedforward(config: ShapingConfig, params: ShapingParams, velocity: Array, jerk: Array) -> Array:
    """The velocity and jerk feedforward [N] (0 when neither is in the loop)."""
    out: Any = jnp.zeros_like(velocity)
    if config.velocity:
        out = out + params.velocity_gain * velocity
    if config.jerk:
        out = out + params.jerk_gain * jerk
    return out


def transfer(config: ShapingConfig, *, servo_period: float, lowpass_hz: float, notch_hz: float, notch_zeta_zero: float,
             notch_zeta_pole: float) -> tuple[tuple[float, ...], tuple[float, ...]] | None:
    """The filters as (b, a) in powers of z⁻¹ (host floats, float64), None without any: the
    ``shaping`` of :class:`niasa_jax.studies.margins.PIDLoop`."""
    import numpy as np

    b, a = np.array([1.0]), np.array([1.0])
    if config.lowpass:
        al = 1.0 - math.exp(-2.0 * math.pi * lowpass_hz * servo_period)
        b, a = np.convolve(b, [al]), np.convolve(a, [1.0, al - 1.0])
    if config.notch:
        w = 2.0 * math.pi * notch_hz
        k = w / math.tan(w * servo_period / 2.0)
        num, den, a0 = _notch_terms(w, k, notch_zeta_zero, notch_zeta_pole)
        b, a = np.convolve(b, [x / a0 for x in num]), np.convolve(a, [1.0] + [x / a0 for x in den])
    if not (config.lowpass or config.notch):
        return None
    return tuple(b.tolist()), tuple(a.tolist())
