r"""``identification.identify``: fit the nominal friction model to stage logs (the API the CLI uses).

Example::

    import identification

    result = identification.identify("data/example.mcap")
    print(result.parameters["sigma"]["value"], result.parameters["sigma"]["ci95"])  # N/m
    result.save("nominal.json")  # what `niasa montecarlo --nominal` reads

One code path for ``niasa identify`` and a script: :func:`identify` loads and prepares every log
(force timing from the log's ``stage.force_timing`` metadata unless given), fits all of them in one
batched computation, computes 95 % intervals and the identifiability and model-error checks, and
returns an :class:`Identification` holding the JSON document the CLI writes.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import sys
import time
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from niasa_jax.errors import NiasaError

from .mcap import StageLog, encoder_quantum, force_timing_of, load_log
from .fit import physical
from .inverse_dynamics import DEFAULT_CUTOFF_FRACTION, PARAM_NAMES, Prepared, concatenate, decimate, prepare

__all__ = ["Identification", "identify", "DEFAULT_CUTOFF_FRACTION", "APPROXIMATION_CUTOFF_RATIO", "DRIVE_CUTOFF_RATIOS", "METHODS",
           "drive_cutoffs", "fit_probes", "fit_with_drive", "probe_cutoffs", "probe_preps", "prerolling_resonance"]

APPROXIMATION_CUTOFF_RATIO = 4.0 / 3.0  # the second fit's cutoff, for the intervals' approximation part
#: the smooth drive's cutoff candidates, × the derivative cutoff (``identification.inverse_dynamics``: drive
#: bandwidth); the fit keeps the one with the least squared force residual
DRIVE_CUTOFF_RATIOS = (1.0, 1.5, 2.0, 8.0 / 3.0)
MAX_CUTOFF_FRACTION = 0.45  # no cutoff (derivative or drive) above this fraction of the sample rate
METHODS = ("auto", "inverse_dynamics", "simulation_error", "both", "prediction_error")
#: the inverse-dynamics fit a simulation-error fit of a rate-limited log starts from: derivatives
#: low-passed at this fraction of the rate (the default 0.15 drops the pre-rolling resonance there)
SIMFIT_START_CUTOFF_FRACTION = 0.4
AUTO_MAX_WINDOWS = 400  # windows of the automatic simulation-error fit (evenly spread; its cost grows with them)
ALIASES = {"fc": "f_c", "f-c": "f_c", "force_offset": "offset", "b": "viscous", "m": "mass"}
JSON_NAMES = {"sigma": "sigma", "f_c": "f_c", "mass": "mass", "viscous": "viscous", "offset": "force_offset"}


@dataclasses.dataclass(frozen=True)
class Identification:
    """What :func:`identify` found.

    Attributes:
        document: the JSON-ready result, as ``niasa identify --out`` writes it: for one log
            ``{"parameters", "fit", "log", "diagnostics", "nominal", "options", ...}``; for several
            ``{"logs": [...], "pooled": {...} (if pooled), "nominal", "options", ...}``.  Every
            parameter entry has ``value``, ``unit`` (SI: σ N/m, F_C N, m kg, b N·s/m, offset N),
            ``ci95``, ``identified`` and, when not identified, ``reason`` and ``failed_checks``.
        prepared: the prepared logs (host-side arrays, for plots and further analysis).
        params: each log's fitted parameters, natural units, order ``PARAM_NAMES`` (L, 5).
    """

    document: dict
    prepared: tuple[Prepared, ...]
    params: np.ndarray

    @property
    def entry(self) -> dict:
        """The block the nominal model comes from: the single log's, or the pooled fit's."""
        d = self.document
        return d.get("pooled") or (d["logs"][0] if "logs" in d else d)

    @property
    def parameters(self) -> dict:
        """``{name: {"value", "unit", "ci95", "identified", ...}}`` of :attr:`entry` (JSON names:
        sigma, f_c, mass, viscous, force_offset)."""
        return self.entry["parameters"]

    @property
    def nominal(self) -> dict:
        """The ``nominal`` block (``sigma_hat_N_per_m``, ``f_c_hat_N``, ``usable``, ``reason``)."""
        return self.document["nominal"]

    @property
    def fit(self) -> dict:
        """The fit report of :attr:`entry` (errors, iterations, convergence, seconds)."""
        return self.entry["fit"]

    def to_json(self) -> dict:
        """The JSON document (NumPy scalars as Python numbers, non-finite floats as None)."""
        return _clean(self.document)

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write :meth:`to_json` to ``path`` atomically (temporary file, then rename)."""
        from niasa_jax.io_utils import write_json_atomic

        write_json_atomic(path, self.to_json())

    def plot(self, path: str | os.PathLike[str]) -> None:
        """The report figure (measured vs predicted force, pre-rolling loops, residuals) to ``path``."""
        from .report import plot_report

        labels = [os.path.basename(str(e["log"].get("path") or f"log {i}")) for i, e in enumerate(self.document.get("logs", [self.document]))]
        plot_report(str(path), list(zip(labels, self.prepared, self.params)))


def _as_log(item, mapping: Mapping[str, Any]) -> StageLog:
    if isinstance(item, StageLog):
        return item
    path = os.fspath(item)
    if not os.path.exists(path):
        raise NiasaError(f"{path}: no such file")
    return load_log(path, **mapping)


def _names(fit: Iterable[str] | str) -> tuple[str, ...]:
    items = fit.split(",") if isinstance(fit, str) else list(fit)
    return tuple(ALIASES.get(n.strip(), n.strip()) for n in items if n.strip())


def prepare_log(log: StageLog, *, cutoff_hz: float | None = None, play_counts: float = 1.0, decimate_by: int = 1,
                drive: str = "smooth", force_timing: str | None = None, drive_cutoff_hz: float | None = None,
                memo: dict | None = None) -> Prepared:
    """A :class:`StageLog` prepared for the fit: force timing from ``force_timing`` or the log's
    metadata, low-pass at ``cutoff_hz`` [Hz] (default ``DEFAULT_CUTOFF_FRACTION`` × rate) — the
    smooth drive at ``drive_cutoff_hz`` (default the same) —, filtered at the full rate, then
    decimated by ``decimate_by``.  ``memo``: a dict kept across the prepares of this log
    (:func:`~identification.inverse_dynamics.prepare`: its low-passed position formed once)."""
    q = encoder_quantum(log.position, log.metadata)
    fc = cutoff_hz if cutoff_hz else DEFAULT_CUTOFF_FRACTION * log.sample_rate_hz
    prep = prepare(log.t, log.position, log.force, segments=log.segments, sample_rate_hz=log.sample_rate_hz, cutoff_hz=fc,
                   quantum_m=q, play_counts=play_counts, drive=drive, force_timing=force_timing_of(log.metadata, force_timing),
                   command=log.command, drive_cutoff_hz=drive_cutoff_hz, memo=memo)
    return decimate(prep, int(decimate_by))


