r"""The controller settings that minimise the fleet's mean settling time, by gradient (``niasa tune``).

**Objective.**  The mean settling time to one tolerance ε over the fleet distribution, estimated on
a fixed training sample of trials (seed ``seed``, indices ``0 … N−1``; the same sample at every
iteration).  The exact settling time is the last exit from the band, a step function of the
parameters (zero gradient almost everywhere), so the optimiser descends a smooth surrogate:

**Surrogate: the soft last-exit time.**  With the soft "outside" indicator
$o_k = S\big((|e_k| - (1 - w)\epsilon)/(w\epsilon)\big)$, $S$ the C² smootherstep clipped to [0, 1]
(exactly 0 inside $(1 - w)\epsilon$, 1 outside ε), for every servo sample $k \ge k_{end}$ after the
profile,

$$\tilde t_s = T_s \sum_{k \ge k_{end}} \Big(1 - \prod_{j \ge k} (1 - o_j)\Big),$$

the expected time before the last exit if sample $j$ were outside with probability $o_j$.  Without
samples in the shoulder it *is* the exact settling time (minus the sub-sample lead of the profile
end); it is piecewise smooth in the trajectory.  A logistic indicator, whose tails never vanish,
fails here: the product over the thousands of samples *inside* the band after settling collapses
and the surrogate reads the whole record.  The shoulder ``w`` = ``width`` (default 0.25) and the
rejected time-weighted error (ITAE) were measured against the exact mean on a τ_d sweep
(``benchmarks/tune_vs_blackbox.py --surrogate``; docs/tune.md).

**What the gradient path sees.**  The encoder quantiser has derivative 0 almost everywhere (a true
gradient would say the controller does not react to the stage at all), and the play operator that
detects reversals is piecewise linear and sets a discrete branch direction.  The surrogate's
simulation reads the stage with an ideal encoder (q = 0; the play operator keeps its half-width):
every operation is then differentiable almost everywhere, ``jax`` gives the exact derivative of
the surrogate (checked against central differences to 1e-4 relative in float64,
tests/test_tune.py), and the tangents stay bounded.  The alternative, the quantised loop with the
quantiser differentiated as the identity (``encoder="straight_through"``), was measured and
rejected: after settling the stage sits on one count where the linearised loop is unstable, and
the tangents blow up (1e20 … 1e41 m per unit log τ_d by the end of the record).  The ideal encoder
changes the exact mean by at most 4.3 % over the τ_d sweep, with the same ranking; every decision
(ring check, choice of iterate, hold-out) uses the exact metric on the real quantised loop.

**Constraint.**  A setting that rings or goes unstable on any training stage is refused, checked
with the exact, non-smooth metric on the real (quantised) loop: every trial must settle to the
tolerance within the record and reverse at most ``max_reversals`` times after the profile (30;
the paper's settings reverse at most 9 times on 4096 stages — more is a sustained oscillation, often a
quantisation limit cycle inside the band).  The optimiser stays feasible: each step's candidate
is checked, halved up to three times if it fails, and if no halving passes the iterate stays, the
momentum is reset and the step size halves (stopping below 1/64 of the first).  The result is
the checked iterate with the lowest exact training mean; a start that fails the check is refused
with an error.

**Parameters** are optimised in log space (positive, scale free) with Adam (``optax.scale_by_adam``
times the step size above).  τ_d, σ̂, F̂_C always; with ``gains`` also NIASA's k_P and k_D (and with
``shaping`` the ``[shaping]`` numbers of those parts, :data:`SHAPING_PARTS`; velocity and jerk
feedforward as value / :data:`LINEAR_SCALE`, they may be 0 or negative), and then, in a second
stage with those gains, the baseline PID's k_I on the PID's own settling time (so that the
comparison stays fair).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from ..config.study import Study, as_study
from ..engine.remat import segment_length
from ..models.control import NIASAParams, PIDParams
from ..errors import NiasaError

# parameter name -> config key
CONFIG_KEYS = {"tau_d": "tau_d_s", "sigma_hat": "sigma_hat_N_per_m", "f_c_hat": "f_c_hat_N", "kp": "kp_N_per_m",
               "kd": "kd_Ns_per_m", "ki": "ki_N_per_m_s"}
NIASA_PARAMS = ("tau_d", "sigma_hat", "f_c_hat")
GAIN_PARAMS = ("kp", "kd")
# loop shaping and feedforward ([shaping], niasa_jax.models.shaping): parameter name -> config key
SHAPING_KEYS = {"lp_hz": "output_lowpass_hz", "notch_hz": "output_notch_hz", "notch_zeta_zero": "output_notch_zeta_zero",
                "notch_zeta_pole": "output_notch_zeta_pole", "ff_mass_scale": "feedforward_mass_scale",
                "ff_velocity": "feedforward_velocity_Ns_per_m", "ff_jerk": "feedforward_jerk_kg_s"}
SHAPING_PARTS = {"lowpass": ("lp_hz",), "notch": ("notch_hz", "notch_zeta_zero", "notch_zeta_pole"),
                 "feedforward": ("ff_mass_scale", "ff_velocity", "ff_jerk")}
# parameters that may be 0 or negative are optimised as value / scale, the others in log space
LINEAR_SCALE = {"ff_velocity": 10.0, "ff_jerk": 1e-4}
UNITS = {"tau_d": "s", "sigma_hat": "N/m", "f_c_hat": "N", "kp": "N/m", "kd": "N s/m", "ki": "N/(m s)", "lp_hz": "Hz",
         "notch_hz": "Hz", "notch_zeta_zero": "1", "notch_zeta_pole": "1", "ff_mass_scale": "1", "ff_velocity": "N s/m",
         "ff_jerk": "N s^3/m"}
DEFAULT_WIDTH = 0.25
DEFAULT_MAX_REVERSALS = 30


def soft_outside(error: jax.Array, tol: jax.Array, width: jax.Array) -> jax.Array:
    """o(|e|): 0 inside (1 − width)·tol, 1 outside tol, the C² smootherstep 6u⁵ − 15u⁴ + 10u³ between."""
    u = jnp.clip((jnp.abs(error) - (1.0 - width) * tol) / (width * tol), 0.0, 1.0)
    return u * u * u * (10.0 + u * (-15.0 + 6.0 * u))


def soft_settle_time(error: jax.Array, k_end: jax.Array, tol: jax.Array, width: jax.Array, dt: jax.Array) -> jax.Array:
    """The soft last-exit time [s] of one trial's error trace ``error`` [n_steps] (module docstring)."""
    after = jnp.arange(error.shape[0]) >= k_end
    inside = jnp.where(after, 1.0 - soft_outside(error, tol, width), 1.0)
    tail = jnp.cumprod(inside[::-1])[::-1]  # Π_{j ≥ k} (1 − o_j)
    return dt * jnp.sum(jnp.where(after, 1.0 - tail, 0.0))


