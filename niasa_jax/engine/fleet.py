"""Running a Monte Carlo study at fleet scale: memory flat in N, checkpoints, many processes.

:func:`run_study` is the engine's one runner of a :class:`~niasa_jax.Study` (``nj.montecarlo``, the
paper's experiment, robustness maps and tuning all call it).  It runs every controller chunk by chunk — chunk ``j`` under each
controller in turn, so that both controllers of a comparison have the same trials at hand — and
folds each chunk into exact, mergeable statistics (:mod:`niasa_jax.engine.stats`: a settle-index
histogram and exact sums per band and controller, paired cross-sums per comparison).  Nothing per
trial is kept unless asked (``keep_trials``), so a study of any size keeps kilobytes per band; the
statistics do not depend on the chunk size, the chunk order or the number of processes.

On top of that:

* **checkpoints** (:class:`niasa_jax.engine.checkpoint.Checkpoint`): a locked directory; each finished
  chunk's compact arrays are written atomically with the run's identity and a checksum, and a rerun
  of the same run recomputes only the chunks it cannot verify.  A chunk holds trials
  ``indices[j*C:(j+1)*C]`` for the padded chunk size ``C`` recorded in the manifest.
* **per-trial streaming** (:func:`write_per_trial_chunk`, :func:`load_per_trial`): every field of
  every chunk to one ``.npz`` per chunk, written atomically, so nothing per-trial has to fit in memory.
* **many processes** (:func:`split_indices`, :func:`gather_stats`): process ``i`` of ``P`` simulates
  a contiguous slice of the trial indices on its own local devices; since a trial's numbers depend
  only on (seed, index), the split changes no trial, and the processes' statistics merge by adding
  (every process gets the merged result).
* **a grid of controller settings** (``grid=``, :mod:`niasa_jax.engine.grid`): every setting on the
  same trials in one compiled program (robustness maps, the tuner's exact checks).
* **until a precision** (``until_ci``): chunks are added until every reduction's 95 % interval is
  narrower than asked; chunks are deterministic and the statistics exact, so a study stopped at N
  trials is the N-trial study.

Host-side NumPy and file I/O only; the jitted engine is :mod:`niasa_jax.engine.batch`'s.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from .checkpoint import COMPACT_FIELDS, Checkpoint
from ..config.study import Study, as_study
from ..errors import NiasaError
from ..io_utils import atomic_path
from .batch import INFO_FIELDS, RESULT_FIELDS, ChunkRunner, build_study, padded_chunk_size, summarize
from .grid import split, with_grid
from .stats import PairedStats, SettleStats, max_half_width, reduction_pct

ALL_FIELDS = RESULT_FIELDS + INFO_FIELDS  # every per-trial metric and draw a chunk returns

# name in the JSON -> (base controller, new controller): reduction of new's mean settling time against base's
REDUCTIONS = {"reduction_pct": ("pid", "niasa"), "reduction_pct_vs_pi_tau": ("pi_tau", "niasa")}


def ci_name(reduction: str) -> str:
    """JSON name of a reduction's interval: reduction_pct -> reduction_ci95_pct (+ the same suffix)."""
    return reduction.replace("reduction_pct", "reduction_ci95_pct")


# ----------------------------------------------------------------------------------------------
# Splitting the trials over processes


def split_indices(n_trials: int, num_processes: int = 1, process_id: int = 0) -> np.ndarray:
    """The contiguous slice of ``range(n_trials)`` that process ``process_id`` of ``num_processes`` runs.

    Slices differ in length by at most one and, concatenated in process order, give ``range(n_trials)``.
    """
    if not (num_processes >= 1 and 0 <= process_id < num_processes):
        raise NiasaError(f"process id {process_id} is not in 0..{num_processes - 1} (--num-processes {num_processes})")
    lo = n_trials * process_id // num_processes
    hi = n_trials * (process_id + 1) // num_processes
    return np.arange(lo, hi, dtype=np.int64)


def gather_compact(compact: dict[str, dict[str, np.ndarray]], n_trials: int, num_processes: int) -> dict[str, dict[str, np.ndarray]]:
    """Every process's compact arrays, concatenated in process order (= trial order), on every process.

    Uses ``multihost_utils.process_allgather`` (needs ``jax.distributed`` initialised); each array is
    padded to the longest slice, gathered, and the padding dropped again.
    """
    from jax.experimental import multihost_utils

    counts = [len(split_indices(n_trials, num_processes, i)) for i in range(num_processes)]
    width = max(counts)
    out: dict[str, dict[str, np.ndarray]] = {}
    for c, arrays in compact.items():
        out[c] = {}
        for k, a in arrays.items():
            pad = np.zeros((width,) + a.shape[1:], dtype=a.dtype)
            pad[: len(a)] = a
            g = np.asarray(multihost_utils.process_allgather(pad, tiled=False))  # [P, width, ...]
            out[c][k] = np.concatenate([g[i, : counts[i]] for i in range(num_processes)])
    return out


