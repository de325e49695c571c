"""The first-mode map of `niasa robustness --structure`: what docs/robustness.md's structure section reads.

Runs ``niasa robustness --truths none --structure --out DIR --quiet`` (6 frequencies × 4 dampings ×
200 trials per cell, PID and PID + NIASA, seed 0, the default study; pass other ``niasa robustness``
options after ``--``) in a fresh process, measures its wall and CPU time and peak RSS, and stores the
JSON's ``structure`` block with them in benchmarks/results/robustness_structure.json (temp file,
then rename), and its figure at the tightest band in docs/figures/robustness_structure_3nm.png.  Sized to finish in a few minutes on 2 loaded cores (2 × 24 × 200 trials × 8000 servo
periods = 77 M trial-steps).

    .venv/bin/python benchmarks/robustness_structure.py [-- --structure-trials 100]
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


def main(argv: list[str] | None = None) -> int:
    extra = list(argv if argv is not None else sys.argv[1:])
    if extra[:1] == ["--"]:
        extra = extra[1:]
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    load = [os.getloadavg()[0]]
    args = ["--truths", "none", "--structure", "--quiet", *extra]
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "niasa_jax.cli", "robustness", "--out", str(Path(tmp) / "r"), *args]
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, cwd=ROOT, env=env)
        wall = time.perf_counter() - t0
        ru = resource.getrusage(resource.RUSAGE_CHILDREN)
        doc = json.loads((Path(tmp) / "r" / "robustness.json").read_text())
    load.append(os.getloadavg()[0])
    res = {"command": "niasa robustness --out DIR " + " ".join(args), "date": dt.datetime.now(dt.timezone.utc).date().isoformat(),
           "host": platform.node(), "cores": os.cpu_count(),
           "machine": {"loadavg_start": [load[0]], "loadavg_end": [load[-1]]}, "wall_s": wall,
           "cpu_s": ru.ru_utime + ru.ru_stime, "peak_rss_mib": ru.ru_maxrss / 1024.0, "structure": doc["structure"]}
    out = ROOT / "benchmarks" / "results" / "robustness_structure.json"
    sys.path.insert(0, str(ROOT))
    from niasa_jax.io_utils import write_json_atomic

    write_json_atomic(out, res)
    from niasa_jax.plots.structure import structure_map_figure

    fig = ROOT / "docs" / "figures" / "robustness_structure_3nm.png"
    structure_map_figure(res["structure"], min(res["structure"]["pid"], key=float), str(fig))
    print(f"{wall:.0f} s wall, {res['cpu_s']:.0f} s CPU, peak RSS {res['peak_rss_mib']:.0f} MiB; wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
