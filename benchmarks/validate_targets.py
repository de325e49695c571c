"""Issue 11 validation targets on logs of the INDEPENDENT simulator (tests/independent_sim.py).

For each truth (Dahl, Dahl i = 2, LuGre, Maxwell-slip; σ 6.3 N/µm, F_C 0.71 N, m 1.8 kg, the issue 10
PID, 8 settle-and-dwell moves of 1–5 mm with 0.5 s dwells, ZOH force, 61 pm encoder): write the log,
identify it (`identification.identify`, the default Dahl fit), and replay it in closed loop
(`identification.validate.validate`) with the true plant and with the identified one.  Prints a table
and writes benchmarks/results/validate_targets.json.

Targets: true plant within 2 encoder counts RMS; identified plant's mean settling time at ±10 nm
within 10 % of the logged one.

    .venv/bin/python benchmarks/validate_targets.py [--moves 8] [--dwell 0.5]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import independent_sim as S  # noqa: E402

TRUTHS = {
    "dahl": {"friction": "dahl"},
    "dahl_shape_i2": {"friction": "dahl", "shape": 2.0},
    "lugre": {"friction": "lugre"},
    "maxwell_slip": {"friction": "maxwell_slip"},
}


def true_plant(tr):
    from niasa_jax.config.plant import Plant

    model = {"dahl": "dahl_shape" if tr.shape != 1.0 else "dahl", "lugre": "lugre", "maxwell_slip": "maxwell_slip"}[tr.friction]
    fr = {"sigma_N_per_m": tr.sigma, "f_c_N": tr.f_c}
    if model == "dahl_shape":
        fr["shape"] = tr.shape
    if model == "maxwell_slip":
        fr["elements"] = tr.n_elements
    if model == "lugre":
        fr.update(lugre_sigma1_Ns_per_m=tr.lugre_sigma1, lugre_stribeck_ratio=tr.lugre_stribeck_ratio,
                  lugre_stribeck_velocity_m_s=tr.lugre_v_s)
    return Plant(source="truth", model=model, friction=fr, mass_kg=tr.mass, viscous_Ns_per_m=tr.viscous)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--moves", type=int, default=8)
    ap.add_argument("--dwell", type=float, default=0.5)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "validate_targets.json")
    args = ap.parse_args()
    import jax

    jax.config.update("jax_enable_x64", True)
    import identification
    from identification.mcap import load_log, write_log
    from identification.validate import ControllerSpec, validate
    from niasa_jax.config.plant import read_plant

    rows = {}
    tmp = Path(tempfile.mkdtemp(prefix="validate-targets-"))
    for name, kw in TRUTHS.items():
        t0 = time.perf_counter()
        tr = S.Truth(sigma=6.3e6, f_c=0.71, mass=1.8, substeps=32, **kw)
        res = S.simulate(tr, S.settle_and_dwell(np.random.default_rng(args.seed), n_moves=args.moves, dwell_s=args.dwell), args.seed)
        path = tmp / f"{name}.mcap"
        write_log(path, res["t"], res["position"], res["force"], res["command"], metadata=res["metadata"])
        ident = identification.identify([str(path)])
        fitted = read_plant(ident.document)
        log = load_log(str(path))
        ctrl = ControllerSpec("pid", {"kp_N_per_m": tr.kp, "kd_Ns_per_m": tr.kd, "ki_N_per_m_s": tr.ki})
        doc_t, _ = validate(log, true_plant(tr), ctrl)
        doc_i, _ = validate(log, fitted, ctrl)
        row = {"truth": {k: getattr(tr, k) for k in ("friction", "sigma", "f_c", "shape", "mass", "viscous")},
               "identified": fitted.values(), "nominal_usable": ident.document["nominal"]["usable"],
               "nominal_reason": ident.document["nominal"]["reason"],
               "true_plant": {"errors": doc_t["errors"], "settling": doc_t["settling"]["summary"]},
               "identified_plant": {"errors": doc_i["errors"], "settling": doc_i["settling"]["summary"]},
               "seconds": time.perf_counter() - t0}
        rows[name] = row
        s = doc_i["settling"]["summary"]["10"]
        print(f"{name:<14} true plant: {doc_t['errors']['position_rms_counts']:7.3f} counts RMS | identified: "
              f"{doc_i['errors']['position_rms_counts']:8.1f} counts RMS, force {100 * doc_i['errors']['force_rel']:.2f} %, "
              f"±10 nm mean logged {s['mean_logged_ms']} ms sim {s['mean_simulated_ms']} ms "
              f"({None if s['mean_rel_diff'] is None else round(100 * s['mean_rel_diff'], 2)} %, {s['settled_both']}/{s['moves']} moves)",
              flush=True)
    out = {"command": "python benchmarks/validate_targets.py " + " ".join(sys.argv[1:]), "moves": args.moves, "dwell_s": args.dwell,
           "seed": args.seed, "host": platform.node(), "truths": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
