"""Simulated stage logs: a stage doing a sequence of moves and settling, sampled at the servo rate.

This is what ``niasa log`` writes to MCAP and what the identifier is tested on.  Unlike the Monte
Carlo trials (each an independent move from rest), a log is one continuous record: friction and
controller states carry over from move to move, like on a real machine.  Positions are absolute
(float64 only).

Moves alternate up and down the travel.  Distances are drawn log-uniformly between
``min_distance`` and ``distance`` (default 1 µm … 5 mm) so that the log holds both gross sliding
(Coulomb level, mass) and small reversals in the pre-rolling regime (σ); each move's duration keeps
the peak acceleration of the 5 mm / 154 ms move, ``T = duration·sqrt(D/distance)``, at least 4
servo periods.  After each move the stage dwells ``dwell_s`` under closed-loop control.
"""

from __future__ import annotations

import functools
import math
from typing import Any, Callable, TypeVar, cast

import jax
import jax.numpy as jnp
import numpy as np

from ..models.control import NIASA, PID, NIASAParams, PIDParams
from ..models.control.play import MIN_STEP_COUNTS
from ..config import auto_ki
from ..config.study import ControllerSection
from ..errors import NiasaError
from ..models.friction import MODELS as FRICTION_MODELS
from ..models.friction import friction_params
from ..models.profiles import PROFILES
from ..engine.simulate import PlantState, StageParams, plant_substep

FRICTIONS = tuple(FRICTION_MODELS)


def move_schedule(n_moves: int, rng: np.random.Generator, *, distance: float, min_distance: float, duration: float,
                  dwell_s: float, travel: float, servo_period: float, x0: float) -> list[tuple[float, float, float, float]]:
    """(t_start, x_start, signed distance, duration) of each move, absolute positions [m]."""
    moves = []
    t, x, direction = dwell_s, x0, 1.0
    for _ in range(n_moves):
        d = math.exp(rng.uniform(math.log(min_distance), math.log(distance))) if min_distance < distance else distance
        if not (0.0 <= x + direction * d <= travel):
            direction = -direction
        T = max(duration * math.sqrt(d / distance), 4 * servo_period)
        moves.append((t, x, direction * d, T))
        t += T + dwell_s
        x += direction * d
        direction = -direction if rng.uniform() < 0.7 else direction
    return moves


F = TypeVar("F", bound=Callable[..., Any])


def _in_float64(fn: F) -> F:
    """``fn`` run with float64 enabled (``jax.enable_x64``) whatever the global JAX setting."""
    @functools.wraps(fn)
    def wrapped(*args: Any, **kwargs: Any) -> Any:
        with jax.enable_x64(True):
            return fn(*args, **kwargs)

    return cast(F, wrapped)


