"""Study configuration: defaults (the paper's experiment), TOML loading and validation.

A configuration is a nested dict of plain values, SI units, the unit in each key's name.  Any
numeric per-trial quantity may be a *distribution* instead of a number:

    {dist = "uniform", low = ..., high = ...}
    {dist = "loguniform", low = ..., high = ...}
    {dist = "normal", mean = ..., std = ..., low = ..., high = ...}   # low/high optional (clipped)
    {dist = "lognormal", median = ..., sigma_log = ...}

Defaults follow Section VI of the paper (NOTES.md): Aerotech ALS-130-H, m = 1.8 kg, 8 kHz servo,
5 mm moves in 154 ms up and down a 100 mm travel, σ from 4 to 16 N/µm (log-uniform: median 8 N/µm,
the measured mean), F_C near 0.62 N; controller σ̂ = 4 N/µm, F̂_C = 0.6 N, τ_d = 10 ms, the Table I
PID gains k_P = 0.8 N/µm and k_D = 8.5e-4 N·s/µm.

Validation raises :class:`NiasaError` naming the key (``friction.sigma_N_per_m``) and the accepted
range.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

from ..errors import NiasaError

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover
    import tomli as tomllib  # type: ignore[no-redef]


DEFAULTS: dict[str, Any] = {
    "sim": {
        "servo_rate_hz": 8000.0,
        "substeps": 4,
        "record_s": 1.0,  # simulated time per trial from the start of the move (PID needs ~0.85 s to settle to 3 nm in every trial)
        "tolerances_nm": [3, 5, 10, 20, 50, 100],
        "chunk_size": 16384,
        "unroll": 2,
        "precision": "float64",
    },
    "stage": {
        "mass_kg": 1.8,
        "viscous_Ns_per_m": 0.0,
        "force_limit_N": 20.0,
        "encoder_resolution_m": 61e-12,
        "noise_std_m": 0.0,
        "travel_m": 0.1,
    },
    "friction": {
        "model": "dahl",  # dahl | dahl_shape | maxwell_slip | lugre | none
        "sigma_N_per_m": {"dist": "loguniform", "low": 4e6, "high": 16e6},
        "f_c_N": {"dist": "normal", "mean": 0.62, "std": 0.03, "low": 0.5, "high": 0.75},
        "shape": 1.0,  # Dahl shape factor i (dahl_shape only)
        "elements": 8,  # Maxwell-slip elements (maxwell_slip only)
        # LuGre only (sigma_N_per_m is its bristle stiffness sigma0, f_c_N its Coulomb level)
        "lugre_sigma1_Ns_per_m": 300.0,
        "lugre_stribeck_ratio": 1.2,  # F_S / F_C
        "lugre_stribeck_velocity_m_s": 1e-3,
        # gms only (generalized Maxwell-slip: the maxwell_slip elements with a Stribeck sliding curve)
        "gms_stribeck_ratio": 1.3,  # F_S / F_C
        "gms_stribeck_velocity_m_s": 1e-3,
        "gms_attraction_N_per_s": 60.0,  # C: slipping elements follow the curve with time constant F/C
        # dahl_position only: sigma(x), F_C(x) = mean * (1 + amplitude * smooth random profile in [-1, 1])
        "position_sigma_amplitude": 0.3,
        "position_f_c_amplitude": 0.1,
        "position_wavelength_min_m": 5e-3,
        "position_wavelength_max_m": 50e-3,
        "position_components": 3,
        # initial friction force as a fraction of F_C: the state left by the previous move
        "initial_force_fraction": {"dist": "uniform", "low": -1.0, "high": 1.0},
    },
    "move": {
        "distance_m": 5e-3,
        "duration_s": 0.154,
        "profile": "cycloidal",  # cycloidal | poly7
    },
    "feedforward": {
        "enabled": True,
        # relative error of the drive's mass estimate (mass feedforward is never exact)
        "mass_error": {"dist": "uniform", "low": -0.2, "high": 0.2},
    },
    "controller": {
        "kp_N_per_m": 8e5,
        "kd_Ns_per_m": 850.0,
        # factory PID integral gain [N/(m s)]; "auto" = integral zero one decade below crossover
        "ki_N_per_m_s": "auto",
        "tau_d_s": 0.01,
        "sigma_hat_N_per_m": 4e6,
        "f_c_hat_N": 0.6,
        "play_half_width_m": 122e-12,
    },
    # Effects a real servo loop has (niasa_jax.models.servo); each off by default, as in the paper.
    "servo": {
        "computational_delay": False,  # the force computed at sample k is applied from sample k+1
        "force_lsb_N": 0.0,  # DAC/force quantum; 0 = off (16 bits over +-20 N: 6.1e-4)
        "ripple_amplitude_N": 0.0,  # force ripple A sin(2 pi x / period); 0 = off
        "ripple_period_m": 0.03,
        "vibration_rms_N": 0.0,  # floor vibration: band-limited disturbance force; 0 = off
        "vibration_band_hz": [1.0, 100.0],
    },
    # Plant structure (niasa_jax.models.structure), off by default: the rigid mass of the paper.
    # Which parts exist is static (the number of modes, two_mass, the sides, the current loop's
    # order); every number may be a per-trial distribution (mode lists: one entry per mode, each a
    # number or a distribution).
    "structure": {
        "mode_frequency_hz": [],  # modes in modal form on the rigid mass: frequency f_i [Hz]
        "mode_damping": [],  # damping ratio zeta_i [-]
        "mode_motor_participation": [],  # phi_m,i at the motor (force and friction) [-]
        "mode_encoder_participation": [],  # phi_e,i at the encoder [-] (phi_e phi_m < 0: non-collocated)
        "two_mass": False,  # a motor/load pair instead of rigid mass + modes
        "load_mass_kg": 0.9,  # m_L of stage.mass_kg (two_mass)
        "coupling_stiffness_N_per_m": 2e7,  # spring k between motor and load (two_mass)
        "coupling_damping_Ns_per_m": 50.0,  # damper c between motor and load (two_mass)
        "encoder_on_load": False,  # two_mass: the encoder reads the load (else the motor)
        "friction_on_load": False,  # two_mass: friction and the viscous term act on the load (else the motor)
        "current_loop_order": 0,  # current loop between command and force: 0 (none), 1 or 2
        "current_bandwidth_hz": 2000.0,  # its -3 dB bandwidth f_c [Hz]
        "current_damping": 2 ** -0.5,  # zeta_c of a second-order current loop [-]
    },
    # Loop shaping on the controller's command and feedforward beyond the mass term
    # (niasa_jax.models.shaping), off by default; `niasa tune --shaping` tunes these numbers.
    "shaping": {
        "output_lowpass_hz": 0.0,  # first-order low-pass on the feedback command [Hz]; 0 = off
        "output_notch_hz": 0.0,  # notch on the feedback command [Hz]; 0 = off
        "output_notch_zeta_zero": 0.1,  # the notch's zero damping (its depth) [-]
        "output_notch_zeta_pole": 0.7,  # the notch's pole damping (its width) [-]
        "feedforward_mass_scale": 1.0,  # multiplies the acceleration feedforward's mass [-]
        "feedforward_velocity_Ns_per_m": 0.0,  # velocity feedforward k_v v_ref; 0 = off
        "feedforward_jerk_kg_s": 0.0,  # jerk feedforward k_j j_ref [N s^3/m]; 0 = off
    },
}

DISTRIBUTIONS = {
    "uniform": ("low", "high"),
    "loguniform": ("low", "high"),
    "normal": ("mean", "std"),
    "lognormal": ("median", "sigma_log"),
}

# Keys that may be distributions (drawn per trial); everything else numeric must be a number.
RANDOM_KEYS = {
    ("stage", "mass_kg"),
    ("stage", "viscous_Ns_per_m"),
    ("friction", "sigma_N_per_m"),
    ("friction", "f_c_N"),
    ("friction", "shape"),
    ("friction", "initial_force_fraction"),
    ("feedforward", "mass_error"),
}
# The [structure] section's per-trial quantities (drawn by niasa_jax.engine.batch's structure draws);
# the mode lists' entries may be distributions too (STRUCTURE_MODE_KEYS).
STRUCTURE_RANDOM_KEYS = ("load_mass_kg", "coupling_stiffness_N_per_m", "coupling_damping_Ns_per_m",
                         "current_bandwidth_hz")
STRUCTURE_MODE_KEYS = ("mode_frequency_hz", "mode_damping", "mode_motor_participation", "mode_encoder_participation")

#: the scan body is unrolled ``unroll`` times and holds ``substeps`` plant steps each (Python-unrolled):
#: bounds on the compiled program's size (an unroll of 2000 ran the compiler out of 24 GB)
MAX_UNROLL = 32
MAX_UNROLLED_SUBSTEPS = 512

FRICTION_MODELS = ("dahl", "dahl_shape", "maxwell_slip", "lugre", "gms", "dahl_position", "none")
PROFILES = ("cycloidal", "poly7")
PRECISIONS = ("float64", "float32")


def deep_merge(base: dict[str, Any], override: dict[str, Any], where: str = "") -> dict[str, Any]:
    """Merge ``override`` into a copy of ``base``; unknown keys are an error (typos are caught)."""
    out = copy.deepcopy(base)
    for key, value in override.items():
        name = f"{where}{key}"
        if key not in base:
            raise NiasaError(f"unknown config key '{name}'; expected one of: {', '.join(sorted(base))}")
        if isinstance(base[key], dict) and "dist" not in base[key]:
            if not isinstance(value, dict):
                raise NiasaError(f"config key '{name}' must be a table of settings, got {value!r}")
            out[key] = deep_merge(base[key], value, name + ".")
        else:
            out[key] = copy.deepcopy(value)
    return out


def read_toml(path: str | Path, what: str = "config file") -> dict[str, Any]:
    """A TOML file as a dict; a missing or malformed file is a one-line NiasaError naming it."""
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise NiasaError(f"{what} '{path}' not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise NiasaError(f"{what} '{path}' is not valid TOML: {exc}") from None
    except OSError as exc:  # a folder, no permission
        raise NiasaError(f"{what} '{path}' cannot be read: {exc.strerror or exc}") from None


def load_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """The default configuration, updated from a TOML file and then from ``overrides``; validated."""
    cfg = copy.deepcopy(DEFAULTS)
    if path is not None:
        path = Path(path)
        data = read_toml(path)
        try:
            cfg = deep_merge(cfg, data)
        except NiasaError as exc:
            raise NiasaError(f"{path}: {exc}") from None
    if overrides:
        cfg = deep_merge(cfg, overrides)
    validate(cfg)
    return cfg


def dist_bounds(value: Any) -> tuple[float, float]:
    """Smallest and largest value a number or distribution spec can produce (normal: ±6 std)."""
    if not isinstance(value, dict):
        return float(value), float(value)
    kind = value["dist"]
    if kind in ("uniform", "loguniform"):
        return float(value["low"]), float(value["high"])
    if kind == "normal":
        lo = value.get("low", value["mean"] - 6 * value["std"])
        hi = value.get("high", value["mean"] + 6 * value["std"])
        return float(lo), float(hi)
    if kind == "lognormal":
        return value["median"] * math.exp(-6 * value["sigma_log"]), value["median"] * math.exp(6 * value["sigma_log"])
    raise AssertionError(kind)


def _check_number(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise NiasaError(f"config key '{name}' must be a finite number, got {value!r}")
    return float(value)


def _check_dist(name: str, value: Any) -> None:
    if not isinstance(value, dict):
        _check_number(name, value)
        return
    kind = value.get("dist")
    if kind not in DISTRIBUTIONS:
        raise NiasaError(f"config key '{name}': dist must be one of {', '.join(DISTRIBUTIONS)}, got {kind!r}")
    allowed = set(DISTRIBUTIONS[kind]) | {"dist"} | ({"low", "high"} if kind == "normal" else set())
    for k in value:
        if k not in allowed:
            raise NiasaError(f"config key '{name}.{k}' is not a parameter of a {kind} distribution; expected {sorted(allowed - {'dist'})}")
    for k in DISTRIBUTIONS[kind]:
        if k not in value:
            raise NiasaError(f"config key '{name}': a {kind} distribution needs '{k}'")
        _check_number(f"{name}.{k}", value[k])
    if kind in ("uniform", "loguniform") and not value["low"] <= value["high"]:
        raise NiasaError(f"config key '{name}': low ({value['low']}) must not exceed high ({value['high']})")
    if kind == "loguniform" and value["low"] <= 0:
        raise NiasaError(f"config key '{name}': a loguniform distribution needs low > 0, got {value['low']}")
    if kind in ("normal",) and value["std"] < 0 or kind == "lognormal" and value["sigma_log"] < 0:
        raise NiasaError(f"config key '{name}': the spread must be >= 0")


def _positive(cfg: dict[str, Any], section: str, key: str, *, allow_zero: bool = False) -> tuple[float, float]:
    name = f"{section}.{key}"
    value = cfg[section][key]
    if (section, key) in RANDOM_KEYS:
        _check_dist(name, value)
    else:
        _check_number(name, value)
    lo, hi = dist_bounds(value)
    if lo < 0 or (lo == 0 and not allow_zero):
        rng = ">= 0" if allow_zero else "> 0"
        raise NiasaError(f"config key '{name}' must be {rng} for every trial, got values down to {lo:g}")
    return lo, hi


def validate(cfg: dict[str, Any]) -> None:
    """Check every field; raise :class:`NiasaError` naming the first bad one and the accepted range."""
    sim, stage, fr, mv, ff, ctl = (cfg[k] for k in ("sim", "stage", "friction", "move", "feedforward", "controller"))
    rate_lo, _ = _positive(cfg, "sim", "servo_rate_hz")
    for key in ("substeps", "chunk_size", "unroll"):
        v = sim[key]
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise NiasaError(f"config key 'sim.{key}' must be an integer >= 1, got {v!r}")
    if sim["unroll"] > MAX_UNROLL:
        raise NiasaError(f"config key 'sim.unroll' = {sim['unroll']} exceeds {MAX_UNROLL}: it changes speed only, and the "
                         "compiled program holds that many copies of the servo period (2 is the measured default)")
    if sim["substeps"] * sim["unroll"] > MAX_UNROLLED_SUBSTEPS:
        raise NiasaError(f"config keys 'sim.substeps' × 'sim.unroll' = {sim['substeps']} × {sim['unroll']} exceed "
                         f"{MAX_UNROLLED_SUBSTEPS}: the compiled program holds that many copies of the plant step "
                         f"(512 took 43 s and 0.9 GB to compile); lower sim.unroll to 1 or raise sim.servo_rate_hz")
    _positive(cfg, "sim", "record_s")
    tols = sim["tolerances_nm"]
    if not isinstance(tols, list) or not tols:
        raise NiasaError(f"config key 'sim.tolerances_nm' must be a non-empty list of numbers, got {tols!r}")
    for t in tols:
        if _check_number("sim.tolerances_nm", t) <= 0:
            raise NiasaError(f"config key 'sim.tolerances_nm' must hold tolerances > 0 nm, got {t!r}")
    if sim["precision"] not in PRECISIONS:
        raise NiasaError(f"config key 'sim.precision' must be one of {', '.join(PRECISIONS)}, got {sim['precision']!r}")
    m_lo, _ = _positive(cfg, "stage", "mass_kg")
    _positive(cfg, "stage", "viscous_Ns_per_m", allow_zero=True)
    _positive(cfg, "stage", "force_limit_N")
    _positive(cfg, "stage", "encoder_resolution_m", allow_zero=True)
    _positive(cfg, "stage", "noise_std_m", allow_zero=True)
    _positive(cfg, "stage", "travel_m")
    if fr["model"] not in FRICTION_MODELS:
        raise NiasaError(f"config key 'friction.model' must be one of {', '.join(FRICTION_MODELS)}, got {fr['model']!r}")
    _, sigma_hi = _positive(cfg, "friction", "sigma_N_per_m")
    _positive(cfg, "friction", "f_c_N")
    _, shape_hi = _positive(cfg, "friction", "shape")
    _check_dist("friction.initial_force_fraction", fr["initial_force_fraction"])
    lo, hi = dist_bounds(fr["initial_force_fraction"])
    if lo < -1 or hi > 1:
        raise NiasaError(f"config key 'friction.initial_force_fraction' must stay within [-1, 1], got [{lo:g}, {hi:g}]")
    _positive(cfg, "friction", "lugre_sigma1_Ns_per_m", allow_zero=True)
    _positive(cfg, "friction", "lugre_stribeck_velocity_m_s")
    if _check_number("friction.lugre_stribeck_ratio", fr["lugre_stribeck_ratio"]) < 1:
        raise NiasaError(f"config key 'friction.lugre_stribeck_ratio' must be >= 1 (F_S >= F_C), got {fr['lugre_stribeck_ratio']!r}")
    if isinstance(fr["elements"], bool) or not isinstance(fr["elements"], int) or fr["elements"] < 1:
        raise NiasaError(f"config key 'friction.elements' must be an integer >= 1, got {fr['elements']!r}")
    d_lo, d_hi = _positive(cfg, "move", "distance_m")
    _positive(cfg, "move", "duration_s")
    if d_hi > stage["travel_m"]:
        raise NiasaError(f"config key 'move.distance_m' ({d_hi:g} m) exceeds the travel stage.travel_m ({stage['travel_m']:g} m)")
    if mv["profile"] not in PROFILES:
        raise NiasaError(f"config key 'move.profile' must be one of {', '.join(PROFILES)}, got {mv['profile']!r}")
    if mv["duration_s"] >= sim["record_s"]:
        raise NiasaError(f"config key 'sim.record_s' ({sim['record_s']:g} s) must exceed move.duration_s ({mv['duration_s']:g} s): settling is measured after the move")
    if not isinstance(ff["enabled"], bool):
        raise NiasaError(f"config key 'feedforward.enabled' must be true or false, got {ff['enabled']!r}")
    _check_dist("feedforward.mass_error", ff["mass_error"])
    if dist_bounds(ff["mass_error"])[0] <= -1:
        raise NiasaError("config key 'feedforward.mass_error' must stay > -1 (a positive mass estimate)")
    _positive(cfg, "controller", "kp_N_per_m")
    _positive(cfg, "controller", "kd_Ns_per_m", allow_zero=True)
    if ctl["ki_N_per_m_s"] != "auto":
        _positive(cfg, "controller", "ki_N_per_m_s", allow_zero=True)
    _positive(cfg, "controller", "tau_d_s")
    _positive(cfg, "controller", "sigma_hat_N_per_m", allow_zero=True)
    _positive(cfg, "controller", "f_c_hat_N")
    _positive(cfg, "controller", "play_half_width_m", allow_zero=True)
    _validate_truths_and_servo(cfg)
    friction_mass = _validate_structure(cfg, m_lo)
    _validate_shaping(cfg, rate_lo)
    check_substeps(cfg, sigma_hi, shape_hi, friction_mass, rate_lo)


def _validate_shaping(cfg: dict[str, Any], rate_lo: float) -> None:
    """The [shaping] section: filter frequencies 0 (off) or inside (0, Nyquist), dampings > 0, finite gains."""
    sh = cfg.get("shaping")
    if sh is None:
        return
    for key in sh:
        v = sh[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise NiasaError(f"config key 'shaping.{key}' must be a finite number, got {v!r}")
    for key in ("output_lowpass_hz", "output_notch_hz"):
        if not 0 <= sh[key] < rate_lo / 2:
            raise NiasaError(f"config key 'shaping.{key}' must be 0 (off) or a frequency in (0, {rate_lo / 2:g}) Hz "
                             f"(below Nyquist of sim.servo_rate_hz), got {sh[key]!r}")
    for key in ("output_notch_zeta_zero", "output_notch_zeta_pole", "feedforward_mass_scale"):
        if sh[key] <= 0:
            raise NiasaError(f"config key 'shaping.{key}' must be > 0, got {sh[key]!r}")


def _structure_number(name: str, value: Any, low: float | None, allow_zero: bool = False) -> tuple[float, float]:
    """Check a number or distribution of the [structure] section; its (lowest, highest) value."""
    _check_dist(name, value)
    lo, hi = dist_bounds(value)
    if low is not None and (lo < low or (lo == low and not allow_zero)):
        rng = f">= {low:g}" if allow_zero else f"> {low:g}"
        raise NiasaError(f"config key '{name}' must be {rng} for every trial, got values down to {lo:g}")
    return lo, hi


def _validate_structure(cfg: dict[str, Any], mass_lo: float) -> float:
    """The [structure] section (issue 23); returns the smallest mass the friction contact carries
    [kg] (what the substep check resolves the pre-rolling resonance on)."""
    st = cfg.get("structure")
    if st is None:
        return mass_lo
    for key in ("two_mass", "encoder_on_load", "friction_on_load"):
        if not isinstance(st[key], bool):
            raise NiasaError(f"config key 'structure.{key}' must be true or false, got {st[key]!r}")
    n = None
    for key in STRUCTURE_MODE_KEYS:
        v = st[key]
        if not isinstance(v, list):
            raise NiasaError(f"config key 'structure.{key}' must be a list (one entry per mode), got {v!r}")
        if n is None:
            n = len(v)
        elif len(v) != n:
            raise NiasaError(f"config key 'structure.{key}' must have one entry per mode: "
                             f"structure.mode_frequency_hz has {n}, got {len(v)}")
    modes = n or 0
    if modes and st["two_mass"]:
        raise NiasaError("config key 'structure.two_mass' = true cannot take modes (structure.mode_frequency_hz): "
                         "choose the motor/load pair or the rigid mass with modes")
    inv_eff = 1.0  # 1/m_eff of the friction contact, in units of 1/m (modal: 1 + sum phi_m^2)
    for i in range(modes):
        _structure_number(f"structure.mode_frequency_hz[{i}]", st["mode_frequency_hz"][i], 0.0)
        _structure_number(f"structure.mode_damping[{i}]", st["mode_damping"][i], 0.0, allow_zero=True)
        _structure_number(f"structure.mode_encoder_participation[{i}]", st["mode_encoder_participation"][i], None)
        p_lo, p_hi = _structure_number(f"structure.mode_motor_participation[{i}]", st["mode_motor_participation"][i], None)
        inv_eff += max(p_lo * p_lo, p_hi * p_hi)
    friction_mass = mass_lo / inv_eff
    if st["two_mass"]:
        l_lo, l_hi = _structure_number("structure.load_mass_kg", st["load_mass_kg"], 0.0)
        if l_hi >= mass_lo:
            raise NiasaError(f"config key 'structure.load_mass_kg' must stay below stage.mass_kg for every trial "
                             f"(the motor keeps m - m_L > 0), got values up to {l_hi:g} with stage.mass_kg down to {mass_lo:g}")
        _structure_number("structure.coupling_stiffness_N_per_m", st["coupling_stiffness_N_per_m"], 0.0)
        _structure_number("structure.coupling_damping_Ns_per_m", st["coupling_damping_Ns_per_m"], 0.0, allow_zero=True)
        # The motor's least mass: total low minus the load's high (the sums are drawn separately).
        friction_mass = l_lo if st["friction_on_load"] else mass_lo - l_hi
    order = st["current_loop_order"]
    if isinstance(order, bool) or order not in (0, 1, 2):
        raise NiasaError(f"config key 'structure.current_loop_order' must be 0 (none), 1 or 2, got {order!r}")
    _structure_number("structure.current_bandwidth_hz", st["current_bandwidth_hz"], 0.0)
    if _check_number("structure.current_damping", st["current_damping"]) <= 0:
        raise NiasaError(f"config key 'structure.current_damping' must be > 0, got {st['current_damping']!r}")
    return friction_mass


def _validate_truths_and_servo(cfg: dict[str, Any]) -> None:
    """The gms_*, position_* friction keys and the [servo] section (issue 12)."""
    fr, sv = cfg["friction"], cfg["servo"]
    if _check_number("friction.gms_stribeck_ratio", fr["gms_stribeck_ratio"]) < 1:
        raise NiasaError(f"config key 'friction.gms_stribeck_ratio' must be >= 1 (F_S >= F_C), got {fr['gms_stribeck_ratio']!r}")
    _positive(cfg, "friction", "gms_stribeck_velocity_m_s")
    _positive(cfg, "friction", "gms_attraction_N_per_s")
    for key in ("position_sigma_amplitude", "position_f_c_amplitude"):
        if not 0 <= _check_number(f"friction.{key}", fr[key]) < 1:
            raise NiasaError(f"config key 'friction.{key}' must be in [0, 1) (a relative amplitude), got {fr[key]!r}")
    lo, _ = _positive(cfg, "friction", "position_wavelength_min_m")
    if _check_number("friction.position_wavelength_max_m", fr["position_wavelength_max_m"]) < lo:
        raise NiasaError("config key 'friction.position_wavelength_max_m' must be >= friction.position_wavelength_min_m")
    n = fr["position_components"]
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise NiasaError(f"config key 'friction.position_components' must be an integer >= 1, got {n!r}")
    if not isinstance(sv["computational_delay"], bool):
        raise NiasaError(f"config key 'servo.computational_delay' must be true or false, got {sv['computational_delay']!r}")
    for key in ("force_lsb_N", "ripple_amplitude_N", "vibration_rms_N"):
        _positive(cfg, "servo", key, allow_zero=True)
    _positive(cfg, "servo", "ripple_period_m")
    band = sv["vibration_band_hz"]
    if (not isinstance(band, list) or len(band) != 2 or any(isinstance(b, bool) or not isinstance(b, (int, float)) for b in band)
            or not 0 < band[0] < band[1] < 0.5 * cfg["sim"]["servo_rate_hz"]):
        raise NiasaError(f"config key 'servo.vibration_band_hz' must be [low, high] with 0 < low < high < "
                         f"servo_rate_hz/2, got {band!r}")


MAX_OMEGA_H = 0.5


def max_friction_stiffness(model: str, sigma: float, shape: float, stribeck_ratio: float = 1.0,
                           sigma_amplitude: float = 0.0) -> float:
    """Largest tangent stiffness the friction model shows for this σ [N/m]."""
    if model == "none":
        return 0.0
    if model == "lugre":
        return sigma * (1.0 + stribeck_ratio)
    if model in ("maxwell_slip", "gms"):
        return sigma
    if model == "dahl_position":
        return 2.0 * sigma * (1.0 + sigma_amplitude)
    return sigma * 2.0 ** (shape if model == "dahl_shape" else 1.0)


def check_substeps(cfg: dict[str, Any], sigma_hi: float, shape_hi: float, mass_lo: float, rate_lo: float) -> None:
    """Refuse a plant substep that does not resolve the pre-rolling resonance sqrt(k_max/m)."""
    sim = cfg["sim"]
    fr = cfg["friction"]
    k_max = max_friction_stiffness(fr["model"], sigma_hi, shape_hi, fr["lugre_stribeck_ratio"], fr["position_sigma_amplitude"])
    omega = math.sqrt(k_max / mass_lo)
    h = 1.0 / (rate_lo * sim["substeps"])
    if omega * h > MAX_OMEGA_H:
        need = math.ceil(omega / (MAX_OMEGA_H * rate_lo))
        raise NiasaError(
            f"config key 'sim.substeps' = {sim['substeps']} is too coarse: the pre-rolling resonance "
            f"sqrt(k_max/m) = {omega:.0f} rad/s needs omega*h <= {MAX_OMEGA_H} (h = 1/(servo_rate_hz*substeps)); "
            f"use substeps >= {need}"
        )


def auto_ki(kp: float, kd: float, mass: float) -> float:
    """Factory-like PID integral gain: the integrator zero one decade below the PD loop's crossover.

    Crossover ω_c of L(s) = (k_P + k_D s)/(m s²) solves m ω² = |k_P + j k_D ω|; then k_I = k_P ω_c/10.
    For the paper's gains on 1.8 kg: ω_c ≈ 752 rad/s, k_I ≈ 6.0e7 N/(m·s) (integral time 13 ms).
    """
    # m² ω⁴ − k_D² ω² − k_P² = 0, a quadratic in ω².
    w2 = (kd**2 + math.sqrt(kd**4 + 4 * mass**2 * kp**2)) / (2 * mass**2)
    return kp * math.sqrt(w2) / 10.0


def nominal_value(value: Any) -> float:
    """A number, or the middle of its distribution spec: a normal's mean, a lognormal's median, the
    midpoint of a (log)uniform's range."""
    if isinstance(value, dict) and value["dist"] == "normal":
        return float(value["mean"])
    if isinstance(value, dict) and value["dist"] == "lognormal":
        return float(value["median"])
    lo, hi = dist_bounds(value)
    return 0.5 * (lo + hi)


def nominal_mass(cfg: dict[str, Any]) -> float:
    """The stage's nominal mass: the number, or the middle of its distribution."""
    return nominal_value(cfg["stage"]["mass_kg"])


def resolved_ki(cfg: dict[str, Any]) -> float:
    """The factory PID's integral gain [N/(m s)] (``auto`` resolved)."""
    ctl = cfg["controller"]
    if ctl["ki_N_per_m_s"] == "auto":
        return auto_ki(ctl["kp_N_per_m"], ctl["kd_Ns_per_m"], nominal_mass(cfg))
    return float(ctl["ki_N_per_m_s"])