def controller_values(study: Study | Mapping[str, Any]) -> dict[str, float]:
    """The study's controller numbers by parameter name (k_I resolved), and its ``[shaping]`` numbers."""
    study = as_study(study)
    out = {k: float(getattr(study.controller, v)) for k, v in CONFIG_KEYS.items() if k != "ki"}
    out["ki"] = study.resolved_ki_N_per_m_s
    out.update({k: float(getattr(study.shaping, v)) for k, v in SHAPING_KEYS.items()})
    return out


def with_controller(study: Study | Mapping[str, Any], values: dict[str, float]) -> Study:
    """A copy of the study with these controller (and ``[shaping]``) numbers (validated)."""
    study = as_study(study)
    ctl = {CONFIG_KEYS[k]: float(v) for k, v in values.items() if k in CONFIG_KEYS}
    sh = {SHAPING_KEYS[k]: float(v) for k, v in values.items() if k in SHAPING_KEYS}
    return study.replace(controller=ctl, **({"shaping": sh} if sh else {}))


def to_theta(names: tuple[str, ...], values: Mapping[str, float]) -> jax.Array:
    """The optimiser's coordinates of these values (float64): log, or value / scale for :data:`LINEAR_SCALE`'s."""
    theta = jnp.log(jnp.asarray([1.0 if n in LINEAR_SCALE else values[n] for n in names], dtype=jnp.float64))
    for j, n in enumerate(names):
        if n in LINEAR_SCALE:
            theta = theta.at[j].set(values[n] / LINEAR_SCALE[n])
    return theta


def from_theta(names: tuple[str, ...], theta: Any) -> list[Any]:
    """The values at the optimiser's coordinates ``theta`` (traced: JAX numbers)."""
    return [theta[j] * LINEAR_SCALE[n] if n in LINEAR_SCALE else jnp.exp(theta[j]) for j, n in enumerate(names)]


def host_values(names: tuple[str, ...], theta: Any) -> dict[str, float]:
    """:func:`from_theta` on the host: parameter name -> float."""
    th = np.asarray(theta)
    e = np.exp(th).tolist()
    return {n: float(th[j]) * LINEAR_SCALE[n] if n in LINEAR_SCALE else e[j] for j, n in enumerate(names)}


def shaping_transfer(study: Study | Mapping[str, Any], values: Mapping[str, float]) -> Any:
    """The study's output filters with these values as (b, a) in z⁻¹ (:func:`niasa_jax.models.shaping.transfer`), or None."""
    from ..engine.batch import shaping_of
    from ..models import shaping as SH

    study = with_controller(study, {k: v for k, v in values.items() if k in SHAPING_KEYS})
    sh = study.shaping
    return SH.transfer(shaping_of(sh)[0], servo_period=1.0 / float(study.sim.servo_rate_hz), lowpass_hz=sh.output_lowpass_hz,
                       notch_hz=sh.output_notch_hz, notch_zeta_zero=sh.output_notch_zeta_zero,
                       notch_zeta_pole=sh.output_notch_zeta_pole)


