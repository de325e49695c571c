"""Does the residual-structure check call out a wrong friction model, and only a wrong one?

    .venv/bin/python benchmarks/identify_model_check.py [--seeds 3] [--first-seed 2] [--out benchmarks/results/identify_model_check.json]

Logs of the independent simulator (``tests/independent_sim.py``, cached in ``benchmarks/.cache``):

* Dahl truths (the check must stay silent): µm moves like ``niasa log`` (1 µm .. 5 mm, 10 %-off
  feedforward mass) at σ 4, 8, 16, 24 N/µm, with and without 0.01 N force noise; settle-and-dwell
  moves of ``identify_coverage.py``'s eight settings; issue 10's case 3 (an unlogged random
  disturbance force);
* non-Dahl truths (it must fire): Dahl shape i = 2, LuGre (σ0 8 N/µm, σ1 300 N·s/m, F_S/F_C 1.2,
  v_s 1 mm/s) and an 8-element Maxwell-slip, each on µm moves and on settle-and-dwell moves.

Every log is fitted with ``identification.identify``'s defaults.  Printed per group: the held-out
misfit (rms of the structured force on moves the features were not fitted to, relative to F̂_C:
:mod:`identification.structure`), the in-sample explained fraction, and how many logs got σ "not
identified" for model error.  Seeds start at 2 (seed 1 is the accuracy table's); the 1 % threshold
was chosen looking at seeds 1–4 (and coverage seeds 1000–1003), so ``--first-seed 6`` scores logs the
choice did not see.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")
HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import identify_logs as L  # noqa: E402
from identify_coverage import SETTINGS  # noqa: E402

from identification.api import identify  # noqa: E402
from identification.structure import MISFIT_FORCE_REL  # noqa: E402
from niasa_jax.io_utils import write_json_atomic  # noqa: E402

T = L.S.Truth


def groups(seeds: int, first: int = 2) -> list[tuple[str, bool, list[L.LogSpec]]]:
    """(group name, truth is Dahl, specs)."""
    sd = range(first, first + seeds)
    micro = [L.LogSpec(T(sigma=s * 1e6, f_c=0.62, mass=1.8, ff_mass=1.98, force_noise_std=n), "micro", seed, 20)
             for seed in sd for s, n in ((4, 0.01), (8, 0.0), (16, 0.01), (24, 0.01))]
    settle = [L.LogSpec(T(substeps=32, **st["truth"]), "settle", 1000 + first - 2 + i) for st in SETTINGS for i in range(min(seeds, 2))]
    settle += [L.LogSpec(T(sigma=16e6, f_c=0.55, mass=1.2, disturbance_std=0.005), "settle", seed) for seed in sd]
    out = [("Dahl, um moves", True, micro), ("Dahl, settle-and-dwell (coverage settings, case 3)", True, settle)]
    for fr, kw, name in (("dahl", {"shape": 2.0}, "Dahl shape i = 2"), ("lugre", {}, "LuGre"), ("maxwell_slip", {}, "Maxwell-slip, 8 elements")):
        for sched in ("micro", "settle"):
            out.append((f"{name}, {'um moves' if sched == 'micro' else 'settle-and-dwell'}", False,
                        [L.LogSpec(T(friction=fr, substeps=32, sigma=8e6, f_c=0.62, mass=1.8, force_noise_std=0.01, **kw), sched, seed,
                                   20 if sched == "micro" else 24) for seed in sd]))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3, help="seeds per truth (default 3)")
    ap.add_argument("--first-seed", type=int, default=2, help="first seed (default 2; 6 and up: logs the threshold was not chosen on)")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "identify_model_check.json"))
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    gs = groups(args.seeds, args.first_seed)
    paths = iter(L.make_logs([s for _, _, specs in gs for s in specs]))
    rows = []
    for name, is_dahl, specs in gs:
        logs = []
        for spec in specs:
            path = next(paths)
            doc = identify(path).document
            sig = doc["parameters"]["sigma"]
            me = sig.get("model_error") or {}
            logs.append({"log": os.path.relpath(path, os.path.join(HERE, "..")), "truth": {"sigma": spec.truth.sigma, "f_c": spec.truth.f_c},
                         "sigma_error": sig["value"] / spec.truth.sigma - 1.0, "f_c_error": doc["parameters"]["f_c"]["value"] / spec.truth.f_c - 1.0,
                         "misfit_rel_f_c": me.get("misfit_rel_f_c"), "explained_fraction": me.get("explained_fraction"),
                         "heldout_explained_fraction": me.get("heldout_explained_fraction"),
                         "model_error": "model_error" in sig.get("failed_checks", []), "sigma_identified": sig["identified"],
                         "shift_tests": me.get("shift_tests")})  # the shift verdict's (identification.structure.shift_tests)
            print(f"  {name}: {os.path.basename(path)} misfit {logs[-1]['misfit_rel_f_c']:.2%} of F_C, "
                  f"model error {logs[-1]['model_error']}", file=sys.stderr, flush=True)
        mis = [g["misfit_rel_f_c"] for g in logs]
        ex = [g["explained_fraction"] for g in logs]
        rows.append({"group": name, "dahl_truth": is_dahl, "logs": logs, "misfit_rel_f_c_min": min(mis), "misfit_rel_f_c_max": max(mis),
                     "explained_fraction_min": min(ex), "explained_fraction_max": max(ex),
                     "model_error_flagged": sum(g["model_error"] for g in logs), "n": len(logs)})
    print(f"\nheld-out misfit threshold {MISFIT_FORCE_REL:.0%} of F_C; identify defaults; {args.seeds} seed(s) per truth from {args.first_seed}\n")
    print("| truth, moves | logs | held-out misfit, % of F_C (min .. max) | in-sample explained fraction (min .. max) | σ flagged model error |")
    print("|---|---|---|---|---|")
    for r in rows:
        want = "want 0" if r["dahl_truth"] else "want all"
        print(f"| {r['group']} | {r['n']} | {100 * r['misfit_rel_f_c_min']:.2f} .. {100 * r['misfit_rel_f_c_max']:.2f} | "
              f"{r['explained_fraction_min']:.2f} .. {r['explained_fraction_max']:.2f} | {r['model_error_flagged']} of {r['n']} ({want}) |")
    doc = {"seeds": args.seeds, "first_seed": args.first_seed, "threshold_rel_f_c": MISFIT_FORCE_REL, "groups": rows, "total_seconds": time.perf_counter() - t0,
           "cpu_count": os.cpu_count(), "load_average": os.getloadavg()}
    write_json_atomic(args.out, doc)
    print(f"\nwrote {args.out} ({doc['total_seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
