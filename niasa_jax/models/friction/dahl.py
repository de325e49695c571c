r"""Dahl friction (eq. 2 of the paper), integrated exactly along each increment.

$$\frac{dF_r}{dx} = \sigma \left(1 - \frac{F_r}{F_C}\operatorname{sgn}\dot x\right)^i$$

For monotone motion from force $F_0$ by a distance $|\Delta x|$ in direction $s = \operatorname{sgn}\Delta x$
the branch has a closed form.  With the normalised distance to saturation $y = 1 - sF/F_C \in [0, 2]$
and $a = \sigma |\Delta x| / F_C$:

- $i = 1$ (eqs. 20–23): $y' = y\,e^{-a}$, i.e. $F' = sF_C - (sF_C - F_0)\,e^{-a}$;
- $i \ne 1$ (the branch ODE $dy/da = -y^i$ is separable): $y'^{\,1-i} = y^{1-i} + (i-1)\,a$, with
  $y' = 0$ once the right side reaches 0 (possible for $i < 1$: saturation in finite distance).

Because the update only needs the current force, a new branch starts automatically at every
velocity reversal with the old branch's force as its $F_0$ (end of Section IV-C-3): composing exact
monotone updates *is* the branch-switching rule.  Units: σ [N/m], F_C [N], x [m].
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .base import Array


class DahlParams(NamedTuple):
    sigma: Array  # initial contact stiffness σ [N/m], > 0
    f_c: Array  # Coulomb level F_C [N], > 0


class DahlShapeParams(NamedTuple):
    sigma: Array  # initial contact stiffness σ [N/m], > 0
    f_c: Array  # Coulomb level F_C [N], > 0
    shape: Array  # shape factor i [-], > 0 (i = 1 is the classic Dahl model)


class DahlState(NamedTuple):
    force: Array  # friction force F_r [N], |F_r| <= F_C


# e^{-a} in float64 by range reduction and a polynomial (see exp_neg).
_LOG2E = 1.4426950408889634
_LN2_HI = 0.693145751953125  # ln 2 split in two so that n·_LN2_HI is exact for |n| < 2^11
_LN2_LO = 1.4286068203094173e-06
_TAYLOR = tuple(1.0 / math.factorial(i) for i in range(13, -1, -1))  # e^r, |r| <= ln2/2: truncation 4e-18
_A_MAX = 40.0  # beyond it 1 − e^{−a} rounds to 1 in float64 however e^{−a} is computed


@jax.custom_jvp
def exp_neg(a: Array) -> Array:
    r"""$e^{-a}$ for $a \ge 0$ in float64, within 1 ulp of glibc's ``exp`` (3e6 points on [0, 40]; XLA's: 2).

    XLA's float64 ``exp`` on CPU is a rational approximation with one division per element, and a
    vectorised division is several times slower than a multiply-add: this one is
    $e^{-a} = 2^n e^r$ with $n = \mathrm{round}(-a/\ln 2)$, $r = -a - n\ln 2$ (two-part $\ln 2$),
    $e^r$ by its degree-13 Taylor polynomial (Horner) and $2^n$ built in the exponent bits:
    multiply-adds only, ~20 % more float64 engine throughput (``benchmarks/roofline.py``).
    ``a`` is clamped to 40, where $1 - e^{-a}$ is already exactly 1, which keeps $2^n$ normal.
    Other precisions use ``jnp.exp`` (XLA's float32 ``exp`` has no division and is faster than this).
    Its derivative is defined as $-e^{-a}$ from the primal (``custom_jvp``), zero beyond the clamp.
    """
    a = jnp.asarray(a)
    if a.dtype != jnp.float64:
        return jnp.exp(-a)
    x = -jnp.minimum(a, _A_MAX)
    n = jnp.round(x * _LOG2E)
    r = (x - n * _LN2_HI) - n * _LN2_LO
    p = jnp.full_like(r, _TAYLOR[0])
    for c in _TAYLOR[1:]:
        p = p * r + c
    two_n = jax.lax.bitcast_convert_type(jax.lax.shift_left(n.astype(jnp.int64) + 1023, jnp.int64(52)), jnp.float64)
    return p * two_n


@exp_neg.defjvp
def _exp_neg_jvp(primals, tangents):
    # d/da e^{-a} = -e^{-a}, from the primal itself: one multiply per tangent instead of the
    # polynomial's derivative (measured: the per-sample tangents of the identifier's friction force
    # were 6x the cost of the force itself); zero beyond the clamp, as the clamped primal is constant
    (a,), (da,) = primals, tangents
    y = exp_neg(a)
    return y, jnp.where(jnp.asarray(a) < _A_MAX, -y * da, jnp.zeros_like(y))


def dahl_step(force: Array, dx: Array, sigma: Array, f_c: Array) -> Array:
    """Exact Dahl (i = 1) force after a straight increment ``dx`` [m] from ``force`` [N].

    Written as ``F + (sF_C − F)(1 − e^{−a})``: the increment is formed directly, and ``dx = 0``
    returns ``force`` exactly (s = 0).  ``1 − exp(−a)`` rather than ``−expm1(−a)``: for tiny ``a``
    it is off by one rounding of 1 (absolute 1e-16 F_C in float64), far below anything the force
    resolves, and ``exp`` is twice as fast as ``expm1`` on XLA CPU (measured); the exponential is
    :func:`exp_neg`.  ``σ/F_C`` is grouped so that XLA hoists it out of the time loop.
    """
    s = jnp.sign(dx)
    a = (sigma / f_c) * jnp.abs(dx)
    return force + (s * f_c - force) * (1.0 - exp_neg(a))


def dahl_shape_step(force: Array, dx: Array, sigma: Array, f_c: Array, shape: Array) -> Array:
    """Exact Dahl force for a general shape factor ``shape`` = i (i != 1), see module docstring."""
    s = jnp.where(dx >= 0, 1.0, -1.0).astype(jnp.result_type(force, dx))
    a = sigma * jnp.abs(dx) / f_c
    y = jnp.clip(1.0 - s * force / f_c, 0.0, 2.0)
    one_minus_i = 1.0 - shape
    # y^(1-i) is +inf at y = 0 for i > 1, which correctly keeps y' = 0 there.
    base = jnp.power(y, one_minus_i) - one_minus_i * a
    y_new = jnp.where(base > 0, jnp.power(jnp.where(base > 0, base, 1.0), 1.0 / one_minus_i), 0.0)
    y_new = jnp.where(jnp.isfinite(y_new), y_new, 0.0)
    f_new = s * f_c * (1.0 - y_new)
    return jnp.where(dx == 0, force, f_new)


@dataclass(frozen=True)
class Dahl:
    """Dahl model with shape factor i = 1 (the paper's choice), exact closed-form updates."""

    name: str = "dahl"

    @staticmethod
    def params(sigma: Array, f_c: Array) -> DahlParams:
        return DahlParams(sigma=jnp.asarray(sigma), f_c=jnp.asarray(f_c))

    def init(self, params: DahlParams, force0: Array) -> DahlState:
        return DahlState(force=jnp.clip(force0, -params.f_c, params.f_c))

    def update(self, params: DahlParams, state: DahlState, dx: Array, dt: Array) -> DahlState:
        del dt  # rate independent
        return DahlState(force=dahl_step(state.force, dx, params.sigma, params.f_c))

    def force(self, params: DahlParams, state: DahlState) -> Array:
        return state.force

    def stiffness(self, params: DahlParams, state: DahlState, direction: Array) -> Array:
        """dF/dx = σ(1 − s F/F_C) for continued motion in direction s (eqs. 22–23)."""
        return params.sigma * jnp.maximum(1.0 - direction * state.force / params.f_c, 0.0)

    def max_stiffness(self, params: DahlParams) -> Array:
        # Right after a reversal from saturation: σ(1 + 1) = 2σ.
        return 2.0 * params.sigma


@dataclass(frozen=True)
class DahlShape:
    """Dahl model with a general shape factor i (a parameter), exact separable-branch updates."""

    name: str = "dahl_shape"

    @staticmethod
    def params(sigma: Array, f_c: Array, shape: Array) -> DahlShapeParams:
        return DahlShapeParams(sigma=jnp.asarray(sigma), f_c=jnp.asarray(f_c), shape=jnp.asarray(shape))

    def init(self, params: DahlShapeParams, force0: Array) -> DahlState:
        return DahlState(force=jnp.clip(force0, -params.f_c, params.f_c))

    def update(self, params: DahlShapeParams, state: DahlState, dx: Array, dt: Array) -> DahlState:
        del dt
        return DahlState(force=dahl_shape_step(state.force, dx, params.sigma, params.f_c, params.shape))

    def force(self, params: DahlShapeParams, state: DahlState) -> Array:
        return state.force

    def stiffness(self, params: DahlShapeParams, state: DahlState, direction: Array) -> Array:
        y = jnp.maximum(1.0 - direction * state.force / params.f_c, 0.0)
        return params.sigma * jnp.power(y, params.shape)

    def max_stiffness(self, params: DahlShapeParams) -> Array:
        return params.sigma * jnp.power(2.0, params.shape)
