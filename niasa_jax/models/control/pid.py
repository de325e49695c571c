r"""Discrete PID at the servo rate (the paper's baseline "factory" PID, eqs. 7–12).

$$u_k = k_P e_k + k_D \frac{e_k - e_{k-1}}{T_s} + I_k, \qquad I_k = I_{k-1} + T_s\,k_I\,e_k,$$

with $e = r - x_{\mathrm{meas}}$ in metres, gains in N/m, N/(m·s) and N·s/m, and the integral $I$ in
newtons.  The integral includes the current sample (backward rectangle).  Controllers share one
interface: ``init(params, error0, measurement0, integral0, model_force0, direction0) -> state`` and
``step(params, state, reference, measurement, dt) -> (force, state)``; every state has a
``prev_error`` field, the error of the last sample stepped (the simulator reports it as the final
error rather than carrying a copy of it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax.numpy as jnp

from ..friction.base import Array


class PIDParams(NamedTuple):
    kp: Array  # proportional gain [N/m]
    ki: Array  # integral gain [N/(m s)]
    kd: Array  # derivative gain [N s/m]


class PIDState(NamedTuple):
    integral: Array  # integral term I [N]
    prev_error: Array  # e_{k-1} [m]


def pd_terms(kp: Array, kd: Array, error: Array, prev_error: Array, dt: Array) -> Array:
    """k_P e + k_D (e − e_prev)/T_s [N]: the part PID and PID + NIASA share."""
    return kp * error + (kd / dt) * (error - prev_error)


@dataclass(frozen=True)
class PID:
    name: str = "pid"

    def init(self, params: PIDParams, error0: Array, measurement0: Array, integral0: Array,
             model_force0: Array, direction0: Array) -> PIDState:
        del params, measurement0, model_force0, direction0
        return PIDState(integral=jnp.asarray(integral0), prev_error=jnp.asarray(error0))

    def step(self, params: PIDParams, state: PIDState, reference: Array, measurement: Array,
             dt: Array) -> tuple[Array, PIDState]:
        e = reference - measurement
        integral = state.integral + dt * params.ki * e
        u = pd_terms(params.kp, params.kd, e, state.prev_error, dt) + integral
        return u, PIDState(integral=integral, prev_error=e)
