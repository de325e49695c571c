"""The typed, frozen study configuration: :class:`Study` and its sections.

A :class:`Study` is the TOML configuration of ``niasa montecarlo --config`` as frozen dataclasses,
one per section (``study.sim``, ``study.stage``, ``study.friction``, ``study.move``,
``study.feedforward``, ``study.controller``, ``study.servo``, ``study.structure``), validated once, where it is built, with the messages
of :func:`niasa_jax.config.schema.validate`::

    Study()                                   # the paper's experiment (Section VI)
    Study.from_toml("study.toml")             # a --config file
    Study.from_dict({"friction": {"model": "lugre"}})
    Study(controller={"tau_d_s": 0.004})      # keyword arguments: a section as a dict or a section object
    study.replace(sim={"record_s": 0.5}, stage=study.stage.replace(mass_kg=2.0))
    study.to_dict()                           # the plain nested dict (SI units, unit in every key)

Any per-trial quantity may be a distribution: :class:`Uniform`, :class:`LogUniform`,
:class:`Normal`, :class:`LogNormal` (or the TOML form ``{"dist": "uniform", "low": ..., "high": ...}``).

The sections are frozen dataclasses with their fields written out (type, default, the unit in the
name), so a type checker sees ``study.controller.tau_d_s``.  **Adding a configuration key**: add
the field here with its default, the same key and default to :data:`niasa_jax.config.schema.DEFAULTS`
(the TOML/JSON edge's table: ``deep_merge`` and the unknown-key check use it; a test keeps the two
equal) and its check to :func:`niasa_jax.config.schema.validate`; a line in :data:`KEY_DOCS` adds a
description to ``help()``.

This module does not import JAX.
"""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path
from typing import Any, ClassVar, Mapping, TypeVar, Union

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
# Sections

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
    "structure.mode_frequency_hz": "structural modes on the rigid mass: frequency f_i [Hz], one entry per mode (each a number or a distribution)",
    "structure.mode_damping": "damping ratio zeta_i of each mode [-]",
    "structure.mode_motor_participation": "participation phi_m,i of each mode at the motor, where force and friction act [-]",
    "structure.mode_encoder_participation": "participation phi_e,i of each mode at the encoder [-] (phi_e phi_m < 0: non-collocated)",
    "structure.two_mass": "a motor/load pair joined by a spring and a damper instead of rigid mass + modes",
    "structure.load_mass_kg": "load mass m_L of the total stage.mass_kg [kg] (two_mass)",
    "structure.coupling_stiffness_N_per_m": "spring k between motor and load [N/m] (two_mass)",
    "structure.coupling_damping_Ns_per_m": "damper c between motor and load [N s/m] (two_mass)",
    "structure.encoder_on_load": "two_mass: the encoder reads the load (else the motor)",
    "structure.friction_on_load": "two_mass: friction and the viscous term act on the load (else the motor)",
    "structure.current_loop_order": "current loop between the command and the motor force: 0 (none), 1 or 2",
    "structure.current_bandwidth_hz": "current-loop bandwidth f_c (-3 dB) [Hz]",
    "structure.current_damping": "damping ratio zeta_c of a second-order current loop [-]",
    "shaping.output_lowpass_hz": "first-order low-pass on the controller's feedback command [Hz] (0: off)",
    "shaping.output_notch_hz": "notch on the feedback command, prewarped bilinear [Hz] (0: off)",
    "shaping.output_notch_zeta_zero": "the notch's zero damping zeta_z (its depth) [-]",
    "shaping.output_notch_zeta_pole": "the notch's pole damping zeta_p (its width) [-]",
    "shaping.feedforward_mass_scale": "scale s_m of the acceleration feedforward's mass [-] (1: as [feedforward])",
    "shaping.feedforward_velocity_Ns_per_m": "velocity feedforward k_v v_ref [N s/m] (0: off)",
    "shaping.feedforward_jerk_kg_s": "jerk feedforward k_j j_ref [N s^3/m] (0: off)",
}


def _to_field_value(value: Any) -> Any:
    """A config value in its frozen form: dist dicts -> Distribution, lists -> tuples."""
    if isinstance(value, Distribution):
        return value
    if isinstance(value, Mapping) and "dist" in value:
        return Distribution.from_dict(value)
    if isinstance(value, (list, tuple)):
        return tuple(_to_field_value(v) for v in value)  # a mode list may hold distributions
    return value


def _to_plain(value: Any) -> Any:
    """The inverse of :func:`_to_field_value`: the config dict's form (JSON/TOML)."""
    if isinstance(value, Distribution):
        return value.to_dict()
    if isinstance(value, tuple):
        return [_to_plain(v) for v in value]
    return copy.deepcopy(value)


def _plain_changes(changes: Mapping[str, Any]) -> dict[str, Any]:
    """A dict of section changes in the config dict's form (Distribution objects as their dicts)."""
    return {k: _to_plain(v) for k, v in changes.items()}


class _Section:
    """Methods shared by the section classes: values in their frozen form (a ``{"dist": ...}`` dict
    becomes a :class:`Distribution`, a list a tuple), ``to_dict`` and ``replace``.  A section is
    checked when it is put into a :class:`Study` (:func:`niasa_jax.config.schema.validate`, which
    names the key)."""

    section: ClassVar[str]

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            object.__setattr__(self, f.name, _to_field_value(getattr(self, f.name)))

    def to_dict(self) -> dict[str, Any]:
        """This section as the plain dict of the TOML file."""
        return {f.name: _to_plain(getattr(self, f.name)) for f in dataclasses.fields(self)}  # type: ignore[arg-type]

    def replace(self: _S, **changes: Any) -> _S:
        """A copy with ``changes`` (checked when the section is put into a :class:`Study`)."""
        return dataclasses.replace(self, **changes)  # type: ignore[type-var]


_S = TypeVar("_S", bound=_Section)
Number = Union[float, Distribution]  # a per-trial quantity: a number or a distribution (config.RANDOM_KEYS)


def _documented(cls: type) -> type:
    """The section's ``__doc__``: its fields, defaults and :data:`KEY_DOCS` lines (for ``help()``)."""
    lines = [f"The ``[{cls.section}]`` section of a study (SI units; the unit is in each name).", "", "Fields:"]  # type: ignore[attr-defined]
    for f in dataclasses.fields(cls):
        doc = KEY_DOCS.get(f"{cls.section}.{f.name}", "")  # type: ignore[attr-defined]
        lines.append(f"    {f.name} = {f.default!r}" + (f"  -- {doc}" if doc else ""))
    cls.__doc__ = "\n".join(lines)
    return cls


@_documented
@dataclasses.dataclass(frozen=True)
class SimSection(_Section):
    section: ClassVar[str] = "sim"
    servo_rate_hz: float = 8000.0
    substeps: int = 4
    record_s: float = 1.0  # PID needs ~0.85 s to settle to 3 nm in every trial
    tolerances_nm: tuple[float, ...] = (3, 5, 10, 20, 50, 100)
    chunk_size: int = 16384
    unroll: int = 2
    precision: str = "float64"  # float64 | float32


@_documented
@dataclasses.dataclass(frozen=True)
class StageSection(_Section):
    section: ClassVar[str] = "stage"
    mass_kg: Number = 1.8
    viscous_Ns_per_m: Number = 0.0
    force_limit_N: float = 20.0
    encoder_resolution_m: float = 61e-12
    noise_std_m: float = 0.0
    travel_m: float = 0.1


@_documented
@dataclasses.dataclass(frozen=True)
class FrictionSection(_Section):
    section: ClassVar[str] = "friction"
    model: str = "dahl"  # dahl | dahl_shape | maxwell_slip | lugre | gms | dahl_position | none
    sigma_N_per_m: Number = LogUniform(low=4e6, high=16e6)
    f_c_N: Number = Normal(mean=0.62, std=0.03, low=0.5, high=0.75)
    shape: Number = 1.0  # Dahl shape factor i (dahl_shape only)
    elements: int = 8  # Maxwell-slip elements (maxwell_slip only)
    # LuGre only (sigma_N_per_m is its bristle stiffness sigma0, f_c_N its Coulomb level)
    lugre_sigma1_Ns_per_m: float = 300.0
    lugre_stribeck_ratio: float = 1.2  # F_S / F_C
    lugre_stribeck_velocity_m_s: float = 1e-3
    # gms only (generalized Maxwell-slip: the maxwell_slip elements with a Stribeck sliding curve)
    gms_stribeck_ratio: float = 1.3  # F_S / F_C
    gms_stribeck_velocity_m_s: float = 1e-3
    gms_attraction_N_per_s: float = 60.0  # C: slipping elements follow the curve with time constant F/C
    # dahl_position only: sigma(x), F_C(x) = mean * (1 + amplitude * smooth random profile in [-1, 1])
    position_sigma_amplitude: float = 0.3
    position_f_c_amplitude: float = 0.1
    position_wavelength_min_m: float = 5e-3
    position_wavelength_max_m: float = 50e-3
    position_components: int = 3
    # initial friction force as a fraction of F_C: the state left by the previous move
    initial_force_fraction: Number = Uniform(low=-1.0, high=1.0)


@_documented
@dataclasses.dataclass(frozen=True)
class MoveSection(_Section):
    section: ClassVar[str] = "move"
    distance_m: float = 5e-3
    duration_s: float = 0.154
    profile: str = "cycloidal"  # cycloidal | poly7


@_documented
@dataclasses.dataclass(frozen=True)
class FeedforwardSection(_Section):
    section: ClassVar[str] = "feedforward"
    enabled: bool = True
    # relative error of the drive's mass estimate (mass feedforward is never exact)
    mass_error: Number = Uniform(low=-0.2, high=0.2)


@_documented
@dataclasses.dataclass(frozen=True)
class ControllerSection(_Section):
    section: ClassVar[str] = "controller"
    kp_N_per_m: float = 8e5
    kd_Ns_per_m: float = 850.0
    ki_N_per_m_s: Union[float, str] = "auto"  # factory PID integral gain; "auto": zero a decade below crossover
    tau_d_s: float = 0.01
    sigma_hat_N_per_m: float = 4e6
    f_c_hat_N: float = 0.6
    play_half_width_m: float = 122e-12


@_documented
@dataclasses.dataclass(frozen=True)
class ServoSection(_Section):
    # Effects a real servo loop has (niasa_jax.models.servo); each off by default, as in the paper.
    section: ClassVar[str] = "servo"
    computational_delay: bool = False  # the force computed at sample k is applied from sample k+1
    force_lsb_N: float = 0.0  # DAC/force quantum; 0 = off (16 bits over +-20 N: 6.1e-4)
    ripple_amplitude_N: float = 0.0  # force ripple A sin(2 pi x / period); 0 = off
    ripple_period_m: float = 0.03
    vibration_rms_N: float = 0.0  # floor vibration: band-limited disturbance force; 0 = off
    vibration_band_hz: tuple[float, ...] = (1.0, 100.0)


@_documented
@dataclasses.dataclass(frozen=True)
class StructureSection(_Section):
    # Plant structure (niasa_jax.models.structure), off by default: the paper's rigid mass.
    section: ClassVar[str] = "structure"
    mode_frequency_hz: tuple[Number, ...] = ()  # one entry per mode
    mode_damping: tuple[Number, ...] = ()
    mode_motor_participation: tuple[Number, ...] = ()
    mode_encoder_participation: tuple[Number, ...] = ()
    two_mass: bool = False
    load_mass_kg: Number = 0.9
    coupling_stiffness_N_per_m: Number = 2e7
    coupling_damping_Ns_per_m: Number = 50.0
    encoder_on_load: bool = False
    friction_on_load: bool = False
    current_loop_order: int = 0  # 0 (none), 1 or 2
    current_bandwidth_hz: Number = 2000.0
    current_damping: float = 2 ** -0.5

    @property
    def configured(self) -> bool:
        """Whether the plant has structure (a mode, the motor/load pair or a current loop): else the
        engine runs the rigid mass exactly as without the section."""
        return bool(self.mode_frequency_hz or self.two_mass or self.current_loop_order)

    @property
    def modes(self) -> int:
        return len(self.mode_frequency_hz)


@_documented
@dataclasses.dataclass(frozen=True)
class ShapingSection(_Section):
    # Loop shaping on the controller's command and feedforward beyond the mass term
    # (niasa_jax.models.shaping), off by default.
    section: ClassVar[str] = "shaping"
    output_lowpass_hz: float = 0.0  # 0 = off
    output_notch_hz: float = 0.0  # 0 = off
    output_notch_zeta_zero: float = 0.1
    output_notch_zeta_pole: float = 0.7
    feedforward_mass_scale: float = 1.0
    feedforward_velocity_Ns_per_m: float = 0.0
    feedforward_jerk_kg_s: float = 0.0

    @property
    def configured(self) -> bool:
        """Whether any key differs from its default: else the engine runs exactly as without the section."""
        return self.to_dict() != _config.DEFAULTS["shaping"]


SECTIONS: dict[str, type[_Section]] = {c.section: c for c in (SimSection, StageSection, FrictionSection, MoveSection,
                                                               FeedforwardSection, ControllerSection, ServoSection,
                                                               StructureSection, ShapingSection)}


# ----------------------------------------------------------------------------------------------
# The study


@dataclasses.dataclass(frozen=True)
class Study:
    """A Monte Carlo study: the TOML configuration as frozen, validated sections (SI units).

        Study()                                   # the paper's experiment (Section VI)
        Study.from_toml('study.toml')             # a --config file
        Study.from_dict({'friction': {'model': 'lugre'}})
        Study(controller={'tau_d_s': 0.004})      # a section as a dict of changes, or a section object
        study.replace(sim={'record_s': 0.5})      # a copy with some keys changed
        study.to_dict()                           # the plain dict (the JSON's 'config')

    Bad keys or values raise NiasaError naming the key (the messages of a --config file), when the
    study is built: one validation (:func:`niasa_jax.config.schema.validate`) of every section together.

    Sections: ``sim`` (SimSection), ``stage`` (StageSection), ``friction`` (FrictionSection), ``move``
    (MoveSection), ``feedforward`` (FeedforwardSection), ``controller`` (ControllerSection), ``servo``
    (ServoSection), ``structure`` (StructureSection) and ``shaping`` (ShapingSection): both off by
    default, and then left out of :meth:`to_json_config` and :meth:`sha256`, so a study without
    them writes what it wrote before the sections existed.
    """

    # A section may also be given as a dict of changes onto its defaults (converted in __post_init__).
    sim: SimSection = dataclasses.field(default_factory=SimSection)
    stage: StageSection = dataclasses.field(default_factory=StageSection)
    friction: FrictionSection = dataclasses.field(default_factory=FrictionSection)
    move: MoveSection = dataclasses.field(default_factory=MoveSection)
    feedforward: FeedforwardSection = dataclasses.field(default_factory=FeedforwardSection)
    controller: ControllerSection = dataclasses.field(default_factory=ControllerSection)
    servo: ServoSection = dataclasses.field(default_factory=ServoSection)
    structure: StructureSection = dataclasses.field(default_factory=StructureSection)
    shaping: ShapingSection = dataclasses.field(default_factory=ShapingSection)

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
        return cls(**{k: dict(v) for k, v in data.items()})  # type: ignore[arg-type]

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
        return dataclasses.replace(self, **out)

    def with_plant(self, plant: Any, spread: str = "ci", *, pooled: bool = False, allow_unusable: bool = False) -> "Study":
        """A copy whose simulated stage is an identified plant (``niasa montecarlo --plant``).

        ``plant``: an ``identification.Identification``, a ``nominal.json`` path from ``niasa
        identify``, its loaded dict, a :class:`niasa_jax.config.plant.Plant`, or a list of these (several logs: a fleet distribution over
        their fits).  The friction model, its parameters, the mass and the viscous term replace the
        ``friction`` and ``stage`` keys they name; ``spread="ci"`` draws them per trial from normals
        matching the 95 % intervals, ``"none"`` takes the point values; ``pooled`` takes a multi-log
        file's pooled fit; a fit marked not usable is refused with its reason unless
        ``allow_unusable``.  See :mod:`niasa_jax.config.plant`.
        """
        from .plant import with_plant

        return with_plant(self, plant, spread, pooled=pooled, allow_unusable=allow_unusable)

    def with_nominal(self, nominal: Any) -> "Study":
        """A copy whose controller uses the identified nominal model (``niasa montecarlo --nominal``).

        ``nominal``: an ``identification.Identification`` (``identification.identify(...)``), a
        ``nominal.json`` path from ``niasa identify`` or its loaded dict.  Sets
        ``controller.sigma_hat_N_per_m`` and ``controller.f_c_hat_N``; a fit the identifier marked
        not usable is refused with its reason (:class:`~niasa_jax.errors.NiasaError`).
        """
        from .plant import nominal_of

        return self.replace(controller=nominal_of(nominal))

    def to_dict(self) -> dict[str, Any]:
        """The plain nested dict (what ``niasa montecarlo`` writes as the JSON's ``config``)."""
        return {s: getattr(self, s).to_dict() for s in SECTIONS}

    def _plain_for_json(self) -> dict[str, Any]:
        """:meth:`to_dict` without the ``structure`` section when it is at its defaults (no structure):
        the JSON and the checkpoint key of a rigid-mass study are those from before the section."""
        d = self.to_dict()
        for s in ("structure", "shaping"):  # sections that are off at their defaults
            if d[s] == _config.DEFAULTS[s]:
                del d[s]
        return d

    def to_json_config(self) -> dict[str, Any]:
        """The JSON's ``config`` block: :meth:`to_dict` with the factory PID's resolved integral gain
        added (``controller.ki_resolved_N_per_m_s``)."""
        import json

        out = json.loads(json.dumps(self._plain_for_json()))
        out["controller"]["ki_resolved_N_per_m_s"] = self.resolved_ki_N_per_m_s
        return out

    def sha256(self) -> str:
        """SHA-256 of the study's resolved configuration without ``sim.chunk_size`` (which changes no
        number): what a checkpoint's manifest records as the run's ``config_sha256``."""
        import hashlib
        import json

        c = json.loads(json.dumps(self._plain_for_json()))
        c["sim"].pop("chunk_size", None)
        return hashlib.sha256(json.dumps(c, sort_keys=True, separators=(",", ":")).encode()).hexdigest()

    @property
    def tolerances_nm(self) -> list[float]:
        """The settling bands [nm]."""
        return [float(t) for t in self.sim.tolerances_nm]

    @property
    def resolved_ki_N_per_m_s(self) -> float:
        """The factory PID's integral gain [N/(m s)], ``"auto"`` resolved (:func:`niasa_jax.config.schema.auto_ki`)."""
        return _config.resolved_ki(self.to_dict())

    @property
    def n_steps(self) -> int:
        """Servo periods simulated per trial."""
        return int(round(self.sim.record_s * self.sim.servo_rate_hz))


def as_study(study: "Study | Mapping[str, Any]") -> Study:
    """``study`` itself, or a nested dict in the TOML layout read as :meth:`Study.from_dict` (the
    engine's functions take a :class:`Study`; a dict is converted here, once, at their edge)."""
    if isinstance(study, Study):
        return study
    if isinstance(study, Mapping):
        return Study.from_dict(study)
    raise NiasaError(f"study must be a niasa_jax.Study (Study.from_toml / Study.from_dict), got {type(study).__name__}")
