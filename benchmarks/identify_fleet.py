"""A fleet of logs through ``niasa identify --fleet``: wall time per log and peak RSS against the count.

    nice -n 10 .venv/bin/python benchmarks/identify_fleet.py [--logs 20] [--samples 100000] [--counts 1,5,20]
        [--processes 2] [--parallel-logs N] [--logs-per-process K] [--simulator independent|logsim]
        [--log-dir DIR] [--part scaling,example]
        (--part figures: redraw the example's figures from its JSON; --part logs: only write the logs into --log-dir)

``scaling`` (``benchmarks/results/identify_fleet.json``): simulates ``--logs`` logs of
``--samples`` samples each (the independent simulator ``tests/independent_sim.py``, 8 kHz, 0.01 N force noise, σ and F_C of each machine
drawn ±5 % around 8 N/µm and 0.62 N; ``--simulator logsim``: ``niasa log``'s simulator instead, fast
enough for 1,000,000-sample logs; ``--log-dir``: kept there and reused by a later run, about 59 MB
per 1,000,000-sample log), then runs as whole processes, each measured with ``/usr/bin/time`` (wall
seconds, CPU seconds with the workers', and the peak RSS of the largest process) and the host's
1-minute load average sampled every 15 s:

* ``niasa identify ONE.mcap`` — a single identify, defaults (the reference), after one such run
  that fills the persistent compilation cache (reported apart: every later run loads from it);
* ``niasa identify FOLDER --fleet --num-processes P`` on the first ``--parallel-logs`` logs (default:
  the largest count), workers renewed as the command's default ``--logs-per-process``;
* ``niasa identify FOLDER --fleet`` on the first c logs for every c of ``--counts``, one worker
  process at a time (``--logs-per-process K``, or the command's default 4), and whether every per-log
  result (σ, F_C, intervals, verdicts, failed checks) equals the P-process run's bit for bit.

Every fleet run also reports each worker's resident set and high-water mark after each log (the
rows' ``process`` in ``fleet.json``): flat when nothing is kept from log to log.  The results file
is rewritten after each run (``"complete": false`` until the last).  ``--logs 100 --samples 1000000
--simulator logsim --log-dir DIR --out benchmarks/results/identify_fleet_100x1m.json`` is the issue's
fleet target (``docs/identification.md``, "Fleets and drift").

``example`` (``benchmarks/results/identify_fleet_example.json``, ``docs/figures/identify_fleet.png``,
``docs/figures/identify_drift.png``): the fleet table of eight machines (σ, F_C spread ±3 % and
±2 %, machine m5's σ 1.5× and F_C 1.15× the fleet's: a worn drive) and the drift series of one
machine logged once a day for eight days while its σ rises from 8 to 10 N/µm and F_C from 0.62 to
0.70 N (``--window``, one log per day in time order), both with the default identify options.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import numpy as np  # noqa: E402

from niasa_jax.io_utils import replace_in_strings, write_json_atomic  # noqa: E402

DAY_NS = 86_400 * 10**9


def write_sim(path: Path, n_samples: int | None, seed: int, sigma: float, f_c: float, t0_ns: int = 0, moves: int = 12) -> None:
    """A settle-and-dwell log of the independent simulator (``tests/independent_sim.py``: 1-5 mm
    moves, 0.25 s dwell, 8 kHz, 32 RK4 substeps, 0.01 N force noise), cut to ``n_samples`` when
    given (every log of a fleet then has the same length: the fit compiles once)."""
    import independent_sim as S
    from identification.mcap import write_log

    if n_samples is not None:
        moves = max(moves, int(n_samples / 8000 / 0.35) + 2)
    truth = S.Truth(sigma=sigma, f_c=f_c, mass=1.8, substeps=32, force_noise_std=0.01)
    d = S.simulate(truth, S.settle_and_dwell(np.random.default_rng(seed), n_moves=moves), seed)
    sl = slice(0, n_samples)
    write_log(path, d["t"][sl], d["position"][sl], d["force"][sl], d["command"][sl], metadata=d["metadata"], t0_ns=t0_ns)


def write_logsim(path: Path, n_samples: int | None, seed: int, sigma: float, f_c: float, t0_ns: int = 0, moves: int = 12) -> None:
    """A log of this project's own simulator (``niasa log``, ``niasa_jax.studies.logsim``: 8 kHz,
    0.01 N force noise, m 1.8 kg), cut to ``n_samples``: fast enough for 1,000,000-sample fleets
    (the independent simulator's Python loop takes minutes per such log)."""
    from identification.mcap import write_log
    from niasa_jax.studies.logsim import simulate_log

    if n_samples is not None:
        moves = max(moves, int(n_samples / 8000 / 0.2) + 10)
    d = simulate_log(moves, seed, sigma=sigma, f_c=f_c, mass=1.8, force_noise_std=0.01)
    sl = slice(0, n_samples)
    write_log(path, d["t"][sl], d["position"][sl], d["force"][sl], d["command"][sl], metadata=d["metadata"], t0_ns=t0_ns)


def _write_sim(a: tuple) -> None:
    if a[0] == "logsim":
        import jax

        jax.config.update("jax_enable_x64", True)
        write_logsim(*a[1:])
    else:
        write_sim(*a)


def write_sims(jobs: list[tuple]) -> None:
    """:func:`write_sim` over ``jobs`` in two processes (the simulator is a Python loop)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(2, mp_context=mp.get_context("spawn")) as pool:
        list(pool.map(_write_sim, jobs))


def timed(cmd: list[str]) -> dict:
    """Run ``cmd`` under ``/usr/bin/time``: its wall seconds and peak RSS [MB] (the process or its
    largest waited-for descendant: the worker processes).  ``/usr/bin/time`` is a small parent:
    Linux counts the resident high-water mark of the process a child is forked from into the
    child's ``ru_maxrss``, so ``os.wait4`` from this process (which simulated the logs) could
    report this process's peak as the child's (as ``benchmarks/identify_memory.py`` measures)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    fd, rss_file = tempfile.mkstemp(suffix=".rss")
    os.close(fd)
    timer = ["/usr/bin/time", "-f", "%M", "-o", rss_file] if os.path.exists("/usr/bin/time") else []
    import threading

    loads: list[float] = [os.getloadavg()[0]]
    done = threading.Event()

    def sample() -> None:  # the 1-minute load average every 15 s while the command runs (the host is shared)
        while not done.wait(15.0):
            loads.append(os.getloadavg()[0])

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    t0 = time.perf_counter()
    p = subprocess.Popen(timer + cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    done.set()
    sampler.join()
    loads.append(os.getloadavg()[0])
    err = p.stderr.read().decode() if p.stderr else ""
    p.returncode = os.waitstatus_to_exitcode(status)
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({p.returncode}): {err[-2000:]}")
    rss = float(Path(rss_file).read_text().split()[-1]) / 1024.0 if timer else usage.ru_maxrss / 1024.0
    os.unlink(rss_file)
    return {"wall_s": wall, "peak_rss_mb": rss, "cpu_s": usage.ru_utime + usage.ru_stime,
            "rss_measured_by": "/usr/bin/time %M" if timer else "os.wait4 (may include this process's peak)",
            "load_1min": {"mean": sum(loads) / len(loads), "min": min(loads), "max": max(loads)}}


def niasa(*args: str) -> list[str]:
    return [sys.executable, "-m", "niasa_jax.cli", "identify", *args, "--quiet"]


def fleet_logs(args, logs: Path) -> float:
    """The ``--logs`` logs in the folder ``logs``: simulated and written where missing, reused where a
    manifest (``fleet-logs.json``: simulator, samples, seeds, σ and F_C per log) says they are the
    same; returns the seconds spent simulating."""
    rng = np.random.default_rng(24)
    logs.mkdir(parents=True, exist_ok=True)
    jobs = [(logs / f"m{i:03d}.mcap", args.samples, 100 + i, 8e6 * rng.uniform(0.95, 1.05), 0.62 * rng.uniform(0.95, 1.05))
            for i in range(args.logs)]
    manifest = logs / "fleet-logs.json"
    want = {"simulator": args.simulator, "samples": args.samples,
            "logs": {j[0].name: {"seed": j[2], "sigma": j[3], "f_c": j[4]} for j in jobs}}
    have = json.loads(manifest.read_text()) if manifest.exists() else {"simulator": args.simulator, "samples": args.samples, "logs": {}}
    if (have.get("simulator"), have.get("samples")) != (args.simulator, args.samples):
        raise SystemExit(f"--log-dir {logs}: its logs are {have.get('simulator')} logs of {have.get('samples')} samples; "
                         f"give another folder for {args.simulator} logs of {args.samples}")
    todo = [j for j in jobs if have["logs"].get(j[0].name) != want["logs"][j[0].name] or not j[0].exists()]
    t0 = time.perf_counter()
    for k in range(0, len(todo), 8):  # in batches, each recorded in the manifest once written (an interrupted run resumes)
        batch = todo[k:k + 8]
        write_sims([("logsim", *j) for j in batch] if args.simulator == "logsim" else batch)
        have["logs"].update({j[0].name: want["logs"][j[0].name] for j in batch})
        write_json_atomic(manifest, have)
        print(f"  {k + len(batch)}/{len(todo)} logs written ({time.perf_counter() - t0:.0f} s)", flush=True)
    print(f"{args.logs} logs of {args.samples} samples in {logs}: {len(todo)} simulated and written in {time.perf_counter() - t0:.0f} s, "
          f"{args.logs - len(todo)} reused", flush=True)
    return time.perf_counter() - t0


def per_log(out: Path) -> dict:
    """Each log's own result (σ, F_C with intervals and verdicts, usability, failed checks); the
    fleet's flags are left out, as they depend on which logs make the fleet."""
    doc = json.loads((out / "fleet.json").read_text())
    return {r["name"]: {"parameters": r["parameters"], "usable": r["usable"], "failed_checks": r["failed_checks"]}
            for r in doc["fleet"]["machines"]}


def worker_memory(out: Path) -> list[dict]:
    """Per worker process, in the order it fitted them: the logs and its resident set and high-water
    mark [MB] after each (the rows' ``process``, :func:`identification.fleet.process_memory`)."""
    doc = json.loads((out / "fleet.json").read_text())
    workers: dict[int, dict] = {}
    for r in doc["fleet"]["machines"]:  # a worker takes its logs in task order
        pm = r.get("process")
        if not pm:
            continue
        w = workers.setdefault(pm["pid"], {"logs": [], "rss_mb": [], "peak_rss_mb": []})
        w["logs"].append(r["name"])
        w["rss_mb"].append(pm["rss_mb"])
        w["peak_rss_mb"].append(pm["peak_rss_mb"])
    return list(workers.values())


def _growth(workers: list[dict]) -> str:
    return "; ".join(f"worker {k}: {len(w['logs'])} logs, RSS after each {min(w['rss_mb']):.0f}-{max(w['rss_mb']):.0f} MB, "
                     f"high-water mark {w['peak_rss_mb'][0]:.0f} -> {w['peak_rss_mb'][-1]:.0f} MB" for k, w in enumerate(workers))


def _folder(tmp: Path, logs: Path, c: int) -> Path:
    sub = tmp / f"c{c}"
    if not sub.exists():
        sub.mkdir()
        for i in range(c):
            os.symlink(logs / f"m{i:03d}.mcap", sub / f"m{i:03d}.mcap")
    return sub


def scaling(args, tmp: Path, save=lambda res: None) -> dict:
    """The runs, in order: a single identify twice (cache fill, then the reference), the
    ``--processes`` run over ``--parallel-logs`` logs (the command's default ``--logs-per-process``),
    the one-process runs over each of ``--counts`` (``--logs-per-process`` when given); ``save`` gets
    the results so far after each run (a stopped run keeps what it measured)."""
    logs = Path(args.log_dir) if args.log_dir else tmp / "logs"
    fleet_logs(args, logs)
    rows: list[dict] = []
    kfl = [] if args.logs_per_process is None else ["--logs-per-process", str(args.logs_per_process)]
    res: dict = {"samples_per_log": args.samples, "logs_per_process": args.logs_per_process, "rows": rows, "complete": False}
    # the first run compiles into the persistent cache (its time is reported apart); every run after it loads from there
    cold = timed(niasa(str(logs / "m000.mcap"), "--out", str(tmp / "cold.json"), "--no-plot"))
    res["cold_cache_single"] = cold
    print(f"single identify, first run (fills the compilation cache): {cold['wall_s']:.1f} s, {cold['peak_rss_mb']:.0f} MB", flush=True)
    single = timed(niasa(str(logs / "m000.mcap"), "--out", str(tmp / "single.json"), "--no-plot"))
    rows.append({"run": "niasa identify ONE.mcap (a single identify)", "logs": 1, "processes": 1, **single, "wall_per_log_s": single["wall_s"]})
    print(f"single identify: {single['wall_s']:.1f} s, {single['peak_rss_mb']:.0f} MB", flush=True)
    save(res)
    cp = args.parallel_logs or max(args.counts)
    r = timed(niasa(str(_folder(tmp, logs, cp)), "--fleet", "--out", str(tmp / "outp"), "--no-plot", "--num-processes", str(args.processes)))
    par = {"run": f"niasa identify FOLDER --fleet --num-processes {args.processes} ({cp} logs)", "logs": cp, "processes": args.processes,
           **r, "wall_per_log_s": r["wall_s"] / cp, "cpu_per_log_s": r["cpu_s"] / cp, "workers": worker_memory(tmp / "outp")}
    rows.append(par)
    print(f"fleet of {cp}, {args.processes} processes: {r['wall_s']:.1f} s, largest process {r['peak_rss_mb']:.0f} MB; "
          f"{_growth(par['workers'])}", flush=True)
    save(res)
    many = per_log(tmp / "outp")
    same = 0
    for c in args.counts:
        out = tmp / f"out{c}"
        r = timed(niasa(str(_folder(tmp, logs, c)), "--fleet", "--out", str(out), "--no-plot", *kfl))
        one = per_log(out)
        same = sum(one[k] == many.get(k) for k in one)
        rows.append({"run": f"niasa identify FOLDER --fleet ({c} logs)", "logs": c, "processes": 1, **r, "wall_per_log_s": r["wall_s"] / c,
                     "cpu_per_log_s": r["cpu_s"] / c, "workers": worker_memory(out),
                     "same_as_parallel": f"{same}/{min(c, cp)}" if c <= cp else None})
        print(f"fleet of {c}: {r['wall_s']:.1f} s ({r['wall_s'] / c:.1f} s per log), {r['peak_rss_mb']:.0f} MB; {_growth(rows[-1]['workers'])}; "
              f"per-log results identical to the {args.processes}-process run's: {same}/{min(c, cp)}", flush=True)
        save(res)
    c = min(max(args.counts), cp)
    fleet_rows = [x for x in rows if x["processes"] == 1 and "--fleet" in x["run"]]
    res.update(identical_per_log_results=f"{same}/{c}", complete=True,
               rss_growth_mb=fleet_rows[-1]["peak_rss_mb"] - fleet_rows[0]["peak_rss_mb"] if len(fleet_rows) > 1 else 0.0)
    return res


def example(tmp: Path) -> dict:
    from identification import fleet

    rng = np.random.default_rng(7)
    logs = tmp / "example"
    logs.mkdir()
    truths = []
    for i in range(8):
        s, f = 8e6 * float(np.exp(rng.normal(0, 0.03))), 0.62 * float(np.exp(rng.normal(0, 0.02)))
        if i == 5:
            s, f = 1.5 * s, 1.15 * f
        truths.append({"name": f"m{i}", "sigma": s, "f_c": f})
    write_sims([(logs / f"{t['name']}.mcap", None, 200 + i, t["sigma"], t["f_c"]) for i, t in enumerate(truths)])
    t0 = time.perf_counter()
    summary = fleet.identify_fleet([logs], tmp / "example-out", verbose=True)
    t_fleet = time.perf_counter() - t0
    fleet.plot_fleet(summary, ROOT / "docs" / "figures" / "identify_fleet.png")
    days = tmp / "days"
    days.mkdir()
    drift_truth = [{"name": f"day{k}", "sigma": 8e6 + k * 2e6 / 7, "f_c": 0.62 + k * 0.08 / 7} for k in range(8)]
    write_sims([(days / f"{t['name']}.mcap", None, 300 + k, t["sigma"], t["f_c"], k * DAY_NS) for k, t in enumerate(drift_truth)])
    t0 = time.perf_counter()
    series = fleet.identify_drift([days], tmp / "days-out", window_s=3600.0, verbose=True)
    t_drift = time.perf_counter() - t0
    fleet.plot_drift(series, ROOT / "docs" / "figures" / "identify_drift.png")
    print(fleet.format_fleet_table(summary))
    print(fleet.format_drift_table(series))
    return {"fleet": summary, "fleet_truth": truths, "fleet_seconds": t_fleet, "drift": series, "drift_truth": drift_truth,
            "drift_seconds": t_drift}


def machine(load_start: list[float]) -> dict:
    return {"host": platform.node(), "cpus": os.cpu_count(), "loadavg_start": load_start, "loadavg_end": list(os.getloadavg()),
            "python": platform.python_version()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", type=int, default=20)
    ap.add_argument("--samples", type=int, default=100_000)
    ap.add_argument("--counts", type=lambda s: [int(x) for x in s.split(",")], default=[1, 5, 20])
    ap.add_argument("--processes", type=int, default=2)
    ap.add_argument("--simulator", choices=("independent", "logsim"), default="independent",
                    help="scaling logs: tests/independent_sim.py (default) or niasa log's simulator (fast, for 1,000,000-sample logs)")
    ap.add_argument("--parallel-logs", type=int, default=None, metavar="N",
                    help="the --processes run over the first N logs (default: the largest of --counts)")
    ap.add_argument("--logs-per-process", type=int, default=None, metavar="K",
                    help="niasa identify --logs-per-process for the one-process runs of --counts (default: the command's; the "
                         "--processes run always has the command's default)")
    ap.add_argument("--log-dir", default=None, metavar="DIR",
                    help="keep the scaling logs in DIR (written where missing, reused by a later run) instead of a temporary folder")
    ap.add_argument("--part", default="scaling,example",
                    help="scaling, example, figures; logs: only write the scaling logs into --log-dir")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "identify_fleet.json"))
    ap.add_argument("--example-out", default=str(ROOT / "benchmarks" / "results" / "identify_fleet_example.json"))
    args = ap.parse_args(argv)
    if max(args.counts) > args.logs or (args.parallel_logs or 0) > args.logs:
        raise SystemExit("--counts and --parallel-logs must not exceed --logs")
    parts = set(args.part.split(","))
    tmp = Path(tempfile.mkdtemp(prefix="identify_fleet_"))
    try:
        if "logs" in parts and "scaling" not in parts:
            if not args.log_dir:
                raise SystemExit("--part logs needs --log-dir")
            fleet_logs(args, Path(args.log_dir))
        if "scaling" in parts:
            t0, load = time.perf_counter(), list(os.getloadavg())
            command = (f"benchmarks/identify_fleet.py --logs {args.logs} --samples {args.samples} "
                       f"--counts {','.join(map(str, args.counts))} --processes {args.processes} --part scaling"
                       + (f" --simulator {args.simulator}" if args.simulator != "independent" else "")
                       + (f" --parallel-logs {args.parallel_logs}" if args.parallel_logs else "")
                       + (f" --logs-per-process {args.logs_per_process}" if args.logs_per_process is not None else ""))

            def save(res: dict) -> None:
                res.update(machine=machine(load), date=time.strftime("%Y-%m-%d"), seconds=time.perf_counter() - t0, command=command)
                write_json_atomic(args.out, replace_in_strings(res, {str(tmp): "<tmp>", str(ROOT): "<repo>",
                                                                     **({args.log_dir: "<log-dir>"} if args.log_dir else {})}))

            save(scaling(args, tmp, save))
            print(f"wrote {args.out}")
        if "figures" in parts:  # redraw the two figures from the example's results file (no fits)
            from identification import fleet

            d = json.loads(Path(args.example_out).read_text())
            fleet.plot_fleet(d["fleet"], ROOT / "docs" / "figures" / "identify_fleet.png")
            fleet.plot_drift(d["drift"], ROOT / "docs" / "figures" / "identify_drift.png")
        if "example" in parts:
            load = list(os.getloadavg())
            res = example(tmp)
            res.update(machine=machine(load), date=time.strftime("%Y-%m-%d"))
            write_json_atomic(args.example_out, replace_in_strings(res, {str(tmp): "<tmp>", str(ROOT): "<repo>"}))
            print(f"wrote {args.example_out}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
