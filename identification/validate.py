r"""Validation by simulation: replay a stage log through an identified plant (``niasa validate``).

The system-identification field judges a model by simulating it on a record and comparing the
simulated signals with the measured ones (the EMPS benchmark compares the closed loop's simulated
and measured position and force).  :func:`replay` does that for one log and one plant
(:class:`niasa_jax.plant.Plant`):

* **closed loop** (default): the logged command (position reference) drives the log's controller
  (:class:`ControllerSpec`: PID, PID + NIASA, or the position/velocity loop of the EMPS drive), whose
  force, held over each servo period, drives the plant; the encoder quantises the simulated position
  on the log's grid.  Only the command is taken from the log.
* **open loop** (``open_loop=True``): the logged force drives the plant (held over the period for
  ``stage.force_timing = "zoh"``, linearly interpolated for ``"sampled"``).  A double integrator
  with friction drifts away in open loop: this checks the plant over short stretches, not a whole log.
  (Measured on the independent simulator, 3 moves, 1.4 s, true plant, exact start: a ZOH log stays
  within 1 count with 32 substeps; a ``"sampled"`` log behind a 50 µs current loop drifts to 0.45 µm
  RMS with the linear interpolation, 1.6 µm if its samples were held.)

Plant and friction are the simulator's own (:func:`niasa_jax.simulate.plant_substep`, velocity
Verlet with the friction model's exact update, any model of :mod:`niasa_jax.friction`); the whole
log is one ``lax.scan`` over servo samples, ``substeps`` plant steps each (by default enough for
$\omega_{max} h \le 0.1$, $\omega_{max} = \sqrt{k_{max}/m}$, at least 8).  The plant sees the drive
force minus the identified offset ($m\ddot x = u - u_0 - F_r - b\dot x$: a constant force such as
EMPS's gravity/cogging term; for a log whose offset is a force-sensor bias only, the identified
offset is ~0 anyway when the sensor bias is small).  The replay starts at rest at the first logged
position with friction force $F_0 = \mathrm{clip}(u_0^{log} - u_0, \pm F_C)$ (a stage at rest holds
its force in friction) and the PID integral at the first logged force.

Metrics (:func:`compare`): relative 2-norm errors $\lVert y_{sim} - y_{log}\rVert / \lVert y_{log} - y_{log,0}\rVert$
of the position (measured about the log's first position, so that an absolute encoder offset cannot
make the error look small), of the velocity (both by the same central difference of the encoder
positions) and of the force ($\lVert u_{sim} - u_{log}\rVert/\lVert u_{log}\rVert$; closed loop only: in open
loop the force is the input); the RMS position error in encoder counts; and, per move of the command,
the settling time to each tolerance, logged against simulated (:func:`settling_times`).

Units: SI (m, m/s, N, s); settling times in ms and tolerances in nm say so in their names.
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path
from typing import Any, Mapping, NamedTuple

import numpy as np

from niasa_jax.config.plant import Plant
from niasa_jax.config.study import Distribution, FrictionSection
from niasa_jax.errors import NiasaError

CONTROLLER_KINDS = {
    "pid": ("kp_N_per_m", "kd_Ns_per_m", "ki_N_per_m_s"),
    "niasa": ("kp_N_per_m", "kd_Ns_per_m", "tau_d_s", "sigma_hat_N_per_m", "f_c_hat_N"),
    "position_velocity": ("kp_N_per_m", "kv_Ns_per_m"),
}
OPTIONAL = {"force_limit_N": math.inf, "ff_mass_kg": 0.0, "play_half_width_m": None}
DEFAULT_TOLERANCES_NM = (10.0, 20.0, 50.0, 100.0)


# ----------------------------------------------------------------------------------------------
# the log's controller


@dataclasses.dataclass(frozen=True)
class ControllerSpec:
    r"""The controller that ran on the machine (SI units).

    ``kind``: ``pid`` ($u = k_P e + k_D (e_k - e_{k-1})/T + I$, $I_k = I_{k-1} + T k_I e_k$, the
    simulator's :class:`niasa_jax.control.PID`), ``niasa`` (PID + NIASA, :class:`niasa_jax.control.NIASA`)
    or ``position_velocity`` (a P position loop around a P velocity loop on the measured velocity:
    $u = k_P e_k - k_V (x_k - x_{k-2})/(2T)$, the EMPS drive: :class:`PositionVelocityLoop`).
    ``gains``: the keys of :data:`CONTROLLER_KINDS` [N/m, N s/m, N/(m s), s]; ``force_limit_N``:
    saturation; ``ff_mass_kg``: acceleration feedforward $\hat m\,\ddot r$ (the command's second
    difference).
    """

    kind: str
    gains: Mapping[str, float]
    force_limit_N: float = math.inf
    ff_mass_kg: float = 0.0
    play_half_width_m: float | None = None
    source: str = ""

    @staticmethod
    def from_mapping(data: Mapping[str, Any], where: str) -> "ControllerSpec":
        """From a ``[controller]`` table (one-line errors naming ``where`` and the key)."""
        kind = data.get("kind")
        if kind not in CONTROLLER_KINDS:
            raise NiasaError(f"{where}: key 'controller.kind' must be one of {', '.join(CONTROLLER_KINDS)}, got {kind!r}")
        need = CONTROLLER_KINDS[kind]
        for k in data:
            if k != "kind" and k not in need and k not in OPTIONAL:
                raise NiasaError(f"{where}: key 'controller.{k}' is not a setting of a {kind} controller; "
                                 f"expected {', '.join(need + tuple(OPTIONAL))}")
        gains = {}
        for k in need:
            if k not in data:
                raise NiasaError(f"{where}: key 'controller.{k}' is missing (a {kind} controller needs {', '.join(need)})")
            gains[k] = _nonneg(f"{where}: key 'controller.{k}'", data[k])
        opt = {k: (_nonneg(f"{where}: key 'controller.{k}'", data[k]) if k in data else v) for k, v in OPTIONAL.items()}
        spec = ControllerSpec(kind=kind, gains=gains, source=where, **opt)
        if not spec.force_limit_N > 0:
            raise NiasaError(f"{where}: key 'controller.force_limit_N' must be > 0, got {spec.force_limit_N!r}")
        for k in ("tau_d_s", "f_c_hat_N"):
            if k in gains and not gains[k] > 0:
                raise NiasaError(f"{where}: key 'controller.{k}' must be > 0, got {gains[k]!r}")
        return spec

    def to_dict(self) -> dict[str, Any]:
        """The controller as validate.json's ``controller`` block (the force limit only when finite)."""
        limit = {"force_limit_N": self.force_limit_N} if math.isfinite(self.force_limit_N) else {}
        return {"kind": self.kind, **self.gains, "ff_mass_kg": self.ff_mass_kg, "source": self.source, **limit}


def _nonneg(where: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
        raise NiasaError(f"{where} must be a finite number >= 0, got {v!r}")
    return float(v)


def read_controller(path: str | os.PathLike[str]) -> ControllerSpec:
    """A :class:`ControllerSpec` from a TOML file with a ``[controller]`` table (e.g. data/emps-controller.toml)."""
    from niasa_jax.config.schema import read_toml

    where = f"controller file '{path}'"
    data = read_toml(path, "controller file")
    if not isinstance(data.get("controller"), dict):
        raise NiasaError(f"{where} has no [controller] table (kind = \"pid\" | \"niasa\" | \"position_velocity\" and its gains)")
    return ControllerSpec.from_mapping(data["controller"], where)


def controller_from_log(metadata: Mapping[str, Mapping[str, str]], path: str) -> ControllerSpec:
    """The controller a log records in its ``controller`` metadata record (strings, the TOML keys)."""
    rec = metadata.get("controller")
    if not rec:
        raise NiasaError(f"{path}: the log records no controller (metadata 'controller'); give --controller CONFIG.toml "
                         "(see data/emps-controller.toml)")
    data: dict[str, Any] = {}
    for k, v in rec.items():
        try:
            data[k] = v if k in ("kind", "source") else float(v)
        except ValueError:
            raise NiasaError(f"{path}: metadata 'controller.{k}' must be a number, got {v!r}") from None
    data.pop("source", None)
    return ControllerSpec.from_mapping(data, f"{path} (metadata 'controller')")


# ----------------------------------------------------------------------------------------------
# the EMPS drive's loop, in the controllers' interface


class PVParams(NamedTuple):
    kp: Any  # position gain times velocity gain, in force units [N/m]
    kv: Any  # velocity gain [N s/m]


class PVState(NamedTuple):
    x1: Any  # x_{k-1} [m]
    x2: Any  # x_{k-2} [m]


@dataclasses.dataclass(frozen=True)
class PositionVelocityLoop:
    r"""$u_k = k_P (r_k - x_k) - k_V (x_k - x_{k-2})/(2T)$: a P position loop around a P velocity
    loop whose velocity is the two-tap averaged difference of the measured position (the EMPS drive,
    ../shared/data/emps: ν = kp·kv·(qg − qm) − kv·q̇, force = gtau·ν)."""

    name: str = "position_velocity"

    def init(self, params, error0, measurement0, integral0, model_force0, direction0) -> PVState:
        del params, error0, integral0, model_force0, direction0
        return PVState(measurement0, measurement0)

    def step(self, params: PVParams, state: PVState, reference, measurement, dt):
        v = (measurement - state.x2) * (0.5 / dt)
        return params.kp * (reference - measurement) - params.kv * v, PVState(measurement, state.x1)


# ----------------------------------------------------------------------------------------------
# the replay


class _Spec(NamedTuple):
    """Static structure of a replay (the jit cache key)."""

    friction: str
    controller: str  # a CONTROLLER_KINDS name, or "open_loop"
    substeps: int
    sampled: bool  # open loop: the logged force is an instantaneous sample (linear between samples)


def plant_friction(plant: Plant) -> FrictionSection:
    """The plant's friction as a typed ``[friction]`` section: the keys the plant gives, the study's
    defaults for the others, except σ and F_C, which are 0 where the plant gives none (model ``none``)."""
    return dataclasses.replace(FrictionSection(model=plant.model, sigma_N_per_m=0.0, f_c_N=0.0), **plant.friction)


def default_substeps(plant: Plant, sample_rate_hz: float) -> int:
    """Plant substeps per servo period for $\\omega_{max} h \\le 0.1$ (Verlet's phase error (ωh)²/24), 8 … 256.

    The resonance is LuGre's $\\sigma_0(1 + F_S/F_C)$ with $F_S/F_C = 1$ when the plant gives no ratio."""
    from niasa_jax.config.schema import max_friction_stiffness

    f = plant_friction(plant)
    ratio = f.lugre_stribeck_ratio if "lugre_stribeck_ratio" in plant.friction else 1.0  # (not the section's default 1.2)
    k = max_friction_stiffness(plant.model, _point(f.sigma_N_per_m), _point(f.shape), ratio)
    omega = math.sqrt(max(k, 0.0) / plant.mass_kg)
    return int(min(256, max(8, math.ceil(omega / (0.1 * sample_rate_hz)))))


def _point(v: Any) -> float:
    """A plant's value (a plant gives point values, never a distribution)."""
    if isinstance(v, Distribution):
        raise NiasaError(f"a plant's friction value must be a number, got the distribution {v.to_dict()!r}")
    return float(v)


def _friction_params(plant: Plant):
    from niasa_jax.models.friction import friction_params

    f = plant_friction(plant)
    return friction_params(plant.model, f.sigma_N_per_m, f.f_c_N, shape=f.shape, n_elements=int(f.elements),
                           lugre_sigma1=f.lugre_sigma1_Ns_per_m, lugre_stribeck_ratio=f.lugre_stribeck_ratio,
                           lugre_v_s=f.lugre_stribeck_velocity_m_s)


def _controller_params(spec: ControllerSpec, q: float):
    import jax.numpy as jnp

    from niasa_jax.models.control import NIASAParams, PIDParams
    from niasa_jax.models.control.play import MIN_STEP_COUNTS

    g = [jnp.asarray(spec.gains[k]) for k in CONTROLLER_KINDS[spec.kind]]  # in the order CONTROLLER_KINDS names them
    if spec.kind == "pid":
        kp, kd, ki = g
        return PIDParams(kp, ki, kd)
    if spec.kind == "niasa":  # play half-width: 2 encoder counts unless given (the simulator's default)
        kp, kd, tau_d, sigma_hat, f_c_hat = g
        w = 2.0 * q if spec.play_half_width_m is None else spec.play_half_width_m
        return NIASAParams(kp, kd, tau_d, sigma_hat, f_c_hat, jnp.asarray(w), jnp.asarray(MIN_STEP_COUNTS * q))
    kp, kv = g
    return PVParams(kp, kv)


def _run(spec: _Spec, fparams, stage, cparams, ctrl0, plant0, ref, acc, force, offset, ff_mass, dt):
    """One lax.scan over the log: per sample (measurement, velocity, force) of the simulated loop."""
    import jax
    import jax.numpy as jnp

    from niasa_jax.models.friction import MODELS
    from niasa_jax.engine.simulate import measure, plant_substep

    model = MODELS[spec.friction]
    h = dt / spec.substeps
    controller = None if spec.controller == "open_loop" else _controller_object(spec.controller)
    force_next = jnp.concatenate([force[1:], force[-1:]])

    def body(carry, k):
        plant, ctrl = carry
        meas = measure(plant.position, stage)
        if controller is None:
            u, u_next = force[k], force_next[k]
        else:
            u_fb, ctrl = controller.step(cparams, ctrl, ref[k], meas, dt)
            u = jnp.clip(u_fb + ff_mass * acc[k], -stage.force_limit, stage.force_limit)
            u_next = u
        for i in range(spec.substeps):
            ui = u + ((i + 0.5) / spec.substeps) * (u_next - u) if spec.sampled else u
            plant = plant_substep(model, fparams, stage, plant, ui - offset, h)
        return (plant, ctrl), (meas, carry[0].velocity, u)

    _, out = jax.lax.scan(body, (plant0, ctrl0), jnp.arange(ref.shape[0]))
    return out


def _controller_object(kind: str):
    from niasa_jax.models.control import NIASA, PID

    return {"pid": PID(), "niasa": NIASA(), "position_velocity": PositionVelocityLoop()}[kind]


_COMPILED: dict[_Spec, Any] = {}


class Start(NamedTuple):
    """The replay's initial state where it is known (default: at rest on the first reading, see the module docstring)."""

    offset_m: float = 0.0  # true position minus the first reading [m]
    friction_N: float | None = None  # friction force (default: the first logged force minus the offset, clipped to F_C)
    integral_N: float | None = None  # controller integral (default: the first logged force)
    model_force_N: float | None = None  # NIASA's nominal-model force (default: the friction force)
    direction: float = 1.0  # NIASA's initial branch direction


@dataclasses.dataclass(frozen=True)
class Replay:
    """A simulated log (arrays of the log's length, absolute coordinates like the log) [m, m/s, N]."""

    mode: str  # "closed_loop" | "open_loop"
    plant: Plant
    position: np.ndarray  # simulated encoder reading [m]
    velocity: np.ndarray  # simulated true velocity [m/s]
    force: np.ndarray  # drive force (closed loop: the controller's; open loop: the logged) [N]
    substeps: int


def replay(log: Any, plant: Plant, controller: ControllerSpec | None = None, *, open_loop: bool = False,
           substeps: int | None = None, force_timing: str | None = None, start: "Start | None" = None) -> Replay:
    """Simulate ``log`` (an :class:`identification.StageLog`) through ``plant``.

    Closed loop (``controller`` required) or ``open_loop`` (the logged force drives the plant); see the
    module docstring for the initial state, the offset and the substeps; ``start`` overrides the
    initial state where it is known (a simulated log).  Runs in float64.
    """
    import jax
    import jax.numpy as jnp

    from niasa_jax.models.friction import MODELS
    from niasa_jax.engine.simulate import PlantState, StageParams

    from .mcap import encoder_quantum, force_timing_of

    if not open_loop and controller is None:
        raise NiasaError("closed-loop replay needs the log's controller (--controller CONFIG.toml), or use --open-loop")
    if not open_loop and log.command is None:
        raise NiasaError(f"{log.path}: the log has no command (position reference): closed-loop replay needs it; use --open-loop")
    n_sub = int(substeps) if substeps is not None else default_substeps(plant, log.sample_rate_hz)
    if n_sub < 1:
        raise NiasaError(f"--substeps must be >= 1, got {n_sub}")
    timing = force_timing_of(log.metadata, force_timing)
    q = float(encoder_quantum(log.position, log.metadata))
    x_first = float(log.position[0])
    dt = 1.0 / log.sample_rate_hz
    ref = np.asarray(log.command if log.command is not None else log.position, dtype=np.float64)
    acc = np.zeros_like(ref)
    acc[1:-1] = (ref[2:] - 2 * ref[1:-1] + ref[:-2]) / dt**2
    st = start or Start()
    f_c = _point(plant_friction(plant).f_c_N)
    f0 = float(np.clip(log.force[0] - plant.offset_N if st.friction_N is None else st.friction_N, -f_c, f_c))
    ctrl_spec = controller or ControllerSpec("pid", {"kp_N_per_m": 0.0, "kd_Ns_per_m": 0.0, "ki_N_per_m_s": 0.0})
    spec = _Spec(plant.model, "open_loop" if open_loop else ctrl_spec.kind, n_sub, open_loop and timing == "sampled")
    with jax.enable_x64(True):
        fparams = _friction_params(plant)
        # in the log's coordinates (float64: 1e-7 counts at 0.1 m for 61 pm), on the grid q(n - phase)
        # through the first reading
        phase = (-x_first / q) % 1.0 if q > 0 else 0.0
        stage = StageParams(jnp.asarray(plant.mass_kg), jnp.asarray(plant.viscous_Ns_per_m),
                            jnp.asarray(ctrl_spec.force_limit_N), jnp.asarray(q), jnp.asarray(phase), jnp.asarray(0.0))
        x0 = jnp.asarray(x_first + float(st.offset_m))
        plant0 = PlantState(x0, jnp.asarray(0.0), MODELS[plant.model].init(fparams, jnp.asarray(f0)))
        obj, cparams = _controller_object(ctrl_spec.kind), _controller_params(ctrl_spec, q)
        integral0 = float(log.force[0] if st.integral_N is None else st.integral_N)
        model0 = f0 if st.model_force_N is None else st.model_force_N  # NIASA clips it to its F_C_hat
        ctrl0 = obj.init(cparams, jnp.asarray(ref[0] - x_first), jnp.asarray(x_first), jnp.asarray(integral0),
                         jnp.asarray(model0), jnp.asarray(float(st.direction)))
        fn = _COMPILED.get(spec)
        if fn is None:
            fn = _COMPILED[spec] = jax.jit(lambda *a: _run(spec, *a))
        meas, vel, force = fn(fparams, stage, cparams, ctrl0, plant0, jnp.asarray(ref), jnp.asarray(acc),
                              jnp.asarray(log.force, dtype=jnp.float64), jnp.asarray(plant.offset_N),
                              jnp.asarray(ctrl_spec.ff_mass_kg), jnp.asarray(dt))
        meas, vel, force = (np.asarray(a, dtype=np.float64) for a in (meas, vel, force))
    return Replay(mode="open_loop" if open_loop else "closed_loop", plant=plant, position=meas, velocity=vel,
                  force=force, substeps=n_sub)


# ----------------------------------------------------------------------------------------------
# metrics


def central_velocity(position: np.ndarray, dt: float) -> np.ndarray:
    """Central difference of a position record [m/s] (one-sided at the ends)."""
    return np.gradient(position, dt)


def moves(command: np.ndarray) -> list[tuple[int, int, int]]:
    """The command's moves: ``(start, end, next_start)`` sample indices.

    A move is a maximal run of samples where the command changes; ``end`` is the first sample at
    the move's final value (where settling is measured from) and ``next_start`` the next move's
    start (or the log's length): the settling window is ``[end, next_start)``.
    """
    changes = np.flatnonzero(np.diff(command) != 0)  # command[i + 1] != command[i]
    if changes.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(changes) > 1)
    starts = np.concatenate([changes[:1], changes[breaks + 1]])
    ends = np.concatenate([changes[breaks], changes[-1:]]) + 1
    nxt = np.concatenate([starts[1:], [command.size]])
    return [(int(s), int(e), int(n)) for s, e, n in zip(starts, ends, nxt)]


def settle_index(error: np.ndarray, tol: float) -> int | None:
    """First index from which |error| <= tol to the end of ``error``; None if the last sample is outside."""
    out = np.flatnonzero(np.abs(error) > tol)
    if out.size == 0:
        return 0
    if out[-1] == error.size - 1:
        return None
    return int(out[-1] + 1)


def settling_times(command: np.ndarray, logged: np.ndarray, simulated: np.ndarray, dt: float,
                   tolerances_nm=DEFAULT_TOLERANCES_NM, min_dwell_samples: int = 10) -> dict[str, Any]:
    """Per move (with a dwell of at least ``min_dwell_samples``) and tolerance: the settling time of
    the logged and of the simulated measured position [ms] after the command's end (None: not settled
    within the dwell), and per tolerance the means over the moves settled in both and their relative
    difference."""
    per_move, per_tol = [], {}
    mv = [m for m in moves(command) if m[2] - m[1] >= min_dwell_samples]
    for s, e, n in mv:
        row: dict[str, Any] = {"start_s": s * dt, "end_s": e * dt, "dwell_s": (n - e) * dt,
                               "distance_m": float(command[e] - command[s])}
        for tol in tolerances_nm:
            key = f"{tol:g}"
            a = settle_index(command[e:n] - logged[e:n], tol * 1e-9)
            b = settle_index(command[e:n] - simulated[e:n], tol * 1e-9)
            row[key] = {"logged_ms": None if a is None else a * dt * 1e3, "simulated_ms": None if b is None else b * dt * 1e3}
        per_move.append(row)
    for tol in tolerances_nm:
        key = f"{tol:g}"
        pairs = [(r[key]["logged_ms"], r[key]["simulated_ms"]) for r in per_move]
        both = [(a, b) for a, b in pairs if a is not None and b is not None]
        ml = float(np.mean([a for a, _ in both])) if both else None
        ms = float(np.mean([b for _, b in both])) if both else None
        per_tol[key] = {"moves": len(pairs), "settled_both": len(both),
                        "settled_logged": sum(a is not None for a, _ in pairs),
                        "settled_simulated": sum(b is not None for _, b in pairs),
                        "mean_logged_ms": ml, "mean_simulated_ms": ms,
                        "mean_rel_diff": (ms / ml - 1.0) if ml else (0.0 if ml == ms == 0.0 else None)}
    return {"tolerances_nm": [float(t) for t in tolerances_nm], "summary": per_tol, "moves": per_move,
            "min_dwell_samples": min_dwell_samples}


def _rel(a: np.ndarray, b: np.ndarray, ref: np.ndarray) -> float | None:
    den = float(np.linalg.norm(ref))
    return float(np.linalg.norm(a - b)) / den if den > 0 else None


def errors(log: Any, rep: Replay) -> dict[str, float | None]:
    """Relative 2-norm errors (fractions) and the RMS position error in encoder counts (module docstring)."""
    from .mcap import encoder_quantum

    dt = 1.0 / log.sample_rate_hz
    q = float(encoder_quantum(log.position, log.metadata))
    v_log, v_sim = central_velocity(log.position, dt), central_velocity(rep.position, dt)
    d = rep.position - log.position
    return {
        "position_rel": _rel(rep.position, log.position, log.position - log.position[0]),
        "velocity_rel": _rel(v_sim, v_log, v_log),
        "force_rel": _rel(rep.force, log.force, log.force) if rep.mode == "closed_loop" else None,
        "position_rms_counts": float(np.sqrt(np.mean(d * d)) / q) if q > 0 else None,
        "position_rms_m": float(np.sqrt(np.mean(d * d))),
        "position_max_abs_m": float(np.max(np.abs(d))),
    }


def published_plant(metadata: Mapping[str, Mapping[str, str]], path: str, quantum_m: float) -> Plant:
    """The published least-squares parameters of a log's ``stage`` metadata (``published_M_kg``,
    ``published_Fv_Ns_per_m``, ``published_Fc_N``, ``published_offset_N``, as data/emps.mcap carries).

    Their friction is Coulomb, $F_C\\,\\mathrm{sgn}\\,\\dot x$; it is simulated as its σ → ∞ limit, a Dahl
    model whose pre-rolling length $F_C/\\sigma$ is one encoder count (``sigma = F_C / q``).
    """
    st = metadata.get("stage", {})
    vals = []
    for k in ("published_M_kg", "published_Fv_Ns_per_m", "published_Fc_N", "published_offset_N"):
        if k not in st:
            raise NiasaError(f"{path}: --compare published needs the metadata key 'stage.{k}' (the log has "
                             f"{', '.join(sorted(x for x in st if x.startswith('published_'))) or 'no published_* keys'})")
        try:
            vals.append(float(st[k]))
        except ValueError:
            raise NiasaError(f"{path}: metadata 'stage.{k}' must be a number, got {st[k]!r}") from None
    mass, viscous, f_c, offset = vals
    if not quantum_m > 0:
        raise NiasaError(f"{path}: --compare published needs the encoder resolution (metadata stage.encoder_resolution_m)")
    return Plant(source=f"{path} (published least squares)", model="dahl", friction={"sigma_N_per_m": f_c / quantum_m, "f_c_N": f_c},
                 mass_kg=mass, viscous_Ns_per_m=viscous, offset_N=offset,
                 reason="Coulomb friction as Dahl with sigma = F_C / encoder count")


def validate(log: Any, plant: Plant, controller: ControllerSpec | None = None, *, open_loop: bool = False,
             compare: Plant | None = None, tolerances_nm=DEFAULT_TOLERANCES_NM, substeps: int | None = None,
             force_timing: str | None = None) -> tuple[dict[str, Any], list[Replay]]:
    """Replay ``log`` through ``plant`` (and ``compare``) and score it: ``(validate.json document, replays)``."""
    reps = [replay(log, plant, controller, open_loop=open_loop, substeps=substeps, force_timing=force_timing)]
    dt = 1.0 / log.sample_rate_hz
    doc: dict[str, Any] = {
        "log": log.path, "mode": reps[0].mode, "samples": int(log.t.size), "sample_rate_hz": log.sample_rate_hz,
        "plant": plant.to_dict(), "substeps": reps[0].substeps,
        "controller": None if open_loop else controller.to_dict(), "errors": errors(log, reps[0]),
        "definitions": {"position_rel": "||x_sim - x_log|| / ||x_log - x_log[0]|| (encoder positions)",
                        "velocity_rel": "||v_sim - v_log|| / ||v_log||, both central differences of encoder positions",
                        "force_rel": "||u_sim - u_log|| / ||u_log|| (closed loop; None in open loop: the force is the input)",
                        "position_rms_counts": "RMS of x_sim - x_log in encoder counts"},
    }
    if log.command is not None:
        doc["settling"] = settling_times(log.command, log.position, reps[0].position, dt, tolerances_nm)
    if compare is not None:
        reps.append(replay(log, compare, controller, open_loop=open_loop, substeps=substeps, force_timing=force_timing))
        doc["compare"] = {"plant": compare.to_dict(), "substeps": reps[1].substeps, "errors": errors(log, reps[1])}
        if log.command is not None:
            doc["compare"]["settling"] = settling_times(log.command, log.position, reps[1].position, dt, tolerances_nm)
    return doc, reps


# ----------------------------------------------------------------------------------------------
# figure


def plot(path: str | os.PathLike[str], log: Any, reps: list[Replay], labels: list[str]) -> None:
    """Simulated against logged position, velocity and force, a zoom of the force where the first
    parameter set misses it most, and the position error; one colour per parameter set."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from niasa_jax.io_utils import savefig_atomic

    dt = 1.0 / log.sample_rate_hz
    t, n = log.t, log.t.size
    fig, axes = plt.subplots(5, 1, figsize=(9, 9.5))
    v_log = central_velocity(log.position, dt)
    for ax, y in zip(axes[:4], (log.position * 1e3, v_log * 1e3, log.force, log.force)):
        ax.plot(t, y, color="k", lw=1.4, label="logged")
    # zoom: a tenth of the log (at least 200 samples) where the two parameter sets' forces differ most
    # (one set: where it misses the logged force most), the start transient excluded
    w = int(min(n, max(200, n // 10)))
    other = reps[1].force if len(reps) > 1 else log.force
    miss = np.convolve(np.abs(reps[0].force - other), np.ones(max(1, w // 10)) / max(1, w // 10), mode="same")
    miss[: n // 20] = 0.0
    c = int(np.argmax(miss)) if reps[0].mode == "closed_loop" else n // 2
    a, b = max(0, min(c - w // 2, n - w)), max(0, min(c - w // 2, n - w)) + w
    colors = ["tab:red", "tab:blue", "tab:green"]
    for rep, label, col in zip(reps, labels, colors):
        e = errors(log, rep)
        lab = (f"{label}: position {100 * e['position_rel']:.3g} %, RMS {e['position_rms_counts']:.3g} counts"
               + ("" if e["force_rel"] is None else f", force {100 * e['force_rel']:.3g} %"))
        axes[0].plot(t, rep.position * 1e3, color=col, lw=0.8, ls="--", label=lab)
        axes[1].plot(t, central_velocity(rep.position, dt) * 1e3, color=col, lw=0.8, ls="--")
        if rep.mode == "closed_loop":
            axes[2].plot(t, rep.force, color=col, lw=0.6, ls="--")
            axes[3].plot(t[a:b], rep.force[a:b], color=col, lw=0.9)
        axes[4].plot(t, (rep.position - log.position) * 1e6, color=col, lw=0.6)
    axes[3].set_xlim(t[a], t[b - 1])
    lo, hi = np.min(log.force[a:b]), np.max(log.force[a:b])
    axes[3].set_ylim(lo - 0.1 * (hi - lo), hi + 0.1 * (hi - lo))
    for ax, lab in zip(axes, ("position [mm]", "velocity [mm/s]", "force [N]", "force, zoom [N]", "sim - logged [µm]")):
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
    axes[4].set_xlabel("time [s]")
    axes[0].legend(fontsize=7, loc="best")
    axes[0].set_title(f"{os.path.basename(str(log.path))}: {reps[0].mode.replace('_', ' ')} replay")
    fig.tight_layout()
    savefig_atomic(fig, str(path), dpi=72)
    plt.close(fig)
