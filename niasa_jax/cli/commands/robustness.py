"""``niasa robustness``: NIASA's settling over the fleet when friction is not Dahl and the nominal
model is off (δ × τ_d and F̂_C error × τ_d maps per truth): :func:`niasa_jax.studies.robustness.maps` plus
its files (robustness.json, report.md, heat maps)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ...errors import NiasaError
from ...studies.robustness import DEFAULT_TRIALS, DEFAULT_TRUTHS, TRUTHS
from ..argtypes import number_list, positive_int
from ..argtypes import tolerances_nm as _tolerances

TRUTH_NAMES = tuple(TRUTHS)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, metavar="DIR",
                   help="output directory: robustness.json, report.md, robustness.png, maps/*.png")
    p.add_argument("--truths", default=",".join(DEFAULT_TRUTHS),
                   help=f"comma-separated plant friction truths out of {','.join(TRUTH_NAMES)} (default {','.join(DEFAULT_TRUTHS)})")
    p.add_argument("--trials", type=positive_int, default=DEFAULT_TRIALS,
                   help=f"trials per grid point (default {DEFAULT_TRIALS}: the median cell's NIASA mean at ±3 … ±10 nm to "
                        "±5 %% at 95 %% confidence; report.md states the precision reached)")
    p.add_argument("--pid-trials", type=positive_int, default=None,
                   help="trials of the PID baseline per truth (default max(2000, --trials))")
    p.add_argument("--seed", type=int, default=0, help="seed of the fleet draws (default 0)")
    p.add_argument("--deltas", type=number_list, default=None, help="σ̂ mismatch δ = σ̂/σ − 1, e.g. --deltas=-0.5,0,1 (default -0.75,-0.5,-0.25,0,0.5,1,2)")
    p.add_argument("--f-c-errors", type=number_list, default=None, help="F̂_C error ε = F̂_C/F_C − 1, e.g. --f-c-errors=-0.3,0 (default -0.3,-0.15,0,0.15,0.3)")
    p.add_argument("--tau-ms", type=number_list, default=None, help="τ_d values [ms] (default 2,4,7,10,15,25)")
    p.add_argument("--tolerances-nm", type=_tolerances, default=None, help="settling bands in nm (default: the config's)")
    p.add_argument("--config", type=Path, default=None, help="TOML study file (the fleet; its friction is replaced by each truth)")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")


def run(args: argparse.Namespace) -> int:
    from ...config.study import Study
    from ...io_utils import atomic_path, write_json_atomic
    from ...plots.robustness import overview, truth_maps
    from ...studies import robustness as R

    if args.out.exists() and not args.out.is_dir():
        raise NiasaError(f"--out '{args.out}' exists and is not a directory")
    truths = [t.strip() for t in args.truths.split(",") if t.strip()]  # checked by R.maps
    study = Study.from_toml(args.config) if args.config is not None else Study()
    if args.tolerances_nm:
        study = study.replace(sim={"tolerances_nm": args.tolerances_nm})
    res = R.maps(study, truths, trials=args.trials, pid_trials=args.pid_trials, seed=args.seed,
                 deltas=args.deltas or R.DELTAS, f_c_errors=args.f_c_errors or R.F_C_ERRORS,
                 taus_ms=args.tau_ms or R.TAUS_MS, progress=not args.quiet)
    out = args.out
    write_json_atomic(out / "robustness.json", res)
    with atomic_path(out / "report.md") as tmp:
        tmp.write_text(R.report_markdown(res), encoding="utf-8")
    tols = list(next(iter(res["truths"].values()))["pid"])
    for truth in truths:
        for t in tols:
            truth_maps(res, truth, t, str(out / "maps" / f"{truth}_{t}nm.png"))
    overview(res, tols[0], str(out / "robustness.png"))
    if not args.quiet:
        print(f"{len(truths)} truths x {res['settings']} settings x {args.trials} trials (+ {res['pid_trials']} PID) in "
              f"{res['seconds']:.0f} s; wrote {out}/robustness.json, report.md, robustness.png, maps/", file=sys.stdout)
    return 0
