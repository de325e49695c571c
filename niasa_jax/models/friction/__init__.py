"""Friction models with a common interface (see :mod:`niasa_jax.models.friction.base`)."""

from .base import FrictionModel as FrictionModel
from .dahl import Dahl as Dahl
from .dahl import DahlParams as DahlParams
from .dahl import DahlShape as DahlShape
from .dahl import DahlShapeParams as DahlShapeParams
from .dahl import DahlState as DahlState
from .dahl import dahl_shape_step as dahl_shape_step
from .dahl import dahl_step as dahl_step
from .dahl_position import DahlPosition as DahlPosition
from .dahl_position import DahlPositionParams as DahlPositionParams
from .gms import GMS as GMS
from .gms import GMSParams as GMSParams
from .gms import gms_params as gms_params
from .lugre import LuGre as LuGre
from .lugre import LuGreParams as LuGreParams
from .maxwell_slip import MaxwellSlip as MaxwellSlip
from .maxwell_slip import MaxwellSlipParams as MaxwellSlipParams
from .maxwell_slip import maxwell_slip_like_dahl as maxwell_slip_like_dahl
from .none import NoFriction as NoFriction
from .none import NoFrictionParams as NoFrictionParams
from .registry import MODELS as MODELS
from .registry import friction_params as friction_params
