"""Identification memory: peak RSS of ``niasa identify`` against the log's length, this checkout and a reference one.

    nice -n 10 .venv/bin/python benchmarks/identify_memory.py [--samples 20000,1000000,4000000] [--ref /path/to/other/checkout]
        [--log-dir DIR] [--out benchmarks/results/identify_memory.json]

simulates one log per size (``simulate_log``, 8 kHz, as ``benchmarks/identify_speed.py``), then runs
``niasa identify LOG --no-plot --quiet`` with the default options as a whole process per size and
checkout, each measured by ``/usr/bin/time`` (peak RSS) and wall seconds.  ``--ref`` names another
checkout (e.g. the main branch before a change) run on the same files in the same run, so the two
columns compare like with like (a 20,000-sample log gives the process's own floor: Python, JAX,
the compiled programs).  ``--log-dir`` keeps the simulated logs and reuses them.  Each process has its own empty persistent compilation cache (the
compile is part of what a first run pays).

Each process is ``niasa identify`` itself run through this file's ``--child`` mode, which records
every stage's own peak RSS (:class:`PeakByStage`: the kernel's high-water mark read and reset at each
stage's entry and exit, so the peaks are exact, not sampled; a call counts for the innermost stage)
and XLA's buffer sizes of the compiled LM programs (``memory_analysis``), in the row's ``stages``.
Resetting the high-water mark resets what ``/usr/bin/time`` reads too, so the process's peak is the
largest stage peak.

Target (issue 24): peak RSS ≤ 600 MB for a 10,000,000-sample log; ``bytes_per_sample`` says how far
each size is from it.

``--options bootstrap,models,pooled`` runs, per size, ``niasa identify`` with each of these options
instead of the defaults (``--interval bootstrap``; ``--models dahl,dahl_shape,lugre,maxwell_slip``;
``--pooled LOG LOG``, the log twice) and writes ``benchmarks/results/identify_memory_options.json``.
``--bootstrap-replicates R`` refits R replicates instead of 200 (the child patches
``identification.report.interval_u``'s ``n_boot``; said in the JSON): a bootstrap's time grows with
them, and in this checkout its memory does not.  A process whose resident set passes ``--cap-mb``
(sampled every 0.2 s over the process and its children), or that runs past ``--timeout``, is
stopped (its process group killed) and the row says so, with the largest resident set seen: the
reference checkout's whole-array paths would otherwise take the host's memory.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
if sys.argv[1:2] != ["--child"]:  # a child imports the checkout its PYTHONPATH names (this one or --ref's)
    sys.path.insert(0, ROOT)
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
else:
    sys.path.remove(os.path.dirname(os.path.abspath(__file__)))

TARGET_MB = 600.0
TARGET_SAMPLES = 10_000_000
#: stages of an identify whose peak RSS the breakdown reports: (module, function, label); a call
#: counts for the innermost stage running
STAGES = (("identification.api", "load_log", "load (MCAP read)"), ("identification.api", "prepare_log", "prepare"),
          ("identification.fit", "initial_guess", "initial guess"), ("identification.fit", "run_lm", "LM fit"),
          ("identification.fit", "run_lm_streamed", "LM fit"),
          ("identification.fit", "fit_logs", "fit (rest)"), ("identification.report", "linearise", "linearise (r, J)"),
          ("identification.report", "interval_u", "intervals"), ("identification.report", "autocorrelation_factor", "checks: autocorrelation"),
          ("identification.report", "autocorrelation_factor_blocked", "checks: autocorrelation"),
          ("identification.report", "windowed_cross", "checks: JᵀC (windows)"), ("identification.report", "windowed_tilde", "checks: C̃ moments (windows)"),
          ("identification.report", "structure_check_moments", "checks: structure"),
          ("identification.report", "windowed_sum_of_squares", "checks: loss rises (windows)"),
          ("identification.report", "sandwich_cov", "checks: move scores"), ("identification.report", "features", "checks: features"),
          ("identification.report", "structure_check", "checks: structure"), ("identification.report", "fit_check", "checks: fit check"),
          ("identification.report", "residual_follows", "checks: residual follows"), ("identification.report", "analyse", "checks (rest)"),
          ("identification.report", "log_summary", "log summary"))


def _status_mb(field: str) -> float:
    """A memory field of this process's ``/proc/self/status`` [MB] (``VmHWM``: the resident
    high-water mark; ``VmRSS``: resident now), NaN where the system has none."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def _hwm_mb() -> float:
    return _status_mb("VmHWM")


