"""Running a Monte Carlo study at fleet scale: bounded memory, checkpoints, many processes.

:func:`niasa_jax.montecarlo.iter_chunks` yields every per-trial field of every chunk.  The summary
statistics (:func:`niasa_jax.montecarlo.summarize`) need only the settling times, so this module keeps
only *compact* per-trial arrays per controller:

    settle_time   float[N, K]  (the study's precision; +inf = not settled) — what summarize() reads
    settle_index  int32[N, K]  first sample inside the band for good (n_steps if never)

That is 12 bytes per trial and tolerance in float64 (72 MB per million trials and controller for six
bands), and the statistics computed from them are *exactly* those of the full arrays: the same
values in the same trial order go into the same NumPy reductions.

On top of that:

* **checkpoints** (:class:`Checkpoint`): each finished chunk's compact arrays are written atomically
  (temporary file + rename) under a manifest that identifies the run; a rerun of the same run
  recomputes only the missing chunks.  A chunk holds trials ``indices[j*C:(j+1)*C]`` for the padded
  chunk size ``C`` recorded in the manifest.
* **per-trial streaming** (:func:`write_per_trial_chunk`, :func:`load_per_trial`): every field of
  every chunk to one ``.npz`` per chunk, written atomically, so nothing per-trial has to fit in memory.
* **many processes** (:func:`split_indices`, :func:`gather_compact`): process ``i`` of ``P`` simulates
  a contiguous slice of the trial indices on its own local devices; since a trial's numbers depend
  only on (seed, index), the split changes no trial, and concatenating the slices in process order
  gives exactly the single-process arrays.

Host-side NumPy and file I/O only; the jitted engine is :mod:`niasa_jax.montecarlo`'s.
"""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .errors import NiasaError
from .io_utils import atomic_path, write_json_atomic
from .montecarlo import build_study, iter_chunks, padded_chunk_size, summarize

COMPACT_FIELDS = ("settle_time", "settle_index")
MANIFEST = "manifest.json"
FORMAT = "niasa-checkpoint-1"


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


