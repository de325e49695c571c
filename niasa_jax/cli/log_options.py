"""The options that map a log's topics and fields onto position, force and command (``niasa inspect``,
``identify`` and ``validate``), and the :func:`identification.load_log` keyword arguments they give."""

from __future__ import annotations

import argparse

from identification.mcap import CHUNK_FLOOR_BYTES, CHUNK_MAX_RATIO, DEFAULT_COMMAND_TOPIC, DEFAULT_FORCE_TOPIC, DEFAULT_POSITION_TOPIC

from .argtypes import nonzero_number, positive_number


def add_mapping_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options that map a log's topics and fields onto position, force and command.

    Shared by ``niasa inspect`` and ``niasa identify``; read them back with :func:`mapping_from_args`.
    """
    g = parser.add_argument_group("log mapping (for logs that do not follow the stage convention)")
    g.add_argument("--position-topic", default=DEFAULT_POSITION_TOPIC, help="topic with the encoder position (default %(default)s)")
    g.add_argument("--position-field", default="position[0]", help="field path of the position [m] (default %(default)s)")
    g.add_argument("--force-topic", default=DEFAULT_FORCE_TOPIC, help="topic with the motor force (default %(default)s)")
    g.add_argument("--force-field", default="effort[0]", help="field path of the force (default %(default)s)")
    g.add_argument("--command-topic", default=DEFAULT_COMMAND_TOPIC, help="topic with the commanded position; 'none' to ignore (default %(default)s)")
    g.add_argument("--command-field", default="position[0]", help="field path of the commanded position [m] (default %(default)s)")
    g.add_argument("--force-per-unit", type=nonzero_number, default=1.0, help="newtons per logged force unit, e.g. N/A for a log of motor current (default 1)")
    g.add_argument("--joint", default=None, metavar="NAME",
                   help="read the joint named NAME (JointState name list) instead of element [0] of the position/effort arrays")
    g.add_argument("--allow-truncated", action="store_true", help="accept the complete chunks of a truncated (unfinished) log")
    g.add_argument("--max-chunk-mb", type=positive_number, default=None, metavar="MB",
                   help=f"largest uncompressed chunk to accept [MiB] (default: the larger of {CHUNK_FLOOR_BYTES >> 20} MiB and {CHUNK_MAX_RATIO}x the chunk's compressed size)")
    g.add_argument("--max-gap-factor", type=positive_number, default=1.5, help="a time step longer than this many sample periods is a gap (default %(default)s)")


def mapping_from_args(args: argparse.Namespace) -> dict:
    """The keyword arguments of :func:`identification.load_log` given by :func:`add_mapping_arguments`'s options."""
    cmd = args.command_topic
    return {
        "position_topic": args.position_topic,
        "position_field": args.position_field,
        "force_topic": args.force_topic,
        "force_field": args.force_field,
        "command_topic": None if cmd is None or cmd.lower() in ("", "none") else cmd,
        "command_field": args.command_field,
        "force_per_unit": args.force_per_unit,
        "allow_truncated": args.allow_truncated,
        "max_gap_factor": args.max_gap_factor,
        "joint": args.joint,
        "max_chunk_bytes": None if args.max_chunk_mb is None else int(args.max_chunk_mb * (1 << 20)),
    }
