"""``niasa robustness``: NIASA's settling over the fleet when friction is not Dahl and the nominal
model is off (δ × τ_d and F̂_C error × τ_d maps per truth): :func:`niasa_jax.studies.robustness.maps` plus
its files (robustness.json, report.md, heat maps); with ``--structure`` also the first structural
mode's frequency × damping map for PID and PID + NIASA (:func:`niasa_jax.studies.structure_map.structure_map`:
the JSON's ``structure`` block, a report section, structure.png).  ``--truths none`` runs that map alone."""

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
                   help=f"comma-separated plant friction truths out of {','.join(TRUTH_NAMES)} (default {','.join(DEFAULT_TRUTHS)}), or none (with --structure: the first-mode map alone)")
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
    p.add_argument("--structure", action="store_true",
                   help="also map the first structural mode's frequency x damping for PID and PID + NIASA at the config's "
                        "controller (the mode of [structure], or a non-collocated one, phi_m = 0.5, phi_e = -0.5)")
    p.add_argument("--mode-hz", type=number_list, default=None,
                   help="first-mode frequencies [Hz] of the --structure map (default 200,350,600,1000,1700,3000)")
    p.add_argument("--mode-damping", type=number_list, default=None,
                   help="first-mode damping ratios of the --structure map (default 0.005,0.01,0.02,0.05)")
    p.add_argument("--structure-trials", type=positive_int, default=None,
                   help="trials per cell and controller of the --structure map (default 200)")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")


def run(args: argparse.Namespace) -> int:
    from ...config.study import Study
    from ...io_utils import atomic_path, write_json_atomic
    from ...studies import robustness as R

    if args.out.exists() and not args.out.is_dir():
        raise NiasaError(f"--out '{args.out}' exists and is not a directory")
    truths = [t.strip() for t in args.truths.split(",") if t.strip()]  # checked by R.maps
    if truths == ["none"]:
        truths = []
        if not args.structure:
            raise NiasaError("--truths none leaves nothing to run: add --structure (the first-mode map)")
    if not args.structure and (args.mode_hz or args.mode_damping or args.structure_trials):
        raise NiasaError("--mode-hz, --mode-damping and --structure-trials shape the --structure map: add --structure")
    study = Study.from_toml(args.config) if args.config is not None else Study()
    if args.tolerances_nm:
        study = study.replace(sim={"tolerances_nm": args.tolerances_nm})
    res: dict = {}
    if truths:
        res = R.maps(study, truths, trials=args.trials, pid_trials=args.pid_trials, seed=args.seed,
                     deltas=args.deltas or R.DELTAS, f_c_errors=args.f_c_errors or R.F_C_ERRORS,
                     taus_ms=args.tau_ms or R.TAUS_MS, progress=not args.quiet)
    if args.structure:
        from ...studies import structure_map as SM

        res["structure"] = SM.structure_map(study, trials=args.structure_trials or SM.STRUCTURE_TRIALS, seed=args.seed,
                                            frequencies_hz=args.mode_hz or SM.MODE_FREQUENCIES_HZ,
                                            dampings=args.mode_damping or SM.MODE_DAMPINGS, progress=not args.quiet)
    out = args.out
    write_json_atomic(out / "robustness.json", res)
    report = R.report_markdown(res) if truths else "# NIASA robustness\n"
    if args.structure:
        report += "\n" + SM.report_markdown(res["structure"])
    with atomic_path(out / "report.md") as tmp:
        tmp.write_text(report, encoding="utf-8")
    if truths:
        from ...plots.robustness import overview, truth_maps

        tols = list(next(iter(res["truths"].values()))["pid"])
        for truth in truths:
            for t in tols:
                truth_maps(res, truth, t, str(out / "maps" / f"{truth}_{t}nm.png"))
        overview(res, tols[0], str(out / "robustness.png"))
    if args.structure:
        from ...plots.structure import structure_map_figure

        sm = res["structure"]
        structure_map_figure(sm, min(sm["pid"], key=float), str(out / "structure.png"))
    if not args.quiet:
        if truths:
            print(f"{len(truths)} truths x {res['settings']} settings x {args.trials} trials (+ {res['pid_trials']} PID) in "
                  f"{res['seconds']:.0f} s; wrote {out}/robustness.json, report.md, robustness.png, maps/", file=sys.stdout)
        if args.structure:
            sm = res["structure"]
            cells = len(sm["axes"]["mode_frequency_hz"]) * len(sm["axes"]["mode_damping"])
            print(f"structure: {cells} cells x {sm['trials']} trials x 2 controllers in {sm['seconds']:.0f} s; "
                  f"wrote {out}/robustness.json (structure), report.md, structure.png", file=sys.stdout)
    return 0
