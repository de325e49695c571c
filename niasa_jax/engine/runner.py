"""The Python API of a Monte Carlo study: :func:`montecarlo` and :func:`trace`.

``niasa montecarlo`` is a thin layer over :func:`montecarlo` (one code path): the same study and
seed give the same JSON from the shell and from Python.

    import niasa_jax as nj
    result = nj.montecarlo(nj.Study(), trials=2000, seed=1)
    result.summary["niasa"]["3"]["mean_ms"]       # mean settling time to ±3 nm [ms]
    result.reduction_pct["3"], result.reduction_ci95_pct["3"]
    result.to_json()                              # the CLI's JSON
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import platform
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Sequence

from ..errors import NiasaError
from ..config.study import Study

if TYPE_CHECKING:
    import numpy as np

CONTROLLER_SETS = {"pid": ("pid",), "niasa": ("niasa",), "pi_tau": ("pi_tau",), "both": ("pid", "niasa"),
                   "all": ("pid", "pi_tau", "niasa")}
KEEP_TRIALS_UP_TO = 100_000  # default for keep_trials: per-trial arrays are 12 bytes per trial, band and controller


def _controllers(controllers: str | Sequence[str]) -> tuple[str, ...]:
    from .batch import CONTROLLERS

    if isinstance(controllers, str):
        if controllers in CONTROLLER_SETS:
            return CONTROLLER_SETS[controllers]
        controllers = [controllers]
    out = tuple(controllers)
    bad = [c for c in out if c not in CONTROLLERS]
    if bad or not out or len(set(out)) != len(out):
        raise NiasaError(f"controllers must be distinct names out of {', '.join(CONTROLLERS)} "
                         f"(or one of {', '.join(CONTROLLER_SETS)}), got {controllers!r}")
    return out


def check_until_ci(controllers: Sequence[str], until_ci: float | None, processes: int = 1) -> None:
    """Refuse an ``until_ci`` that cannot work: not a positive number, no reduction to measure, several processes."""
    if until_ci is None:
        return
    if isinstance(until_ci, bool) or not (isinstance(until_ci, (int, float)) and until_ci > 0 and math.isfinite(until_ci)):
        raise NiasaError(f"until_ci must be a positive number of percentage points, got {until_ci!r}")
    if "niasa" not in controllers or not ({"pid", "pi_tau"} & set(controllers)):
        raise NiasaError("--until-ci / until_ci needs a reduction to measure: run niasa with pid or pi_tau "
                         "(--controller both or all)")
    if processes > 1:
        raise NiasaError("--until-ci / until_ci runs in one process (it decides after every chunk); drop "
                         "--coordinator, or run a fixed number of trials")


def _is_int(v: Any) -> bool:
    import numbers

    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def _seed(v: Any) -> int:
    """The run's seed: an integer in [0, 2**32) (the engine carries it as a uint32)."""
    if not _is_int(v) or not 0 <= v < 2**32:
        raise NiasaError(f"seed must be an integer from 0 to 2**32 - 1 (4294967295), got {v!r}")
    return int(v)


def _positive_int(name: str, v: Any) -> int:
    if not _is_int(v) or v < 1:
        raise NiasaError(f"{name} must be a positive integer, got {v!r}")
    return int(v)


@dataclasses.dataclass(frozen=True, eq=False)
class MonteCarloResult:
    """The result of :func:`montecarlo`.

    Attributes:
        study: the :class:`~niasa_jax.Study` that ran.
        trials: trials run (fewer than asked when ``until_ci`` stopped early).
        seed: the seed; trial ``i`` draws from ``fold_in(key(seed), i)``.
        controllers: the controllers, all on the same trials.
        summary: ``{controller: {band: stats}}`` — the JSON's ``controllers`` block; ``stats`` has
            ``mean_ms``, ``std_ms``, ``mean_se_ms``, ``median_ms``, ``p95_ms`` [ms],
            ``settled_fraction`` and ``unsettled``; bands are nanometres as strings (``"3"``).
        reductions: every ``reduction_pct*`` block with its ``reduction_ci95_pct*`` interval
            [percentage points], as in the JSON.
        settle_time_s: ``{controller: float[trials, bands]}`` settling times [s] (+inf = not
            settled) when the per-trial arrays were kept (``keep_trials``), else None.
        settle_index: ``{controller: int32[trials, bands]}`` the first servo sample inside the band
            for good (``n_steps`` if never), or None.
        stats: ``{controller: SettleStats}``, the exact mergeable statistics behind ``summary``.
        info: timing and provenance: ``seconds`` (the whole call), ``compile_seconds``,
            ``run_seconds`` (without compilation), ``trial_steps_per_s`` (computed chunks over
            ``run_seconds``), ``n_steps``, devices, processes, checkpoint, per-trial directory,
            ``until_ci``, ``output_errors``.
    """

    study: Study
    trials: int
    seed: int
    controllers: tuple[str, ...]
    summary: dict[str, dict[str, dict[str, Any]]]
    reductions: dict[str, dict[str, Any]]
    settle_time_s: dict[str, np.ndarray] | None
    settle_index: dict[str, np.ndarray] | None
    stats: dict[str, Any]
    info: dict[str, Any]

    @property
    def reduction_pct(self) -> dict[str, float | None]:
        """PID → PID + NIASA: 100 (1 − mean_niasa/mean_pid) per band [%] (needs both controllers)."""
        return self.reductions.get("reduction_pct", {})

    @property
    def reduction_ci95_pct(self) -> dict[str, list[float] | None]:
        """The paired 95 % interval [lo, hi] of every :attr:`reduction_pct` [percentage points]."""
        return self.reductions.get("reduction_ci95_pct", {})

    def to_json(self) -> dict[str, Any]:
        """The result as the JSON document ``niasa montecarlo --out`` writes (a plain dict)."""
        from .stats import CI_METHOD

        i = self.info
        doc: dict[str, Any] = {"trials": self.trials, "seed": self.seed, "config": self.study.to_json_config(),
                               "controllers": self.summary,
                               **self.reductions}
        if any(k.startswith("reduction_ci95") for k in self.reductions):
            doc["ci_method"] = CI_METHOD
        doc.update({k: i[k] for k in ("seconds", "compile_seconds", "run_seconds", "trial_steps_per_s", "devices", "host")})
        for k in ("processes", "checkpoint", "per_trial", "until_ci", "output_errors"):
            if i.get(k):
                doc[k] = i[k]
        return doc

    def write_json(self, path: str | Path) -> None:
        """Write :meth:`to_json` to ``path`` atomically (temporary file, then rename)."""
        from ..io_utils import write_json_atomic

        write_json_atomic(path, self.to_json())

    def plot(self, path: str | Path | None = None, title: str | None = None) -> Any:
        """The paper's Fig. 10 (mean ± std settling time per band): saved to ``path``, or returned as
        a matplotlib figure when ``path`` is None."""
        from ..plots.settling import settling_figure

        return settling_figure(self.summary, None if path is None else str(path),
                               title=title or f"{self.trials} simulated moves, seed {self.seed}")


def montecarlo(study: Study | None = None, trials: int = 2000, seed: int = 0,
               controllers: str | Sequence[str] = ("pid", "niasa"), *, until_ci: float | None = None,
               keep_trials: bool | None = None, checkpoint: str | Path | None = None,
               per_trial: str | Path | None = None, progress: bool | Callable[[int], None] = False,
               devices: list[Any] | None = None, note: Callable[[str], None] | None = None) -> MonteCarloResult:
    """Run a fleet Monte Carlo study: every controller on the same seeded move-and-settle trials.

    Args:
        study: the :class:`~niasa_jax.Study` (default ``Study()``, the paper's experiment).
        trials: number of trials (with ``until_ci``: the most to run).
        seed: trial ``i`` draws its parameters from ``fold_in(key(seed), i)``: a trial's result
            depends only on (seed, i), bit for bit, whatever the chunk size, device or process count.
        controllers: names out of ``pid``, ``pi_tau``, ``niasa``, or ``"both"`` (pid + niasa) / ``"all"``.
        until_ci: run chunk after chunk (deterministic, at most ``trials``) until every reduction's
            95 % interval has a half-width below this many percentage points.  A study stopped at N
            trials gives exactly the numbers of an N-trial study.
        keep_trials: keep the per-trial settling arrays (``settle_time_s``, ``settle_index``);
            default: when ``trials`` <= 100,000.  The statistics never need them (memory flat in N).
        checkpoint: a directory for finished chunks: a rerun of the same study recomputes only what
            it cannot verify there; one run at a time (locked).
        per_trial: a directory to stream every per-trial field to, one ``.npz`` per chunk.
        progress: True for a progress bar on stderr (a terminal), or a callable given each chunk's trial count.
        devices: local JAX devices to shard over (default all; ``niasa_jax.configure()`` gives one per core).
        note: called with one-line notes (a stale checkpoint lock taken over, a chunk recomputed, an
            output that failed during the run); default: ignored.

    Returns:
        a :class:`MonteCarloResult`.  Under ``jax.distributed`` (several processes) every process
        runs its slice of the trials and every process gets the merged result.

    Runs with float64 enabled (``jax.enable_x64``) whatever the global JAX setting, as ``niasa`` does.
    """
    import jax

    from .fleet import run_study, split_indices, summaries
    from .batch import padded_chunk_size
    from .budget import check_budget, check_trials
    from ..progress import Progress

    t0 = time.perf_counter()
    study = Study() if study is None else study
    if not isinstance(study, Study):
        raise NiasaError(f"study must be a niasa_jax.Study (Study.from_toml / Study.from_dict), got {type(study).__name__}")
    trials = _positive_int("trials", trials)
    seed = _seed(seed)
    ctrls = _controllers(controllers)
    check_until_ci(ctrls, until_ci)
    nproc, pid = jax.process_count(), jax.process_index()
    check_until_ci(ctrls, until_ci, nproc)
    keep = trials <= KEEP_TRIALS_UP_TO if keep_trials is None else bool(keep_trials)
    check_trials(trials)  # before split_indices allocates their indices
    indices = split_indices(trials, nproc, pid)
    chunk = padded_chunk_size(int(study.sim.chunk_size), len(indices), len(devices) if devices is not None else jax.local_device_count())
    # refuse what cannot fit before anything is allocated or compiled; say what was clamped, what is long
    for line in check_budget(study, trials, len(ctrls), chunk, keep_trials=keep).notes:
        (note or (lambda m: None))(line)
    bar = (contextlib.nullcontext() if callable(progress) else
           Progress(len(indices) * len(ctrls), "trials", enabled=None if progress and pid == 0 else False))
    with jax.enable_x64(True):
        with bar:
            res = run_study(study, ctrls, trials, int(seed), devices=devices,
                            progress=progress if callable(progress) else bar.update,  # type: ignore[union-attr]
                            checkpoint=checkpoint, per_trial=per_trial, keep_trials=keep, until_ci=until_ci, note=note)
        stats, pairs = res["stats"], res["paired"]  # every process's, merged
        compact = res.get("per_trial")
        blocks = summaries(stats, pairs)
        devices_info = {"count": len(devices) if devices is not None else jax.local_device_count(),
                        "backend": jax.default_backend()}
        devices_total = jax.device_count()
    trials_run = res["trials_run"]
    info: dict[str, Any] = {
        "seconds": time.perf_counter() - t0, "compile_seconds": res["compile_seconds"], "run_seconds": res["run_seconds"],
        "trial_steps_per_s": res["trial_steps_per_s"], "n_steps": res["n_steps"], "devices": devices_info,
        "host": platform.node(), "chunks": res["chunks"], "until_ci": res["until_ci"], "output_errors": res["output_errors"],
        "processes": {"count": nproc, "devices_total": devices_total} if nproc > 1 else None,
        "checkpoint": {"dir": str(checkpoint), **res["chunks"]} if checkpoint is not None else None,
        "per_trial": str(per_trial) if per_trial is not None else None,
    }
    return MonteCarloResult(
        study=study, trials=trials_run, seed=int(seed), controllers=ctrls, summary=blocks.pop("controllers"),
        reductions=blocks, stats=stats, info=info,
        settle_time_s=None if compact is None else {c: compact[c]["settle_time"] for c in ctrls},
        settle_index=None if compact is None else {c: compact[c]["settle_index"] for c in ctrls})


