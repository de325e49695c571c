"""Reading a stage log: :func:`load_log` (a log -> :class:`~.stage_log.StageLog`, validated) and
:func:`topic_counts` (the topics, without decoding)."""

from __future__ import annotations

import os

import numpy as np

from niasa_jax.errors import NiasaError

from .. import store
from . import checks
from .fields import joint_path, parse_field_path
from .records import Want
from .scan import join_and, scan_file
from .stage_log import DEFAULT_COMMAND_TOPIC, DEFAULT_FORCE_TOPIC, DEFAULT_POSITION_TOPIC, StageLog


def topic_counts(path: str | os.PathLike[str], *, max_chunk_bytes: int | None = None) -> dict[str, dict]:
    """Topics of a log with their message counts, encodings and schema names (no decoding)."""
    scan = scan_file(os.fspath(path), {}, max_chunk_bytes=max_chunk_bytes)
    return {
        ch.topic: {"messages": scan.counts.get(ch.topic, 0), "message_encoding": ch.message_encoding, "schema": ch.schema_name, "schema_encoding": ch.schema_encoding}
        for ch in sorted(scan.channels.values(), key=lambda c: c.topic)
    }


def load_log(
    path: str | os.PathLike[str],
    *,
    position_topic: str = DEFAULT_POSITION_TOPIC,
    position_field: str = "position[0]",
    force_topic: str = DEFAULT_FORCE_TOPIC,
    force_field: str = "effort[0]",
    command_topic: str | None = DEFAULT_COMMAND_TOPIC,
    command_field: str = "position[0]",
    force_per_unit: float = 1.0,
    allow_truncated: bool = False,
    max_gap_factor: float = 1.5,
    joint: str | None = None,
    max_chunk_bytes: int | None = None,
) -> StageLog:
    """Read an MCAP stage log into arrays, validating it.

    Args:
        path: the ``.mcap`` file.
        position_topic, position_field: where the encoder position [m] is (field path such as
            ``position[0]`` or ``data.x``).
        force_topic, force_field: where the motor force is; multiplied by ``force_per_unit``
            [N per logged unit] (e.g. the force constant for a log of current).
        command_topic, command_field: where the commanded position [m] is. None skips commands; the
            default topic may be absent (``command`` is then None), an explicitly named one may not.
            Commands are matched to state samples by timestamp and held between commands.
        allow_truncated: accept a truncated file's complete chunks (``recovered`` set). A file whose
            data section is complete but whose summary/footer is missing loads without it, with
            ``unfinished`` and ``warnings`` set.
        max_gap_factor: a time step longer than this many nominal periods is a gap.
        joint: read the element of ``position``/``velocity``/``effort`` whose ``name`` entry is
            ``joint`` (ROS JointState, foxglove.JointStates, JSON) instead of the field paths'
            index; the paths are then written ``position`` or ``position[0]``.
        max_chunk_bytes: largest uncompressed chunk [bytes] to decompress; None: the larger of
            ``CHUNK_FLOOR_BYTES`` and ``CHUNK_MAX_RATIO`` x the chunk's compressed size, and all
            chunks together at most the larger of ``CHUNK_FLOOR_BYTES`` and ``CHUNK_MAX_RATIO`` x
            the file size. A chunk over the bound is refused before anything is allocated.

    Returns:
        a :class:`StageLog`.

    Raises:
        NiasaError: not an MCAP file, empty, truncated (unless ``allow_truncated``), corrupted
            (CRC), missing topic or field, undecodable schema, NaN/inf values, timestamps repeating
            or going backwards, or topics on different clocks. Gaps are not errors.
    """
    path = os.fspath(path)
    if not (max_gap_factor > 1.0):
        raise NiasaError(f"max_gap_factor must be > 1 (got {max_gap_factor})")
    wants: dict[str, Want] = {}
    spec = [("position", position_topic, position_field), ("force", force_topic, force_field)]
    if command_topic:
        spec.append(("command", command_topic, command_field))
    field_text = {}
    for name, topic, field in spec:
        w = wants.setdefault(topic, Want(topic, {}))
        w.fields[name] = joint_path(parse_field_path(field), joint, field)
        w.texts[name] = field
        field_text[name] = (topic, field)
    if max_chunk_bytes is not None and not max_chunk_bytes > 0:
        raise NiasaError(f"max_chunk_bytes (--max-chunk-mb) must be > 0 (got {max_chunk_bytes})")
    scan = scan_file(path, wants, max_chunk_bytes=max_chunk_bytes)

    def missing(topic: str) -> NiasaError:
        have = ", ".join(f"{t} ({c} messages)" for t, c in sorted(scan.counts.items())) or "none"
        if not scan.complete:
            return NiasaError(
                f"{path}: truncated or unfinished log (cut at byte {scan.truncated_at} of {scan.size}): "
                f"0 samples of topic {topic} recovered from {scan.chunks} complete chunk(s); topics seen: {have}"
            )
        return NiasaError(f"{path}: topic {topic} not found; topics in the file: {have}; choose one with --position-topic/--force-topic/--command-topic")

    arrays: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for name, topic, field in spec:
        want = wants[topic]
        if topic not in scan.counts or want.times is None or not len(want.times):
            if name == "command" and command_topic == DEFAULT_COMMAND_TOPIC and topic not in scan.counts:
                continue
            raise missing(topic)
        # the arrays the chunks were decoded into (no copy; fields of one topic share its times)
        arrays[name] = (want.times.array(), want.values[name].array())

    t_ns, position = arrays["position"]
    if not scan.complete and len(t_ns) > 1:
        # the lost part may hold the other topics' last messages: keep only the samples that every
        # topic covers, so that no command is held past its end and no force is missing
        tol_end = 0.1 * float(np.median(np.diff(t_ns)))
        t_end = min(int(a[0][-1]) for a in arrays.values() if a[0].size) + tol_end
        keep = t_ns <= t_end
        for name, topic, _ in spec:
            if topic == position_topic and name in arrays:
                arrays[name] = (arrays[name][0][keep], arrays[name][1][keep])
        t_ns, position = arrays["position"]
        if not t_ns.size:
            raise missing(position_topic)
    t0_ns = int(t_ns[0])
    if not scan.complete and not allow_truncated:
        raise NiasaError(
            f"{path}: truncated or unfinished log (cut at byte {scan.truncated_at} of {scan.size}): "
            f"{len(t_ns)} samples recovered from {scan.chunks} complete chunk(s), "
            f"t = 0..{(int(t_ns[-1]) - t0_ns) / 1e9:.6f} s; pass --allow-truncated (allow_truncated=True) to use them"
        )
    checks.check_increasing(path, position_topic, t_ns)
    if len(t_ns) < 2:
        raise NiasaError(f"{path}: topic {position_topic} has {len(t_ns)} sample(s); at least 2 are needed")
    period = checks.sample_period_ns(t_ns)
    tol = max(int(0.1 * period), 0)

    ft_ns, force = arrays["force"]
    if force_topic != position_topic:
        checks.check_increasing(path, force_topic, ft_ns)
        ri, fi = checks.match_times(path, position_topic, t_ns, force_topic, ft_ns, tol, max_gap_factor * period)
        keep = np.zeros(len(t_ns), bool)
        keep[ri] = True
        f_full = np.empty(len(t_ns))
        f_full[ri] = force[fi]
        # samples without a force become gaps (nothing is interpolated)
        t_ns, position, force = t_ns[keep], position[keep], f_full[keep]
        if "command" in arrays and command_topic == position_topic:
            arrays["command"] = (arrays["command"][0][keep], arrays["command"][1][keep])
        t0_ns = int(t_ns[0])
    if float(force_per_unit) != 1.0:  # (x 1.0 is the same bits: no copy)
        force = force * float(force_per_unit)

    command = None
    if "command" in arrays:
        ct_ns, cvals = arrays["command"]
        if command_topic != position_topic:
            checks.check_increasing(path, command_topic, ct_ns)
            if store.on_disk(len(t_ns)) and _same_times(ct_ns, t_ns):  # match_times' usual case, without its index arrays
                ri = ci = None
            else:
                ri, ci = checks.match_times(path, position_topic, t_ns, command_topic, ct_ns, tol, max_gap_factor * period)
            if ri is None:
                command = cvals
            elif ri.size == 0 or ri[0] != 0:
                first = (int(ct_ns[0]) - t0_ns) / 1e9 if ct_ns.size else float("nan")
                raise NiasaError(
                    f"{path}: topic {command_topic} starts at t = {first:.6f} s, after the first state sample; "
                    "the command before it is unknown: trim the log or pass --command-topic none"
                )
            elif ri is ci and ri.size == len(t_ns):  # the same timestamps (match_times' usual case): the command as read
                command = cvals
            else:  # zero-order hold: each state sample takes the latest command at or before it
                command = cvals[_hold(ri, ci, len(t_ns))]
            del ri, ci
        else:
            command = cvals
        del arrays, ct_ns, cvals  # the command topic's own arrays (memory)

    for name, vals in (("position", position), ("force", force), ("command", command)):
        if vals is not None:
            topic, field = field_text[name]
            checks.check_finite(path, topic, field, vals, t_ns, t0_ns)

    gaps, segments = checks.find_gaps(t_ns, period, max_gap_factor, t0_ns)
    if store.on_disk(len(t_ns)):  # a window at a time into the disk-backed store (the same operations per sample)
        t = store.empty(len(t_ns))
        for a in range(0, t.size, store.WINDOW):
            np.divide(t_ns[a:a + store.WINDOW] - t0_ns, 1e9, out=t[a:a + store.WINDOW])
            store.release()
    else:
        t = (t_ns - t0_ns) / 1e9
    recovered, unfinished, notes = None, scan.unfinished, list(scan.warnings)
    if not scan.complete:
        recovered = {
            "samples": int(len(t_ns)), "t_start_s": 0.0, "t_end_s": float(t[-1]),
            "complete_chunks": scan.chunks, "truncated_at_byte": scan.truncated_at, "file_size": scan.size,
        }
        missing = ["data section end", "DataEnd", "summary section", "footer", "closing magic"]
        unfinished = {"missing": missing, "file_size": scan.size}
        notes.append(
            f"unfinished log: the file ends inside the data section, at byte {scan.size} (complete records up to byte "
            f"{scan.truncated_at}; {join_and(missing)} missing); {len(t_ns)} samples recovered from {scan.chunks} complete "
            f"chunk(s), t = 0..{float(t[-1]):.6f} s"
        )
    return StageLog(
        path=path, t=t, t0_ns=t0_ns, position=np.ascontiguousarray(position, np.float64),
        force=np.ascontiguousarray(force, np.float64),
        command=None if command is None else np.ascontiguousarray(command, np.float64),
        metadata=scan.metadata, segments=segments, gaps=gaps, sample_rate_hz=1e9 / period, recovered=recovered,
        unfinished=unfinished, warnings=tuple(notes),
    )


def _same_times(a: np.ndarray, b: np.ndarray) -> bool:
    """``np.array_equal(a, b)``, a window at a time (a disk-backed log's pages handed back)."""
    return a.shape == b.shape and all(np.array_equal(a[s:e], b[s:e]) for s, e in store.spans(0, len(a)))


def _hold(ri: np.ndarray, ci: np.ndarray, n: int) -> np.ndarray:
    """Zero-order hold: for each of ``n`` state samples, the index of the latest command at or
    before it (commands ``ci`` matched to samples ``ri``; ``ri[0] == 0``)."""
    hold = np.zeros(n, np.int64)
    hold[ri] = ci
    np.maximum.accumulate(hold, out=hold)
    return hold
