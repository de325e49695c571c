"""What a gradient of the tuning objective costs per trial-step, against a forward run (issue 23, item 4).

The objective is the tuner's (``niasa_jax.studies.tune``): the fleet's mean soft last-exit time to
``--tolerance-nm`` (w = 0.25), of the small closed loop of ``benchmarks/tune_loop.py`` (rigid
Verlet plant with exact Dahl friction, cycloidal move, ideal encoder; PID gains, output low-pass,
two notches, feedforward terms and FIR taps: P = 1, 3, 10, 30 parameters).

Timed, per parameter count, on the same batch (``--trials`` × ``--steps`` trial-steps, vmapped on
one device, float64):

- **forward**: the objective's value alone, the soft metric accumulated in the scan's carry (one
  scalar, ``tune_loop``'s docstring) — the reference of every ratio;
- **forward, error trace**: the value as ``niasa_jax.studies.tune`` computes it today (the error
  trace out of the scan, then ``soft_settle_time``'s reversed cumulative product);
- **reverse, √N segments**: ``jax.value_and_grad`` with the scan split into segments of
  ``--segment`` steps (√2400 ≈ 49: 48), each segment's inner scan under ``jax.checkpoint``
  (nothing saved inside: the default policy): one carry stored per segment, the segment rerun
  storing its residuals in the backward sweep — carry metric, and with the error trace;
- **reverse, step checkpoint**: the scan body under ``jax.checkpoint`` (what ``SimConfig.remat``
  did in ``niasa tune --ad reverse``);
- **reverse, no checkpoint**: every residual of every step stored;
- **forward mode**: ``jax.jacfwd`` (P tangents), ``niasa tune``'s default.

With ``--why P`` the reverse sweep is taken apart at P parameters (no checkpoint): ``jax.linearize``
(the primal plus the residuals it stores), the linear map alone, its transpose alone, and the
residuals per trial-step.

Each is compiled first, then the methods are timed in turn, ``--repeats`` rounds, the minimum of
each kept (the machine is shared).  Ratios are wall time over the forward run's, per trial-step.
Writes ``benchmarks/results/tune_gradient_cost.json``; ``python benchmarks/render.py`` puts the table
into docs/tune.md.

    python benchmarks/tune_gradient_cost.py                         # 64 trials × 2400 steps, 3 rounds
    python benchmarks/tune_gradient_cost.py --trials 16 --steps 480 --repeats 2   # a quick look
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
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import tune_loop as L  # noqa: E402

METHODS = ("forward", "forward_trace", "reverse_segment_checkpoint", "reverse_segment_checkpoint_trace",
           "reverse_step_checkpoint", "reverse_no_checkpoint", "forward_mode")


def _best(fns: dict[str, Any], args: dict[str, tuple], repeats: int) -> tuple[dict[str, float], dict[str, float], dict[str, Any]]:
    import jax

    compile_s, values = {}, {}
    for name, fn in fns.items():
        t0 = time.perf_counter()
        values[name] = jax.block_until_ready(fn(*args[name]))
        compile_s[name] = time.perf_counter() - t0
    best = {name: math.inf for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*args[name]))
            best[name] = min(best[name], time.perf_counter() - t0)
    return best, compile_s, values


def time_methods(n_params: int, trials: int, n_steps: int, tol: float, segment: int, repeats: int) -> dict[str, Any]:
    import jax
    import jax.numpy as jnp

    lay = L.layout(n_params)
    carry = L.build(lay, trials, n_steps, tol, segment=segment, metric="carry")
    trace = L.build(lay, trials, n_steps, tol, segment=segment, metric="trace")
    value = lambda obj, remat: (lambda th: obj(th, remat)[0])  # noqa: E731
    fns = {
        "forward": jax.jit(value(carry, "none")),
        "forward_trace": jax.jit(value(trace, "none")),
        "reverse_segment_checkpoint": jax.jit(jax.value_and_grad(value(carry, "segment"))),
        "reverse_segment_checkpoint_trace": jax.jit(jax.value_and_grad(value(trace, "segment"))),
        "reverse_step_checkpoint": jax.jit(jax.value_and_grad(value(carry, "step"))),
        "reverse_no_checkpoint": jax.jit(jax.value_and_grad(value(carry, "none"))),
        "forward_mode": jax.jit(jax.jacfwd(value(carry, "none"))),
    }
    theta = jnp.zeros((n_params,))
    best, compile_s, values = _best(fns, {k: (theta,) for k in fns}, repeats)
    ts = trials * n_steps
    out: dict[str, Any] = {"parameters": n_params, "names": list(lay.names), "compile_s": compile_s, "seconds": best,
                           "ns_per_trial_step": {k: v / ts * 1e9 for k, v in best.items()},
                           "ratio_to_forward": {k: v / best["forward"] for k, v in best.items()},
                           "ratio_to_forward_trace": {k: v / best["forward_trace"] for k, v in best.items()}}
    # the values agree (carry vs trace form of the metric) and so do the gradients
    g_ref = values["forward_mode"]
    out["objective_ms"] = float(values["forward"]) * 1e3
    out["max_rel_value_difference_trace_vs_carry"] = abs(float(values["forward_trace"]) / float(values["forward"]) - 1.0)
    out["max_rel_grad_difference_vs_forward_mode"] = {
        k: float(jnp.max(jnp.abs(values[k][1] - g_ref)) / jnp.max(jnp.abs(g_ref))) for k in METHODS if k.startswith("reverse")}
    out["load"] = os.getloadavg()[0]
    return out


def why(n_params: int, trials: int, n_steps: int, tol: float, repeats: int) -> dict[str, Any]:
    """The reverse sweep taken apart (no checkpoint, carry metric): linearize, its linear map, its transpose."""
    import jax
    import jax.numpy as jnp

    obj = L.build(L.layout(n_params), trials, n_steps, tol, metric="carry")
    f = lambda th: obj(th, "none")[0]  # noqa: E731
    theta = jnp.zeros((n_params,))
    lin = jax.jit(lambda th: jax.linearize(f, th))
    y, f_jvp = lin(theta)
    fns = {"forward": jax.jit(f), "linearize": lin, "linear_map": jax.jit(lambda fj, t: fj(t)),
           "transpose": jax.jit(lambda fj, ct: jax.linear_transpose(fj, theta)(ct)),
           "value_and_grad": jax.jit(jax.value_and_grad(f))}
    args = {"forward": (theta,), "linearize": (theta,), "linear_map": (f_jvp, theta), "transpose": (f_jvp, y),
            "value_and_grad": (theta,)}
    best, _, _ = _best(fns, args, repeats)
    leaves = jax.tree.leaves(f_jvp)
    return {"parameters": n_params, "ratio_to_forward": {k: v / best["forward"] for k, v in best.items()},
            "ns_per_trial_step": {k: v / (trials * n_steps) * 1e9 for k, v in best.items()},
            "residual_arrays": len(leaves),
            "residuals_per_trial_step": sum(int(x.size) for x in leaves) / (trials * n_steps), "load": os.getloadavg()[0]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=64)
    ap.add_argument("--steps", type=int, default=2400, help="servo periods per trial (8 kHz; the move is 1232)")
    ap.add_argument("--segment", type=int, default=48, help="steps per checkpointed segment (must divide --steps)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--why", type=int, default=10, help="take the reverse sweep apart at this many parameters (0: not)")
    ap.add_argument("--params", default="1,3,10,30")
    ap.add_argument("--tolerance-nm", type=float, default=10.0)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "tune_gradient_cost.json"))
    args = ap.parse_args(argv)
    if args.steps % args.segment:
        ap.error(f"--segment {args.segment} must divide --steps {args.steps}")
    counts = [int(p) for p in args.params.split(",")]
    if any(not 1 <= p <= len(L.NAMES) for p in counts):
        ap.error(f"--params: counts between 1 and {len(L.NAMES)} expected, got {args.params}")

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
        parts = why(args.why, args.trials, args.steps, args.tolerance_nm * 1e-9, args.repeats) if args.why else None
        if parts:
            print("why (P=%d): " % args.why + "  ".join(f"{k} {v:5.2f}x" for k, v in parts["ratio_to_forward"].items())
                  + f"  residuals/trial-step {parts['residuals_per_trial_step']:.1f}", flush=True)
    dev = jax.devices()[0]
    doc = {"date": _dt.date.today().isoformat(), "host": platform.node(), "cpu_count": os.cpu_count(),
           "backend": dev.platform, "device": str(getattr(dev, "device_kind", dev.platform)), "jax": jax.__version__,
           "trials": args.trials, "steps": args.steps, "substeps": L.SUBSTEPS, "segment": args.segment,
           "repeats": args.repeats, "tolerance_nm": args.tolerance_nm, "target_ratio": 4.0,
           "rows": rows, "why": parts, "seconds": time.perf_counter() - t0}
    write_json_atomic(args.out, doc)
    print(f"wrote {args.out} ({doc['seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