def drive_cutoffs(cutoff_hz: float, sample_rate_hz: float, drive: str = "smooth", drive_cutoff_hz: float | None = None) -> list[float | None]:
    """The drive cutoffs [Hz] a fit tries: ``drive_cutoff_hz`` alone when given (or ``[None]`` for a
    drive without a low-pass), else :data:`DRIVE_CUTOFF_RATIOS` × ``cutoff_hz``, at most
    :data:`MAX_CUTOFF_FRACTION` × the rate (the derivative cutoff itself always first)."""
    if drive not in ("smooth", "smooth_play"):
        return [None]
    if drive_cutoff_hz is not None:
        return [float(drive_cutoff_hz)]
    top = MAX_CUTOFF_FRACTION * sample_rate_hz
    out = [float(cutoff_hz)]
    for r in DRIVE_CUTOFF_RATIOS[1:]:
        c = min(r * cutoff_hz, top)
        if c > out[-1] * 1.01:
            out.append(c)
    return out


def prerolling_resonance(prep: Prepared, p: np.ndarray) -> dict:
    r"""The pre-rolling resonance of fitted parameters ``p`` (natural (5,)) against what the
    derivative filter of ``prep`` resolves.

    Resonance $f_{pr} = \sqrt{2\sigma/m}/2\pi$ [Hz]: just after a reversal from sliding the Dahl
    stiffness dF/dx = σ(1 − sF/F_C) is 2σ (at F = −sF_C), its largest; mid-transition (F = 0) it is σ,
    √(σ/m)/2π, 1/√2 of it.  Where f_pr lies above the derivative cutoff, the low-passed acceleration
    and velocity lose the pre-rolling dynamics and the inverse-dynamics fit is biased whatever the
    friction model: the log's rate limits it (``above_cutoff``)."""
    sigma, m = float(p[0]), float(p[2])
    f = math.sqrt(2.0 * sigma / m) / (2.0 * math.pi) if sigma > 0 and m > 0 and math.isfinite(sigma / m) else math.nan
    return {"prerolling_resonance_hz": f, "definition": "sqrt(2 sigma / m) / (2 pi)", "derivative_cutoff_hz": float(prep.cutoff_hz),
            "sample_rate_hz": float(prep.sample_rate_hz), "above_cutoff": bool(f > prep.cutoff_hz),
            # the simulation-error fit integrates at most 16 substeps per period: it resolves a
            # resonance up to about the sample rate (omega h <= 0.4); above it (a displacement-driven
            # rig whose mass the log does not see) it cannot help
            "simulation_error_resolves": bool(f <= prep.sample_rate_hz)}


def rate_hint(res: dict) -> str:
    """The model-error hint of a log whose pre-rolling resonance lies above the derivative cutoff."""
    return (f"the pre-rolling resonance sqrt(2 sigma/m)/2pi = {res['prerolling_resonance_hz']:.0f} Hz lies above the derivative "
            f"filter's cutoff {res['derivative_cutoff_hz']:.0f} Hz of this {res['sample_rate_hz']:.0f} Hz log: its rate, not the friction "
            "model, limits the inverse-dynamics fit (--method simulation_error fits without derivatives)")


def fit_with_drive(logs: list[StageLog], opts, *, cutoff_hz: float | None = None, drive_cutoff_hz: float | None = None,
                   approximation: bool = True, play_counts: float = 1.0, decimate_by: int = 1, drive: str = "smooth",
                   force_timing: str | None = None, keep_probes: bool = True) -> dict:
    """Fit each log with its drive cutoffs (:func:`drive_cutoffs`, from the narrowest) and keep the
    one with the least squared force residual; with ``approximation`` also fit the derivative
    filter's probes (4/3 and 3/4 of both cutoffs) of the kept one, for the intervals.

    Batches: the first candidate (the drive at the derivative cutoff), ``opts.starts`` starts each;
    then the next wider drive of each log whose residual fell at the last step, warm-started from
    its best fit, until it rises or the candidates end; last, the probes of each log's kept
    candidate, one start each warm-started from its fit (:func:`fit_probes`).

    Memory: one prepared copy of a log is alive at a time: the best candidate so far is dropped
    while a wider one is tried (its fit is what the wider one is compared with) and prepared again
    at the end (prepare is deterministic: the same arrays); with ``keep_probes`` False and one log
    the probes too are prepared, fitted and dropped one at a time, the kept candidate dropped
    meanwhile (only the probes' fits are returned).

    Returns a dict: ``preps`` and ``results`` (the kept candidate per log), ``alts``/``lows``
    (prepared probes, empty without ``approximation`` or ``keep_probes``) with ``alt_results``/``low_results``, and
    ``drive`` (per log: mode, kept cutoff, how it was chosen, each candidate's rms residual [N]),
    ``probe_starts`` (per log and probe: ``"warm"``, or ``"warm+multi"`` where the warm start did
    not converge), ``compile_seconds`` (all its batches).
    """
    from .fit import fit_logs

    kw: dict[str, Any] = dict(play_counts=play_counts, decimate_by=decimate_by, drive=drive, force_timing=force_timing)
    fcs = [cutoff_hz if cutoff_hz else DEFAULT_CUTOFF_FRACTION * lg.sample_rate_hz for lg in logs]
    cuts = [drive_cutoffs(fc, lg.sample_rate_hz, drive, drive_cutoff_hz) for fc, lg in zip(fcs, logs)]
    # each log's low-passed position at its derivative cutoff formed once for its prepares there (the
    # first drive, the wider ones, the kept one again: prepare's memo); one log at a time holds it
    memos: list[dict | None] = [{} for _ in logs] if len(logs) == 1 else [None] * len(logs)
    preps = [prepare_log(lg, cutoff_hz=fc, drive_cutoff_hz=c[0], memo=memos[i], **kw) for i, (lg, fc, c) in enumerate(zip(logs, fcs, cuts))]
    results = fit_logs(preps, opts)
    compile_s = results[0].compile_seconds  # the first batch compiles (or loads) the fit program; the later ones reuse it
    n = len(logs)
    tried = [[(preps[i].drive_cutoff_hz, results[i])] for i in range(n)]
    best = [0] * n
    held: list[Prepared | None] = list(preps)  # each log's best candidate, None while a wider one is tried
    best_cuts = [(p.cutoff_hz, p.drive_cutoff_hz) for p in preps]  # the best candidate's cutoffs (for the probes)
    del preps
    # widen the drive while the residual falls (one batch per step, each warm-started from the log's
    # best so far); the residual against the drive cutoff has one minimum on the logs measured
    for step in range(1, max(len(c) for c in cuts)):
        go = [i for i in range(n) if step < len(cuts[i]) and best[i] == step - 1]
        if not go:
            break
        for i in go:  # only its fit is needed to compare: prepared again below if it stays the best (memory)
            held[i] = None
        cand = [prepare_log(logs[i], cutoff_hz=fcs[i], drive_cutoff_hz=cuts[i][step], memo=memos[i], **kw) for i in go]
        wider = fit_logs(cand, opts, start_from=[tried[i][best[i]][1].params for i in go])
        compile_s += wider[0].compile_seconds
        for i, p, r in zip(go, cand, wider):
            tried[i].append((p.drive_cutoff_hz, r))
            if np.isfinite(r.mse) and r.mse < tried[i][best[i]][1].mse:
                best[i] = step
                held[i] = p  # each log's best candidate so far
                best_cuts[i] = (p.cutoff_hz, p.drive_cutoff_hz)
        del cand, p
    info = []
    for i in range(n):
        info.append({"mode": drive, "cutoff_hz": tried[i][best[i]][0],
                     "chosen_by": ("least residual" if len(cuts[i]) > 1 else
                                   ("--drive-cutoff-hz" if drive_cutoff_hz is not None else "fixed")),
                     "candidates": [{"cutoff_hz": c, "rms_residual_N": float(np.sqrt(r.mse))} for c, r in tried[i]]})
        results[i] = tried[i][best[i]][1]
    alts: list = []
    lows: list = []
    alt_r: list = []
    low_r: list = []
    how: list = []
    lazy = approximation and not keep_probes and n == 1
    if lazy:  # one probe alive at a time, and not the kept candidate beside it (memory): the same fits
        held[0] = None
        makers = [functools.partial(prepare_log, logs[0], **c, **kw) for c in probe_cutoffs(logs[0].sample_rate_hz, *best_cuts[0])]
        fitted, how, c_s = fit_probes(makers, [results[0].params] * 2, opts)
        compile_s += c_s
        alt_r, low_r, how = fitted[:1], fitted[1:], [how]
    # a candidate dropped while a wider one or the probes were fitted is prepared again (the same arrays)
    preps = [p if p is not None else prepare_log(logs[i], cutoff_hz=fcs[i], drive_cutoff_hz=cuts[i][best[i]], memo=memos[i], **kw)
             for i, p in enumerate(held)]
    del held, memos
    if approximation and not lazy:
        pr = [probe_preps(lg, p, **kw) for lg, p in zip(logs, preps)]
        alts, lows = [a for a, _ in pr], [b for _, b in pr]
        fitted, how, c_s = fit_probes(alts + lows, [r.params for r in results] * 2, opts)
        compile_s += c_s
        alt_r, low_r = fitted[:n], fitted[n:]
        how = [[how[i], how[n + i]] for i in range(n)]
    return {"preps": preps, "results": results, "alts": alts, "lows": lows, "alt_results": alt_r, "low_results": low_r,
            "drive": info, "probe_starts": how, "compile_seconds": compile_s}


