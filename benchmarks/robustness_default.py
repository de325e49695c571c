"""The default `niasa robustness` run: what docs/robustness.md's "What the default run finds" reads.

Runs ``niasa robustness --out DIR --quiet`` (5 truths × 67 settings × 600 trials + 5 × 2000 PID,
seed 0; pass other ``niasa robustness`` options after ``--``) in a fresh process, measures its wall
and CPU time and peak RSS, and stores its ``robustness.json`` with them in
benchmarks/results/robustness.json (temp file, then rename).

    .venv/bin/python benchmarks/robustness_default.py [-- --trials 300]
"""

from __future__ import annotations

import datetime as dt
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def timed_robustness(args: list[str], shown: list[str]) -> tuple[dict, dict]:
    """Run ``niasa robustness --out DIR *args`` in a fresh process: its ``robustness.json`` and the
    record of the run (``shown`` as the command's options, date, host, load, wall and CPU seconds of
    the child, its peak RSS)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    load = [os.getloadavg()[0]]
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "niasa_jax.cli", "robustness", "--out", str(Path(tmp) / "r"), *args]
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, cwd=ROOT, env=env)
        wall = time.perf_counter() - t0
        ru = resource.getrusage(resource.RUSAGE_CHILDREN)
        doc = json.loads((Path(tmp) / "r" / "robustness.json").read_text())
    load.append(os.getloadavg()[0])
    record = {"command": "niasa robustness --out DIR " + " ".join(shown), "date": dt.datetime.now(dt.timezone.utc).date().isoformat(),
              "host": platform.node(), "cores": os.cpu_count(),
              "machine": {"loadavg_start": [load[0]], "loadavg_end": [load[-1]]}, "wall_s": wall,
              "cpu_s": ru.ru_utime + ru.ru_stime, "peak_rss_mib": ru.ru_maxrss / 1024.0}
    return doc, record


def main(argv: list[str] | None = None) -> int:
    extra = list(argv if argv is not None else sys.argv[1:])
    if extra[:1] == ["--"]:
        extra = extra[1:]
    doc, res = timed_robustness(["--quiet", *extra], extra)
    res["robustness"] = doc
    out = ROOT / "benchmarks" / "results" / "robustness.json"
    sys.path.insert(0, str(ROOT))
    from niasa_jax.io_utils import write_json_atomic

    write_json_atomic(out, res)
    print(f"{res['wall_s']:.0f} s wall, {res['cpu_s']:.0f} s CPU, peak RSS {res['peak_rss_mib']:.0f} MiB; wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
