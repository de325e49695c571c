"""What a study will cost, before anything is allocated or compiled: memory, trial-steps, time.

A study's host memory grows with its record (the exact settling statistics keep one histogram bin
per servo step and band, :class:`~niasa_jax.engine.stats.SettleStats`), with its trials (the trial
indices; the per-trial arrays when kept) and with its chunk (the per-trial results of one chunk on
the device and the host).  :func:`check_budget` refuses a study whose estimate does not fit in this
machine's memory, naming the keys that drive it, and returns the numbers (and one-line notes: a
clamped chunk size, a run that will take hours) for the caller to say up front.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from typing import Any

from ..config.study import Study
from ..errors import NiasaError

DEFAULT_CHUNK_SIZE = int(Study().sim.chunk_size)

#: trial indices are folded into the run's key as 32-bit integers (``fold_in(key(seed), i)``)
MAX_TRIALS = 2**32
#: servo steps per second of one controller on a 2-core CPU, float64 (benchmarks/results/montecarlo.json
#: measures 6.2e7 for two controllers together); used only to say "this will take hours" up front
STEPS_PER_S_ESTIMATE = 3e7
LONG_RUN_S = 3600.0
# bytes per (band, servo step) of one controller's statistics: an int64 count and a float64 value
_STATS_BYTES = 16
# bytes per trial and band of one controller's compact results (settle time float64 + index int32),
# host and device copies, plus a few per-trial scalars
_TRIAL_BYTES_PER_BAND = 2 * (8 + 4)
_TRIAL_BYTES = 256


@dataclass(frozen=True)
class Budget:
    """The estimate: ``memory_bytes`` (host, a lower bound; ``stats_bytes`` of it the settling statistics), ``trial_steps`` (servo steps over all
    trials and controllers), ``seconds`` (at :data:`STEPS_PER_S_ESTIMATE`), ``chunk`` (trials per chunk
    as run) and ``notes`` (one line each, for stderr)."""

    memory_bytes: int
    stats_bytes: int
    trial_steps: int
    seconds: float
    chunk: int
    notes: tuple[str, ...]


def physical_memory_bytes() -> int | None:
    """This machine's physical memory, or None where the OS does not say."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):  # pragma: no cover - not POSIX
        return None


def _human(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if abs(n) < 1024 or unit == "PiB":
            return f"{n:.3g} {unit}"
        n /= 1024
    return f"{n:.3g} EiB"  # pragma: no cover


def _duration(s: float) -> str:
    if s < 120:
        return f"{s:.0f} s"
    if s < 7200:
        return f"{s / 60:.0f} min"
    if s < 3 * 86400:
        return f"{s / 3600:.1f} h"
    return f"{s / 86400:.3g} days"


def estimate(study: Study, trials: int, controllers: int, chunk: int, *, keep_trials: bool) -> Budget:
    """The cost of ``trials`` trials of ``study`` for ``controllers`` controllers
    in chunks of ``chunk`` trials (as run, after padding)."""
    sim = study.sim
    n_steps = study.n_steps
    bands = len(sim.tolerances_nm)
    stats = controllers * bands * (n_steps + 1) * _STATS_BYTES
    per_trial = controllers * (bands * _TRIAL_BYTES_PER_BAND + _TRIAL_BYTES)
    memory = stats + 8 * trials + chunk * per_trial + (trials * per_trial if keep_trials else 0)
    steps = trials * n_steps * controllers
    return Budget(int(memory), int(stats), int(steps), steps / STEPS_PER_S_ESTIMATE, int(chunk), ())


def check_trials(trials: int) -> None:
    """Refuse more trials than the key's 32-bit trial counter holds (before their indices are allocated)."""
    if trials > MAX_TRIALS:
        raise NiasaError(f"trials = {trials} exceeds {MAX_TRIALS} (2**32): trial indices are folded into the seed's key "
                         "as 32-bit integers; split the study over seeds")


def check_budget(study: Study, trials: int, controllers: int, chunk: int, *, keep_trials: bool,
                 memory_limit_bytes: int | None = None) -> Budget:
    """Refuse a study that cannot fit (one line naming the keys and the estimate); else the estimate
    with its notes.  ``memory_limit_bytes`` defaults to this machine's physical memory."""
    check_trials(trials)
    b = estimate(study, trials, controllers, chunk, keep_trials=keep_trials)
    limit = physical_memory_bytes() if memory_limit_bytes is None else memory_limit_bytes
    sim = study.sim
    if limit is not None and b.memory_bytes > limit:
        n_steps = study.n_steps
        if b.stats_bytes >= b.memory_bytes / 2:
            why = (f"the settling statistics keep one bin per servo step and band: sim.record_s = {sim.record_s:g} s × "
                   f"sim.servo_rate_hz = {sim.servo_rate_hz:g} Hz = {n_steps:.3g} steps × "
                   f"{len(sim.tolerances_nm)} bands (sim.tolerances_nm) × {controllers} controllers")
        else:
            why = (f"{trials} trials (--trials) in chunks of {chunk} (sim.chunk_size / --chunk-size)"
                   + (", per-trial arrays kept" if keep_trials else ""))
        raise NiasaError(f"the study needs about {_human(b.memory_bytes)} of memory, more than this machine's "
                         f"{_human(limit)}: {why}; shorten the record, lower the rate or run fewer trials")
    notes = []
    asked = int(sim.chunk_size)
    if asked > chunk and asked > trials and asked != DEFAULT_CHUNK_SIZE:  # the default is clamped quietly
        notes.append(f"sim.chunk_size = {asked} is more than the {trials} trials: chunks of {chunk} trials are run "
                     "(the trials rounded up to a multiple of the devices' blocks)")
    if b.seconds > LONG_RUN_S:
        notes.append(f"this study is {b.trial_steps:.3g} trial-steps ({trials} trials × {controllers} controllers × "
                     f"{b.trial_steps // max(trials * controllers, 1)} servo steps): about {_duration(b.seconds)} on a "
                     f"2-core CPU at ~{STEPS_PER_S_ESTIMATE:.0e} steps/s; interrupt with Ctrl-C (--checkpoint DIR resumes)")
    return dataclasses.replace(b, notes=tuple(notes))


#: floats per servo step of one traced trial and controller (:func:`niasa_jax.trace`)
TRACE_FLOATS_PER_STEP = 7


def check_trace_budget(study: Study, traces: int, controllers: int, *, memory_limit_bytes: int | None = None) -> int:
    """Refuse full traces that would not fit in memory (one line); else their bytes."""
    sim = study.sim
    n_steps = study.n_steps
    need = traces * controllers * (n_steps + 1) * TRACE_FLOATS_PER_STEP * 8
    limit = physical_memory_bytes() if memory_limit_bytes is None else memory_limit_bytes
    if limit is not None and need > limit:
        raise NiasaError(f"full traces of {traces} trial(s) × {controllers} controller(s) need about {_human(need)}, more than "
                         f"this machine's {_human(limit)}: {n_steps:.3g} servo steps each (sim.record_s × sim.servo_rate_hz); "
                         "trace fewer trials (--traces) or a shorter record")
    return need
