r"""PID + NIASA: the integral gain follows a nominal Dahl model (eqs. 13 and 17).

$$u = \frac{1}{\tau_d}\int_0^t \Big(\frac{d\hat F_r}{dx} + k_P\Big) e\,dt + k_P e + k_D \dot e$$

Discretely, $I_k = I_{k-1} + \frac{T_s}{\tau_d}\big(\hat k_k + k_P\big) e_k$ with the nominal tangent
stiffness $\hat k_k = \hat\sigma\,(1 - s_k \hat F_k/\hat F_C)$ of the branch the stage is on (eqs. 27/28).

**How the nominal model is driven.**  The model $\hat F$ is a Dahl state updated exactly by the
increments of the *measured* position, sample by sample.  Encoder quantisation (one count toggling)
and noise would make a naive ``sign(Δx)`` test chatter, and every false "reversal" would jump the
gain to $2\hat\sigma$.  So the measured position first goes through a *play operator* (backlash) of
half-width $w$: $x_f \leftarrow \operatorname{clip}(x_f,\ x_m - w,\ x_m + w)$.  $x_f$ moves only when
the measurement pushes it, it is monotone between reversals, and a toggle smaller than $2w$ does
not move it at all.  The model is driven by $\Delta x_f$ and the branch direction $s$ is the sign of
the last non-zero $\Delta x_f$.  A real reversal is recognised after $2w$ of travel back (default
$w$ = 2 encoder counts, 0.12 nm: negligible against the pre-rolling length $\hat F_C/\hat\sigma$ ≈ 150 nm).
Steps of $x_f$ below 1e-2 counts are rounding noise and ignored (:mod:`niasa_jax.models.control.play`).

With $\hat\sigma = 0$ the gain is $k_P/\tau_d$: NIASA degenerates to a PI(D) with $k_I = k_P/\tau_d$.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax.numpy as jnp

from ..friction.base import Array
from ..friction.dahl import dahl_step
from .pid import pd_terms
from .play import play


class NIASAParams(NamedTuple):
    kp: Array  # proportional gain [N/m]
    kd: Array  # derivative gain [N s/m]
    tau_d: Array  # design time constant τ_d [s]
    sigma_hat: Array  # nominal initial contact stiffness σ̂ [N/m]
    f_c_hat: Array  # nominal Coulomb level F̂_C [N]
    play_half_width: Array  # half-width w of the reversal-detecting play operator [m]
    play_min_step: Array  # play-output steps up to this are rounding noise [m] (control.play; 0 = none)


class NIASAState(NamedTuple):
    integral: Array  # integral term I [N]
    prev_error: Array  # e_{k-1} [m]
    filtered_position: Array  # play-operator output x_f [m]
    direction: Array  # branch direction s (+1 / -1)
    model_force: Array  # nominal Dahl force F̂ [N]


@dataclass(frozen=True)
class NIASA:
    name: str = "niasa"

    def init(self, params: NIASAParams, error0: Array, measurement0: Array, integral0: Array,
             model_force0: Array, direction0: Array) -> NIASAState:
        f_hat = jnp.clip(model_force0, -params.f_c_hat, params.f_c_hat)
        return NIASAState(
            integral=jnp.asarray(integral0),
            prev_error=jnp.asarray(error0),
            filtered_position=jnp.asarray(measurement0),
            direction=jnp.asarray(direction0, dtype=jnp.result_type(measurement0)),
            model_force=f_hat,
        )

    def gain(self, params: NIASAParams, state: NIASAState) -> Array:
        """k_I = (dF̂/dx + k_P)/τ_d [N/(m s)], eq. 13, on the current branch."""
        inv_tau = 1.0 / params.tau_d  # loop invariant: hoisted
        k_hat = params.sigma_hat * jnp.maximum(1.0 - state.direction * state.model_force * (1.0 / params.f_c_hat), 0.0)
        return (k_hat + params.kp) * inv_tau

    def step(self, params: NIASAParams, state: NIASAState, reference: Array, measurement: Array,
             dt: Array) -> tuple[Array, NIASAState]:
        x_f, dx = play(state.filtered_position, measurement, params.play_half_width, params.play_min_step)
        direction = jnp.where(dx > 0, 1.0, jnp.where(dx < 0, -1.0, state.direction)).astype(state.direction.dtype)
        model_force = dahl_step(state.model_force, dx, params.sigma_hat, params.f_c_hat)
        moved = NIASAState(state.integral, state.prev_error, x_f, direction, model_force)
        e = reference - measurement
        integral = state.integral + dt * self.gain(params, moved) * e
        u = pd_terms(params.kp, params.kd, e, state.prev_error, dt) + integral
        return u, moved._replace(integral=integral, prev_error=e)
