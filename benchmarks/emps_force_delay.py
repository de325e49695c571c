"""EMPS: which force timing do the data prefer?  The published M, Fv, Fc against a fitted delay.

    .venv/bin/python benchmarks/emps_force_delay.py [--out benchmarks/results/emps_force_delay.json]

The EMPS force is a drive command computed at t_k; ``zoh`` (the identifier's default) models it as
held over [t_k, t_k+1), ``sampled`` (the published pipeline's assumption) as acting at t_k.  Here
the logged force is delayed by d samples (linear interpolation) and fitted as a sampled force for
d = 0 … 1.5, beside the ``zoh`` model itself, with the identifier's fit (``fit_logs``, 150 Hz
cutoff, all five parameters): the rms force residual says which timing the data prefer, and the
columns what each does to M, Fv and Fc against the published values (``data/README.md``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

os.environ.setdefault("JAX_PLATFORMS", "cpu")
HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from identification.fit import FitOptions, fit_logs  # noqa: E402
from identification.mcap import encoder_quantum, load_log  # noqa: E402
from identification.inverse_dynamics import prepare  # noqa: E402
from niasa_jax.io_utils import write_json_atomic  # noqa: E402

PUBLISHED = {"mass": 95.1089, "viscous": 203.5034, "f_c": 20.3935}  # data/README.md (LS, sgn model)
DELAYS = (0.0, 0.25, 0.5, 0.75, 1.0, 1.5)


def delayed(u: np.ndarray, d: float) -> np.ndarray:
    """u delayed by d samples, linearly interpolated (the first samples repeat u[0])."""
    k, f = int(np.floor(d)), d - np.floor(d)
    src = np.arange(u.size) - k
    return (1.0 - f) * u[np.clip(src, 0, u.size - 1)] + f * u[np.clip(src - 1, 0, u.size - 1)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", default=os.path.join(HERE, "..", "data", "emps.mcap"))
    ap.add_argument("--out", default=os.path.join(HERE, "results", "emps_force_delay.json"))
    args = ap.parse_args(argv)
    log = load_log(args.log)
    q = encoder_quantum(log.position, log.metadata)
    kw = dict(segments=log.segments, sample_rate_hz=log.sample_rate_hz, cutoff_hz=0.15 * log.sample_rate_hz, quantum_m=q,
              command=log.command)
    preps = [prepare(log.t, log.position, delayed(log.force, d), force_timing="sampled", **kw) for d in DELAYS]
    preps.append(prepare(log.t, log.position, log.force, force_timing="zoh", **kw))
    rows = []
    for label, r in zip([f"sampled, delayed {d:g} samples" for d in DELAYS] + ["zoh (held over the period)"], fit_logs(preps, FitOptions())):
        p = r.params
        rows.append({"timing": label, "rms_residual_N": float(np.sqrt(r.mse)), "mass": float(p[2]), "viscous": float(p[3]),
                     "f_c": float(p[1]), "error_vs_published": {k: float(v / PUBLISHED[k] - 1) for k, v in
                                                                (("mass", p[2]), ("viscous", p[3]), ("f_c", p[1]))}})
    # the delay the residual prefers: the vertex of a parabola through the three lowest delayed rows
    dl = rows[:len(DELAYS)]
    i = int(np.argmin([r["rms_residual_N"] for r in dl]))
    i = min(max(i, 1), len(DELAYS) - 2)
    x = np.array(DELAYS[i - 1:i + 2])
    y = np.array([r["rms_residual_N"] for r in dl[i - 1:i + 2]])
    a, b, _ = np.polyfit(x, y, 2)
    best = float(-b / (2 * a)) if a > 0 else float(x[np.argmin(y)])
    print("| force timing | rms residual [N] | M vs published | Fv | Fc |\n|---|---|---|---|---|")
    for r in rows:
        e = r["error_vs_published"]
        print(f"| {r['timing']} | {r['rms_residual_N']:.4f} | {e['mass']:+.2%} | {e['viscous']:+.2%} | {e['f_c']:+.2%} |")
    print(f"\nleast residual at a delay of {best:.2f} samples (parabola through the three lowest)")
    write_json_atomic(args.out, json.loads(json.dumps({"rows": rows, "best_delay_samples": best, "published": PUBLISHED}, default=float)))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
