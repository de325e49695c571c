"""Fuzz ``niasa identify`` across the scales real logs have: exit 0 or 2, never a traceback.

    .venv/bin/python benchmarks/identify_fuzz.py [--logs 200] [--seed 0] [--cases-per-process 10] [--out benchmarks/results/identify_fuzz.json]
    # some cases again, on this code (each row marked with the commit), then into the results:
    .venv/bin/python benchmarks/identify_fuzz.py --only simulation-error --out rerun.json --cases-per-process 8
    .venv/bin/python benchmarks/identify_fuzz.py --merge benchmarks/results/identify_fuzz.json rerun.json --out benchmarks/results/identify_fuzz.json

Each case is a seeded random draw (:func:`draw`) of an independent-simulator log
(``tests/independent_sim.py``, written from the equations, imports nothing from the package):

* servo/sample rate log-uniform 500 Hz … 20 kHz; encoder resolution log-uniform 1 pm … 10 µm;
* force scale log-uniform 1e-3 … 1e5 (F_C = 0.62 N × scale, σ = 8 N/µm × scale × U(0.3, 3));
* moving mass 1.8 kg × scale, or (one case in three) that times a factor log-uniform 1e-3 … 1
  (a displacement-driven rig: small mass, stiff friction);
* move schedule: settle-and-dwell (2–24 moves), µm moves (1 µm … 5 mm), back-to-back random moves
  (many small reversals, an "earthquake record"), long sliding moves in one direction only (no
  reversal at all), or 2–3 moves only (too few reversals);
* force timing zoh or sampled; force noise 0 … 5 % of F_C; with or without the command topic.

The controller (PID + the simulator's loop) is scaled with the plant: k_P = m ω², k_D = 0.7 m ω,
k_I = k_P ω / 33, with ω = min(2π·106 Hz, 2π·rate/75) (the 8 kHz logs' own ratio), m the mass the
controller is tuned for (the true one: tuned for a heavier stage, the loop on a light one diverges).  Each log is fitted by the CLI's
own entry point in this process (``niasa_jax.cli.main(["identify", ...])``); an exception that
leaves it is a traceback.  Counts: exit 0, exit 2 by reason (the message up to its first digit or
colon), tracebacks (target 0), and whether every exit 2 printed exactly one stderr line.  A row
records the fit's method and its σ, F_C and m relative to the truth (a usable nominal far from
it is a wrong verdict); a rerun row (``--only``) also its commit and the row it replaces (``before``).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import math
import os
import re
import sys
import tempfile
import time
import traceback

os.environ.setdefault("JAX_PLATFORMS", "cpu")
HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))

import numpy as np  # noqa: E402

import independent_sim as S  # noqa: E402

SCHEDULES = ("settle", "micro", "random", "sliding_only", "few")
#: the simulator's cost per log is bounded: servo periods × substeps at most this
MAX_WORK = 2.0e6


def draw(rng: np.random.Generator, index: int) -> dict:
    """One fuzz case (JSON-ready): truth keywords, schedule name and size, options."""
    rate = float(math.exp(rng.uniform(math.log(500.0), math.log(20000.0))))
    scale = float(10.0 ** rng.uniform(-3.0, 5.0))
    mass_factor = float(10.0 ** rng.uniform(-3.0, 0.0)) if rng.uniform() < 1 / 3 else 1.0
    return {
        "index": index,
        "rate_hz": rate,
        "encoder_m": float(10.0 ** rng.uniform(-12.0, -5.0)),
        "force_scale": scale,
        "mass_factor": mass_factor,
        "sigma_factor": float(rng.uniform(0.3, 3.0)),
        "schedule": SCHEDULES[int(rng.integers(len(SCHEDULES)))],
        "moves": int(rng.integers(2, 25)),
        "force_timing": "sampled" if rng.uniform() < 0.3 else "zoh",
        "noise_rel": float(rng.choice([0.0, 0.002, 0.01, 0.05])),
        "command": bool(rng.uniform() < 0.7),
        "seed": int(rng.integers(1 << 30)),
        "samples": int(rng.choice(LENGTHS)),
    }


def truth_of(case: dict) -> S.Truth:
    k, rate = case["force_scale"], case["rate_hz"]
    mass = 1.8 * k * case["mass_factor"]
    m_ctrl = mass  # tuned for the true mass: a loop tuned for 1 kg on a 1 g stage diverges
    sigma = 8e6 * k * case["sigma_factor"]
    omega = min(2 * math.pi * 106.0, 2 * math.pi * rate / 75.0)
    # RK4 must resolve the pre-rolling resonance sqrt(2 sigma / m) inside the servo period
    w_pre = math.sqrt(2.0 * sigma / mass)
    substeps = int(min(4000, max(32, math.ceil(w_pre / rate / 0.5))))
    return S.Truth(sigma=sigma, f_c=0.62 * k, mass=mass, kp=m_ctrl * omega**2, kd=0.7 * m_ctrl * omega, ki=m_ctrl * omega**3 / 33.0,
                   servo_rate=rate, substeps=substeps, encoder=case["encoder_m"], force_timing=case["force_timing"],
                   actuator_tau_s=min(50e-6, 0.2 / rate), force_noise_std=case["noise_rel"] * 0.62 * k)


def schedule_of(case: dict) -> S.Schedule:
    rng = np.random.default_rng([case["seed"], 7])
    name, n, rate = case["schedule"], case["moves"], case["rate_hz"]
    if name == "settle":
        return S.settle_and_dwell(rng, n_moves=n)
    if name == "micro":
        return S.micro_moves(rng, n_moves=n, servo_rate=rate)
    if name == "few":
        return S.settle_and_dwell(rng, n_moves=int(rng.integers(2, 4)))
    if name == "random":  # back-to-back short moves of random length and direction: many small reversals
        return S.micro_moves(rng, n_moves=4 * n, dmin=2e-7, dmax=2e-4, dwell_s=0.002, servo_rate=rate)
    if name == "sliding_only":  # long moves, all in one direction: no reversal
        t, x, rows = 0.1, 0.0, []
        for _ in range(max(2, n // 4)):
            d = float(rng.uniform(5e-3, 1e-2))
            T = max(S._duration(d), 40.0 / rate)
            rows.append((t, x, d, T))
            t += T + 0.05
            x += d
        return S._schedule(rows, t)
    raise ValueError(name)


#: every log is cut to one of these lengths [samples]: logs of a few lengths share the identifier's
#: compiled programs (a warm fit of such a log takes ~0.5 s, a cold one ~10–40 s of compiling)
LENGTHS = (2048, 4096, 8192)


def make_log(case: dict, path: str) -> dict:
    """Simulate the case (its duration cut so that the simulator's work stays under MAX_WORK) and
    write it as MCAP; returns facts of the log."""
    from identification.mcap import write_log

    truth = truth_of(case)
    sched = schedule_of(case)
    n = case["samples"]
    t_log = n / truth.servo_rate
    t_max = min(t_log, MAX_WORK / (truth.servo_rate * truth.substeps))
    if sched.t_start[-1] + sched.duration[-1] > t_max:  # keep the moves that end in time (at least one)
        keep = max(1, int(np.searchsorted(sched.t_start + sched.duration, t_max)))
        sched = S.Schedule(sched.t_start[:keep], sched.x_start[:keep], sched.distance[:keep], sched.duration[:keep], sched.t_end)
    # the log's length is fixed (the last move's dwell stretched or cut); a stiff plant needs many
    # substeps: then fewer samples
    n = min(n, int(MAX_WORK / truth.substeps))
    sched = dataclasses.replace(sched, t_end=n / truth.servo_rate)
    res = S.simulate(truth, sched, case["seed"])
    res = {k: (v[:n] if isinstance(v, np.ndarray) and v.shape and v.shape[-1] >= n else v) for k, v in res.items()}
    write_log(path, res["t"], res["position"], res["force"], res["command"] if case["command"] else None, metadata=res["metadata"])
    return {"samples": int(res["t"].size), "samples_drawn": case["samples"], "seconds": float(res["t"][-1]), "substeps": truth.substeps, "moves": int(sched.distance.size),
            "finite": bool(np.all(np.isfinite(res["position"])) and np.all(np.isfinite(res["force"])))}


def run_cli(argv: list[str]) -> dict:
    """``niasa`` in this process: exit code, stderr lines, and the traceback if one escaped."""
    from niasa_jax.cli import main

    err, out = io.StringIO(), io.StringIO()
    tb = None
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        try:
            rc = main(argv)
        except SystemExit as exc:  # argparse
            rc = exc.code if isinstance(exc.code, int) else 1
        except Exception:  # noqa: BLE001 - what the fuzz looks for
            rc, tb = None, traceback.format_exc()
    lines = [ln for ln in err.getvalue().splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("niasa: error:")]
    return {"rc": rc, "traceback": tb, "error_lines": errors, "error": errors[-1] if errors else None}


def reason_key(msg: str | None) -> str:
    """A message's kind: its text after the path, up to the first number."""
    if not msg:
        return "(none)"
    m = msg.removeprefix("niasa: error: ")
    m = re.sub(r"^\S+\.mcap:\s*", "", m)
    return re.split(r"[-+]?\d", m, maxsplit=1)[0].strip()[:70]


def run_case(case: dict, workdir: str, extra: list[str] = ()) -> dict:
    path = os.path.join(workdir, f"fuzz-{case['index']}.mcap")
    t0 = time.perf_counter()
    facts = make_log(case, path)
    t1 = time.perf_counter()
    r = run_cli(["identify", path, "--out", os.path.join(workdir, f"fuzz-{case['index']}.json"), "--no-plot", "--quiet", *extra])
    out = {**case, **facts, "simulate_seconds": t1 - t0, "identify_seconds": time.perf_counter() - t1, **r}
    if r["rc"] == 0:
        with open(os.path.join(workdir, f"fuzz-{case['index']}.json")) as f:
            doc = json.load(f)
        out["usable"] = doc["nominal"]["usable"]
        out["nominal_reason"] = doc["nominal"]["reason"][:200]
        out["notes"] = (doc.get("fit") or {}).get("notes")
        out["method"] = doc.get("method")
        sim = doc.get("simulation_error") or {}
        if sim.get("gates"):
            out["simulation_error_gates"] = sim["gates"]
        # the fit against the truth: a usable nominal far from it is a wrong verdict
        truth = truth_of(case)
        ps = doc.get("parameters") or {}
        for name, true in (("sigma", truth.sigma), ("f_c", truth.f_c), ("mass", truth.mass)):
            v = (ps.get(name) or {}).get("value")
            out[f"{name}_rel_error"] = (v / true - 1.0) if isinstance(v, (int, float)) and math.isfinite(v) else None
    os.remove(path)
    return out


def summarise(rows: list[dict]) -> dict:
    reasons: dict[str, int] = {}
    for r in rows:
        if r["rc"] == 2:
            k = reason_key(r["error"])
            reasons[k] = reasons.get(k, 0) + 1
    return {"logs": len(rows), "exit_0": sum(r["rc"] == 0 for r in rows), "exit_0_usable": sum(bool(r.get("usable")) for r in rows),
            "exit_2": sum(r["rc"] == 2 for r in rows), "exit_2_by_reason": dict(sorted(reasons.items(), key=lambda kv: -kv[1])),
            "exit_2_not_one_line": sum(r["rc"] == 2 and len(r["error_lines"]) != 1 for r in rows),
            "tracebacks": sum(r["traceback"] is not None for r in rows),
            "other_exit": sum(r["rc"] not in (0, 2) and r["traceback"] is None for r in rows)}


#: what a case's outcome depends on: the packages and the simulator that writes the logs
CODE_PATHS = ("identification", "niasa_jax", "tests/independent_sim.py")


def code_commit() -> str:
    """The last commit that changed the code a case runs (:data:`CODE_PATHS`; a commit of the
    benchmark or the docs does not move it), ``+dirty`` where that code has uncommitted edits."""
    import subprocess

    root = os.path.join(HERE, "..")
    try:
        head = subprocess.run(["git", "log", "-1", "--format=%h", "--abbrev=12", "--", *CODE_PATHS], cwd=root, capture_output=True,
                              text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", *CODE_PATHS], cwd=root, capture_output=True,
                               text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+dirty" if dirty else "")


def went_by_simulation_error(row: dict) -> bool:
    """Whether a results row's identify fitted by simulation error (rows before ``method`` was
    recorded: their σ or F_C reason says so)."""
    if row.get("method"):
        return row["method"] == "simulation_error"
    return "simulation error:" in (row.get("nominal_reason") or "")


def select(spec: str, rows: list[dict]) -> list[int]:
    """``--only``: indices and ranges ``"3,7,10-12"``, or ``simulation-error`` (the rows of the base
    results that went by the simulation-error fit, :func:`went_by_simulation_error`)."""
    if spec == "simulation-error":
        return [r["index"] for r in sorted(rows, key=lambda r: r["index"]) if went_by_simulation_error(r)]
    out: list[int] = []
    for part in spec.split(","):
        a, _, b = part.strip().partition("-")
        if not a.isdigit() or (b and not b.isdigit()):
            raise SystemExit(f"identify_fuzz: --only {spec!r}: expected indices and ranges such as 3,7,10-12, or simulation-error")
        out += list(range(int(a), int(b or a) + 1))
    return out


def merge_docs(docs: list[tuple[str, dict]]) -> dict:
    """Rows combined by case index, a later-run row (``run_at``, rows of the first run have none)
    replacing an earlier one; ``seconds`` summed (a rerun file's is 0: its time is its ``reruns``
    entry's); ``reruns`` entries kept one per (commit, file)."""
    rows: dict[int, dict] = {}
    reruns: dict[tuple[str, str], dict] = {}
    fixed: dict[tuple[int, str], dict] = {}  # rerun rows a run on a later commit replaced (the record of what it fixed)
    secs = 0.0
    for name, d in docs:
        for r in d["rows"]:
            old = rows.get(r["index"])
            loser = r
            if old is None or (r.get("run_at") or "") >= (old.get("run_at") or ""):
                rows[r["index"]], loser = r, old
            win = rows[r["index"]]
            if loser and loser.get("code_commit") and loser["code_commit"] != win.get("code_commit"):
                fixed[(loser["index"], loser["code_commit"])] = {
                    "index": loser["index"], "code_commit": loser["code_commit"], "rc": loser["rc"], "usable": loser.get("usable"),
                    **{k: loser.get(k) for k in ("sigma_rel_error", "f_c_rel_error", "mass_rel_error")},
                    "traceback": loser["traceback"].strip().splitlines()[-1] if loser.get("traceback") else None}
        for e in d.get("reruns", []):
            reruns[(e["commit"], e["file"])] = e
        for e in d.get("replaced", []):
            fixed[(e["index"], e["code_commit"])] = e
        secs += float(d.get("seconds") or 0.0)
    out = [rows[i] for i in sorted(rows)]
    return {"summary": summarise(out), "rows": out, "seconds": secs, "reruns": list(reruns.values()),
            "replaced": [fixed[k] for k in sorted(fixed)]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--first", type=int, default=0, help="start at this case, keeping the rows before it from --out (resume)")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "identify_fuzz.json"))
    ap.add_argument("--cases-per-process", type=int, default=0, metavar="K",
                    help="run the cases in child processes of K cases each, resuming --out (0: all in this process); "
                         "one process's compiled programs add up, ~40 cases ran out of memory maps in XLA's compiler")
    ap.add_argument("--merge", nargs="+", default=None, metavar="JSON",
                    help="no runs: combine the rows of these results files (slices run in parallel with --first, reruns of "
                         "--only) into --out; of two rows of one case the later-run one is kept")
    ap.add_argument("--only", default=None, metavar="SPEC",
                    help="rerun only these cases of --base into --out (its rows marked with the code's commit, code_commit(); cases --out "
                         "already has on this commit are skipped: resume): indices and ranges '3,7,10-12', or "
                         "'simulation-error' (the cases --base records as fitted by simulation error); then "
                         "--merge BASE OUT --out BASE puts them in")
    ap.add_argument("--base", default=os.path.join(HERE, "results", "identify_fuzz.json"),
                    help="with --only: the results the cases are selected from; each rerun row keeps its row there as 'before'")
    args = ap.parse_args(argv)
    from niasa_jax.io_utils import write_json_atomic

    if args.merge:
        docs = []
        for path in args.merge:
            with open(path) as f:
                docs.append((path, json.load(f)))
        doc = merge_docs(docs)
        merged = [m for _, d in docs for m in d.get("merged", [])]  # file names: no machine's paths
        merged += [b for b in map(os.path.basename, args.merge) if b not in merged]
        write_json_atomic(args.out, {**doc, "seed": args.seed, "merged": merged, "cpu_count": os.cpu_count()})
        print_table(doc["summary"], args.out)
        return 0

    if args.only is not None:
        return rerun(args)

    if args.cases_per_process > 0:  # each child a fresh process (its own compiled programs), resuming --out
        spans = [(a, min(a + args.cases_per_process, args.logs)) for a in range(args.first, args.logs, args.cases_per_process)]
        # the draw of case i does not depend on --logs
        return in_children([(f"{a}-{b - 1}", ["--first", str(a), "--logs", str(b)]) for a, b in spans], args)

    rng = np.random.default_rng(args.seed)
    cases = [draw(rng, i) for i in range(args.logs)][args.first:]
    rows, secs0 = [], 0.0
    if args.first and os.path.exists(args.out):  # resume: keep the rows already run (and their time)
        with open(args.out) as f:
            old = json.load(f)
        rows = [r for r in old["rows"] if r["index"] < args.first]
        secs0 = float(old.get("seconds") or 0.0)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for case in cases:
            r = run_case(case, tmp)
            rows.append(r)
            tag = "TRACEBACK" if r["traceback"] else f"exit {r['rc']}"
            print(f"{case['index']:4d} {case['rate_hz']:7.0f} Hz q {case['encoder_m']:.1e} m F {case['force_scale']:.1e} "
                  f"m x{case['mass_factor']:.1e} {case['schedule']:12s} {case['force_timing']:7s} cmd {int(case['command'])} "
                  f"{r['samples']:6d} samples: {tag} {(r['error'] or r.get('nominal_reason') or '')[:90]}  "
                  f"({r['identify_seconds']:.0f} s)", file=sys.stderr, flush=True)
            if r["traceback"]:
                print(r["traceback"], file=sys.stderr)
            doc = {"summary": summarise(rows), "rows": rows, "seconds": secs0 + time.perf_counter() - t0, "seed": args.seed,
                   "cpu_count": os.cpu_count()}
            write_json_atomic(args.out, json.loads(json.dumps(doc, default=float)))
    s = summarise(rows)
    print_table(s, args.out)
    return 0 if clean(s) else 1


def rerun(args) -> int:
    """``--only``: the selected cases of ``--base`` run again on this code, into ``--out``."""
    from niasa_jax.io_utils import write_json_atomic

    with open(args.base) as f:
        base = {r["index"]: r for r in json.load(f)["rows"]}
    indices = select(args.only, list(base.values()))
    commit = code_commit()
    doc = {"rows": [], "seconds": 0.0, "reruns": []}
    if os.path.exists(args.out):
        with open(args.out) as f:
            doc = json.load(f)
    done = {r["index"] for r in doc["rows"] if r.get("code_commit") == commit}
    todo = [i for i in indices if i not in done]
    if args.cases_per_process > 0:  # children of K cases each, all resuming --out
        parts = [",".join(str(i) for i in todo[a:a + args.cases_per_process]) for a in range(0, len(todo), args.cases_per_process)]
        return in_children([(part, ["--only", part, "--base", args.base]) for part in parts], args)
    rng = np.random.default_rng(args.seed)
    cases = [draw(rng, i) for i in range(max(todo, default=-1) + 1)]
    name = os.path.basename(args.out)
    entry = next((e for e in doc["reruns"] if e["commit"] == commit and e["file"] == name), None)
    if entry is None:
        entry = {"commit": commit, "file": name, "only": args.only, "indices": [], "seconds": 0.0}
        doc["reruns"].append(entry)
    with tempfile.TemporaryDirectory() as tmp:
        for i in todo:
            t0 = time.perf_counter()
            r = run_case(cases[i], tmp)
            b = base.get(i, {})
            r.update(code_commit=commit, run_at=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                     before={k: b.get(k) for k in ("rc", "usable", "nominal_reason", "traceback")})
            doc["rows"] = sorted([x for x in doc["rows"] if x["index"] != i] + [r], key=lambda x: x["index"])
            entry["indices"] = sorted(set(entry["indices"]) | {i})
            entry["seconds"] += time.perf_counter() - t0
            entry["date"] = time.strftime("%Y-%m-%d", time.gmtime())
            tag = "TRACEBACK" if r["traceback"] else f"exit {r['rc']}"
            print(f"{i:4d} {cases[i]['rate_hz']:7.0f} Hz {cases[i]['schedule']:12s} {r['samples']:6d} samples: {tag} "
                  f"{(r['error'] or r.get('nominal_reason') or '')[:100]}  ({r['identify_seconds']:.0f} s)", file=sys.stderr, flush=True)
            if r["traceback"]:
                print(r["traceback"], file=sys.stderr)
            doc["summary"] = summarise(doc["rows"])
            write_json_atomic(args.out, json.loads(json.dumps(doc, default=float)))
    return 0 if not doc["rows"] or clean(summarise(doc["rows"])) else 1


def clean(s: dict) -> bool:
    """Whether a summary has no traceback, no exit 2 of other than one line and no other exit."""
    return s["tracebacks"] == 0 and s["exit_2_not_one_line"] == 0 and s["other_exit"] == 0


def in_children(parts: list[tuple[str, list[str]]], args) -> int:
    """Run each part (its label, its arguments) in a fresh process of this script (its own compiled
    programs), all resuming ``args.out``; then the table of the whole file.  A child's exit 1 is a
    traceback or a bad exit among its cases, reported in ``--out``; any other stops the run."""
    import subprocess

    for label, extra in parts:
        rc = subprocess.call([sys.executable, os.path.abspath(__file__), "--seed", str(args.seed), *extra, "--out", args.out])
        if rc not in (0, 1):
            print(f"identify_fuzz: cases {label}: the child process ended with {rc}", file=sys.stderr)
            return rc
    with open(args.out) as f:
        s = summarise(json.load(f)["rows"])
    print_table(s, args.out)
    return 0 if clean(s) else 1


def print_table(s: dict, out: str) -> None:
    print("\n| outcome | logs |\n|---|---|")
    print(f"| exit 0 | {s['exit_0']} (nominal usable {s['exit_0_usable']}) |")
    for k, v in s["exit_2_by_reason"].items():
        print(f"| exit 2: {k} | {v} |")
    print(f"| exit 2 with other than one stderr line | {s['exit_2_not_one_line']} |")
    print(f"| traceback | {s['tracebacks']} |")
    print(f"| other exit | {s['other_exit']} |")
    print(f"\nwrote {out}")


if __name__ == "__main__":
    sys.exit(main())
