r"""Generalized Maxwell-slip (GMS) friction with a Stribeck sliding curve (Al-Bender, Lampaert and
Swevers, IEEE TAC 2005).

N elements in parallel, element $j$ a spring of stiffness $k_j$ carrying force $F_j$; the friction
force is $F = \sum_j F_j$.  Each element either **sticks**, $\dot F_j = k_j v$, until its force
reaches its share of the Stribeck curve $L_j(v) = \alpha_j\,s(v)$,

$$s(v) = F_C + (F_S - F_C)\,e^{-|v/v_s|^{\delta}},\qquad \textstyle\sum_j \alpha_j = 1,$$

or **slips**, following the curve with the lag of the GMS slip law
$\dot F_j = \operatorname{sgn}(v)\,C\,(\alpha_j - F_j/s(v))$, i.e. relaxing towards
$\operatorname{sgn}(v)\,L_j(v)$ with time constant $s(v)/C$ (``attraction`` C [N/s]).  A slipping
element sticks again when the motion stops or reverses.  In steady sliding the force is $s(v)$:
the static level F_S at low speed falling to F_C — the Stribeck curve the elastoplastic elements
of :mod:`niasa_jax.models.friction.maxwell_slip` lack (with F_S = F_C this model *is* that one, tested).

**Update** for one substep, a straight increment $\Delta x$ in time $h$ (constant $v = \Delta x/h$,
so $s(v)$ and every level are constant): a slipping element moving on in its direction, or a
sticking one already beyond its (lowered) level, relaxes exactly,
$F_j' = sL_j + (F_j - sL_j)\,e^{-Ch/s(v)}$; a sticking element moves elastically, $F_j + k_j\Delta x$,
and if that reaches $sL_j$ it stops there and slips (the relaxation's fixed point: exact for the
rest of the substep).  Every branch is exact for the constant-velocity increment and a convex
combination, so the update is unconditionally stable.  Tested against a 1000×-substepped slow loop.

Element stiffnesses and break levels follow Dahl's virgin curve as for Maxwell-slip
(:func:`niasa_jax.models.friction.maxwell_slip.maxwell_slip_like_dahl`: Σk = σ, α_j = f_j/F_C).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax.numpy as jnp

from .base import Array
from .maxwell_slip import maxwell_slip_like_dahl


class GMSParams(NamedTuple):
    stiffness: Array  # k_j [N/m], shape [N]
    alpha: Array  # α_j [-], shape [N], Σα = 1
    f_c: Array  # Coulomb level F_C [N]
    f_s: Array  # static (Stribeck peak) level F_S >= F_C [N]
    v_s: Array  # Stribeck velocity [m/s]
    exponent: Array  # Stribeck shape δ [-] (2: Gaussian)
    attraction: Array  # C [N/s]: slipping elements follow s(v) with time constant s(v)/C


class GMSState(NamedTuple):
    element_force: Array  # F_j [N], shape [N]
    slipping: Array  # bool[N]


def gms_params(sigma: Array, f_c: Array, n_elements: int = 8, *, stribeck_ratio: Array = 1.3, v_s: Array = 1e-3,
               exponent: Array = 2.0, attraction: Array = 60.0) -> GMSParams:
    """GMS elements on Dahl's virgin curve (σ, F_C) with F_S = ``stribeck_ratio`` · F_C."""
    ms = maxwell_slip_like_dahl(sigma, f_c, n_elements)
    f_c = jnp.asarray(f_c)
    alpha = ms.break_force / f_c[..., None]
    return GMSParams(ms.stiffness, alpha, f_c, f_c * jnp.asarray(stribeck_ratio), jnp.asarray(v_s),
                     jnp.asarray(exponent), jnp.asarray(attraction))


@dataclass(frozen=True)
class GMS:
    name: str = "gms"

    @staticmethod
    def sliding_curve(p: GMSParams, v: Array) -> Array:
        """s(v) [N]: the steady sliding force at speed |v|."""
        return p.f_c + (p.f_s - p.f_c) * jnp.exp(-jnp.power(jnp.abs(v / p.v_s), p.exponent))

    def init(self, params: GMSParams, force0: Array) -> GMSState:
        # Every element at the same fraction of its level F_C α_j (the state a slide at speed
        # leaves): total force force0, all sticking.
        f = params.alpha * jnp.clip(force0, -params.f_c, params.f_c)
        return GMSState(element_force=f, slipping=jnp.zeros_like(f, dtype=bool))  # (varies like f under shard_map)

    def update(self, params: GMSParams, state: GMSState, dx: Array, dt: Array) -> GMSState:
        s = jnp.sign(dx)
        s_v = self.sliding_curve(params, dx / dt)
        target = s * params.alpha * s_v  # sL_j: each element's level in the direction of motion
        f = state.element_force
        beyond = s * f >= s * target  # at or past its level (the level fell as the speed rose)
        relax = (state.slipping & (s * f > 0)) | beyond
        f_relax = target + (f - target) * jnp.exp(-params.attraction * dt / s_v)
        f_stick = f + params.stiffness * dx
        hits = s * f_stick >= s * target
        f_new = jnp.where(relax, f_relax, jnp.where(hits, target, f_stick))
        moving = s != 0
        return GMSState(element_force=jnp.where(moving, f_new, f), slipping=moving & (relax | hits))

    def force(self, params: GMSParams, state: GMSState) -> Array:
        return jnp.sum(state.element_force, axis=-1)

    def stiffness(self, params: GMSParams, state: GMSState, direction: Array) -> Array:
        """Σ k_j over the elements that stick for slow motion in ``direction`` (below α_j F_S)."""
        sticking = direction * state.element_force < params.alpha * params.f_s
        return jnp.sum(jnp.where(sticking, params.stiffness, 0.0), axis=-1)

    def max_stiffness(self, params: GMSParams) -> Array:
        return jnp.sum(params.stiffness, axis=-1)
