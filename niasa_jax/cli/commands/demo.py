"""``niasa demo``: the whole pipeline on the bundled example log.

1. ``niasa identify data/example.mcap`` — fit σ, F_C (and mass, viscous, offset) to a simulated
   stage log whose truth is in its metadata, write ``DIR/nominal.json`` and its report figure;
2. ``niasa montecarlo --nominal DIR/nominal.json`` — PID vs PID + NIASA with that nominal model over
   seeded trials: a table, ``DIR/results.json`` and ``DIR/settling.png`` (the paper's Fig. 10).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ...errors import NiasaError

REPO_DATA = Path(__file__).resolve().parents[3] / "data"  # niasa_jax/cli/commands/demo.py -> the checkout


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--log", type=Path, default=REPO_DATA / "example.mcap", help="stage log to identify from (default: the bundled example)")
    p.add_argument("--out", type=Path, default=Path("demo-out"), help="output directory (default ./demo-out)")
    p.add_argument("--trials", type=int, default=2000, help="Monte Carlo trials (default 2000)")
    p.add_argument("--seed", type=int, default=1)


def run(args: argparse.Namespace) -> int:
    from .. import main as niasa

    if not args.log.exists():
        raise NiasaError(f"example log '{args.log}' not found; pass --log FILE.mcap (a stage log, see docs/mcap.md)")
    from ..outputs import check_dir

    check_dir("--out", args.out)  # creatable and writable, before any fit or simulation
    nominal = args.out / "nominal.json"
    print(f"== 1/2  niasa identify {args.log} --out {nominal}")
    cache = ["--no-compile-cache"] if getattr(args, "no_compile_cache", False) else []
    rc = niasa(["identify", str(args.log), "--out", str(nominal), "--plot", str(args.out / "identification.png"), *cache])
    if rc:
        return rc
    print(f"\n== 2/2  niasa montecarlo --nominal {nominal} --trials {args.trials} --seed {args.seed}")
    return niasa(["montecarlo", "--nominal", str(nominal), "--trials", str(args.trials), "--seed", str(args.seed),
                  "--out", str(args.out / "results.json"), "--plot", str(args.out / "settling.png"), *cache])
