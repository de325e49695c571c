"""``niasa montecarlo``: PID vs PID + NIASA over many seeded move-and-settle trials."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

from ...engine.runner import CONTROLLER_SETS, check_until_ci
from ...errors import NiasaError
from ..argtypes import positive_int as _positive_int
from ..argtypes import positive_number as _positive_number
from ..argtypes import tolerances_nm as _tolerances

DEFAULT_TRIALS = 2000
DEFAULT_MAX_TRIALS_UNTIL_CI = 1_000_000


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--trials", type=_positive_int, default=None,
                   help=f"number of trials (default {DEFAULT_TRIALS}; with --until-ci the most to run, default "
                        f"{DEFAULT_MAX_TRIALS_UNTIL_CI:,})")
    p.add_argument("--until-ci", type=_positive_number, default=None, metavar="PCT",
                   help="add chunks of trials until every reduction's 95 %% interval has a half-width below PCT "
                        "percentage points (the result equals a fixed study of that many trials)")
    p.add_argument("--seed", type=int, default=0, help="seed; trial i draws from fold_in(key(seed), i) (default 0)")
    p.add_argument("--controller", choices=sorted(CONTROLLER_SETS), default="both",
                   help="pid, niasa, pi_tau, both (pid + niasa, default) or all three")
    p.add_argument("--tolerances-nm", type=_tolerances, default=None, help="settling bands in nm, e.g. 3,5,10,20,50,100")
    p.add_argument("--config", type=Path, default=None, help="TOML file overriding the defaults (see README)")
    p.add_argument("--nominal", type=Path, default=None,
                   help="nominal.json from `niasa identify`: sets the controller's sigma_hat and F_C_hat")
    p.add_argument("--plant", type=Path, nargs="+", default=None, metavar="NOMINAL.json",
                   help="simulate the identified plant(s) of `niasa identify` output(s): friction model, mass and viscous "
                        "term replace the study's stage; several files (or a multi-log file) define a fleet distribution")
    p.add_argument("--plant-spread", choices=["ci", "none"], default="ci",
                   help="ci (default): each trial draws the plant from normals matching the 95 %% intervals; none: point values")
    p.add_argument("--pooled", action="store_true",
                   help="with --plant: take a multi-log file's pooled fit (`identify --pooled`) instead of a fleet over its per-log fits")
    p.add_argument("--out", type=Path, default=None, help="write results JSON here (atomically)")
    p.add_argument("--plot", type=Path, default=None, help="write the Fig. 10-style settling plot here (.png/.pdf/.svg)")
    p.add_argument("--trace-plot", type=Path, default=None,
                   help="also simulate full traces of the first --traces trials and plot their settling errors here")
    p.add_argument("--traces", type=_positive_int, default=4, help="trials traced for --trace-plot (default 4)")
    p.add_argument("--chunk-size", type=_positive_int, default=None, help="trials per compiled chunk (memory/speed only)")
    p.add_argument("--precision", choices=["float64", "float32"], default=None, help="simulation precision")
    p.add_argument("--quiet", action="store_true", help="no progress bar or table")
    g = p.add_argument_group("fleet runs (docs/fleet.md)")
    g.add_argument("--checkpoint", type=Path, default=None, metavar="DIR",
                   help="write each finished chunk here; a rerun with the same arguments computes only the missing chunks")
    g.add_argument("--per-trial", type=Path, default=None, metavar="DIR",
                   help="stream every per-trial field to DIR/<controller>-<first index>.npz, one file per chunk")
    g.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="jax.distributed coordinator (process 0's address): run one process per host")
    g.add_argument("--num-processes", type=_positive_int, default=None, help="processes in a --coordinator run")
    g.add_argument("--process-id", type=int, default=None, help="this process's id, 0 .. num-processes-1 (0 writes the outputs)")
    g.add_argument("--collectives-interface", default=None, metavar="NAME",
                   help="network interface the cross-process collectives use (default: the one on the route to --coordinator)")


def _fmt(v: float | None, nd: int = 1) -> str:
    return "  -  " if v is None else f"{v:.{nd}f}"


def rate_text(info: dict[str, Any]) -> str:
    """The simulation rate in words (over the run without compilation; computed chunks only)."""
    rate = info["trial_steps_per_s"]
    if info["chunks"]["reused"]:
        text = "all read back from the checkpoint" if rate is None else f"{rate / 1e6:.1f} M trial-steps/s on the computed chunks"
    else:
        text = f"{rate / 1e6:.1f} M trial-steps/s"
    return f"{text} (compile {info['compile_seconds']:.1f} s, run {info['run_seconds']:.1f} s)"


def print_table(summary: dict[str, dict[str, dict[str, Any]]], reductions: dict[str, dict[str, Any]], file=sys.stdout) -> None:
    """Per band and controller mean ± standard error, std and settled fraction; each reduction with its 95 % interval."""
    ctrls = list(summary)
    tols = list(next(iter(summary.values())))
    red_cols = [k for k in reductions if k.startswith("reduction_pct")]
    head = f"{'tol [nm]':>8} | " + " | ".join(f"{c + ' mean±se, std [ms] (settled)':>36}" for c in ctrls)
    head += "".join(f" | {k.replace('reduction_pct', 'reduction').replace('_vs_', ' vs ') + ' [95% CI]':>26}" for k in red_cols)
    print(head, file=file)
    print("-" * len(head), file=file)
    for t in tols:
        cells = []
        for c in ctrls:
            s = summary[c][t]
            cells.append(f"{_fmt(s['mean_ms']):>7} ±{_fmt(s['mean_se_ms']):<5} {_fmt(s['std_ms']):>6} "
                         f"({100 * (s['settled_fraction'] or 0):5.1f}%)".rjust(36))
        row = f"{t:>8} | " + " | ".join(cells)
        for k in red_cols:
            r, ci = reductions[k][t], reductions.get(k.replace("reduction_pct", "reduction_ci95_pct"), {}).get(t)
            text = "  -" if r is None else f"{r:5.1f} %" + ("" if ci is None else f" [{ci[0]:5.1f}, {ci[1]:5.1f}]")
            row += f" | {text:>26}"
        print(row, file=file)


def _distributed_setup(args: argparse.Namespace) -> tuple[int, int]:
    """(num_processes, process_id); starts ``jax.distributed`` for a --coordinator run.

    Must run before JAX touches a device.  On CPU the cross-process collectives go over Gloo, on the
    network that reaches the coordinator or ``--collectives-interface`` (:mod:`niasa_jax.engine.distributed`).
    """
    given = [args.coordinator is not None, args.num_processes is not None, args.process_id is not None]
    if not any(given):
        return 1, 0
    if not all(given):
        raise NiasaError("--coordinator, --num-processes and --process-id go together (see docs/fleet.md)")
    if not (0 <= args.process_id < args.num_processes):
        raise NiasaError(f"--process-id must be in 0..{args.num_processes - 1}, got {args.process_id}")
    if args.num_processes == 1:
        return 1, 0
    from ...engine.distributed import initialize

    initialize(args.coordinator, args.num_processes, args.process_id, interface=args.collectives_interface)
    return args.num_processes, args.process_id


def run(args: argparse.Namespace) -> int:
    t_cmd = time.perf_counter()
    from ... import config as config_mod
    from ...config.plant import read_nominal, with_plants
    from ...config.study import Study
    from ..outputs import check_dir, check_file, write_or_fallback

    overrides: dict[str, Any] = {"sim": {}, "controller": {}}
    if args.tolerances_nm is not None:
        overrides["sim"]["tolerances_nm"] = args.tolerances_nm
    if args.chunk_size is not None:
        overrides["sim"]["chunk_size"] = args.chunk_size
    if args.precision is not None:
        overrides["sim"]["precision"] = args.precision
    nominal = None
    if args.nominal is not None:
        nominal = read_nominal(args.nominal)
        overrides["controller"].update(nominal)
    study = Study.from_dict(config_mod.load_config(args.config, overrides))
    plant_info = None
    if args.plant is not None:
        study, plant_info = with_plants(study, args.plant, args.plant_spread, args.pooled)
    elif args.pooled:
        raise NiasaError("--pooled needs --plant")
    controllers = CONTROLLER_SETS[args.controller]
    trials = args.trials or (DEFAULT_MAX_TRIALS_UNTIL_CI if args.until_ci is not None else DEFAULT_TRIALS)
    check_until_ci(controllers, args.until_ci, 2 if args.coordinator is not None else 1)
    # Fail on unusable outputs before spending the compute (one line naming the option and the path).
    check_file("--out", args.out)
    check_file("--plot", args.plot, plot=True)
    check_file("--trace-plot", args.trace_plot, plot=True)
    check_dir("--per-trial", args.per_trial)
    check_dir("--checkpoint", args.checkpoint)

    nproc, pid = _distributed_setup(args)
    from ...engine.runner import montecarlo, trace
    from ...io_utils import write_json_atomic

    def note(msg: str) -> None:
        print(f"niasa: note: {msg}", file=sys.stderr)

    result = montecarlo(study, trials, args.seed, controllers, until_ci=args.until_ci, keep_trials=False,
                        checkpoint=args.checkpoint, per_trial=args.per_trial, progress=not args.quiet, note=note)
    info = result.info
    if args.checkpoint is not None and not args.quiet:
        ck = args.checkpoint / f"process-{pid}-of-{nproc}" if nproc > 1 else args.checkpoint
        print(f"checkpoint {ck}: {info['chunks']['reused']} chunk(s) read back, {info['chunks']['computed']} computed",
              file=sys.stderr)
    if pid != 0:
        return 0
    doc = result.to_json()
    if nominal is not None:
        doc["nominal"] = {"file": str(args.nominal), **nominal}
    if plant_info is not None:
        doc["plant"] = plant_info
    if not args.quiet:
        import jax

        sim = study.sim
        print(f"{result.trials} trials x {len(controllers)} controllers, {info['n_steps']} servo periods each "
              f"({sim.record_s * 1e3:.0f} ms at {sim.servo_rate_hz:.0f} Hz), seed {args.seed}, {sim.precision}; "
              f"{time.perf_counter() - t_cmd:.1f} s, {rate_text(info)} "
              f"on {jax.local_device_count()} {jax.default_backend()} device(s)")
        print_table(result.summary, result.reductions)
        if any(s["settled_fraction"] < 1 for c in result.summary for s in result.summary[c].values()):
            print("note: means and std are over settled trials; see settled fraction (unsettled = not inside the band "
                  "at the end of the record)")
        if "ci_method" in doc:
            print(f"95 % intervals: {doc['ci_method']}")
        u = info["until_ci"]
        if u is not None:
            worst = u["max_half_width_pct"]
            print(f"--until-ci {args.until_ci:g}: " + (f"reached after {result.trials} trials" if u["reached"] else
                  f"not reached within --trials {trials} (widest half-width " +
                  (f"{worst:.2f} points)" if worst is not None else "undefined: " + u.get("reason", "") + ")")))
    failures = list(info["output_errors"])
    if args.out is not None:
        doc["seconds"] = time.perf_counter() - t_cmd  # the whole command
        msg, fallback = write_or_fallback("--out", args.out, lambda p: write_json_atomic(p, doc), "montecarlo")
        if msg is not None:
            failures.append(msg)
            if fallback is None:  # nowhere to write: the result goes to stdout rather than nowhere
                print(json.dumps(doc, indent=2, allow_nan=False))
        elif not args.quiet:
            print(f"wrote {args.out}")
    if args.plot is not None:
        msg, _ = write_or_fallback("--plot", args.plot, result.plot, "settling")
        if msg is not None:
            failures.append(msg)
        elif not args.quiet:
            print(f"wrote {args.plot}")
    if args.trace_plot is not None:
        traces = trace(study, range(min(args.traces, result.trials)), args.seed, controllers)
        msg, _ = write_or_fallback("--trace-plot", args.trace_plot, traces.plot, "traces")
        if msg is not None:
            failures.append(msg)
        elif not args.quiet:
            print(f"wrote {args.trace_plot}")
    for msg in failures:
        print(f"niasa: error: {msg}", file=sys.stderr)
    return 2 if failures else 0
