"""``niasa inspect FILE.mcap``: topics, counts, rate, gaps, value ranges and reversals of a stage log."""

from __future__ import annotations

import argparse
import json


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``niasa inspect``."""
    from niasa_jax.cli.log_options import add_mapping_arguments

    parser.add_argument("file", metavar="FILE.mcap", help="the MCAP stage log")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.add_argument("--hysteresis-counts", type=float, default=3.0, help="reversal hysteresis in encoder counts (default %(default)s)")
    add_mapping_arguments(parser)


def run(args: argparse.Namespace) -> int:
    """Load, validate and summarise the log; errors are NiasaError (one line, exit 2)."""
    from identification.mcap import load_log, summarize, topic_counts
    from niasa_jax.cli.log_options import mapping_from_args

    mapping = mapping_from_args(args)
    log = load_log(args.file, **mapping)
    summary = summarize(log, hysteresis_counts=args.hysteresis_counts)
    summary["topics"] = topic_counts(args.file, max_chunk_bytes=mapping["max_chunk_bytes"])
    if args.json:
        print(json.dumps(summary, indent=2, allow_nan=False))
        return 0
    print(f"{log.path}")
    for note in log.warnings:  # "unfinished log: ..." / "damaged log end: ..."
        print(f"warning: {note}")
    print("topics:")
    for topic, info in summary["topics"].items():
        print(f"  {topic:<28} {info['messages']:>9} messages  {info['schema']} ({info['message_encoding']})")
    print(f"samples      {summary['samples']}  ({summary['duration_s']:.6f} s at {summary['sample_rate_hz']:.6g} Hz)")
    if summary["gaps"]:
        print(f"gaps         {len(summary['gaps'])} ({summary['missing_samples']} samples missing), {len(summary['segments'])} segments")
        for g in summary["gaps"][:10]:
            print(f"  before sample {g['index']} at t = {g['time_s']:.6f} s: {g['missing_samples']} missing")
        if len(summary["gaps"]) > 10:
            print(f"  ... {len(summary['gaps']) - 10} more")
    else:
        print("gaps         none")
    for key, unit in (("position_m", "m"), ("force_N", "N"), ("command_m", "m")):
        r = summary[key]
        if r is not None:
            print(f"{key.split('_')[0]:<12} {r['min']:.9g} .. {r['max']:.9g} {unit} (mean {r['mean']:.6g})")
    ft = summary["force_timing"]
    print(f"force timing {ft + ' (stage.force_timing)' if ft else 'zoh (default: no stage.force_timing key)'}")
    print(f"reversals    {summary['reversals']} (hysteresis {summary['reversal_hysteresis_m']:.3g} m = {args.hysteresis_counts:g} counts)")
    if summary["recovered"]:
        r = summary["recovered"]
        print(f"recovered    {r['samples']} samples from a truncated file (t = 0..{r['t_end_s']:.6f} s)")
    for name, rec in summary["metadata"].items():
        print(f"metadata {name}: " + ", ".join(f"{k}={v}" for k, v in rec.items()))
    return 0
