"""The prediction-error (Kalman) fit (``identification/pem.py``) on the slow logs, next to the
stored simulation-error fit of the same log.

    nice -n 10 .venv/bin/python benchmarks/identify_pem.py [--limit N] [--match TEXT] [--out benchmarks/results/identify_pem.json]

Logs (cached in ``benchmarks/.cache/independent_logs``, simulated where missing): the fit check's
correct-model Dahl logs at 1 and 2 kHz (``identify_fit_check.dahl_groups(1, rates=(1000, 2000))``:
noise 0, 0.01, 0.05 N; settle-and-dwell and µm moves; 8 and 20 moves) and its wrong-law logs at
1 kHz with 20 moves (``effect_groups(2, rate=1000, want_only="refuse", moves=20)``).  Each is fitted
from what method auto starts from (the inverse-dynamics fit with the derivatives at 0.4 × the rate,
``identification.api.SIMFIT_START_CUTOFF_FRACTION``) and the model-free noise estimate
(``simfit.force_noise``).  Per log: σ, F_C, m errors against the truth
(``identify_fit_check.truth_numbers``), whether the 95 % intervals (observed information; move
sandwich) cover, the innovations' whiteness and cross-correlation p-values, seconds, and the stored
simulation-error fit's errors and verdict (``results/identify_fit_check_dahl_1khz_auto.json``,
``_dahl_2khz.json``, ``_effects_1khz.json``).  "usable": converged, every innovation test passed
and both intervals within the slow-log targets (half-width σ 3 %, F_C 1 %).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")
HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, HERE)

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import identify_fit_check as FC  # noqa: E402
import identify_logs as L  # noqa: E402

from niasa_jax.io_utils import write_json_atomic  # noqa: E402

STORED = ("identify_fit_check_dahl_1khz_auto.json", "identify_fit_check_dahl_2khz.json", "identify_fit_check_effects_1khz.json")
#: the slow-log targets (issue 21): σ within 3 %, F_C within 1 %
TARGET = {"sigma": 0.03, "f_c": 0.01}


def groups(first_seed: int = 1) -> list[tuple[str, str, list]]:
    """The logs of the table (seed 1; the wrong laws seeds 1-2), or from ``first_seed`` (held out: one seed of every
    correct-model setting, one settle-and-dwell and one µm-move log per wrong law)."""
    if first_seed == 1:
        return FC.dahl_groups(1, rates=(1000.0, 2000.0)) + FC.effect_groups(2, rate=1000.0, want_only="refuse", moves=20)
    return (FC.dahl_groups(1, rates=(1000.0, 2000.0), first_seed=first_seed, every_rate=True)
            + FC.effect_groups(1, rate=1000.0, want_only="refuse", moves=20, first_seed=first_seed + 1))


def stored_rows() -> dict[str, dict]:
    out = {}
    for name in STORED:
        path = os.path.join(HERE, "results", name)
        if os.path.exists(path):
            for g in json.load(open(path))["groups"]:
                for row in g["logs"]:
                    out[row["log"]] = row
    return out


def fit_one(path: str, spec) -> dict:
    from identification import pem
    from identification.api import SIMFIT_START_CUTOFF_FRACTION, prepare_log
    from identification.fit import FitOptions, fit_logs, physical
    from identification.mcap import load_log
    from identification.simfit import force_noise

    t0 = time.perf_counter()
    log = load_log(path)
    prep = prepare_log(log)
    hi = prepare_log(log, cutoff_hz=SIMFIT_START_CUTOFF_FRACTION * log.sample_rate_hz)
    start = fit_logs([hi], FitOptions())[0].params
    if not physical(start):
        start = fit_logs([prep], FitOptions())[0].params
    t_start = time.perf_counter() - t0
    raw = prep.raw_force if prep.raw_force is not None else prep.traj.force
    noise = force_noise(raw, prep.traj.weight)["noise_std_N"]
    problem = pem.make_problem(prep.position, raw, prep.sample_rate_hz, prep.quantum_m, start, noise, prep.force_timing)
    r = pem.fit_pem(*problem, blocks=prep.blocks)
    tn = FC.truth_numbers(spec.truth)
    row: dict = {"log": os.path.relpath(path, os.path.join(HERE, "..")), "truth": tn, "schedule": spec.schedule, "moves": spec.moves,
                 "servo_rate_hz": spec.truth.servo_rate, "force_noise_std_N": spec.truth.force_noise_std, "samples": r.samples,
                 "start": {k: float(v) for k, v in zip(("sigma", "f_c", "mass", "viscous", "offset"), start)},
                 "noise_start_N": noise, "noise_fitted_N": r.noise_std_N, "converged": r.converged, "iterations": r.iterations,
                 "nll": r.nll, "seconds": time.perf_counter() - t0, "start_seconds": t_start, "pem_seconds": r.seconds,
                 "compile_seconds": r.compile_seconds, "substeps": r.substeps, "checks": r.checks,
                 "viscous": float(r.params[3]), "offset_N": float(r.params[4]), "information": r.information}
    for i, key in enumerate(("sigma", "f_c", "mass")):
        row[f"{key}_error"] = float(r.params[i] / tn[key] - 1.0)
        for label, ci in (("", r.ci95), ("_sandwich", r.ci95_sandwich)):
            lo, hi_ = ci.get(key, (math.nan, math.nan))
            ok = math.isfinite(lo) and math.isfinite(hi_) and lo > 0
            row[f"{key}_ci95{label}"] = [lo, hi_] if ok else None
            row[f"{key}_covers{label}"] = bool(ok and lo <= tn[key] <= hi_)
            row[f"{key}_half_width{label}"] = 0.5 * math.log(hi_ / lo) if ok else None
    hw = [row.get(f"{k}_half_width") for k in ("sigma", "f_c")]
    row["intervals_within_targets"] = bool(all(h is not None for h in hw) and hw[0] <= TARGET["sigma"] and hw[1] <= TARGET["f_c"])
    row["usable"] = bool(r.converged and r.checks.get("passed") and row["intervals_within_targets"])
    row["within_targets"] = bool(abs(row["sigma_error"]) <= TARGET["sigma"] and abs(row["f_c_error"]) <= TARGET["f_c"])
    return row


def _rng(xs, fmt="+.2f", scale=100.0) -> str:
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    return f"{scale * min(xs):{fmt}} .. {scale * max(xs):{fmt}}" if xs else "-"


def summarise(rows: list[dict]) -> dict:
    dahl = [g for r in rows if r["want"] == "pass" for g in r["logs"]]
    wrong = [g for r in rows if r["want"] != "pass" for g in r["logs"]]
    noisy = [g for g in dahl if g["force_noise_std_N"] > 0]
    out = {"correct_model_logs": len(dahl), "wrong_model_logs": len(wrong)}
    for label, sub in (("correct_model", dahl), ("correct_model_noisy", noisy)):
        if sub:
            out[f"{label}_within_targets"] = sum(g["within_targets"] for g in sub)
            out[f"{label}_sigma_covers"] = sum(g["sigma_covers"] for g in sub)
            out[f"{label}_f_c_covers"] = sum(g["f_c_covers"] for g in sub)
            out[f"{label}_checks_passed"] = sum(bool(g["checks"].get("passed")) for g in sub)
            out[f"{label}_usable"] = sum(g["usable"] for g in sub)
            out[f"{label}_usable_outside_targets"] = sum(g["usable"] and not g["within_targets"] for g in sub)
            out[f"{label}_simfit_usable"] = sum(bool((g.get("simfit") or {}).get("usable")) for g in sub)
    if wrong:
        out["wrong_model_checks_refused"] = sum(not g["checks"].get("passed") for g in wrong)
        out["wrong_model_usable"] = sum(g["usable"] for g in wrong)
        out["wrong_model_usable_outside_targets"] = sum(g["usable"] and not g["within_targets"] for g in wrong)
    return out


def report(rows: list[dict], summary: dict) -> None:
    print("\n| log | logs | σ error | F_C error | m error | covers σ / F_C (observed; sandwich) | whiteness p (min) | "
          "cross-correlation p, velocity / displacement since reversal (min) | tests passed | usable | simulation-error σ error | "
          "simulation-error usable | seconds per log |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        lg = r["logs"]
        pmin = lambda key: min((g["checks"][key]["p_value"] for g in lg), default=math.nan)  # noqa: E731
        sim = [g.get("simfit") for g in lg if g.get("simfit")]
        print(f"| {r['group']} | {len(lg)} | {_rng([g['sigma_error'] for g in lg])} % | {_rng([g['f_c_error'] for g in lg])} % | "
              f"{_rng([g['mass_error'] for g in lg])} % | {sum(g['sigma_covers'] for g in lg)} / {sum(g['f_c_covers'] for g in lg)}; "
              f"{sum(g['sigma_covers_sandwich'] for g in lg)} / {sum(g['f_c_covers_sandwich'] for g in lg)} | {pmin('whiteness'):.2g} | "
              f"{pmin('cross_velocity'):.2g} / {pmin('cross_displacement_since_reversal'):.2g} | "
              f"{sum(bool(g['checks'].get('passed')) for g in lg)} | {sum(g['usable'] for g in lg)} | "
              f"{_rng([s['sigma_error'] for s in sim])} % | {sum(bool(s['usable']) for s in sim)} | "
              f"{_rng([g['seconds'] for g in lg], '.0f', 1.0)} |")
    print("\n" + json.dumps(summary, indent=1))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--limit", type=int, default=None, help="fit at most this many logs (in order)")
    ap.add_argument("--match", default=None, help="only the groups whose name contains this text")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "identify_pem.json"))
    ap.add_argument("--first-seed", type=int, default=1, help="held out: the logs from this seed (default 1, the table's)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    gs = [g for g in groups(args.first_seed) if not args.match or args.match in g[0]]
    paths = iter(L.make_logs([s for _, _, specs in gs for s in specs]))
    stored = stored_rows()
    rows, done = [], 0
    for name, want, specs in gs:
        logs = []
        for spec in specs:
            path = next(paths)
            if args.limit is not None and done >= args.limit:
                continue
            g = fit_one(path, spec)
            s = stored.get(g["log"])
            g["simfit"] = ({k: s.get(k) for k in ("sigma_error", "f_c_error", "mass_error", "usable", "usable_if_certified", "reason", "method")}
                           if s else None)
            logs.append(g)
            done += 1
            print(f"  {name}: {os.path.basename(g['log'])} noise {g['force_noise_std_N']:g} sigma {g['sigma_error']:+.2%} "
                  f"f_c {g['f_c_error']:+.2%} m {g['mass_error']:+.2%} covers {g['sigma_covers']}/{g['f_c_covers']} "
                  f"white p {g['checks']['whiteness']['p_value']:.2g} cross p {g['checks']['cross_velocity']['p_value']:.2g}/"
                  f"{g['checks']['cross_displacement_since_reversal']['p_value']:.2g} usable {g['usable']} "
                  f"(simfit {s and s.get('sigma_error')}) {g['seconds']:.0f} s", file=sys.stderr, flush=True)
        if logs:
            rows.append({"group": name, "want": want, "logs": logs, "n": len(logs)})
    summary = summarise(rows)
    report(rows, summary)
    doc = {"limit": args.limit, "match": args.match, "summary": summary, "groups": rows, "total_seconds": time.perf_counter() - t0,
           "cpu_count": os.cpu_count(), "load_average": os.getloadavg(), "stored_simulation_error": list(STORED)}
    write_json_atomic(args.out, doc)
    print(f"\nwrote {args.out} ({doc['total_seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