def probe_preps(log: StageLog, prep: Prepared, **kw) -> tuple[Prepared, Prepared]:
    """The derivative filter's probes of a prepared log: the log prepared again at
    :data:`APPROXIMATION_CUTOFF_RATIO` × and ÷ both its cutoffs (derivative and drive; at most
    :data:`MAX_CUTOFF_FRACTION` × the rate)."""
    hi, lo = (prepare_log(log, **c, **kw) for c in probe_cutoffs(log.sample_rate_hz, prep.cutoff_hz, prep.drive_cutoff_hz))
    return hi, lo


def probe_cutoffs(sample_rate_hz: float, cutoff_hz: float, drive_cutoff_hz: float | None) -> tuple[dict, dict]:
    """The cutoffs [Hz] of :func:`probe_preps`' two probes of a log prepared at ``cutoff_hz`` and
    ``drive_cutoff_hz`` (its ``Prepared`` fields), as keywords of :func:`prepare_log`."""
    top = MAX_CUTOFF_FRACTION * sample_rate_hz
    dc = drive_cutoff_hz
    return ({"cutoff_hz": min(cutoff_hz * APPROXIMATION_CUTOFF_RATIO, top),
             "drive_cutoff_hz": None if dc is None else min(dc * APPROXIMATION_CUTOFF_RATIO, top)},
            {"cutoff_hz": cutoff_hz / APPROXIMATION_CUTOFF_RATIO,
             "drive_cutoff_hz": None if dc is None else dc / APPROXIMATION_CUTOFF_RATIO})


def fit_probes(probes: Sequence[Prepared | Callable[[], Prepared]], start_from: list[np.ndarray], opts) -> tuple[list, list[str], float]:
    """Fit the probes (the same logs at other derivative cutoffs), one start each warm-started from
    ``start_from`` (their log's fitted parameters, natural (5,)): a probe is a local re-fit of the
    same optimum under a slightly other filter, so the fit's own optimum is the start, and the
    multi-start around the initial guess buys nothing once it converges (measured on the coverage
    logs: ``benchmarks/identify_coverage.py --probe-starts``).  A probe whose warm start does not
    converge, or ends outside the physical range, is fitted again with ``opts.starts`` starts and
    keeps the lower objective of the two (the multi-start's where the warm one left the range).
    Returns the results, how each was started (``"warm"`` or ``"warm+multi"``) and the compile
    seconds.

    A probe may be given as a function that prepares it (no arguments): the probes are then
    prepared, fitted and dropped one at a time (memory: one probe's arrays alive, not all), each
    padded as the batch of all of them would pad it (:func:`_fit_one_at_a_time`), so the fits are
    the same; a probe fitted again is prepared again."""
    from .fit import fit_logs

    if not probes:
        return [], [], 0.0
    if any(callable(p) for p in probes):
        warm, compile_s = _fit_one_at_a_time(probes, start_from, opts)
    else:
        warm = fit_logs(probes, opts, start_from=start_from)
        compile_s = warm[0].compile_seconds
    how = ["warm"] * len(probes)
    valid = [bool(physical(r.params) and np.isfinite(r.objective)) for r in warm]
    again = [i for i, r in enumerate(warm) if not (r.converged and valid[i])]
    if again:
        multi = fit_logs([_made(probes[i]) for i in again], opts)
        compile_s += multi[0].compile_seconds
        for i, r in zip(again, multi):
            how[i] = "warm+multi"
            if not valid[i] or (np.isfinite(r.objective) and r.objective < warm[i].objective):
                warm[i] = r  # the lower objective; a warm fit outside the physical range never stays
    return warm, how, compile_s


def _made(probe):
    return probe() if callable(probe) else probe


