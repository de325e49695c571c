"""Identification speed: a 1,000,000-sample log through ``identification.identify``, against scipy, stage by stage.

    nice -n 10 .venv/bin/python benchmarks/identify_speed.py [--samples 1000000] [--adam] [--no-cli]
        [--ref /path/to/main/checkout] [--repeat 3] [--out benchmarks/results/identify_speed.json]

simulates two logs of equal length (``simulate_log``, 8 kHz, 61 pm encoder, 0.01 N force noise,
F_C = 0.62 N, m = 1.8 kg; σ = 8 N/µm, and σ = 6 N/µm for the second: another machine of a fleet),
writes them as MCAP, then times in one process

* ``identification.identify`` with its defaults on the first log (the first identify of the
  process: every program compiles), on the second log (equal length, other data: must compile
  nothing) and on the first log again (the steady state), each split into stages — load, prepare,
  initial guess, the fit at the first drive, the drive-cutoff search, the probes of the kept
  drive, the Jacobian at the optimum, intervals, checks, the rest — with compile
  seconds (XLA lowering and compilation, from ``jax.monitoring``) and run seconds apart;
* ``identification.fit.fit_logs`` alone, 3 starts vmapped, jitted: Levenberg–Marquardt (the
  default), and with ``--adam`` optax Adam + L-BFGS;
* ``scipy.optimize.least_squares`` (TRF) on the same residual vector, once with the exact JAX
  Jacobian (``jax.jacfwd``, jitted) and once with scipy's 2-point finite differences;
* unless ``--no-cli``, ``niasa identify`` as whole processes on the first log, with an empty
  persistent compilation cache (cold) and again with it filled (warm): wall and CPU seconds, and
  whether the warm process writes the cold one's JSON bit for bit (and the in-process identify's);
  with ``--ref CHECKOUT`` the same two runs of another checkout (e.g. the main branch), each run
  alternated with this checkout's, on the same log;
* with ``--repeat N`` the warm processes N times each (alternated with the reference's) and
  scipy's finite-difference fit N times, each row the median by CPU seconds (every run in the JSON);
* one warm ``niasa identify --starts 1`` (not the default: what the default's two more starts of
  the log's first fit cost) and where its JSON differs from the default's;
* one more warm ``niasa identify`` process with ``jax.monitoring`` listeners: where its seconds
  go — start and imports, JAX tracing, lowering, compiling or loading from the cache, the rest of
  the identify, the output —,

and prints the table of time and result, the stage table and the ratios to scipy's single fit
(target: the whole default identify ≤ 3× the finite-difference TRF fit, same run), in wall seconds
and in CPU seconds (``time.process_time``, all threads; for the whole processes their own).  The accuracy
study is ``benchmarks/identify_accuracy.py``.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import math
import os
import subprocess
import sys
import tempfile
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")
ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, ROOT)

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from identification.fit import FitOptions, fit_logs, initial_guess, start_points, to_params  # noqa: E402
from identification.inverse_dynamics import PARAM_NAMES, residuals  # noqa: E402
from niasa_jax.io_utils import replace_in_strings, write_json_atomic  # noqa: E402
from niasa_jax.studies.logsim import simulate_log  # noqa: E402

TRUTH = {"sigma": 8e6, "f_c": 0.62, "mass": 1.8, "viscous": 0.0, "offset": 0.0}
SECOND_SIGMA = 6e6  # the second log's σ [N/m] (same length: another machine of a fleet)
RATIO_TARGET = 3.0  # whole identify / scipy's finite-difference TRF fit, same run
#: the stages of an identify, in order (the labels of the stage table)
STAGES = ("load", "prepare", "initial guess", "fit: first drive (3 starts)", "drive choice: wider drives (warm)",
          "probes at x4/3, x3/4 (warm, 1 start)", "other fits", "intervals: Jacobian at the optimum", "intervals", "checks",
          "log summary", "other")
COMPILE_EVENTS = ("/jax/core/compile/backend_compile_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration")


def sim_log(path: str, n_samples: int, **kw) -> None:
    """Simulate a log of at least ``n_samples`` samples (moves are added until it is long enough),
    cut it to ``n_samples`` and write it as MCAP."""
    from identification.mcap import write_log

    moves = max(20, int(n_samples / 8000 / 0.2) + 10)
    d = simulate_log(moves, 1, **kw)
    sl = slice(0, n_samples)
    write_log(path, d["t"][sl], d["position"][sl], d["force"][sl], d["command"][sl], metadata=d["metadata"])


class StageClock:
    """Exclusive wall seconds and compile seconds per stage of an identify: the library functions
    that make up each stage are wrapped (their results untouched), nested calls count for the
    innermost stage, and XLA lowering/compilation (``jax.monitoring`` duration events) for the stage
    running when it happens."""

    def __init__(self):
        self.stack: list[list] = []
        self.wall: dict[str, float] = {}
        self.compile: dict[str, float] = {}
        self.main_cutoff: float | None = None
        self.cpu = 0.0  # CPU seconds of the last identify (all threads)
        jax.monitoring.register_event_duration_secs_listener(self._event)

    def _event(self, event: str, duration: float, **_) -> None:
        if event in COMPILE_EVENTS:
            name = self.stack[-1][0] if self.stack else "other"
            self.compile[name] = self.compile.get(name, 0.0) + duration

    def reset(self) -> None:
        self.wall, self.compile, self.main_cutoff = {}, {}, None

    @contextlib.contextmanager
    def stage(self, name: str):
        frame = [name, time.perf_counter(), 0.0]
        self.stack.append(frame)
        try:
            yield
        finally:
            self.stack.pop()
            total = time.perf_counter() - frame[1]
            self.wall[name] = self.wall.get(name, 0.0) + total - frame[2]
            if self.stack:
                self.stack[-1][2] += total

    def wrap(self, module, attr: str, name) -> None:
        fn = getattr(module, attr)

        @functools.wraps(fn)
        def wrapped(*a, **kw):
            with self.stage(name(a, kw) if callable(name) else name):
                return fn(*a, **kw)

        setattr(module, attr, wrapped)

    def fit_stage(self, a, kw) -> str:
        """Which stage a ``fit_logs`` call is: inside ``fit_with_drive`` its first batch, then the
        wider drives (at the main derivative cutoff) or the probes (at other cutoffs)."""
        if not any(f[0] == "other" and f[3:] == ["fit_with_drive"] for f in self.stack):
            return "other fits"
        preps = a[0]
        if self.main_cutoff is None:
            self.main_cutoff = preps[0].cutoff_hz
            return STAGES[3]
        return STAGES[4] if all(p.cutoff_hz == self.main_cutoff for p in preps) else STAGES[5]

    def install(self) -> None:
        import identification.api as api
        import identification.fit as fit
        import identification.report as report

        self.wrap(api, "load_log", "load")
        self.wrap(api, "prepare_log", "prepare")
        self.wrap(fit, "initial_guess", "initial guess")
        self.wrap(fit, "fit_logs", self.fit_stage)
        self.wrap(report, "linearise", STAGES[7])
        self.wrap(report, "interval_u", "intervals")
        self.wrap(report, "analyse", "checks")  # what analyse does beyond its Jacobian and intervals
        self.wrap(report, "log_summary", "log summary")
        inner = api.fit_with_drive

        @functools.wraps(inner)
        def fit_with_drive(*a, **kw):
            with self.stage("other"):
                self.stack[-1].append("fit_with_drive")
                self.main_cutoff = None
                return inner(*a, **kw)

        api.fit_with_drive = fit_with_drive

    def identify(self, path: str) -> tuple[object, float, list[dict]]:
        from identification import identify

        self.reset()
        t0, c0 = time.perf_counter(), time.process_time()
        with self.stage("other"):
            result = identify(path)
        total = time.perf_counter() - t0
        self.cpu = time.process_time() - c0
        rows = [{"stage": n, "seconds": self.wall.get(n, 0.0), "compile_seconds": self.compile.get(n, 0.0),
                 "run_seconds": self.wall.get(n, 0.0) - self.compile.get(n, 0.0)} for n in STAGES if n in self.wall]
        return result, total, rows


def timed(cmd: list[str], env: dict, cwd: str | None = None) -> dict:
    """Run ``cmd``: wall seconds (and its peak RSS [MB] by ``os.wait4``, not reported: see the caller)."""
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, env=env, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    err = p.stderr.read().decode() if p.stderr else ""
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"{' '.join(cmd)} failed: {err[-2000:]}")
    return {"seconds": wall, "cpu_seconds": usage.ru_utime + usage.ru_stime, "peak_rss_mb": usage.ru_maxrss / 1024.0}


#: a warm ``niasa identify`` in a child process with ``jax.monitoring`` listeners (:func:`cli_breakdown`)
BREAKDOWN_CHILD = r"""
import collections, json, sys, time
t0 = time.perf_counter()
from niasa_jax import runtime
runtime.configure(True)
import jax, jax.monitoring
import identification.api, niasa_jax.cli.commands.identify  # noqa: F401  (what the command imports)
t_imports = time.perf_counter() - t0
dur, n = collections.defaultdict(float), collections.Counter()
def on_duration(event, seconds, **_):
    dur[event.rsplit("/", 1)[-1]] += seconds
    n[event.rsplit("/", 1)[-1]] += 1