@dataclasses.dataclass(frozen=True, eq=False)
class Traces:
    """Full per-sample traces of a few trials (:func:`trace`).

    ``data[controller][field]``: arrays ``[len(indices), n_steps]`` for the per-sample fields —
    ``t`` [s], ``reference``, ``position``, ``measurement`` (relative to each move's target) [m],
    ``force``, ``friction_force`` [N], ``velocity`` [m/s] — and ``[len(indices), ...]`` for the
    trial's draws (``sigma`` [N/m], ``f_c`` [N], ``mass`` [kg], ``mass_error``, ``direction``,
    ``start`` [m], ``duration`` [s]) and its metrics (``result_settle_time`` [s], ...).
    """

    study: Study
    seed: int
    indices: tuple[int, ...]
    data: dict[str, dict[str, np.ndarray]]

    def settling_error_nm(self, controller: str) -> tuple[np.ndarray, np.ndarray]:
        """(time after the profile end [ms], measured error r − x_meas [nm]), each [trials, n_steps]."""
        d = self.data[controller]
        return (d["t"] - d["duration"][:, None]) * 1e3, (d["reference"] - d["measurement"]) * 1e9

    def plot(self, path: str | Path | None = None, tol_nm: float | None = None) -> Any:
        """The settling errors of the traced trials, one panel each: saved to ``path`` or returned."""
        from ..plots.settling import traces_figure

        tol = min(self.study.tolerances_nm) if tol_nm is None else float(tol_nm)
        return traces_figure(self.data, list(self.indices), tol, None if path is None else str(path))


def trace(study: Study | None = None, indices: Sequence[int] = (0,), seed: int = 0,
          controllers: str | Sequence[str] = ("pid", "niasa")) -> Traces:
    """Full traces of trials ``indices`` of the study with ``seed`` (the same trials :func:`montecarlo` runs).

    Memory is n_steps × 7 floats per trial and controller: ask for a few trials, not thousands.
    """
    import jax

    from .batch import trace_trials
    from .budget import check_trace_budget

    study = Study() if study is None else study
    seed = _seed(seed)
    idx = tuple(int(i) for i in indices)
    if not idx or min(idx) < 0:
        raise NiasaError(f"indices must be trial numbers >= 0, got {indices!r}")
    ctrls = _controllers(controllers)
    check_trace_budget(study, len(idx), len(ctrls))
    with jax.enable_x64(True):
        data = {c: trace_trials(study, c, int(seed), list(idx)) for c in ctrls}
    return Traces(study=study, seed=int(seed), indices=idx, data=data)
