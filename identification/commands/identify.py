"""``niasa identify``: fit σ, F_C (and m, b, offset) to MCAP stage logs; write the nominal model.

Example::

    niasa identify data/emps.mcap --out emps-nominal.json
    niasa identify a.mcap b.mcap --pooled --out nominal.json --fit sigma,f_c,offset --mass 1.8

Each log is fitted in one batched (vmapped) computation; ``--pooled`` also fits one model to all
of them.  The JSON (atomic write) has one block per log, the pooled block, and the ``nominal``
block read by ``niasa montecarlo --nominal``; a report figure goes beside it.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from niasa_jax.errors import NiasaError

from niasa_jax.commands.argtypes import positive_int as _positive_int

PARAMS = ("sigma", "f_c", "mass", "viscous", "offset")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from identification.logs import add_mapping_arguments

    parser.add_argument("logs", nargs="+", metavar="LOG.mcap", help="stage log(s) to fit")
    parser.add_argument("--out", default="nominal.json", help="output JSON (default %(default)s)")
    parser.add_argument("--plot", default=None, metavar="FILE.png", help="report figure (default: beside --out, .png)")
    parser.add_argument("--no-plot", action="store_true", help="do not draw the report figure")
    parser.add_argument("--fit", default=",".join(PARAMS), help="comma-separated parameters to fit (default %(default)s)")
    for name, unit in (("sigma", "N/m"), ("f-c", "N"), ("mass", "kg"), ("viscous", "N*s/m"), ("offset", "N")):
        parser.add_argument(f"--{name}", type=float, default=None, metavar=unit.upper().replace("*", "").replace("/", "_"),
                            help=f"fix {name.replace('-', '_')} to this value [{unit}] instead of fitting it")
    parser.add_argument("--pooled", action="store_true", help="also fit one shared model to all logs (used as the nominal)")
    parser.add_argument("--starts", type=_positive_int, default=3, help="starts per log, sigma spread x4 around the guess (default %(default)s)")
    parser.add_argument("--max-iter", type=int, default=200, help="L-BFGS iterations at most (default %(default)s)")
    parser.add_argument("--adam-steps", type=int, default=150, help="Adam steps before L-BFGS (default %(default)s)")
    parser.add_argument("--cutoff-hz", type=float, default=None, help="low-pass cutoff for velocity/acceleration [Hz] (default 0.1 x sample rate)")
    parser.add_argument("--drive", choices=("smooth", "play", "smooth_play", "raw"), default="smooth",
                        help="position that drives the Dahl state: low-passed (default), play operator on the encoder, both, or raw")
    parser.add_argument("--play-counts", type=float, default=1.0, help="play-operator half-width in encoder counts for --drive play/smooth_play (default %(default)s)")
    parser.add_argument("--decimate", type=_positive_int, default=1, help="keep every k-th sample after filtering (default 1: all)")
    parser.add_argument("--quiet", action="store_true", help="no progress line")
    add_mapping_arguments(parser)


def _fixed(args) -> tuple[tuple[str, float], ...]:
    out = []
    for name, attr in (("sigma", "sigma"), ("f_c", "f_c"), ("mass", "mass"), ("viscous", "viscous"), ("offset", "offset")):
        v = getattr(args, attr, None)
        if v is not None:
            out.append((name, float(v)))
    return tuple(out)


def prepare_log(log, *, cutoff_hz=None, play_counts=1.0, decimate=1, drive="smooth"):
    """StageLog -> Prepared (filter at full rate, then optional decimation)."""
    from identification.logs import encoder_quantum
    from identification.model import Prepared, Trajectory, branches, prepare

    q = encoder_quantum(log.position, log.metadata)
    prep = prepare(log.t, log.position, log.force, segments=log.segments, sample_rate_hz=log.sample_rate_hz,
                   cutoff_hz=cutoff_hz, quantum_m=q, play_counts=play_counts, drive=drive)
    if decimate > 1:
        k = int(decimate)
        drive = prep.drive[::k]
        tr = prep.traj
        # weight: a kept sample is usable only if its whole k-window is (no gap or edge inside)
        n = (tr.weight.size // k) * k
        wk = tr.weight[:n].reshape(-1, k).min(axis=1) if n else np.zeros(0)
        w = np.zeros(drive.size)
        w[: wk.size] = wk
        traj = Trajectory(*branches(drive), velocity=tr.velocity[::k], acceleration=tr.acceleration[::k],
                          force=tr.force[::k], weight=w)
        prep = Prepared(traj=traj, t=prep.t[::k], position=prep.position[::k], drive=drive,
                        sample_rate_hz=prep.sample_rate_hz / k, quantum_m=prep.quantum_m, cutoff_hz=prep.cutoff_hz)
    return prep


def _fmt(entry: dict) -> str:
    v = entry["value"]
    ci = entry.get("ci95")
    if entry.get("fixed"):
        return f"{v:12.5g}  (fixed)"
    if ci:
        return f"{v:12.5g}  [{ci[0]:.4g}, {ci[1]:.4g}]"
    return f"{v:12.5g}  [no interval]"


def print_table(label: str, entry: dict, file=None) -> None:
    file = file or sys.stdout
    fit = entry["fit"]
    print(f"\n{label}", file=file)
    print(f"  rms force error {fit['rmse_N']:.4g} N ({fit['relative_error']:.3%}), {fit['iterations']} L-BFGS iterations, "
          f"{'converged' if fit['converged'] else 'NOT converged'}, {fit['seconds']:.1f} s", file=file)
    print(f"  {'parameter':<13}{'value':>12}  {'95% interval':<28}{'unit':<8}identified", file=file)
    for name, e in entry["parameters"].items():
        s = _fmt(e)
        val, rest = s[:12], s[12:].strip()
        ident = "fixed" if e.get("fixed") else ("yes" if e["identified"] else "NO: " + e.get("reason", ""))
        print(f"  {name:<13}{val}  {rest:<28}{e['unit']:<8}{ident}", file=file)


def run(args: argparse.Namespace) -> int:
    from identification.fit import FitOptions, fit_logs, fit_pooled, validate_options
    from identification.logs import load_log, mapping_from_args
    from identification.report import analyse, fit_block, log_summary, nominal_block, plot_report
    from niasa_jax.io_utils import write_json_atomic

    fit_names = tuple(s.strip() for s in args.fit.split(",") if s.strip())
    fit_names = tuple("f_c" if n in ("fc", "f-c") else "offset" if n == "force_offset" else n for n in fit_names)
    opts = FitOptions(fit=fit_names, fixed=_fixed(args), starts=args.starts, max_iter=args.max_iter,
                      adam_steps=args.adam_steps, verbose=not args.quiet)
    validate_options(opts)
    if args.cutoff_hz is not None and not args.cutoff_hz > 0:
        raise NiasaError(f"--cutoff-hz must be > 0, got {args.cutoff_hz}")
    if not args.play_counts >= 0:
        raise NiasaError(f"--play-counts must be >= 0, got {args.play_counts}")
    mapping = mapping_from_args(args)
    logs, preps, infos = [], [], []
    for path in args.logs:
        if not os.path.exists(path):
            raise NiasaError(f"{path}: no such file")
        log = load_log(path, **mapping)
        for note in log.warnings:  # e.g. "unfinished log: ..." (printed even with --quiet)
            print(f"warning: {path}: {note}", file=sys.stderr)
        prep = prepare_log(log, cutoff_hz=args.cutoff_hz, play_counts=args.play_counts, decimate=args.decimate, drive=args.drive)
        logs.append(log)
        preps.append(prep)
        infos.append({"path": path, "segments": len(log.segments), "gaps": len(log.gaps)})
        if not args.quiet:
            print(f"loaded {path}: {log.t.size} samples, {log.sample_rate_hz:g} Hz, {len(log.segments)} segment(s)", file=sys.stderr)

    t0 = time.perf_counter()
    results = fit_logs(preps, opts)
    entries = []
    for prep, res, info in zip(preps, results, infos):
        a = analyse(prep, res, opts)
        entries.append({"parameters": a["parameters"], "fit": fit_block(res, opts), "log": log_summary(info, prep),
                        "diagnostics": a["diagnostics"]})
    pooled = None
    if args.pooled and len(preps) > 1:
        from identification.model import Prepared, Trajectory, branches

        pres = fit_pooled(preps, opts)
        # curvature of the pooled fit on the concatenated logs: the filter edges at each junction
        # have zero weight and the jump between logs saturates the Dahl state, which the pooled loss
        # (each log from F = 0) forgets at its first gross move: an approximation for the interval only
        drive = np.concatenate([p.drive for p in preps])
        cat_fields = {f: np.concatenate([getattr(p.traj, f) for p in preps]) for f in ("velocity", "acceleration", "force", "weight")}
        cat = Prepared(
            traj=Trajectory(*branches(drive), **cat_fields),
            t=np.concatenate([p.t for p in preps]), position=np.concatenate([p.position for p in preps]),
            drive=drive, sample_rate_hz=preps[0].sample_rate_hz,
            quantum_m=min(p.quantum_m for p in preps), cutoff_hz=preps[0].cutoff_hz)
        a = analyse(cat, pres, opts)
        pooled = {"parameters": a["parameters"], "fit": fit_block(pres, opts),
                  "log": {"paths": list(args.logs), "samples": int(cat.position.size), "logs": len(preps)}, "diagnostics": a["diagnostics"]}
    elif args.pooled:
        pooled = None  # one log: the pooled fit is the fit
    seconds = time.perf_counter() - t0

    if len(entries) == 1:
        doc = dict(entries[0])
        doc["nominal"] = nominal_block(entries[0])
    else:
        doc = {"logs": entries}
        if pooled is not None:
            doc["pooled"] = pooled
        doc["nominal"] = nominal_block(pooled, several=True)
    doc["options"] = {"fit": list(opts.fit), "fixed": dict(opts.fixed), "starts": opts.starts, "max_iter": opts.max_iter,
                      "adam_steps": opts.adam_steps, "cutoff_hz": args.cutoff_hz, "drive": args.drive, "play_counts": args.play_counts,
                      "decimate": args.decimate, "total_seconds": seconds}

    for path, e in zip(args.logs, entries):
        print_table(path, e)
    if pooled is not None:
        print_table(f"pooled ({len(entries)} logs)", pooled)
    nb = doc["nominal"]
    print(f"\nnominal: {'usable' if nb['usable'] else 'NOT usable'} - {nb['reason']}")
    write_json_atomic(args.out, _clean(doc))
    print(f"wrote {args.out}")
    if not args.no_plot:
        plot = args.plot or str(Path(args.out).with_suffix(".png"))
        items = [(Path(pth).name, p, r.params) for pth, p, r in zip(args.logs, preps, results)]
        plot_report(plot, items)
        print(f"wrote {plot}")
    return 0


def _clean(obj):
    """JSON-safe: NumPy scalars -> Python, non-finite floats -> None."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj
