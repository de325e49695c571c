r"""LuGre friction (Canudas de Wit et al., 1995), exact for a constant-velocity increment.

$$\dot z = v - \frac{\sigma_0 |v|}{g(v)} z,\qquad g(v) = F_C + (F_S - F_C)\,e^{-(v/v_s)^2},\qquad
F = \sigma_0 z + \sigma_1 \dot z + \sigma_2 v.$$

Over a substep the plant moves by $\Delta x$ in time $h$ along a straight line, so $v = \Delta x/h$
is constant and the bristle ODE is linear with constant coefficients: with
$z_{ss} = \operatorname{sgn}(v)\,g(v)/\sigma_0$,

$$z' = z_{ss} + (z - z_{ss})\,e^{-\sigma_0|\Delta x|/g(v)}$$

exactly (no stiff explicit step), and $\dot z$ is taken as the substep mean $(z' - z)/h$.  The
state keeps $z$ and the force of the last substep.  Rate dependent (Stribeck, bristle damping),
unlike Dahl: a fair "true" plant for a controller that assumes Dahl.  The viscous term $\sigma_2 v$
is left to the stage's own viscous coefficient, so ``sigma2`` defaults to 0 here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax.numpy as jnp

from .base import Array


class LuGreParams(NamedTuple):
    sigma0: Array  # bristle stiffness σ0 [N/m] (plays the role of Dahl's σ)
    sigma1: Array  # bristle damping σ1 [N s/m]
    sigma2: Array  # viscous coefficient σ2 [N s/m]
    f_c: Array  # Coulomb level F_C [N]
    f_s: Array  # static (Stribeck peak) level F_S >= F_C [N]
    v_s: Array  # Stribeck velocity v_s [m/s]


class LuGreState(NamedTuple):
    z: Array  # mean bristle deflection [m]
    force: Array  # friction force of the last substep [N]


@dataclass(frozen=True)
class LuGre:
    name: str = "lugre"

    @staticmethod
    def params(sigma0: Array, f_c: Array, *, sigma1: Array = 0.0, sigma2: Array = 0.0, stribeck_ratio: Array = 1.2,
               v_s: Array = 1e-3) -> LuGreParams:
        f_c = jnp.asarray(f_c)
        return LuGreParams(jnp.asarray(sigma0), jnp.asarray(sigma1), jnp.asarray(sigma2), f_c,
                           f_c * jnp.asarray(stribeck_ratio), jnp.asarray(v_s))

    def _g(self, p: LuGreParams, v: Array) -> Array:
        return p.f_c + (p.f_s - p.f_c) * jnp.exp(-jnp.square(v / p.v_s))

    def init(self, params: LuGreParams, force0: Array) -> LuGreState:
        f0 = jnp.clip(force0, -params.f_c, params.f_c)
        return LuGreState(z=f0 / params.sigma0, force=f0)

    def update(self, params: LuGreParams, state: LuGreState, dx: Array, dt: Array) -> LuGreState:
        v = dx / dt
        g = self._g(params, v)
        z_ss = jnp.sign(dx) * g / params.sigma0
        z_new = z_ss + (state.z - z_ss) * jnp.exp(-params.sigma0 * jnp.abs(dx) / g)
        zdot = (z_new - state.z) / dt
        force = params.sigma0 * z_new + params.sigma1 * zdot + params.sigma2 * v
        return LuGreState(z=z_new, force=force)

    def force(self, params: LuGreParams, state: LuGreState) -> Array:
        return state.force

    def stiffness(self, params: LuGreParams, state: LuGreState, direction: Array) -> Array:
        """Quasi-static tangent σ0(1 − s σ0 z/F_C) for slow motion in ``direction``."""
        return params.sigma0 * jnp.maximum(1.0 - direction * params.sigma0 * state.z / params.f_c, 0.0)

    def max_stiffness(self, params: LuGreParams) -> Array:
        # reversal from the Stribeck-level deflection F_S/σ0 at slow speed: σ0 (1 + F_S/F_C)
        return params.sigma0 * (1.0 + params.f_s / params.f_c)
