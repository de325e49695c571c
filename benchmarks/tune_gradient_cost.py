"""What a gradient of the tuning objective costs per trial-step, against a forward run (issue 23, item 4).

The objective is the tuner's (``niasa_jax.studies.tune``): the fleet's mean soft last-exit time to
``--tolerance-nm`` (w = 0.25), here of a small closed loop written in this file from the engine's
pieces — the rigid plant's velocity-Verlet substep with the exact Dahl update
(:func:`niasa_jax.engine.simulate.plant_substep`), the cycloidal profile, an ideal encoder — so that
it can take parameters the engine's controllers do not have.  The parameters (log-scales or
additive terms, all 0 at the start) are the first P of:

    k_P, k_D, k_I                                  PID gains (× e^θ of the factory 0.8 N/µm, 850 N s/m, auto k_I)
    f_lp                                           first-order low-pass on the controller output (2 kHz × e^θ)
    notch 1: f, ζ_zero, ζ_pole                     biquad notch on the output (bilinear, prewarped; 1.5 kHz, 0.1, 0.7)
    feedforward: mass, velocity, jerk              m̂ e^θ a_ref, 10 θ v_ref [N s/m], 1e-4 θ j_ref
    notch 2: f, ζ_zero, ζ_pole                     (2.5 kHz, 0.1, 0.7)
    FIR feedforward taps w_j, j = 1 … 17           0.01 m̂ θ_j a_ref(t − j T_s)

so P = 1, 3, 10, 30 are gains only, gains, gains + low-pass + one notch + feedforward, and all of
them; a filter or term is in the loop (static structure) exactly when one of its parameters is.
Trials (σ, F_C, the mass estimate's error, the initial friction force) are drawn per trial from a
fixed key, as in the default study.

Timed, per parameter count, on the same batch (``--trials`` × ``--steps`` trial-steps, vmapped on
one device, float64):

- **forward**: the objective's value alone (jit);
- **reverse, step checkpoint**: ``jax.value_and_grad`` with the scan body under ``jax.checkpoint``
  (what ``SimConfig.remat`` does in ``niasa tune --ad reverse``): one carry stored per step, the step
  recomputed in the backward sweep;
- **reverse, step checkpoint, no barrier**: the same with ``jax.checkpoint(body, prevent_cse=False)``:
  without the optimisation barrier that keeps XLA from merging the recomputed step with the one it
  stands for (unneeded inside a scan, JAX's documentation says; it also stops XLA fusing across it);
- **reverse, segment checkpoint**: the scan split into segments of ``--segment`` steps, each
  segment's inner scan under ``jax.checkpoint``: one carry stored per segment, the segment rerun
  (storing its residuals) in the backward sweep;
- **reverse, no checkpoint**: every residual of every step stored;
- **forward mode**: ``jax.jacfwd`` (P tangents), ``niasa tune``'s default.

Each is compiled first, then the methods are timed in turn, ``--repeats`` rounds, the minimum of
each kept (the machine is shared).  Ratios are wall time over the forward run's, per trial-step.
Writes ``benchmarks/results/tune_gradient_cost.json``; ``python benchmarks/render.py`` puts the table
into docs/tune.md.

    python benchmarks/tune_gradient_cost.py                         # 64 trials × 2400 steps, 5 rounds
    python benchmarks/tune_gradient_cost.py --trials 16 --steps 800 --repeats 2   # a quick look
"""

from __future__ import annotations

import argparse
import datetime as _dt
import math
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any, NamedTuple

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

NAMES = (["kp", "kd", "ki", "lp_f", "n1_f", "n1_zz", "n1_zp", "ff_mass", "ff_vel", "ff_jerk", "n2_f", "n2_zz", "n2_zp"]
         + [f"fir_{j}" for j in range(1, 18)])