def _set_controller(study: Any, p: Any, values: dict[str, jax.Array], dyn: Any = None) -> Any:
    c = p.controller
    ctrl: NIASAParams | PIDParams
    if study.controller == "niasa":
        ctrl = NIASAParams(values.get("kp", c.kp), values.get("kd", c.kd), values.get("tau_d", c.tau_d),
                           values.get("sigma_hat", c.sigma_hat), values.get("f_c_hat", c.f_c_hat), c.play_half_width,
                           c.play_min_step)
        # The model starts at the same fraction of its own F̂_C as before (make_trial: f0_frac · F̂_C).
        p = p._replace(model_force0=p.model_force0 * (ctrl.f_c_hat / c.f_c_hat))
    else:
        ctrl = PIDParams(values.get("kp", c.kp), values.get("ki", c.ki), values.get("kd", c.kd))
    p = p._replace(controller=ctrl)
    if any(k in SHAPING_KEYS for k in values):  # the [shaping] numbers, the tuned ones replaced
        from ..models.shaping import shaping_params

        d = dyn.shaping
        get = lambda k, f: values[k] if k in values else getattr(d, f)  # noqa: E731
        scale = get("ff_mass_scale", "mass_scale")
        sh = shaping_params(p.servo_period, lowpass_hz=get("lp_hz", "lowpass_hz"), notch_hz=get("notch_hz", "notch_hz"),
                            notch_zeta_zero=get("notch_zeta_zero", "notch_zeta_zero"),
                            notch_zeta_pole=get("notch_zeta_pole", "notch_zeta_pole"), mass_scale=scale,
                            velocity_gain=get("ff_velocity", "velocity"), jerk_gain=get("ff_jerk", "jerk"))
        dt = p.ff_mass.dtype
        p = p._replace(ff_mass=p.ff_mass * (scale / d.mass_scale).astype(dt), shaping=jax.tree.map(lambda v: v.astype(dt), sh))
    return p


@dataclass(frozen=True)
class Objective:
    """The surrogate objective and the exact check on one training sample (static structure).

    ``encoder``: what the surrogate's simulation reads the stage with — ``"ideal"`` (q = 0, the
    default: the surrogate is then a piecewise-smooth function of the parameters and ``jax``
    differentiates it exactly) or ``"straight_through"`` (the quantised loop, its quantiser
    differentiated as the identity; measured to blow up, see the module docstring)."""

    study: Any  # montecarlo.StaticStudy
    names: tuple[str, ...]  # tuned parameters
    mode: str = "forward"  # forward (jax.jacfwd) or reverse (jax.grad through √N-step checkpointed segments)
    encoder: str = "ideal"

    def per_trial(self, theta: jax.Array, i: jax.Array, seed: jax.Array, dyn: Any, tol: jax.Array,
                  width: jax.Array):
        from ..engine.batch import make_trial
        from ..engine.simulate import simulate

        config = self.study.sim_config()
        # reverse mode: segment checkpointing of the scan (niasa_jax.engine.remat), √N steps a segment
        config = replace(config, straight_through=self.encoder == "straight_through",
                         remat=segment_length(config.n_steps) if self.mode == "reverse" else 0)
        p, _ = make_trial(self.study, seed, i, dyn)
        values = {n: v.astype(self.study.dtype) for n, v in zip(self.names, from_theta(self.names, theta))}
        p = _set_controller(self.study, p, values, dyn)
        if self.encoder == "ideal":
            p = _ideal_encoder(p)
        res, tr = simulate(config, p, jnp.reshape(tol, (1,)).astype(self.study.dtype), trace=True)
        k_end = jnp.ceil(p.duration / p.servo_period - 1e-9).astype(jnp.int32)
        soft = soft_settle_time(tr.reference - tr.measurement, k_end, tol, width, p.servo_period)
        return soft, (res.settle_time[0], res.reversals)

    def batch(self, theta, idx, seed, dyn, tol, width):
        """(mean soft time over ``idx``, (per-trial exact settle times, reversals))."""
        soft, aux = jax.vmap(lambda i: self.per_trial(theta, i, seed, dyn, tol, width))(idx)
        return jnp.mean(soft), aux


def _ideal_encoder(p: Any) -> Any:
    stage = p.stage._replace(encoder_resolution=jnp.zeros_like(p.stage.encoder_resolution),
                             encoder_phase=jnp.zeros_like(p.stage.encoder_phase))
    c = p.controller
    if isinstance(c, NIASAParams):
        c = c._replace(play_min_step=jnp.zeros_like(c.play_min_step))
    return p._replace(stage=stage, controller=c)