def _fit_one_at_a_time(probes: Sequence[Prepared | Callable[[], Prepared]], start_from: list[np.ndarray], opts) -> tuple[list, float]:
    """The warm fits of :func:`fit_probes`, one probe prepared at a time.  A batch pads every log to
    the largest of each field's length (:func:`~identification.inverse_dynamics.pad_lengths`), and
    the padding is part of the compiled program: each probe is padded to the largest seen so far,
    and where a later probe is longer (its branch increments: the count depends on the filter) the
    ones before it are fitted again at its padding, so every fit is padded as in the one batch."""
    from .fit import fit_logs
    from .inverse_dynamics import pad_lengths

    out: list = [None] * len(probes)
    lengths: tuple | None = None
    compile_s, k = 0.0, 0
    while k < len(probes):
        p = _made(probes[k])
        mine = pad_lengths([p.traj])
        if lengths is not None and any(a is not None and a > b for a, b in zip(mine, lengths)):
            lengths = tuple(None if a is None else max(a, b) for a, b in zip(mine, lengths))
            k = 0  # the earlier probes again, at the longer padding (rare)
            continue
        lengths = lengths or mine
        (out[k],) = fit_logs([p], opts, start_from=[start_from[k]], lengths=lengths)
        compile_s += out[k].compile_seconds
        del p
        k += 1
    return out, compile_s


def identify(logs, *, fit: Iterable[str] | str = PARAM_NAMES, fixed: Mapping[str, float] | None = None, pooled: bool = False,
             force_timing: str | None = None, cutoff_hz: float | None = None, interval: str = "jackknife",
             approximation: bool = True, method: str = "auto", starts: int = 3, max_iter: int = 200,
             optimizer: str = "lm", adam_steps: int = 150, drive: str = "smooth", play_counts: float = 1.0, decimate_by: int = 1,
             drive_cutoff_hz: float | None = None, model_check: bool = True, models: Iterable[str] | str | None = None, verbose: bool = False,
             mapping: Mapping[str, Any] | None = None) -> Identification:
    """Fit σ [N/m], F_C [N], m [kg], b [N·s/m] and a force offset [N] to one or several stage logs.

    Args:
        logs: a path to an MCAP stage log, a :class:`identification.StageLog`, or a list of them.
        fit: the parameters to fit (names ``sigma, f_c, mass, viscous, offset``, a list or a
            comma-separated string); the others stay at ``fixed`` (or 1 kg / 0).
        fixed: values of parameters held fixed, natural units, e.g. ``{"mass": 1.8}``.
        pooled: with several logs, also fit one shared parameter set (the nominal model).
        force_timing: ``"zoh"`` (the logged force is held until the next sample) or ``"sampled"``
            (an instantaneous measurement); default each log's ``stage.force_timing``, else zoh.
        cutoff_hz: low-pass cutoff for velocity and acceleration [Hz]; default 0.15 × sample rate.
        interval: how the 95 % intervals are computed (``identification.intervals``):
            ``"jackknife"`` (default, leave-one-move-out), ``"sandwich"``, ``"bootstrap"`` or
            ``"gauss_newton"``.
        approximation: also fit at 4/3 and at 3/4 of the cutoff and add the larger difference to the
            intervals as the derivative filter's systematic part (two more fits, one start each,
            warm-started from the log's fit: :func:`fit_probes`; measured to be needed for coverage
            on noise-free logs, ``docs/identification.md``).
        method: ``"auto"`` (default): the inverse dynamic model, and where the log's pre-rolling
            resonance lies above the derivative cutoff (:func:`prerolling_resonance`: a 1–2 kHz
            log) the simulation-error fit instead, whose values, intervals and verdicts replace
            the inverse-dynamics ones (``method`` and ``method_reason`` in the result say so);
            ``"inverse_dynamics"``; ``"simulation_error"`` (multiple shooting from the
            inverse-dynamics estimate, :mod:`identification.simfit`; values and intervals
            replaced, the inverse-dynamics verdicts kept) or ``"both"`` (the simulation-error
            estimates beside the default ones, with where they disagree).
        starts, max_iter: starts per log and iterations at most (:class:`identification.fit.FitOptions`).
        optimizer: ``"lm"`` (default: Levenberg–Marquardt on the force residuals) or ``"adam_lbfgs"``
            (optax Adam, then L-BFGS, on their mean square; ``adam_steps`` Adam steps first);
            ``docs/identification.md`` compares them.
        drive, play_counts: what drives the friction state (:func:`identification.inverse_dynamics.prepare`).
        drive_cutoff_hz: low-pass cutoff of the smooth drive [Hz]; default: chosen per log, the one
            of :data:`DRIVE_CUTOFF_RATIOS` × the cutoff whose fit leaves the least squared force
            residual (:func:`fit_with_drive`; ``fit.drive`` in the result says which and why).
        decimate_by: keep every k-th sample after filtering.
        model_check: run the residual-structure check that can mark σ not identified.
        models: friction-model candidates to compare on held-out moves (:mod:`identification.model_choice`;
            names ``dahl, dahl_shape, lugre, maxwell_slip``, a list or a comma-separated string):
            adds ``models``, ``preferred_model``, ``preferred_reason``, ``heldout_split`` and the
            nominal block's ``friction`` and ``stage``; ``"dahl"`` scores the Dahl fit alone on
            held-out moves; default ``None``: no held-out fits (they cost two more fits, doubling
            the time of a default identify), ``friction``/``stage`` still written from the Dahl fit.  With several logs the comparison needs ``pooled`` (it runs on the
            logs concatenated).
        verbose: progress lines on stderr.
        mapping: log-mapping keywords of :func:`identification.load_log` (topics, fields, ...).

    Returns:
        an :class:`Identification` (``.parameters``, ``.nominal``, ``.fit``, ``.save(path)``).

    Raises:
        NiasaError: a log that cannot be read, or an option out of range (one line each).

    The computation runs in float64 whatever JAX's global setting (a scoped ``jax.enable_x64``):
    nanometres on a 0.1 m stroke do not survive float32.
    """
    import jax

    with jax.enable_x64(True):
        return _identify(logs, fit=fit, fixed=fixed, pooled=pooled, force_timing=force_timing, cutoff_hz=cutoff_hz,
                         interval=interval, approximation=approximation, method=method, starts=starts, max_iter=max_iter,
                         optimizer=optimizer, adam_steps=adam_steps, drive=drive, play_counts=play_counts, decimate_by=decimate_by,
                         drive_cutoff_hz=drive_cutoff_hz,
                         model_check=model_check, models=models, verbose=verbose, mapping=mapping)