def config_hash(cfg: dict[str, Any]) -> str:
    """SHA-256 of the resolved config, without ``sim.chunk_size`` (which changes no number)."""
    c = json.loads(json.dumps(cfg))
    c.get("sim", {}).pop("chunk_size", None)
    return hashlib.sha256(json.dumps(c, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def run_identity(cfg: dict[str, Any], controllers: list[str], n_trials: int, seed: int) -> dict[str, Any]:
    """What makes two runs the same run: their numbers are identical trial by trial."""
    return {"config_sha256": config_hash(cfg), "seed": int(seed), "trials": int(n_trials),
            "controllers": list(controllers), "precision": cfg["sim"]["precision"]}


class Checkpoint:
    """A directory of finished chunks: ``manifest.json`` plus ``{controller}-{chunk:06d}.npz``.

    The manifest holds the run identity (:func:`run_identity`) and the layout (padded chunk size,
    this process's slice); opening a directory written by another run raises :class:`NiasaError`.
    Every file is written to a temporary name and renamed, so a process killed at any moment leaves
    only complete chunk files behind.
    """

    def __init__(self, directory: str | Path, identity: dict[str, Any], layout: dict[str, Any]):
        self.dir = Path(directory)
        if self.dir.exists() and not self.dir.is_dir():
            raise NiasaError(f"checkpoint path '{self.dir}' exists and is not a directory")
        self.dir.mkdir(parents=True, exist_ok=True)
        want = {"format": FORMAT, "identity": identity, "layout": layout}
        mpath = self.dir / MANIFEST
        if mpath.exists():
            try:
                have = json.loads(mpath.read_text())
            except json.JSONDecodeError as exc:
                raise NiasaError(f"checkpoint manifest '{mpath}' is not valid JSON ({exc}); delete the directory") from None
            if have.get("identity") != identity:
                diff = sorted(k for k in set(identity) | set(have.get("identity", {}))
                              if have.get("identity", {}).get(k) != identity.get(k))
                raise NiasaError(f"checkpoint directory '{self.dir}' holds a different run (differs in: {', '.join(diff)}); "
                                 "rerun with the arguments it was started with, or use a new --checkpoint directory")
            if have.get("layout") != layout:
                raise NiasaError(f"checkpoint directory '{self.dir}' was written with another chunk layout "
                                 f"({have.get('layout')} vs {layout}); rerun with the same --chunk-size, device count and "
                                 "process split, or use a new --checkpoint directory")
        else:
            write_json_atomic(mpath, want)

    def path(self, controller: str, chunk: int) -> Path:
        return self.dir / f"{controller}-{chunk:06d}.npz"

    def load(self, controller: str, chunk: int, n: int) -> dict[str, np.ndarray] | None:
        """The chunk's compact arrays, or None if it is not finished (or unreadable)."""
        p = self.path(controller, chunk)
        if not p.exists():
            return None
        try:
            with np.load(p) as z:
                out = {k: z[k] for k in COMPACT_FIELDS}
        except (OSError, ValueError, KeyError):
            return None
        return out if all(len(v) == n for v in out.values()) else None

    def save(self, controller: str, chunk: int, arrays: dict[str, np.ndarray]) -> None:
        with atomic_path(self.path(controller, chunk)) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, **{k: arrays[k] for k in COMPACT_FIELDS})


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
            np.savez(f, index=np.asarray(indices), **results)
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
# The bounded-memory run


def run_compact(cfg: dict[str, Any], controllers: list[str], n_trials: int, seed: int, *,
                indices: np.ndarray | None = None, progress: Callable[[int], None] | None = None,
                devices: list[Any] | None = None, checkpoint: str | Path | None = None,
                per_trial: str | Path | None = None, layout_extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Like :func:`niasa_jax.montecarlo.run_montecarlo`, keeping only the compact arrays.

    Args:
        cfg: validated config.
        controllers: controller names; all see the same trials.
        n_trials: trials in the whole run (the run's identity; ``indices`` may be a slice of it).
        seed: the run's seed.
        indices: the trials this process runs (default ``range(n_trials)``).
        progress: called with the number of trials finished (computed or read back).
        devices: local devices to shard over (default all local devices).
        checkpoint: directory for finished chunks (see :class:`Checkpoint`); None = no checkpoint.
        per_trial: directory to stream every per-trial field of every computed chunk to.
        layout_extra: more layout fields for the checkpoint manifest (the process split).

    Returns:
        ``{"compact": {controller: {"settle_time", "settle_index"}}, "seconds", "n_steps",
        "tolerances_nm", "trial_steps_per_s", "chunks": {"computed", "reused", "size"}}``.
    """
    import jax

    tol_nm = [float(t) for t in cfg["sim"]["tolerances_nm"]]
    tol_m = np.asarray(tol_nm) * 1e-9  # the same expression as run_montecarlo: the same bits
    idx = np.arange(n_trials, dtype=np.int64) if indices is None else np.asarray(indices, dtype=np.int64)
    n = len(idx)
    n_dev = len(devices) if devices is not None else jax.local_device_count()
    chunk = padded_chunk_size(cfg["sim"]["chunk_size"], n, n_dev)
    n_chunks = -(-n // chunk)
    ck = None
    if checkpoint is not None:
        layout = {"chunk": chunk, "first": int(idx[0]) if n else 0, "count": n, **(layout_extra or {})}
        ck = Checkpoint(checkpoint, run_identity(cfg, controllers, n_trials, seed), layout)
    if per_trial is not None:
        Path(per_trial).mkdir(parents=True, exist_ok=True)
    K = len(tol_nm)
    compact: dict[str, dict[str, np.ndarray]] = {}
    computed = reused = computed_trials = 0
    n_steps = 0
    t0 = time.perf_counter()
    for c in controllers:
        study, dyn = build_study(cfg, c)
        n_steps = study.n_steps
        arrays = {"settle_time": np.empty((n, K), dtype=np.dtype(study.dtype)),
                  "settle_index": np.empty((n, K), dtype=np.int32)}
        missing = []
        for j in range(n_chunks):
            lo, hi = j * chunk, min((j + 1) * chunk, n)
            got = ck.load(c, j, hi - lo) if ck is not None else None
            if got is not None and per_trial is not None and not per_trial_path(per_trial, c, idx[lo:hi]).exists():
                got = None  # finished, but its per-trial file is not in this --per-trial directory: recompute it
            if got is None:
                missing.append(j)
                continue
            for k in COMPACT_FIELDS:
                arrays[k][lo:hi] = got[k]
            reused += 1
            if progress is not None:
                progress(hi - lo)
        if missing:
            # Only the last chunk can be short, so iter_chunks over the concatenated missing chunks
            # with the same chunk size yields exactly those chunks, one by one.
            todo = np.concatenate([idx[j * chunk:(j + 1) * chunk] for j in missing])
            for off, res in iter_chunks(study, dyn, tol_m, seed, todo, chunk, devices):
                j = missing[off // chunk]
                lo, hi = j * chunk, j * chunk + len(res["settled"])
                for k in COMPACT_FIELDS:
                    arrays[k][lo:hi] = res[k]
                if per_trial is not None:
                    write_per_trial_chunk(per_trial, c, idx[lo:hi], res)
                if ck is not None:
                    ck.save(c, j, res)
                computed += 1
                computed_trials += hi - lo
                if progress is not None:
                    progress(hi - lo)
                del res
        compact[c] = arrays
    seconds = time.perf_counter() - t0
    return {"compact": compact, "seconds": seconds, "n_steps": n_steps, "tolerances_nm": tol_nm,
            # the rate of the simulation itself: trials read back from a checkpoint do not count
            "trial_steps_per_s": computed_trials * n_steps / seconds if seconds > 0 and computed_trials else None,
            "chunks": {"computed": computed, "reused": reused, "size": chunk}}


def summarize_compact(compact: dict[str, np.ndarray], tolerances_nm: list[float]) -> dict[str, Any]:
    """:func:`niasa_jax.montecarlo.summarize` from the compact arrays (it reads only settle_time)."""
    return summarize({"settle_time": compact["settle_time"]}, tolerances_nm)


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


def precision_agreement(cfg: dict[str, Any], controllers: list[str], n_trials: int, seed: int, *,
                        indices: np.ndarray | None = None, devices: list[Any] | None = None,
                        window_samples: int = 1) -> dict[str, Any]:
    """Trial-by-trial agreement of float32 and float64 settling times.

    A trial agrees at a tolerance when both precisions settle (or both do not) and their settling
    samples differ by at most ``window_samples`` servo periods (125 µs each at 8 kHz).

    Returns:
        ``{"float64": run, "float32": run, "agreement": {controller: {tol: {"fraction",
        "mismatches", "max_diff_ms"}}}}`` where ``run`` is :func:`run_compact`'s result.
    """
    runs = {}
    for prec in ("float64", "float32"):
        c = json.loads(json.dumps(cfg))
        c["sim"]["precision"] = prec
        runs[prec] = run_compact(c, controllers, n_trials, seed, indices=indices, devices=devices)
    ts = 1.0 / float(cfg["sim"]["servo_rate_hz"])
    out = {c: compare_settling(runs["float64"]["compact"][c], runs["float32"]["compact"][c], runs["float64"]["tolerances_nm"],
                               ts, window_samples) for c in controllers}
    return {"float64": runs["float64"], "float32": runs["float32"], "agreement": out}
