"""Hold-out of `niasa tune` for ±10 nm and ±3 nm: the tuned settings and their hold-out settling times.

Runs ``niasa tune --tolerance-nm T --out DIR --quiet`` (defaults: 512 training trials, seed 0;
2000 hold-out trials, seed 1 — the trials of ``benchmarks/results/montecarlo.json``) in a fresh
process for each tolerance, reads its ``tune.json`` and keeps what docs/tune.md's hold-out table
shows: the parameters before and after, the hold-out statistics per band before (the paper's
setting) and after, the ringing counts, and each run's wall time.  Writes
benchmarks/results/tune_holdout.json (temp file, then rename).

    .venv/bin/python benchmarks/tune_holdout.py [--tolerances 10,3] [--trials 512] [--holdout-trials 2000]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_tune(tol: float, trials: int, holdout_trials: int, out: Path) -> tuple[dict, float]:
    cmd = [sys.executable, "-m", "niasa_jax.cli", "tune", "--tolerance-nm", f"{tol:g}", "--out", str(out),
           "--trials", str(trials), "--holdout-trials", str(holdout_trials), "--quiet"]
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=ROOT, env=env)
    wall = time.perf_counter() - t0
    return json.loads((out / "tune.json").read_text()), wall


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tolerances", default="10,3", help="comma-separated bands to tune for [nm] (default 10,3)")
    ap.add_argument("--trials", type=int, default=512)
    ap.add_argument("--holdout-trials", type=int, default=2000)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "tune_holdout.json")
    args = ap.parse_args(argv)
    runs = []
    load = [os.getloadavg()[0]]
    for tol in (float(t) for t in args.tolerances.split(",")):
        with tempfile.TemporaryDirectory() as tmp:
            tj, wall = run_tune(tol, args.trials, args.holdout_trials, Path(tmp) / "tune")
        load.append(os.getloadavg()[0])
        h = tj["holdout"]
        runs.append({"tolerance_nm": tol, "wall_s": wall, "parameters": tj["parameters"],
                     "training": {k: tj["training"][k] for k in ("trials", "seed", "max_reversals")},
                     "holdout": {"trials": h["trials"], "seed": h["seed"], "by_controller": h["by_controller"],
                                 "ringing": h["ringing"]},
                     "trial_steps": tj.get("trial_steps")})
        after = h["by_controller"]["after"]["niasa"]
        print(f"tuned for ±{tol:g} nm ({wall:.0f} s): {tj['parameters']['after']}; hold-out mean "
              + ", ".join(f"±{b} nm {v['mean_ms']:.1f} ms" for b, v in after.items()))
    res = {"command": "python benchmarks/tune_holdout.py " + " ".join(argv if argv is not None else sys.argv[1:]),
           "date": dt.datetime.now(dt.timezone.utc).date().isoformat(), "host": platform.node(),
           "cores": os.cpu_count(), "machine": {"loadavg_start": [load[0]], "loadavg_end": [load[-1]]},
           "load_after_each": load, "runs": runs}
    from niasa_jax.io_utils import write_json_atomic

    write_json_atomic(args.out, res)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
