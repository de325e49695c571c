"""``niasa montecarlo``: PID vs PID + NIASA over many seeded move-and-settle trials."""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from pathlib import Path
from typing import Any

from ..errors import NiasaError
from .argtypes import positive_int as _positive_int
from .argtypes import tolerances_nm as _tolerances

CONTROLLER_SETS = {"pid": ["pid"], "niasa": ["niasa"], "pi_tau": ["pi_tau"], "both": ["pid", "niasa"],
                   "all": ["pid", "pi_tau", "niasa"]}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--trials", type=_positive_int, default=2000, help="number of trials (default 2000)")
    p.add_argument("--seed", type=int, default=0, help="seed; trial i draws from fold_in(key(seed), i) (default 0)")
    p.add_argument("--controller", choices=sorted(CONTROLLER_SETS), default="both",
                   help="pid, niasa, pi_tau, both (pid + niasa, default) or all three")
    p.add_argument("--tolerances-nm", type=_tolerances, default=None, help="settling bands in nm, e.g. 3,5,10,20,50,100")
    p.add_argument("--config", type=Path, default=None, help="TOML file overriding the defaults (see README)")
    p.add_argument("--nominal", type=Path, default=None,
                   help="nominal.json from `niasa identify`: sets the controller's sigma_hat and F_C_hat")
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


