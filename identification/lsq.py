r"""Damped least squares: the Levenberg–Marquardt step both fits take.

$\Delta\theta = -(H + \lambda\,\mathrm{diag}\,H)^{-1} g$ with $H = J^\top J$, $g = J^\top r$
(Marquardt's scaling: the damping is relative to each parameter's own curvature, so the step does
not depend on the parameters' units).  A direction the residuals do not see (a fixed parameter: a
zero column of $J$, a zero row and column of $H$) gets $H = 1$ there and no step.

:mod:`identification.fit` (the inverse-dynamics fit: jitted, batched over starts, Nielsen's damping
update) and :mod:`identification.simfit` (the simulation-error fit: the θ step on the Schur
complement with the windows' local states profiled out, ×10 / ÷10 damping on the profiled cost)
take this step; each keeps its own damping schedule, measured on its own problem.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["damped_step"]


def damped_step(grad: jax.Array, hess: jax.Array, lam: jax.Array | float = 0.0) -> jax.Array:
    """Damped Gauss–Newton step −(H + λ diag H)⁻¹ g (``lam = 0``: the Gauss–Newton step); directions
    the residuals do not see (diag H ≤ 0: a fixed parameter's zero column) get H = 1 there and no step."""
    d = jnp.diag(hess)
    blind = d <= 0
    h = hess + jnp.diag(blind.astype(hess.dtype))
    return -jnp.linalg.solve(h + lam * jnp.diag(jnp.where(blind, 1.0, d)), grad)
