"""`niasa log`'s 20-move logs through the default identify, against the truth (issue 21).

    .venv/bin/python benchmarks/logsim_identify.py [--seeds 6] [--out benchmarks/results/logsim_identify.json]

Each seed's ``simulate_log(20, seed)`` (the defaults: σ 8 N/µm, F_C 0.62 N, m 1.8 kg, 61 pm encoder,
NIASA, feedforward mass +10 %) is identified twice: as logged (61 pm counts) and with the same
simulation's true position logged at 1 pm (the encoder's share of the error: the dynamics are the
same samples), and once more as logged with ``drive="smooth_play"`` (a one-count play operator on the
smoothed drive: the count chatter does not reverse the model).  Extra rows: seed 0 with an exact feedforward mass, seed 0 with the position rounded
to float32 (what a float32 simulation logs), and the PID controller on seeds 0 and 1, beside the
independent simulator (``tests/independent_sim.py``) with the same PID, feedforward and moves.  Each row counts
the encoder-count reversals while the command stands still (the dwells' limit cycle).
"""

from __future__ import annotations

import argparse
import datetime
import os
import sys
import tempfile
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")
HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))

import numpy as np  # noqa: E402

TRUTH = {"sigma": 8e6, "f_c": 0.62}
Q = 61e-12


def dwell_reversals(position: np.ndarray, command: np.ndarray, q: float = Q) -> int:
    """Reversals of the encoder count while the command stands still."""
    d = np.diff(np.round(position / q).astype(np.int64))
    keep = (d != 0) & (np.diff(command) == 0)
    s = np.sign(d[keep])
    return int(np.sum(s[1:] != s[:-1]))


def independent_pid(seed: int) -> dict:
    """``tests/independent_sim.py`` with logsim's PID (k_P, k_D of the study defaults, k_I =
    ``config.auto_ki``), feedforward mass, encoder and seed-``seed`` moves (``logsim.move_schedule``)."""
    sys.path.insert(0, os.path.join(HERE, "..", "tests"))
    import independent_sim as S

    from niasa_jax.config import auto_ki
    from niasa_jax.config.study import ControllerSection
    from niasa_jax.studies.logsim import move_schedule

    c, mass, x0, dwell = ControllerSection(), 1.8, 0.05, 0.2
    moves = move_schedule(20, np.random.default_rng(seed), distance=5e-3, min_distance=1e-6, duration=0.154, dwell_s=dwell,
                          travel=0.1, servo_period=1 / 8000.0, x0=x0)
    rows = [(t, x - x0, dist, T) for t, x, dist, T in moves]
    sched = S._schedule(rows, rows[-1][0] + rows[-1][3] + dwell)
    truth = S.Truth(kp=c.kp_N_per_m, kd=c.kd_Ns_per_m, ki=auto_ki(c.kp_N_per_m, c.kd_Ns_per_m, mass), ff_mass=1.1 * mass,
                    substeps=32, encoder=Q, x0=x0)
    res = S.simulate(truth, sched, seed)
    return {"t": res["t"], "position": res["position"], "force": res["force"], "command": res["command"],
            "true_position": res["true_position"], "metadata": res["metadata"]}


def run(label: str, seed: int, sim: dict, position: np.ndarray, q: float, tmp: str, **identify_kw) -> dict:
    from identification import identify
    from identification.mcap import write_log

    md = {k: dict(v) for k, v in sim["metadata"].items()}
    md["stage"]["encoder_resolution_m"] = str(q)
    path = os.path.join(tmp, f"{label}-{seed}.mcap".replace(" ", "_"))
    write_log(path, sim["t"], position, sim["force"], sim["command"], metadata=md)
    t0 = time.perf_counter()
    r = identify(path, **identify_kw)
    row = {"log": label, "seed": seed, "encoder_m": q, "identify": identify_kw, "samples": int(sim["t"].size), "seconds": time.perf_counter() - t0,
           "usable": bool(r.nominal["usable"]), "reason": r.nominal["reason"][:300],
           "dwell_count_reversals": dwell_reversals(sim["position"], sim["command"])}
    for k, tv in TRUTH.items():
        e = r.parameters[k]
        lo, hi = e["ci95"] if e["ci95"] else (None, None)
        row[k] = {"value": e["value"], "error": e["value"] / tv - 1.0, "ci95": e["ci95"], "identified": e["identified"],
                  "covers": None if lo is None else bool(lo <= tv <= hi)}
    print(f"{label:44s} seed {seed}: sigma {row['sigma']['error']:+.2%} F_C {row['f_c']['error']:+.2%} usable {row['usable']} "
          f"dwell reversals {row['dwell_count_reversals']} ({row['seconds']:.0f} s)", flush=True)
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=6)
    ap.add_argument("--out", default=os.path.join(HERE, "results", "logsim_identify.json"))
    args = ap.parse_args(argv)
    from niasa_jax.io_utils import write_json_atomic
    from niasa_jax.runtime import configure
    from niasa_jax.studies.logsim import simulate_log

    configure()
    rows = []
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(args.seeds):
            d = simulate_log(20, seed)
            rows.append(run("niasa log (61 pm)", seed, d, d["position"], Q, tmp))
            rows.append(run("same simulation logged at 1 pm", seed, d, 1e-12 * np.round(d["true_position"] / 1e-12), 1e-12, tmp))
            rows.append(run("niasa log (61 pm), --drive smooth_play", seed, d, d["position"], Q, tmp, drive="smooth_play"))
        d = simulate_log(20, 0, mass_error=0.0)
        rows.append(run("exact feedforward mass (61 pm)", 0, d, d["position"], Q, tmp))
        rows.append(run("exact feedforward mass, --drive smooth_play", 0, d, d["position"], Q, tmp, drive="smooth_play"))
        rows.append(run("exact feedforward mass, at 1 pm", 0, d, 1e-12 * np.round(d["true_position"] / 1e-12), 1e-12, tmp))
        d = simulate_log(20, 0)
        rows.append(run("position rounded to float32", 0, d, d["position"].astype(np.float32).astype(np.float64), Q, tmp))
        for seed in (0, 1):
            d = simulate_log(20, seed, controller="pid")
            rows.append(run("PID controller (61 pm)", seed, d, d["position"], Q, tmp))
            d = independent_pid(seed)
            rows.append(run("independent simulator, the same PID and moves", seed, d, d["position"], Q, tmp))
    doc = {"rows": rows, "truth": TRUTH, "seconds": time.perf_counter() - t0, "cpu_count": os.cpu_count(),
           "load_average": list(os.getloadavg()), "date": datetime.date.today().isoformat()}
    write_json_atomic(args.out, doc)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
