"""Coverage of the 95 % reduction intervals against repeated independent studies on the simulator.

One run of ``R × n`` trials (the paper's study, PID and PID + NIASA) is cut into ``R`` independent
studies of ``n`` consecutive trials (a trial depends only on (seed, index), so disjoint index ranges
are independent studies).  Each study's interval (``reduction_ci95_pct``, the paired delta method of
niasa_jax/stats.py) is checked against the reduction of a separate reference study of ``M`` trials
(another seed) whose own interval is ``sqrt(n/M)`` as wide.  The fraction of studies whose interval
covers the reference should be 95 % within the binomial error sqrt(0.95·0.05/R) (and the reference's
own error, which lowers it slightly); also reported: the mean half-width against the spread of the
studies' reductions (1.96 × their standard deviation), which should agree.

    .venv/bin/python benchmarks/ci_coverage.py [--studies 200] [--trials 500] [--reference 100000]
        [--out benchmarks/results/ci_coverage.json]

About 5 minutes on 2 cores with the defaults.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from niasa_jax.runtime import configure  # noqa: E402

configure()

import numpy as np  # noqa: E402

import niasa_jax as nj  # noqa: E402
from niasa_jax.io_utils import write_json_atomic  # noqa: E402
from niasa_jax.engine.stats import PairedStats, SettleStats, reduction_pct  # noqa: E402


def study_ci(tp: np.ndarray, tn: np.ndarray, tols: list[float]) -> tuple[dict, dict]:
    p, n = SettleStats.from_times(tp, tols), SettleStats.from_times(tn, tols)
    pair = PairedStats("pid", "niasa", len(tols))
    pair.add(tp, tn)
    red = reduction_pct(p.summary(), n.summary())
    return red, pair.reduction_ci95_pct(p, n, red)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--studies", type=int, default=200)
    ap.add_argument("--trials", type=int, default=500, help="trials per study")
    ap.add_argument("--reference", type=int, default=100_000, help="trials of the reference study")
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--out", default=os.path.join("benchmarks", "results", "ci_coverage.json"))
    args = ap.parse_args(argv)
    study = nj.Study()
    tols = study.tolerances_nm
    ref = nj.montecarlo(study, args.reference, args.seed + 1, keep_trials=False, progress=True)
    big = nj.montecarlo(study, args.studies * args.trials, args.seed, keep_trials=True, progress=True)
    tp, tn = big.settle_time_s["pid"], big.settle_time_s["niasa"]
    reds, cis = [], []
    for i in range(args.studies):
        sl = slice(i * args.trials, (i + 1) * args.trials)
        r, ci = study_ci(tp[sl], tn[sl], tols)
        reds.append(r)
        cis.append(ci)
    rows = []
    for t in (f"{x:g}" for x in tols):
        truth = ref.reduction_pct[t]
        ok = [c[t] for c in cis if c[t] is not None]
        cover = np.mean([lo <= truth <= hi for lo, hi in ok])
        hw = np.mean([(hi - lo) / 2 for lo, hi in ok])
        spread = 1.96 * np.std([r[t] for r in reds], ddof=1)
        rows.append({"band_nm": t, "coverage": float(cover), "studies": len(ok), "mean_half_width_pct": float(hw),
                     "spread_1_96_sd_pct": float(spread), "reference_pct": truth,
                     "reference_half_width_pct": (ref.reduction_ci95_pct[t][1] - ref.reduction_ci95_pct[t][0]) / 2})
    se = math.sqrt(0.95 * 0.05 / args.studies)
    print(f"{args.studies} studies of {args.trials} trials, reference {args.reference} trials; binomial se {100 * se:.1f} %")
    print(f"{'band [nm]':>9} | {'coverage':>8} | {'mean half-width':>15} | {'1.96 sd of studies':>18} | {'reference':>16}")
    for r in rows:
        print(f"{r['band_nm']:>9} | {100 * r['coverage']:7.1f}% | {r['mean_half_width_pct']:>13.2f} pt | "
              f"{r['spread_1_96_sd_pct']:>16.2f} pt | {r['reference_pct']:6.2f} ± {r['reference_half_width_pct']:.2f}")
    pooled = float(np.mean([r["coverage"] for r in rows]))
    print(f"pooled over bands (correlated): {100 * pooled:.1f} %")
    write_json_atomic(args.out, {"host": platform.node(), "studies": args.studies, "trials": args.trials,
                                 "reference_trials": args.reference, "seed": args.seed, "rows": rows,
                                 "pooled_coverage": pooled, "method": "delta method, paired"})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
