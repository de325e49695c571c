r"""Reference pieces for the servo tests, written from the paper's equations; imports nothing from
``niasa_jax`` (so a shared mistake in the package cannot hide in both sides of a comparison).

* Dahl friction, shape factor i = 1, one monotone increment from force ``F0`` (paper eqs. 20/21):
  $F = sF_C - (sF_C - F_0)\exp(-\sigma|\Delta x|/F_C)$ with $s = \operatorname{sgn}\Delta x$; no
  motion leaves the force unchanged.
* Cycloidal move of distance ``D`` [m] over ``T`` [s] (the README's default profile): position from
  the start $D(\tau - \sin(2\pi\tau)/2\pi)$, acceleration $2\pi D\sin(2\pi\tau)/T^2$,
  $\tau = \operatorname{clip}(t/T, 0, 1)$.  Here in target coordinates (the move ends at 0).
"""

from __future__ import annotations

import math


def dahl_step(force: float, dx: float, sigma: float, f_c: float) -> float:
    """Dahl (i = 1) force [N] after the straight displacement ``dx`` [m] from ``force`` (eqs. 20/21)."""
    if dx == 0.0:
        return force
    s_fc = math.copysign(f_c, dx)
    return s_fc - (s_fc - force) * math.exp(-sigma * abs(dx) / f_c)


def cycloid_target_coords(t: float, distance: float, duration: float) -> tuple[float, float]:
    """Reference position [m] relative to the target and reference acceleration [m/s²] at time ``t``
    of a cycloidal move that starts at −``distance`` at t = 0 and ends at 0 at t = ``duration``."""
    tau = min(max(t / duration, 0.0), 1.0)
    from_start = distance * (tau - math.sin(2 * math.pi * tau) / (2 * math.pi))
    acc = 2 * math.pi * distance / duration**2 * math.sin(2 * math.pi * tau) if t < duration else 0.0
    return -distance + from_start, acc
