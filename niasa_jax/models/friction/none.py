"""No friction: the plant is a pure mass (plus its viscous term). Useful for linear checks."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax.numpy as jnp

from .base import Array


class NoFrictionParams(NamedTuple):
    pass


class NoFrictionState(NamedTuple):
    force: Array  # always 0 [N]


@dataclass(frozen=True)
class NoFriction:
    name: str = "none"

    @staticmethod
    def params() -> NoFrictionParams:
        return NoFrictionParams()

    def init(self, params: NoFrictionParams, force0: Array) -> NoFrictionState:
        return NoFrictionState(force=jnp.zeros_like(jnp.asarray(force0)))

    def update(self, params: NoFrictionParams, state: NoFrictionState, dx: Array, dt: Array) -> NoFrictionState:
        return state

    def force(self, params: NoFrictionParams, state: NoFrictionState) -> Array:
        return state.force

    def stiffness(self, params: NoFrictionParams, state: NoFrictionState, direction: Array) -> Array:
        return jnp.zeros_like(state.force)

    def max_stiffness(self, params: NoFrictionParams) -> Array:
        return jnp.asarray(0.0)