def _rss_mb() -> float:
    return _status_mb("VmRSS")


class PeakByStage:
    """Peak RSS per stage of one process: at every stage entry and exit the kernel's high-water mark
    is read, credited to the innermost stage running (and to every stage open: ``inclusive``), and
    reset (``/proc/self/clear_refs`` 5), so each stage's peak is exact and not a sampled one."""

    def __init__(self):
        self.stack: list[str] = ["other"]
        self.peak: dict[str, float] = {}
        self.inclusive: dict[str, float] = {}
        self.enter_rss: dict[str, list[float]] = {}
        self.calls: dict[str, int] = {}
        self.xla: dict[str, dict] = {}
        try:
            self._reset()
            self.ok = True
        except OSError:
            self.ok = False

    def _reset(self) -> None:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")

    def _mark(self) -> None:
        h = _hwm_mb()
        top = self.stack[-1]
        self.peak[top] = max(self.peak.get(top, 0.0), h)
        for s in set(self.stack):
            self.inclusive[s] = max(self.inclusive.get(s, 0.0), h)
        if self.ok:
            self._reset()

    def wrap(self, module, attr: str, label: str) -> None:
        fn = getattr(module, attr, None)
        if fn is None:
            return

        def wrapped(*a, **kw):
            self._mark()
            self.stack.append(label)
            self.calls[label] = self.calls.get(label, 0) + 1
            self.enter_rss.setdefault(label, []).append(round(_rss_mb(), 1))
            try:
                return fn(*a, **kw)
            finally:
                self._mark()
                self.stack.pop()

        setattr(module, attr, wrapped)

    def install(self) -> None:
        import importlib

        for mod, attr, label in STAGES:
            self.wrap(importlib.import_module(mod), attr, label)
        import identification.fit as fit

        aot = fit._aot

        def recording_aot(*a, **kw):  # XLA's own accounting of the compiled LM programs' buffers
            fns, s = aot(*a, **kw)
            for name, f in zip(("init", "adam", "chunk"), fns):
                if f is not None and hasattr(f, "memory_analysis"):
                    m = f.memory_analysis()
                    if m is not None:
                        self.xla[f"lm {name}"] = {k: getattr(m, k) / 2**20 for k in ("argument_size_in_bytes", "output_size_in_bytes",
                                                                                     "temp_size_in_bytes", "generated_code_size_in_bytes")}
            return fns, s

        fit._aot = recording_aot

    def report(self) -> dict:
        self._mark()
        return {"process_peak_rss_mb": max(self.peak.values()), "peak_rss_mb": self.peak, "peak_rss_inclusive_mb": self.inclusive, "rss_at_entry_mb": self.enter_rss,
                "calls": self.calls, "xla_mb": self.xla, "exact": self.ok}


#: ``--options``: the ``niasa identify`` arguments of each (LOG stands for the log's path)
OPTIONS = {"default": ["LOG"], "bootstrap": ["LOG", "--interval", "bootstrap"],
           "models": ["LOG", "--models", "dahl,dahl_shape,lugre,maxwell_slip"], "pooled": ["LOG", "LOG", "--pooled"]}


def child(argv: list[str]) -> int:
    """``niasa identify ARGS`` in this process with :class:`PeakByStage` installed; the breakdown
    goes to ``$NIASA_MEMORY_BREAKDOWN`` (JSON).  ``$NIASA_BENCH_BOOTSTRAP_REPLICATES``: the
    bootstrap's replicates (``interval_u``'s ``n_boot``)."""
    out = os.environ.get("NIASA_MEMORY_BREAKDOWN")
    reps = os.environ.get("NIASA_BENCH_BOOTSTRAP_REPLICATES")
    if reps:
        import identification.report as report

        interval_u = report.interval_u

        def fewer(*a, **kw):
            return interval_u(*a, **{**kw, "n_boot": int(reps)})

        report.interval_u = fewer
    probe = PeakByStage()
    probe.install()
    from niasa_jax.cli import main as cli_main

    rc = cli_main(["identify", *argv])
    if out:
        with open(out, "w") as f:
            json.dump(probe.report(), f)
    return int(rc or 0)


