"""Checks on decoded stage-log signals: finiteness, time order, clocks, gaps and segments.

Host-side NumPy. Every failure is a :class:`~niasa_jax.errors.NiasaError` with one line that names
the file, topic and field, says what was found (count, first index and time) and what was expected.
Gaps (dropped samples) are not errors: they are reported and split the log into segments.
"""

from __future__ import annotations

import numpy as np

from niasa_jax.errors import NiasaError

from .. import store


def _steps(t_ns: np.ndarray):
    """``(a, np.diff(t_ns)[a:b])`` a window at a time (a disk-backed log's pages handed back:
    identification.store)."""
    for a, b in store.spans(0, max(len(t_ns) - 1, 0)):
        yield a, np.diff(t_ns[a:b + 1])


def _t(t_ns: np.ndarray, i: int, t0_ns: int) -> str:
    return f"t = {(int(t_ns[i]) - t0_ns) / 1e9:.6f} s"


def check_increasing(path: str, topic: str, t_ns: np.ndarray) -> None:
    """Require strictly increasing log times [ns] on one topic (no repeats, no steps backwards)."""
    if len(t_ns) < 2:
        return
    if store.on_disk(len(t_ns)):  # a window of steps at a time: the same count, first index and kinds
        first, n_bad, repeats = -1, 0, 0
        for a, d in _steps(t_ns):
            bad = np.flatnonzero(d <= 0)
            if bad.size:
                first = a + int(bad[0]) if first < 0 else first
                n_bad += bad.size
                repeats += int(np.count_nonzero(d[bad] == 0))
        bad = np.arange(n_bad) if first < 0 else np.array([first] + [0] * (n_bad - 1))  # (only its size and first entry are read)
    else:
        d = np.diff(t_ns)
        bad = np.flatnonzero(d <= 0)
        repeats = int(np.count_nonzero(d[bad] == 0)) if bad.size else 0
    if bad.size:
        i = int(bad[0]) + 1
        t0 = int(t_ns[0])
        back = bad.size - repeats
        what = []
        if repeats:
            what.append(f"{repeats} repeated")
        if back:
            what.append(f"{back} going backwards")
        raise NiasaError(
            f"{path}: topic {topic}: timestamps must strictly increase but {' and '.join(what)} "
            f"(first at message {i}, {_t(t_ns, i, t0)}); duplicate or out-of-order messages: "
            "re-record or deduplicate the log"
        )


def check_finite(path: str, topic: str, field: str, values: np.ndarray, t_ns: np.ndarray, t0_ns: int) -> None:
    """Require every value of ``field`` to be finite (no NaN, no +-inf)."""
    if store.on_disk(len(values)):  # a window at a time: the same count and first index
        parts = [a + np.flatnonzero(~np.isfinite(values[a:b])) for a, b in store.spans(0, len(values))]
        bad = np.concatenate(parts)
    else:
        bad = np.flatnonzero(~np.isfinite(values))
    if bad.size:
        i = int(bad[0])
        raise NiasaError(
            f"{path}: topic {topic} field {field}: {bad.size} non-finite value(s) (NaN or inf), "
            f"first at sample {i} ({_t(t_ns, i, t0_ns)}, value {values[i]!r}); expected finite numbers"
        )


