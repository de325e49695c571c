"""What a log says about itself (used by ``niasa inspect``, ``identify`` and ``validate``): the encoder
quantum, the logged force's timing, reversals, and a JSON-ready summary."""

from __future__ import annotations

import numpy as np

from niasa_jax.errors import NiasaError

from .. import store
from .stage_log import StageLog


def encoder_quantum(position: np.ndarray, metadata: dict[str, dict[str, str]] | None = None) -> float:
    """Encoder resolution [m]: metadata ``stage.encoder_resolution_m`` if given, else the smallest
    step between distinct logged positions (0.0 if the position never changes)."""
    meta = (metadata or {}).get("stage", {})
    for key in ("encoder_resolution_m", "encoder_resolution"):
        try:
            q = float(meta[key])
        except (KeyError, ValueError):
            continue
        if q > 0:
            return q
    x = np.asarray(position)
    # the distinct positions block by block, then of those (the same set: the same steps; memory: no
    # sorted copy of a long log)
    step = 1 << 16
    distinct = np.unique(x) if x.size <= step else np.unique(np.concatenate([np.unique(x[a:a + step]) for a in range(0, x.size, step)]))
    steps = np.diff(distinct)
    steps = steps[steps > 0]
    return float(steps.min()) if steps.size else 0.0


FORCE_TIMINGS = ("zoh", "sampled")


def force_timing_of(metadata: dict[str, dict[str, str]] | None, override: str | None = None) -> str:
    """How the logged force relates to what the plant got: ``override`` if given, else metadata
    ``stage.force_timing``, else ``"zoh"`` (held from its stamp to the next sample, what a digital
    servo does; ``"sampled"``: an instantaneous measurement, e.g. a force sensor).

    Raises:
        NiasaError: an unknown value (naming where it came from).
    """
    if override is not None:
        value, where = override, "--force-timing"
    else:
        value, where = (metadata or {}).get("stage", {}).get("force_timing", "zoh"), "metadata stage.force_timing"
    value = str(value).strip().lower()
    if value not in FORCE_TIMINGS:
        raise NiasaError(f"{where}: unknown force timing {value!r}; expected one of {', '.join(FORCE_TIMINGS)}")
    return value


def count_reversals(position: np.ndarray, hysteresis: float) -> tuple[int, np.ndarray]:
    """Direction changes of ``position`` [m] through a play operator of half-width ``hysteresis`` [m].

    A reversal is counted when the position has moved more than ``hysteresis`` back from the last
    extreme, so encoder quantisation (a count back and forth) does not chatter. Returns the count
    and the indices where each reversal was confirmed.

    Sample by sample: the direction is open until the position first lies more than
    ``hysteresis`` from the first sample (then it is that side's); moving up, the extreme is the
    running maximum and a sample more than ``hysteresis`` below it confirms a reversal (the
    extreme restarts there), and the same mirrored moving down.  Computed a branch at a time with
    running maxima/minima over blocks of samples (``np.maximum.accumulate``: the same comparisons
    and subtractions as the sample loop, so the same indices; a 1,000,000-sample log 0.06 s
    instead of the loop's 0.2-0.4 s).
    """
    x = np.asarray(position, np.float64)
    if x.size < 2:
        return 0, np.zeros(0, np.int64)
    h = float(hysteresis)
    j = -1  # the first sample more than h from the first: until there the direction is open (searched a block at a time)
    for a in range(0, x.size, 1 << 16):
        away = np.flatnonzero(np.abs(x[a:a + (1 << 16)] - x[0]) > h)
        if away.size:
            j = a + int(away[0])
            break
    if j < 0:
        return 0, np.zeros(0, np.int64)
    direction, extreme = (1 if x[j] > x[0] else -1), x[j]
    out: list[int] = []
    start, block = j + 1, 4096
    released = start
    while start < x.size:
        if start - released > 1 << 16:  # a disk-backed log's pages read so far (identification.store)
            store.release()
            released = start
        seg = x[start:start + block]
        if direction == 1:
            ext = np.maximum.accumulate(np.maximum(seg, extreme))  # the extreme after each sample
            hit = ext - seg > h
        else:
            ext = np.minimum.accumulate(np.minimum(seg, extreme))
            hit = seg - ext > h
        k = int(np.argmax(hit))
        if hit[k]:  # a reversal at start + k: the other direction, its extreme that sample
            out.append(start + k)
            direction, extreme = -direction, x[start + k]
            start, block = start + k + 1, min(max(256, 2 * k), 1 << 16)
        else:  # the branch goes on past the block
            extreme = ext[-1]
            start, block = start + seg.size, min(2 * block, 1 << 16)  # (memory: blocks of at most 65,536 samples)
    return len(out), np.asarray(out, np.int64)


def summarize(log: StageLog, *, hysteresis_counts: float = 3.0) -> dict:
    """A JSON-ready summary: samples, duration [s], rate [Hz], gaps, segments, ranges, reversals."""
    q = encoder_quantum(log.position, log.metadata)
    n_rev, _ = count_reversals(log.position, hysteresis_counts * q)

    def rng(a: np.ndarray | None) -> dict | None:
        return None if a is None else {"min": float(a.min()), "max": float(a.max()), "mean": float(a.mean())}

    return {
        "path": log.path,
        "samples": int(log.t.size),
        "duration_s": float(log.t[-1]),
        "t0_ns": log.t0_ns,
        "sample_rate_hz": log.sample_rate_hz,
        "gaps": [dict(g) for g in log.gaps],
        "missing_samples": int(sum(g["missing_samples"] for g in log.gaps)),
        "segments": [list(s) for s in log.segments],
        "position_m": rng(log.position),
        "force_N": rng(log.force),
        "command_m": rng(log.command),
        "encoder_quantum_m": q,
        "reversal_hysteresis_m": hysteresis_counts * q,
        "reversals": n_rev,
        "metadata": log.metadata,
        "force_timing": (log.metadata or {}).get("stage", {}).get("force_timing"),
        "recovered": log.recovered,
        "unfinished": log.unfinished,
        "warnings": list(log.warnings),
    }
