r"""Fleets and drift: identify many logs one by one, compare the machines, follow friction over time.

Example::

    from identification import fleet

    summary = fleet.identify_fleet(["logs/"], "fleet-out", options={"starts": 1})
    print(fleet.format_fleet_table(summary))      # sigma, F_C per machine, the fleet's spread, flags
    series = fleet.identify_drift(["long.mcap"], "drift-out", window_s=60.0)
    print(fleet.format_drift_table(series))       # sigma(t), F_C(t) with intervals

Each log (or each window of a log) is fitted on its own by :func:`identification.identify` — the
same code path as a single ``niasa identify`` — and its nominal JSON written to the output folder
with a key (SHA-256 of the log's bytes, the options and the window): a rerun does not refit a log
whose nominal is already there under the same key (resumable).  ``num_processes`` > 1 runs the fits
in a pool of spawned worker processes, one log at a time each, and ``logs_per_process`` renews a
worker after that many fits (bounded memory); the per-log results do not depend on either.

The fleet's spread and its outliers (:func:`fleet_summary`), per parameter $p$ (σ, F_C) over the
machines whose fit is usable and $p$ identified, in logarithms (σ and F_C are positive scale
parameters: a relative spread compares across parameters and fleets):

$$m = \operatorname{median}_i \ln p_i,\qquad s = 1.4826\,\operatorname{median}_i |\ln p_i - m|,$$

the fleet band $[e^{m - k s}, e^{m + k s}]$ with $k$ = :data:`OUTLIER_K` = 3.  A machine is flagged
when its whole 95 % interval of $p$ lies outside the band: the difference is then larger than the
fleet's own spread (the median absolute deviation ignores up to half of the fleet drifting; 1.4826
makes $s$ the standard deviation of a normal fleet, where ±3 s holds 99.7 %) and larger than the
machine's estimation uncertainty.  Fewer than :data:`MIN_FLEET` usable fits: no band, no flags.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import statistics
import os
import sys
import time
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from niasa_jax.errors import NiasaError
from niasa_jax.io_utils import file_sha256

__all__ = ["FLEET_PARAMS", "KEY_VERSION", "MAD_SCALE", "MIN_FLEET", "OUTLIER_K", "Task", "drift_series", "find_logs",
           "fleet_document", "fleet_summary", "format_drift_table", "format_fleet_table", "identify_drift", "identify_fleet",
           "plot_drift", "plot_fleet", "process_memory", "run_tasks", "slice_log", "window_bounds"]

OUTLIER_K = 3.0  # half-width of the fleet band in robust standard deviations (module docstring)
MAD_SCALE = 1.0 / statistics.NormalDist().inv_cdf(0.75)  # 1.4826: median absolute deviation -> a normal's standard deviation
MIN_FLEET = 3  # usable fits needed to draw the band
MIN_WINDOW_SAMPLES = 1000  # a shorter --window is refused (a fit needs moves, not a few samples)
FLEET_PARAMS = ("sigma", "f_c")
UNITS = {"sigma": "N/m", "f_c": "N"}
KEY_VERSION = 1  # bump when a nominal written under the same key would differ


@dataclasses.dataclass(frozen=True)
class Task:
    """One fit: the log at ``path`` (or its samples ``window`` = [i0, i1)), written to ``out``."""

    path: str
    name: str  # the machine's (or window's) label
    out: str  # its nominal JSON
    key: str  # SHA-256 of the log's bytes, the options and the window (resume)
    window: tuple[int, int] | None = None
    t0_s: float = 0.0  # start of the log or window on the first log's clock [s]
    duration_s: float = 0.0


# ------------------------------------------------------------------------------------------------
# inputs


def find_logs(items: Iterable[str | os.PathLike[str]]) -> list[str]:
    """The ``.mcap`` files of ``items``: a file as given, a folder's ``*.mcap`` sorted by name."""
    out: list[str] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            found = sorted(str(f) for f in p.glob("*.mcap") if f.is_file())
            if not found:
                raise NiasaError(f"{p}: no .mcap files in this folder")
            out.extend(found)
        elif p.exists():
            out.append(str(p))
        else:
            raise NiasaError(f"{p}: no such file or folder")
    if not out:
        raise NiasaError("no logs given")
    return out




