"""Accuracy of ``identification.identify`` on logs it did not write, and on the project's own.

    .venv/bin/python benchmarks/identify_accuracy.py [--out benchmarks/results/identify_accuracy.json]

Independent logs (``tests/independent_sim.py``, 64 RK4 substeps, written as MCAP and cached in
``benchmarks/.cache``): issue 10's three settle-and-dwell cases (24 cycloidal moves of 1–5 mm,
0.25 s dwell, PID k_P 0.8 N/µm, k_D 850 N·s/m, k_I = k_P/0.05 s, 8 kHz, 61 pm encoder, logged force
held over the servo period), a stiff light stage whose pre-rolling resonance √(2σ/m) is 1 kHz,
force noise with b > 0, a force-sensor ("sampled") log, the µm moves of ``niasa log`` (with a
10 %-off feedforward mass), and non-Dahl truths (Dahl shape i = 2, LuGre, Maxwell-slip) that must
be called out.  Also ``--force-timing sampled`` on a ZOH log (the timing declared wrong), the
simulation-error fit beside the default (``method="both"``) on the stiff cases, and logs of the
project's own simulator (``niasa_jax.logsim.simulate_log``, 20 µm-to-mm moves, σ 4/8/16 N/µm).
Every fit is ``identification.identify`` with its defaults unless the row says otherwise.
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

import identify_logs as L  # noqa: E402
from identification.api import identify  # noqa: E402
from niasa_jax.io_utils import write_json_atomic  # noqa: E402

T = L.S.Truth
KEYS = (("sigma", "sigma"), ("f_c", "f_c"), ("mass", "mass"), ("viscous", "viscous"), ("force_offset", "force_offset"))


def cases() -> list[dict]:
    c = []

    def add(label, truth, schedule="settle", seed=1, moves=24, **identify_kw):
        c.append({"label": label, "spec": L.LogSpec(truth, schedule, seed, moves), "identify": identify_kw})

    add("issue case 1: sigma 6.3 N/um, F_C 0.71 N, m 1.8 kg, b 0", T(sigma=6.3e6, f_c=0.71, mass=1.8))
    add("issue case 2: sigma 13 N/um, F_C 0.48 N, m 1.5 kg, b 4 N s/m", T(sigma=13e6, f_c=0.48, mass=1.5, viscous=4.0))
    add("issue case 3: sigma 16 N/um, F_C 0.55 N, m 1.2 kg (820 Hz), random unlogged 0.005 N",
        T(sigma=16e6, f_c=0.55, mass=1.2, disturbance_std=0.005))
    add("case 3 with a constant unlogged 0.005 N instead", T(sigma=16e6, f_c=0.55, mass=1.2, disturbance=0.005))
    add("stiff light stage: sigma 24 N/um, F_C 0.55 N, m 1.2 kg (1.0 kHz)", T(sigma=24e6, f_c=0.55, mass=1.2))
    add("stiff light stage, 0.01 N force noise", T(sigma=24e6, f_c=0.55, mass=1.2, force_noise_std=0.01))
    add("sigma 8 N/um, b 2 N s/m, 0.01 N force noise, offset 0.05 N", T(sigma=8e6, f_c=0.62, mass=1.8, viscous=2.0, force_noise_std=0.01,
                                                                         force_offset=0.05))
    add("force sensor log (stage.force_timing = sampled, 125 us current loop)", T(sigma=8e6, f_c=0.62, mass=1.8, force_timing="sampled",
                                                                                    actuator_tau_s=125e-6))
    add("um moves like niasa log (1 um..5 mm, feedforward mass +10 %, 0.01 N noise)",
        T(sigma=8e6, f_c=0.62, mass=1.8, ff_mass=1.98, force_noise_std=0.01), schedule="micro", moves=20)
    add("WRONG timing declared: case 1 fitted with --force-timing sampled", T(sigma=6.3e6, f_c=0.71, mass=1.8), force_timing="sampled")
    add("stiff light stage, method both (simulation error beside)", T(sigma=24e6, f_c=0.55, mass=1.2), method="both")
    add("issue case 3, method both (simulation error beside)", T(sigma=16e6, f_c=0.55, mass=1.2, disturbance_std=0.005), method="both")
    for fr, kw, label in (("dahl", {"shape": 2.0}, "Dahl shape i = 2 (not i = 1)"), ("lugre", {}, "LuGre (sigma0 8 N/um, sigma1 300 N s/m)"),
                          ("maxwell_slip", {}, "Maxwell-slip, 8 elements, sum k = 8 N/um")):
        for sched in ("settle", "micro"):
            add(f"{label}, {'settle-and-dwell' if sched == 'settle' else 'um moves'}, 0.01 N noise",
                T(friction=fr, substeps=32, sigma=8e6, f_c=0.62, mass=1.8, force_noise_std=0.01, **kw), schedule=sched,
                moves=24 if sched == "settle" else 20)
    return c


def logsim_logs(cache: str) -> list[tuple[str, dict, str]]:
    """The project's own simulator's logs (the former accuracy table): 20 moves, 0.01 N noise, 0.05 N offset."""
    from identification.mcap import write_log
    from niasa_jax.studies.logsim import simulate_log

    out = []
    for i, s in enumerate((4e6, 8e6, 16e6)):
        path = os.path.join(cache, f"logsim-sigma{s / 1e6:g}-seed{10 + i}.mcap")
        if not os.path.exists(path):
            d = simulate_log(20, 10 + i, sigma=s, f_c=0.62, mass=1.8, force_noise_std=0.01, force_offset=0.05)
            write_log(path, d["t"], d["position"], d["force"], d["command"], metadata=d["metadata"])
        out.append((f"niasa log (logsim): sigma {s / 1e6:g} N/um, F_C 0.62 N, m 1.8 kg, 0.01 N noise, offset 0.05 N", {
            "sigma": s, "f_c": 0.62, "mass": 1.8, "viscous": 0.0, "force_offset": 0.05}, path))
    return out


def row(label: str, truth: dict, path: str, kw: dict) -> dict:
    t0 = time.perf_counter()
    res = identify(path, **kw)
    ps = res.parameters
    r = {"case": label, "log": os.path.relpath(path, os.path.join(HERE, "..")), "identify": kw, "seconds": time.perf_counter() - t0,
         "relative_error": res.fit["relative_error"], "nominal_usable": res.nominal["usable"], "nominal_reason": res.nominal["reason"],
         "drive_cutoff_hz": (res.fit.get("drive") or {}).get("cutoff_hz")}
    for key, tkey in KEYS:
        e = ps[key]
        tv = truth.get(tkey)
        r[key] = {"value": e["value"], "ci95": e["ci95"], "identified": e["identified"], "reason": e.get("reason"), "truth": tv,
                  "error": (e["value"] / tv - 1.0) if tv else None,
                  "covers": (e["ci95"][0] <= tv <= e["ci95"][1]) if (e["ci95"] and tv is not None) else None}
    r["model_error"] = ps["sigma"].get("model_error")
    sim = res.entry.get("simulation_error")
    if sim:
        r["simulation_error"] = {k: {"value": v["value"], "ci95": v["ci95"], "error": (v["value"] / truth[t] - 1.0) if truth.get(t) else None}
                                 for (k, t) in KEYS for kk, v in sim["parameters"].items() if kk == k}
        r["simulation_error"]["fit"] = sim["fit"]
        r["simulation_error"]["disagree"] = sim.get("disagree")
    return r


def _fmt_rel(e: dict) -> str:
    if e["error"] is None:
        return f"{e['value']:.4g}"
    return f"{e['error']:+.2%}"


def table_lines(r: dict) -> list[str]:
    s, f, m, b = r["sigma"], r["f_c"], r["mass"], r["viscous"]
    ci = b["ci95"] or [math.nan, math.nan]
    out = [f"| {r['case']} | {_fmt_rel(s)} [{'yes' if s['covers'] else 'no'}] | {'yes' if s['identified'] else 'NO: ' + (s['reason'] or '')[:60]} | "
           f"{_fmt_rel(f)} | {_fmt_rel(m)} | {b['value']:.3f} ({b['truth']:g}) [{ci[0]:.3f}, {ci[1]:.3f}] | {r['relative_error']:.3%} | "
           f"{r['drive_cutoff_hz'] or 0:.0f} |"]
    if "simulation_error" in r:
        se = r["simulation_error"]
        out.append(f"|   simulation error | {_fmt_rel(se['sigma'])} | | {_fmt_rel(se['f_c'])} | {_fmt_rel(se['mass'])} | "
                   f"{se['viscous']['value']:.3f} | rms {se['fit']['rms_counts']:.2f} counts; disagree: {', '.join(se['disagree'] or []) or 'none'} | |")
    return out


HEADER = ["| log | σ error [CI covers] | σ identified | F_C error | m error | b [N·s/m] (truth) [CI] | rel. force error | drive cutoff [Hz] |",
          "|---|---|---|---|---|---|---|---|"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.join(HERE, "results", "identify_accuracy.json"))
    ap.add_argument("--cases", default=None, help="comma-separated row indices to run (default all; logsim rows follow the independent ones)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    todo = [(c["label"], c["spec"], c["identify"]) for c in cases()]
    paths = L.make_logs([spec for _, spec, _ in todo])
    jobs = []
    for (label, spec, kw), path in zip(todo, paths):
        t = spec.truth
        jobs.append((label, {"sigma": t.sigma, "f_c": t.f_c, "mass": t.mass, "viscous": t.viscous,
                             "force_offset": t.force_offset - t.disturbance}, path, kw))
    jobs += [(label, truth, path, {}) for label, truth, path in logsim_logs(L.CACHE)]
    if args.cases:
        jobs = [jobs[int(i)] for i in args.cases.split(",")]
    rows = []
    for label, truth, path, kw in jobs:  # the table and the JSON grow row by row (a long run can be read as it goes)
        rows.append(row(label, truth, path, kw))
        print("\n".join(table_lines(rows[-1])) + f"   <- {rows[-1]['seconds']:.0f} s", file=sys.stderr, flush=True)
        doc = {"rows": rows, "seconds": time.perf_counter() - t0, "cpu_count": os.cpu_count(), "load_average": os.getloadavg(),
               "jax": jax.__version__}
        write_json_atomic(args.out, json.loads(json.dumps(doc, default=float)))
    print("\n" + "\n".join(HEADER + [line for r in rows for line in table_lines(r)]))
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