def value_and_grad_fn(obj: Objective, mesh: jax.sharding.Mesh) -> Callable[..., Any]:
    """jit(θ, idx, seed, dyn, tol, width) -> (loss, dloss/dθ, (settle_time, reversals)), the trial
    axis ``idx`` sharded over ``mesh``; AD is applied to the sharded loss, so the reduction over
    devices is differentiated like any other sum."""
    P = jax.sharding.PartitionSpec
    n_dev = mesh.devices.size

    def local(theta, idx, seed, dyn, tol, width):
        loss, aux = obj.batch(theta, idx, seed, dyn, tol, width)
        return jax.lax.psum(loss, "trials") / n_dev, aux

    sharded = jax.shard_map(local, mesh=mesh, in_specs=(P(), P("trials"), P(), P(), P(), P()),
                            out_specs=(P(), P("trials")))

    def f(theta, *args):
        loss, aux = sharded(theta, *args)
        return loss, (loss, aux)

    # forward mode: the primal once plus one tangent per parameter, nothing stored per step;
    # reverse mode: one backward sweep, each √N-step segment rerun once (SimConfig.remat).
    diff = jax.grad(f, has_aux=True) if obj.mode == "reverse" else jax.jacfwd(f, has_aux=True)

    def fn(theta, *args):
        g, (loss, aux) = diff(theta, *args)
        return loss, g, aux

    return jax.jit(fn)


# ----------------------------------------------------------------------------------------------
# The tuning loop (host side)


def _grid_point(values: dict[str, float]) -> dict[str, float]:
    """A fixed (deployed) controller setting as a niasa_jax.engine.grid point."""
    out = {k: v for k, v in values.items() if k in ("kp", "kd", "ki", "tau_d")}
    if "sigma_hat" in values:
        out.update(sigma_scale=0.0, sigma_offset=values["sigma_hat"])
    if "f_c_hat" in values:
        out.update(f_c_scale=0.0, f_c_offset=values["f_c_hat"])
    return out


def exact_check(study: Study | Mapping[str, Any], controller: str, settings: list[dict[str, float]], seed: int, trials: int,
                tol_m: float, max_reversals: int) -> list[dict[str, Any]]:
    """Each setting on trials ``0 … trials−1`` of ``seed`` with the exact metric and the real
    (quantised) loop, all settings batched: mean settling time, and whether any trial rings
    (more than ``max_reversals`` reversals after the profile) or does not settle.  ``penalised_ms``
    counts an unsettled trial as settling at the end of the record (a black-box objective)."""
    from ..engine.fleet import run_study

    study = as_study(study)
    shaping = [{k: v for k, v in s.items() if k in SHAPING_KEYS} for s in settings]
    if any(sh != shaping[0] for sh in shaping):
        raise ValueError("exact_check: the settings of one batch must share their [shaping] numbers")
    if shaping and shaping[0]:
        study = with_controller(study, shaping[0])  # (the grid carries the controller's numbers only)
    res = run_study(study, [controller], trials, seed, grid=[_grid_point(s) for s in settings],
                    tolerances_m=np.array([tol_m]), keep_trials=("settle_time", "reversals"))["per_trial"][controller]
    out = []
    rest = study.sim.record_s - study.move.duration_s
    for j in range(len(settings)):
        st, rev = res["settle_time"][j, :, 0], res["reversals"][j]
        unsettled, ringing = int(np.sum(~np.isfinite(st))), int(np.sum(rev > max_reversals))
        out.append({"mean_ms": float(np.mean(st)) * 1e3 if not unsettled else None,
                    "penalised_ms": float(np.mean(np.where(np.isfinite(st), st, rest))) * 1e3, "unsettled": unsettled,
                    "ringing": ringing, "max_reversals": int(rev.max()), "ok": unsettled == 0 and ringing == 0})
    return out


def _mid(v: Any) -> float:
    """A config number, or the middle of its distribution (the nominal plant)."""
    from ..config.schema import nominal_value

    return nominal_value(v.to_dict() if hasattr(v, "to_dict") else v)


