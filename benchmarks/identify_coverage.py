"""Coverage of the identifier's 95 % intervals on logs of the independent simulator.

    .venv/bin/python benchmarks/identify_coverage.py [--seeds 20] [--out benchmarks/results/identify_coverage.json]

For each truth setting (σ 4 / 8 / 16 N/µm with b = 2 N·s/m, each without and with 0.01 N force
noise, and a stiff light stage σ 24 N/µm on 1.2 kg — pre-rolling resonance √(2σ/m) ≈ 1 kHz — with
b = 0, and issue 10's third case — σ 16 N/µm on 1.2 kg with an unlogged random force of
0.005 N, white per servo period) it simulates ``--seeds`` settle-and-dwell logs with ``tests/independent_sim.py`` (24
cycloidal moves of 1–5 mm, 0.25 s dwell, PID, 8 kHz, 61 pm encoder, 32 RK4 substeps), writes them as
MCAP (cached in ``benchmarks/.cache``), fits each with the identifier's defaults (the same
function ``identification.identify`` calls, ``identification.api.fit_with_drive``: the drive cutoff
chosen per log, then the probes at the other cutoffs, batched per setting) and counts, for each fitted parameter and interval method, how often the 95 % interval
holds the truth.  Methods compared (``identification.intervals``): leave-one-move-out jackknife,
cluster sandwich, block bootstrap (200 replicates, vmapped Gauss–Newton refits; ``--bootstrap-seeds``
per setting), and the former Gauss–Newton × autocorrelation factor — each without the
derivative filter's systematic part, with it from the fit at 4/3 of the cutoff ("+approx"), and
with the larger of the shifts to 4/3 and to 3/4 of the cutoff ("+approx2", probes on both sides).  Prints a table and writes JSON.

    .venv/bin/python benchmarks/identify_coverage.py --probe-starts [--seeds 2]
        [--out benchmarks/results/identify_coverage_probe_starts.json]

compares, on the same logs and the same fits, the probes as ``identify`` fits them (one start
warm-started from the log's fit, ``identification.api.fit_probes``) with ``--starts 3`` multi-starts
around each probe's own initial guess (``identify``'s probes before) and with one start from that
guess (this benchmark's probes before): the probes' objectives, their fitted values, the
jackknife+approx2 interval endpoints and whether each interval holds the truth.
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

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import identify_logs as L  # noqa: E402
from identification.api import fit_probes, fit_with_drive  # noqa: E402
from identification.fit import fit_logs  # noqa: E402
from identification.fit import FitOptions  # noqa: E402
from identification.mcap import load_log  # noqa: E402
from identification.inverse_dynamics import PARAM_NAMES as FIT_ORDER  # noqa: E402
from identification.report import analyse, interval_u, linearise, natural_interval  # noqa: E402
from niasa_jax.io_utils import write_json_atomic  # noqa: E402

PARAMS = ("sigma", "f_c", "mass", "viscous")
SETTINGS = [
    {"name": f"sigma {s:g} N/um, b 2, {'noise 0.01 N' if n else 'no noise'}", "truth": dict(sigma=s * 1e6, f_c=0.62, mass=1.8, viscous=2.0, force_noise_std=n)}
    for s in (4, 8, 16) for n in (0.0, 0.01)
] + [
    {"name": f"stiff light stage sigma 24 N/um, 1.2 kg, b 0, {'noise 0.01 N' if n else 'no noise'}",
     "truth": dict(sigma=24e6, f_c=0.55, mass=1.2, viscous=0.0, force_noise_std=n)}
    for n in (0.0, 0.01)
] + [
    {"name": "sigma 16 N/um, 1.2 kg, b 0, random unlogged 0.005 N (issue case 3)",
     "truth": dict(sigma=16e6, f_c=0.55, mass=1.2, viscous=0.0, disturbance_std=0.005)},
]
METHODS = ("jackknife", "sandwich", "bootstrap", "gauss_newton")


def specs_for(setting: dict, seeds: int) -> list[L.LogSpec]:
    return [L.LogSpec(L.S.Truth(substeps=32, **setting["truth"]), "settle", 1000 + i) for i in range(seeds)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--bootstrap-seeds", type=int, default=8, help="logs per setting that also get the (slow) bootstrap")
    ap.add_argument("--settings", default=None, help="comma-separated indices of SETTINGS to run (default all)")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "identify_coverage.json"))
    ap.add_argument("--probe-starts", action="store_true", help="compare warm-started probes with multi-start ones (see above)")
    args = ap.parse_args(argv)
    chosen = [SETTINGS[int(i)] for i in args.settings.split(",")] if args.settings else SETTINGS
    t0 = time.perf_counter()
    all_specs = [s for st in chosen for s in specs_for(st, args.seeds)]
    L.make_logs(all_specs)  # one batched simulation of every missing log
    print(f"logs ready in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    if args.probe_starts:
        out_path = args.out if args.out != ap.get_default("out") else os.path.join(HERE, "results", "identify_coverage_probe_starts.json")
        return probe_starts(chosen, args.seeds, out_path, t0)
    opts = FitOptions(starts=1)
    out = {"seeds": args.seeds, "param_order": list(PARAMS), "settings": []}
    for st in chosen:
        ts = time.perf_counter()
        specs = specs_for(st, args.seeds)
        logs = [load_log(s.path()) for s in specs]
        fd = fit_with_drive(logs, opts)  # what identify does: the drive cutoff chosen, then the probes
        preps, main_r, alt_r, low_r = fd["preps"], fd["results"], fd["alt_results"], fd["low_results"]
        drive_hz = [d["cutoff_hz"] for d in fd["drive"]]
        truth = {k: st["truth"][k] for k in PARAMS}
        counts = {f"{m}{suffix}": {k: 0 for k in PARAMS} for m in METHODS for suffix in ("", "+approx", "+approx2")}
        n_method = {key: 0 for key in counts}
        errors = {k: [] for k in PARAMS}
        half = {key: {k: [] for k in PARAMS} for key in counts}
        flagged = 0
        for i, (prep, r, ra, rl) in enumerate(zip(preps, main_r, alt_r, low_r)):
            # one linearisation per log serves every method (the costly part: a compiled Jacobian)
            lin = linearise(prep, np.asarray(r.params), opts.fit_mask())
            blocks = prep.blocks if prep.blocks is not None else np.zeros(lin["r"].size, np.int64)
            flagged += not analyse(prep, r, opts, interval="jackknife", p_alt=ra.params, lin=lin)["parameters"]["sigma"]["identified"]
            for m in METHODS:
                if m == "bootstrap" and i >= args.bootstrap_seeds:
                    continue
                for suffix, p_alt in (("", None), ("+approx", ra.params), ("+approx2", [ra.params, rl.params])):
                    lo_u, hi_u, _ = interval_u(lin, blocks, np.asarray(r.params), m, p_alt=p_alt)
                    key = m + suffix
                    n_method[key] += 1
                    for k in PARAMS:
                        j = lin["idx"].index(FIT_ORDER.index(k))
                        lo, hi = natural_interval(k, float(r.params[FIT_ORDER.index(k)]), float(lo_u[j]), float(hi_u[j]), lin["ref"])
                        counts[key][k] += int(lo <= truth[k] <= hi)
                        scale = abs(truth[k]) or 1.0
                        half[key][k].append((hi - lo) / 2 / scale)
            for k in PARAMS:
                errors[k].append(r.params[FIT_ORDER.index(k)] - truth[k])
        row = {"setting": st["name"], "truth": st["truth"], "logs": len(preps), "seconds": time.perf_counter() - ts,
               # a method run on no log of the setting (--bootstrap-seeds 0) has no coverage: null, not 0 or NaN
               "coverage": {key: ({k: counts[key][k] / n_method[key] for k in PARAMS} if n_method[key] else None)
                            for key in counts},
               "n": n_method, "sigma_not_identified": flagged, "drive_cutoff_hz": drive_hz,
               "mean_error": {k: float(np.mean(errors[k]) / (abs(truth[k]) or 1.0)) for k in PARAMS},
               "sd_error": {k: float(np.std(errors[k]) / (abs(truth[k]) or 1.0)) for k in PARAMS},
               "max_abs_error": {k: float(np.max(np.abs(errors[k])) / (abs(truth[k]) or 1.0)) for k in PARAMS},
               "mean_half_width": {key: ({k: float(np.mean(half[key][k])) for k in PARAMS} if n_method[key] else None)
                                   for key in counts}}
        out["settings"].append(row)
        print(f"\n{st['name']}  ({len(preps)} logs, {row['seconds']:.0f} s); errors relative (b: absolute, N s/m)")
        print(f"  {'':<24}" + "".join(f"{k:>14}" for k in PARAMS))
        print(f"  {'mean error':<24}" + "".join(f"{row['mean_error'][k]:>+14.4%}" for k in PARAMS))
        print(f"  {'sd error':<24}" + "".join(f"{row['sd_error'][k]:>14.4%}" for k in PARAMS))
        print(f"  {'max |error|':<24}" + "".join(f"{row['max_abs_error'][k]:>14.4%}" for k in PARAMS))
        print(f"  drive cutoffs chosen [Hz]: " + ", ".join(f"{c:.0f} x{drive_hz.count(c)}" for c in sorted(set(drive_hz))))
        for key in (key for key in counts if n_method[key]):
            print(f"  {'cover ' + key:<24}" + "".join(f"{row['coverage'][key][k]:>14.0%}" for k in PARAMS) + f"   (n={n_method[key]})")
        write_json_atomic(args.out, json.loads(json.dumps(out, default=float)))
    out["total_seconds"] = time.perf_counter() - t0
    out["cpu_count"] = os.cpu_count()
    out["load_average"] = os.getloadavg()
    write_json_atomic(args.out, json.loads(json.dumps(out, default=float)))
    print(f"\nwrote {args.out}")
    return 0


def probe_starts(chosen: list[dict], seeds: int, out_path: str, t0: float) -> int:
    """The probes three ways on each setting's logs (module docstring, ``--probe-starts``)."""
    opts = FitOptions()  # identify's defaults: 3 starts for the log's fit, the drive search warm
    variants = {"warm, 1 start (identify now)": None, "3 starts (identify before)": 3, "1 cold start (this benchmark before)": 1}
    names = list(variants)
    rows = []
    for st in chosen:
        specs = specs_for(st, seeds)
        logs = [load_log(s.path()) for s in specs]
        fd = fit_with_drive(logs, opts)  # the probes warm-started (fit_probes)
        n = len(logs)
        probes = fd["alts"] + fd["lows"]
        fits = {names[0]: fd["alt_results"] + fd["low_results"]}
        for name in names[1:]:
            fits[name] = fit_logs(probes, FitOptions(starts=variants[name]))
        truth = {k: st["truth"][k] for k in PARAMS}
        for i in range(n):
            prep, r = fd["preps"][i], fd["results"][i]
            lin = linearise(prep, np.asarray(r.params), opts.fit_mask())
            blocks = prep.blocks if prep.blocks is not None else np.zeros(lin["r"].size, np.int64)
            per = {}
            for name in names:
                ra, rl = fits[name][i], fits[name][n + i]
                lo_u, hi_u, _ = interval_u(lin, blocks, np.asarray(r.params), "jackknife", p_alt=[ra.params, rl.params])
                ci = {}
                for k in PARAMS:
                    j = lin["idx"].index(FIT_ORDER.index(k))
                    ci[k] = natural_interval(k, float(r.params[FIT_ORDER.index(k)]), float(lo_u[j]), float(hi_u[j]), lin["ref"])
                per[name] = {"objectives": [ra.objective, rl.objective], "params": [ra.params.tolist(), rl.params.tolist()],
                             "converged": [ra.converged, rl.converged], "iterations": [ra.iterations, rl.iterations],
                             "ci95": ci, "covers": {k: bool(ci[k][0] <= truth[k] <= ci[k][1]) for k in PARAMS}}
            ref = per[names[0]]
            cmp = {}
            for name in names[1:]:
                o = per[name]
                # how far the warm probes' objective lies above the other's (negative: the warm one is lower)
                d_obj = max((a - b) / b for a, b in zip(ref["objectives"], o["objectives"]))
                d_par = max(abs(a - b) / max(abs(b), 1e-300) for pa, pb in zip(ref["params"], o["params"])
                            for a, b, nm in zip(pa, pb, FIT_ORDER) if nm in PARAMS)
                scale = {k: abs(truth[k]) or 1.0 for k in PARAMS}
                d_ci = max(abs(a - b) / scale[k] for k in PARAMS for a, b in zip(ref["ci95"][k], o["ci95"][k]))
                cmp[name] = {"objective_rel_excess": d_obj, "max_rel_param_change": d_par, "max_endpoint_change_rel_truth": d_ci,
                             "coverage_differs": [k for k in PARAMS if ref["covers"][k] != o["covers"][k]]}
            rows.append({"setting": st["name"], "seed": specs[i].seed, "probe_starts": fd["probe_starts"][i], "variants": per,
                         "against_warm": cmp})
            print(f"{st['name'][:60]:<60} seed {specs[i].seed}: " + "; ".join(
                f"{name.split(' (')[0]}: obj {c['objective_rel_excess']:+.1e}, params {c['max_rel_param_change']:.1e}, "
                f"ends {c['max_endpoint_change_rel_truth']:.1e}{', coverage differs ' + ','.join(c['coverage_differs']) if c['coverage_differs'] else ''}"
                for name, c in cmp.items()), flush=True)
    summary = {name: {"max_objective_rel_excess": max(r["against_warm"][name]["objective_rel_excess"] for r in rows),
                      "max_rel_param_change": max(r["against_warm"][name]["max_rel_param_change"] for r in rows),
                      "max_endpoint_change_rel_truth": max(r["against_warm"][name]["max_endpoint_change_rel_truth"] for r in rows),
                      "coverage_changes": sum(len(r["against_warm"][name]["coverage_differs"]) for r in rows),
                      "intervals": len(rows) * len(PARAMS)} for name in names[1:]}
    out = {"seeds": seeds, "settings": [st["name"] for st in chosen], "logs": len(rows), "rows": rows, "summary": summary,
           "warm_fallbacks": sum(h != "warm" for r in rows for h in r["probe_starts"]), "total_seconds": time.perf_counter() - t0,
           "cpu_count": os.cpu_count(), "load_average": os.getloadavg()}
    write_json_atomic(out_path, json.loads(json.dumps(out, default=float)))
    print(json.dumps(summary, indent=1))
    print(f"\nwrote {out_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
