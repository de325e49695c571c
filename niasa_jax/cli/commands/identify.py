"""``niasa identify``: fit σ, F_C (and m, b, offset) to MCAP stage logs; write the nominal model.

Example::

    niasa identify data/emps.mcap --out emps-nominal.json
    niasa identify a.mcap b.mcap --pooled --out nominal.json --fit sigma,f_c,offset --mass 1.8
    niasa identify logs/ --out fleet-out --num-processes 2     # each log on its own: fleet.json
    niasa identify long.mcap --window 60 --out drift-out       # sigma(t), F_C(t): drift.json

A thin layer over :func:`identification.identify` (the same code path as a script): parse the
options, call it, print the tables, write the JSON (atomic) and the report figure.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from niasa_jax.cli.argtypes import positive_int as _positive_int

PARAMS = ("sigma", "f_c", "mass", "viscous", "offset")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from niasa_jax.cli.log_options import add_mapping_arguments

    parser.add_argument("logs", nargs="+", metavar="LOG.mcap", help="stage log(s) to fit (a folder: its *.mcap, fitted as a fleet)")
    parser.add_argument("--out", default=None, help="output JSON (default nominal.json); with --fleet or --window a folder (default fleet/ or drift/)")
    parser.add_argument("--plot", default=None, metavar="FILE.png", help="report figure (default: beside --out, .png)")
    parser.add_argument("--no-plot", action="store_true", help="do not draw the report figure")
    parser.add_argument("--fit", default=",".join(PARAMS), help="comma-separated parameters to fit (default %(default)s)")
    for name, unit in (("sigma", "N/m"), ("f-c", "N"), ("mass", "kg"), ("viscous", "N*s/m"), ("offset", "N")):
        parser.add_argument(f"--{name}", type=float, default=None, metavar=unit.upper().replace("*", "").replace("/", "_"),
                            help=f"fix {name.replace('-', '_')} to this value [{unit}] instead of fitting it")
    parser.add_argument("--pooled", action="store_true", help="also fit one shared model to all logs (used as the nominal)")
    parser.add_argument("--starts", type=_positive_int, default=3, help="starts per log, sigma spread x4 around the guess (default %(default)s)")
    parser.add_argument("--max-iter", type=int, default=200, help="optimiser iterations at most (default %(default)s)")
    parser.add_argument("--optimizer", choices=("lm", "adam_lbfgs"), default="lm",
                        help="Levenberg-Marquardt on the force residuals (default), or optax Adam then L-BFGS on their mean square")
    parser.add_argument("--adam-steps", type=int, default=150, help="Adam steps before L-BFGS, --optimizer adam_lbfgs only (default %(default)s)")
    parser.add_argument("--cutoff-hz", type=float, default=None, help="low-pass cutoff for velocity/acceleration [Hz] (default 0.15 x sample rate)")
    parser.add_argument("--force-timing", choices=("zoh", "sampled"), default=None,
                        help="how the logged force relates to the plant's: zoh (held until the next sample, what a digital servo does) "
                             "or sampled (an instantaneous measurement); default: the log's stage.force_timing metadata, else zoh")
    parser.add_argument("--interval", choices=("jackknife", "sandwich", "bootstrap", "gauss_newton"), default="jackknife",
                        help="95%% interval method (default %(default)s: leave-one-move-out, chosen by measured coverage)")
    parser.add_argument("--no-approximation", action="store_true",
                        help="leave the derivative filter's systematic part (fits at 4/3 and 3/4 of the cutoff) out of the intervals")
    parser.add_argument("--method", choices=("auto", "inverse_dynamics", "simulation_error", "both", "prediction_error"), default="auto",
                        help="auto (default): the inverse dynamic model, or fit by simulation error where the log's pre-rolling resonance "
                             "sqrt(2 sigma/m)/2pi lies above the derivative cutoff (a 1-2 kHz log); inverse_dynamics; simulation_error "
                             "(multiple shooting, no derivatives) from it; both side by side; or prediction_error (a Kalman maximum-likelihood fit)")
    parser.add_argument("--no-model-check", action="store_true", help="skip the residual-structure check (model error) on sigma")
    parser.add_argument("--models", default=None, metavar="M1,M2,...",
                        help="friction models to compare on held-out moves: a comma-separated subset of dahl,dahl_shape,lugre,maxwell_slip "
                             "(default: none, the Dahl fit alone without held-out fits); the preferred one becomes the nominal "
                             "model's friction block")
    parser.add_argument("--drive", choices=("smooth", "play", "smooth_play", "raw"), default="smooth",
                        help="position that drives the Dahl state: low-passed (default), play operator on the encoder, both, or raw")
    parser.add_argument("--drive-cutoff-hz", type=float, default=None,
                        help="low-pass cutoff of the smooth drive [Hz] (default: chosen per log by least residual among 1, 1.5, 2 and "
                             "8/3 x the cutoff)")
    parser.add_argument("--play-counts", type=float, default=1.0, help="play-operator half-width in encoder counts for --drive play/smooth_play (default %(default)s)")
    parser.add_argument("--decimate", type=_positive_int, default=1, help="keep every k-th sample after filtering (default 1: all)")
    parser.add_argument("--quiet", action="store_true", help="no progress line")
    add_fleet_arguments(parser)
    add_mapping_arguments(parser)


def _fixed(args) -> dict[str, float]:
    return {name: float(getattr(args, name)) for name in PARAMS if getattr(args, name, None) is not None}


def _fmt(entry: dict) -> str:
    v = entry["value"]
    ci = entry.get("ci95")
    if entry.get("fixed"):
        return f"{v:12.5g}  (fixed)"
    if ci:
        return f"{v:12.5g}  [{ci[0]:.4g}, {ci[1]:.4g}]"
    return f"{v:12.5g}  [no interval]"


def print_table(label: str, entry: dict, file=None) -> None:
    file = file or sys.stdout
    fit = entry["fit"]
    print(f"\n{label}", file=file)
    timing = entry.get("log", {}).get("force_timing")
    print(f"  rms force error {fit['rmse_N']:.4g} N ({fit['relative_error']:.3%}), {fit['iterations']} {fit.get('optimizer', 'L-BFGS')} iterations, "
          f"{'converged' if fit['converged'] else 'NOT converged'}, {fit['seconds']:.1f} s"
          + (f", force timing {timing}" if timing else ""), file=file)
    drv = fit.get("drive")
    if drv and drv.get("cutoff_hz") is not None:
        how = (f"least residual of {', '.join(f'{c:.0f}' for c in (d['cutoff_hz'] for d in drv['candidates']))} Hz"
               if len(drv.get("candidates", ())) > 1 else drv.get("chosen_by", "fixed"))
        print(f"  friction drive: position low-passed at {drv['cutoff_hz']:.0f} Hz ({how})", file=file)
    print(f"  {'parameter':<13}{'value':>12}  {'95% interval':<28}{'unit':<8}identified", file=file)
    for name, e in entry["parameters"].items():
        s = _fmt(e)
        val, rest = s[:12], s[12:].strip()
        ident = "fixed" if e.get("fixed") else ("yes" if e["identified"] else "NO: " + e.get("reason", ""))
        print(f"  {name:<13}{val}  {rest:<28}{e['unit']:<8}{ident}", file=file)
    me = entry["parameters"].get("sigma", {}).get("model_error")
    if me:
        from identification.structure import MISFIT_FORCE_REL

        print(f"  model check: structured force on held-out moves {me['misfit_rms_N']:.3g} N = {me['misfit_rel_f_c']:.2%} of F_C "
              f"(model error above {MISFIT_FORCE_REL:.0%}); in-sample the pre-rolling features explain {me['explained_fraction']:.0%} "
              f"of the residual", file=file)
    fc = entry.get("diagnostics", {}).get("fit_check")
    if fc:
        follows = f"; the residual follows {fc['follows']}" if fc.get("follows") else ""
        print(f"  fit check: force residual rms {fc['residual_rms_N']:.3g} N, noise floor {fc['noise_floor_rms_N']:.3g} N (from the logged "
              f"force alone), unexplained {fc['unexplained_rms_N']:.3g} N = {fc['value']:.2%} of F_C (at least {fc['lower_bound']:.2%}; "
              f"threshold {fc['threshold']:.0%}): {'pass' if fc['passed'] else 'the model does NOT explain the log'}{follows}", file=file)
    if entry.get("method_reason"):
        print(f"  method: {entry.get('method')} - {entry['method_reason']}", file=file)
    sim = entry.get("simulation_error")
    if sim:
        f = sim["fit"]
        print(f"  simulation error ({f['windows']} windows of {f['window_samples']} samples, rms {f['rms_counts']:.3g} counts, "
              f"{'converged' if f['converged'] else 'NOT converged'}):", file=file)
        for name, e in sim["parameters"].items():
            if not entry["parameters"][name].get("fixed"):
                print(f"  {name:<13}{_fmt(e)}", file=file)
        sc = sim.get("fit_check")
        if sc:
            print(f"  simulation-error fit check: position residual rms {sc['residual_rms_counts']:.3g} counts, floor "
                  f"{sc['floor_rms_counts']:.3g} counts (quantisation and the logged force's noise {sc['force_noise_std_N']:.3g} N), "
                  f"unexplained {sc['unexplained_rms_counts']:.3g} counts = {sc['value']:.2%} of F_C as sigma x misfit (at least "
                  f"{sc['lower_bound']:.2%}; threshold {sc['threshold']:.0%}): {'pass' if sc['passed'] else 'the model does NOT explain the log'}",
                  file=file)
        st = sim.get("shape_test")
        if st and st.get("p_value") is not None:
            z = ", ".join(f"{d.replace('_', ' ')} z {v:+.2g}" for d, v in zip(st["directions"], st["z"]))
            print(f"  simulation-error shape test: score {st['LM']:.3g} against chi2({st['dof']}) under the noise floor ({z}), "
                  f"p = {st['p_value']:.2g} (refused below {st['alpha']:g}): {'pass' if st['passed'] else 'the model does NOT explain the log'}",
                  file=file)
        sl = sim.get("sliding_level")
        if sl and sl.get("log_ratio") is not None:
            print(f"  simulation-error sliding level: {sl['f_c_sliding_N']:.4g} N where the stage slides against the pre-rolling F_C "
                  f"{sl['f_c_prerolling_N']:.4g} N (log ratio {sl['log_ratio']:+.2%}), the sliding force's fall with the velocity "
                  f"{sl['fall_rel_f_c']:+.2%} of F_C: {'pass' if sl['passed'] else 'the model does NOT explain the log'}", file=file)
        if sim.get("disagree"):
            print(f"  the two methods disagree on: {', '.join(sim['disagree'])}", file=file)


#: arrays above this many bytes get a mapping of their own from glibc's malloc (:func:`large_arrays_mapped`)
MMAP_THRESHOLD_BYTES = 4 << 20
#: logs (their files together) above this size are identified with large blocks mapped
#: (:func:`maps_large_arrays`): about 2,000,000 samples, where the fit streams its windows
from identification.store import LONG_LOG_FILE_BYTES as LARGE_LOGS_BYTES  # noqa: E402  (one long-log threshold)


def large_arrays_mapped(threshold: int = MMAP_THRESHOLD_BYTES) -> None:
    """Have glibc's malloc give every block above ``threshold`` bytes its own mapping, returned to
    the OS when freed.  By default glibc raises that threshold each time such a block is freed (up to
    32 MiB), after which a log's n-sample arrays (8 MB per million samples) come from the heap and
    stay resident once freed: measured on a 1,000,000-sample log, 280 MB of freed arrays still
    resident after the first fit, peak RSS 860 MB instead of 695 MB, with the same CPU time.  A
    process setting, so the command makes it, not the library; nothing happens off glibc.

    The same setting goes into the environment (``MALLOC_MMAP_THRESHOLD_``, which glibc reads when
    a process starts), so that the fleet's spawned worker processes (fresh interpreters) run with
    it too: without it a worker held ~230 MB of freed log arrays after each 1,000,000-sample fit."""
    import ctypes
    import os

    try:
        ctypes.CDLL(None).mallopt(ctypes.c_int(-3), ctypes.c_int(int(threshold)))  # -3: M_MMAP_THRESHOLD
    except (OSError, AttributeError):  # no glibc (macOS, musl without mallopt)
        return
    os.environ["MALLOC_MMAP_THRESHOLD_"] = str(int(threshold))


def maps_large_arrays(args: argparse.Namespace) -> bool:
    """Whether this run gets :func:`large_arrays_mapped`: a fleet or window run (several logs' arrays
    one after the other in a process), or logs larger than :data:`LARGE_LOGS_BYTES` together.  Not
    for one log of ordinary length: every freed block returned to the OS is a fresh, zero-filled
    mapping the next time, and numpy allocates and frees the log's arrays all the time — measured on
    a 1,000,000-sample log (``niasa identify``, cache filled): 12.2 CPU-s mapped, 9.5 CPU-s not, for a
    peak RSS of 486 MB against 512 MB."""
    if fleet_mode(args):
        return True
    total = 0
    for p in args.logs:
        try:
            total += os.path.getsize(p)
        except OSError:  # missing: identify says so
            pass
    return total > LARGE_LOGS_BYTES


def run(args: argparse.Namespace) -> int:
    from identification.api import identify
    from niasa_jax.cli.log_options import mapping_from_args
    from niasa_jax.cli.outputs import check_file

    if maps_large_arrays(args):
        large_arrays_mapped()
    if fleet_mode(args):
        return run_fleet(args)
    args.out = args.out or "nominal.json"
    # unusable outputs fail before the fit (one line naming the option and the path)
    check_file("--out", args.out)
    if args.out is not None and not args.no_plot:
        check_file("--plot", args.plot or str(Path(args.out).with_suffix(".png")), plot=True)

    result = identify(args.logs, fit=args.fit, fixed=_fixed(args), pooled=args.pooled, force_timing=args.force_timing,
                      cutoff_hz=args.cutoff_hz, interval=args.interval, approximation=not args.no_approximation, method=args.method,
                      starts=args.starts, max_iter=args.max_iter, optimizer=args.optimizer, adam_steps=args.adam_steps, drive=args.drive,
                      drive_cutoff_hz=args.drive_cutoff_hz, play_counts=args.play_counts, decimate_by=args.decimate, model_check=not args.no_model_check,
                      models=args.models, verbose=not args.quiet, mapping=mapping_from_args(args))
    doc = result.document
    for e in doc.get("logs", [doc]):  # e.g. "unfinished log: ..." (printed even with --quiet)
        for note in e["log"].get("warnings", ()):
            print(f"warning: {e['log']['path']}: {note}", file=sys.stderr)
    for e in doc.get("logs", [doc]):
        print_table(e["log"]["path"], e)
    if "pooled" in doc:
        print_table(f"pooled ({len(doc['logs'])} logs)", doc["pooled"])
    if "models" in doc:
        from identification.model_choice import print_models

        print_models(doc)
    nb = doc["nominal"]
    print(f"\nnominal: {'usable' if nb['usable'] else 'NOT usable'} - {nb['reason']}")
    result.save(args.out)
    print(f"wrote {args.out}")
    if not args.no_plot:
        plot = args.plot or str(Path(args.out).with_suffix(".png"))
        result.plot(plot)
        print(f"wrote {plot}")
    return 0


# ------------------------------------------------------------------------------------------------
# fleets and drift (identification.fleet): each log, or each window of a log, fitted on its own


def add_fleet_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--fleet", action="store_true",
                        help="fit each log separately (implied by a folder among the logs): --out FOLDER gets one nominal JSON per log, "
                             "fleet.json (sigma, F_C per machine, the fleet's spread, the machines outside it) and fleet.png")
    parser.add_argument("--window", type=float, default=None, metavar="SECONDS",
                        help="friction over time: fit each window of this many seconds of each log (one machine's logs, in time order); "
                             "--out FOLDER gets one nominal JSON per window, drift.json and drift.png")
    parser.add_argument("--num-processes", type=_positive_int, default=1,
                        help="fit the logs (implies --fleet) or windows in this many worker processes (default %(default)s)")
    parser.add_argument("--logs-per-process", type=int, default=4, metavar="K",
                        help="with --fleet or --window: a fresh worker process after K fits, which bounds the memory (a process keeps the "
                             "programs it compiled for every log it fitted); 0: fit in this process with --num-processes 1 "
                             "(default %(default)s)")


def fleet_mode(args: argparse.Namespace) -> bool:
    """True for a fleet or window run: --fleet, --window, --num-processes > 1 or a folder among the logs."""
    return bool(args.fleet or args.window is not None or args.num_processes > 1 or any(Path(p).is_dir() for p in args.logs))


def fleet_options(args: argparse.Namespace) -> dict:
    """The :func:`identification.identify` keywords of the command line, JSON-ready (the resume key)."""
    from niasa_jax.cli.log_options import mapping_from_args

    return dict(fit=args.fit, fixed=_fixed(args), force_timing=args.force_timing, cutoff_hz=args.cutoff_hz, interval=args.interval,
                approximation=not args.no_approximation, method=args.method, starts=args.starts, max_iter=args.max_iter,
                optimizer=args.optimizer, adam_steps=args.adam_steps, drive=args.drive, drive_cutoff_hz=args.drive_cutoff_hz,
                play_counts=args.play_counts, decimate_by=args.decimate, model_check=not args.no_model_check, models=args.models,
                mapping=mapping_from_args(args))


def run_fleet(args: argparse.Namespace) -> int:
    """``niasa identify --fleet`` / ``--window``: :func:`identification.fleet.identify_fleet` or
    :func:`~identification.fleet.identify_drift`, the table on stdout, the figure beside."""
    from identification import fleet
    from niasa_jax.cli.outputs import check_file
    from niasa_jax.errors import NiasaError

    if args.pooled:
        raise NiasaError("--pooled does not apply to --fleet or --window (each log is fitted on its own)")
    drift = args.window is not None
    out = Path(args.out or ("drift" if drift else "fleet"))
    plot = None if args.no_plot else (args.plot or str(out / ("drift.png" if drift else "fleet.png")))
    if out.exists() and not out.is_dir():
        raise NiasaError(f"--out '{out}' is a file; --fleet and --window write a folder")
    check_file("--plot", plot, plot=True)
    if args.logs_per_process < 0:
        raise NiasaError(f"--logs-per-process must be >= 0, got {args.logs_per_process}")
    kw = dict(options=fleet_options(args), num_processes=args.num_processes, logs_per_process=args.logs_per_process or None,
              verbose=not args.quiet)
    if drift:
        series = fleet.identify_drift(args.logs, out, window_s=args.window, **kw)
        print(fleet.format_drift_table(series))
        print(f"wrote {out / 'drift.json'} and {len(series['windows'])} window nominal(s) in {out}")
        if plot is not None:
            fleet.plot_drift(series, plot)
    else:
        summary = fleet.identify_fleet(args.logs, out, **kw)
        print(fleet.format_fleet_table(summary))
        print(f"wrote {out / 'fleet.json'} and {len(summary['machines'])} nominal(s) in {out} "
              f"(`niasa montecarlo --plant {out / 'fleet.json'}` simulates the usable machines as a fleet)")
        if plot is not None:
            fleet.plot_fleet(summary, plot)
    if plot is not None:
        print(f"wrote {plot}")
    if not drift:
        failed = [r["name"] for r in summary["machines"] if r.get("status") == "failed"]
        if failed:  # the rest is written; a script sees that the fleet is incomplete
            rest = "the other machines' results are written" if len(failed) < len(summary["machines"]) else "no other log"
            raise NiasaError(f"{len(failed)} of {len(summary['machines'])} log(s) could not be identified "
                             f"({', '.join(failed[:5])}{', …' if len(failed) > 5 else ''}): their rows in "
                             f"{out / 'fleet.json'} say why; {rest}")
    return 0
