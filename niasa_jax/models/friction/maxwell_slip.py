r"""Maxwell-slip (generalised elasto-plastic) friction: N elementary springs with break forces.

Element j is a spring of stiffness $k_j$ whose force saturates at $\pm f_j$:
$z_j \leftarrow \operatorname{clip}(z_j + k_j\,\Delta x, -f_j, f_j)$, exact for any monotone increment;
$F = \sum_j z_j$.  It shows hysteresis with non-local memory, which the Dahl model does not, so it is a
fair "true" plant for testing a controller that assumes Dahl.

:func:`maxwell_slip_like_dahl` picks elements whose virgin curve follows Dahl's
$F_C(1-e^{-\sigma x/F_C})$, with initial stiffness σ and saturation level F_C, so the two models share
their headline parameters but not their shape.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from .base import Array


class MaxwellSlipParams(NamedTuple):
    stiffness: Array  # k_j [N/m], shape [N]
    break_force: Array  # f_j [N], shape [N]


class MaxwellSlipState(NamedTuple):
    element_force: Array  # z_j [N], shape [N]


def maxwell_slip_like_dahl(sigma: Array, f_c: Array, n_elements: int = 8) -> MaxwellSlipParams:
    """Elements whose virgin curve interpolates Dahl's: Σk = σ and Σf = F_C.

    Break displacements ``d_j`` are spaced over (0, 4 F_C/σ]; ``k_j`` is the drop of Dahl's tangent
    stiffness σ e^{−σx/F_C} across element j's interval (the last element takes the remainder, so
    Σk_j = σ exactly), and ``f_j = k_j d_j`` rescaled so that Σf_j = F_C.
    """
    sigma = jnp.asarray(sigma)
    f_c = jnp.asarray(f_c)
    u = (np.arange(1, n_elements + 1) / n_elements) * 4.0  # break distance in units of F_C/σ
    edges = np.concatenate([[0.0], 0.5 * (u[:-1] + u[1:]), [np.inf]])
    w = np.exp(-edges[:-1]) - np.exp(-edges[1:])  # fraction of σ per element, sums to 1
    w = jnp.asarray(w / w.sum())
    k = sigma[..., None] * w
    f = k * (jnp.asarray(u) * (f_c / sigma)[..., None])
    f = f * (f_c / jnp.sum(f, axis=-1))[..., None]
    return MaxwellSlipParams(stiffness=k, break_force=f)


@dataclass(frozen=True)
class MaxwellSlip:
    name: str = "maxwell_slip"

    def init(self, params: MaxwellSlipParams, force0: Array) -> MaxwellSlipState:
        # Every element at the same fraction of its break force: total force force0.
        frac = jnp.clip(force0 / jnp.sum(params.break_force, axis=-1), -1.0, 1.0)
        return MaxwellSlipState(element_force=params.break_force * frac[..., None])

    def update(self, params: MaxwellSlipParams, state: MaxwellSlipState, dx: Array, dt: Array) -> MaxwellSlipState:
        del dt
        z = jnp.clip(state.element_force + params.stiffness * jnp.asarray(dx)[..., None], -params.break_force, params.break_force)
        return MaxwellSlipState(element_force=z)

    def force(self, params: MaxwellSlipParams, state: MaxwellSlipState) -> Array:
        return jnp.sum(state.element_force, axis=-1)

    def stiffness(self, params: MaxwellSlipParams, state: MaxwellSlipState, direction: Array) -> Array:
        d = jnp.asarray(direction)[..., None]
        sticking = d * state.element_force < params.break_force
        return jnp.sum(jnp.where(sticking, params.stiffness, 0.0), axis=-1)

    def max_stiffness(self, params: MaxwellSlipParams) -> Array:
        return jnp.sum(params.stiffness, axis=-1)
