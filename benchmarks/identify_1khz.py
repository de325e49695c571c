"""Identification of closed-loop Dahl logs at a 1 kHz servo (issue 21 item 5): σ within 3 %, F_C within 1 %.

    .venv/bin/python benchmarks/identify_1khz.py [--seeds 1,2,3] [--out benchmarks/results/identify_1khz.json]

Logs of the independent simulator (``tests/independent_sim.py``, 32 RK4 substeps): issue 10's first
truth (σ 6.3 N/µm, F_C 0.71 N, m 1.8 kg, b 0, 61 pm encoder, logged force held over the period) on
24 settle-and-dwell moves, servo and log at 1 kHz (PID k_P 0.8 N/µm, k_D 850 N·s/m,
k_I = k_P/0.05 s).  Its pre-rolling resonance √(2σ/m)/2π = 421 Hz (√(σ/m)/2π = 298 Hz) lies above
the derivative filter's 150 Hz cutoff.  Each log is fitted with the identifier's default
(``method="auto"``: simulation error where the resonance lies above the cutoff) and with
``method="inverse_dynamics"`` for comparison.  Prints a table, writes JSON.
"""

from __future__ import annotations

import argparse
import json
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

TRUTH = L.S.Truth(sigma=6.3e6, f_c=0.71, mass=1.8, servo_rate=1000.0, substeps=32)


def row(path: str, seed: int, method: str) -> dict:
    t0 = time.perf_counter()
    res = identify(path, method=method)
    ps = res.parameters
    e = res.entry
    return {"seed": seed, "method_requested": method, "method": e.get("method"), "method_reason": e.get("method_reason"),
            "seconds": time.perf_counter() - t0,
            "sigma_error": ps["sigma"]["value"] / TRUTH.sigma - 1.0, "f_c_error": ps["f_c"]["value"] / TRUTH.f_c - 1.0,
            "mass_error": ps["mass"]["value"] / TRUTH.mass - 1.0, "viscous": ps["viscous"]["value"],
            "sigma_ci95": ps["sigma"]["ci95"], "f_c_ci95": ps["f_c"]["ci95"],
            "sigma_covers": bool(ps["sigma"]["ci95"] and ps["sigma"]["ci95"][0] <= TRUTH.sigma <= ps["sigma"]["ci95"][1]),
            "f_c_covers": bool(ps["f_c"]["ci95"] and ps["f_c"]["ci95"][0] <= TRUTH.f_c <= ps["f_c"]["ci95"][1]),
            "usable": res.nominal["usable"], "nominal_reason": res.nominal["reason"],
            "prerolling_resonance": e["diagnostics"].get("prerolling_resonance"),
            "simulation_error_fit": (e.get("simulation_error") or {}).get("fit"),
            "simulation_error_fit_check": (e.get("simulation_error") or {}).get("fit_check"),
            "simulation_error_gates": (e.get("simulation_error") or {}).get("gates"),
            "simulation_error_shape_test": (e.get("simulation_error") or {}).get("shape_test"),
            "simulation_error_sliding_level": (e.get("simulation_error") or {}).get("sliding_level")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--methods", default="auto,inverse_dynamics")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "identify_1khz.json"))
    args = ap.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]
    paths = L.make_logs([L.LogSpec(TRUTH, "settle", s, 24) for s in seeds])
    rows = []
    t0 = time.perf_counter()
    for seed, path in zip(seeds, paths):
        for method in args.methods.split(","):
            rows.append(row(path, seed, method))
            r = rows[-1]
            print(f"| {seed} | {method} -> {r['method']} | {r['sigma_error']:+.2%} | {r['f_c_error']:+.2%} | {r['mass_error']:+.2%} | "
                  f"{'yes' if r['usable'] else 'no'} | {r['seconds']:.0f} s |", file=sys.stderr, flush=True)
            doc = {"truth": {"sigma": TRUTH.sigma, "f_c": TRUTH.f_c, "mass": TRUTH.mass, "servo_rate_hz": TRUTH.servo_rate, "moves": 24},
                   "rows": rows, "seconds": time.perf_counter() - t0, "cpu_count": os.cpu_count(), "load_average": os.getloadavg()}
            write_json_atomic(args.out, json.loads(json.dumps(doc, default=float)))
    print("| seed | method | σ error | F_C error | m error | usable | time |\n|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['seed']} | {r['method_requested']} -> {r['method']} | {r['sigma_error']:+.2%} | {r['f_c_error']:+.2%} | "
              f"{r['mass_error']:+.2%} | {'yes' if r['usable'] else 'no'} | {r['seconds']:.0f} s |")
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
