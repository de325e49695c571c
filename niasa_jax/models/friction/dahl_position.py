r"""Dahl friction whose σ and F_C vary smoothly along the travel (rolling elements, preload, wear).

$$\frac{dF_r}{dx} = \sigma(x)\left(1 - \frac{F_r}{F_C(x)}\operatorname{sgn}\dot x\right),\qquad
\sigma(x) = \sigma_0\,(1 + a_\sigma\,\xi_\sigma(x)),\quad F_C(x) = F_{C0}\,(1 + a_F\,\xi_F(x)),$$

with smooth random profiles $\xi(x) = \sum_j w_j \sin(k_j x + \varphi_j)$, $\sum_j |w_j| = 1$ (so
$|\xi| \le 1$ and the amplitudes $a < 1$ bound σ and F_C away from 0).  Wavenumbers, phases and
weights are drawn from the trial's own key (:func:`random_profile_params`): a trial's profile
depends only on (seed, index).  σ_0 and F_C0 are the trial's headline σ and F_C (the profile means).

**Update.**  Along a monotone increment in direction $s$ the ODE is linear,
$dF/d\xi = \lambda(x)\,(g(x) - F)$ with $\lambda = \sigma/F_C$ (the inverse pre-rolling length) and
$g = sF_C(x)$, $\xi = |x - x_0|$.  The update holds λ at the mean of its end values and takes $g$
linear between them (the profile's shortest wavelength is millimetres; one plant substep moves at
most a few µm), and integrates *that* exactly (an exponential integrator with first-order hold):
with $a = \lambda|\Delta x|$ and $\varphi = (1 - e^{-a})/a$,

$$F' = g_1 + (F - g_0)\,e^{-a} - (g_1 - g_0)\,\varphi
     = (1-\varphi)\,g_1 + (\varphi - e^{-a})\,g_0 + e^{-a} F,$$

a convex combination of $F$ and the two end levels $\pm F_C$: unconditionally stable, second order
in $k|\Delta x|$ both in pre-rolling ($a \ll 1$) and in sliding ($a \gg 1$, where it gives the
correct lag $g' / \lambda$ behind a changing $F_C$; a frozen-coefficient step would be first
order there).  Tested against ``solve_ivp`` of the x-dependent ODE, order 2 measured.  The state
keeps $F_C$ and λ at the current position, so each update evaluates the profile once.

Positions are relative to the move's target (like the plant's): the phases are shifted on the
host by $k_j x_{target}$ in float64, and the state carries the contact position starting at
``x0`` (the move's start relative to the target).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .base import Array


class DahlPositionParams(NamedTuple):
    sigma: Array  # σ_0, mean contact stiffness [N/m]
    f_c: Array  # F_C0, mean Coulomb level [N]
    sigma_amplitude: Array  # a_σ [-], < 1
    f_c_amplitude: Array  # a_F [-], < 1
    wavenumber: Array  # k_j [rad/m], shape [J]
    sigma_weight: Array  # w_j of ξ_σ, shape [J], Σ|w| = 1
    sigma_phase: Array  # φ_j of ξ_σ in target coordinates [rad], shape [J]
    f_c_weight: Array  # shape [J]
    f_c_phase: Array  # [rad], shape [J]
    x0: Array  # initial contact position relative to the target [m]


class DahlPositionState(NamedTuple):
    force: Array  # friction force F_r [N]
    position: Array  # contact position relative to the target [m]
    f_c: Array  # F_C(position) [N]
    rate: Array  # λ = σ/F_C at position [1/m]


def profile(p: DahlPositionParams, x: Array) -> tuple[Array, Array]:
    """(σ(x) [N/m], F_C(x) [N]) at position ``x`` relative to the target."""
    kx = p.wavenumber * jnp.asarray(x)[..., None]
    xi_s = jnp.sum(p.sigma_weight * jnp.sin(kx + p.sigma_phase), axis=-1)
    xi_f = jnp.sum(p.f_c_weight * jnp.sin(kx + p.f_c_phase), axis=-1)
    return p.sigma * (1.0 + p.sigma_amplitude * xi_s), p.f_c * (1.0 + p.f_c_amplitude * xi_f)


def random_profile_params(key: jax.Array, sigma: Array, f_c: Array, *, sigma_amplitude: Array, f_c_amplitude: Array,
                          wavelength_min: Array, wavelength_max: Array, n_components: int, target: Array = 0.0,
                          x0: Array = 0.0) -> DahlPositionParams:
    """A smooth random profile: ``n_components`` sines with log-uniform wavelengths in
    [``wavelength_min``, ``wavelength_max``] [m], uniform phases (absolute coordinates), normal
    weights normalised to Σ|w| = 1.  ``target`` is the move's absolute target position [m] (the
    phases are shifted into target coordinates here, in the caller's precision: float64 on the
    host), ``x0`` the contact's start relative to the target [m]."""
    sigma = jnp.asarray(sigma)
    dt = sigma.dtype
    kl, kps, kpf, kws, kwf = jax.random.split(key, 5)
    lo, hi = jnp.log(jnp.asarray(wavelength_min, dt)), jnp.log(jnp.asarray(wavelength_max, dt))
    lam = jnp.exp(lo + (hi - lo) * jax.random.uniform(kl, (n_components,), dtype=dt))
    k = 2.0 * jnp.pi / lam
    shift = jnp.mod(k * jnp.asarray(target, dt), 2.0 * jnp.pi)

    def weights(kw):
        w = jax.random.normal(kw, (n_components,), dtype=dt)
        return w / jnp.sum(jnp.abs(w))

    def phases(kp):
        return jnp.mod(2.0 * jnp.pi * jax.random.uniform(kp, (n_components,), dtype=dt) + shift, 2.0 * jnp.pi)

    return DahlPositionParams(sigma, jnp.asarray(f_c, dt), jnp.asarray(sigma_amplitude, dt),
                              jnp.asarray(f_c_amplitude, dt), k, weights(kws), phases(kps), weights(kwf), phases(kpf),
                              jnp.asarray(x0, dt))