def _identify(logs, *, fit, fixed, pooled, force_timing, cutoff_hz, interval, approximation, method, starts, max_iter,
              optimizer, adam_steps, drive, play_counts, decimate_by, drive_cutoff_hz, model_check, models, verbose,
              mapping) -> Identification:
    from .fit import FitOptions, fit_logs, fit_pooled, validate_options
    from .intervals import INTERVAL_METHODS
    from .model_choice import compare_models, heldout_masks, nominal_friction, parse_models
    from .report import analyse, fit_block, log_summary, nominal_block

    t_start = time.perf_counter()
    items = [logs] if isinstance(logs, (str, os.PathLike, StageLog)) else list(logs)
    if not items:
        raise NiasaError("identify: no logs given")
    fixed_t = tuple((ALIASES.get(k, k), float(v)) for k, v in (fixed or {}).items())
    opts = FitOptions(fit=_names(fit), fixed=fixed_t, starts=int(starts), max_iter=int(max_iter), optimizer=optimizer,
                      adam_steps=int(adam_steps),
                      verbose=verbose)
    validate_options(opts)
    if cutoff_hz is not None and not cutoff_hz > 0:
        raise NiasaError(f"--cutoff-hz must be > 0, got {cutoff_hz}")
    if drive_cutoff_hz is not None and not drive_cutoff_hz > 0:
        raise NiasaError(f"--drive-cutoff-hz must be > 0, got {drive_cutoff_hz}")
    if not play_counts >= 0:
        raise NiasaError(f"--play-counts must be >= 0, got {play_counts}")
    if interval not in INTERVAL_METHODS:
        raise NiasaError(f"--interval must be one of {', '.join(INTERVAL_METHODS)}, got {interval!r}")
    if method not in METHODS:
        raise NiasaError(f"--method must be one of {', '.join(METHODS)}, got {method!r}")
    if force_timing is not None:
        force_timing_of(None, force_timing)  # validates
    model_names = parse_models(models) if models is not None else None

    loaded, infos = [], []
    for item in items:
        log = _as_log(item, mapping or {})
        loaded.append(log)
        src = "--force-timing" if force_timing else ("metadata stage.force_timing" if "force_timing" in log.metadata.get("stage", {}) else "default")
        infos.append({"path": log.path, "segments": len(log.segments), "gaps": len(log.gaps), "force_timing_source": src,
                      "warnings": list(log.warnings)})
        if verbose:
            print(f"loaded {log.path}: {log.t.size} samples, {log.sample_rate_hz:g} Hz, {len(log.segments)} segment(s), "
                  f"force timing {force_timing_of(log.metadata, force_timing)} ({src})", file=sys.stderr)
    from . import store  # the pooled fit and the model comparison hold the logs whole: a long log gets one line, not an OOM kill

    n_all, rate = sum(int(log.t.size) for log in loaded), loaded[0].sample_rate_hz
    if pooled and len(loaded) > 1:
        store.refuse_whole("--pooled", n_all, "the logs have", "identify each log on its own (without --pooled; --fleet tabulates "
                           "the machines' spread), or pool shorter logs")
    if model_names is not None and (pooled or len(loaded) == 1):
        store.refuse_whole("--models", n_all, "the log has" if len(loaded) == 1 else "the logs have",
                           f"compare the models on windows of the log (--window {int(store.STORE_SAMPLES / rate)} or less at "
                           f"{rate:g} Hz: each window identified on its own)")
    t_fit = time.perf_counter()
    # each log at its drive cutoffs, the one with the least residual kept, and its copies filtered at 4/3
    # and at 3/4 of the cutoffs: the filter's systematic part for the intervals
    # without a pooled fit or a model comparison only the probes' fitted values are read: their arrays
    # are not kept (memory)
    fd = fit_with_drive(loaded, opts, cutoff_hz=cutoff_hz, drive_cutoff_hz=drive_cutoff_hz, approximation=approximation,
                        play_counts=play_counts, decimate_by=decimate_by, drive=drive, force_timing=force_timing,
                        keep_probes=pooled or model_names is not None)
    preps, main, alt, low, alts, lows = fd["preps"], fd["results"], fd["alt_results"], fd["low_results"], fd["alts"], fd["lows"]
    if not pooled and model_names is None:
        alts, lows = [], []
        fd["alts"] = fd["lows"] = []
    folds = []  # the Dahl fit on each held-out fold's fitting moves (identification.model_choice)
    if model_names is not None and "dahl" in model_names and len(preps) == 1:
        folds = [preps[0]._replace(traj=preps[0].traj._replace(weight=preps[0].traj.weight * w)) for w in heldout_masks(preps[0])[0]]
    # a batch of its own (the optimiser's stopping looks at the whole batch, and the main fit must not
    # depend on it)
    dahl_folds = fit_logs(folds, opts) if folds else None
    compile_s = fd["compile_seconds"] + (dahl_folds[0].compile_seconds if dahl_folds else 0.0)
    entries, rates = [], []
    for i, (prep, res, info) in enumerate(zip(preps, main, infos)):
        rate = prerolling_resonance(prep, res.params)
        rates.append(rate)
        a = analyse(prep, res, opts, interval=interval, p_alt=[alt[i].params, low[i].params] if alt else None,
                    model_check=model_check, model_hint=rate_hint(rate) if rate["above_cutoff"] else None)
        entries.append({"parameters": a["parameters"], "fit": {**fit_block(res, opts), "drive": fd["drive"][i],
                                                          **({"probe_starts": fd["probe_starts"][i]} if fd["probe_starts"] else {})},
                        "log": log_summary(info, prep), "diagnostics": {**a["diagnostics"], "prerolling_resonance": rate},
                        "method": "inverse_dynamics"})
    if method != "inverse_dynamics":
        for entry, log, prep, res, rate in zip(entries, loaded, preps, main, rates):
            if method == "auto" and not (rate["above_cutoff"] and rate["simulation_error_resolves"]):
                continue
            start = res.params
            if rate["above_cutoff"] or method == "prediction_error":  # the start: derivatives that keep the resonance (the default cutoff drops it)
                hi = prepare_log(log, cutoff_hz=SIMFIT_START_CUTOFF_FRACTION * log.sample_rate_hz, play_counts=play_counts,
                                 decimate_by=decimate_by, drive=drive, force_timing=force_timing)
                sres = fit_logs([hi], opts)[0]
                compile_s += sres.compile_seconds
                if physical(sres.params):
                    start = sres.params
            if method == "prediction_error":
                compile_s += _adopt_prediction_error(entry, log, prep, start, opts, verbose)
                continue
            sim = _simulation_entry(prep, res, opts, verbose, start=start, required=method == "simulation_error", label=log.path,
                                    max_windows=AUTO_MAX_WINDOWS if method == "auto" else None, hold=method == "auto")
            if sim is None:  # auto or both: no windows to fit; the inverse-dynamics result stands, with why
                entry["method_reason"] = (f"{method}: {'the pre-rolling resonance lies above the derivative cutoff, but ' if method == 'auto' else ''}"
                                          "no simulation-error fit could run (too few windows without sliding, or no start inside "
                                          "the physical range)")
                continue
            compile_s += sim["fit"]["compile_seconds"]
            if method == "auto":
                _adopt_simulation(entry, sim, rate)
            elif method == "simulation_error":
                for name, e in sim["parameters"].items():  # keep the identifiability verdicts, replace value and interval
                    if name in entry["parameters"] and not entry["parameters"][name].get("fixed"):
                        entry["parameters"][name].update(value=e["value"], ci95=e["ci95"])
                entry["method"] = "simulation_error"
                _refuse_by_sim_fit_check(entry, sim)
            else:  # both: where the two methods' intervals do not overlap
                sim["disagree"] = [n for n, e in sim["parameters"].items()
                                   if e["ci95"] and entry["parameters"][n].get("ci95") and not entry["parameters"][n].get("fixed")
                                   and (e["ci95"][0] > entry["parameters"][n]["ci95"][1] or e["ci95"][1] < entry["parameters"][n]["ci95"][0])]
            entry["simulation_error"] = sim
    pooled_entry = None
    if pooled and len(preps) > 1:
        pres = fit_pooled(preps, opts)
        compile_s += pres.compile_seconds
        p_alt = [fit_pooled(alts, opts).params, fit_pooled(lows, opts).params] if alts else None
        cat = concatenate(preps)
        a = analyse(cat, pres, opts, interval=interval, p_alt=p_alt, model_check=model_check)
        pooled_entry = {"parameters": a["parameters"], "fit": fit_block(pres, opts),
                        "log": {"paths": [i["path"] for i in infos], "samples": int(cat.position.size), "logs": len(preps)},
                        "diagnostics": a["diagnostics"], "method": "inverse_dynamics"}
    selection = None
    nominal_entry = entries[0] if len(entries) == 1 else pooled_entry
    if model_names is not None and nominal_entry is not None:  # held-out model comparison (identification.model_choice)
        one = len(preps) == 1
        selection = compare_models(preps[0] if one else concatenate(preps), (alts[0] if one else concatenate(alts)) if alts else None,
                                   model_names, opts, interval=interval, dahl_entry=nominal_entry, dahl_folds=dahl_folds, verbose=verbose)
        compile_s += sum(m["compile_seconds"] for m in selection["models"].values())
    run_s = time.perf_counter() - t_fit - compile_s

    if len(entries) == 1:
        doc = dict(entries[0])
        doc["nominal"] = nominal_block(entries[0])
    else:
        doc = {"logs": entries}
        if pooled_entry is not None:
            doc["pooled"] = pooled_entry
        doc["nominal"] = nominal_block(pooled_entry, several=True)
    if selection is not None:
        doc.update(selection)
    doc["nominal"] = nominal_friction(doc["nominal"], nominal_entry, selection)
    doc["compile_seconds"] = compile_s
    doc["run_seconds"] = run_s
    doc["options"] = {"fit": list(opts.fit), "fixed": dict(opts.fixed), "starts": opts.starts, "max_iter": opts.max_iter,
                      "optimizer": opts.optimizer, "adam_steps": opts.adam_steps, "cutoff_hz": cutoff_hz, "force_timing": force_timing, "interval": interval,
                      "approximation": approximation, "method": method, "models": list(model_names or []), "drive": drive, "drive_cutoff_hz": drive_cutoff_hz, "play_counts": play_counts,
                      "decimate": decimate_by, "total_seconds": time.perf_counter() - t_start}
    return Identification(document=doc, prepared=tuple(preps), params=np.stack([r.params for r in main]))