NOTCH_DEFAULTS = {"n1": (1500.0, 0.1, 0.7), "n2": (2500.0, 0.1, 0.7)}
METHODS = ("forward", "reverse_step_checkpoint", "reverse_step_checkpoint_no_barrier", "reverse_segment_checkpoint",
           "reverse_no_checkpoint", "forward_mode")

TS = 1.0 / 8000.0
SUBSTEPS = 4
MASS = 1.8
KP, KD = 8e5, 850.0
DISTANCE, DURATION = 5e-3, 0.154
FORCE_LIMIT = 20.0


class Layout(NamedTuple):
    """Static structure from the parameter names: which filters and terms are in the loop."""

    names: tuple[str, ...]
    lowpass: bool
    notches: tuple[str, ...]
    ff_mass: bool
    ff_vel: bool
    ff_jerk: bool
    fir: int


def layout(n_params: int) -> Layout:
    names = tuple(NAMES[:n_params])
    return Layout(names, "lp_f" in names, tuple(n for n in ("n1", "n2") if any(x.startswith(n + "_") for x in names)),
                  "ff_mass" in names, "ff_vel" in names, "ff_jerk" in names, sum(x.startswith("fir_") for x in names))


def build(lay: Layout, trials: int, n_steps: int, tol: float, segment: int):
    """(objective(θ, remat) for the step-checkpointed or plain scan, segment-checkpointed objective(θ))."""
    import jax
    import jax.numpy as jnp

    from niasa_jax.config.schema import auto_ki
    from niasa_jax.engine.simulate import PlantState, StageParams, plant_substep
    from niasa_jax.models.friction import Dahl
    from niasa_jax.models.profiles import Cycloidal
    from niasa_jax.studies.tune import DEFAULT_WIDTH, soft_settle_time

    ki0 = auto_ki(KP, KD, MASS)
    friction = Dahl()
    profile = Cycloidal()
    index = {n: i for i, n in enumerate(lay.names)}
    k_end = math.ceil(DURATION / TS - 1e-9)

    def draw(key):
        k1, k2, k3, k4 = jax.random.split(key, 4)
        sigma = jnp.exp(jax.random.uniform(k1, minval=math.log(4e6), maxval=math.log(16e6)))
        f_c = jnp.clip(0.62 + 0.03 * jax.random.normal(k2), 0.5, 0.75)
        m_hat = MASS * (1.0 + jax.random.uniform(k3, minval=-0.2, maxval=0.2))
        f0 = f_c * jax.random.uniform(k4, minval=-1.0, maxval=1.0)
        return friction.params(sigma, f_c), m_hat, f0

    keys = jax.random.split(jax.random.key(0), trials)
    fparams, m_hats, f0s = jax.vmap(draw)(keys)
    stage = StageParams(jnp.asarray(MASS), jnp.asarray(0.0), jnp.asarray(FORCE_LIMIT), jnp.asarray(0.0),
                        jnp.asarray(0.0), jnp.asarray(0.0))

    def th(theta, name, default=0.0):
        return theta[index[name]] if name in index else jnp.asarray(default)

    def notch_coeffs(theta, n):
        f0, zz0, zp0 = NOTCH_DEFAULTS[n]
        f = f0 * jnp.exp(th(theta, n + "_f"))
        zz, zp = zz0 * jnp.exp(th(theta, n + "_zz")), zp0 * jnp.exp(th(theta, n + "_zp"))
        # bilinear transform of (s² + 2ζ_z ω s + ω²)/(s² + 2ζ_p ω s + ω²), prewarped at ω
        w = 2.0 * jnp.pi * f
        k = w / jnp.tan(w * TS / 2.0)
        a0 = k * k + 2.0 * zp * w * k + w * w
        b = jnp.stack([k * k + 2.0 * zz * w * k + w * w, 2.0 * (w * w - k * k), k * k - 2.0 * zz * w * k + w * w]) / a0
        a = jnp.stack([2.0 * (w * w - k * k), k * k - 2.0 * zp * w * k + w * w]) / a0
        return b, a

    def trial(theta, fp, m_hat, f0, remat):
        kp = KP * jnp.exp(th(theta, "kp"))
        kd = KD * jnp.exp(th(theta, "kd"))
        ki = ki0 * jnp.exp(th(theta, "ki"))
        alpha = 1.0 - jnp.exp(-2.0 * jnp.pi * 2000.0 * jnp.exp(th(theta, "lp_f")) * TS)
        notches = [notch_coeffs(theta, n) for n in lay.notches]
        fir_w = jnp.stack([0.01 * m_hat * theta[index[f"fir_{j}"]] for j in range(1, lay.fir + 1)]) if lay.fir else None
        ff_m = m_hat * jnp.exp(th(theta, "ff_mass"))
        h = TS / SUBSTEPS
        x0 = jnp.asarray(-DISTANCE)
        carry0 = (PlantState(x0, jnp.zeros(()), friction.init(fp, f0)), f0, jnp.zeros(()),  # plant, I, e_prev
                  f0, tuple((f0 * (1.0 - bb[0]), f0 * (bb[2] - aa[1])) for bb, aa in notches),  # LP, notch states (DF2T at rest)
                  jnp.zeros((lay.fir,)))  # past reference accelerations

        def body(carry, k):
            plant, integ, e_prev, y_lp, nst, abuf = carry
            t = k * TS
            ref = profile(t, DISTANCE, DURATION)
            e = ref.position - plant.position
            integ = integ + TS * ki * e
            u = kp * e + (kd / TS) * (e - e_prev) + integ
            if lay.lowpass:
                y_lp = y_lp + alpha * (u - y_lp)
                u = y_lp
            new_nst = []
            for (bb, aa), (s1, s2) in zip(notches, nst):
                y = bb[0] * u + s1
                new_nst.append((bb[1] * u - aa[0] * y + s2, bb[2] * u - aa[1] * y))
                u = y
            u = u + ff_m * ref.acceleration
            if lay.ff_vel:
                u = u + 10.0 * th(theta, "ff_vel") * ref.velocity
            if lay.ff_jerk:
                jerk = (profile(t + TS, DISTANCE, DURATION).acceleration - ref.acceleration) / TS
                u = u + 1e-4 * th(theta, "ff_jerk") * jerk
            if lay.fir:
                u = u + jnp.dot(fir_w, abuf)
                abuf = jnp.concatenate([ref.acceleration[None], abuf[:-1]])
            u = jnp.clip(u, -FORCE_LIMIT, FORCE_LIMIT)
            for j in range(SUBSTEPS):
                plant = plant_substep(friction, fp, stage, plant, u, h)
            return (plant, integ, e, y_lp, tuple(new_nst), abuf), e

        steps = jnp.arange(n_steps, dtype=jnp.int32)
        if remat == "segment":
            seg = jax.checkpoint(lambda c, ks: jax.lax.scan(body, c, ks))
            _, errs = jax.lax.scan(seg, carry0, steps.reshape(n_steps // segment, segment))
            errs = errs.reshape(n_steps)
        else:
            step = {"step": jax.checkpoint(body), "step_no_barrier": jax.checkpoint(body, prevent_cse=False)}.get(remat, body)
            _, errs = jax.lax.scan(step, carry0, steps)
        return soft_settle_time(errs, k_end, tol, DEFAULT_WIDTH, TS)

    def objective(theta, remat):
        return jnp.mean(jax.vmap(lambda fp, m, f: trial(theta, fp, m, f, remat))(fparams, m_hats, f0s))

    return objective


def time_methods(n_params: int, trials: int, n_steps: int, tol: float, segment: int, repeats: int) -> dict[str, Any]:
    import jax
    import jax.numpy as jnp

    objective = build(layout(n_params), trials, n_steps, tol, segment)
    fns = {
        "forward": jax.jit(lambda th: objective(th, "none")),
        "reverse_step_checkpoint": jax.jit(jax.value_and_grad(lambda th: objective(th, "step"))),
        "reverse_step_checkpoint_no_barrier": jax.jit(jax.value_and_grad(lambda th: objective(th, "step_no_barrier"))),
        "reverse_segment_checkpoint": jax.jit(jax.value_and_grad(lambda th: objective(th, "segment"))),
        "reverse_no_checkpoint": jax.jit(jax.value_and_grad(lambda th: objective(th, "none"))),
        "forward_mode": jax.jit(jax.jacfwd(lambda th: objective(th, "none"))),
    }
    theta = jnp.zeros((n_params,))
    out: dict[str, Any] = {"parameters": n_params, "names": list(layout(n_params).names), "compile_s": {}, "seconds": {}}
    values = {}
    for name, fn in fns.items():
        t0 = time.perf_counter()
        values[name] = jax.block_until_ready(fn(theta))
        out["compile_s"][name] = time.perf_counter() - t0
    best = {name: math.inf for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(theta))
            best[name] = min(best[name], time.perf_counter() - t0)
    ts = trials * n_steps
    out["seconds"] = best
    out["ns_per_trial_step"] = {k: v / ts * 1e9 for k, v in best.items()}
    out["ratio_to_forward"] = {k: v / best["forward"] for k, v in best.items()}
    # the gradients agree (reverse variants among themselves and with forward mode)
    g_ref = values["forward_mode"]
    out["objective_ms"] = float(values["forward"]) * 1e3
    out["max_rel_grad_difference_vs_forward_mode"] = {
        k: float(jnp.max(jnp.abs(values[k][1] - g_ref)) / jnp.max(jnp.abs(g_ref))) for k in METHODS if k.startswith("reverse")}
    out["load"] = os.getloadavg()[0]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=64)
    ap.add_argument("--steps", type=int, default=2400, help="servo periods per trial (8 kHz; the move is 1232)")
    ap.add_argument("--segment", type=int, default=48, help="steps per checkpointed segment (must divide --steps)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--params", default="1,3,10,30")
    ap.add_argument("--tolerance-nm", type=float, default=10.0)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "tune_gradient_cost.json"))
    args = ap.parse_args(argv)
    if args.steps % args.segment:
        ap.error(f"--segment {args.segment} must divide --steps {args.steps}")
    counts = [int(p) for p in args.params.split(",")]
    if any(not 1 <= p <= len(NAMES) for p in counts):
        ap.error(f"--params: counts between 1 and {len(NAMES)} expected, got {args.params}")

    import jax

    from niasa_jax.io_utils import write_json_atomic

    t0 = time.perf_counter()
    rows = []
    with jax.enable_x64(True):
        for p in counts:
            row = time_methods(p, args.trials, args.steps, args.tolerance_nm * 1e-9, args.segment, args.repeats)
            rows.append(row)
            r = row["ratio_to_forward"]
            print(f"P={p:2d}  forward {row['ns_per_trial_step']['forward']:8.1f} ns/trial-step   " +
                  "  ".join(f"{k} {r[k]:5.2f}x" for k in METHODS[1:]), flush=True)
    dev = jax.devices()[0]
    doc = {"date": _dt.date.today().isoformat(), "host": platform.node(), "cpu_count": os.cpu_count(),
           "backend": dev.platform, "device": str(getattr(dev, "device_kind", dev.platform)), "jax": jax.__version__,
           "trials": args.trials, "steps": args.steps, "substeps": SUBSTEPS, "segment": args.segment,
           "repeats": args.repeats, "tolerance_nm": args.tolerance_nm, "target_ratio": 4.0,
           "rows": rows, "seconds": time.perf_counter() - t0}
    write_json_atomic(args.out, doc)
    print(f"wrote {args.out} ({doc['seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
