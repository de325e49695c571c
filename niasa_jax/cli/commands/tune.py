"""``niasa tune``: τ_d, σ̂, F̂_C (and with --gains k_P, k_D and the PID's k_I) minimising the fleet's
mean settling time, by gradient through the batched simulator (see :mod:`niasa_jax.studies.tune`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ...errors import NiasaError
from ..argtypes import positive_int, positive_number

UNITS = {"tau_d": ("ms", 1e3), "sigma_hat": ("N/µm", 1e-6), "f_c_hat": ("N", 1.0), "kp": ("N/µm", 1e-6),
         "kd": ("N·s/µm", 1e-6), "ki": ("N/(µm·s)", 1e-6), "lp_hz": ("Hz", 1.0), "notch_hz": ("Hz", 1.0),
         "notch_zeta_zero": ("", 1.0), "notch_zeta_pole": ("", 1.0), "ff_mass_scale": ("", 1.0),
         "ff_velocity": ("N·s/m", 1.0), "ff_jerk": ("N·s³/m", 1.0)}


def shaping_parts(text: str) -> tuple[str, ...]:
    """``--shaping lowpass,notch,feedforward``: the parts, each once (argparse type)."""
    from ...studies.tune import SHAPING_PARTS

    parts = tuple(p.strip() for p in text.split(",") if p.strip())
    bad = [p for p in parts if p not in SHAPING_PARTS]
    if bad or not parts or len(set(parts)) != len(parts):
        raise argparse.ArgumentTypeError(f"expected a comma-separated list of distinct parts of {', '.join(SHAPING_PARTS)}, "
                                         f"got {text!r}")
    return parts


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output directory: tuned.toml, tune.json")
    p.add_argument("--config", type=Path, default=None, help="TOML study file: the fleet and the starting controller")
    p.add_argument("--nominal", type=Path, default=None,
                   help="nominal.json from `niasa identify`: start from its sigma_hat and F_C_hat (the fleet stays the config's)")
    p.add_argument("--plant", type=Path, nargs="+", default=None, metavar="NOMINAL.json",
                   help="tune for the identified plant(s) of `niasa identify` output(s) as the fleet (as `niasa montecarlo --plant`)")
    p.add_argument("--plant-spread", choices=["ci", "none"], default="ci",
                   help="ci (default): each trial draws the plant from normals matching the 95 %% intervals; none: point values")
    p.add_argument("--pooled", action="store_true", help="with --plant: a multi-log file's pooled fit instead of a fleet over its per-log fits")
    p.add_argument("--tolerance-nm", type=positive_number, default=10.0, help="settling band to tune for [nm] (default 10)")
    p.add_argument("--gains", action="store_true", help="also tune k_P, k_D (NIASA) and then the baseline PID's k_I")
    p.add_argument("--min-gain-margin-db", type=positive_number, default=None,
                   help="with --gains: a setting whose loop, linearised at the nominal plant, has less gain margin (either way) is refused (default 6)")
    p.add_argument("--min-phase-margin-deg", type=positive_number, default=None,
                   help="with --gains: ... less phase margin is refused (default 30)")
    p.add_argument("--shaping", type=shaping_parts, default=(), metavar="PARTS",
                   help="with --gains: also tune the [shaping] numbers of these parts, comma-separated: lowpass "
                        "(output_lowpass_hz), notch (output_notch_hz, zeta zero/pole), feedforward (mass scale, "
                        "velocity, jerk); a filter starts at the --config's [shaping] value, which must be on")
    p.add_argument("--trials", type=positive_int, default=512, help="training trials (default 512)")
    p.add_argument("--iterations", type=positive_int, default=40, help="optimiser steps per stage (default 40)")
    p.add_argument("--lr", type=positive_number, default=0.08, help="Adam step size in log-parameters (default 0.08)")
    p.add_argument("--seed", type=int, default=0, help="seed of the training trials (default 0)")
    p.add_argument("--holdout-seed", type=int, default=None, help="seed of the hold-out trials (default seed + 1; never = --seed)")
    p.add_argument("--holdout-trials", type=positive_int, default=2000, help="hold-out trials (default 2000)")
    p.add_argument("--surrogate-width", type=positive_number, default=None,
                   help="shoulder of the soft band as a fraction of the tolerance, in (0, 1] (default 0.25)")
    p.add_argument("--max-reversals", type=positive_int, default=None,
                   help="a training trial reversing more often after the profile rings: the setting is refused (default 30)")
    p.add_argument("--ad", choices=["forward", "reverse"], default="forward",
                   help="forward-mode (jax.jacfwd, default: faster for these few parameters) or reverse-mode (jax.grad)")
    p.add_argument("--quiet", action="store_true", help="no progress bar or table")


def _fmt(name: str, v: float) -> str:
    unit, scale = UNITS[name]
    return f"{v * scale:.4g} {unit}"


def run(args: argparse.Namespace) -> int:
    from ...config.study import Study
    from ...config.toml_io import dumps
    from ...io_utils import atomic_path, write_json_atomic
    from ...progress import Progress
    from ...studies import tune as T

    if args.out.exists() and not args.out.is_dir():
        raise NiasaError(f"--out '{args.out}' exists and is not a directory")
    width = T.DEFAULT_WIDTH if args.surrogate_width is None else args.surrogate_width
    if not 0 < width <= 1:
        raise NiasaError(f"--surrogate-width must be in (0, 1], got {width:g}")
    T.holdout_seed_for(args.seed, args.holdout_seed)  # refuse a hold-out = training seed before any work
    study = Study.from_toml(args.config) if args.config is not None else Study()
    if args.nominal is not None:
        from ...config.plant import read_nominal

        study = study.replace(controller=read_nominal(args.nominal))
    plant_info = None
    if args.plant is not None:
        from ...config.plant import with_plants

        study, plant_info = with_plants(study, args.plant, args.plant_spread, args.pooled)
    elif args.pooled:
        raise NiasaError("--pooled needs --plant")
    limits = None
    if args.gains:
        d = T.MarginLimits()
        limits = T.MarginLimits(d.gain_db if args.min_gain_margin_db is None else args.min_gain_margin_db,
                                d.phase_deg if args.min_phase_margin_deg is None else args.min_phase_margin_deg)
    elif args.min_gain_margin_db is not None or args.min_phase_margin_deg is not None:
        raise NiasaError("--min-gain-margin-db / --min-phase-margin-deg need --gains (the margin check gates the gains)")
    elif args.shaping:
        raise NiasaError("--shaping needs --gains (the shaped loop is accepted only with its margins, which --gains checks)")
    stages = 2 if args.gains else 1
    with Progress(stages * (args.iterations + 1), "iterations", enabled=False if args.quiet else None) as bar:
        report, tuned = T.tune(study, tolerance_nm=args.tolerance_nm, gains=args.gains, trials=args.trials,
                               iterations=args.iterations, seed=args.seed, holdout_seed=args.holdout_seed,
                               holdout_trials=args.holdout_trials, lr=args.lr, width=width,
                               max_reversals=args.max_reversals or T.DEFAULT_MAX_REVERSALS, mode=args.ad,
                               margins=limits, shaping=args.shaping, progress=bar.update)
    report["config"] = str(args.config) if args.config else None
    report["nominal"] = str(args.nominal) if args.nominal else None
    report["plant"] = plant_info
    header = (f"niasa tune --tolerance-nm {args.tolerance_nm:g}{' --gains' if args.gains else ''}"
              f"{' --shaping ' + ','.join(args.shaping) if args.shaping else ''} --seed {args.seed}: "
              f"the study config with the tuned controller\n"
              f"hold-out (seed {report['holdout']['seed']}, {report['holdout']['trials']} trials) NIASA mean at "
              f"±{args.tolerance_nm:g} nm: {report['holdout']['before']['mean_ms']:.2f} -> "
              f"{report['holdout']['after']['mean_ms']:.2f} ms\nrun it: niasa montecarlo --config tuned.toml")
    with atomic_path(args.out / "tuned.toml") as tmp:
        tmp.write_text(dumps(tuned.to_dict(), header), encoding="utf-8")
    write_json_atomic(args.out / "tune.json", report)
    if not args.quiet:
        pb, pa = report["parameters"]["before"], report["parameters"]["after"]
        print("parameter   " + "".join(f"{n:>16}" for n in pb))
        print("before      " + "".join(f"{_fmt(n, pb[n]):>16}" for n in pb))
        print("after       " + "".join(f"{_fmt(n, pa[n]):>16}" for n in pa))
        ho = report["holdout"]
        print(f"hold-out: seed {ho['seed']}, {ho['trials']} trials (training: seed {args.seed}, {report['training']['trials']})")
        print(f"{'tol [nm]':>8} | {'PID before':>10} | {'NIASA before':>12} | {'NIASA after':>11} | {'PID after':>9}  (mean [ms], settled %)")
        bc = ho["by_controller"]
        for t in bc["before"]["niasa"]:
            cells = [bc["before"]["pid"][t], bc["before"]["niasa"][t], bc["after"]["niasa"][t], bc["after"]["pid"][t]]
            print(f"{t:>8} | " + " | ".join(
                f"{('-' if c['mean_ms'] is None else format(c['mean_ms'], '.1f'))} ({100 * c['settled_fraction']:.0f}%)".rjust(w)
                for c, w in zip(cells, (10, 12, 11, 9))))
        r = ho["ringing"]
        print(f"hold-out stages reversing more than {report['training']['max_reversals']} times: "
              f"{r['before']['trials']} before, {r['after']['trials']} after (the check covers the training stages)")
        if "margins" in report:
            mg = report["margins"]

            def fmt(m):
                g, p = m["margins"]["gain_margin_db"], m["margins"]["phase_margin_deg"]
                return f"GM {'inf' if g is None else format(g, '.1f')} dB, PM {'inf' if p is None else format(p, '.1f')} deg"

            print(f"margins at the nominal plant ({mg['plant']}; refused below {mg['min_gain_margin_db']:g} dB / "
                  f"{mg['min_phase_margin_deg']:g} deg): " + "; ".join(
                      f"{c.upper()} {fmt(mg['before'][c])} -> {fmt(mg['after'][c])}" for c in ("niasa", "pid")))
        print(f"{report['trial_steps'] / 1e6:.0f} M trial-steps, {report['seconds']:.0f} s; wrote {args.out}/tuned.toml, tune.json",
              file=sys.stdout)
    return 0
