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

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from robustness_default import timed_robustness  # noqa: E402
from niasa_jax.io_utils import write_json_atomic  # noqa: E402
from niasa_jax.plots.structure import structure_map_figure  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    extra = list(argv if argv is not None else sys.argv[1:])
    if extra[:1] == ["--"]:
        extra = extra[1:]
    args = ["--truths", "none", "--structure", "--quiet", *extra]
    doc, res = timed_robustness(args, args)
    res["structure"] = doc["structure"]
    out = ROOT / "benchmarks" / "results" / "robustness_structure.json"
    write_json_atomic(out, res)
    fig = ROOT / "docs" / "figures" / "robustness_structure_3nm.png"
    structure_map_figure(res["structure"], min(res["structure"]["pid"], key=float), str(fig))
    print(f"{res['wall_s']:.0f} s wall, {res['cpu_s']:.0f} s CPU, peak RSS {res['peak_rss_mib']:.0f} MiB; wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