def nominal_plant(study: Study | Mapping[str, Any], first_mode: tuple[float, float] | None = None) -> tuple[Any, Any, str]:
    """(StructureConfig, StructureParams, description) of the study's nominal plant: the nominal mass,
    and with a configured ``[structure]`` section its modes / motor-load pair / current loop at their
    distributions' middles (:mod:`niasa_jax.models.structure`); the rigid mass otherwise.  The
    viscous term is left out (0: the less damped, more demanding plant).

    ``first_mode`` = (frequency [Hz], damping ratio): the first structural mode at these numbers
    instead (a cell of :func:`niasa_jax.studies.structure_map.structure_map`); the section must
    have a mode in modal form."""
    from ..config.schema import nominal_mass
    from ..models import structure as S

    study = as_study(study)
    mass = nominal_mass(study.to_dict())
    st = getattr(study, "structure", None)
    has_modes = st is not None and getattr(st, "configured", False) and not st.two_mass and st.modes > 0
    if first_mode is not None and not has_modes:
        raise NiasaError("nominal_plant: first_mode needs a [structure] section with a mode in modal form "
                         "(mode_frequency_hz, structure.two_mass = false)")
    if st is None or not getattr(st, "configured", False):
        return S.StructureConfig(), S.structure_params(mass), f"rigid mass {mass:g} kg"
    config = S.StructureConfig(modes=0 if st.two_mass else st.modes, two_mass=bool(st.two_mass),
                               encoder_on_load=bool(st.encoder_on_load), friction_on_load=bool(st.friction_on_load),
                               current_loop=int(st.current_loop_order))
    modes = [] if st.two_mass else list(range(st.modes))
    freq, damp = [_mid(st.mode_frequency_hz[i]) for i in modes], [_mid(st.mode_damping[i]) for i in modes]
    if first_mode is not None:
        freq[0], damp[0] = float(first_mode[0]), float(first_mode[1])
    params = S.structure_params(
        mass, 0.0, mode_frequency=freq, mode_damping=damp,
        mode_encoder=[_mid(st.mode_encoder_participation[i]) for i in modes],
        mode_motor=[_mid(st.mode_motor_participation[i]) for i in modes],
        load_mass=_mid(st.load_mass_kg), coupling_stiffness=_mid(st.coupling_stiffness_N_per_m),
        coupling_damping=_mid(st.coupling_damping_Ns_per_m), current_bandwidth=_mid(st.current_bandwidth_hz),
        current_damping=float(st.current_damping))
    parts = ([f"mode {float(params.mode_frequency[i]):g} Hz, zeta {float(params.mode_damping[i]):g}" for i in modes]
             + (["motor/load pair"] if st.two_mass else [])
             + ([f"current loop order {config.current_loop}, {float(params.current_bandwidth):g} Hz"] if config.current_loop else []))
    return config, params, f"structured ({'; '.join(parts)}), {mass:g} kg"


@dataclass(frozen=True)
class MarginLimits:
    """The margins a tuned setting must keep (``niasa tune --gains``): gain margin both ways, phase margin."""

    gain_db: float = 6.0
    phase_deg: float = 30.0


def margin_check(study: Study | Mapping[str, Any], controller: str, values: Mapping[str, float],
                 limits: MarginLimits = MarginLimits(), *, plant: tuple[Any, Any] | None = None,
                 sliding: bool = True) -> dict[str, Any]:
    """The stability check of a setting on the loop linearised at the study's nominal plant
    (:func:`nominal_plant`, :mod:`niasa_jax.studies.margins`), with the servo's computational delay
    when the study has it: PID — the PID loop on the sliding plant (friction stiffness 0); NIASA —
    the loop with eq. 13's integral gain near a reversal, (σ̂ + k_P)/τ_d, on the pre-sliding plant it
    is designed for (friction a spring σ̂ to ground at the contact), the linearisation the robustness
    map uses; its sliding loop (k̂ = 0: k_I = k_P/τ_d, no spring) is reported, not gated.
    ``plant``: (StructureConfig, StructureParams) instead of :func:`nominal_plant`'s (the structure
    map's cells); ``sliding``: whether to report NIASA's sliding loop.
    ``{"ok", "refusal" (one line or None), "margins": {...}, "sliding": {...} (NIASA)}``."""
    from . import margins as MG

    study = as_study(study)
    config, params = nominal_plant(study)[:2] if plant is None else plant
    v = {**controller_values(study), **values}
    ts = 1.0 / float(study.sim.servo_rate_hz)
    delay = bool(study.servo.computational_delay)
    shaping = shaping_transfer(study, v)  # the [shaping] output filters (None: none)
    out: dict[str, Any] = {}
    if controller == "niasa":
        m = MG.niasa_margins(config, params, kp=v["kp"], kd=v["kd"], tau_d=v["tau_d"], sigma_hat=v["sigma_hat"],
                             servo_period=ts, delay=delay, friction_stiffness=v["sigma_hat"], shaping=shaping)
        if sliding:
            out["sliding"] = MG.niasa_margins(config, params, kp=v["kp"], kd=v["kd"], tau_d=v["tau_d"], sigma_hat=v["sigma_hat"],
                                              servo_period=ts, delay=delay, model_stiffness=0.0, shaping=shaping).summary()
    else:
        m = MG.loop_margins(config, params, MG.PIDLoop(v["kp"], v["ki"], v["kd"], ts, delay, shaping=shaping))
    why = MG.refusal(m, limits.gain_db, limits.phase_deg)
    return {"ok": why is None, "refusal": why, "margins": m.summary(), **out}


