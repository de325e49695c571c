r"""Point-to-point motion profiles, evaluated relative to the move's target.

A profile is a normalised shape $p(\tau)$, $\tau = t/T \in [0, 1]$, rising smoothly from 0 to 1.  The
commanded position relative to the target is $r(t) - x_{\mathrm{target}} = -D\,(1 - p(\tau))$ with
signed distance $D = x_{\mathrm{target}} - x_{\mathrm{start}}$, and 0 after the move ends.

Both shapes here are point-symmetric, $1 - p(\tau) = p(1 - \tau)$, so the remaining distance is
computed as $p(1-\tau)$ directly: near the end of the move it is a small number computed without the
cancellation of $1 - p$ (this is what keeps a float32 path in target coordinates accurate to
picometres, see NOTES.md "numerical traps").

- ``Cycloidal`` (default): $p = \tau - \sin(2\pi\tau)/2\pi$; sinusoidal acceleration, peak
  $2\pi D/T^2$, bounded jerk.  5 mm in 154 ms: peak 1.32 m/s², 64.9 mm/s — the shape of the paper's
  Fig. 4 (smooth acceleration pulse up, then down).
- ``Poly7``: $p = 35\tau^4 - 84\tau^5 + 70\tau^6 - 20\tau^7$; zero velocity, acceleration and jerk at
  both ends (continuous jerk), peak acceleration $7.51\,D/T^2$.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax.numpy as jnp

from .friction.base import Array


class ProfilePoint(NamedTuple):
    position: Array  # commanded position relative to the target [m]
    velocity: Array  # [m/s]
    acceleration: Array  # [m/s^2]


def _theta_minus_sin(theta: Array) -> Array:
    """θ − sin θ without cancellation for small θ (series below 0.5, direct above)."""
    small = theta < 0.5
    ts = jnp.where(small, theta, 0.0)
    t2 = ts * ts
    series = ts * t2 / 6.0 * (1.0 - t2 / 20.0 * (1.0 - t2 / 42.0 * (1.0 - t2 / 72.0 * (1.0 - t2 / 110.0))))
    return jnp.where(small, series, theta - jnp.sin(theta))


@dataclass(frozen=True)
class Cycloidal:
    name: str = "cycloidal"

    def shape(self, u: Array) -> Array:
        """p(u) for u in [0, 1]."""
        return _theta_minus_sin(2.0 * jnp.pi * u) / (2.0 * jnp.pi)

    def __call__(self, t: Array, distance: Array, duration: Array) -> ProfilePoint:
        tau = jnp.clip(t / duration, 0.0, 1.0)
        moving = (t >= 0) & (t < duration)
        # remaining = p(1 − τ) = (θ' − sin θ')/2π with θ' = 2π(1 − τ) and sin θ' = −sin 2πτ: the
        # sine is shared; the series keeps it exact (no cancellation) near the end of the move.
        th = 2.0 * jnp.pi * (1.0 - tau)
        if tau.dtype == jnp.float32:
            # float32: sin 2πτ is off by up to half an ulp of its argument (2.4e-7 near 2π), which
            # is D·4e-8 ≈ 0.2 nm of remaining distance on a 5 mm move however close to the end;
            # in the second half take the same sine as −sin θ' (θ' small and exact).  Settling
            # times then agree with float64 on 99.5 (PID) / 99.7 % (NIASA) of trials at 3 nm with
            # an ideal encoder instead of 98.3 / 93.8 % (docs/fleet.md).  float64 is unchanged.
            s = jnp.sin(jnp.where(tau < 0.5, 2.0 * jnp.pi * tau, -th))
        else:
            s = jnp.sin(2.0 * jnp.pi * tau)
        c = jnp.cos(2.0 * jnp.pi * tau)
        remaining = jnp.where(th < 0.5, _theta_minus_sin(th), th + s) / (2.0 * jnp.pi)
        vel = distance / duration * (1.0 - c)
        acc = 2.0 * jnp.pi * distance / duration**2 * s
        zero = jnp.zeros_like(vel)
        pos = jnp.where(t < 0, -distance, -distance * remaining)
        return ProfilePoint(pos, jnp.where(moving, vel, zero), jnp.where(moving, acc, zero))


@dataclass(frozen=True)
class Poly7:
    name: str = "poly7"

    def shape(self, u: Array) -> Array:
        return u**4 * (35.0 + u * (-84.0 + u * (70.0 - 20.0 * u)))

    def __call__(self, t: Array, distance: Array, duration: Array) -> ProfilePoint:
        tau = jnp.clip(t / duration, 0.0, 1.0)
        moving = (t >= 0) & (t < duration)
        remaining = self.shape(1.0 - tau)
        # p'(u) = 140 u^3 (1-u)^3 ; p''(u) = 420 u^2 (1-u)^2 (1-2u)
        w = tau * (1.0 - tau)
        vel = distance / duration * 140.0 * w**3
        acc = distance / duration**2 * 420.0 * w**2 * (1.0 - 2.0 * tau)
        zero = jnp.zeros_like(vel)
        pos = jnp.where(t < 0, -distance, -distance * remaining)
        return ProfilePoint(pos, jnp.where(moving, vel, zero), jnp.where(moving, acc, zero))


PROFILES: dict[str, Cycloidal | Poly7] = {"cycloidal": Cycloidal(), "poly7": Poly7()}
