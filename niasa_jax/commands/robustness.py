"""``niasa robustness``: NIASA's settling over the fleet when friction is not Dahl and the nominal
model is off (δ × τ_d and F̂_C error × τ_d maps per truth; see :mod:`niasa_jax.robustness`)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from ..errors import NiasaError
from .argtypes import number_list, positive_int
from .argtypes import tolerances_nm as _tolerances

TRUTH_NAMES = ("dahl", "dahl_i2", "lugre", "maxwell_slip", "gms", "dahl_position")  # = robustness.TRUTHS
# The five kinds; Maxwell-slip as its generalized form with a Stribeck curve (gms), the plain
# elastoplastic one on request (--truths ...,maxwell_slip).
DEFAULT_TRUTHS = ("dahl", "dahl_i2", "lugre", "gms", "dahl_position")
DEFAULT_TRIALS = 600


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


def _check(args: argparse.Namespace) -> list[str]:
    truths = [t.strip() for t in args.truths.split(",") if t.strip()]
    bad = [t for t in truths if t not in TRUTH_NAMES]
    if bad or not truths:
        raise NiasaError(f"--truths: unknown truth(s) {', '.join(bad) or '(none given)'}; expected a comma-separated "
                         f"subset of {', '.join(TRUTH_NAMES)}")
    if args.deltas is not None and min(args.deltas) <= -1:
        raise NiasaError("--deltas: every δ must be > -1 (σ̂ = (1 + δ)σ > 0)")
    if args.f_c_errors is not None and min(args.f_c_errors) <= -1:
        raise NiasaError("--f-c-errors: every ε must be > -1 (F̂_C = (1 + ε)F_C > 0)")
    if args.tau_ms is not None and min(args.tau_ms) <= 0:
        raise NiasaError("--tau-ms: every τ_d must be > 0 ms")
    if args.out.exists() and not args.out.is_dir():
        raise NiasaError(f"--out '{args.out}' exists and is not a directory")
    return truths


def run(args: argparse.Namespace) -> int:
    from .. import config as config_mod
    from .. import robustness as R
    from ..io_utils import atomic_path, write_json_atomic
    from ..plots_robust import overview, truth_maps
    from ..progress import Progress

    truths = _check(args)
    overrides = {"sim": {"tolerances_nm": args.tolerances_nm}} if args.tolerances_nm else None
    cfg = config_mod.load_config(args.config, overrides)
    deltas = tuple(args.deltas or R.DELTAS)
    eps = tuple(args.f_c_errors or R.F_C_ERRORS)
    taus = tuple(args.tau_ms or R.TAUS_MS)
    for truth in truths:  # fail on a bad combination before spending the compute
        R.truth_config(cfg, truth)
    pid_trials = args.pid_trials or max(2000, args.trials)
    n_points = len(R.grid_points(deltas, eps, taus)[0])
    total = len(truths) * (pid_trials + n_points * args.trials)
    t0 = time.perf_counter()
    out_truths = {}
    with Progress(total, "trials", enabled=False if args.quiet else None) as bar:
        for truth in truths:
            out_truths[truth] = R.run_truth(cfg, truth, trials=args.trials, pid_trials=pid_trials, seed=args.seed,
                                            deltas=deltas, f_c_errors=eps, taus_ms=taus, progress=bar.update)
    seconds = time.perf_counter() - t0
    res = {"axes": {"delta": list(deltas), "f_c_error": list(eps), "tau_d_ms": list(taus),
                    "tolerances_nm": [float(t) for t in cfg["sim"]["tolerances_nm"]]},
           "trials": args.trials, "pid_trials": pid_trials, "seed": args.seed, "seconds": seconds,
           "trial_steps": total * int(round(cfg["sim"]["record_s"] * cfg["sim"]["servo_rate_hz"])),
           "deployed_controller": {k: cfg["controller"][k] for k in ("tau_d_s", "sigma_hat_N_per_m", "f_c_hat_N")},
           "truths": out_truths}
    out = args.out
    write_json_atomic(out / "robustness.json", res)
    with atomic_path(out / "report.md") as tmp:
        tmp.write_text(R.report_markdown(res), encoding="utf-8")
    tols = list(next(iter(out_truths.values()))["pid"])
    for truth in truths:
        for t in tols:
            truth_maps(res, truth, t, str(out / "maps" / f"{truth}_{t}nm.png"))
    overview(res, tols[0], str(out / "robustness.png"))
    if not args.quiet:
        print(f"{len(truths)} truths x {n_points} settings x {args.trials} trials (+ {pid_trials} PID) in {seconds:.0f} s; "
              f"wrote {out}/robustness.json, report.md, robustness.png, maps/", file=sys.stdout)
    return 0
