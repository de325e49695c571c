"""Identification speed: a 1,000,000-sample log through ``identification.identify``, against scipy.

    .venv/bin/python benchmarks/identify_speed.py [--samples 1000000] [--out benchmarks/results/identify_speed.json]

simulates a log (``simulate_log``, 8 kHz, 61 pm encoder, 0.01 N force noise, σ = 8 N/µm,
F_C = 0.62 N, m = 1.8 kg), writes it as MCAP, then times in the same process

* ``identification.identify`` with its defaults (load, prepare, the fit and its second-cutoff copy
  batched, intervals, checks; compile and run seconds apart) — the target is < 30 s on 2 cores;
* ``identification.fit.fit_logs`` alone, 3 starts vmapped, jitted: Levenberg–Marquardt (the
  default) and optax Adam + L-BFGS (``--optimizer adam_lbfgs``);
* ``scipy.optimize.least_squares`` (TRF) on the same residual vector, once with the exact JAX
  Jacobian (``jax.jacfwd``, jitted) and once with scipy's 2-point finite differences,

and prints a table of time and result.  The accuracy study is ``benchmarks/identify_accuracy.py``.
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
from identification.inverse_dynamics import PARAM_NAMES, residuals  # noqa: E402
from niasa_jax.io_utils import write_json_atomic  # noqa: E402
from niasa_jax.studies.logsim import simulate_log  # noqa: E402

TRUTH = {"sigma": 8e6, "f_c": 0.62, "mass": 1.8, "viscous": 0.0, "offset": 0.0}


def sim_log(path: str, n_samples: int, **kw) -> None:
    """Simulate a log of at least ``n_samples`` samples (moves are added until it is long enough),
    cut it to ``n_samples`` and write it as MCAP."""
    from identification.mcap import write_log

    moves = max(20, int(n_samples / 8000 / 0.2) + 10)
    d = simulate_log(moves, 1, **kw)
    sl = slice(0, n_samples)
    write_log(path, d["t"][sl], d["position"][sl], d["force"][sl], d["command"][sl], metadata=d["metadata"])


def speed(args) -> dict:
    import tempfile

    from identification import identify

    t0 = time.perf_counter()
    tmp = tempfile.mkdtemp()
    path = os.path.join(tmp, "speed.mcap")
    sim_log(path, args.samples, sigma=TRUTH["sigma"], f_c=TRUTH["f_c"], mass=TRUTH["mass"], force_noise_std=0.01)
    t_sim = time.perf_counter() - t0
    print(f"log: {args.samples} samples ({args.samples / 8000:.1f} s at 8 kHz), simulated and written in {t_sim:.1f} s")
    rows = []
    t0 = time.perf_counter()
    result = identify(path)
    sec = time.perf_counter() - t0
    doc = result.document
    rows.append({"method": "identification.identify (defaults: load + prepare + fits (drive cutoff chosen; probes at x4/3, x3/4) + intervals + checks)", "seconds": sec,
                 "compile_seconds": doc["compile_seconds"], "run_seconds": doc["run_seconds"], "params": result.params[0].tolist(),
                 "relative_error": result.fit["relative_error"], "iterations": result.fit["iterations"], "evaluations": None,
                 "converged": result.fit["converged"]})
    prep = result.prepared[0]
    n = prep.position.size
    opts = FitOptions(starts=args.starts)
    for optimizer, label in (("lm", "Levenberg-Marquardt, the default"), ("adam_lbfgs", "optax Adam + L-BFGS")):
        t0 = time.perf_counter()
        (res,) = fit_logs([prep], FitOptions(starts=args.starts, optimizer=optimizer))
        rows.append({"method": f"fit_logs alone ({label}, {opts.starts} starts, incl. compile)", "seconds": time.perf_counter() - t0,
                     "compile_seconds": res.compile_seconds, "params": res.params.tolist(), "relative_error": math.sqrt(res.objective),
                     "iterations": res.iterations, "evaluations": None, "converged": res.converged})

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
    return {"samples": n, "simulate_seconds": t_sim, "truth": TRUTH, "param_order": list(PARAM_NAMES), "rows": rows,
            "target_seconds": 30.0, "cpu_count": os.cpu_count(), "load_average": os.getloadavg(), "jax": jax.__version__}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=1_000_000)
    ap.add_argument("--starts", type=int, default=3)
    ap.add_argument("--out", default=None, help="JSON (default benchmarks/results/identify_speed.json)")
    args = ap.parse_args(argv)
    here = os.path.dirname(os.path.abspath(__file__))
    res = speed(args)
    path = args.out or os.path.join(here, "results", "identify_speed.json")
    write_json_atomic(path, json.loads(json.dumps(res, default=float)))
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
