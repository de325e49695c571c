"""Whole-process start-up times: cold (empty compilation cache) and warm (cache filled), side by side.

Each command runs in a fresh process (what a user waits for, interpreter start included):

* ``niasa --help`` (no JAX, no NumPy: target < 0.3 s);
* ``import ml_dtypes`` (CPU seconds; every JAX process pays it: 0.7.0 took 1.2 s, 0.6.0 0.02 s);
* ``niasa montecarlo --trials 2000 --seed 1 --quiet`` (target, warm: < 3 s), cold on a new cache
  directory, then warm (the best of ``--repeats``) and, as the reference in the same run, with
  ``--no-compile-cache``; the JSON's ``compile_seconds`` / ``run_seconds`` split each;
* ``niasa demo`` (identify the bundled log, then 2,000 trials; target, warm: < 12 s), cold and warm.

    .venv/bin/python benchmarks/startup.py [--repeats 3] [--skip-demo] [--out benchmarks/results/startup.json]

The cache goes to a temporary directory (``NIASA_COMPILE_CACHE``), never the user's.  About 2
minutes on 2 cores; the machine's load (``os.getloadavg``) is recorded beside the numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from niasa_jax.io_utils import write_json_atomic  # noqa: E402  (no JAX)

NIASA = [sys.executable, "-m", "niasa_jax.cli"]


def timed(args: list[str], env: dict[str, str], cwd: Path) -> float:
    t0 = time.perf_counter()
    r = subprocess.run(NIASA + args, env=env, cwd=cwd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise RuntimeError(f"niasa {' '.join(args)} failed ({r.returncode}): {r.stderr.strip()[-500:]}")
    return wall


def import_row(module: str, repeats: int = 3) -> dict:
    """CPU seconds to import ``module`` after NumPy in a fresh interpreter (best of ``repeats``), and its version."""
    code = (f"import time, numpy; t = time.process_time(); import {module} as m; "
            "print(time.process_time() - t, getattr(m, '__version__', '?'))")
    runs = [subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
            for _ in range(repeats)]
    return {"command": f"import {module} {runs[0][1]}", "case": f"CPU s, best of {repeats}",
            "wall_s": min(float(r[0]) for r in runs)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--skip-demo", action="store_true")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "startup.json"))
    args = ap.parse_args(argv)
    rows: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="niasa-startup-") as tmp:
        tmp = Path(tmp)
        env = dict(os.environ, NIASA_COMPILE_CACHE=str(tmp / "cache"))

        def mc(tag: str, extra: list[str] = ()) -> dict:
            out = tmp / f"{tag}.json"
            wall = timed(["montecarlo", "--trials", "2000", "--seed", "1", "--quiet", "--out", str(out), *extra], env, tmp)
            doc = json.loads(out.read_text())
            return {"wall_s": wall, "seconds": doc["seconds"], "compile_seconds": doc["compile_seconds"],
                    "run_seconds": doc["run_seconds"], "load": os.getloadavg()[0]}

        help_s = min(timed(["--help"], env, tmp) for _ in range(max(5, args.repeats)))
        rows.append({"command": "niasa --help", "case": "best of 5", "wall_s": help_s, "target_s": 0.3})
        rows.append(import_row("ml_dtypes"))  # JAX's dtype package: 0.7.0 took 1.2 CPU-s here, hence the < 0.7 pin
        cold = mc("cold")
        warm, nocache = [], []
        for i in range(args.repeats):  # interleaved: warm cache vs no cache, same minutes
            warm.append(mc(f"warm{i}"))
            nocache.append(mc(f"nocache{i}", ["--no-compile-cache"]))
        best = lambda xs: min(xs, key=lambda r: r["wall_s"])  # noqa: E731
        rows += [{"command": "niasa montecarlo --trials 2000 --seed 1", "case": "cold (empty cache)", **cold},
                 {"command": "niasa montecarlo --trials 2000 --seed 1", "case": f"warm (best of {args.repeats})",
                  **best(warm), "target_s": 3.0},
                 {"command": "niasa montecarlo --trials 2000 --seed 1", "case": f"--no-compile-cache (best of {args.repeats})",
                  **best(nocache)}]
        same = all(json.loads((tmp / f"warm{i}.json").read_text())["controllers"] ==
                   json.loads((tmp / "cold.json").read_text())["controllers"] for i in range(args.repeats))
        if not args.skip_demo:
            rows.append({"command": "niasa demo", "case": "cold (empty cache)",
                         "wall_s": timed(["demo", "--out", str(tmp / "demo-cold")], dict(env, NIASA_COMPILE_CACHE=str(tmp / "c2")), tmp),
                         "load": os.getloadavg()[0]})
            rows.append({"command": "niasa demo", "case": f"warm (best of {args.repeats})", "target_s": 12.0,
                         "wall_s": min(timed(["demo", "--out", str(tmp / f"demo{i}")], dict(env, NIASA_COMPILE_CACHE=str(tmp / "c2")), tmp)
                                       for i in range(args.repeats)), "load": os.getloadavg()[0]})
    print(f"{'command':<42} {'case':<30} {'wall [s]':>9} {'compile':>8} {'run':>6} {'target':>7}")
    for r in rows:
        print(f"{r['command']:<42} {r['case']:<30} {r['wall_s']:>9.2f} "
              f"{r.get('compile_seconds', float('nan')):>8.2f} {r.get('run_seconds', float('nan')):>6.2f} "
              f"{('< ' + format(r['target_s'], 'g')) if 'target_s' in r else '':>7}")
    print(f"cached runs give the cold run's statistics: {same}; load average now {os.getloadavg()[0]:.1f} "
          f"on {os.cpu_count()} cores")
    doc = {"host": platform.node(), "cores": os.cpu_count(), "rows": rows, "cached_equals_cold": same}
    write_json_atomic(args.out, doc)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
