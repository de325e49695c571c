"""Identification benchmarks: fit speed on a 1,000,000-sample log against scipy, and accuracy.

Speed (default)::

    .venv/bin/python benchmarks/identify_speed.py [--samples 1000000] [--out benchmarks/results/identify_speed.json]

simulates a log (``simulate_log``, 8 kHz, 61 pm encoder, 0.01 N force noise, σ = 8 N/µm,
F_C = 0.62 N, m = 1.8 kg), prepares it once, then fits the same loss (all five parameters, same
parameter map and initial guess) with

* ``identification.fit.fit_logs`` (Adam + L-BFGS, 3 starts vmapped, jitted; compile time included),
* ``scipy.optimize.least_squares`` (TRF) on the same residual vector, once with the exact JAX
  Jacobian (``jax.jacfwd``, jitted) and once with scipy's 2-point finite differences,

and prints a table of time and result.  ``--accuracy`` instead runs the accuracy study of
``docs/identification.md`` (σ ∈ {4, 8, 16} N/µm, a Maxwell-slip plant, a log of large moves only,
the Dahl-drive and cutoff alternatives) and writes ``benchmarks/results/identify_accuracy.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")
sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from identification.fit import FitOptions, fit_logs, initial_guess, start_points, to_params  # noqa: E402
from identification.model import PARAM_NAMES, prepare, residuals  # noqa: E402
from identification.report import analyse  # noqa: E402
from niasa_jax.io_utils import write_json_atomic  # noqa: E402
from niasa_jax.logsim import simulate_log  # noqa: E402

TRUTH = {"sigma": 8e6, "f_c": 0.62, "mass": 1.8, "viscous": 0.0, "offset": 0.0}


def sim_prep(n_samples: int | None = None, *, moves: int = 20, seed: int = 0, drive: str = "smooth", cutoff_frac: float = 0.1, **kw):
    """Simulate a log and prepare it; ``n_samples`` truncates (moves are added until it is long enough)."""
    if n_samples:
        moves = max(moves, int(n_samples / 8000 / 0.2) + 10)
    d = simulate_log(moves, seed, **kw)
    sl = slice(0, n_samples) if n_samples else slice(None)
    q = kw.get("encoder_resolution", 61e-12)
    fs = kw.get("servo_rate", 8000.0)
    return prepare(d["t"][sl], d["position"][sl], d["force"][sl], quantum_m=q, sample_rate_hz=fs,
                   cutoff_hz=cutoff_frac * fs, drive=drive), d


def speed(args) -> dict:
    t0 = time.perf_counter()
    prep, d = sim_prep(args.samples, seed=1, sigma=TRUTH["sigma"], f_c=TRUTH["f_c"], mass=TRUTH["mass"], force_noise_std=0.01)
    t_prep = time.perf_counter() - t0
    n = prep.position.size
    print(f"log: {n} samples ({n / 8000:.1f} s at 8 kHz), simulated and prepared in {t_prep:.1f} s")
    opts = FitOptions(starts=args.starts)
    rows = []

    t0 = time.perf_counter()
    (res,) = fit_logs([prep], opts)
    rows.append({"method": f"niasa fit_logs (Adam+L-BFGS, {opts.starts} starts, incl. compile)", "seconds": time.perf_counter() - t0,
                 "params": res.params.tolist(), "relative_error": math.sqrt(res.objective), "iterations": res.iterations,
                 "evaluations": None, "converged": res.converged})

    # scipy on the same residuals, same parameter map, from the same initial guess (start 0)
    from scipy.optimize import least_squares

    p0, scale, _ = initial_guess(prep, opts)
    traj = jax.tree.map(jnp.asarray, prep.traj)
    sc = jax.tree.map(jnp.asarray, scale)
    mask, fixed = jnp.asarray(opts.fit_mask()), jnp.asarray(opts.fixed_values())
    norm = math.sqrt(float(scale.loss_scale) * float(prep.traj.weight.sum()))

    def r_theta(th):
        return residuals(to_params(th, sc, mask, fixed), traj) / norm  # sum of squares = objective

    r_j = jax.jit(r_theta)
    jac_j = jax.jit(jax.jacfwd(r_theta))
    th0 = start_points(1, opts.fit_mask())[0]
    for label, jac in (("scipy least_squares TRF, JAX jacfwd Jacobian", lambda th: np.asarray(jac_j(jnp.asarray(th)))),
                       ("scipy least_squares TRF, 2-point finite differences", "2-point")):
        t0 = time.perf_counter()
        sol = least_squares(lambda th: np.asarray(r_j(jnp.asarray(th))), th0, jac=jac, method="trf", x_scale=1.0,
                            ftol=1e-12, xtol=1e-12, gtol=1e-12, max_nfev=200)
        sec = time.perf_counter() - t0
        p = np.asarray(jnp.stack(to_params(jnp.asarray(sol.x), sc, mask, fixed)))
        rows.append({"method": label, "seconds": sec, "params": p.tolist(), "relative_error": math.sqrt(2 * sol.cost),
                     "iterations": None, "evaluations": int(sol.nfev), "converged": bool(sol.success), "status": sol.message})

    print(f"\n{'method':<62}{'time [s]':>9}{'sigma [N/um]':>13}{'F_C [N]':>10}{'m [kg]':>9}{'b [Ns/m]':>10}{'offset [N]':>12}{'rel.err':>9}")
    print(f"{'truth':<62}{'':>9}{TRUTH['sigma'] / 1e6:13.4f}{TRUTH['f_c']:10.4f}{TRUTH['mass']:9.4f}{TRUTH['viscous']:10.4f}{TRUTH['offset']:12.5f}")
    for r in rows:
        p = r["params"]
        print(f"{r['method']:<62}{r['seconds']:9.1f}{p[0] / 1e6:13.4f}{p[1]:10.4f}{p[2]:9.4f}{p[3]:10.4f}{p[4]:12.5f}{r['relative_error']:9.4%}")
    return {"samples": n, "prepare_seconds": t_prep, "truth": TRUTH, "param_order": list(PARAM_NAMES), "rows": rows,
            "cpu_count": os.cpu_count(), "jax": jax.__version__}


def _row(label, truth, prep, res, opts):
    a = analyse(prep, res, opts)["parameters"]
    out = {"case": label, "truth": truth, "relative_error": math.sqrt(res.objective), "converged": res.converged, "iterations": res.iterations}
    for n, key in (("sigma", "sigma"), ("f_c", "f_c"), ("mass", "mass"), ("viscous", "viscous"), ("offset", "force_offset")):
        e = a[key]
        out[n] = {"value": e["value"], "ci95": e["ci95"], "identified": e["identified"], "reason": e.get("reason"),
                  "error": (e["value"] / truth[n] - 1.0) if truth.get(n) else None}
    out["sigma_excitation"] = a["sigma"].get("excitation")
    return out


def accuracy(args) -> dict:
    opts = FitOptions()
    out: dict = {"cases": [], "drive": [], "cutoff": []}
    sigmas = (4e6, 8e6, 16e6)
    common = dict(f_c=0.62, mass=1.8, force_noise_std=0.01, force_offset=0.05, viscous=0.0)

    def batch(label_fn, truths, preps):
        res = fit_logs(preps, opts)
        return [_row(label_fn(i), truths[i], p, r, opts) for i, (p, r) in enumerate(zip(preps, res))]

    # 1. Dahl plants, sigma 4/8/16 N/um (one batched fit)
    preps, truths = [], []
    for i, s in enumerate(sigmas):
        prep, _ = sim_prep(moves=20, seed=10 + i, sigma=s, **common)
        preps.append(prep)
        truths.append({"sigma": s, "f_c": 0.62, "mass": 1.8, "viscous": 0.0, "offset": 0.05})
    out["cases"] += batch(lambda i: f"dahl sigma={sigmas[i] / 1e6:g} N/um", truths, preps)
    # 2. another F_C and mass, with viscous friction
    prep, _ = sim_prep(moves=20, seed=20, sigma=6e6, f_c=1.0, mass=1.5, viscous=5.0, force_noise_std=0.01, force_offset=-0.1)
    out["cases"] += batch(lambda i: "dahl sigma=6 N/um, F_C=1 N, m=1.5 kg, b=5 N s/m",
                          [{"sigma": 6e6, "f_c": 1.0, "mass": 1.5, "viscous": 5.0, "offset": -0.1}], [prep])
    # 3. Maxwell-slip plant (model mismatch) and large moves only (sigma must not be identified)
    prep_ms, _ = sim_prep(moves=20, seed=30, sigma=8e6, friction="maxwell_slip", **common)
    prep_big, _ = sim_prep(moves=4, seed=31, sigma=8e6, min_distance=5e-3, distance=5e-3, mass_error=0.0, **common)
    out["cases"] += batch(lambda i: ["maxwell_slip plant (sigma, F_C of the Dahl-like fit)", "four 5 mm moves only"][i],
                          [{"sigma": 8e6, "f_c": 0.62, "mass": 1.8, "viscous": 0.0, "offset": 0.05}] * 2, [prep_ms, prep_big])
    # 4. Dahl drive alternatives and cutoff alternatives on the three sigma truths
    for drive in ("smooth", "play", "smooth_play", "raw"):
        preps = [sim_prep(moves=20, seed=10 + i, sigma=s, drive=drive, **common)[0] for i, s in enumerate(sigmas)]
        for r in batch(lambda i: f"drive={drive} sigma={sigmas[i] / 1e6:g}", truths, preps):
            out["drive"].append({"drive": drive, "case": r["case"], "sigma_error": r["sigma"]["error"], "f_c_error": r["f_c"]["error"],
                                 "mass_error": r["mass"]["error"], "relative_error": r["relative_error"]})
    for frac in (0.03, 0.1, 0.3):
        preps = [sim_prep(moves=20, seed=10 + i, sigma=s, cutoff_frac=frac, **common)[0] for i, s in enumerate(sigmas)]
        for r in batch(lambda i: f"cutoff={frac:g} fs sigma={sigmas[i] / 1e6:g}", truths, preps):
            out["cutoff"].append({"cutoff_fraction_of_fs": frac, "case": r["case"], "sigma_error": r["sigma"]["error"],
                                  "f_c_error": r["f_c"]["error"], "mass_error": r["mass"]["error"], "relative_error": r["relative_error"]})

    print(f"\n{'case':<52}{'sigma fit [N/um]':>17}{'err':>8}{'ident':>6}{'F_C fit':>9}{'err':>8}{'m fit':>8}{'err':>8}{'offset':>9}{'rel.err':>9}")
    for c in out["cases"]:
        s, f, m = c["sigma"], c["f_c"], c["mass"]
        ci = s["ci95"] or [math.nan, math.nan]
        print(f"{c['case']:<52}{s['value'] / 1e6:7.3f} [{ci[0] / 1e6:.2f},{ci[1] / 1e6:.2f}]{s['error']:+8.2%}{'yes' if s['identified'] else 'NO':>6}"
              f"{f['value']:9.4f}{f['error']:+8.2%}{m['value']:8.4f}{m['error']:+8.2%}{c['offset']['value']:9.4f}{c['relative_error']:9.3%}")
    for key in ("drive", "cutoff"):
        print(f"\n{key:<30}{'sigma err':>10}{'F_C err':>10}{'m err':>10}{'rel.err':>10}")
        for r in out[key]:
            print(f"{r['case']:<30}{r['sigma_error']:+10.2%}{r['f_c_error']:+10.2%}{r['mass_error']:+10.2%}{r['relative_error']:10.3%}")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=1_000_000)
    ap.add_argument("--starts", type=int, default=3)
    ap.add_argument("--accuracy", action="store_true", help="run the accuracy study instead of the speed comparison")
    ap.add_argument("--out", default=None, help="JSON (default benchmarks/results/identify_speed.json or identify_accuracy.json)")
    args = ap.parse_args(argv)
    here = os.path.dirname(os.path.abspath(__file__))
    if args.accuracy:
        res = accuracy(args)
        path = args.out or os.path.join(here, "results", "identify_accuracy.json")
    else:
        res = speed(args)
        path = args.out or os.path.join(here, "results", "identify_speed.json")
    write_json_atomic(path, json.loads(json.dumps(res, default=float)))
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
