"""How far a settling time moves when the study changes by a tiny amount: the floor of any
trial-by-trial comparison (float32 against float64, another implementation against this one).

float64 throughout: the default study is run once as the reference and again with the stage mass
multiplied by (1 + ε) for a ladder of ε down to one float64 ulp; for each run, the fraction of trials
whose settling time is within one servo period of the reference, per band (the criterion of issue 6
asks >= 99.9 % of float32 against float64).  Prints a table and writes JSON.

    .venv/bin/python benchmarks/sensitivity.py [--trials 10000] [--out benchmarks/results/sensitivity.json]

About a minute on 2 cores at 10,000 trials.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from niasa_jax.cli import configure_jax_host  # noqa: E402

configure_jax_host()

import jax  # noqa: E402
import numpy as np  # noqa: E402

from niasa_jax.config import load_config  # noqa: E402
from niasa_jax.fleet import compare_settling, run_compact  # noqa: E402
from niasa_jax.io_utils import write_json_atomic  # noqa: E402

CONTROLLERS = ["pid", "niasa"]
EPSILONS = [3e-8, 1e-10, 1e-12, 1e-14]  # relative mass changes; plus one ulp (nextafter)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=10000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=os.path.join("benchmarks", "results", "sensitivity.json"))
    args = ap.parse_args(argv)

    base_cfg = load_config()
    m = float(base_cfg["stage"]["mass_kg"])
    ts = 1.0 / float(base_cfg["sim"]["servo_rate_hz"])
    ref = run_compact(base_cfg, CONTROLLERS, args.trials, args.seed)
    tol = ref["tolerances_nm"]
    masses = [("%.0e" % e, m * (1.0 + e)) for e in EPSILONS] + [("1 ulp", float(np.nextafter(m, 2 * m)))]
    rows = []
    for label, mass in masses:
        run = run_compact(load_config(overrides={"stage": {"mass_kg": mass}}), CONTROLLERS, args.trials, args.seed)
        agree = {c: compare_settling(ref["compact"][c], run["compact"][c], tol, ts) for c in CONTROLLERS}
        rows.append({"perturbation": label, "relative_mass_change": mass / m - 1.0, "agreement": agree})
        print(f"  mass x (1 + {mass / m - 1.0:.2e}) done", flush=True)

    print(f"\nfloat64, {args.trials} trials (seed {args.seed}): % of trials whose settling time is within one servo "
          "period of the unperturbed run")
    head = " | ".join(f"{c} {t:>3} nm" for c in CONTROLLERS for t in agree[CONTROLLERS[0]])
    print(f"{'mass change':>12} | {head}")
    for r in rows:
        cells = " | ".join(f"{100 * r['agreement'][c][t]['fraction']:>9.2f}" for c in CONTROLLERS for t in r["agreement"][c])
        print(f"{r['perturbation']:>12} | {cells}")
    write_json_atomic(args.out, {"host": platform.node(), "devices": jax.local_device_count(), "jax": jax.__version__,
                                 "trials": args.trials, "seed": args.seed, "window_servo_periods": 1, "rows": rows})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
