"""Peak memory of ``niasa montecarlo --trials N --controller both --quiet`` against N, in one run.

The statistics are exact, mergeable histograms and sums (niasa_jax/stats.py): nothing per trial is
kept, so the peak resident set should not grow with N.  Each N runs in a fresh process; the peak is
that process's ``ru_maxrss`` (``os.wait4``).  Target: 10⁶ trials within 50 MB of 10⁵.

    .venv/bin/python benchmarks/memory.py [--trials 100000,1000000] [--out benchmarks/results/memory.json]

A million trials (2 controllers × 8,000 servo periods) takes a few minutes on 2 cores.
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


def run(n: int, out: Path, env: dict[str, str]) -> dict:
    t0 = time.perf_counter()
    p = subprocess.Popen([sys.executable, "-m", "niasa_jax.cli", "montecarlo", "--trials", str(n), "--controller",
                          "both", "--quiet", "--out", str(out)], env=env, cwd=ROOT, stdout=subprocess.DEVNULL)
    _, status, usage = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    if os.waitstatus_to_exitcode(status) != 0:
        raise RuntimeError(f"niasa montecarlo --trials {n} failed")
    doc = json.loads(out.read_text())
    return {"trials": n, "peak_rss_mib": usage.ru_maxrss / 1024.0, "wall_s": wall,
            "trial_steps_per_s": doc["trial_steps_per_s"], "pid_mean_3nm_ms": doc["controllers"]["pid"]["3"]["mean_ms"],
            "reduction_ci95_3nm": doc["reduction_ci95_pct"]["3"], "load": os.getloadavg()[0]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", default="100000,1000000", help="comma-separated trial counts (the first is the reference)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "memory.json"))
    args = ap.parse_args(argv)
    sizes = [int(x) for x in args.trials.split(",")]
    with tempfile.TemporaryDirectory(prefix="niasa-memory-") as tmp:
        env = dict(os.environ, NIASA_COMPILE_CACHE=str(Path(tmp) / "cache"))
        run(2000, Path(tmp) / "warm.json", env)  # fill the compilation cache: every measured run starts alike
        rows = [run(n, Path(tmp) / f"{n}.json", env) for n in sizes]
    base = rows[0]["peak_rss_mib"]
    print(f"{'trials':>10} | {'peak RSS [MiB]':>14} | {'vs first':>9} | {'wall [s]':>8} | {'M trial-steps/s':>15}")
    for r in rows:
        r["delta_mib"] = r["peak_rss_mib"] - base
        print(f"{r['trials']:>10,} | {r['peak_rss_mib']:>14.1f} | {r['delta_mib']:>+9.1f} | {r['wall_s']:>8.1f} | "
              f"{r['trial_steps_per_s'] / 1e6:>15.1f}")
    print(f"target: every N within 50 MB of {sizes[0]:,} trials: {all(abs(r['delta_mib']) * 1.048576 <= 50 for r in rows)}")
    write_json_atomic(args.out, {"host": platform.node(), "cores": os.cpu_count(), "rows": rows})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