def objective_study(study: Study | Mapping[str, Any], controller: str, names: tuple[str, ...]) -> tuple[Any, Any]:
    """(StaticStudy, StudyNumbers) of the surrogate's simulation: :func:`niasa_jax.engine.batch.build_study`,
    with every tuned ``[shaping]`` filter and term in the loop whatever its start (a velocity gain
    starting at 0 is tuned too)."""
    from ..engine.batch import ShapingNumbers, build_study, shaping_of
    from ..models.shaping import ShapingConfig

    study = as_study(study)
    static, dyn = build_study(study, controller)
    if any(n in SHAPING_KEYS for n in names):
        sc, nums = shaping_of(study.shaping)
        static = replace(static, shaping=ShapingConfig(
            lowpass=sc.lowpass or "lp_hz" in names, notch=sc.notch or "notch_hz" in names,
            velocity=sc.velocity or "ff_velocity" in names, jerk=sc.jerk or "ff_jerk" in names))
        dyn = dyn._replace(shaping=ShapingNumbers(**{k: jnp.asarray(v, dyn.kp.dtype) for k, v in nums.items()}))
    return static, dyn


def descend(study: Study | Mapping[str, Any], controller: str, names: tuple[str, ...], *, tol_m: float, seed: int, trials: int,
            iterations: int, lr: float, width: float, mode: str = "forward",
            check: Callable[[dict[str, float]], dict[str, Any]] | None = None, backtracks: int = 3,
            progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Adam on the log-parameters of the surrogate, kept feasible by ``check``.

    ``check(values)`` is the exact test of a setting (:func:`exact_check`); each Adam step's
    candidate must pass it, else the step is halved up to ``backtracks`` times; if no halving
    passes, the iterate stays, Adam's moments are reset and the step size halves for the rest (a
    shrinking trust region along the ringing boundary; below 1/64 of ``lr`` it stops: the descent has
    converged onto the boundary).  Returns every iterate (values, surrogate,
    gradient, exact check, elapsed seconds) and the trial-steps simulated (gradient passes and
    checks)."""
    import optax

    from ..engine.batch import local_mesh

    study = as_study(study)
    static, dyn = objective_study(study, controller, names)
    mesh = local_mesh(None)
    fn = value_and_grad_fn(Objective(static, names, mode), mesh)
    sharded = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("trials"))
    idx = jax.device_put(jnp.arange(trials, dtype=jnp.uint32), sharded)
    args = (jnp.asarray(seed, jnp.uint32), dyn, jnp.asarray(tol_m), jnp.asarray(width))
    start = controller_values(study)
    values = lambda th: host_values(names, th)  # noqa: E731
    theta = to_theta(names, start)
    adam = optax.scale_by_adam()
    state = adam.init(theta)
    step = lr
    history: list[dict[str, Any]] = []
    evals = checks = 0
    t0 = time.perf_counter()
    exact = check(values(theta)) if check is not None else None
    checks += check is not None
    for it in range(iterations + 1):
        loss, g, _ = fn(theta, idx, *args)
        evals += 1
        if not (np.isfinite(float(loss)) and np.all(np.isfinite(np.asarray(g)))):
            raise NiasaError(f"the surrogate or its gradient is not finite at iteration {it} ({values(theta)}); lower --lr")
        history.append({"values": values(theta), "surrogate_ms": float(loss) * 1e3, "grad_log": np.asarray(g).tolist(),
                        "exact": exact, "step": step, "elapsed_s": time.perf_counter() - t0,
                        "trial_steps": (evals + checks) * trials * static.n_steps})  # spent so far
        if progress is not None:
            progress(1)
        if it == iterations or (exact is not None and not exact["ok"]):
            break  # (an infeasible start is the caller's to refuse)
        direction, state = adam.update(g, state)
        for k in range(backtracks + 1 if check is not None else 1):
            cand = jnp.asarray(theta - step * direction / 2**k, dtype=jnp.float64)  # (no weak type: no recompile)
            if check is None:
                break
            c = check(values(cand))
            checks += 1
            if c["ok"]:
                break
        else:
            state, step = adam.init(theta), step / 2  # no feasible step: stay, forget the momentum
            if step < lr / 64:
                break  # the trust region has collapsed onto the ringing boundary: converged
            continue
        theta, exact = cand, (c if check is not None else None)
    per = trials * static.n_steps
    return {"history": history, "seconds": time.perf_counter() - t0, "trial_steps": (evals + checks) * per,
            "gradient_evaluations": evals, "exact_checks": checks}


def holdout_seed_for(seed: int, holdout_seed: int | None) -> int:
    """The hold-out seed: ``holdout_seed`` or seed + 1, never the training seed (refused)."""
    h = seed + 1 if holdout_seed is None else holdout_seed
    if h == seed:
        raise NiasaError(f"--holdout-seed {h} equals --seed: the hold-out must be a sample the tuner never saw")
    return h


def evaluate(study: Study, seed: int, trials: int, max_reversals: int = DEFAULT_MAX_REVERSALS,
             progress: Callable[[int], None] | None = None) -> tuple[dict[str, Any], dict[str, dict[str, int]]]:
    """The hold-out of a study: :func:`niasa_jax.montecarlo` of PID and PID + NIASA on trials
    0 … trials−1 of ``seed`` (what ``niasa montecarlo --config`` computes: its ``controllers``
    block), and per controller how many of those same trials ring (reverse more than
    ``max_reversals`` times after the profile, the training check; reversals do not depend on the
    tolerance), read from the run's per-trial files."""
    import tempfile

    from ..engine.runner import montecarlo
    from ..engine.fleet import load_per_trial

    controllers = ("pid", "niasa")
    with tempfile.TemporaryDirectory(prefix="niasa-holdout-") as tmp:
        res = montecarlo(study, trials=trials, seed=seed, controllers=controllers, keep_trials=False,
                         per_trial=tmp, progress=progress if progress is not None else False)
        rev = {c: load_per_trial(tmp, c)["reversals"] for c in controllers}
    ringing = {c: {"trials": int(np.sum(r > max_reversals)), "max_reversals": int(r.max())} for c, r in rev.items()}
    return res.summary, ringing


