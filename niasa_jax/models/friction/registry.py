"""Friction models by name, and their parameters from the headline numbers σ and F_C.

The one place that maps a model name (config ``friction.model``, ``niasa log --friction``) to its
static model object and builds its parameter pytree; the Monte Carlo sampler and the log simulator
both call it.
"""

from __future__ import annotations

from typing import Any

import jax

from .base import Array
from .dahl import Dahl, DahlShape
from .dahl_position import DahlPosition, random_profile_params
from .gms import GMS, gms_params
from .lugre import LuGre
from .maxwell_slip import MaxwellSlip, maxwell_slip_like_dahl
from .none import NoFriction

MODELS: dict[str, Any] = {"dahl": Dahl(), "dahl_shape": DahlShape(), "maxwell_slip": MaxwellSlip(), "lugre": LuGre(),
                          "gms": GMS(), "dahl_position": DahlPosition(), "none": NoFriction()}


def friction_params(name: str, sigma: Array, f_c: Array, *, shape: Array = 1.0, n_elements: int = 8,
                    lugre_sigma1: Array = 300.0, lugre_stribeck_ratio: Array = 1.2, lugre_v_s: Array = 1e-3,
                    gms_stribeck_ratio: Array = 1.3, gms_v_s: Array = 1e-3, gms_attraction: Array = 60.0,
                    position_sigma_amplitude: Array = 0.3, position_f_c_amplitude: Array = 0.1,
                    position_wavelength_min: Array = 5e-3, position_wavelength_max: Array = 50e-3,
                    position_components: int = 3, key: Any = None, target: Array = 0.0, x0: Array = 0.0) -> Any:
    """Parameters of model ``name`` with initial stiffness ``sigma`` [N/m] and Coulomb level ``f_c`` [N].

    ``shape`` is Dahl's i (dahl_shape), ``n_elements`` the Maxwell-slip/GMS element count (static), the
    ``lugre_*`` numbers LuGre's σ1 [N s/m], F_S/F_C and v_s [m/s], the ``gms_*`` numbers GMS's F_S/F_C,
    Stribeck velocity [m/s] and attraction C [N/s]; the ``position_*`` numbers the amplitudes,
    wavelength range [m] and component count (static) of dahl_position's random profile, drawn from
    ``key`` (a fixed key when None) with the move's absolute ``target`` [m] and start ``x0`` relative
    to it [m]; each model ignores the others.
    """
    if name == "dahl":
        return Dahl.params(sigma, f_c)
    if name == "dahl_shape":
        return DahlShape.params(sigma, f_c, shape)
    if name == "maxwell_slip":
        return maxwell_slip_like_dahl(sigma, f_c, n_elements)
    if name == "lugre":
        return LuGre.params(sigma, f_c, sigma1=lugre_sigma1, stribeck_ratio=lugre_stribeck_ratio, v_s=lugre_v_s)
    if name == "gms":
        return gms_params(sigma, f_c, n_elements, stribeck_ratio=gms_stribeck_ratio, v_s=gms_v_s, attraction=gms_attraction)
    if name == "dahl_position":
        return random_profile_params(jax.random.key(0) if key is None else key, sigma, f_c,
                                     sigma_amplitude=position_sigma_amplitude, f_c_amplitude=position_f_c_amplitude,
                                     wavelength_min=position_wavelength_min, wavelength_max=position_wavelength_max,
                                     n_components=position_components, target=target, x0=x0)
    if name == "none":
        return NoFriction.params()
    raise ValueError(f"unknown friction model {name!r}; expected one of {', '.join(MODELS)}")