def _simulation_entry(prep: Prepared, res, opts, verbose: bool, start: np.ndarray | None = None, required: bool = True,
                      label: str | None = None, max_windows: int | None = None, hold: bool = False) -> dict | None:
    """Simulation-error fit from ``start`` (default the inverse-dynamics estimate); its values,
    intervals and where the two methods disagree (intervals that do not overlap).  A log without
    enough windows: NiasaError when ``required``, else None.

    ``hold`` (method auto on a rate-limited log): first the mass and the viscous coefficient held at
    the inverse dynamics' ``res.params``, which such a log resolves (its moves' accelerations lie
    far below the derivative cutoff; :func:`_simulation_inconsistency`), and σ, F_C and the offset
    fitted from the start's σ × :data:`HOLD_SIGMA_STARTS` on the same windows, the least misfit
    kept (``fit.held_start``); then all five freed from there, on those windows — the fit that
    method auto's gates judge.  Freed, m and b trade against σ along the direction that shrinks
    the plant's response to the logged force's noise, which the plant never felt (an output-error
    fit with a noisy input is biased so: measured on a 1 kHz fit-check log from the truth, m +5 %,
    σ +3.5 % at 0.01 N; m +56 %, σ +37 % at 0.05 N; held, σ +0.3 % and +2.5 %); the held fit alone
    has no gate against a false minimum (the mass check), so it is only the start."""
    from .fit import physical
    from .report import PARAM_UNITS
    from .simfit import SimFitOptions, fit_simulation
    from .simfit import intervals as sim_intervals

    mask = opts.fit_mask()
    p0 = res.params if start is None else start
    if not physical(p0):
        if not required:
            return None
        raise NiasaError(f"{label or 'log'}: no simulation-error fit: the inverse-dynamics estimate to start from is outside the physical "
                         f"range ({', '.join(f'{n} {v:.3g}' for n, v in zip(PARAM_NAMES, p0))})")
    try:
        sopts = SimFitOptions() if max_windows is None else SimFitOptions(max_windows=max_windows)
        held_fit = None
        if hold and mask[0]:
            ph = np.asarray(p0, np.float64).copy()
            held = [i for i in (2, 3) if mask[i] and math.isfinite(res.params[i]) and (i == 3 or res.params[i] > 0)]
            ph[held] = np.asarray(res.params)[held]
            mh = np.asarray(mask, bool).copy()
            mh[held] = False
            hres = fit_simulation(prep, ph, mh, sopts, verbose=verbose)
            for f in HOLD_SIGMA_STARTS[1:]:
                alt = fit_simulation(prep, ph * np.array([f, 1.0, 1.0, 1.0, 1.0]), mh, sopts, verbose=verbose,
                                     windows=(hres.window, hres.starts))
                if alt.cost < hres.cost:
                    hres = alt._replace(dropped=hres.dropped)
            held_fit = {JSON_NAMES[n]: float(v) for n, v in zip(PARAM_NAMES, hres.params)}
            held_fit.update(rms_counts=hres.rms_counts, iterations=hres.iterations, converged=hres.converged)
            # then everything free from there, on the same windows (outliers at its own optimum dropped too,
            # the local states being solved afresh): the gates judge this fit
            # (from the start instead where the held fit ran a parameter out of the physical range: fuzz case 197, sigma -> inf)
            sres = fit_simulation(prep, hres.params if physical(hres.params) else p0, mask, sopts, verbose=verbose,
                                  windows=(hres.window, hres.starts), prune=True)
            sres = sres._replace(dropped=hres.dropped + sres.dropped, seconds=hres.seconds + sres.seconds,
                                 compile_seconds=hres.compile_seconds + sres.compile_seconds)
        else:
            sres = fit_simulation(prep, p0, mask, sopts, verbose=verbose)
    except NiasaError as exc:
        if required:
            raise NiasaError(f"{label or 'log'}: {exc}") from None
        return None
    ci = sim_intervals(sres)
    params: dict[str, dict[str, Any]] = {}
    for i, name in enumerate(PARAM_NAMES):
        lohi = ci.get(name)
        params[JSON_NAMES[name]] = {"value": float(sres.params[i]), "unit": PARAM_UNITS[name],
                                    "ci95": [float(lohi[0]), float(lohi[1])] if lohi and all(map(math.isfinite, lohi)) else None}
    for name, e in params.items():  # the simulation-error fit's own verdict: a finite interval at most +-50 %
        i = list(JSON_NAMES.values()).index(name)
        if not mask[i]:
            continue
        lo, hi = (e["ci95"] or (math.nan, math.nan))
        v = e["value"]
        rel = (0.5 * math.log(hi / lo) if PARAM_NAMES[i] in ("sigma", "f_c", "mass") and lo > 0 and hi > 0
               else 0.5 * (hi - lo) / max(abs(v), sres.ref.get(PARAM_NAMES[i], 1.0))) if e["ci95"] else math.inf
        e["rel_half_width"] = rel
        e["identified"] = bool(math.isfinite(rel) and rel <= 0.5)
        if not e["identified"]:
            e["reason"] = f"simulation error: 95% interval too wide (relative half-width {rel:.3g} > 0.5)"
        if PARAM_NAMES[i] in ("sigma", "f_c", "mass") and not (math.isfinite(v) and v > 0):  # ran past floating point or to 0
            e["identified"], e["reason"] = False, f"simulation error: the fit drove {name} to {v:.3g}, outside the physical range"
    from .simfit import fit_check as sim_fit_check
    from .simfit import force_noise

    raw = prep.raw_force if prep.raw_force is not None else prep.traj.force
    check = sim_fit_check(sres.moments, force_noise(raw, prep.traj.weight), float(sres.params[0]),
                          float(sres.params[1]), prep.quantum_m if prep.quantum_m > 0 else 1e-9) if sres.moments else None
    from .simfit import sliding_level

    fc_ci = params["f_c"]["ci95"]
    slide = sliding_level(prep, sres.params, (fc_ci[0], fc_ci[1]) if fc_ci else None) if mask[1] else None
    return {"parameters": params, "start": {JSON_NAMES[n]: float(v) for n, v in zip(PARAM_NAMES, p0)}, "fit_check": check,
            "shape_test": sres.shape, "sliding_level": slide,
            "fit": {"rms_counts": sres.rms_counts, "iterations": sres.iterations, "converged": sres.converged, "windows": sres.windows,
                    "window_samples": sres.window, "substeps": sres.substeps, "seconds": sres.seconds, "compile_seconds": sres.compile_seconds,
                    "windows_misfit": int(np.sum(sres.window_rms > 1.0)), "windows_dropped": sres.dropped,
                    "held_start": held_fit}}


