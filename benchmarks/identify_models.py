"""Which friction model does ``niasa identify --models`` prefer, on logs of four different truths?

    .venv/bin/python benchmarks/identify_models.py [--moves 12] [--seeds 1] [--out benchmarks/results/identify_models.json]

Logs: the independent simulator (``tests/independent_sim.py``: its own friction laws, RK4 plant
with 32 substeps per servo period, PID, ZOH force, 61 pm encoder; cached MCAP files in
``benchmarks/.cache``), issue 10's settle-and-dwell schedule (cycloidal 1–5 mm moves, alternating,
0.25 s dwell), σ 8 N/µm, F_C 0.62 N, m 1.8 kg, 0.01 N logged-force noise, with the truths

* ``dahl``: Dahl, i = 1;
* ``dahl_shape``: Dahl with shape factor i = 2;
* ``lugre``: LuGre, σ0 8 N/µm, σ1 300 N·s/m, F_S/F_C 1.2, v_s 1 mm/s;
* ``maxwell_slip``: 8 Maxwell-slip elements with geometric break displacements 0.1…5 F_C/σ (the
  simulator's own choice, not ``niasa_jax``'s ``maxwell_slip_like_dahl``: the candidate's element
  layout is not the truth's).

Each log is fitted by ``identification.identify(path, models="dahl,dahl_shape,lugre,maxwell_slip")``
and ``starts=1`` (``--starts``), its defaults otherwise; the table gives the held-out relative force error of every candidate,
the preferred model and the margin (the z of the runner-up against the best, in standard errors of
the move-to-move difference), and σ of the preferred model and of the Dahl fit against the truth.
About 10 minutes on 2 shared cores (simulation ~3 min the first time; four compilations per model).
"""

from __future__ import annotations

import argparse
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

MODELS = ("dahl", "dahl_shape", "lugre", "maxwell_slip")
COMMON = dict(sigma=8e6, f_c=0.62, mass=1.8, force_noise_std=0.01, substeps=32)
TRUTHS = {
    "dahl": L.S.Truth(**COMMON),
    "dahl_shape": L.S.Truth(shape=2.0, **COMMON),
    "lugre": L.S.Truth(friction="lugre", **COMMON),
    "maxwell_slip": L.S.Truth(friction="maxwell_slip", **COMMON),
}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--moves", type=int, default=12, help="moves per log (default %(default)s)")
    ap.add_argument("--seeds", type=int, default=1, help="logs per truth (default %(default)s)")
    ap.add_argument("--starts", type=int, default=1, help="optimiser starts per fit (default %(default)s; identify's own default is 3)")
    ap.add_argument("--truths", default=",".join(TRUTHS), help="comma-separated truths to run (default all)")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "identify_models.json"))
    args = ap.parse_args(argv)
    specs = [(name, seed, L.LogSpec(truth, "settle", seed, args.moves)) for name, truth in TRUTHS.items() if name in args.truths.split(",") for seed in range(args.seeds)]
    paths = L.make_logs([s for *_, s in specs])
    rows = []
    for (name, seed, spec), path in zip(specs, paths):
        t0 = time.perf_counter()
        res = identify(path, models=",".join(MODELS), starts=args.starts)
        d = res.to_json()
        comps = d["model_selection"]["comparisons"]
        runner = min(comps, key=lambda n: comps[n]["z"]) if comps else None
        pref = d["preferred_model"]
        used = d["nominal"]["friction"]["model"]
        rows.append({
            "truth": name, "seed": seed, "log": os.path.relpath(path, os.path.join(HERE, "..")), "truth_params": {
                k: getattr(spec.truth, k) for k in ("friction", "sigma", "f_c", "shape", "mass", "lugre_sigma1", "lugre_stribeck_ratio",
                                                    "lugre_v_s", "n_elements", "force_noise_std")},
            "heldout_relative_error": {n: m["heldout_relative_error"] for n, m in d["models"].items()},
            "fit_relative_error": {n: m["fit_relative_error"] for n, m in d["models"].items()},
            "bic": {n: m["bic"] for n, m in d["models"].items()},
            "sigma": {n: m["parameters"]["sigma"]["value"] for n, m in d["models"].items()},
            "sigma_ci95": {n: m["parameters"]["sigma"]["ci95"] for n, m in d["models"].items()},
            "preferred_model": pref, "preferred_reason": d["preferred_reason"], "runner_up": runner,
            "runner_up_z": comps[runner]["z"] if runner else None, "not_separable_from_best": d["model_selection"]["not_separable_from_best"],
            "nominal": {k: d["nominal"].get(k) for k in ("sigma_hat_N_per_m", "f_c_hat_N", "usable", "reason", "derived", "friction")},
            "dahl_sigma_identified": d["parameters"]["sigma"]["identified"], "nominal_model": used,
            "heldout_split": d["heldout_split"], "seconds": time.perf_counter() - t0,
        })
        print(f"{name} seed {seed}: preferred {pref} ({rows[-1]['seconds']:.0f} s)", file=sys.stderr, flush=True)
        doc = {"benchmark": "identify_models", "models": list(MODELS), "moves": args.moves, "seeds": args.seeds, "starts": args.starts,
               "rows": rows, "load_average": os.getloadavg()}
        write_json_atomic(args.out, doc)  # row by row: an interrupted run keeps what it measured
    print(table(rows))
    print(f"wrote {args.out}")
    return 0


def table(rows) -> str:
    head = "| truth | " + " | ".join(f"held-out err {m}" for m in MODELS) + " | preferred | runner-up (z) | σ preferred / truth | σ Dahl / truth (identified) |"
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        he = r["heldout_relative_error"]
        best = min(he, key=lambda n: he[n] if he[n] is not None else math.inf)
        cells = [(f"**{he[m]:.3%}**" if m == best else f"{he[m]:.3%}") for m in MODELS]
        sig = r["truth_params"]["sigma"]
        pn = r["nominal"]["sigma_hat_N_per_m"]
        dahl_rel = r["sigma"]["dahl"] / sig - 1
        lines.append(f"| {r['truth']}{'' if r['seed'] == 0 else ' #' + str(r['seed'])} | " + " | ".join(cells)
                     + f" | {r['preferred_model'] or 'none (cannot tell)'} | {r['runner_up']} ({r['runner_up_z']:.1f}) | "
                     f"{pn / sig - 1:+.1%} ({r['nominal_model']}) | {dahl_rel:+.1%} ({'yes' if r['dahl_sigma_identified'] else 'no'}) |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