def _tree_rss_mb(pid: int) -> float:
    """The resident set [MB] of ``pid`` and its descendants (``/proc``; 0 for a process gone)."""
    total, todo = 0.0, [pid]
    while todo:
        q = todo.pop()
        try:
            with open(f"/proc/{q}/status") as f:
                total += next((int(line.split()[1]) for line in f if line.startswith("VmRSS:")), 0) / 1024.0
            for task in os.listdir(f"/proc/{q}/task"):
                with open(f"/proc/{q}/task/{task}/children") as f:
                    todo += [int(c) for c in f.read().split()]
        except (OSError, ValueError):
            pass
    return total


def _watch(pid: int, cap_mb: float, timeout_s: float, seen: dict, done) -> None:
    """Stop the process group of ``pid`` once its resident set passes ``cap_mb`` or it runs past
    ``timeout_s``, until ``done`` (an Event: the process was reaped); ``seen`` gets the largest
    resident set sampled and why it was stopped."""
    import signal

    t0 = time.perf_counter()
    while not done.wait(0.2):
        rss = _tree_rss_mb(pid)
        seen["max_sampled_rss_mb"] = max(seen.get("max_sampled_rss_mb", 0.0), rss)
        why = (f"resident set {rss:.0f} MB > cap {cap_mb:.0f} MB" if rss > cap_mb else
               f"still running after {timeout_s:.0f} s" if time.perf_counter() - t0 > timeout_s else None)
        if why:
            seen.update(stopped=why, stopped_at_s=time.perf_counter() - t0)
            try:
                os.killpg(pid, signal.SIGKILL)  # the group this benchmark started (start_new_session)
            except ProcessLookupError:
                pass
            return


