"""Friction models by name, and their parameters from the headline numbers σ and F_C.

The one place that maps a model name (config ``friction.model``, ``niasa log --friction``) to its
static model object and builds its parameter pytree; the Monte Carlo sampler and the log simulator
both call it.
"""

from __future__ import annotations

from typing import Any

from .base import Array
from .dahl import Dahl, DahlShape
from .lugre import LuGre
from .maxwell_slip import MaxwellSlip, maxwell_slip_like_dahl
from .none import NoFriction

MODELS: dict[str, Any] = {"dahl": Dahl(), "dahl_shape": DahlShape(), "maxwell_slip": MaxwellSlip(), "lugre": LuGre(),
                          "none": NoFriction()}


def friction_params(name: str, sigma: Array, f_c: Array, *, shape: Array = 1.0, n_elements: int = 8,
                    lugre_sigma1: Array = 300.0, lugre_stribeck_ratio: Array = 1.2, lugre_v_s: Array = 1e-3) -> Any:
    """Parameters of model ``name`` with initial stiffness ``sigma`` [N/m] and Coulomb level ``f_c`` [N].

    ``shape`` is Dahl's i (dahl_shape), ``n_elements`` the Maxwell-slip element count (static), the
    ``lugre_*`` numbers LuGre's σ1 [N s/m], F_S/F_C and v_s [m/s]; each model ignores the others.
    """
    if name == "dahl":
        return Dahl.params(sigma, f_c)
    if name == "dahl_shape":
        return DahlShape.params(sigma, f_c, shape)
    if name == "maxwell_slip":
        return maxwell_slip_like_dahl(sigma, f_c, n_elements)
    if name == "lugre":
        return LuGre.params(sigma, f_c, sigma1=lugre_sigma1, stribeck_ratio=lugre_stribeck_ratio, v_s=lugre_v_s)
    if name == "none":
        return NoFriction.params()
    raise ValueError(f"unknown friction model {name!r}; expected one of {', '.join(MODELS)}")