def tune(study: Study, *, tolerance_nm: float, gains: bool = False, trials: int = 512, iterations: int = 40,
         seed: int = 0, holdout_seed: int | None = None, holdout_trials: int = 2000, lr: float = 0.08,
         width: float = DEFAULT_WIDTH, max_reversals: int = DEFAULT_MAX_REVERSALS, mode: str = "forward",
         margins: MarginLimits | None = None, shaping: tuple[str, ...] = (),
         progress: Callable[[int], None] | None = None) -> tuple[dict[str, Any], Any]:
    """Tune the controller of ``study`` (a :class:`niasa_jax.Study`); return (tune.json dict, the tuned Study).

    Stage 1: NIASA's τ_d, σ̂, F̂_C (+ k_P, k_D with ``gains``) on NIASA's surrogate; stage 2 (with
    ``gains``): the PID's k_I on the PID's surrogate with the tuned k_P, k_D.  Every iterate
    passes the exact check on the training sample (:func:`descend`); the one with the lowest
    exact training mean is kept, and before/after are evaluated by :func:`evaluate` on
    ``holdout_trials`` trials of the hold-out seed, which is never the training seed.

    With ``gains`` every setting must also keep ``margins`` (default :class:`MarginLimits`: 6 dB,
    30°) on the loop linearised at the nominal plant (:func:`margin_check`): a step below them is
    not taken, a start below them is refused; ``report["margins"]`` states the limits, the plant
    and the margins before and after.

    ``shaping``: parts of :data:`SHAPING_PARTS` (``"lowpass"``, ``"notch"``, ``"feedforward"``) whose
    ``[shaping]`` numbers are tuned too, in stage 1 (needs ``gains``: the margin check is on the shaped
    loop; a filter starts where the study's ``[shaping]`` puts it, so it must be on there); the PID
    stage keeps the tuned shaping.  ``report["units"]`` names every tuned parameter's unit.
    """
    shaping = tuple(shaping)
    for part in shaping:
        if part not in SHAPING_PARTS:
            raise NiasaError(f"--shaping: unknown part '{part}'; expected a comma-separated list of {', '.join(SHAPING_PARTS)}")
    if shaping and not gains:
        raise NiasaError("--shaping needs --gains: the shaped loop is accepted only with its margins, which --gains checks")
    for part, key in (("lowpass", "output_lowpass_hz"), ("notch", "output_notch_hz")):
        if part in shaping and not getattr(study.shaping, key) > 0:
            raise NiasaError(f"--shaping {part}: the study's shaping.{key} is 0 (off); set its starting value in --config "
                             f"([shaping] {key} = ..., a setting whose loop keeps the margins)")
    shaping_names = tuple(n for part in SHAPING_PARTS if part in shaping for n in SHAPING_PARTS[part])
    limits = (margins or MarginLimits()) if gains else None
    t0 = time.perf_counter()
    h_seed = holdout_seed_for(seed, holdout_seed)
    n_dev = jax.local_device_count()
    trials = n_dev * math.ceil(trials / n_dev)  # the training batch is split evenly over the devices
    tol_m = tolerance_nm * 1e-9
    before = controller_values(study)
    stages = [("niasa", NIASA_PARAMS + (GAIN_PARAMS if gains else ()) + shaping_names)] + ([("pid", ("ki",))] if gains else [])
    after = dict(before)
    report: dict[str, Any] = {"stages": []}
    trial_steps = 0
    for controller, names in stages:
        cur = with_controller(study, after)
        fixed = dict(after)

        def check(values, cur=cur, controller=controller, fixed=fixed):
            if limits is not None:  # the margins first: a setting they refuse is not simulated
                nyquist = 0.5 * float(cur.sim.servo_rate_hz)
                far = [n for n in ("lp_hz", "notch_hz") if n in values and not values[n] < nyquist]
                mc = ({"ok": False, "refusal": f"{far[0]} {values[far[0]]:g} Hz is not below Nyquist ({nyquist:g} Hz)",
                       "margins": None} if far else margin_check(cur, controller, {**fixed, **values}, limits))
                if not mc["ok"]:
                    return {"mean_ms": None, "penalised_ms": None, "unsettled": None, "ringing": None,
                            "max_reversals": None, "ok": False, "margins": mc}
            c = exact_check(cur, controller, [{**fixed, **values}], seed, trials, tol_m, max_reversals)[0]
            return c if limits is None else {**c, "margins": mc}

        run = descend(cur, controller, names, tol_m=tol_m, seed=seed, trials=trials, iterations=iterations, lr=lr,
                      width=width, mode=mode, check=check, progress=progress)
        c0 = run["history"][0]["exact"]
        if not c0["ok"] and "margins" in c0 and not c0["margins"]["ok"]:
            raise NiasaError(f"tune: the starting {controller} setting is refused by the margin check at the nominal plant: "
                             f"{c0['margins']['refusal']} (limits {limits.gain_db:g} dB, {limits.phase_deg:g} deg; "  # type: ignore[union-attr]
                             "--min-gain-margin-db / --min-phase-margin-deg)")
        if not c0["ok"]:
            raise NiasaError(f"tune: the starting {controller} setting rings or leaves a training trial unsettled at "
                             f"±{tolerance_nm:g} nm ({c0['unsettled']} unsettled, {c0['ringing']} with more than "
                             f"{max_reversals} reversals, at most {c0['max_reversals']}); start from a setting that "
                             "settles (--config) or raise sim.record_s / --max-reversals")
        best = min(range(len(run["history"])), key=lambda j: run["history"][j]["exact"]["mean_ms"])
        after = {**after, **run["history"][best]["values"]}
        trial_steps += run["trial_steps"]
        report["stages"].append({"controller": controller, "parameters": list(names), "best_iteration": best,
                                 "gradient_evaluations": run["gradient_evaluations"], "exact_checks": run["exact_checks"],
                                 "seconds": run["seconds"], "history": run["history"]})
    tuned_names = [n for _, ns in stages for n in ns]
    tuned = with_controller(study, {n: float(after[n]) for n in tuned_names})
    ho_before, ring_before = evaluate(study, h_seed, holdout_trials, max_reversals)
    ho_after, ring_after = evaluate(tuned, h_seed, holdout_trials, max_reversals)
    key = f"{float(tolerance_nm):g}"
    report.update({
        "parameters": {"before": {n: before[n] for n in tuned_names}, "after": {n: after[n] for n in tuned_names}},
        "holdout": {"seed": h_seed, "trials": holdout_trials, "tolerance_nm": tolerance_nm,
                    "before": ho_before["niasa"][key], "after": ho_after["niasa"][key],
                    "ringing": {"before": ring_before["niasa"], "after": ring_after["niasa"]},
                    "ringing_by_controller": {"before": ring_before, "after": ring_after},
                    "by_controller": {"before": ho_before, "after": ho_after}},
        "training": {"seed": seed, "trials": trials, "tolerance_nm": tolerance_nm, "learning_rate": lr,
                     "surrogate": {"kind": "soft last-exit time", "width": width, "encoder": "ideal", "ad": mode},
                     "max_reversals": max_reversals},
        "iterations": iterations,
        "trial_steps": trial_steps,
        "seconds": time.perf_counter() - t0,
    })
    if gains:
        report["units"] = {n: UNITS[n] for n in tuned_names}
    if shaping:
        report["loop_shaping"] = {"parts": list(shaping), "config_keys": {n: "shaping." + SHAPING_KEYS[n] for n in shaping_names},
                             "linear_scale": {n: LINEAR_SCALE[n] for n in shaping_names if n in LINEAR_SCALE}}
    if limits is not None:
        _, _, plant = nominal_plant(study)
        report["margins"] = {
            "min_gain_margin_db": limits.gain_db, "min_phase_margin_deg": limits.phase_deg, "plant": plant,
            "linearisation": {"niasa": "eq. 13 gain near a reversal, (sigma_hat + k_P)/tau_d, friction a spring sigma_hat",
                              "pid": "sliding (friction stiffness 0)"},
            "delay": bool(study.servo.computational_delay),
            "before": {c: margin_check(study, c, before, limits) for c in ("niasa", "pid")},
            "after": {c: margin_check(tuned, c, after, limits) for c in ("niasa", "pid")}}
    return report, tuned