@_in_float64
def simulate_log(n_moves: int = 20, seed: int = 0, *, sigma: float = 8e6, f_c: float = 0.62, shape: float = 1.0,
                 mass: float = 1.8, viscous: float = 0.0, friction: str = "dahl", controller: str = "niasa",
                 distance: float = 5e-3, min_distance: float = 1e-6, duration: float = 0.154, dwell_s: float = 0.2,
                 servo_rate: float = 8000.0, substeps: int = 4, encoder_resolution: float = 61e-12,
                 force_noise_std: float = 0.0, force_offset: float = 0.0, travel: float = 0.1,
                 mass_error: float = 0.1, profile: str = "cycloidal") -> dict[str, Any]:
    """Simulate ``n_moves`` moves and return the log as NumPy arrays.

    Returns a dict with ``t`` [s], ``position`` (encoder, quantised) [m], ``force`` (motor force
    plus Gaussian noise of ``force_noise_std`` and a constant ``force_offset``) [N], ``command``
    [m], ``true_position`` [m], ``friction_force`` [N] and ``metadata`` (dict of dicts of strings:
    "stage" and "truth").  ``force_offset`` models a force-sensor/amplifier offset: the logged
    force is ``u + offset``, the plant sees ``u``.  The plant integrates ``u_k`` held over the servo
    period and the log stamps it at the period's start: metadata ``stage.force_timing = "zoh"``.

    Runs with float64 enabled (``jax.enable_x64``) whatever the global JAX setting, as the Monte
    Carlo runner does: the positions are absolute (0.05 m) and float32's spacing there, 3.7 nm, is
    61 counts of the 61 pm encoder and a fortieth of the pre-rolling length F_C/σ.  A float32 log
    (a caller without x64) was identified at σ −3 %, F_C +8 % and refused by the fit check.
    """
    if n_moves < 1:
        raise NiasaError(f"--moves must be >= 1, got {n_moves}")
    for name, v in (("sigma", sigma), ("f_c", f_c), ("mass", mass), ("servo_rate", servo_rate), ("shape", shape)):
        if not (v > 0 and math.isfinite(v)):
            raise NiasaError(f"parameter '{name}' must be a finite number > 0, got {v}")
    if friction not in FRICTIONS:
        raise NiasaError(f"parameter 'friction' must be one of {', '.join(FRICTIONS)}, got {friction!r}")
    if controller not in ("niasa", "pid"):
        raise NiasaError(f"parameter 'controller' must be 'niasa' or 'pid', got {controller!r}")
    if not 0 < min_distance <= distance < travel:
        raise NiasaError(f"move distances must satisfy 0 < min_distance <= distance < travel, got {min_distance}, {distance}, {travel}")
    omega_h = math.sqrt(2 * sigma * 2 ** max(shape - 1, 0) / mass) / (servo_rate * substeps)
    if omega_h > 0.5:
        raise NiasaError(f"substeps={substeps} too coarse for sqrt(2 sigma/m): omega*h = {omega_h:.2f} > 0.5; raise substeps")
    dt = 1.0 / servo_rate
    rng = np.random.default_rng(seed)
    x0 = 0.5 * travel
    moves = move_schedule(n_moves, rng, distance=distance, min_distance=min_distance, duration=duration,
                          dwell_s=dwell_s, travel=travel, servo_period=dt, x0=x0)
    t_end = moves[-1][0] + moves[-1][3] + dwell_s
    n = int(math.ceil(t_end / dt))
    t = np.arange(n) * dt
    ts, xs, ds, Ts = (np.array(v) for v in zip(*moves))
    i = np.searchsorted(ts, t, side="right") - 1  # the move each sample belongs to (-1: before the first)
    j = np.maximum(i, 0)
    pt = PROFILES[profile](jnp.asarray(t - ts[j]), jnp.asarray(ds[j]), jnp.asarray(Ts[j]))
    ref = np.where(i >= 0, xs[j] + ds[j] + np.asarray(pt.position), x0)
    acc = np.where(i >= 0, np.asarray(pt.acceleration), 0.0)
    fmodel = FRICTION_MODELS[friction]
    fparams = friction_params(friction, sigma, f_c, shape=shape)
    ctl = ControllerSection()  # the study defaults: Table I gains, the experiment's NIASA settings
    kp, kd, tau_d = ctl.kp_N_per_m, ctl.kd_Ns_per_m, ctl.tau_d_s
    ctrl: Any  # NIASA or PID: the one controller interface (init, step)
    cparams: Any
    if controller == "niasa":
        ctrl, cparams = NIASA(), NIASAParams(*map(jnp.asarray, (kp, kd, tau_d, ctl.sigma_hat_N_per_m, ctl.f_c_hat_N,
                                                                2 * encoder_resolution,
                                                                MIN_STEP_COUNTS * encoder_resolution)))
    else:
        ctrl, cparams = PID(), PIDParams(*map(jnp.asarray, (kp, auto_ki(kp, kd, mass), kd)))
    stage = StageParams(*map(jnp.asarray, (mass, viscous, 50.0, encoder_resolution, 0.0, 0.0)))
    ff_mass = mass * (1.0 + mass_error)
    q = encoder_resolution

    def quantise(x):
        return q * jnp.round(x / q) if q > 0 else x

    def body(carry, xs):
        plant, cstate = carry
        r, a = xs
        meas = quantise(plant.position)
        u_fb, cstate = ctrl.step(cparams, cstate, r, meas, dt)
        u = u_fb + ff_mass * a
        out = (meas, u, plant.position, fmodel.force(fparams, plant.friction))
        for _ in range(substeps):
            plant = plant_substep(fmodel, fparams, stage, plant, u, dt / substeps)
        return (plant, cstate), out

    x0a = jnp.asarray(x0)
    plant0 = PlantState(x0a, jnp.zeros(()), fmodel.init(fparams, jnp.zeros(())))
    meas0 = quantise(x0a)
    c0 = ctrl.init(cparams, x0a - meas0, meas0, jnp.zeros(()), jnp.zeros(()), jnp.ones(()))
    _, (meas, u, xtrue, ffr) = jax.jit(lambda c, xs: jax.lax.scan(body, c, xs))((plant0, c0), (jnp.asarray(ref), jnp.asarray(acc)))
    force = np.asarray(u) + force_offset + (rng.normal(0.0, force_noise_std, n) if force_noise_std > 0 else 0.0)
    truth = {"friction": friction, "sigma_N_per_m": sigma, "f_c_N": f_c, "shape": shape, "mass_kg": mass,
             "viscous_Ns_per_m": viscous, "force_offset_N": force_offset, "force_noise_std_N": force_noise_std,
             "controller": controller, "seed": seed, "moves": n_moves}
    stage_md = {"name": "simulated ALS-130-like stage", "moving_mass_kg": mass, "encoder_resolution_m": encoder_resolution,
                "servo_rate_hz": servo_rate, "force_timing": "zoh", "source": "niasa log (niasa_jax.studies.logsim.simulate_log)"}
    return {
        "t": t, "position": np.asarray(meas), "force": np.asarray(force), "command": ref,
        "true_position": np.asarray(xtrue), "friction_force": np.asarray(ffr),
        "metadata": {"stage": {k: str(v) for k, v in stage_md.items()}, "truth": {k: str(v) for k, v in truth.items()}},
    }