def read_nominal(path: Path) -> dict[str, float]:
    """σ̂ and F̂_C from a nominal.json written by ``niasa identify``; refuses unusable fits."""
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise NiasaError(f"nominal file '{path}' not found; create it with `niasa identify LOG.mcap --out {path}`") from None
    except json.JSONDecodeError as exc:
        raise NiasaError(f"nominal file '{path}' is not valid JSON: {exc}") from None
    nom = data.get("nominal") if isinstance(data, dict) else None
    if not isinstance(nom, dict):
        raise NiasaError(f"nominal file '{path}' has no 'nominal' block; expected the output of `niasa identify`")
    if not nom.get("usable", False):
        raise NiasaError(f"nominal file '{path}' is marked not usable ({nom.get('reason', 'no reason given')}); "
                         "fix the fit or set controller.sigma_hat_N_per_m / f_c_hat_N in a --config file")
    out = {}
    for key in ("sigma_hat_N_per_m", "f_c_hat_N"):
        v = nom.get(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (v > 0 and math.isfinite(v)):
            raise NiasaError(f"nominal file '{path}': field 'nominal.{key}' must be a positive number, got {v!r}")
        out[key] = float(v)
    return out


def _fmt(v: float | None, nd: int = 1) -> str:
    return "  -  " if v is None else f"{v:.{nd}f}"


def rate_text(res: dict[str, Any]) -> str:
    rate = res["trial_steps_per_s"]
    if res["chunks"]["reused"]:
        return "all read back from the checkpoint" if rate is None else f"{rate / 1e6:.1f} M trial-steps/s on the computed chunks"
    return f"{rate / 1e6:.1f} M trial-steps/s"


def print_table(summary: dict[str, dict[str, dict[str, Any]]], reductions: dict[str, dict[str, float | None]], file=sys.stdout) -> None:
    ctrls = list(summary)
    tols = list(next(iter(summary.values())))
    head = f"{'tol [nm]':>8} | " + " | ".join(f"{c + ' mean±std [ms] (settled)':>34}" for c in ctrls)
    red_cols = list(reductions)
    head += "".join(f" | {name:>14}" for name in red_cols)
    print(head, file=file)
    print("-" * len(head), file=file)
    for t in tols:
        row = f"{t:>8} | "
        cells = []
        for c in ctrls:
            s = summary[c][t]
            cells.append(f"{_fmt(s['mean_ms']):>9} ± {_fmt(s['std_ms']):<7} ({100 * (s['settled_fraction'] or 0):5.1f}%)".rjust(34))
        row += " | ".join(cells)
        for name in red_cols:
            r = reductions[name][t]
            row += f" | {('  -' if r is None else f'{r:6.1f} %'):>14}"
        print(row, file=file)


def _distributed_setup(args: argparse.Namespace) -> tuple[int, int]:
    """(num_processes, process_id); starts ``jax.distributed`` for a --coordinator run.

    Must run before JAX touches a device.  On CPU the cross-process collectives go over Gloo, on the
    network that reaches the coordinator or ``--collectives-interface`` (:mod:`niasa_jax.distributed`).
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
    from ..distributed import initialize

    initialize(args.coordinator, args.num_processes, args.process_id, interface=args.collectives_interface)
    return args.num_processes, args.process_id


def run(args: argparse.Namespace) -> int:
    from .. import config as config_mod
    from ..io_utils import write_json_atomic
    from ..montecarlo import reduction_pct
    from ..progress import Progress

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
    cfg = config_mod.load_config(args.config, overrides)
    controllers = CONTROLLER_SETS[args.controller]
    # Fail on unwritable outputs before spending the compute.
    for p in (args.out, args.plot, args.trace_plot):
        if p is not None and p.parent != Path("") and p.parent.exists() and not p.parent.is_dir():
            raise NiasaError(f"output path '{p}': '{p.parent}' is not a directory")

    nproc, pid = _distributed_setup(args)
    import jax

    from ..fleet import gather_compact, run_compact, split_indices, summarize_compact

    if args.checkpoint is not None and args.checkpoint.exists() and not args.checkpoint.is_dir():
        raise NiasaError(f"checkpoint path '{args.checkpoint}' exists and is not a directory")
    indices = split_indices(args.trials, nproc, pid)
    checkpoint = args.checkpoint
    if checkpoint is not None and nproc > 1:
        checkpoint = checkpoint / f"process-{pid}-of-{nproc}"
    t_start = time.perf_counter()
    show = not args.quiet and pid == 0
    with Progress(len(indices) * len(controllers), "trials", enabled=None if show else False) as bar:
        res = run_compact(cfg, controllers, args.trials, args.seed, indices=indices, progress=bar.update,
                          checkpoint=checkpoint, per_trial=args.per_trial,
                          layout_extra={"num_processes": nproc, "process_id": pid})
    compact = res["compact"]
    if nproc > 1:
        compact = gather_compact(compact, args.trials, nproc)
    if args.checkpoint is not None and not args.quiet:
        ch = res["chunks"]
        print(f"checkpoint {checkpoint}: {ch['reused']} chunk(s) read back, {ch['computed']} computed", file=sys.stderr)
    if pid != 0:
        return 0
    if not res["chunks"]["reused"]:  # (a resumed run keeps run_compact's rate of the chunks it computed)
        res["trial_steps_per_s"] = (args.trials * res["n_steps"] * len(controllers) / (time.perf_counter() - t_start))
    summary = {c: summarize_compact(compact[c], res["tolerances_nm"]) for c in controllers}
    reductions: dict[str, dict[str, float | None]] = {}
    if "pid" in controllers and "niasa" in controllers:
        reductions["reduction_pct"] = reduction_pct(summary["pid"], summary["niasa"])
    if "pi_tau" in controllers and "niasa" in controllers:
        reductions["reduction_pct_vs_pi_tau"] = reduction_pct(summary["pi_tau"], summary["niasa"])
    seconds = time.perf_counter() - t_start
    if not args.quiet:
        n_steps = res["n_steps"]
        print(f"{args.trials} trials x {len(controllers)} controllers, {n_steps} servo periods each "
              f"({cfg['sim']['record_s'] * 1e3:.0f} ms at {cfg['sim']['servo_rate_hz']:.0f} Hz), seed {args.seed}, "
              f"{cfg['sim']['precision']}; {seconds:.1f} s, {rate_text(res)} "
              f"on {jax.local_device_count()} {jax.default_backend()} device(s)")
        print_table(summary, {k.replace("reduction_pct", "reduction").replace("_vs_", " vs "): v for k, v in reductions.items()})
        if any(s["settled_fraction"] < 1 for c in summary for s in summary[c].values()):
            print("note: means and std are over settled trials; see settled fraction (unsettled = not inside the band "
                  "at the end of the record)")
    cfg_out = json.loads(json.dumps(cfg))
    cfg_out["controller"]["ki_resolved_N_per_m_s"] = config_mod.resolved_ki(cfg)
    result: dict[str, Any] = {
        "trials": args.trials,
        "seed": args.seed,
        "config": cfg_out,
        "controllers": summary,
        **reductions,
        "seconds": seconds,
        "trial_steps_per_s": res["trial_steps_per_s"],
        "devices": {"count": jax.local_device_count(), "backend": jax.default_backend()},
        "host": platform.node(),
    }
    if nproc > 1:
        result["processes"] = {"count": nproc, "devices_total": jax.device_count()}
    if args.checkpoint is not None:
        result["checkpoint"] = {"dir": str(args.checkpoint), **res["chunks"]}
    if args.per_trial is not None:
        result["per_trial"] = str(args.per_trial)
    if nominal is not None:
        result["nominal"] = {"file": str(args.nominal), **nominal}
    if args.out is not None:
        write_json_atomic(args.out, result)
        if not args.quiet:
            print(f"wrote {args.out}")
    if args.plot is not None:
        from ..plots import settling_figure

        settling_figure(summary, str(args.plot), title=f"{args.trials} simulated 5 mm moves, seed {args.seed}")
        if not args.quiet:
            print(f"wrote {args.plot}")
    if args.trace_plot is not None:
        from ..montecarlo import trace_trials
        from ..plots import traces_figure

        idx = list(range(min(args.traces, args.trials)))
        traces = {c: trace_trials(cfg, c, args.seed, idx) for c in controllers}
        traces_figure(traces, idx, float(min(res["tolerances_nm"])), str(args.trace_plot))
        if not args.quiet:
            print(f"wrote {args.trace_plot}")
    return 0