#: σ starts of the held simulation-error fit (method auto), × the start's σ (_simulation_entry)
HOLD_SIGMA_STARTS = (1.0, 0.8, 1.25)
#: the simulation-error mass may differ from the inverse dynamics' by its combined 3-sigma plus this (log ratio)
MASS_AGREEMENT = 0.02
#: whether a converged, consistent simulation-error fit of a rate-limited log that passes its fit check,
#: shape test and sliding-level check (identification.simfit.fit_check, shape_test, sliding_level) makes
#: a usable nominal.  True by measurement (benchmarks/identify_fit_check.py --rates 1000 / 2000 and its
#: wrong-law effects at 1 kHz with 20 and 8 moves and at 2 kHz): every wrong-law log is refused (the
#: LuGre law without a Stribeck fall, which the lean rule passes, by the shape test's resolution rule),
#: and the correct-model 1-2 kHz logs usable are all within sigma 3 %, F_C 1 %
#: (results/identify_fit_check_*.json).
CERTIFY_SIMULATION_ERROR = True


def _simulation_inconsistency(inv: dict, sim: dict) -> str | None:
    """Why a simulation-error fit of a rate-limited log cannot be trusted, or None.

    The inverse dynamics cannot resolve the pre-rolling resonance at such a rate, but it does
    resolve the mass (the moves' accelerations lie far below the derivative cutoff): measured on
    the 1 kHz benchmark logs within 0.3 % of the truth, as the good simulation-error fits are.  A
    simulation-error fit whose mass disagrees with it beyond both intervals, or whose viscous
    term is negative beyond its interval (a damper that feeds energy in), has not found the
    plant: a false minimum of the windows' misfit (measured at 2 kHz: m 3.8 kg for 1.8, σ +140 %).
    """
    mi, ms = inv.get("mass", {}), sim.get("mass", {})
    if mi.get("identified") and not mi.get("fixed") and mi.get("ci95") and ms.get("ci95"):
        (a, b), (c, d) = mi["ci95"], ms["ci95"]
        if min(a, b, c, d) > 0 and mi["value"] > 0 and ms["value"] > 0:
            sd = math.hypot(0.5 * math.log(b / a), 0.5 * math.log(d / c)) / 1.96
            gap = abs(math.log(ms["value"] / mi["value"]))
            if gap > 3.0 * sd + MASS_AGREEMENT:
                return (f"its mass {ms['value']:.4g} kg [{c:.4g}, {d:.4g}] contradicts the inverse dynamics' "
                        f"{mi['value']:.4g} kg [{a:.4g}, {b:.4g}], which this rate resolves: a false minimum, not the plant")
    vs = sim.get("viscous", {})
    if vs.get("ci95") and vs["ci95"][1] < 0:
        return (f"its viscous coefficient {vs['value']:.4g} N*s/m is negative beyond its interval [{vs['ci95'][0]:.4g}, "
                f"{vs['ci95'][1]:.4g}] (a damper feeding energy in): a false minimum, not the plant")
    return None


def _refuse_friction(entry: dict, why: str, gate: str) -> None:
    """σ and F_C (where fitted) not identified for the simulation-error gate ``gate``, with ``why``."""
    for name in ("sigma", "f_c"):
        cur = entry["parameters"].get(name)
        if cur is not None and not cur.get("fixed"):
            cur["identified"] = False
            cur["reason"] = f"simulation error: {why}"
            cur["failed_checks"] = list(cur.get("failed_checks", [])) + [f"simulation_error.{gate}"]