def run(checkout: str, log: str, tmp: str, args: list[str] | None = None, cap_mb: float = float("inf"),
        timeout_s: float = float("inf"), replicates: int | None = None) -> dict:
    """``niasa identify`` of ``checkout`` on ``log`` as a whole process: wall seconds, peak RSS [MB], σ.
    ``args``: its arguments (``LOG`` for the log; default the log alone, the default options);
    stopped past ``cap_mb`` or ``timeout_s`` (:func:`_watch`)."""
    import threading

    out = os.path.join(tmp, "nominal.json")
    if os.path.exists(out):
        os.remove(out)
    cache = tempfile.mkdtemp(dir=tmp)
    env = dict(os.environ, PYTHONPATH=checkout, NIASA_COMPILE_CACHE=cache, JAX_PLATFORMS="cpu")
    if replicates:
        env["NIASA_BENCH_BOOTSTRAP_REPLICATES"] = str(int(replicates))
    breakdown = os.path.join(tmp, "breakdown.json")
    env["NIASA_MEMORY_BREAKDOWN"] = breakdown
    if os.path.exists(breakdown):
        os.remove(breakdown)
    # this file's child mode: ``niasa identify`` itself, with the per-stage peak RSS recorded (the
    # wrappers only read and reset the kernel's high-water mark)
    argv = [log if a == "LOG" else a for a in (args or ["LOG"])]
    cmd = [sys.executable, os.path.abspath(__file__), "--child", *argv, "--out", out, "--no-plot", "--quiet"]
    # the process runs under /usr/bin/time, a small parent: Linux counts the resident high-water mark
    # of the process a child is forked (or vforked) from into the child's ru_maxrss, so a child of
    # this process (which simulated the log) could report this process's peak as its own
    rss_file = os.path.join(tmp, "rss.txt")
    timer = ["/usr/bin/time", "-f", "%M", "-o", rss_file] if os.path.exists("/usr/bin/time") else []
    t0 = time.perf_counter()
    errf = open(os.path.join(tmp, "stderr.txt"), "w+")  # a file, not a pipe: the watcher may kill the process
    p = subprocess.Popen(timer + cmd, env=env, cwd=checkout, stdout=subprocess.DEVNULL, stderr=errf, start_new_session=True)
    seen: dict = {}
    done = threading.Event()
    watcher = threading.Thread(target=_watch, args=(p.pid, cap_mb, timeout_s, seen, done), daemon=True)
    watcher.start()
    _, status, usage = os.wait4(p.pid, 0)
    p.returncode = os.waitstatus_to_exitcode(status)
    done.set()
    watcher.join()
    wall = time.perf_counter() - t0
    errf.seek(0)
    err = errf.read()
    errf.close()
    parent = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    if "stopped" in seen:  # killed by the watcher: what it saw is all there is
        return {"seconds": wall, "peak_rss_mb": seen["max_sampled_rss_mb"], "measured_by": "VmRSS sampled every 0.2 s (stopped)",
                "stopped": seen["stopped"], "stopped_at_s": seen["stopped_at_s"], "benchmark_process_peak_rss_mb": parent,
                "argv": [a if a != log else "LOG" for a in argv]}
    rss = float(open(rss_file).read().split()[-1]) / 1024.0 if timer else usage.ru_maxrss / 1024.0
    m: dict = {"seconds": wall, "peak_rss_mb": rss, "measured_by": "/usr/bin/time %M" if timer else "os.wait4 (may include this process's peak)",
         "benchmark_process_peak_rss_mb": parent, "max_sampled_rss_mb": seen.get("max_sampled_rss_mb"),
         "argv": [a if a != log else "LOG" for a in argv]}
    if p.returncode != 0:
        lines = [x for x in err.strip().splitlines() if x.strip() and not x.startswith("Command exited")]
        if os.path.exists(breakdown):  # a refusal returns from the command: its stages are written
            m["stages"] = json.load(open(breakdown))
            if m["stages"].get("exact"):
                m["peak_rss_mb"] = max(m["peak_rss_mb"], m["stages"]["process_peak_rss_mb"])
                m["measured_by"] = "VmHWM per stage (identify_memory.PeakByStage)"
        return m | {"error": lines[-1:] or ["?"]}
    doc = json.load(open(out))
    doc = doc.get("pooled") or doc  # --pooled: the pooled fit's block
    if os.path.exists(breakdown):
        m["stages"] = json.load(open(breakdown))
        # resetting the high-water mark per stage resets what /usr/bin/time reads too: the
        # process's peak is the largest stage peak (every moment of the process is in one stage)
        if m["stages"].get("exact"):
            m["peak_rss_mb"] = max(m["peak_rss_mb"], m["stages"]["process_peak_rss_mb"])
            m["measured_by"] = "VmHWM per stage (identify_memory.PeakByStage)"
    # the result, to compare the checkouts (a long log's checks sum in another order in this one)
    params = {k: {f: doc["parameters"][k].get(f) for f in ("value", "ci95", "identified", "failed_checks")}
              for k in ("sigma", "f_c", "mass") if k in doc.get("parameters", {})}
    diag = doc.get("diagnostics", {})
    checks = {"fit_check_passed": diag.get("fit_check", {}).get("passed"), "model_check_p_value": diag.get("model_check", {}).get("p_value"),
              "kappa_autocorrelation": diag.get("kappa_autocorrelation")}
    return m | {"sigma": doc["parameters"]["sigma"]["value"], "result": params, "checks": checks}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--child"]:
        return child(argv[1:])
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", default="1000000,4000000", help="comma-separated log lengths")
    ap.add_argument("--ref", default=None, help="another checkout to run on the same logs (e.g. main before the change)")
    ap.add_argument("--out", default=None, help="JSON (default benchmarks/results/identify_memory.json)")
    ap.add_argument("--log-dir", default=None, help="keep the simulated logs here and reuse them (log_N.mcap; they take "
                    "minutes to simulate at millions of samples)")
    ap.add_argument("--options", default=None, help=f"comma-separated, of {', '.join(OPTIONS)}: niasa identify with these "
                    "options per size (default: the defaults alone); JSON default benchmarks/results/identify_memory_options.json")
    ap.add_argument("--bootstrap-replicates", type=int, default=None, help="the bootstrap's replicates (default 200, the command's)")
    ap.add_argument("--cap-mb", type=float, default=4000.0, help="stop a process whose resident set passes this (default %(default)s)")
    ap.add_argument("--timeout", type=float, default=1800.0, help="stop a process running longer, seconds (default %(default)s)")
    ap.add_argument("--merge", action="store_true", help="add this run's rows to --out's (replacing those of the same samples and "
                    "option), each marked with this run's checkouts, load and bootstrap replicates (separate_run)")
    args = ap.parse_args(argv)
    options = [o.strip() for o in args.options.split(",") if o.strip()] if args.options else None
    for o in options or []:
        if o not in OPTIONS:
            ap.error(f"--options: {o!r} is not one of {', '.join(OPTIONS)}")
    from identify_speed import TRUTH, sim_log

    from niasa_jax.io_utils import replace_in_strings, write_json_atomic

    tmp = tempfile.mkdtemp()
    sizes = [int(x) for x in args.samples.split(",") if x.strip()]
    checkouts = {"this": ROOT} | ({"ref": os.path.abspath(args.ref)} if args.ref else {})
    rows = []
    load0 = os.getloadavg()
    for n in sizes:
        log = os.path.join(args.log_dir or tmp, f"log_{n}.mcap")
        t0 = time.perf_counter()
        cached = args.log_dir is not None and os.path.exists(log)
        if not cached:  # the same simulation whatever the cache: a cached log is the one this would write
            sim_log(log, n, sigma=TRUTH["sigma"], f_c=TRUTH["f_c"], mass=TRUTH["mass"], force_noise_std=0.01)
        sim_s = None if cached else time.perf_counter() - t0
        for option in options or [None]:
            row: dict = {"samples": n, "simulate_seconds": sim_s, "file_mb": os.path.getsize(log) / 2**20}
            if option is not None:
                row["option"] = option
            for name, path in checkouts.items():
                m = run(path, log, tmp, OPTIONS[option or "default"], cap_mb=args.cap_mb, timeout_s=args.timeout,
                        replicates=args.bootstrap_replicates if option == "bootstrap" else None)
                row[name] = m
                m["bytes_per_sample"] = m["peak_rss_mb"] * 2**20 / n
                m["load_average"] = os.getloadavg()[0]
                what = m.get("stopped") or (m["error"][0] if "error" in m else "")
                print(f"{n:>10} samples{', ' + option if option else ''}, {name}: {m['seconds']:.1f} s, peak RSS {m['peak_rss_mb']:.0f} MB "
                      f"({m['bytes_per_sample']:.0f} B/sample){'  ' + what if what else ''}", flush=True)
            rows.append(row)
        if args.log_dir is None:
            os.remove(log)
    res = {"rows": rows, "checkouts": checkouts, "target_mb": TARGET_MB, "target_samples": TARGET_SAMPLES,
           "target_bytes_per_sample": TARGET_MB * 2**20 / TARGET_SAMPLES, "cpu_count": os.cpu_count(),
           "load_average": [load0[0], os.getloadavg()[0]]}
    if options:
        res |= {"options": {o: OPTIONS[o] for o in options}, "bootstrap_replicates": args.bootstrap_replicates or 200,
                "cap_mb": args.cap_mb, "timeout_s": args.timeout}
    res = replace_in_strings(res, {tmp: "<tmp>", ROOT: "<repo>"} | ({os.path.abspath(args.ref): "<ref>"} if args.ref else {}))
    default = "identify_memory_options.json" if options else "identify_memory.json"
    path = args.out or os.path.join(ROOT, "benchmarks", "results", default)
    if args.merge and os.path.exists(path):
        old = json.load(open(path))
        here = {"checkouts": list(checkouts), "load_average": res["load_average"],
                "command": " ".join(["python benchmarks/identify_memory.py", *(a if a != args.ref else "<ref>" for a in argv)])}
        if options:
            here["bootstrap_replicates"] = res["bootstrap_replicates"]
        mine = {(r["samples"], r.get("option")) for r in rows}
        rows = [r for r in old["rows"] if (r["samples"], r.get("option")) not in mine] + [r | {"separate_run": here} for r in rows]
        res = old | {"rows": sorted(rows, key=lambda r: (r["samples"], r.get("option") or ""))}
    write_json_atomic(path, res)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
