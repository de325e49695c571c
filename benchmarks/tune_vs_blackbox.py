"""Gradient tuning (``niasa tune``) against a derivative-free baseline (CMA-ES) at equal simulation budget.

Both tune NIASA's τ_d, σ̂, F̂_C (log-parameters, from the paper's 10 ms, 4 N/µm, 0.6 N) for the
mean settling time to one tolerance over the fleet, on the same training sample (seed ``--seed``,
``--trials`` trials):

- **gradient**: ``niasa tune``'s descent (:func:`niasa_jax.tune.descend`): Adam on the soft
  last-exit surrogate, gradients by forward-mode AD through the batched simulator, each step
  checked with the exact metric (ringing/unsettled refused); one iteration simulates the training
  sample once with 3 tangents plus one or more exact checks, all counted;
- **CMA-ES** (the ``cma`` package, ``pip install -e '.[bench]'``): the exact mean settling time of
  the real (quantised) loop on the training sample, a setting that rings or leaves a trial
  unsettled scored as the whole record (infeasible); each generation simulated in one batch.

Budget = simulated trial-steps (trials × servo periods), also wall seconds.  At checkpoints each
method's best feasible setting so far (by its exact training mean) is evaluated on a
hold-out sample of another seed (``--holdout-trials``, exact metric, quantised loop), all in one
batch.  Prints a table, writes ``benchmarks/results/tune_vs_blackbox.json`` and the figure
``docs/figures/tune_vs_blackbox.png``.

    python benchmarks/tune_vs_blackbox.py                       # ±10 nm, 256 trials, 40 iterations, CMA-ES at 5x
    python benchmarks/tune_vs_blackbox.py --tolerance-nm 3
    python benchmarks/tune_vs_blackbox.py --surrogate           # also: which surrogate, measured (τ_d sweep)

``--surrogate`` sweeps τ_d on the training sample and compares the exact mean (quantised loop and
ideal encoder), the soft last-exit time for three band shoulders, and the time-weighted error
(ITAE): rank correlation with the exact mean and where each is minimal; and the size of the
straight-through gradient through the quantised loop against the ideal-encoder gradient.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _spearman(a, b):
    import numpy as np

    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


def surrogate_study(cfg, seed, trials, tol_m, n_taus=10):
    """τ_d sweep: exact means vs surrogates; straight-through vs ideal-encoder gradient size."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from niasa_jax.studies import tune as T
    from niasa_jax.engine.batch import local_mesh, build_study, make_trial
    from niasa_jax.engine.simulate import simulate

    base = T.controller_values(cfg)
    taus = np.geomspace(3e-3, 25e-3, n_taus)
    settings = [{**base, "tau_d": float(t)} for t in taus]
    exact_q = [c["penalised_ms"] for c in T.exact_check(cfg, "niasa", settings, seed, trials, tol_m, 10**9)]
    ideal_cfg = T.with_controller(cfg, {})
    ideal_cfg["stage"]["encoder_resolution_m"] = 0.0
    exact_0 = [c["penalised_ms"] for c in T.exact_check(ideal_cfg, "niasa", settings, seed, trials, tol_m, 10**9)]
    study, dyn = build_study(cfg, "niasa")
    mesh = local_mesh(None)
    idx = jax.device_put(jnp.arange(trials, dtype=jnp.uint32),
                         jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("trials")))
    rows = {"exact_quantised_ms": exact_q, "exact_ideal_encoder_ms": exact_0}
    for w in (0.1, 0.25, 0.5):
        fn = T.value_and_grad_fn(T.Objective(study, ("tau_d",)), mesh)
        rows[f"soft_w{w:g}_ms"] = [float(fn(jnp.log(jnp.asarray([t])), idx, jnp.asarray(seed, jnp.uint32), dyn,
                                           jnp.asarray(tol_m), jnp.asarray(w))[0]) * 1e3 for t in taus]
    config = study.sim_config()

    @jax.jit
    def itae(tau):
        def one(i):
            p, _ = make_trial(study, jnp.asarray(seed, jnp.uint32), i, dyn)
            p = T._set_controller(study, p, {"tau_d": tau})
            _, tr = simulate(config, p, jnp.asarray([tol_m]), trace=True)
            after = tr.t >= p.duration
            return p.servo_period * jnp.sum(jnp.where(after, (tr.t - p.duration) * jnp.abs(tr.reference - tr.measurement), 0.0))
        return jnp.mean(jax.vmap(one)(jnp.arange(trials, dtype=jnp.uint32)))

    rows["itae_s2_m"] = [float(itae(jnp.asarray(t))) for t in taus]  # ∫ (t − T)|e| dt after the profile
    ref = np.asarray(exact_q)
    table = {k: {"values": v, "spearman_vs_exact": _spearman(np.asarray(v), ref),
                 "argmin_tau_ms": float(taus[int(np.argmin(v))]) * 1e3} for k, v in rows.items()}
    # Gradient size: straight-through on the quantised loop vs the ideal encoder, at the paper's point.
    theta = jnp.log(jnp.asarray([base["tau_d"], base["sigma_hat"], base["f_c_hat"]]))
    grads = {}
    for enc in ("ideal", "straight_through"):
        fn = T.value_and_grad_fn(T.Objective(study, T.NIASA_PARAMS, encoder=enc), mesh)
        g = np.asarray(fn(theta, idx, jnp.asarray(seed, jnp.uint32), dyn, jnp.asarray(tol_m), jnp.asarray(T.DEFAULT_WIDTH))[1])
        grads[enc] = g.tolist()
    # Why not straight-through: the tangent of the position, d x/d log τ_d, along the record.
    from dataclasses import replace

    tangents = {}
    for enc in ("ideal", "straight_through"):
        cfg_sim = replace(config, straight_through=enc == "straight_through")

        def position(logtau, i, cfg_sim=cfg_sim, enc=enc):
            p, _ = make_trial(study, jnp.asarray(seed, jnp.uint32), i, dyn)
            p = T._set_controller(study, p, {"tau_d": jnp.exp(logtau)})
            p = T._ideal_encoder(p) if enc == "ideal" else p
            return simulate(cfg_sim, p, jnp.asarray([tol_m]), trace=True)[1].position

        tan = jax.jit(jax.vmap(lambda i: jax.jvp(lambda l: position(l, i), (jnp.log(base["tau_d"]),), (1.0,))[1]))(
            jnp.arange(8, dtype=jnp.uint32))
        tangents[enc] = np.max(np.abs(np.asarray(tan)[:, -1000:]), axis=1).tolist()  # last 1000 samples, per trial
    return {"tau_d_ms": (taus * 1e3).tolist(), "rows": table, "gradient_at_paper_point": grads,
            "position_tangent_end_m": tangents}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tolerance-nm", type=float, default=10.0)
    ap.add_argument("--trials", type=int, default=256, help="training trials (both methods)")
    ap.add_argument("--iterations", type=int, default=40, help="gradient iterations")
    ap.add_argument("--lr", type=float, default=0.08)
    ap.add_argument("--budget-factor", type=float, default=5.0, help="CMA-ES budget / gradient budget (trial-steps)")
    ap.add_argument("--popsize", type=int, default=8, help="CMA-ES population")
    ap.add_argument("--sigma0", type=float, default=0.3, help="CMA-ES initial step in log-parameters")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--holdout-trials", type=int, default=2000)
    ap.add_argument("--config", type=Path, default=None, help="TOML study file (default: the paper's study)")
    ap.add_argument("--gains", action="store_true", help="tune k_P and k_D too (5 parameters)")
    ap.add_argument("--surrogate", action="store_true", help="also run the surrogate study (τ_d sweep)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/tune_vs_blackbox.json")
    ap.add_argument("--figure", type=Path, default=ROOT / "docs/figures/tune_vs_blackbox.png")
    args = ap.parse_args()

    n_dev = len(os.sched_getaffinity(0))
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={n_dev}").strip()
    import jax

    jax.config.update("jax_enable_x64", True)
    sys.path.insert(0, str(ROOT))
    try:
        import cma
    except ModuleNotFoundError:
        print("this benchmark needs the bench extra: pip install -e '.[bench]'", file=sys.stderr)
        return 2
    import numpy as np

    from niasa_jax.studies import tune as T
    from niasa_jax.config import load_config
    from niasa_jax.io_utils import write_json_atomic

    cfg = load_config(args.config)
    tol_m = args.tolerance_nm * 1e-9
    n_steps = int(round(cfg["sim"]["record_s"] * cfg["sim"]["servo_rate_hz"]))
    names = T.NIASA_PARAMS + (T.GAIN_PARAMS if args.gains else ())
    start = T.controller_values(cfg)
    per_eval = args.trials * n_steps  # trial-steps of one simulation of the training sample
    load0 = os.getloadavg()

    # 1. gradient: niasa tune's descent, feasibility checks included in its budget
    def check(values):
        return T.exact_check(cfg, "niasa", [{**start, **values}], args.seed, args.trials, tol_m, T.DEFAULT_MAX_REVERSALS)[0]

    run = T.descend(cfg, "niasa", names, tol_m=tol_m, seed=args.seed, trials=args.trials, iterations=args.iterations,
                    lr=args.lr, width=T.DEFAULT_WIDTH, check=check)
    grad_s = run["seconds"]
    grad_pts, best_j = [], 0
    for k, h in enumerate(run["history"]):  # the best checked iterate so far, as niasa tune would return it
        if h["exact"]["mean_ms"] < run["history"][best_j]["exact"]["mean_ms"]:
            best_j = k
        if k in {0, 1, 2, 3, 5, 7, 10, 15, 20, 30, args.iterations}:
            grad_pts.append({"method": "gradient", "iteration": k, "trial_steps": h["trial_steps"], "seconds": h["elapsed_s"],
                             "values": run["history"][best_j]["values"], "train_ms": run["history"][best_j]["exact"]["mean_ms"]})

    # 2. CMA-ES on the exact metric, same training sample, budget_factor x the gradient budget; a
    # setting that rings or leaves a trial unsettled scores as if no trial settled (infeasible)
    budget = args.budget_factor * run["trial_steps"]
    rest_ms = (cfg["sim"]["record_s"] - cfg["move"]["duration_s"]) * 1e3
    es = cma.CMAEvolutionStrategy(np.log([start[n] for n in names]).tolist(), args.sigma0,
                                  {"popsize": args.popsize, "seed": args.seed + 1, "verbose": -9})
    spent, best, best_f, cma_pts, t0 = 0, None, np.inf, [], time.perf_counter()
    while spent < budget:
        xs = es.ask()
        settings = [{**start, **dict(zip(names, np.exp(x).tolist()))} for x in xs]
        cs = T.exact_check(cfg, "niasa", settings, args.seed, args.trials, tol_m, T.DEFAULT_MAX_REVERSALS)
        fs = [c["mean_ms"] if c["ok"] else rest_ms for c in cs]
        es.tell(xs, fs)
        spent += len(xs) * per_eval
        k = int(np.argmin(fs))
        if cs[k]["ok"] and fs[k] < best_f:
            best_f, best = fs[k], {n: settings[k][n] for n in names}
        if best is not None:
            cma_pts.append({"method": "cma-es", "generation": len(cma_pts), "trial_steps": spent,
                            "seconds": time.perf_counter() - t0, "values": dict(best), "train_ms": best_f})
    cma_s = time.perf_counter() - t0

    # 3. hold-out: every checkpoint's setting (and the paper's) on another seed, one batch
    h_seed = T.holdout_seed_for(args.seed, None)
    pts = grad_pts + cma_pts
    checks = T.exact_check(cfg, "niasa", [start] + [{**start, **p["values"]} for p in pts], h_seed,
                           args.holdout_trials, tol_m, T.DEFAULT_MAX_REVERSALS)
    paper = checks[0]
    for p, c in zip(pts, checks[1:]):
        p["holdout_ms"], p["holdout_unsettled"], p["holdout_ringing"] = c["penalised_ms"], c["unsettled"], c["ringing"]

    # Verdict: the gradient's best hold-out mean at budget B vs CMA-ES's at 5B.
    g_best = min(p["holdout_ms"] for p in grad_pts)
    g_budget = min(p["trial_steps"] for p in grad_pts if p["holdout_ms"] <= g_best + 1e-12)
    c_at = [p for p in cma_pts if p["trial_steps"] >= args.budget_factor * g_budget]
    verdict = None
    if c_at:
        c = c_at[0]
        verdict = {"gradient_budget": g_budget, "gradient_holdout_ms": g_best, "cma_budget": c["trial_steps"],
                   "cma_holdout_ms": c["holdout_ms"], "gradient_at_least_as_good": g_best <= c["holdout_ms"]}

    print(f"±{args.tolerance_nm:g} nm, {args.trials} training trials (seed {args.seed}), hold-out {args.holdout_trials} "
          f"(seed {h_seed}); paper setting hold-out mean {paper['penalised_ms']:.2f} ms")
    print(f"{'method':>9} | {'budget [M trial-steps]':>22} | {'seconds':>8} | {'hold-out mean [ms]':>18} | setting "
          "(τ_d ms, σ̂ N/µm, F̂_C N" + (", k_P N/µm, k_D N·s/µm)" if args.gains else ")"))
    for p in pts:
        v = p["values"]
        gains = f", {v['kp'] / 1e6:.3f}, {v['kd'] / 1e6:.2e}" if args.gains else ""
        print(f"{p['method']:>9} | {p['trial_steps'] / 1e6:22.1f} | {p['seconds']:8.1f} | {p['holdout_ms']:18.2f} | "
              f"{v['tau_d'] * 1e3:.2f}, {v['sigma_hat'] / 1e6:.2f}, {v['f_c_hat']:.3f}{gains}")
    if verdict:
        print(f"gradient at {verdict['gradient_budget'] / 1e6:.0f} M: {verdict['gradient_holdout_ms']:.2f} ms; CMA-ES at "
              f"{verdict['cma_budget'] / 1e6:.0f} M (>= {args.budget_factor:g}x): {verdict['cma_holdout_ms']:.2f} ms -> "
              f"{'gradient at least as good' if verdict['gradient_at_least_as_good'] else 'CMA-ES better'}")

    result = {"tolerance_nm": args.tolerance_nm, "parameters": list(names), "trials": args.trials, "seed": args.seed, "holdout_seed": h_seed,
              "holdout_trials": args.holdout_trials, "n_steps": n_steps, "paper_holdout_ms": paper["penalised_ms"],
              "gradient": {"iterations": args.iterations, "lr": args.lr, "seconds": grad_s,
                           "gradient_evaluations": run["gradient_evaluations"], "exact_checks": run["exact_checks"]},
              "cma": {"popsize": args.popsize, "sigma0": args.sigma0, "seconds": cma_s, "budget": budget,
                      "trial_steps": spent}, "points": pts, "verdict": verdict,
              "machine": {"host": platform.node(), "devices": jax.local_device_count(), "loadavg_start": load0,
                          "loadavg_end": os.getloadavg()}}
    if args.surrogate:
        result["surrogate"] = sur = surrogate_study(cfg, args.seed, args.trials, tol_m)
        print(f"\nsurrogate study (τ_d sweep {', '.join(f'{t:.1f}' for t in sur['tau_d_ms'])} ms):")
        for k, r in sur["rows"].items():
            print(f"  {k:>24}: Spearman vs exact {r['spearman_vs_exact']:+.3f}, argmin τ_d {r['argmin_tau_ms']:.1f} ms")
        print(f"  gradient at the paper's point: ideal {sur['gradient_at_paper_point']['ideal']}, "
              f"straight-through {sur['gradient_at_paper_point']['straight_through']}")
        for enc, v in sur["position_tangent_end_m"].items():
            print(f"  max |dx/d log τ_d| over the last 1000 samples, trials 0-7, {enc}: "
                  + ", ".join(f"{x:.1e}" for x in v) + " m")
    write_json_atomic(args.out, result)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from niasa_jax.io_utils import savefig_atomic

    fig, ax = plt.subplots(figsize=(6.6, 4.2))
    for method, color in (("gradient", "tab:blue"), ("cma-es", "tab:orange")):
        q = [p for p in pts if p["method"] == method]
        ax.plot([p["trial_steps"] / 1e6 for p in q], [p["holdout_ms"] for p in q], "-o", color=color,
                label="gradient (niasa tune)" if method == "gradient" else "CMA-ES (exact metric)")
    ax.axhline(paper["penalised_ms"], color="0.4", ls="--", lw=1, label="paper's setting")
    ax.set_xscale("log")
    ax.set_xlabel("simulation budget [million trial-steps]")
    ax.set_ylabel(f"hold-out mean settling time to ±{args.tolerance_nm:g} nm [ms]")
    ax.set_title(f"Tuning τ_d, σ̂, F̂_C{', k_P, k_D' if args.gains else ''}: {args.trials} training trials, {args.holdout_trials} hold-out (seed {h_seed})",
                 fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    savefig_atomic(fig, args.figure, dpi=130)
    print(f"wrote {args.out} and {args.figure}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