jax.monitoring.register_event_duration_secs_listener(on_duration)
import niasa_jax.cli as cli
main = cli.main
def recorded(argv=None):  # the command, then the record; the process then ends as the command's does (cli.entry)
    t1 = time.perf_counter()
    rc = main(argv)
    t_cmd = time.perf_counter() - t1
    json.dump({"imports_seconds": t_imports, "command_seconds": t_cmd, "process_seconds_in_python": time.perf_counter() - t0,
               "events": dur, "counts": n, "rc": rc}, open(record, "w"))
    return rc
cli.main = recorded
record = sys.argv.pop(1)
sys.exit(cli.entry())
"""


def cli_breakdown(cmd_args: list[str], env: dict, out_json: str, tmp: str) -> dict:
    """Where a warm ``niasa identify`` process's seconds go: interpreter start and exit (the whole
    process's wall minus what Python measured inside it), imports and JAX set-up, tracing, lowering,
    compiling or loading from the persistent cache (``jax.monitoring`` events), the identify's
    other work (its ``total_seconds`` less those), and the rest of the command (tables, output)."""
    rec = os.path.join(tmp, "breakdown.json")
    m = timed([sys.executable, "-c", BREAKDOWN_CHILD, rec] + cmd_args, env)
    b = json.load(open(rec))
    ev = b["events"]
    ident = json.load(open(out_json))["options"]["total_seconds"]
    trace, lower, comp = (ev.get(k, 0.0) for k in ("jaxpr_trace_duration", "jaxpr_to_mlir_module_duration", "backend_compile_duration"))
    parts = {"interpreter start and exit": m["seconds"] - b["process_seconds_in_python"], "imports and JAX set-up": b["imports_seconds"],
             "JAX tracing": trace, "JAX lowering": lower, "compiling / loading from the cache": comp,
             "identify: running (load, prepare, fits, intervals, checks)": ident - trace - lower - comp,
             "command: tables, JSON": b["command_seconds"] - ident}
    return {"seconds": m["seconds"], "cpu_seconds": m["cpu_seconds"], "parts": parts,
            "programs": {"traced": b["counts"].get("jaxpr_trace_duration", 0), "lowered": b["counts"].get("jaxpr_to_mlir_module_duration", 0),
                         "cache_hits": b["counts"].get("cache_retrieval_time_sec", 0)}}


def _stripped(doc):
    """A result JSON without its wall-clock fields (what a rerun cannot repeat)."""
    if isinstance(doc, dict):
        return {k: _stripped(v) for k, v in doc.items() if k not in ("seconds", "compile_seconds", "run_seconds", "total_seconds")}
    if isinstance(doc, list):
        return [_stripped(v) for v in doc]
    return doc


def _differences(a, b, path: str = "") -> list[str]:
    """The JSON paths where two documents differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        return [x for k in sorted(set(a) | set(b)) for x in
                ([f"{path}/{k}"] if k not in a or k not in b else _differences(a[k], b[k], f"{path}/{k}"))]
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [x for i, (u, v) in enumerate(zip(a, b)) for x in _differences(u, v, f"{path}[{i}]")]
    return [] if a == b else [path]


def speed(args) -> dict:
    load_start = list(os.getloadavg())
    tmp = tempfile.mkdtemp()
    t0 = time.perf_counter()
    path = os.path.join(tmp, "speed.mcap")
    path_b = os.path.join(tmp, "speed_b.mcap")
    kw = dict(f_c=TRUTH["f_c"], mass=TRUTH["mass"], force_noise_std=0.01)
    sim_log(path, args.samples, sigma=TRUTH["sigma"], **kw)
    sim_log(path_b, args.samples, sigma=SECOND_SIGMA, **kw)
    t_sim = time.perf_counter() - t0
    print(f"logs: 2 x {args.samples} samples ({args.samples / 8000:.1f} s at 8 kHz), simulated and written in {t_sim:.1f} s")

    clock = StageClock()
    clock.install()
    rows, stages = [], {}
    label = "identification.identify (defaults: load + prepare + fits (drive cutoff chosen; probes at x4/3, x3/4) + intervals + checks)"
    runs = (("cold", path, f"{label}, first in the process"),
            ("second_log", path_b, f"identification.identify, a second log of equal length (sigma {SECOND_SIGMA / 1e6:g} N/um), same process"),
            ("warm", path, f"{label}, again in the same process"))
    results = {}
    for key, p, text in runs:
        result, sec, st = clock.identify(p)
        results[key] = result
        stages[key] = st
        doc = result.document
        rows.append({"method": text, "run": key, "seconds": sec, "cpu_seconds": clock.cpu, "compile_seconds": sum(r["compile_seconds"] for r in st),
                     "identify_compile_seconds": doc["compile_seconds"], "params": result.params[0].tolist(),
                     "relative_error": result.fit["relative_error"], "iterations": result.fit["iterations"], "evaluations": None,
                     "converged": result.fit["converged"]})
        print(f"  {text}: {sec:.1f} s")
    same = bool(np.array_equal(results["cold"].params, results["warm"].params))
    result = results["warm"]
    prep = result.prepared[0]
    n = prep.position.size
    opts = FitOptions(starts=args.starts)
    for optimizer, text in (("lm", "Levenberg-Marquardt, the default"), ("adam_lbfgs", "optax Adam + L-BFGS"))[: 2 if args.adam else 1]:
        t0, c0 = time.perf_counter(), time.process_time()
        (res,) = fit_logs([prep], FitOptions(starts=args.starts, optimizer=optimizer))
        rows.append({"method": f"fit_logs alone ({text}, {opts.starts} starts, incl. compile)", "run": f"fit_{optimizer}",
                     "seconds": time.perf_counter() - t0, "cpu_seconds": time.process_time() - c0, "compile_seconds": res.compile_seconds, "params": res.params.tolist(),
                     "relative_error": math.sqrt(res.objective), "iterations": res.iterations, "evaluations": None, "converged": res.converged})

    # scipy on the same residuals, same parameter map, from the same initial guess (start 0)
    from scipy.optimize import least_squares

    p0, scale, _ = initial_guess(prep, opts)
    traj = jax.tree.map(jnp.asarray, prep.traj)
    sc = jax.tree.map(jnp.asarray, scale)
    mask, fixed = jnp.asarray(opts.fit_mask()), jnp.asarray(opts.fixed_values())
    norm = math.sqrt(float(scale.loss_scale) * float(prep.traj.weight.sum()))

    def r_theta(th):
        return residuals(to_params(th, sc, mask, fixed), traj) / norm  # sum of squares = objective

    r_j = jax.jit(r_theta)
    jac_j = jax.jit(jax.jacfwd(r_theta))
    th0 = start_points(1, opts.fit_mask())[0]
    for text, key, jac in (("scipy least_squares TRF, JAX jacfwd Jacobian", "scipy_jacfwd", lambda th: np.asarray(jac_j(jnp.asarray(th)))),
                           ("scipy least_squares TRF, 2-point finite differences", "scipy_fd", "2-point")):
        times = []
        for _ in range(args.repeat if key == "scipy_fd" else 1):  # the reference fit --repeat times (the median by CPU seconds)
            t0, c0 = time.perf_counter(), time.process_time()
            sol = least_squares(lambda th: np.asarray(r_j(jnp.asarray(th))), th0, jac=jac, method="trf", x_scale=1.0,
                                ftol=1e-12, xtol=1e-12, gtol=1e-12, max_nfev=200)
            times.append((time.process_time() - c0, time.perf_counter() - t0))
        cpu, sec = sorted(times)[len(times) // 2]
        p = np.asarray(jnp.stack(to_params(jnp.asarray(sol.x), sc, mask, fixed)))
        rows.append({"method": text, "run": key, "seconds": sec, "cpu_seconds": cpu, "params": p.tolist(), "relative_error": math.sqrt(2 * sol.cost),
                     "iterations": None, "evaluations": int(sol.nfev), "converged": bool(sol.success), "status": sol.message,
                     "repeats": [{"seconds": w, "cpu_seconds": c} for c, w in times]})

    breakdown, cli_equal = None, {}
    if not args.no_cli:  # whole processes: the persistent compilation cache empty, then filled
        checkouts = [("", ROOT)] + ([("ref_", os.path.abspath(args.ref))] if args.ref else [])
        docs = {}
        for key, text in (("cold", "niasa identify, whole process, empty persistent compilation cache"),
                          ("warm", "niasa identify, whole process, persistent compilation cache filled by the run above")):
            runs_of: dict[str, list[dict]] = {}
            for _ in range(1 if key == "cold" else args.repeat):  # the warm processes --repeat times, alternated
                for tag, root in checkouts:  # this checkout and the reference alternated, each with a cache of its own
                    env = dict(os.environ, PYTHONPATH=root + os.pathsep + os.environ.get("PYTHONPATH", ""),
                               NIASA_COMPILE_CACHE=os.path.join(tmp, f"jax-cache-{tag or 'this'}"))
                    out_json = os.path.join(tmp, f"nominal-{tag or 'this'}-{key}.json")
                    cmd = [sys.executable, "-m", "niasa_jax.cli", "identify", path, "--out", out_json, "--no-plot", "--quiet"]
                    runs_of.setdefault(tag, []).append(timed(cmd, env, cwd=root))
            for tag, root in checkouts:
                ms = runs_of[tag]
                # the median process by CPU seconds (its wall seconds with it); every one in the row
                m = dict(sorted(ms, key=lambda x: x["cpu_seconds"])[len(ms) // 2])
                m["repeats"] = [{"seconds": x["seconds"], "cpu_seconds": x["cpu_seconds"]} for x in ms]
                out_json = os.path.join(tmp, f"nominal-{tag or 'this'}-{key}.json")
                out = json.load(open(out_json))
                docs[tag + key] = _stripped(out)
                prm = out["parameters"]
                label = text if not tag else text.replace("niasa identify", f"reference checkout's niasa identify ({args.ref_name})")
                # no peak RSS here: a child of this big process reports the parent's resident set at the fork
                # as its own maximum (benchmarks/identify_memory.py measures memory from a small parent)
                rows.append({"method": label, "run": f"cli_{tag}{key}", "seconds": m["seconds"], "cpu_seconds": m["cpu_seconds"],
                             "params": [prm[k]["value"] for k in ("sigma", "f_c", "mass", "viscous", "force_offset")],
                             "relative_error": out["fit"]["relative_error"], "iterations": out["fit"]["iterations"], "evaluations": None,
                             "converged": out["fit"]["converged"], "identify_seconds": out["options"]["total_seconds"],
                             "repeats": m["repeats"]})
                print(f"  {label}: {m['seconds']:.1f} s ({m['cpu_seconds']:.1f} CPU-s; median of {len(m['repeats'])})")
        # what the command's fixed mmap threshold (fleet runs, large logs) would cost this log: glibc reads it from the environment
        env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""),
                   NIASA_COMPILE_CACHE=os.path.join(tmp, "jax-cache-this"), MALLOC_MMAP_THRESHOLD_=str(4 << 20))
        out_json = os.path.join(tmp, "nominal-mapped.json")
        m = timed([sys.executable, "-m", "niasa_jax.cli", "identify", path, "--out", out_json, "--no-plot", "--quiet"], env, cwd=ROOT)
        out = json.load(open(out_json))
        docs["mapped"] = _stripped(out)
        text = "niasa identify, whole process, cache filled, large blocks mapped (MALLOC_MMAP_THRESHOLD_ 4 MiB, as a fleet run)"
        rows.append({"method": text, "run": "cli_warm_mapped", "seconds": m["seconds"], "cpu_seconds": m["cpu_seconds"],
                     "params": [out["parameters"][k]["value"] for k in ("sigma", "f_c", "mass", "viscous", "force_offset")],
                     "relative_error": out["fit"]["relative_error"], "iterations": out["fit"]["iterations"], "evaluations": None,
                     "converged": out["fit"]["converged"], "identify_seconds": out["options"]["total_seconds"]})
        print(f"  {text}: {m['seconds']:.1f} s ({m['cpu_seconds']:.1f} CPU-s)")
        # what the two extra starts of the default cost: one start (--starts 1), the same warm cache
        out_json = os.path.join(tmp, "nominal-starts1.json")
        env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""),
                   NIASA_COMPILE_CACHE=os.path.join(tmp, "jax-cache-this"))
        m = timed([sys.executable, "-m", "niasa_jax.cli", "identify", path, "--out", out_json, "--no-plot", "--quiet", "--starts", "1"],
                  env, cwd=ROOT)
        out = json.load(open(out_json))
        text = "niasa identify --starts 1, whole process, cache filled (one start where the default runs three; not the default)"
        rows.append({"method": text, "run": "cli_warm_starts1", "seconds": m["seconds"], "cpu_seconds": m["cpu_seconds"],
                     "params": [out["parameters"][k]["value"] for k in ("sigma", "f_c", "mass", "viscous", "force_offset")],
                     "relative_error": out["fit"]["relative_error"], "iterations": out["fit"]["iterations"], "evaluations": None,
                     "converged": out["fit"]["converged"], "identify_seconds": out["options"]["total_seconds"],
                     "differs_from_default_in": _differences(_stripped(out), docs["warm"])})
        print(f"  {text}: {m['seconds']:.1f} s ({m['cpu_seconds']:.1f} CPU-s)")
        cli_equal = {"warm_equals_cold": docs["warm"] == docs["cold"] == docs["mapped"],
                     "equals_in_process": docs["warm"] == _stripped(json.loads(json.dumps(results["cold"].to_json())))}
        if args.ref:
            cli_equal["equals_reference"] = docs["warm"] == docs["ref_warm"]
        env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""),
                   NIASA_COMPILE_CACHE=os.path.join(tmp, "jax-cache-this"))
        out_json = os.path.join(tmp, "nominal-breakdown.json")
        breakdown = cli_breakdown(["identify", path, "--out", out_json, "--no-plot", "--quiet"], env, out_json, tmp)
        cli_equal["breakdown_run_equals_cold"] = _stripped(json.load(open(out_json))) == docs["cold"]
        print("  warm niasa identify, where the seconds go: " + ", ".join(f"{k} {v:.2f}" for k, v in breakdown["parts"].items()))

    by = {r["run"]: r for r in rows}
    ref = by["scipy_fd"]["seconds"]
    ratios = {k: by[k]["seconds"] / ref for k in ("cold", "second_log", "warm", "cli_cold", "cli_warm", "cli_warm_mapped", "cli_ref_cold", "cli_ref_warm",
                                                   "cli_warm_starts1")
              if k in by}
    # CPU seconds (all threads of the process; for the whole processes, the child's): on a host shared with
    # other work the wall ratio moves with the load, the CPU ratio much less
    ref_cpu = by["scipy_fd"]["cpu_seconds"]
    ratios_cpu = {k: by[k]["cpu_seconds"] / ref_cpu for k in ratios}

    print(f"\n{'method':<100}{'time [s]':>9}{'sigma [N/um]':>13}{'F_C [N]':>10}{'m [kg]':>9}{'rel.err':>9}")
    for r in rows:
        p = r["params"]
        print(f"{r['method'][:99]:<100}{r['seconds']:9.2f}{p[0] / 1e6:13.4f}{p[1]:10.4f}{p[2]:9.4f}{r['relative_error']:9.4%}")
    print(f"\n{'stage':<42}" + "".join(f"{k + ' [s]':>22}" for k in stages))
    for name in STAGES:
        cells = []
        for st in stages.values():
            row = next((x for x in st if x["stage"] == name), None)
            cells.append(f"{row['seconds']:8.2f} ({row['compile_seconds']:5.2f} comp.)" if row else f"{'-':>22}")
        print(f"{name:<42}" + "".join(f"{c:>22}" for c in cells))
    print("\nratio to scipy TRF (finite differences), same run: " + ", ".join(f"{k} {v:.1f}x" for k, v in ratios.items())
          + f" (target <= {RATIO_TARGET:g}x); in CPU seconds: " + ", ".join(f"{k} {v:.1f}x" for k, v in ratios_cpu.items())
          + f"; warm result equals the cold one bit for bit: {same}; whole processes: {cli_equal}")
    out = {"samples": n, "simulate_seconds": t_sim, "truth": TRUTH, "second_sigma": SECOND_SIGMA, "param_order": list(PARAM_NAMES),
           "rows": rows, "stages": stages, "ratio_to_scipy_fd": ratios, "ratio_to_scipy_fd_cpu": ratios_cpu, "ratio_target": RATIO_TARGET,
           "warm_equals_cold": same, "cli_equal": cli_equal, "cli_breakdown": breakdown, "ref": args.ref_name if args.ref else None,
           "cpu_count": os.cpu_count(), "load_average_start": load_start, "load_average": os.getloadavg(),
           "jax": jax.__version__}
    return replace_in_strings(out, {tmp: "<tmp>", ROOT: "<repo>"})


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=1_000_000)
    ap.add_argument("--starts", type=int, default=3)
    ap.add_argument("--adam", action="store_true", help="also time fit_logs with optax Adam + L-BFGS")
    ap.add_argument("--no-cli", action="store_true", help="skip the whole-process niasa identify runs")
    ap.add_argument("--ref", default=None, metavar="CHECKOUT", help="also time this other checkout's niasa identify (alternated with ours)")
    ap.add_argument("--repeat", type=int, default=1, help="warm whole processes per checkout, alternated (the median is reported)")
    ap.add_argument("--ref-name", default=None, help="what to call --ref in the table (default: its git commit)")
    ap.add_argument("--out", default=None, help="JSON (default benchmarks/results/identify_speed.json)")
    args = ap.parse_args(argv)
    if args.ref and not args.ref_name:
        rev = subprocess.run(["git", "-C", args.ref, "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
        args.ref_name = rev.stdout.strip() or os.path.basename(os.path.abspath(args.ref))
    here = os.path.dirname(os.path.abspath(__file__))
    res = speed(args)
    path = args.out or os.path.join(here, "results", "identify_speed.json")
    write_json_atomic(path, json.loads(json.dumps(res, default=float)))
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
