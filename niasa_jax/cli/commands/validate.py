"""``niasa validate LOG --nominal nominal.json``: replay a log through the identified plant and compare.

Closed loop (default): the logged command through the plant with the log's controller
(``--controller CONFIG.toml``, or the log's ``controller`` metadata); ``--open-loop``: the logged force
into the plant.  ``--compare OTHER.json`` (or ``published``: the log's published least-squares
parameters) replays a second parameter set in the same run.  Writes ``DIR/validate.json`` and
``DIR/validate.png`` (identification/validate.py).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from niasa_jax.cli.argtypes import positive_int as _positive_int
from niasa_jax.cli.argtypes import tolerances_nm as _tolerances


def add_arguments(p: argparse.ArgumentParser) -> None:
    from niasa_jax.cli.log_options import add_mapping_arguments

    p.add_argument("log", metavar="LOG.mcap", help="the stage log to replay")
    p.add_argument("--nominal", type=Path, required=True, metavar="NOMINAL.json",
                   help="the identified plant: output of `niasa identify` (a multi-log file: its pooled fit)")
    p.add_argument("--controller", type=Path, default=None, metavar="CONFIG.toml",
                   help="the log's controller: a [controller] table with kind = pid | niasa | position_velocity and its gains "
                        "(see data/emps-controller.toml); default: the log's 'controller' metadata")
    p.add_argument("--open-loop", action="store_true", help="drive the plant with the logged force instead of the closed loop")
    p.add_argument("--compare", default=None, metavar="OTHER.json|published",
                   help="a second parameter set replayed beside it: another identify output, or 'published' "
                        "(the published least-squares parameters in the log's stage metadata, as data/emps.mcap carries)")
    p.add_argument("--tolerances-nm", type=_tolerances, default=None, help="settling bands in nm (default 10,20,50,100)")
    p.add_argument("--substeps", type=_positive_int, default=None,
                   help="plant substeps per servo period (default: enough for omega_max*h <= 0.1, at least 8)")
    p.add_argument("--force-timing", choices=["zoh", "sampled"], default=None,
                   help="open loop: how the logged force relates to the plant's (default: the log's stage.force_timing, else zoh)")
    p.add_argument("--out", type=Path, default=Path("validate-out"), help="output directory (default validate-out)")
    p.add_argument("--no-plot", action="store_true", help="no figure")
    add_mapping_arguments(p)


def _longest_segment(log):
    """The log itself, or its longest gap-free segment (a replay needs a contiguous record)."""
    import dataclasses

    if len(log.segments) <= 1:
        return log, None
    a, b = max(log.segments, key=lambda s: s[1] - s[0])
    cut = dataclasses.replace(log, t=log.t[a:b] - log.t[a], position=log.position[a:b], force=log.force[a:b],
                              command=None if log.command is None else log.command[a:b], segments=((0, b - a),), gaps=())
    return cut, {"start_index": a, "stop_index": b}


def run(args: argparse.Namespace) -> int:
    from identification.mcap import encoder_quantum, load_log
    from niasa_jax.cli.log_options import mapping_from_args
    from identification.validate import (DEFAULT_TOLERANCES_NM, controller_from_log, plot, published_plant, read_controller,
                                         validate)
    from niasa_jax.errors import NiasaError
    from niasa_jax.io_utils import write_json_atomic
    from niasa_jax.cli.outputs import check_dir
    from niasa_jax.config.plant import read_plant

    check_dir("--out", args.out)
    plant = read_plant(str(args.nominal))
    log = load_log(args.log, **mapping_from_args(args))
    for note in log.warnings:
        print(f"warning: {args.log}: {note}", file=sys.stderr)
    log, segment = _longest_segment(log)
    if segment is not None:
        print(f"note: {args.log} has gaps; replaying its longest segment, samples {segment['start_index']}..{segment['stop_index']}",
              file=sys.stderr)
    controller = None
    if not args.open_loop:
        controller = read_controller(args.controller) if args.controller is not None else controller_from_log(log.metadata, args.log)
    compare, compare_label = None, None
    if args.compare == "published":
        compare, compare_label = published_plant(log.metadata, args.log, float(encoder_quantum(log.position, log.metadata))), "published"
    elif args.compare is not None:
        if not Path(args.compare).exists():
            raise NiasaError(f"--compare: '{args.compare}' is neither 'published' nor an existing identify output")
        compare, compare_label = read_plant(args.compare), Path(args.compare).name
    tols = args.tolerances_nm or list(DEFAULT_TOLERANCES_NM)
    doc, reps = validate(log, plant, controller, open_loop=args.open_loop, compare=compare, tolerances_nm=tols,
                         substeps=args.substeps, force_timing=args.force_timing)
    doc["nominal_file"] = str(args.nominal)
    if segment is not None:
        doc["segment"] = segment
    if compare is not None:
        doc["compare"]["label"] = compare_label

    rows: list[tuple] = [(Path(args.nominal).name, doc["errors"], doc.get("settling"))]  # (label, errors, settling)
    if compare is not None:
        rows.append((compare_label, doc["compare"]["errors"], doc["compare"].get("settling")))
    print(f"{args.log}: {doc['mode'].replace('_', ' ')} replay, {doc['samples']} samples at {doc['sample_rate_hz']:g} Hz, "
          f"{doc['substeps']} plant substeps per period")
    print(f"{'parameters':<24} {'position':>9} {'velocity':>9} {'force':>9} {'pos RMS':>12}")
    print(f"{'':<24} {'rel. err':>9} {'rel. err':>9} {'rel. err':>9} {'[counts]':>12}")
    pct = lambda v: "    -" if v is None else f"{100 * v:.4g}%"  # noqa: E731
    for label, e, _ in rows:
        rms = "-" if e["position_rms_counts"] is None else f"{e['position_rms_counts']:.3g}"
        print(f"{label[:24]:<24} {pct(e['position_rel']):>9} {pct(e['velocity_rel']):>9} {pct(e['force_rel']):>9} {rms:>12}")
    st = doc.get("settling")
    if st and st["moves"]:
        print(f"settling after each move's command end (mean over moves settled in both; {len(st['moves'])} moves):")
        for label, _, s in rows:
            cells = []
            for t in st["summary"]:
                m = s["summary"][t]
                if m["mean_logged_ms"] is None or m["mean_rel_diff"] is None:
                    cells.append(f"±{t} nm: -")
                else:
                    cells.append(f"±{t} nm: logged {m['mean_logged_ms']:.2f} ms, sim {m['mean_simulated_ms']:.2f} ms "
                                 f"({100 * m['mean_rel_diff']:+.1f} %, {m['settled_both']}/{m['moves']})")
            print(f"  {label[:22]:<22} " + "; ".join(cells))
    args.out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(args.out / "validate.json", doc)
    print(f"wrote {args.out / 'validate.json'}")
    if not args.no_plot:
        plot(args.out / "validate.png", log, reps, [r[0] for r in rows])
        print(f"wrote {args.out / 'validate.png'}")
    return 0