# ----------------------------------------------------------------------------------------------
# Run identity and checkpoints


def config_hash(study: Study | Mapping[str, Any]) -> str:
    """SHA-256 of the resolved study, without ``sim.chunk_size`` (which changes no number): :meth:`Study.sha256`."""
    return as_study(study).sha256()


def run_identity(study: Study | Mapping[str, Any], controllers: list[str], n_trials: int, seed: int) -> dict[str, Any]:
    """What makes two runs the same run: their numbers are identical trial by trial."""
    typed = as_study(study)
    return {"config_sha256": typed.sha256(), "seed": int(seed), "trials": int(n_trials),
            "controllers": list(controllers), "precision": typed.sim.precision}


# ----------------------------------------------------------------------------------------------
# Per-trial streaming


def per_trial_path(directory: str | Path, controller: str, indices: np.ndarray) -> Path:
    """Where :func:`write_per_trial_chunk` puts the chunk of trials ``indices``."""
    return Path(directory) / f"{controller}-{int(indices[0]):010d}.npz"


def write_per_trial_chunk(directory: str | Path, controller: str, indices: np.ndarray, results: dict[str, np.ndarray]) -> Path:
    """All per-trial fields of one chunk (plus ``index``) to ``{controller}-{first:010d}.npz``, atomically."""
    path = per_trial_path(directory, controller, indices)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, index=np.asarray(indices), **results)  # type: ignore[arg-type]  # (numpy's stub types **kwds as allow_pickle)
    return path


def load_per_trial(directory: str | Path, controller: str) -> dict[str, np.ndarray]:
    """Concatenate the per-trial chunk files of ``controller`` in trial order."""
    files = sorted(Path(directory).glob(f"{controller}-*.npz"))
    if not files:
        raise NiasaError(f"no per-trial files for controller '{controller}' in '{directory}'")
    parts: dict[str, list[np.ndarray]] = {}
    for f in files:
        with np.load(f) as z:
            for k in z.files:
                parts.setdefault(k, []).append(z[k])
    out = {k: np.concatenate(v) for k, v in parts.items()}
    order = np.argsort(out["index"], kind="stable")
    return {k: v[order] for k, v in out.items()}


# ----------------------------------------------------------------------------------------------
# The run


def until_ci_block(target: float, reached: float | None) -> dict[str, Any]:
    """The JSON's ``until_ci`` block; an undefined interval (a band where no trial of a controller
    settled: its half-width is infinite) is ``null`` with the reason, never ``Infinity``."""
    block: dict[str, Any] = {"target_half_width_pct": float(target),
                             "reached": bool(reached is not None and reached < target),
                             "max_half_width_pct": reached if reached is not None and math.isfinite(reached) else None}
    if reached is not None and not math.isfinite(reached):
        block["reason"] = "a reduction's interval is undefined: in some band no trial of a controller settled within the record"
    return block


def run_study(study: Study | Mapping[str, Any], controllers: Sequence[str], n_trials: int, seed: int, *,
              indices: np.ndarray | None = None, grid: Sequence[Mapping[str, float]] | None = None,
              tolerances_m: np.ndarray | None = None, keep_trials: bool | Sequence[str] = False,
              checkpoint: str | Path | None = None, per_trial: str | Path | None = None,
              until_ci: float | None = None, progress: Callable[[int], None] | None = None,
              devices: list[Any] | None = None, note: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run a study: every controller on the same trials, chunk by chunk, into exact statistics.

    The one runner of the engine: it splits the trials over the ``jax.distributed`` processes,
    shards each chunk over the local devices, checkpoints and streams finished chunks, stops at a
    precision, and merges every process's statistics (and kept arrays) onto every process.
    :func:`niasa_jax.montecarlo` is this plus validation, a progress bar and the result object.

    Args:
        study: the :class:`~niasa_jax.Study` (a nested dict in the TOML layout is read as ``Study.from_dict``).
        controllers: controller names; all see the same trials.
        n_trials: trials in the whole run (the run's identity), per grid point with ``grid``.
        seed: the run's seed.
        indices: the trials this process runs (default: its slice of ``range(n_trials)``,
            :func:`split_indices`); the merge over processes needs the default.
        grid: controller settings (:mod:`niasa_jax.engine.grid` points), each run on trials
            ``0 … n_trials − 1``: flat index ``g = point · n_trials + trial``, kept arrays shaped
            ``[point, trial, ...]``; the statistics then pool every point's trials.
        tolerances_m: settling bands [m] instead of the study's ``sim.tolerances_nm``.
        keep_trials: return per-trial arrays too: True for ``settle_time`` and ``settle_index``
            (:data:`COMPACT_FIELDS`), or the names of the fields to keep (:data:`ALL_FIELDS`: every
            metric and draw).
        checkpoint: directory for finished chunks (:class:`~niasa_jax.engine.checkpoint.Checkpoint`;
            one sub-directory per process when there are several), or None.
        per_trial: directory to stream every per-trial field of every computed chunk to, or None.
        until_ci: stop after the first chunk at which every reduction's 95 % interval has a
            half-width below this many percentage points (one process only).
        progress: called with the number of trials finished (computed or read back), per controller.
        devices: local devices to shard over (default all local devices).
        note: called with one-line notes (checkpoint chunks recomputed, an output that failed).

    Returns:
        ``{"stats": {controller: SettleStats}, "paired": {reduction name: PairedStats},
        "trials_run", "n_steps", "tolerances_nm", "seconds", "compile_seconds", "run_seconds",
        "trial_steps_per_s", "chunks": {"computed", "reused", "size"}, "output_errors": [...],
        "until_ci": {...} or None, "processes"}`` and, with ``keep_trials``, ``"per_trial":
        {controller: {field: array}}``.  ``trial_steps_per_s`` counts the chunks computed here over
        ``run_seconds`` (the wall time without compilation); None when every chunk was read back.
    """
    import jax

    study = as_study(study)
    nproc, pid = jax.process_count(), jax.process_index()
    if until_ci is not None and (nproc > 1 or grid is not None):
        raise NiasaError("until_ci runs in one process and without a grid (it decides after every chunk)")
    tol_nm = study.tolerances_nm if tolerances_m is None else [float(t) * 1e9 for t in tolerances_m]
    tol_m = np.asarray(tol_nm) * 1e-9 if tolerances_m is None else np.asarray(tolerances_m, dtype=np.float64)
    points = None if grid is None else [dict(pt) for pt in grid]
    total = n_trials * (1 if points is None else len(points))  # flat indices
    gathered = indices is None and nproc > 1
    idx = split_indices(total, nproc, pid) if indices is None else np.asarray(indices, dtype=np.int64)
    fields: tuple[str, ...] = (() if keep_trials is False else COMPACT_FIELDS if keep_trials is True
                               else tuple(keep_trials))
    bad = [f for f in fields if f not in ALL_FIELDS]
    if bad:
        raise NiasaError(f"keep_trials: unknown per-trial field(s) {', '.join(bad)}; expected some of {', '.join(ALL_FIELDS)}")
    n = len(idx)
    n_dev = len(devices) if devices is not None else jax.local_device_count()
    chunk = padded_chunk_size(study.sim.chunk_size, n, n_dev)
    studies = {c: build_study(study, c) for c in controllers}
    if points is not None:
        studies = {c: with_grid(*sd, points, n_trials) for c, sd in studies.items()}
    n_steps = next(iter(studies.values()))[0].n_steps
    stats = {c: SettleStats(tol_nm, n_steps) for c in controllers}
    pairs = {name: PairedStats(b, m, len(tol_nm)) for name, (b, m) in REDUCTIONS.items()
             if b in controllers and m in controllers}
    if until_ci is not None and not pairs:
        raise NiasaError("until_ci needs a reduction to measure: run niasa with pid or pi_tau")
    say = note or (lambda msg: None)
    errors: list[str] = []

    def output_failed(option: str, path: Path, exc: OSError) -> None:
        msg = f"{option} '{path}': {exc.strerror or exc}; the run goes on without it"
        errors.append(msg)
        say(msg)

    ck = None
    if checkpoint is not None:
        layout = {"chunk": chunk, "first": int(idx[0]) if n else 0, "count": n, "num_processes": nproc, "process_id": pid}
        identity = run_identity(study, list(controllers), n_trials, seed)
        if points is not None:
            identity["grid"] = points
        ck = Checkpoint(Path(checkpoint) / f"process-{pid}-of-{nproc}" if nproc > 1 else Path(checkpoint), identity, layout,
                        n_steps=n_steps, note=note)
    if per_trial is not None:
        Path(per_trial).mkdir(parents=True, exist_ok=True)
    runners: dict[str, ChunkRunner] = {}
    kept: dict[str, list[dict[str, np.ndarray]]] = {c: [] for c in controllers}
    computed = reused = computed_trials = trials_run = 0
    reached = None
    t0 = time.perf_counter()
    try:
        for lo in range(0, n, chunk):
            j, cidx = lo // chunk, idx[lo:lo + chunk]
            arrays: dict[str, dict[str, np.ndarray]] = {}
            for c in controllers:
                got = ck.load(c, j, cidx) if ck is not None else None
                if got is not None and per_trial is not None and not per_trial_path(per_trial, c, cidx).exists():
                    got = None  # finished, but its per-trial file is not in this --per-trial directory: recompute it
                if got is not None and not set(fields) <= set(got):
                    got = None  # a checkpoint keeps the compact fields only: recompute the others
                if got is None:
                    if c not in runners:
                        runners[c] = ChunkRunner(*studies[c], tol_m, seed, chunk, devices)
                    res = runners[c](cidx)
                    if per_trial is not None:
                        try:
                            write_per_trial_chunk(per_trial, c, cidx, res)
                        except OSError as exc:
                            output_failed("--per-trial", Path(per_trial), exc)
                            per_trial = None
                    if ck is not None:
                        try:
                            ck.save(c, j, cidx, res)
                        except OSError as exc:
                            output_failed("--checkpoint", ck.dir, exc)
                            ck.close()
                            ck = None
                    got = {k: res[k] for k in dict.fromkeys(COMPACT_FIELDS + fields)}
                    computed += 1
                    computed_trials += len(cidx)
                    del res
                else:
                    reused += 1
                stats[c].add(got["settle_time"], got["settle_index"])
                arrays[c] = got
                if fields:
                    kept[c].append({k: got[k] for k in fields})
                if progress is not None:
                    progress(len(cidx))
            for p in pairs.values():
                p.add(arrays[p.base]["settle_time"], arrays[p.new]["settle_time"])
            trials_run = lo + len(cidx)
            if until_ci is not None:
                blocks = summaries(stats, pairs)
                reached = max(max_half_width(blocks[ci_name(name)]) for name in pairs)
                if reached < until_ci:
                    break
    finally:
        if ck is not None:
            ck.close()
    seconds = time.perf_counter() - t0
    compile_s = sum(r.compile_seconds for r in runners.values())
    run_s = seconds - compile_s
    kept_arrays: dict[str, dict[str, np.ndarray]] = {}
    if fields:
        kept_arrays = {c: {k: (np.concatenate([a[k] for a in kept[c]]) if kept[c] else _empty(k, len(tol_nm)))
                           for k in fields} for c in controllers}
    if gathered:
        stats, pairs = gather_stats(stats, pairs)
        if fields:
            kept_arrays = gather_compact(kept_arrays, total, nproc)
        trials_run = total
    if points is not None:
        if fields and indices is None:
            kept_arrays = {c: split(a, len(points), n_trials) for c, a in kept_arrays.items()}
        trials_run //= len(points)  # per point (all of them: until_ci is refused with a grid)
    out: dict[str, Any] = {
        "stats": stats, "paired": pairs, "trials_run": trials_run, "n_steps": n_steps, "tolerances_nm": tol_nm,
        "seconds": seconds, "compile_seconds": compile_s, "run_seconds": run_s,
        # the rate of the simulation itself: no compilation, no trials read back from a checkpoint
        "trial_steps_per_s": computed_trials * n_steps / run_s if run_s > 0 and computed_trials else None,
        "chunks": {"computed": computed, "reused": reused, "size": chunk},
        "output_errors": errors,
        "until_ci": None if until_ci is None else until_ci_block(until_ci, reached),
        "processes": nproc,
    }
    if fields:
        out["per_trial"] = kept_arrays
    return out


def _empty(field: str, bands: int) -> np.ndarray:
    """A kept field of no trials."""
    if field in COMPACT_FIELDS:
        return np.zeros((0, bands), dtype=np.float64 if field == "settle_time" else np.int32)
    return np.zeros((0,))


def summarize_compact(compact: dict[str, np.ndarray], tolerances_nm: list[float]) -> dict[str, Any]:
    """:func:`niasa_jax.engine.batch.summarize` of compact arrays."""
    return summarize({"settle_time": compact["settle_time"]}, tolerances_nm)


# ----------------------------------------------------------------------------------------------
# Many processes


def _allgather_bytes(data: bytes) -> list[bytes]:
    """Every process's ``data``, in process order, on every process (``jax.distributed`` collectives)."""
    from jax.experimental import multihost_utils

    sizes = np.asarray(multihost_utils.process_allgather(np.array([len(data)], dtype=np.int64), tiled=False)).reshape(-1)
    buf = np.zeros(int(sizes.max()), dtype=np.uint8)
    buf[: len(data)] = np.frombuffer(data, dtype=np.uint8)
    g = np.asarray(multihost_utils.process_allgather(buf, tiled=False))
    return [g[i, : int(sizes[i])].tobytes() for i in range(len(sizes))]


def _merged(parts: list[Any]) -> Any:
    first = parts[0]
    for q in parts[1:]:
        first.merge(q)
    return first


def gather_stats(stats: dict[str, SettleStats], pairs: dict[str, PairedStats]) -> tuple[dict[str, SettleStats], dict[str, PairedStats]]:
    """Every process's statistics merged (by adding), on every process: a few hundred kB per
    controller go over the network, whatever the number of trials."""
    return ({c: _merged([SettleStats.from_bytes(b) for b in _allgather_bytes(s.to_bytes())]) for c, s in stats.items()},
            {k: _merged([PairedStats.from_bytes(b) for b in _allgather_bytes(p.to_bytes())]) for k, p in pairs.items()})


def summaries(stats: dict[str, SettleStats], pairs: dict[str, PairedStats]) -> dict[str, Any]:
    """The JSON blocks: ``controllers``, every ``reduction_pct*`` and its ``reduction_ci95_pct*``."""
    summary = {c: s.summary() for c, s in stats.items()}
    out: dict[str, Any] = {"controllers": summary}
    for name, p in pairs.items():
        red = reduction_pct(summary[p.base], summary[p.new])
        out[name] = red
        out[ci_name(name)] = p.reduction_ci95_pct(stats[p.base], stats[p.new], red)
    return out


# ----------------------------------------------------------------------------------------------
# float32 against float64


def compare_settling(a: dict[str, np.ndarray], b: dict[str, np.ndarray], tolerances_nm: list[float],
                     servo_period_s: float, window_samples: int = 1) -> dict[str, dict[str, Any]]:
    """Per tolerance: the fraction of trials on which two runs' compact results agree.

    A trial agrees when both settle (or both do not) and the settling samples differ by at most
    ``window_samples`` servo periods.  Also the number of mismatches and the largest difference [ms]
    among trials that settle in both.
    """
    s_a, s_b = np.isfinite(a["settle_time"]), np.isfinite(b["settle_time"])
    d = np.abs(a["settle_index"].astype(np.int64) - b["settle_index"])
    ok = (s_a == s_b) & (d <= window_samples)
    both = s_a & s_b
    out: dict[str, dict[str, Any]] = {}
    for j, t in enumerate(tolerances_nm):
        out[f"{t:g}"] = {"fraction": float(ok[:, j].mean()), "mismatches": int((~ok[:, j]).sum()),
                         "max_diff_ms": float(d[both[:, j], j].max() * servo_period_s * 1e3) if both[:, j].any() else None}
    return out


def precision_agreement(study: Study | Mapping[str, Any], controllers: list[str], n_trials: int, seed: int, *,
                        indices: np.ndarray | None = None, devices: list[Any] | None = None,
                        window_samples: int = 1) -> dict[str, Any]:
    """Trial-by-trial agreement of float32 and float64 settling times.

    A trial agrees at a tolerance when both precisions settle (or both do not) and their settling
    samples differ by at most ``window_samples`` servo periods (125 µs each at 8 kHz).

    Returns:
        ``{"float64": run, "float32": run, "agreement": {controller: {tol: {"fraction",
        "mismatches", "max_diff_ms"}}}}`` where ``run`` is :func:`run_study`'s result (``keep_trials=True``).
    """
    typed = as_study(study)
    runs = {prec: run_study(typed.replace(sim=typed.sim.replace(precision=prec)), controllers, n_trials, seed,
                            indices=indices, devices=devices, keep_trials=True) for prec in ("float64", "float32")}
    ts = 1.0 / float(typed.sim.servo_rate_hz)
    out = {c: compare_settling(runs["float64"]["per_trial"][c], runs["float32"]["per_trial"][c], typed.tolerances_nm,
                               ts, window_samples) for c in controllers}
    return {"float64": runs["float64"], "float32": runs["float32"], "agreement": out}