def _model_gates(sim: dict) -> dict[str, str | None]:
    """The simulation-error fit's model checks in order — its fit check, the omitted-shape score
    test and the sliding level (:mod:`identification.simfit`) — each's refusal reason, or None where
    it passed or was not computed."""
    from .simfit import fit_check_reason, shape_test_reason, sliding_level_reason

    out: dict[str, str | None] = {}
    for gate, reason in (("fit_check", fit_check_reason), ("shape_test", shape_test_reason), ("sliding_level", sliding_level_reason)):
        check = sim.get(gate)
        out[gate] = None if not check or check["passed"] else reason(check)
    return out


def _refuse_by_sim_fit_check(entry: dict, sim: dict) -> None:
    """``method="simulation_error"``: the first refused model check of the simulation-error fit
    (:func:`_model_gates`) marks σ and F_C not identified ("model does not explain the log"),
    whatever the kept verdicts said."""
    failed, why = next(((k, v) for k, v in _model_gates(sim).items() if v is not None), (None, None))
    if why:
        _refuse_friction(entry, why, failed)


def _adopt_simulation(entry: dict, sim: dict, rate: dict) -> None:
    """``method="auto"`` on a rate-limited log: the simulation-error values, intervals and
    verdicts replace the inverse-dynamics ones (those kept under ``inverse_dynamics``)."""
    entry["inverse_dynamics"] = {"parameters": {n: dict(e) for n, e in entry["parameters"].items()}}
    for name, e in sim["parameters"].items():
        cur = entry["parameters"].get(name)
        if cur is None or cur.get("fixed"):
            continue
        keep = {k: cur[k] for k in ("value", "unit") if k in cur}
        cur.clear()
        cur.update(keep, value=e["value"], ci95=e["ci95"], identified=e["identified"], rel_half_width=e.get("rel_half_width"))
        if not e["identified"]:
            cur["reason"] = e["reason"]
            cur["failed_checks"] = ["simulation_error.interval_width"]
    entry["method"] = "simulation_error"
    fit = sim.get("fit", {})
    # the gates in order; the first that fails gives the reason (all are recorded)
    gates = {"consistency": _simulation_inconsistency(entry["inverse_dynamics"]["parameters"], sim["parameters"]),
             # measured (benchmarks/identify_fit_check.py --rates 1000): unconverged fits were usable with sigma
             # -7 ... +12 % on 13 of 24 correct-model 1 kHz logs; a value that may be that far off is no nominal model
             "converged": None if fit.get("converged", True) else
             (f"the fit stopped at its {fit.get('iterations')} iterations without converging (rms {fit.get('rms_counts', math.nan):.3g} "
              "encoder counts over its windows): its values are reported, not certified"),
             **_model_gates(sim),
             "certified": None if CERTIFY_SIMULATION_ERROR else
             ("simulation-error fits are not certified (identification.api.CERTIFY_SIMULATION_ERROR): its values are reported, "
              "not certified")}
    # a model check that did not run (the shape test on a fit outside the physical range, a sliding level with no
    # F_C fitted) is recorded as skipped, not as passed
    sim["gates"] = {k: "skipped" if k in ("fit_check", "shape_test", "sliding_level") and not sim.get(k) else v is None
                    for k, v in gates.items()}
    failed, why = next(((k, v) for k, v in gates.items() if v is not None), (None, None))
    if why:  # the friction values of a fit that contradicts what the log resolves are not a nominal model
        _refuse_friction(entry, why, failed)
        sim["consistency"] = {"passed": False, "reason": why}
    else:
        sim["consistency"] = {"passed": True}
    p = [sim["parameters"][n]["value"] for n in ("sigma", "f_c", "mass")]
    f_sim = math.sqrt(2.0 * p[0] / p[2]) / (2.0 * math.pi) if p[0] > 0 and p[2] > 0 else math.nan
    entry["method_reason"] = (f"auto: {rate_hint(rate).split(':')[0]} ({f_sim:.0f} Hz at the simulation-error estimate); the inverse "
                              "dynamic model cannot resolve it, so sigma, F_C, m, b and the offset are fitted by simulation error "
                              "(no derivatives)")


def _adopt_prediction_error(entry: dict, log, prep: Prepared, start: np.ndarray, opts, verbose: bool) -> float:
    """``method="prediction_error"``: the Kalman (prediction-error) fit of :mod:`identification.pem`
    replaces the inverse-dynamics values, intervals and verdicts (those kept under
    ``inverse_dynamics``), with its own verdict (:func:`identification.pem.fit_prepared`); the
    block under ``prediction_error``.  Returns its compile seconds."""
    from .fit import physical
    from .pem import fit_prepared

    if not all(opts.fit_mask()):
        raise NiasaError(f"{log.path}: --method prediction_error fits sigma, F_C, m, b and the offset together; --fit/--fix are not supported with it")
    if len(log.segments) > 1:
        raise NiasaError(f"{log.path}: --method prediction_error filters one continuous record; the log has {len(log.segments)} segments (gaps)")
    if not physical(start):
        raise NiasaError(f"{log.path}: no prediction-error fit: its start is outside the physical range "
                         f"({', '.join(f'{n} {v:.3g}' for n, v in zip(PARAM_NAMES, start))}); the fit needs every one of "
                         "them physical and cannot hold one fixed: use --method inverse_dynamics (with --mass if the log "
                         "does not resolve the mass)")
    block = fit_prepared(prep, start, verbose=verbose)
    entry["inverse_dynamics"] = {"parameters": {n: dict(e) for n, e in entry["parameters"].items()}}
    for name, e in block["parameters"].items():
        cur = entry["parameters"].get(name)
        if cur is None:
            continue
        keep = {k: cur[k] for k in ("unit",) if k in cur}
        cur.clear()
        cur.update(keep, value=e["value"], ci95=e["ci95"], identified=e["identified"], rel_half_width=e.get("rel_half_width"))
        if not e["identified"]:
            cur["reason"] = e.get("reason", "prediction error: no finite interval")
            cur["failed_checks"] = e.get("failed_checks", ["prediction_error.interval_width"])
    entry["method"] = "prediction_error"
    entry["method_reason"] = ("prediction_error (requested): sigma, F_C, m, b and the offset by maximum likelihood with a Kalman predictor, "
                              "the logged force's noise an input disturbance")
    entry["prediction_error"] = block
    return float(block["fit"]["compile_seconds"])


def _clean(obj):
    """JSON-safe: NumPy scalars -> Python, non-finite floats -> None."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _clean(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj
