"""The typed, frozen study configuration: :class:`Study` and its sections.

A :class:`Study` is the TOML configuration of ``niasa montecarlo --config`` as frozen dataclasses,
one per section (``study.sim``, ``study.stage``, ``study.friction``, ``study.move``,
``study.feedforward``, ``study.controller``, ``study.servo``), validated once, where it is built, with the messages
of :func:`niasa_jax.config.schema.validate`::

    Study()                                   # the paper's experiment (Section VI)
    Study.from_toml("study.toml")             # a --config file
    Study.from_dict({"friction": {"model": "lugre"}})
    Study(controller={"tau_d_s": 0.004})      # keyword arguments: a section as a dict or a section object
    study.replace(sim={"record_s": 0.5}, stage=study.stage.replace(mass_kg=2.0))
    study.to_dict()                           # the plain nested dict (SI units, unit in every key)

Any per-trial quantity may be a distribution: :class:`Uniform`, :class:`LogUniform`,
:class:`Normal`, :class:`LogNormal` (or the TOML form ``{"dist": "uniform", "low": ..., "high": ...}``).

**Adding a configuration key** is one change: add it, with its default, to
:data:`niasa_jax.config.schema.DEFAULTS` (and its check to :func:`niasa_jax.config.schema.validate`).  The section
classes are generated from ``DEFAULTS``, so the key appears here with its type (that of the default;
``float | Distribution`` for a key listed in ``config.RANDOM_KEYS``) and default; a line in
:data:`KEY_DOCS` adds a description to ``help()``.

This module does not import JAX.
"""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path
from typing import Any, ClassVar, Mapping

from . import schema as _config
from ..errors import NiasaError

# ----------------------------------------------------------------------------------------------
# Distributions


@dataclasses.dataclass(frozen=True)
class Distribution:
    """A per-trial distribution of one quantity (drawn from each trial's own key; SI units)."""

    kind: ClassVar[str] = ""

    def to_dict(self) -> dict[str, Any]:
        """The TOML/JSON form ``{"dist": kind, ...}``."""
        d: dict[str, Any] = {"dist": self.kind}
        d.update({f.name: getattr(self, f.name) for f in dataclasses.fields(self) if getattr(self, f.name) is not None})
        return d

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> "Distribution":
        """A distribution from its TOML form (already validated by :func:`niasa_jax.config.schema.validate`)."""
        cls = _DIST_CLASSES[d["dist"]]
        return cls(**{k: v for k, v in d.items() if k != "dist"})


@dataclasses.dataclass(frozen=True)
class Uniform(Distribution):
    """Uniform on [low, high]."""

    kind: ClassVar[str] = "uniform"
    low: float
    high: float


@dataclasses.dataclass(frozen=True)
class LogUniform(Distribution):
    """Log-uniform on [low, high] (low > 0): median sqrt(low·high)."""

    kind: ClassVar[str] = "loguniform"
    low: float
    high: float


@dataclasses.dataclass(frozen=True)
class Normal(Distribution):
    """Normal(mean, std), clipped to [low, high] when they are given."""

    kind: ClassVar[str] = "normal"
    mean: float
    std: float
    low: float | None = None
    high: float | None = None


@dataclasses.dataclass(frozen=True)
class LogNormal(Distribution):
    """exp(Normal(ln median, sigma_log))."""

    kind: ClassVar[str] = "lognormal"
    median: float
    sigma_log: float


_DIST_CLASSES = {c.kind: c for c in (Uniform, LogUniform, Normal, LogNormal)}
assert set(_DIST_CLASSES) == set(_config.DISTRIBUTIONS)

# ----------------------------------------------------------------------------------------------
# Sections, generated from config.DEFAULTS

KEY_DOCS: dict[str, str] = {
    "sim.servo_rate_hz": "servo (sampling) rate [Hz]",
    "sim.substeps": "plant substeps per servo period (checked against the pre-rolling resonance sqrt(k_max/m))",
    "sim.record_s": "simulated time per trial from the start of the move [s]",
    "sim.tolerances_nm": "settling bands [nm]",
    "sim.chunk_size": "trials per compiled chunk (memory/speed only, never results)",
    "sim.unroll": "lax.scan unroll (speed only, never results)",
    "sim.precision": "float64 (reference) or float32",
    "stage.mass_kg": "moving mass [kg]",
    "stage.viscous_Ns_per_m": "viscous friction [N s/m]",
    "stage.force_limit_N": "motor force saturation [N]",
    "stage.encoder_resolution_m": "encoder quantum [m] (0: ideal encoder)",
    "stage.noise_std_m": "Gaussian measurement noise before quantisation [m]",
    "stage.travel_m": "stroke; start positions are uniform over it [m]",
    "friction.model": "dahl | dahl_shape | maxwell_slip | lugre | gms | dahl_position | none",
    "friction.sigma_N_per_m": "true initial contact stiffness sigma [N/m]",
    "friction.f_c_N": "true Coulomb level F_C [N]",
    "friction.shape": "Dahl shape factor i (dahl_shape)",
    "friction.elements": "Maxwell-slip elements (maxwell_slip)",
    "friction.initial_force_fraction": "friction left by the previous move, as a fraction of F_C",
    "friction.lugre_sigma1_Ns_per_m": "LuGre bristle damping sigma1 [N s/m] (lugre)",
    "friction.lugre_stribeck_ratio": "F_S / F_C of LuGre's Stribeck curve (lugre)",
    "friction.lugre_stribeck_velocity_m_s": "LuGre Stribeck velocity [m/s] (lugre)",
    "friction.gms_stribeck_ratio": "F_S / F_C of the generalized Maxwell-slip's Stribeck curve (gms)",
    "friction.gms_stribeck_velocity_m_s": "Stribeck velocity of the generalized Maxwell-slip's sliding curve [m/s] (gms)",
    "friction.gms_attraction_N_per_s": "GMS slip-law attraction C [N/s]: slipping elements follow the curve with time constant F/C",
    "friction.position_sigma_amplitude": "relative amplitude of sigma(x) along the travel (dahl_position)",
    "friction.position_f_c_amplitude": "relative amplitude of F_C(x) along the travel (dahl_position)",
    "friction.position_wavelength_min_m": "shortest wavelength of the random sigma(x), F_C(x) profile [m] (dahl_position)",
    "friction.position_wavelength_max_m": "longest wavelength of that profile [m] (dahl_position)",
    "friction.position_components": "sinusoids in that profile (dahl_position)",
    "servo.computational_delay": "apply the force computed at sample k from sample k+1",
    "servo.force_lsb_N": "DAC/force quantum [N] (0: off)",
    "servo.ripple_amplitude_N": "force ripple A sin(2 pi x / period) [N] (0: off)",
    "servo.ripple_period_m": "period of the force ripple along the absolute position [m]",
    "servo.vibration_rms_N": "floor vibration, band-limited disturbance force [N rms] (0: off)",
    "servo.vibration_band_hz": "[low, high] band of the floor vibration [Hz]",
    "move.distance_m": "move length [m]",
    "move.duration_s": "profile duration [s]",
    "move.profile": "cycloidal | poly7",
    "feedforward.enabled": "acceleration feedforward m(1 + eps) a_ref",
    "feedforward.mass_error": "relative error eps of the feedforward mass",
    "controller.kp_N_per_m": "proportional gain k_P [N/m]",
    "controller.kd_Ns_per_m": "derivative gain k_D [N s/m]",
    "controller.ki_N_per_m_s": "factory PID integral gain [N/(m s)], or 'auto' (zero a decade below crossover)",
    "controller.tau_d_s": "NIASA design time constant tau_d [s]",
    "controller.sigma_hat_N_per_m": "nominal sigma_hat of NIASA's Dahl model [N/m]",
    "controller.f_c_hat_N": "nominal F_C_hat of NIASA's Dahl model [N]",
    "controller.play_half_width_m": "play operator half-width for reversal detection [m]",
}


def _to_field_value(value: Any) -> Any:
    """A config value in its frozen form: dist dicts -> Distribution, lists -> tuples."""
    if isinstance(value, Distribution):
        return value
    if isinstance(value, Mapping) and "dist" in value:
        return Distribution.from_dict(value)
    if isinstance(value, list):
        return tuple(value)
    return value


def _to_plain(value: Any) -> Any:
    """The inverse of :func:`_to_field_value`: the config dict's form (JSON/TOML)."""
    if isinstance(value, Distribution):
        return value.to_dict()
    if isinstance(value, tuple):
        return list(value)
    return copy.deepcopy(value)


def _plain_changes(changes: Mapping[str, Any]) -> dict[str, Any]:
    """A dict of section changes in the config dict's form (Distribution objects as their dicts)."""
    return {k: _to_plain(v) for k, v in changes.items()}


class _Section:
    """Methods shared by the generated section classes."""

    section: ClassVar[str]

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            object.__setattr__(self, f.name, _to_field_value(getattr(self, f.name)))

    def to_dict(self) -> dict[str, Any]:
        """This section as the plain dict of the TOML file."""
        return {f.name: _to_plain(getattr(self, f.name)) for f in dataclasses.fields(self)}  # type: ignore[arg-type]

    def replace(self, **changes: Any) -> "_Section":
        """A copy with ``changes`` (checked when the section is put into a :class:`Study`)."""
        return dataclasses.replace(self, **changes)  # type: ignore[type-var]


def _annotation(section: str, key: str, default: Any) -> str:
    if (section, key) in _config.RANDOM_KEYS:
        return "float | Distribution"
    if isinstance(default, bool):
        return "bool"
    if isinstance(default, int):
        return "int"
    if isinstance(default, float):
        return "float"
    if isinstance(default, list):
        return "tuple[float, ...]"
    if section == "controller" and key == "ki_N_per_m_s":
        return "float | str"
    return type(default).__name__


def _make_section(section: str, defaults: Mapping[str, Any]) -> type:
    name = section.capitalize() + "Section"
    fields = [(key, _annotation(section, key, v), dataclasses.field(default=_to_field_value(copy.deepcopy(v))))
              for key, v in defaults.items()]
    lines = [f"The ``[{section}]`` section of a study (SI units; the unit is in each name).", "", "Fields:"]
    for key, v in defaults.items():
        doc = KEY_DOCS.get(f"{section}.{key}", "")
        lines.append(f"    {key} = {_to_field_value(copy.deepcopy(v))!r}" + (f"  -- {doc}" if doc else ""))
    cls = dataclasses.make_dataclass(name, fields, bases=(_Section,), frozen=True,
                                     namespace={"__doc__": "\n".join(lines), "section": section,
                                                "__module__": __name__})
    return cls


SECTIONS: dict[str, type] = {s: _make_section(s, d) for s, d in _config.DEFAULTS.items()}
SimSection = SECTIONS["sim"]
StageSection = SECTIONS["stage"]
FrictionSection = SECTIONS["friction"]
MoveSection = SECTIONS["move"]
FeedforwardSection = SECTIONS["feedforward"]
ControllerSection = SECTIONS["controller"]
ServoSection = SECTIONS["servo"]


# ----------------------------------------------------------------------------------------------
# The study


class _StudyMethods:
    """Methods of :class:`Study` (its fields, one per section, are generated from config.DEFAULTS)."""

    def __post_init__(self) -> None:
        merged: dict[str, Any] = {}
        for s, cls in SECTIONS.items():
            v = getattr(self, s)
            if isinstance(v, cls):
                merged[s] = v.to_dict()
            elif isinstance(v, Mapping):  # a dict of changes onto the default section
                merged[s] = _config.deep_merge(_config.DEFAULTS[s], _plain_changes(v), s + ".")
            else:
                raise NiasaError(f"config key '{s}' must be a table of settings or a {cls.__name__}, got {v!r}")
        _config.validate(merged)
        for s, cls in SECTIONS.items():
            if not isinstance(getattr(self, s), cls):
                object.__setattr__(self, s, cls(**merged[s]))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | None = None) -> "Study":
        """A study from a nested dict in the TOML layout (missing keys take the defaults).

        Unknown keys and bad values raise :class:`~niasa_jax.errors.NiasaError` naming the key,
        exactly as a ``--config`` file does.
        """
        data = dict(data or {})
        for key in data:
            if key not in SECTIONS:
                raise NiasaError(f"unknown config key '{key}'; expected one of: {', '.join(sorted(SECTIONS))}")
            if not isinstance(data[key], Mapping):
                raise NiasaError(f"config key '{key}' must be a table of settings, got {data[key]!r}")
        return cls(**{k: dict(v) for k, v in data.items()})  # type: ignore[call-arg]

    @classmethod
    def from_toml(cls, path: str | Path) -> "Study":
        """A study from a TOML file (the ``--config`` of ``niasa montecarlo``); errors name the file."""
        return cls.from_dict(_config.load_config(path))

    def replace(self, **sections: Any) -> "Study":
        """A copy with some sections changed: each a dict of keys to change or a whole section object.

        ``study.replace(controller={"tau_d_s": 0.004})`` keeps every other controller key.
        """
        out: dict[str, Any] = {}
        for s, v in sections.items():
            if s not in SECTIONS:
                raise NiasaError(f"unknown config key '{s}'; expected one of: {', '.join(sorted(SECTIONS))}")
            out[s] = (_config.deep_merge(getattr(self, s).to_dict(), _plain_changes(v), s + ".") if isinstance(v, Mapping)
                      else v)
        return dataclasses.replace(self, **out)  # type: ignore[type-var]

    def with_plant(self, plant: Any, spread: str = "ci", *, pooled: bool = False) -> "Study":
        """A copy whose simulated stage is an identified plant (``niasa montecarlo --plant``).

        ``plant``: a ``nominal.json`` path from ``niasa identify``, its loaded dict, a
        :class:`niasa_jax.config.plant.Plant`, or a list of these (several logs: a fleet distribution over
        their fits).  The friction model, its parameters, the mass and the viscous term replace the
        ``friction`` and ``stage`` keys they name; ``spread="ci"`` draws them per trial from normals
        matching the 95 % intervals, ``"none"`` takes the point values; ``pooled`` takes a multi-log
        file's pooled fit.  See :mod:`niasa_jax.config.plant`.
        """
        from .plant import with_plant

        return with_plant(self, plant, spread, pooled=pooled)

    def to_dict(self) -> dict[str, Any]:
        """The plain nested dict (what ``niasa montecarlo`` writes as the JSON's ``config``)."""
        return {s: getattr(self, s).to_dict() for s in SECTIONS}

    @property
    def tolerances_nm(self) -> list[float]:
        """The settling bands [nm]."""
        return [float(t) for t in self.sim.tolerances_nm]  # type: ignore[attr-defined]

    @property
    def resolved_ki_N_per_m_s(self) -> float:
        """The factory PID's integral gain [N/(m s)], ``"auto"`` resolved (:func:`niasa_jax.config.schema.auto_ki`)."""
        return _config.resolved_ki(self.to_dict())

    @property
    def n_steps(self) -> int:
        """Servo periods simulated per trial."""
        return int(round(self.sim.record_s * self.sim.servo_rate_hz))  # type: ignore[attr-defined]



def _study_doc() -> str:
    return ("A Monte Carlo study: the TOML configuration as frozen, validated sections (SI units).\n\n"
            "    Study()                                   # the paper's experiment (Section VI)\n"
            "    Study.from_toml('study.toml')             # a --config file\n"
            "    Study.from_dict({'friction': {'model': 'lugre'}})\n"
            "    Study(controller={'tau_d_s': 0.004})      # a section as a dict of changes, or a section object\n"
            "    study.replace(sim={'record_s': 0.5})      # a copy with some keys changed\n"
            "    study.to_dict()                           # the plain dict (the JSON's 'config')\n\n"
            "Bad keys or values raise NiasaError naming the key (the messages of a --config file).\n\n"
            "Sections: " + ", ".join(f"``{s}`` ({c.__name__})" for s, c in SECTIONS.items()) + ".")


Study = dataclasses.make_dataclass(
    "Study", [(s, c.__name__, dataclasses.field(default_factory=c)) for s, c in SECTIONS.items()],
    bases=(_StudyMethods,), frozen=True, namespace={"__doc__": _study_doc(), "__module__": __name__})