@dataclass(frozen=True)
class DahlPosition:
    """Dahl (i = 1) with σ(x), F_C(x) along the travel; exponential first-order-hold update (module docstring)."""

    name: str = "dahl_position"

    def init(self, params: DahlPositionParams, force0: Array) -> DahlPositionState:
        x0 = jnp.broadcast_to(params.x0, jnp.shape(force0)).astype(jnp.result_type(force0, params.x0))
        sigma, f_c = profile(params, x0)
        return DahlPositionState(jnp.clip(force0, -f_c, f_c), x0, f_c, sigma / f_c)

    def update(self, params: DahlPositionParams, state: DahlPositionState, dx: Array, dt: Array) -> DahlPositionState:
        del dt  # rate independent
        x1 = state.position + dx
        sigma1, f_c1 = profile(params, x1)
        rate1 = sigma1 / f_c1
        a = 0.5 * (state.rate + rate1) * jnp.abs(dx)
        one_minus_e = 1.0 - jnp.exp(-a)
        # 1 − φ = 1 − (1 − e^{−a})/a, by its series where the quotient would cancel.
        a_safe = jnp.where(a > 1e-2, a, 1.0)
        one_minus_phi = jnp.where(a > 1e-2, 1.0 - one_minus_e / a_safe, 0.5 * a * (1.0 - a / 3.0 * (1.0 - 0.25 * a)))
        s = jnp.sign(dx)
        g0, g1 = s * state.f_c, s * f_c1
        # The increment is formed directly: dx = 0 returns the force exactly (s = 0, a = 0).
        force = state.force + (g0 - state.force) * one_minus_e + (g1 - g0) * one_minus_phi
        return DahlPositionState(force, x1, f_c1, rate1)

    def force(self, params: DahlPositionParams, state: DahlPositionState) -> Array:
        return state.force

    def stiffness(self, params: DahlPositionParams, state: DahlPositionState, direction: Array) -> Array:
        sigma, f_c = profile(params, state.position)
        return sigma * jnp.maximum(1.0 - direction * state.force / f_c, 0.0)

    def max_stiffness(self, params: DahlPositionParams) -> Array:
        return 2.0 * params.sigma * (1.0 + params.sigma_amplitude)