def match_times(
    path: str,
    ref_topic: str,
    ref_ns: np.ndarray,
    other_topic: str,
    other_ns: np.ndarray,
    tol_ns: int,
    max_step_ns: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Match ``other`` timestamps to ``ref`` timestamps (both strictly increasing) within ``tol_ns``.

    Returns ``(ref_index, other_index)`` of the matched pairs. An ``other`` time with no ``ref``
    sample within ``tol_ns`` is accepted only where ``ref`` has a gap (a step longer than
    ``max_step_ns``) or outside ``ref``'s time range: the ``ref`` sample was dropped. Anywhere else
    (or when nothing matches) the topics are stamped by different clocks, and aligning them would
    invent data, so this raises.
    """
    if other_ns.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    if other_ns.shape == ref_ns.shape and np.array_equal(other_ns, ref_ns):  # the usual case
        k = np.arange(other_ns.size, dtype=np.int64)
        return k, k
    j = np.searchsorted(ref_ns, other_ns)
    lo = np.clip(j - 1, 0, len(ref_ns) - 1)
    hi = np.clip(j, 0, len(ref_ns) - 1)
    d_lo = np.abs(other_ns - ref_ns[lo])
    d_hi = np.abs(other_ns - ref_ns[hi])
    nearest = np.where(d_hi < d_lo, hi, lo)
    dist = np.minimum(d_lo, d_hi)
    matched = dist <= tol_ns
    inside = (j > 0) & (j < len(ref_ns))
    step = (ref_ns[hi] - ref_ns[lo]).astype(np.float64)
    bad = np.flatnonzero(~matched & inside & (step <= max_step_ns))
    if bad.size or not matched.any():
        k = int(bad[0]) if bad.size else 0
        n_bad = bad.size if bad.size else other_ns.size
        raise NiasaError(
            f"{path}: topics {ref_topic} and {other_topic} are on different clocks: {n_bad} of "
            f"{other_ns.size} {other_topic} timestamps match no {ref_topic} sample within "
            f"{tol_ns / 1e6:.3g} ms (first: message {k}, off by {int(dist[k]) / 1e9:.6g} s); "
            "both topics must be stamped with the sample time of the same clock"
        )
    idx = np.flatnonzero(matched)
    return nearest[idx].astype(np.int64), idx.astype(np.int64)


def sample_period_ns(t_ns: np.ndarray) -> float:
    """Nominal sample period [ns]: the median time step (robust to a few gaps).  A long log's from
    the distinct steps and their counts, a window of steps at a time (the same middle steps, averaged
    as ``np.median`` averages them: the same value)."""
    if not store.on_disk(len(t_ns)) or len(t_ns) < 3:
        return float(np.median(np.diff(t_ns)))
    values, counts = np.zeros(0, np.int64), np.zeros(0, np.int64)
    for _, d in _steps(t_ns):
        u, c = np.unique(d, return_counts=True)
        values, inv = np.unique(np.concatenate([values, u]), return_inverse=True)
        counts = np.bincount(inv, weights=np.concatenate([counts, c]), minlength=values.size).astype(np.int64)
    m = int(counts.sum())
    at = np.cumsum(counts)
    middle = [int(values[np.searchsorted(at, k, side="right")]) for k in ((m - 1) // 2, m // 2)]
    return float(np.median(np.array(middle, np.int64)))


def find_gaps(
    t_ns: np.ndarray, period_ns: float, max_gap_factor: float, t0_ns: int
) -> tuple[tuple[dict, ...], tuple[tuple[int, int], ...]]:
    """Find steps longer than ``max_gap_factor`` periods; split the samples into segments.

    Returns ``(gaps, segments)``: each gap is ``{"index": i, "time_s": t[i], "missing_samples": k}``
    where sample ``i`` is the first after the gap and ``k = round(step / period) - 1``; segments are
    contiguous ``[start, stop)`` index ranges. Nothing is interpolated.
    """
    n = len(t_ns)
    if store.on_disk(n):  # a window of steps at a time (only the gaps' steps kept)
        parts, kept = [np.zeros(0, np.int64)], [np.zeros(0)]
        for a, d in _steps(t_ns):
            df = d.astype(np.float64)
            k = np.flatnonzero(df > max_gap_factor * period_ns)
            parts.append(a + k)
            kept.append(df[k])
        idx, steps = np.concatenate(parts) + 1, np.concatenate(kept)
    else:
        d = np.diff(t_ns).astype(np.float64)
        idx = np.flatnonzero(d > max_gap_factor * period_ns) + 1
        steps = d[idx - 1]
    gaps = tuple(
        {
            "index": int(i),
            "time_s": (int(t_ns[i]) - t0_ns) / 1e9,
            "missing_samples": max(int(round(step / period_ns)) - 1, 1),
        }
        for i, step in zip(idx, steps)
    )
    bounds = [0, *[int(i) for i in idx], n]
    segments = tuple((a, b) for a, b in zip(bounds[:-1], bounds[1:]))
    return gaps, segments
