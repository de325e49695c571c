"""How far a settling time moves when the study changes by a tiny amount: the floor of any
trial-by-trial comparison (float32 against float64, another implementation against this one).

float64 throughout: the default study is run once as the reference and again with the stage mass
multiplied by (1 + ε) for a ladder of ε down to one float64 ulp; for each run, the fraction of trials
whose settling time is within one servo period of the reference, per band (the criterion of issue 6
asks >= 99.9 % of float32 against float64).

``--groups N`` adds the systematic part: NIASA over N trials, a float64 run with one group of
trial parameters rounded to float32 at a time (and all of them, and the float32 run itself), and the
shift of each band mean from the float64 reference in standard errors of the mean and of the
paired difference.  A shift that grows like sqrt(N) in those units is a bias, not noise.
``--no-tie-fix`` runs everything with the play operator's rounding-noise snap off
(``MIN_STEP_COUNTS = 0``, the behaviour before ``niasa_jax/control/play.py``), which reproduces the
bias that snap removed (docs/fleet.md).  Prints tables and writes JSON.

    .venv/bin/python benchmarks/sensitivity.py [--trials 10000] [--groups 40000] [--no-tie-fix]
        [--out benchmarks/results/sensitivity.json]

About 25 s on 2 cores at 10,000 trials; ``--groups 40000`` adds about 3 minutes.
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

import niasa_jax.engine.batch as montecarlo  # noqa: E402
import niasa_jax.engine.simulate as simulate  # noqa: E402
from fleet import run_with_float32_parameters  # noqa: E402  (benchmarks/fleet.py)
from niasa_jax.config import load_config  # noqa: E402
from niasa_jax.engine.fleet import compare_settling, run_study  # noqa: E402
from niasa_jax.io_utils import write_json_atomic  # noqa: E402

CONTROLLERS = ["pid", "niasa"]
EPSILONS = [3e-8, 1e-10, 1e-12, 1e-14]  # relative mass changes; plus one ulp (nextafter)
GROUPS = {  # TrialParams fields rounded together
    "distance": ["distance"], "controller": ["controller"], "stage": ["stage"], "friction": ["friction"],
    "duration+servo_period": ["duration", "servo_period"],
    "initial state+ff_mass": ["ff_mass", "friction0", "integral0", "model_force0"],
}


def mean_shifts(ref: np.ndarray, got: np.ndarray) -> list[dict[str, float]]:
    """Per band: mean(got − ref) [ms] over trials settled in both, in standard errors of ref's mean
    and of the paired difference."""
    out = []
    for j in range(ref.shape[1]):
        x, y = ref[:, j].astype(float), got[:, j].astype(float)
        ok = np.isfinite(x) & np.isfinite(y)
        d = y[ok] - x[ok]
        out.append({"shift_ms": 1e3 * d.mean(), "se_mean": d.mean() / (x[ok].std(ddof=1) / np.sqrt(ok.sum())),
                    "se_paired": d.mean() / (d.std(ddof=1) / np.sqrt(ok.sum())) if d.std() > 0 else 0.0})
    return out


def group_table(n: int, seed: int) -> dict[str, list[dict[str, float]]]:
    cfg = load_config()
    ref = run_study(cfg, ["niasa"], n, seed, keep_trials=True)["per_trial"]["niasa"]["settle_time"]
    runs = {"float32 run": run_study(load_config(overrides={"sim": {"precision": "float32"}}), ["niasa"], n, seed, keep_trials=True),
            "all parameters": run_with_float32_parameters(cfg, n, seed, controllers=["niasa"])}
    for name, fields in GROUPS.items():
        runs[name] = run_with_float32_parameters(cfg, n, seed, fields=fields, controllers=["niasa"])
        print(f"  group {name} done", flush=True)
    return {name: mean_shifts(ref, r["per_trial"]["niasa"]["settle_time"]) for name, r in runs.items()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=10000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--groups", type=int, default=0, help="trials of the per-group rounding table (0: skip)")
    ap.add_argument("--no-tie-fix", action="store_true", help="play-operator snap off (the pre-fix behaviour)")
    ap.add_argument("--out", default=os.path.join("benchmarks", "results", "sensitivity.json"))
    args = ap.parse_args(argv)
    if args.no_tie_fix:
        montecarlo.MIN_STEP_COUNTS = simulate.MIN_STEP_COUNTS = 0.0

    base_cfg = load_config()
    m = float(base_cfg["stage"]["mass_kg"])
    ts = 1.0 / float(base_cfg["sim"]["servo_rate_hz"])
    ref = run_study(base_cfg, CONTROLLERS, args.trials, args.seed, keep_trials=True)
    tol = ref["tolerances_nm"]
    masses = [("%.0e" % e, m * (1.0 + e)) for e in EPSILONS] + [("1 ulp", float(np.nextafter(m, 2 * m)))]
    rows = []
    for label, mass in masses:
        run = run_study(load_config(overrides={"stage": {"mass_kg": mass}}), CONTROLLERS, args.trials, args.seed, keep_trials=True)
        agree = {c: compare_settling(ref["per_trial"][c], run["per_trial"][c], tol, ts) for c in CONTROLLERS}
        rows.append({"perturbation": label, "relative_mass_change": mass / m - 1.0, "agreement": agree})
        print(f"  mass x (1 + {mass / m - 1.0:.2e}) done", flush=True)

    print(f"\nfloat64, {args.trials} trials (seed {args.seed}): % of trials whose settling time is within one servo "
          "period of the unperturbed run")
    head = " | ".join(f"{c} {t:>3} nm" for c in CONTROLLERS for t in agree[CONTROLLERS[0]])
    print(f"{'mass change':>12} | {head}")
    for r in rows:
        cells = " | ".join(f"{100 * r['agreement'][c][t]['fraction']:>9.2f}" for c in CONTROLLERS for t in r["agreement"][c])
        print(f"{r['perturbation']:>12} | {cells}")
    groups = group_table(args.groups, args.seed) if args.groups else None
    if groups:
        print(f"\nNIASA, {args.groups} trials: band-mean shift from float64 with one group of parameters rounded to "
              "float32 [ms] (standard errors of the mean / of the paired difference)")
        print(f"{'rounded':>24} | " + " | ".join(f"{t:>5g} nm{'':>17}" for t in tol))
        for name, row in groups.items():
            print(f"{name:>24} | " + " | ".join(f"{c['shift_ms']:+.3f} ({c['se_mean']:+5.2f} / {c['se_paired']:+5.2f})"
                                                for c in row))
    write_json_atomic(args.out, {"host": platform.node(), "devices": jax.local_device_count(), "jax": jax.__version__,
                                 "trials": args.trials, "seed": args.seed, "window_servo_periods": 1,
                                 "tie_fix": not args.no_tie_fix, "rows": rows,
                                 "group_trials": args.groups or None, "groups": groups})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