def task_key(log_sha256: str, options: Mapping[str, Any], window: tuple[int, int] | None) -> str:
    """The resume key: SHA-256 of the log's hash, the identify options and the window."""
    blob = json.dumps({"version": KEY_VERSION, "log_sha256": log_sha256, "options": options,
                       "window": list(window) if window else None}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()


def _labels(paths: Sequence[str]) -> list[str]:
    """Output stems: the file names without .mcap, the parent folder's name added where two collide."""
    stems = [Path(p).stem for p in paths]
    out = []
    for p, s in zip(paths, stems):
        out.append(f"{Path(p).parent.name}-{s}" if stems.count(s) > 1 else s)
    if len(set(out)) != len(out):
        dup = sorted({o for o in out if out.count(o) > 1})
        raise NiasaError(f"logs with the same name in folders of the same name: {', '.join(dup)}; rename them")
    return out


def window_bounds(command: np.ndarray | None, t: np.ndarray, window_s: float) -> list[tuple[int, int]]:
    r"""Sample ranges [i0, i1) of windows ``window_s`` [s] long covering the log.

    An edge at $k\,T_w$ is moved to the nearest sample where the command stands still (a dwell), so
    that no move is cut in two; the last window takes the remainder when it is shorter than half a
    window."""
    n = len(t)
    if not (window_s > 0 and math.isfinite(window_s)):
        raise NiasaError(f"--window must be a positive duration in seconds, got {window_s!r}")
    span = float(t[-1] - t[0]) if n else 0.0
    ratio = span / window_s
    if ratio > n / MIN_WINDOW_SAMPLES:
        raise NiasaError(f"--window {window_s:g} s cuts this {span:.3g} s log of {n} samples into windows of fewer than "
                         f"{MIN_WINDOW_SAMPLES} samples; give a longer window")
    count = max(1, int(math.floor(ratio + 0.5)))
    if count == 1:
        return [(0, n)]
    still = None
    if command is not None:
        still = np.flatnonzero(np.diff(command) == 0.0) + 1  # samples whose command equals the previous one
    edges = [0]
    for k in range(1, count):
        i = int(np.searchsorted(t, t[0] + k * window_s))
        if still is not None and len(still):
            j = int(np.searchsorted(still, i))
            cands = [still[c] for c in (j - 1, j) if 0 <= c < len(still)]
            i = int(min(cands, key=lambda c: abs(c - i)))
        if edges[-1] < i < n:
            edges.append(i)
    edges.append(n)
    return list(zip(edges[:-1], edges[1:]))


def slice_log(log: Any, i0: int, i1: int) -> Any:
    """The samples [i0, i1) of a :class:`identification.StageLog` as a StageLog of their own (times
    from the window's first sample, ``t0_ns`` moved to it, segments and gaps cut to it)."""
    t = log.t[i0:i1]
    segs = tuple((max(a, i0) - i0, min(b, i1) - i0) for a, b in log.segments if min(b, i1) > max(a, i0))
    gaps = tuple(dict(g, index=g["index"] - i0) for g in log.gaps if i0 < g["index"] < i1)
    return dataclasses.replace(log, t=t - t[0], t0_ns=int(log.t0_ns + round(float(log.t[i0]) * 1e9)), position=log.position[i0:i1],
                               force=log.force[i0:i1], command=None if log.command is None else log.command[i0:i1],
                               segments=segs, gaps=gaps)


# ------------------------------------------------------------------------------------------------
# fitting (one task per log or window, in this process or a pool)


def _fit_task(task: Task, options: Mapping[str, Any]) -> dict:
    """Fit one task and write its nominal JSON (atomically); returns its row (:func:`machine_row`)."""
    from niasa_jax.io_utils import write_json_atomic

    from .api import identify
    from .mcap import load_log

    opts = dict(options)
    mapping = opts.pop("mapping", None) or {}
    started = time.perf_counter()
    try:
        log = load_log(task.path, **mapping)
        if task.window is not None:
            log = slice_log(log, *task.window)
        doc = identify(log, verbose=False, **opts).to_json()
    except NiasaError as exc:
        return {"name": task.name, "path": task.path, "status": "failed", "error": str(exc), "usable": False,
                "window": list(task.window) if task.window else None, "t0_s": task.t0_s, "duration_s": task.duration_s}
    doc["fleet"] = {"key": task.key, "log": task.path, "window": list(task.window) if task.window else None,
                    "t0_s": task.t0_s, "duration_s": task.duration_s}
    write_json_atomic(task.out, doc)
    row = machine_row(doc, task, status="fitted", seconds=time.perf_counter() - started)
    del doc, log  # the process's memory after the fit, without the fit's own arrays
    return dict(row, process=process_memory())


def process_memory() -> dict | None:
    """This process's id, resident set and its high-water mark [MB] (``/proc/self/status``; None
    where there is none): a fleet row's ``process``, which shows whether a worker grows from log to log."""
    try:
        with open("/proc/self/status") as f:
            fields = dict(line.split(":", 1) for line in f if ":" in line)
        return {"pid": os.getpid(), "rss_mb": int(fields["VmRSS"].split()[0]) / 1024.0,
                "peak_rss_mb": int(fields["VmHWM"].split()[0]) / 1024.0}
    except (OSError, KeyError, ValueError):
        return None


def _reuse(task: Task) -> dict | None:
    """The row of a nominal already written under the task's key, else None."""
    try:
        doc = json.loads(Path(task.out).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(doc, dict) or (doc.get("fleet") or {}).get("key") != task.key:
        return None
    return machine_row(doc, task, status="reused", seconds=0.0)


def _worker_setup(cache_dir: str | None) -> None:
    """A worker's process set-up, as the parent's: float64, and the parent's persistent compilation
    cache (or none), so that a worker loads the programs the parent (or an earlier run) compiled."""
    from niasa_jax.runtime import configure

    configure(cache_dir or False)


def _parent_cache_dir() -> str | None:
    """This process's persistent compilation cache directory, or None when it has none: from
    ``jax.config`` once JAX is imported, else from the environment variables
    :func:`niasa_jax.runtime.configure` sets before that (a worker told None runs without the cache,
    and would compile every program again)."""
    jax = sys.modules.get("jax")
    if jax is not None:
        if not getattr(jax.config, "jax_enable_compilation_cache", False):
            return None
        return getattr(jax.config, "jax_compilation_cache_dir", None) or None
    if os.environ.get("JAX_ENABLE_COMPILATION_CACHE", "").strip().lower() not in ("1", "true", "yes", "on"):
        return None
    return os.environ.get("JAX_COMPILATION_CACHE_DIR") or None


def _fit_indexed(item: tuple[int, Task, dict]) -> tuple[int, dict]:
    i, task, options = item
    return i, _fit_task(task, options)


def run_tasks(tasks: Sequence[Task], options: Mapping[str, Any], *, num_processes: int = 1, logs_per_process: int | None = None,
              verbose: bool = False) -> list[dict]:
    """Fit the tasks not already done (same key) and return every task's row, in task order.

    With ``num_processes`` = 1 and no ``logs_per_process`` the fits run here, one after the other.
    Otherwise a pool of ``num_processes`` spawned worker processes runs them (each a fresh
    interpreter set up as the parent — float64, its compilation cache — fitting one task at a
    time); ``logs_per_process`` replaces a worker by a fresh one after that many fits, which bounds
    its memory: a process keeps every program it compiled (a log whose length, moves or branches
    differ compiles more), so one long-lived process grows with the variety of the logs it fitted.
    Either way each fit is the same :func:`identification.identify` call on the same arrays, so the
    per-log results do not depend on the processes."""
    rows: list[dict | None] = [_reuse(t) for t in tasks]
    todo = [i for i, r in enumerate(rows) if r is None]
    if verbose and len(todo) < len(tasks):
        print(f"identify: {len(tasks) - len(todo)} of {len(tasks)} nominal(s) already in the output folder (same log bytes and options): "
              "not refitted", file=sys.stderr)
    done = 0

    def report(i: int, row: dict) -> None:
        nonlocal done
        rows[i] = row
        done += 1
        if verbose:
            what = row.get("error") if row["status"] == "failed" else f"{row.get('seconds', 0.0):.1f} s"
            print(f"identify: [{done}/{len(todo)}] {tasks[i].name}: {row['status']} ({what})", file=sys.stderr)

    if len(todo) <= 1 or (num_processes <= 1 and not logs_per_process):
        for i in todo:
            report(i, _fit_task(tasks[i], options))
    else:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        with ctx.Pool(min(num_processes, len(todo)), initializer=_worker_setup, initargs=(_parent_cache_dir(),),
                      maxtasksperchild=logs_per_process or None) as pool:
            for i, row in pool.imap_unordered(_fit_indexed, [(i, tasks[i], dict(options)) for i in todo], chunksize=1):
                report(i, row)
    return [r for r in rows if r is not None]


# ------------------------------------------------------------------------------------------------
# rows, the fleet's spread, the drift series


def _param(doc: Mapping[str, Any], name: str) -> dict:
    e = (doc.get("parameters") or {}).get(name) or {}
    ci = e.get("ci95")
    return {"value": e.get("value"), "unit": UNITS[name], "ci95": list(ci) if ci else None, "identified": bool(e.get("identified")),
            **({"reason": e["reason"]} if e.get("reason") else {})}


def machine_row(doc: Mapping[str, Any], task: Task, *, status: str, seconds: float) -> dict:
    """One machine's (or window's) line: σ, F_C with intervals and verdicts, the fit's usability."""
    nom = doc.get("nominal") or {}
    fit = doc.get("fit") or {}
    return {"name": task.name, "path": task.path, "nominal_file": os.path.basename(task.out), "status": status,
            "window": list(task.window) if task.window else None, "t0_s": task.t0_s, "duration_s": task.duration_s,
            "usable": bool(nom.get("usable")), "reason": nom.get("reason", ""), "failed_checks": list(nom.get("failed_checks") or []),
            "converged": bool(fit.get("converged")),
            "samples": (doc.get("log") or {}).get("samples"), "seconds": seconds,
            "parameters": {p: _param(doc, p) for p in FLEET_PARAMS}}


def _judged(row: Mapping[str, Any], p: str) -> bool:
    e = row.get("parameters", {}).get(p) or {}
    return bool(e.get("identified")) and e.get("ci95") is not None and (e.get("value") or 0) > 0 and e["ci95"][0] > 0


def fleet_summary(rows: Sequence[Mapping[str, Any]], *, k: float = OUTLIER_K) -> dict:
    """The fleet's spread per parameter and each machine's flags (module docstring).

    Returns ``{"machines": rows with "flags" added, "spread": {p: {"n", "median", "robust_std_log",
    "band", "p10", "p90"}}, "flagged": [names], "criterion": text}``; values in SI units."""
    machines = [dict(r, flags={}) for r in rows]
    spread: dict[str, Any] = {}
    for p in FLEET_PARAMS:
        pool = [r for r in machines if r.get("usable") and _judged(r, p)]
        vals = np.array([r["parameters"][p]["value"] for r in pool], dtype=np.float64)
        entry: dict[str, Any] = {"n": len(pool), "unit": UNITS[p]}
        if len(pool):
            entry.update(median=float(np.median(vals)), p10=float(np.percentile(vals, 10)), p90=float(np.percentile(vals, 90)))
        if len(pool) >= MIN_FLEET:
            lv = np.log(vals)
            m = float(np.median(lv))
            s = float(MAD_SCALE * np.median(np.abs(lv - m)))
            band = [math.exp(m - k * s), math.exp(m + k * s)]
            entry.update(robust_std_log=s, band=band)
            for r in machines:
                if not _judged(r, p):
                    continue
                lo, hi = r["parameters"][p]["ci95"]
                if lo > band[1]:
                    r["flags"][p] = "above"
                elif hi < band[0]:
                    r["flags"][p] = "below"
        else:
            entry["band"] = None
        spread[p] = entry
    return {"machines": machines, "spread": spread, "flagged": [r["name"] for r in machines if r["flags"]],
            "criterion": (f"per parameter over the usable fits: median m and s = {MAD_SCALE} x median |ln p - m| of ln p; a machine is flagged "
                          f"when its whole 95 % interval lies outside exp(m -/+ {k:g} s) (at least {MIN_FLEET} usable fits)")}


def fleet_document(summary: Mapping[str, Any], options: Mapping[str, Any]) -> dict:
    """``fleet.json``: the summary, a ``nominal`` block (the fleet's medians, what ``niasa
    montecarlo --nominal`` reads) and ``logs`` (the usable machines' fits, what ``--plant`` reads as
    a fleet)."""
    sp = summary["spread"]
    usable = [r for r in summary["machines"] if r.get("usable")]
    ok = all(sp[p].get("median") for p in FLEET_PARAMS) and bool(usable)
    nominal = {"sigma_hat_N_per_m": sp["sigma"].get("median"), "f_c_hat_N": sp["f_c"].get("median"), "usable": ok,
               "reason": (f"median of {len(usable)} usable fit(s) of {len(summary['machines'])}" if ok else "no usable fit in the fleet"),
               "source": "fleet median"}
    return {"fleet": dict(summary), "nominal": nominal, "options": dict(options), "logs": []}


def _attach_logs(doc: dict, out_dir: Path, summary: Mapping[str, Any]) -> None:
    """Fill ``doc["logs"]`` with the usable machines' fitted entries (parameters and nominal)."""
    for r in summary["machines"]:
        if not r.get("usable"):
            continue
        d = json.loads((out_dir / r["nominal_file"]).read_text())
        doc["logs"].append({"name": r["name"], "parameters": d["parameters"], "nominal": d["nominal"], "log": d.get("log", {})})


def drift_series(rows: Sequence[Mapping[str, Any]]) -> dict:
    """σ(t), F_C(t): the windows in time order, each compared with the first usable one.

    A window's ``changed`` lists the parameters whose 95 % interval does not overlap the first
    usable window's (the baseline): the friction moved by more than both fits' uncertainty."""
    windows = sorted((dict(r) for r in rows), key=lambda r: r["t0_s"])
    base = next((w for w in windows if w.get("usable") and all(_judged(w, p) for p in FLEET_PARAMS)), None)
    for w in windows:
        w["t_mid_s"] = w["t0_s"] + 0.5 * w["duration_s"]
        w["changed"] = []
        if base is None or w is base:
            continue
        for p in FLEET_PARAMS:
            if _judged(w, p):
                lo, hi = w["parameters"][p]["ci95"]
                blo, bhi = base["parameters"][p]["ci95"]
                if hi < blo or lo > bhi:
                    w["changed"].append(p)
    return {"windows": windows, "baseline": base["name"] if base else None,
            "criterion": "changed: the window's 95 % interval does not overlap the baseline's (the first usable window)"}


# ------------------------------------------------------------------------------------------------
# the whole runs (what `niasa identify --fleet` / `--window` call)


def _prepare(out_dir: str | os.PathLike[str]) -> Path:
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise NiasaError(f"--out '{out}' is a file; a fleet or window run writes a folder")
    out.mkdir(parents=True, exist_ok=True)
    return out


def identify_fleet(logs: Iterable[str | os.PathLike[str]], out_dir: str | os.PathLike[str], *, options: Mapping[str, Any] | None = None,
                   num_processes: int = 1, logs_per_process: int | None = None, verbose: bool = False) -> dict:
    """Fit every log (files, or folders of ``*.mcap``) separately; write ``OUT/<log>.json`` per log
    and ``OUT/fleet.json`` (:func:`fleet_document`); return the :func:`fleet_summary`."""
    from niasa_jax.io_utils import write_json_atomic

    options = dict(options or {})
    paths = find_logs(logs)
    out = _prepare(out_dir)
    tasks = [Task(path=p, name=name, out=str(out / f"{name}.json"), key=task_key(file_sha256(p), options, None))
             for p, name in zip(paths, _labels(paths))]
    summary = fleet_summary(run_tasks(tasks, options, num_processes=num_processes, logs_per_process=logs_per_process, verbose=verbose))
    doc = fleet_document(summary, options)
    _attach_logs(doc, out, summary)
    write_json_atomic(out / "fleet.json", doc)
    return summary


def identify_drift(logs: Iterable[str | os.PathLike[str]], out_dir: str | os.PathLike[str], *, window_s: float,
                   options: Mapping[str, Any] | None = None, num_processes: int = 1, logs_per_process: int | None = None,
                   verbose: bool = False) -> dict:
    """One machine's friction over time: each window of ``window_s`` [s] of each log (logs in time
    order of their first sample, :func:`window_bounds`), fitted separately; writes
    ``OUT/<log>.wNNN.json`` per window and ``OUT/drift.json`` (:func:`drift_series`)."""
    from niasa_jax.io_utils import write_json_atomic

    from .mcap import load_log

    if not (isinstance(window_s, (int, float)) and window_s > 0 and math.isfinite(window_s)):
        raise NiasaError(f"--window must be a positive duration in seconds, got {window_s!r}")
    options = dict(options or {})
    mapping = options.get("mapping") or {}
    paths = find_logs(logs)
    out = _prepare(out_dir)
    heads = []
    for p, name in zip(paths, _labels(paths)):
        log = load_log(p, **mapping)  # one log in memory at a time: its clock and window edges
        heads.append((log.t0_ns, p, name, window_bounds(log.command, log.t, window_s), np.asarray(log.t)))
        del log
    heads.sort(key=lambda h: (h[0], h[1]))
    first_ns = heads[0][0]
    tasks = []
    for t0_ns, p, name, bounds, t in heads:
        sha = file_sha256(p)
        for j, (i0, i1) in enumerate(bounds):
            win = None if len(bounds) == 1 else (int(i0), int(i1))
            label = name if win is None else f"{name}.w{j:03d}"
            tasks.append(Task(path=p, name=label, out=str(out / f"{label}.json"), key=task_key(sha, options, win), window=win,
                              t0_s=(t0_ns - first_ns) * 1e-9 + float(t[i0] - t[0]), duration_s=float(t[i1 - 1] - t[i0])))
    series = drift_series(run_tasks(tasks, options, num_processes=num_processes, logs_per_process=logs_per_process, verbose=verbose))
    series["window_s"] = float(window_s)
    write_json_atomic(out / "drift.json", {"drift": series, "options": options})
    return series


# ------------------------------------------------------------------------------------------------
# tables and figures (host side)


def _ci(e: Mapping[str, Any], scale: float, fmt: str) -> str:
    if e.get("value") is None:
        return "-"
    ci = e.get("ci95")
    s = format(e["value"] * scale, fmt)
    return s + (f" [{format(ci[0] * scale, fmt)}, {format(ci[1] * scale, fmt)}]" if ci else " [no interval]")


def _verdict(r: Mapping[str, Any]) -> str:
    if r.get("status") == "failed":
        return "FAILED: " + str(r.get("error", ""))
    if r.get("usable"):
        return "usable"
    return "NOT usable: " + (", ".join(r.get("failed_checks") or ()) or str(r.get("reason", "")))


def format_fleet_table(summary: Mapping[str, Any]) -> str:
    """The fleet table: per machine σ [N/µm] and F_C [N] with 95 % intervals, verdict and flags; the
    fleet's spread; the flagged machines."""
    lines = [f"{'machine':<22}{'sigma [N/um] (95% interval)':<34}{'F_C [N] (95% interval)':<34}{'outside the fleet band':<24}verdict"]
    for r in summary["machines"]:
        if r.get("status") == "failed":
            lines.append(f"{r['name']:<22}{'-':<34}{'-':<34}{'':<24}{_verdict(r)}")
            continue
        ps = r["parameters"]
        flags = ", ".join(f"{p} {d}" for p, d in r.get("flags", {}).items()) or "-"
        lines.append(f"{r['name']:<22}{_ci(ps['sigma'], 1e-6, '.4g'):<34}{_ci(ps['f_c'], 1.0, '.4g'):<34}{flags:<24}{_verdict(r)}")
    for p, scale, unit in (("sigma", 1e-6, "N/um"), ("f_c", 1.0, "N")):
        sp = summary["spread"][p]
        if sp.get("band"):
            lines.append(f"fleet {p}: median {sp['median'] * scale:.4g} {unit} over {sp['n']} usable fits, robust spread "
                         f"{sp['robust_std_log']:.2%} (1.4826 MAD of ln {p}), band [{sp['band'][0] * scale:.4g}, {sp['band'][1] * scale:.4g}] {unit}")
        else:
            lines.append(f"fleet {p}: {sp['n']} usable fit(s): too few (< {MIN_FLEET}) for a spread; nothing flagged")
    lines.append("flagged (95 % interval outside the fleet band): " + (", ".join(summary["flagged"]) or "none"))
    return "\n".join(lines)


def format_drift_table(series: Mapping[str, Any]) -> str:
    """σ(t), F_C(t) per window with intervals, verdicts and whether it moved from the baseline."""
    lines = [f"{'window':<22}{'t [s]':>10}  {'sigma [N/um] (95% interval)':<34}{'F_C [N] (95% interval)':<34}{'changed':<14}verdict"]
    for w in series["windows"]:
        ps = w.get("parameters")
        if not ps:
            lines.append(f"{w['name']:<22}{w['t_mid_s']:>10.1f}  {'-':<34}{'-':<34}{'':<14}{_verdict(w)}")
            continue
        lines.append(f"{w['name']:<22}{w['t_mid_s']:>10.1f}  {_ci(ps['sigma'], 1e-6, '.4g'):<34}{_ci(ps['f_c'], 1.0, '.4g'):<34}"
                     f"{', '.join(w['changed']) or '-':<14}{_verdict(w)}")
    lines.append(f"baseline: {series.get('baseline') or 'none (no usable window)'}; {series['criterion']}")
    return "\n".join(lines)


def _errorbars(ax: Any, x: Sequence[float], rows: Sequence[Mapping[str, Any]], p: str, scale: float, red: Sequence[bool]) -> None:
    for xi, r, bad in zip(x, rows, red):
        e = (r.get("parameters") or {}).get(p) or {}
        if e.get("value") is None:
            continue
        v = e["value"] * scale
        ci = e.get("ci95")
        yerr = [[v - ci[0] * scale], [ci[1] * scale - v]] if ci else None
        color = "tab:red" if bad else "tab:blue"
        ax.errorbar([xi], [v], yerr=yerr, fmt="o", color=color, mfc=color if r.get("usable") else "white", capsize=3)


def plot_fleet(summary: Mapping[str, Any], path: str | os.PathLike[str]) -> None:
    """σ and F_C per machine with 95 % intervals, the fleet band shaded, flagged machines red
    (hollow markers: fit not usable)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from niasa_jax.io_utils import savefig_atomic

    rows = [r for r in summary["machines"] if r.get("status") != "failed"]
    x = list(range(len(rows)))
    fig, axes = plt.subplots(2, 1, figsize=(max(6.0, 0.5 * len(rows) + 3), 5.5), sharex=True)
    for ax, (p, scale, label) in zip(axes, (("sigma", 1e-6, "σ [N/µm]"), ("f_c", 1.0, "F_C [N]"))):
        sp = summary["spread"][p]
        if sp.get("band"):
            ax.axhspan(sp["band"][0] * scale, sp["band"][1] * scale, color="0.85", label=f"fleet band (median ± {OUTLIER_K:g} robust s)")
            ax.axhline(sp["median"] * scale, color="0.5", lw=0.8)
        _errorbars(ax, x, rows, p, scale, [p in r.get("flags", {}) for r in rows])
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        if sp.get("band"):
            ax.legend(loc="best", fontsize=8)
    axes[-1].set_xticks(x)
    axes[-1].set_xticklabels([r["name"] for r in rows], rotation=45, ha="right", fontsize=8)
    axes[0].set_title("95 % intervals per machine\nred: interval outside the fleet band; hollow: fit not usable", fontsize=9)
    fig.tight_layout()
    savefig_atomic(fig, path, dpi=110)
    plt.close(fig)


def plot_drift(series: Mapping[str, Any], path: str | os.PathLike[str]) -> None:
    """σ(t) and F_C(t) with 95 % intervals; red: interval disjoint from the baseline window's."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from niasa_jax.io_utils import savefig_atomic

    rows = [w for w in series["windows"] if w.get("parameters")]
    span = max((w["t_mid_s"] for w in rows), default=0.0)
    scale, unit = (86400.0, "days") if span > 2 * 86400 else (3600.0, "h") if span > 2 * 3600 else (1.0, "s")
    x = [w["t_mid_s"] / scale for w in rows]
    fig, axes = plt.subplots(2, 1, figsize=(7.0, 5.0), sharex=True)
    for ax, (p, scale, label) in zip(axes, (("sigma", 1e-6, "σ [N/µm]"), ("f_c", 1.0, "F_C [N]"))):
        _errorbars(ax, x, rows, p, scale, [p in w["changed"] for w in rows])
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel(f"time [{unit}] (window centres)")
    axes[0].set_title("friction over time: 95 % intervals per window\nred: interval apart from the first window's; hollow: fit not usable", fontsize=9)
    fig.tight_layout()
    savefig_atomic(fig, path, dpi=110)
    plt.close(fig)
