"""Fleet-wide Monte Carlo: per-trial parameter draws, the batch engine, summary statistics.

The single-trial simulator (:func:`niasa_jax.engine.simulate.simulate`) knows nothing of batches.  This
module

1. turns a validated configuration (:mod:`niasa_jax.config`) into a *static* :class:`StaticStudy`
   (model kinds, step counts, distribution kinds: hashable, part of the compiled program) and a
   *dynamic* :class:`StudyNumbers` pytree of arrays (every number: changing one does not recompile);
2. draws each trial's parameters from its own key ``fold_in(key(seed), trial_index)``, so a trial's
   numbers depend only on (seed, index) — not on the batch, the chunk, the device or the process
   that computes it;
3. runs chunks of trials through one jit-compiled ``vmap(simulate)``, the trial axis sharded over
   every local device (on a CPU host one XLA device per core, see ``niasa_jax.cli``), and pulls only
   the per-trial metrics back to the host, so memory stays flat however many trials are asked for.

Every controller in a study sees exactly the same trials (same draws), so PID and PID + NIASA are
compared trial by trial.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import math
import time
from dataclasses import dataclass
from typing import Any, Callable, Mapping, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import program_cache
from ..config.schema import FRICTION_MODELS as FRICTION_NAMES
from ..config.schema import RANDOM_KEYS
from ..config.study import Distribution, LogNormal, LogUniform, Normal, Study, Uniform, as_study
from ..models.control import NIASA, PID, NIASAParams, PIDParams
from ..models.control.play import MIN_STEP_COUNTS
from ..errors import NiasaError
from ..models.friction import MODELS as FRICTION_MODELS
from ..models.friction import friction_params
from .metrics import SettleResult
from ..models.profiles import PROFILES
from ..models.servo import ServoEffects, servo_params
from ..models.shaping import ShapingConfig, shaping_params
from ..models.structure import StructureConfig, StructureParams
from .simulate import SimConfig, StageParams, TrialParams, simulate
from .stats import SettleStats, reduction_pct, tolerance_key  # noqa: F401  (re-exported)

CONTROLLERS = {
    "pid": "the factory-like PID (integral gain controller.ki_N_per_m_s)",
    "pi_tau": "the same PID with the same-tau integral gain k_I = k_P/tau_d (NIASA with sigma_hat = 0)",
    "niasa": "the same PID with the NIASA integral gain (eq. 13/17)",
}

# Stable stream ids for each per-trial draw: adding a quantity must never renumber the others.
_STREAM = {"mass": 0, "viscous": 1, "sigma": 2, "f_c": 3, "shape": 4, "f0_frac": 5, "mass_error": 6,
           "lower_end": 7, "direction": 8, "noise": 9, "friction_profile": 10, "vibration": 11, "structure": 12}
_RANDOM = {  # name -> config key
    "mass": ("stage", "mass_kg"),
    "viscous": ("stage", "viscous_Ns_per_m"),
    "sigma": ("friction", "sigma_N_per_m"),
    "f_c": ("friction", "f_c_N"),
    "shape": ("friction", "shape"),
    "f0_frac": ("friction", "initial_force_fraction"),
    "mass_error": ("feedforward", "mass_error"),
}
assert set(_RANDOM.values()) == RANDOM_KEYS
assert set(FRICTION_NAMES) == set(FRICTION_MODELS)


def _dist_arrays(value: Any) -> tuple[str, list[float]]:
    """(kind, [4 numbers]) for a number or a :class:`~niasa_jax.config.study.Distribution`."""
    if not isinstance(value, Distribution):
        return "fixed", [float(value), 0.0, 0.0, 0.0]
    if isinstance(value, Uniform):
        return value.kind, [value.low, value.high, 0.0, 0.0]
    if isinstance(value, LogUniform):
        return value.kind, [math.log(value.low), math.log(value.high), 0.0, 0.0]
    if isinstance(value, Normal):
        return value.kind, [value.mean, value.std, -math.inf if value.low is None else value.low,
                            math.inf if value.high is None else value.high]
    if isinstance(value, LogNormal):
        return value.kind, [math.log(value.median), value.sigma_log, 0.0, 0.0]
    raise AssertionError(value)


def _draw(kind: str, prm: jax.Array, key: jax.Array) -> jax.Array:
    if kind == "fixed":
        return prm[0]
    if kind in ("uniform", "loguniform"):
        u = jax.random.uniform(key, dtype=prm.dtype)
        v = prm[0] + (prm[1] - prm[0]) * u
        return jnp.exp(v) if kind == "loguniform" else v
    z = jax.random.normal(key, dtype=prm.dtype)
    if kind == "normal":
        return jnp.clip(prm[0] + prm[1] * z, prm[2], prm[3])
    return jnp.exp(prm[0] + prm[1] * z)  # lognormal


@dataclass(frozen=True)
class StaticStudy:
    """Static structure of a Monte Carlo study (hashable; part of the compiled program)."""

    controller: str
    friction: str
    n_elements: int
    profile: str
    n_steps: int
    substeps: int
    noise: bool
    unroll: int
    precision: str
    kinds: tuple[tuple[str, str], ...]  # (quantity, distribution kind)
    position_components: int = 3  # dahl_position's profile components
    servo: ServoEffects = ServoEffects()  # which servo effects are on (niasa_jax.models.servo)
    # A grid of controller settings batched with the trials (niasa_jax.engine.grid): global trial index
    # g = point * trials_per_point + trial; None = one setting, the study's.
    grid: Any = None
    structure: StructureConfig | None = None  # the plant's structure ([structure]); None = the rigid mass
    structure_kinds: tuple[tuple[str, tuple[str, ...]], ...] = ()  # (StructureDraws field, kind per entry)
    shaping: ShapingConfig | None = None  # loop shaping and extra feedforward ([shaping]); None = none

    def sim_config(self) -> SimConfig:
        friction = FRICTION_MODELS[self.friction]
        controller = NIASA() if self.controller == "niasa" else PID()
        return SimConfig(friction=friction, controller=controller, profile=PROFILES[self.profile],
                         n_steps=self.n_steps, substeps=self.substeps, noise=self.noise, unroll=self.unroll,
                         servo=self.servo, materialise=True, structure=self.structure, shaping=self.shaping)

    @property
    def dtype(self) -> Any:
        return jnp.float32 if self.precision == "float32" else jnp.float64


@program_cache.serializable
class Draws(NamedTuple):
    """The per-trial distributions of a study: per quantity ``[4]`` numbers in the form of its kind
    (:attr:`StaticStudy.kinds`): fixed ``[value, 0, 0, 0]``, uniform ``[low, high, 0, 0]``,
    log-uniform ``[ln low, ln high, 0, 0]``, normal ``[mean, std, low, high]`` (clip bounds, ±inf when
    not given), log-normal ``[ln median, sigma_log, 0, 0]``; SI units."""
    # Fields in alphabetical order: the leaves (the compiled programs' parameters) keep the order
    # they had when these numbers were a dict (a pytree sorts a dict's keys).

    f0_frac: jax.Array  # friction.initial_force_fraction [-]
    f_c: jax.Array  # friction.f_c_N [N]
    mass: jax.Array  # stage.mass_kg [kg]
    mass_error: jax.Array  # feedforward.mass_error [-]
    shape: jax.Array  # friction.shape [-]
    sigma: jax.Array  # friction.sigma_N_per_m [N/m]
    viscous: jax.Array  # stage.viscous_Ns_per_m [N s/m]


@program_cache.serializable
class StructureDraws(NamedTuple):
    """The ``[structure]`` section's per-trial distributions, each entry ``[4]`` numbers in the form
    of :class:`Draws` (kinds in :attr:`StaticStudy.structure_kinds`); mode quantities ``[modes, 4]``."""

    coupling_damping: jax.Array  # structure.coupling_damping_Ns_per_m [N s/m]
    coupling_stiffness: jax.Array  # structure.coupling_stiffness_N_per_m [N/m]
    current_bandwidth: jax.Array  # structure.current_bandwidth_hz [Hz]
    current_damping: jax.Array  # structure.current_damping [-] (a number)
    load_mass: jax.Array  # structure.load_mass_kg [kg]
    mode_damping: jax.Array  # structure.mode_damping [-], [modes, 4]
    mode_encoder: jax.Array  # structure.mode_encoder_participation [-], [modes, 4]
    mode_frequency: jax.Array  # structure.mode_frequency_hz [Hz], [modes, 4]
    mode_motor: jax.Array  # structure.mode_motor_participation [-], [modes, 4]


# StructureDraws field -> (key of the [structure] section, is a per-mode list)
_STRUCTURE_KEYS = {"coupling_damping": ("coupling_damping_Ns_per_m", False),
                   "coupling_stiffness": ("coupling_stiffness_N_per_m", False),
                   "current_bandwidth": ("current_bandwidth_hz", False), "load_mass": ("load_mass_kg", False),
                   "mode_damping": ("mode_damping", True), "mode_encoder": ("mode_encoder_participation", True),
                   "mode_frequency": ("mode_frequency_hz", True), "mode_motor": ("mode_motor_participation", True)}


def _structure_draws(section: Any) -> tuple[StructureConfig, tuple[tuple[str, tuple[str, ...]], ...], dict[str, Any]]:
    """The static :class:`StructureConfig`, the kinds and the ``[4]``-number rows of a configured
    ``[structure]`` section (a :class:`niasa_jax.config.study.StructureSection`)."""
    config = StructureConfig(modes=section.modes, two_mass=bool(section.two_mass),
                             encoder_on_load=bool(section.encoder_on_load),
                             friction_on_load=bool(section.friction_on_load),
                             current_loop=int(section.current_loop_order))
    kinds: list[tuple[str, tuple[str, ...]]] = []
    rows: dict[str, Any] = {}
    for name, (key, per_mode) in _STRUCTURE_KEYS.items():
        values = list(getattr(section, key)) if per_mode else [getattr(section, key)]
        pairs = [_dist_arrays(v) for v in values]
        kinds.append((name, tuple(k for k, _ in pairs)))
        rows[name] = np.array([r for _, r in pairs], dtype=float).reshape(-1, 4) if per_mode else np.array(pairs[0][1])
    rows.update(current_damping=float(section.current_damping))
    return config, tuple(kinds), rows


def _structure_params(study: "StaticStudy", sd: StructureDraws, key: jax.Array, mass: jax.Array,
                      viscous: jax.Array) -> StructureParams:
    """One trial's :class:`StructureParams`: every entry drawn from its own stream
    ``fold_in(fold_in(key, quantity), entry)`` (``key`` the trial's ``structure`` stream)."""
    out: dict[str, Any] = {}
    for q, (name, kinds) in enumerate(study.structure_kinds):
        prm = getattr(sd, name)
        kq = jax.random.fold_in(key, q)
        if _STRUCTURE_KEYS[name][1]:
            vals = [_draw(kind, prm[i], jax.random.fold_in(kq, i)) for i, kind in enumerate(kinds)]
            out[name] = jnp.stack(vals) if vals else jnp.zeros((0,), prm.dtype)
        else:
            out[name] = _draw(kinds[0], prm, kq)
    return StructureParams(mass=mass, viscous=viscous, current_damping=sd.current_damping, **out)  # the other fields


@program_cache.serializable
class ShapingNumbers(NamedTuple):
    """The ``[shaping]`` section's numbers (:mod:`niasa_jax.models.shaping`), each a 0-d array."""

    jerk: jax.Array  # shaping.feedforward_jerk_kg_s [N s³/m]
    lowpass_hz: jax.Array  # shaping.output_lowpass_hz [Hz]
    mass_scale: jax.Array  # shaping.feedforward_mass_scale [-]
    notch_hz: jax.Array  # shaping.output_notch_hz [Hz]
    notch_zeta_pole: jax.Array  # shaping.output_notch_zeta_pole [-]
    notch_zeta_zero: jax.Array  # shaping.output_notch_zeta_zero [-]
    velocity: jax.Array  # shaping.feedforward_velocity_Ns_per_m [N s/m]


def shaping_of(section: Any) -> tuple[ShapingConfig, dict[str, float]]:
    """(static structure, numbers by :class:`ShapingNumbers` field) of a ``[shaping]`` section."""
    sh = section
    config = ShapingConfig(lowpass=sh.output_lowpass_hz > 0, notch=sh.output_notch_hz > 0,
                           velocity=sh.feedforward_velocity_Ns_per_m != 0, jerk=sh.feedforward_jerk_kg_s != 0)
    return config, {"jerk": sh.feedforward_jerk_kg_s, "lowpass_hz": sh.output_lowpass_hz,
                    "mass_scale": sh.feedforward_mass_scale, "notch_hz": sh.output_notch_hz,
                    "notch_zeta_pole": sh.output_notch_zeta_pole, "notch_zeta_zero": sh.output_notch_zeta_zero,
                    "velocity": sh.feedforward_velocity_Ns_per_m}


@program_cache.serializable
class StudyNumbers(NamedTuple):
    """The dynamic numbers of a study (a pytree of 0-d arrays in the host precision, besides
    :attr:`dists`): changing one does not recompile.  Built from a :class:`~niasa_jax.Study` by
    :func:`build_study`; the static structure is its :class:`StaticStudy`."""
    # Fields in alphabetical order: the leaves (the compiled programs' parameters) keep the order
    # they had when these numbers were a dict (a pytree sorts a dict's keys).

    distance: jax.Array  # move.distance_m [m]
    dists: Draws
    duration: jax.Array  # move.duration_s [s]
    f_c_hat: jax.Array  # controller.f_c_hat_N [N]
    ff_on: jax.Array  # feedforward.enabled as 1.0 / 0.0
    force_limit: jax.Array  # stage.force_limit_N [N]
    force_lsb: jax.Array  # servo.force_lsb_N [N]
    gms_attraction: jax.Array  # friction.gms_attraction_N_per_s [N/s]
    gms_ratio: jax.Array  # friction.gms_stribeck_ratio [-]
    gms_vs: jax.Array  # friction.gms_stribeck_velocity_m_s [m/s]
    grid: Any  # niasa_jax.engine.grid.GridNumbers with a StaticStudy.grid, else None
    kd: jax.Array  # controller.kd_Ns_per_m [N s/m]
    ki: jax.Array  # controller.ki_N_per_m_s, "auto" resolved [N/(m s)]
    kp: jax.Array  # controller.kp_N_per_m [N/m]
    lugre_ratio: jax.Array  # friction.lugre_stribeck_ratio [-]
    lugre_sigma1: jax.Array  # friction.lugre_sigma1_Ns_per_m [N s/m]
    lugre_vs: jax.Array  # friction.lugre_stribeck_velocity_m_s [m/s]
    noise_std: jax.Array  # stage.noise_std_m [m]
    play_w: jax.Array  # controller.play_half_width_m [m]
    pos_f_c_amp: jax.Array  # friction.position_f_c_amplitude [-]
    pos_lambda_max: jax.Array  # friction.position_wavelength_max_m [m]
    pos_lambda_min: jax.Array  # friction.position_wavelength_min_m [m]
    pos_sigma_amp: jax.Array  # friction.position_sigma_amplitude [-]
    q: jax.Array  # stage.encoder_resolution_m [m]
    ripple_amp: jax.Array  # servo.ripple_amplitude_N [N]
    ripple_period: jax.Array  # servo.ripple_period_m [m]
    servo_period: jax.Array  # 1 / sim.servo_rate_hz [s]
    sigma_hat: jax.Array  # controller.sigma_hat_N_per_m [N/m]
    tau_d: jax.Array  # controller.tau_d_s [s]
    travel: jax.Array  # stage.travel_m [m]
    vib_hi: jax.Array  # servo.vibration_band_hz[1] [Hz]
    vib_lo: jax.Array  # servo.vibration_band_hz[0] [Hz]
    vib_rms: jax.Array  # servo.vibration_rms_N [N]
    structure: Any = None  # StructureDraws with a configured [structure], else None (no leaves: the rigid program)
    shaping: Any = None  # ShapingNumbers with a configured [shaping], else None (no leaves)


def build_study(study: Study | Mapping[str, Any], controller: str) -> tuple[StaticStudy, StudyNumbers]:
    """Split a :class:`~niasa_jax.Study` into the static :class:`StaticStudy` and its dynamic
    :class:`StudyNumbers` (a nested dict in the TOML layout is read as ``Study.from_dict``)."""
    if controller not in CONTROLLERS:
        raise NiasaError(f"unknown controller '{controller}'; expected one of: {', '.join(CONTROLLERS)}")
    study = as_study(study)
    sim, stage, fr, mv, ff, ctl, sv = (study.sim, study.stage, study.friction, study.move, study.feedforward,
                                       study.controller, study.servo)
    kinds, dists = [], {}
    for name, (section, key) in _RANDOM.items():
        kind, prm = _dist_arrays(getattr(getattr(study, section), key))
        kinds.append((name, kind))
        dists[name] = prm
    effects = ServoEffects(delay=bool(sv.computational_delay), quantise=sv.force_lsb_N > 0,
                           ripple=sv.ripple_amplitude_N > 0, vibration=sv.vibration_rms_N > 0)
    static = StaticStudy(controller=controller, friction=fr.model, n_elements=int(fr.elements), profile=mv.profile,
                         n_steps=study.n_steps, substeps=int(sim.substeps), noise=float(stage.noise_std_m) > 0,
                         unroll=int(sim.unroll), precision=sim.precision, kinds=tuple(kinds),
                         position_components=int(fr.position_components), servo=effects)
    f64 = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32  # type: ignore[attr-defined]  # (a dynamic attribute of jax.config)
    a = lambda v: jnp.asarray(v, dtype=f64)  # noqa: E731
    structure_draws = None
    if study.structure.configured:
        sconf, skinds, srows = _structure_draws(study.structure)
        static = dataclasses.replace(static, structure=sconf, structure_kinds=skinds)
        structure_draws = StructureDraws(**{k: a(v) for k, v in srows.items()})
    shaping_numbers = None
    if study.shaping.configured:
        shconf, shnums = shaping_of(study.shaping)
        static = dataclasses.replace(static, shaping=shconf)
        shaping_numbers = ShapingNumbers(**{k: a(v) for k, v in shnums.items()})
    numbers = StudyNumbers(
        kp=a(ctl.kp_N_per_m), kd=a(ctl.kd_Ns_per_m), ki=a(study.resolved_ki_N_per_m_s), tau_d=a(ctl.tau_d_s),
        sigma_hat=a(ctl.sigma_hat_N_per_m), f_c_hat=a(ctl.f_c_hat_N), play_w=a(ctl.play_half_width_m),
        distance=a(mv.distance_m), duration=a(mv.duration_s), travel=a(stage.travel_m),
        force_limit=a(stage.force_limit_N), q=a(stage.encoder_resolution_m), noise_std=a(stage.noise_std_m),
        servo_period=a(1.0 / sim.servo_rate_hz), ff_on=a(1.0 if ff.enabled else 0.0),
        lugre_sigma1=a(fr.lugre_sigma1_Ns_per_m), lugre_ratio=a(fr.lugre_stribeck_ratio),
        lugre_vs=a(fr.lugre_stribeck_velocity_m_s),
        gms_ratio=a(fr.gms_stribeck_ratio), gms_vs=a(fr.gms_stribeck_velocity_m_s),
        gms_attraction=a(fr.gms_attraction_N_per_s), pos_sigma_amp=a(fr.position_sigma_amplitude),
        pos_f_c_amp=a(fr.position_f_c_amplitude), pos_lambda_min=a(fr.position_wavelength_min_m),
        pos_lambda_max=a(fr.position_wavelength_max_m), force_lsb=a(sv.force_lsb_N),
        ripple_amp=a(sv.ripple_amplitude_N), ripple_period=a(sv.ripple_period_m),
        vib_rms=a(sv.vibration_rms_N), vib_lo=a(sv.vibration_band_hz[0]), vib_hi=a(sv.vibration_band_hz[1]),
        dists=Draws(**{k: a(v) for k, v in dists.items()}), grid=None, structure=structure_draws,
        shaping=shaping_numbers,
    )
    return static, numbers


class TrialInfo(NamedTuple):
    """Per-trial drawn quantities returned beside the metrics (host analysis, plots)."""

    sigma: jax.Array  # [N/m]
    f_c: jax.Array  # [N]
    mass: jax.Array  # [kg]
    mass_error: jax.Array  # feedforward mass error [-]
    direction: jax.Array  # +1 up, -1 down
    start: jax.Array  # absolute start position [m]


def make_trial(study: StaticStudy, seed: jax.Array, index: jax.Array, dyn: StudyNumbers) -> tuple[TrialParams, TrialInfo]:
    """The parameters of trial ``index`` of the study with ``seed``: a pure function of both.

    Draws happen in the host precision (float64 when x64 is on); the target's encoder phase is
    computed from the absolute target position there, then every float is cast to the study's
    precision.
    """
    tkey = jax.random.fold_in(jax.random.key(seed), index)
    key = lambda name: jax.random.fold_in(tkey, _STREAM[name])  # noqa: E731
    d = Draws(**{name: _draw(kind, getattr(dyn.dists, name), key(name)) for name, kind in study.kinds})  # drawn values
    D = dyn.distance
    direction = jnp.where(jax.random.bernoulli(key("direction")), 1.0, -1.0).astype(D.dtype)
    lower = jax.random.uniform(key("lower_end"), dtype=D.dtype) * (dyn.travel - D)
    start = jnp.where(direction > 0, lower, lower + D)
    target = start + direction * D
    q = dyn.q
    phase = jnp.where(q > 0, jnp.mod(target / jnp.where(q > 0, q, 1.0), 1.0), 0.0)

    sigma, f_c = d.sigma, d.f_c
    fparams = friction_params(study.friction, sigma, f_c, shape=d.shape, n_elements=study.n_elements,
                              lugre_sigma1=dyn.lugre_sigma1, lugre_stribeck_ratio=dyn.lugre_ratio,
                              lugre_v_s=dyn.lugre_vs, gms_stribeck_ratio=dyn.gms_ratio, gms_v_s=dyn.gms_vs,
                              gms_attraction=dyn.gms_attraction, position_sigma_amplitude=dyn.pos_sigma_amp,
                              position_f_c_amplitude=dyn.pos_f_c_amp, position_wavelength_min=dyn.pos_lambda_min,
                              position_wavelength_max=dyn.pos_lambda_max,
                              position_components=study.position_components, key=key("friction_profile"),
                              target=target, x0=-direction * D)
    if study.controller == "niasa":
        cparams: Any = NIASAParams(dyn.kp, dyn.kd, dyn.tau_d, dyn.sigma_hat, dyn.f_c_hat, dyn.play_w,
                                         MIN_STEP_COUNTS * dyn.q)
    elif study.controller == "pi_tau":
        cparams = PIDParams(dyn.kp, dyn.kp / dyn.tau_d, dyn.kd)
    else:
        cparams = PIDParams(dyn.kp, dyn.ki, dyn.kd)
    f0 = d.f0_frac * f_c
    stage = StageParams(d.mass, d.viscous, dyn.force_limit, q, phase, dyn.noise_std)
    p = TrialParams(
        stage=stage, friction=fparams, controller=cparams,
        distance=direction * D, duration=dyn.duration,
        ff_mass=dyn.ff_on * d.mass * (1.0 + d.mass_error),
        friction0=f0, integral0=f0, model_force0=d.f0_frac * dyn.f_c_hat, direction0=-direction,
        servo_period=dyn.servo_period, noise_key=jax.random.key_data(key("noise")),
        servo=servo_params(key("vibration"), force_lsb=dyn.force_lsb, ripple_amplitude=dyn.ripple_amp,
                           ripple_period=dyn.ripple_period, target=target, vibration_rms=dyn.vib_rms,
                           band_low_hz=dyn.vib_lo, band_high_hz=dyn.vib_hi) if study.servo.any else None,
        structure=(None if study.structure is None else
                   _structure_params(study, dyn.structure, key("structure"), d.mass, d.viscous)),
    )
    if study.shaping is not None:
        sh = dyn.shaping
        p = p._replace(ff_mass=p.ff_mass * sh.mass_scale, shaping=shaping_params(
            dyn.servo_period, lowpass_hz=sh.lowpass_hz, notch_hz=sh.notch_hz, notch_zeta_zero=sh.notch_zeta_zero,
            notch_zeta_pole=sh.notch_zeta_pole, mass_scale=sh.mass_scale, velocity_gain=sh.velocity, jerk_gain=sh.jerk))
    dt = study.dtype
    p = jax.tree_util.tree_map(lambda a: a.astype(dt) if jnp.issubdtype(a.dtype, jnp.floating) else a, p)
    return p, TrialInfo(sigma, f_c, d.mass, d.mass_error, direction, start)


# Trials are simulated in vectorised blocks of MIN_BLOCK · j trials (at most MAX_BLOCK), at least
# two blocks per device and chunk, so every block runs the same kind of looped vectorised code
# whatever the chunk size or device count.  A vectorised and a scalar XLA program may round
# differently in the last bit (and the encoder quantiser can turn such a bit into one count), but
# vectorised widths that are multiples of MIN_BLOCK give bit-identical trials (tested:
# tests/test_montecarlo.py); wider blocks amortise the per-operation cost of the scan body, which
# is what a 256-wide block spends most of its time on (benchmarks/fleet.py: float32 gains ~1.6x,
# float64 ~1.2x going from 256 to 2048).  float32 takes twice the trials for the same bytes per
# array (16 kB): its per-operation cost is spread over twice the lanes (+2-7 % float32 over 2048,
# same bits; float64 gains nothing beyond 2048, issue 13).
MIN_BLOCK = 256
MAX_BLOCK = 2048  # float64
MAX_BLOCK_FLOAT32 = 4096
# A GPU runs a block's trials in parallel threads, not in one core's vector registers: it wants as
# many in flight as the chunk has (up to this), not a cache-sized block.
MAX_BLOCK_ACCELERATOR = 131072


def max_block_for(precision: str, platform: str = "cpu") -> int:
    """The widest vectorised block a chunk of ``precision`` trials uses on ``platform``."""
    if platform != "cpu":
        return MAX_BLOCK_ACCELERATOR
    return MAX_BLOCK_FLOAT32 if precision == "float32" else MAX_BLOCK


def block_size(per_device: int, max_block: int = MAX_BLOCK) -> int:
    """The vectorised block width for ``per_device`` trials (a multiple of ``2 * MIN_BLOCK``):
    the widest multiple of :data:`MIN_BLOCK`, at most ``max_block``, that splits them into
    at least two equal blocks."""
    if per_device % (2 * MIN_BLOCK):
        raise ValueError(f"per-device chunk {per_device} is not a multiple of {2 * MIN_BLOCK}")
    return max(b for b in range(MIN_BLOCK, max_block + 1, MIN_BLOCK) if per_device % b == 0 and per_device // b >= 2)


def _chunk_impl(study: StaticStudy, seed: jax.Array, indices: jax.Array, dyn: StudyNumbers, tolerances: jax.Array,
                max_block: int = MAX_BLOCK):
    """Per device: the local trial indices, in blocks of :func:`block_size`, one ``lax.map`` step each."""
    config = study.sim_config()

    def one(i):
        p, info = make_trial(study, seed, i, dyn) if study.grid is None else study.grid.trial(study, seed, i, dyn)
        return simulate(config, p, tolerances.astype(study.dtype))[0], info

    out = jax.lax.map(jax.vmap(one), indices.reshape(-1, block_size(indices.shape[0], max_block)))
    return jax.tree_util.tree_map(lambda a: a.reshape((-1,) + a.shape[2:]), out)


@functools.lru_cache(maxsize=32)
def _compiled_chunk(study: StaticStudy, mesh: jax.sharding.Mesh) -> Callable[..., Any]:
    """The chunk program of ``study`` on ``mesh`` (to be jitted): per-trial fields as a flat tuple
    in the order of :data:`RESULT_FIELDS` + :data:`INFO_FIELDS` (a flat tuple can be exported,
    :mod:`niasa_jax.engine.program_cache`)."""
    P = jax.sharding.PartitionSpec
    max_block = max_block_for(study.precision, mesh.devices.flat[0].platform)
    sharded = jax.shard_map(functools.partial(_chunk_impl, study, max_block=max_block), mesh=mesh,
                            in_specs=(P(), P("trials"), P(), P()), out_specs=P("trials"))

    def _chunk_impl_flat(seed, indices, dyn, tolerances):
        res, info = sharded(seed, indices, dyn, tolerances)
        return tuple(res) + tuple(info)

    return _chunk_impl_flat


def local_mesh(devices: list[Any] | None) -> jax.sharding.Mesh:
    devs = devices if devices is not None else jax.local_devices()
    return jax.sharding.Mesh(np.array(devs), ("trials",))


RESULT_FIELDS = SettleResult._fields
INFO_FIELDS = TrialInfo._fields


def padded_chunk_size(chunk_size: int, n_trials: int, n_devices: int) -> int:
    """The chunk actually run: a multiple of 2 × :data:`MIN_BLOCK` × devices, at most what is needed.

    At least two blocks per device: XLA simplifies a one-trip ``lax.map`` into straight-line code
    whose fusion (and so last-bit rounding) differs from the looped body (measured), which would
    break the bit-for-bit independence of the split.

    Among those multiples (up to ``chunk_size``, rounded up to one unit) it takes the largest whose
    padded total is within 2 % of the least padding possible (10,000 trials on 2 devices and
    ``chunk_size`` 16384: one chunk of 10,240, run as 2 devices × 4 blocks of 1280, rather than one of
    16,384, which pads 64 %).
    """
    unit = 2 * MIN_BLOCK * n_devices
    n = max(n_trials, 1)
    sizes = [unit * k for k in range(1, max(1, math.ceil(min(chunk_size, n) / unit)) + 1)]
    best = min(c * math.ceil(n / c) for c in sizes)
    return max(c for c in sizes if c * math.ceil(n / c) <= 1.02 * best)


_EXECUTABLES: collections.OrderedDict[Any, Any] = collections.OrderedDict()  # (chunk fn, chunk, types) -> program
_MAX_EXECUTABLES = 32


class ChunkRunner:
    """Runs chunks of exactly ``chunk`` trials of one study (a shorter last chunk is padded).

    The chunk program is compiled once per (study, devices, chunk shape) and process, ahead of the
    first chunk, and the time that takes (tracing, XLA compilation or loading it from the persistent
    cache, see :mod:`niasa_jax.runtime`) is kept apart in :attr:`compile_seconds`, so that a rate
    computed from the chunks' own time measures the simulation, not the compiler.

    ``chunk`` must be a multiple of ``2 * MIN_BLOCK`` × devices (:func:`padded_chunk_size` gives one).
    """

    def __init__(self, study: StaticStudy, dyn: StudyNumbers, tolerances_m: np.ndarray, seed: int, chunk: int,
                 devices: list[Any] | None = None):
        self.study = study
        self.mesh = local_mesh(devices)
        unit = 2 * MIN_BLOCK * self.mesh.devices.size
        if chunk % unit:
            raise ValueError(f"chunk {chunk} is not a multiple of {unit} (2 x MIN_BLOCK x devices)")
        self.chunk = int(chunk)
        self._sharded = jax.sharding.NamedSharding(self.mesh, jax.sharding.PartitionSpec("trials"))
        replicated = jax.sharding.NamedSharding(self.mesh, jax.sharding.PartitionSpec())
        self._args = (jax.device_put(jnp.asarray(seed, dtype=jnp.uint32), replicated),
                      jax.device_put(dyn, replicated),
                      jax.device_put(jnp.asarray(tolerances_m), replicated))
        self.compile_seconds = 0.0
        self._exe: Any = None

    def _executable(self, idx_dev: jax.Array) -> Any:
        seed_arr, dyn_r, tol_r = self._args
        fn = _compiled_chunk(self.study, self.mesh)  # a new function after _compiled_chunk.cache_clear(): retraced
        key = (fn, self.chunk, jax.tree_util.tree_structure(dyn_r),
               tuple((a.shape, str(a.dtype)) for a in jax.tree_util.tree_leaves((seed_arr, dyn_r, tol_r))))
        exe = _EXECUTABLES.get(key)
        if exe is None:
            t0 = time.perf_counter()
            exe = program_cache.lower(fn, "_chunk_impl", (self.study, self.chunk), (seed_arr, idx_dev, dyn_r, tol_r),
                                      self.mesh).compile()
            self.compile_seconds += time.perf_counter() - t0
            _EXECUTABLES[key] = exe
            while len(_EXECUTABLES) > _MAX_EXECUTABLES:
                _EXECUTABLES.popitem(last=False)
        else:
            _EXECUTABLES.move_to_end(key)
        return exe

    def __call__(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        """Per-trial metrics and draws (NumPy, leading axis = trial) of the trials ``idx`` (at most ``chunk``)."""
        idx = np.asarray(idx, dtype=np.int64)
        n = len(idx)
        if not 0 < n <= self.chunk:
            raise ValueError(f"a chunk holds 1..{self.chunk} trials, got {n}")
        padded = np.concatenate([idx, np.full(self.chunk - n, idx[-1], dtype=np.int64)])
        idx_dev = jax.device_put(jnp.asarray(padded, dtype=jnp.uint32), self._sharded)
        if self._exe is None:
            self._exe = self._executable(idx_dev)
        seed_arr, dyn_r, tol_r = self._args
        out = self._exe(seed_arr, idx_dev, dyn_r, tol_r)
        return {k: np.asarray(v)[:n] for k, v in zip(RESULT_FIELDS + INFO_FIELDS, out)}


def iter_chunks(study: StaticStudy, dyn: StudyNumbers, tolerances_m: np.ndarray, seed: int, indices: np.ndarray,
                chunk_size: int = 16384, devices: list[Any] | None = None):
    """Yield ``(offset, results)`` per chunk of ``indices``: per-trial metrics and draws as NumPy.

    ``offset`` is the position of the chunk's first trial in ``indices``.  The trial axis of each
    chunk is sharded over ``devices`` (default: all local devices); every chunk is padded to the
    same shape (:func:`padded_chunk_size` of ``chunk_size`` and ``len(indices)``), so there is one
    compilation.  A trial's result depends only on (seed, index), bit for bit, not on
    ``chunk_size`` or the device count (tested).
    """
    indices = np.asarray(indices, dtype=np.int64)
    n_dev = len(devices) if devices is not None else jax.local_device_count()
    chunk = padded_chunk_size(chunk_size, len(indices), n_dev)
    runner = ChunkRunner(study, dyn, tolerances_m, seed, chunk, devices)
    for start in range(0, len(indices), chunk):
        yield start, runner(indices[start:start + chunk])


def run_trials(study: StaticStudy, dyn: StudyNumbers, tolerances_m: np.ndarray, seed: int, indices: np.ndarray,
               chunk_size: int = 16384, devices: list[Any] | None = None,
               on_chunk: Callable[[int], None] | None = None) -> dict[str, np.ndarray]:
    """Simulate the trials ``indices`` of a prepared static study; return per-trial metrics and draws
    as NumPy arrays (leading axis = trial).  See :func:`iter_chunks`.

    The chunk loop alone (no statistics, checkpoints or processes), for checking the engine itself
    (tests, benchmarks); a study runs through :func:`niasa_jax.engine.fleet.run_study`."""
    out: dict[str, list[np.ndarray]] = {k: [] for k in RESULT_FIELDS + INFO_FIELDS}
    for _, res in iter_chunks(study, dyn, tolerances_m, seed, indices, chunk_size, devices):
        for k, v in res.items():
            out[k].append(v)
        if on_chunk is not None:
            on_chunk(len(res["settled"]))
    return {k: np.concatenate(v) for k, v in out.items()} if out["settled"] else {k: np.zeros((0,)) for k in out}


def trace_trials(study: Study | Mapping[str, Any], controller: str, seed: int,
                 indices: list[int] | np.ndarray) -> dict[str, np.ndarray]:
    """Full per-sample traces of a few trials (for plots): arrays of shape [len(indices), n_steps].

    Positions are relative to each move's target; ``start`` and ``direction`` give the absolute
    frame.  Memory is n_steps × 7 floats per trial: ask for a few trials, not thousands.
    """
    typed = as_study(study)
    static, dyn = build_study(typed, controller)
    config = static.sim_config()
    tol = jnp.asarray(np.asarray(typed.sim.tolerances_nm, dtype=float) * 1e-9, dtype=static.dtype)

    @jax.jit
    def run(idx):
        def one(i):
            p, info = make_trial(static, jnp.asarray(seed, jnp.uint32), i, dyn)
            res, tr = simulate(config, p, tol, trace=True)
            return res, tr, info, p.duration
        return jax.vmap(one)(idx)

    res, tr, info, duration = run(jnp.asarray(np.asarray(indices), dtype=jnp.uint32))
    out = {k: np.asarray(v) for k, v in tr._asdict().items()}
    out.update({f"result_{k}": np.asarray(v) for k, v in res._asdict().items()})
    out.update({k: np.asarray(v) for k, v in info._asdict().items()})
    out["duration"] = np.asarray(duration)
    return out


# ----------------------------------------------------------------------------------------------
# Summaries (exact and mergeable: niasa_jax.engine.stats)


def summarize_tolerance(settle_time_s: np.ndarray) -> dict[str, Any]:
    """Statistics of one tolerance's settling times [s] (+inf = unsettled), reported in ms.

    ``mean_ms``/``std_ms`` (ddof = 1) are over the settled trials only and are always read together
    with ``settled_fraction``; ``mean_se_ms`` = std/√settled; ``median_ms``/``p95_ms`` count
    unsettled trials as longer than the record and are ``None`` when the quantile falls on one.
    Computed exactly (:class:`niasa_jax.engine.stats.SettleStats`), independent of the trials' order.
    """
    return SettleStats.from_times(np.asarray(settle_time_s, dtype=np.float64)[:, None]).band_summary(0)


def summarize(results: dict[str, np.ndarray], tolerances_nm: list[float]) -> dict[str, Any]:
    """``{tolerance key: summarize_tolerance}`` of per-trial results (``settle_time`` [N, K])."""
    return SettleStats.from_times(results["settle_time"], tolerances_nm).summary()


def sample_params(study: StaticStudy, dyn: StudyNumbers, seed: int, indices: np.ndarray) -> tuple[TrialParams, TrialInfo]:
    """The batched parameters of trials ``indices`` (leading axis = trial), as NumPy arrays."""
    fn = jax.jit(jax.vmap(lambda i: make_trial(study, jnp.asarray(seed, jnp.uint32), i, dyn)))
    p, info = fn(jnp.asarray(np.asarray(indices), dtype=jnp.uint32))
    return jax.tree_util.tree_map(np.asarray, p), jax.tree_util.tree_map(np.asarray, info)
