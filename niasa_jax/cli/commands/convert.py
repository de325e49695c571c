"""``niasa convert FILE --out LOG.mcap``: a CSV, NumPy or MATLAB table of samples -> an MCAP stage log.

Example (the EMPS benchmark's CSV; ``tools/convert_emps.py`` adds the provenance)::

    niasa convert EMPS_train.csv --position qm --force vir --force-scale 35.15065 --command qg \\
        --time-column t --rate-hz 1000 --encoder-resolution auto --out emps.mcap

A thin layer over :func:`identification.convert.convert`: parse the options, convert, print one
line with what was written. Errors are one line (exit 2).
"""

from __future__ import annotations

import argparse


def _float(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``niasa convert``."""
    parser.add_argument("file", metavar="FILE", help="table of samples: .csv (.txt/.tsv/.dat), .npy, .npz or .mat (MATLAB v5-v7)")
    parser.add_argument("--out", required=True, metavar="LOG.mcap", help="output MCAP stage log (written to a temporary file, then renamed)")
    g = parser.add_argument_group("columns (CSV header names, .npz/.mat variable names; NAME[k] is column k of a 2-D variable)")
    g.add_argument("--position", default="position", metavar="NAME", help="encoder position column (default %(default)s)")
    g.add_argument("--force", default="force", metavar="NAME", help="motor force column, or current/voltage with --force-scale (default %(default)s)")
    # dest: the CLI's subcommand is args.command
    g.add_argument("--command", dest="command_column", default=None, metavar="NAME",
                   help="commanded position column; 'none' for none (default: a column named 'command' if there is one)")
    g.add_argument("--time-column", default=None, metavar="NAME", help="time column (seconds, or see --time-scale)")
    g.add_argument("--rate-hz", type=_float, default=None, metavar="HZ",
                   help="nominal sample rate [Hz]: without --time-column, t = i / rate; with it, each stamp is snapped to the "
                        "nearest grid point (refused if more than a quarter period off)")
    g.add_argument("--columns", default=None, metavar="A,B,...",
                   help="names of the columns of a headerless CSV or a 2-D .npy (samples x columns); renames a CSV's header")
    g.add_argument("--format", dest="kind", choices=("csv", "npy", "npz", "mat"), default=None, help="file kind (default: from the suffix)")
    g.add_argument("--delimiter", default=None, help="CSV cell delimiter, e.g. ',' ';' tab space (default: guessed from the first line)")
    g.add_argument("--skip-rows", type=int, default=0, metavar="N", help="CSV lines to skip before the header (default 0)")
    g.add_argument("--units-row", action="store_true", help="CSV: the line after the header gives units (recorded in the metadata, not read as data)")
    s = parser.add_argument_group("unit scale factors (to SI: m, N, s)")
    s.add_argument("--position-scale", type=_float, default=1.0, metavar="M_PER_UNIT", help="metres per position unit, e.g. 1e-3 for mm (default 1)")
    s.add_argument("--force-scale", type=_float, default=1.0, metavar="N_PER_UNIT",
                   help="newtons per force unit, e.g. 1e3 for kN, a force constant in N/A or N/V (default 1)")
    s.add_argument("--command-scale", type=_float, default=None, metavar="M_PER_UNIT", help="metres per command unit (default: --position-scale)")
    s.add_argument("--time-scale", type=_float, default=1.0, metavar="S_PER_UNIT", help="seconds per time unit, e.g. 1e-3 for ms (default 1)")
    m = parser.add_argument_group("stage metadata (the log's 'stage' record, docs/mcap.md)")
    m.add_argument("--force-timing", choices=("zoh", "sampled"), default=None,
                   help="zoh: the force is a command held until the next sample (a drive's current or voltage setpoint); sampled: "
                        "an instantaneous measurement (a load cell). Default: not recorded, which identify reads as zoh")
    m.add_argument("--encoder-resolution", default=None, metavar="M|auto",
                   help="encoder count [m] after --position-scale, or 'auto' (smallest position step, 3 significant figures); "
                        "default: not recorded (readers take the smallest logged step)")
    m.add_argument("--mass", type=_float, default=None, metavar="KG", help="moving mass [kg] (stage.moving_mass_kg)")
    m.add_argument("--name", default=None, help="the stage's name (stage.name)")
    m.add_argument("--joint", default=None, metavar="NAME", help="the joint's name in every message (default x)")
    m.add_argument("--meta", action="append", default=[], metavar="KEY=VALUE", help="any other stage metadata key (repeatable)")
    parser.add_argument("--encoding", choices=("ros2", "protobuf", "json"), default="ros2", help="message encoding (default %(default)s)")


def run(args: argparse.Namespace) -> int:
    """Convert and print one line: samples, duration, time base, gaps and the metadata written."""
    import os

    from identification.convert import convert, parse_meta
    from niasa_jax.errors import NiasaError
    from niasa_jax.cli.outputs import check_file

    if os.path.exists(args.out) and os.path.exists(args.file) and os.path.samefile(args.out, args.file):
        raise NiasaError(f"--out '{args.out}' is the input file; give another name")
    check_file("--out", args.out)

    enc = args.encoder_resolution
    if enc is not None and enc.strip().lower() != "auto":
        try:
            enc = float(enc)
        except ValueError:
            raise NiasaError(f"--encoder-resolution {enc!r}: expected a length [m] or 'auto'") from None
    if args.skip_rows < 0:
        raise NiasaError(f"--skip-rows must be >= 0 (got {args.skip_rows})")
    command = args.command_column
    no_command = command is not None and command.strip().lower() == "none"
    columns = None if args.columns is None else [c.strip() for c in args.columns.split(",")]
    summary = convert(
        args.file, args.out, position=args.position, force=args.force, command=None if no_command else command,
        time_column=args.time_column, rate_hz=args.rate_hz, position_scale=args.position_scale, force_scale=args.force_scale,
        command_scale=args.command_scale, time_scale=args.time_scale, kind=args.kind, columns=columns, delimiter=args.delimiter,
        skip_rows=args.skip_rows, units_row=args.units_row, name=args.name, joint=args.joint, mass_kg=args.mass, encoder_resolution_m=enc,
        force_timing=args.force_timing, metadata=parse_meta(args.meta), encoding=args.encoding, use_command_column=not no_command,
    )
    st = summary["stage"]
    keys = [k for k in ("force_timing", "encoder_resolution_m", "moving_mass_kg", "servo_rate_hz") if k in st]
    meta = ("; stage " + ", ".join(f"{k}={st[k]}" for k in keys)) if keys else ""
    timing = "" if "force_timing" in st else "; no --force-timing: identify assumes zoh"
    print(f"wrote {summary['out']}: {summary['samples']} samples, {summary['duration_s']:.6g} s at {summary['rate_hz']:.6g} Hz (time from "
          f"{summary['time']}), {summary['gaps']} gap(s), command {'yes' if summary['command'] else 'none'}{meta}{timing}")
    return 0

