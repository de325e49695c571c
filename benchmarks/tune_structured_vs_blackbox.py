"""Gradient vs CMA-ES on a 10-parameter tuning problem with a structural mode, at equal simulation budget (issue 23, item 4).

The loop is ``benchmarks/tune_loop.py``'s with one structural mode from
:mod:`niasa_jax.models.structure` (``--mode-hz`` 800, ``--mode-damping`` 0.02, collocated,
participation 1 at motor and encoder), exact Dahl friction, the engine's encoder — Gaussian
measurement noise ``--noise-nm`` 1 nm rms, then quantisation to ``--encoder-nm`` 1 nm counts
(per-trial phase), differentiated straight-through (``tune_loop.build``) — and 10 parameters:
k_P, k_D, k_I, an output low-pass (2 kHz), one output notch (f 1.5 kHz, ζ_zero, ζ_pole) and
mass/velocity/jerk feedforward.  The start (``START``) is the factory PID with k_D × e^0.4, the
low-pass at 3.3 kHz and the notch on the mode (823 Hz): the factory PID with any output filter
has less than 30° of phase margin on this plant (24° with the filters at 2 kHz / 1.5 kHz), so
that the start is refused; this one keeps 34.5° and 23.7 dB.

**Why the encoder and the noise.**  With an ideal encoder and no noise the search found settings
(all gains several-fold up, feedforward tuned) whose every stage is inside ±10 nm when the profile
ends — a mean of 0 ms that no real stage reaches.  With noise the loop dithers the Dahl contact:
the friction force relaxes towards zero under the micro-motion and the integrator has to follow
it (tens of nm of slow drift for the start), and high gains feed the noise into the stage; the
record is 1.02 s (8160 servo periods) so that nearly every trial of the start settles within it.

**Exact metric.**  Every decision uses the exact training mean with an unsettled trial counted
at the end of the record (``penalised_ms``), for both optimisers; the hold-out reports it and the
number of unsettled trials.

**Accepted settings.**  A setting is accepted only if its loop, linearised at the nominal plant
(the rigid mass and the mode, friction sliding), keeps the margins ``--min-gain-margin-db`` 6 and
``--min-phase-margin-deg`` 30 (:mod:`niasa_jax.studies.margins`, the PID with the low-pass and
the notch as ``PIDLoop.shaping``) — checked on the host before any simulation; a refused setting
is not simulated.

- **gradient**: Adam (``--lr``) on the soft last-exit surrogate, reverse mode through 48-step
  checkpointed segments (``tune_loop.build(..., remat="segment")``); each step's candidate is
  refused by the margins (step halved, up to 3 times; then the momentum is reset and the step
  size halves, stopping below 1/64 of ``--lr``) or evaluated by the next value-and-gradient pass,
  whose exact settle times are the candidate's exact metric.  The kept setting is the accepted
  iterate with the lowest exact training mean.
- **gradient, projected**: the same, but a step the margins refuse is first projected onto the
  tangent of the active margin constraint (the smallest margin over its limit, its gradient in θ
  by central differences of the host-side margins: no simulation), then halved as before.
- **CMA-ES** (``cma``, ``pip install -e '.[bench]'``): on the exact training mean (an unsettled
  trial counted at the end of the record), σ₀ = ``--sigma0`` in θ, default population; a setting
  refused by the margins gets the worst value of the run plus 1 s and costs no simulation.

**Budget** = trial-steps simulated on the training sample: one value-and-gradient pass counts its
trials × steps once, like one forward run (the table also gives wall time: a pass costs several
forward runs, ``benchmarks/tune_gradient_cost.py``).  Hold-out: the best accepted setting so far,
at each budget mark, on ``--holdout-trials`` trials of another seed (not counted).

    python benchmarks/tune_structured_vs_blackbox.py                 # 32 training trials, CMA-ES 240 runs (17 min, 2 shared cores)
    python benchmarks/tune_structured_vs_blackbox.py --trials 16 --cma-evals 60 --holdout-trials 64  # a quick look
"""

from __future__ import annotations

import argparse
import datetime as _dt
import math
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import tune_loop as L  # noqa: E402

N_PARAMS = 10
START = {"kd": 0.4, "lp_f": 0.5, "n1_f": -0.6}  # θ of the start (module docstring)


def margins_of(theta: np.ndarray, names: tuple[str, ...], plant: Any, limits: tuple[float, float]) -> dict[str, Any]:
    """The margin check of a setting (host side, float64)."""
    from niasa_jax.studies import margins as MG

    v = L.controller_values(names, theta)
    filters = []
    if "lp_hz" in v:
        a = float(L.lowpass_alpha(v["lp_hz"]))
        filters.append(((a,), (1.0, a - 1.0)))
    if "n1" in v:
        b, aa = L.notch_coefficients(*v["n1"])
        filters.append((tuple(np.asarray(b).tolist()), (1.0,) + tuple(np.asarray(aa).tolist())))
    loop = MG.PIDLoop(v["kp"], v["ki"], v["kd"], L.TS, shaping=MG.cascade(*filters) if filters else None)
    m = MG.margins(plant, loop, points=2000)
    why = MG.refusal(m, *limits)
    return {"ok": why is None, "refusal": why, **m.summary()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=32, help="training trials (seed --seed)")
    ap.add_argument("--steps", type=int, default=8160, help="servo periods per trial (8 kHz; the move is 1232)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--holdout-seed", type=int, default=1)
    ap.add_argument("--holdout-trials", type=int, default=256)
    ap.add_argument("--cma-evals", type=int, default=240, help="CMA-ES budget in training runs")
    ap.add_argument("--grad-fraction", type=float, default=0.2, help="the gradient's budget as a fraction of CMA-ES's")
    ap.add_argument("--lr", type=float, default=0.05)
    ap.add_argument("--sigma0", type=float, default=0.3)
    ap.add_argument("--mode-hz", type=float, default=800.0)
    ap.add_argument("--mode-damping", type=float, default=0.02)
    ap.add_argument("--tolerance-nm", type=float, default=10.0)
    ap.add_argument("--encoder-nm", type=float, default=1.0, help="encoder quantum [nm] (0: none)")
    ap.add_argument("--noise-nm", type=float, default=1.0, help="measurement noise, standard deviation [nm] (0: none)")
    ap.add_argument("--min-gain-margin-db", type=float, default=6.0)
    ap.add_argument("--min-phase-margin-deg", type=float, default=30.0)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "tune_structured_vs_blackbox.json"))
    args = ap.parse_args(argv)
    if args.steps % 48:
        ap.error("--steps must be a multiple of 48 (the checkpointed segment)")
    if args.seed == args.holdout_seed:
        ap.error("--holdout-seed must differ from --seed")

    import cma
    import jax
    import jax.numpy as jnp

    from niasa_jax.io_utils import write_json_atomic
    from niasa_jax.models import structure as S
    from niasa_jax.studies import margins as MG

    jax.config.update("jax_enable_x64", True)
    t_start = time.perf_counter()
    lay = L.layout(N_PARAMS)
    names = lay.names
    tol = args.tolerance_nm * 1e-9
    mode = L.Mode(args.mode_hz, args.mode_damping)
    plant = MG.discrete_plant(S.StructureConfig(modes=1), S.structure_params(L.MASS, mode_frequency=[mode.frequency_hz],
                              mode_damping=[mode.damping], mode_encoder=[mode.encoder], mode_motor=[mode.motor]), L.TS)
    limits = (args.min_gain_margin_db, args.min_phase_margin_deg)
    k_end = math.ceil(L.DURATION / L.TS - 1e-9)
    rest = (args.steps - k_end) * L.TS
    per_run = args.trials * args.steps

    enc = {"encoder_q": args.encoder_nm * 1e-9, "noise_std": args.noise_nm * 1e-9}
    train = L.build(lay, args.trials, args.steps, tol, mode=mode, seed=args.seed, **enc)
    hold = L.build(lay, args.holdout_trials, args.steps, tol, mode=mode, seed=args.holdout_seed, **enc)
    grad_fn = jax.jit(jax.value_and_grad(lambda th: train(th, "segment"), has_aux=True))
    fwd_fn = jax.jit(lambda th: train(th, "none"))
    hold_fn = jax.jit(lambda th: hold(th, "none"))

    def exact_stats(aux) -> dict[str, Any]:
        st, uns = (np.asarray(a) for a in aux)
        return {"mean_ms": float(np.mean(st)) * 1e3 if not uns.any() else None,
                "penalised_ms": float(np.mean(np.where(uns, rest, st))) * 1e3, "unsettled": int(uns.sum()),
                "inside_at_profile_end": float(np.mean(st == 0.0))}

    def holdout(theta) -> dict[str, Any]:
        _, aux = hold_fn(jnp.asarray(theta))
        return exact_stats(aux)

    theta0 = np.array([START.get(n, 0.0) for n in names])
    m0 = margins_of(theta0, names, plant, limits)
    if not m0["ok"]:
        raise SystemExit(f"the start is refused by the margins: {m0['refusal']}")

    # ---- gradient ----------------------------------------------------------------------------
    import optax

    adam = optax.scale_by_adam()
    grad_budget = int(args.grad_fraction * args.cma_evals) * per_run

    def slack(th: np.ndarray) -> float:
        """The smallest margin over its limit, each in units of its limit (< 0: refused)."""
        m = margins_of(th, names, plant, limits)
        if not m["stable"]:
            return -1.0
        pm = math.inf if m["phase_margin_deg"] is None else m["phase_margin_deg"]
        gm = math.inf if m["gain_margin_db"] is None else m["gain_margin_db"]
        lgm = math.inf if m["lower_gain_margin_db"] is None else -m["lower_gain_margin_db"]
        return min((pm - limits[1]) / limits[1], (gm - limits[0]) / limits[0], (lgm - limits[0]) / limits[0])

    def descend(project: bool) -> dict[str, Any]:
        """Adam on the surrogate; ``project``: a step the margins refuse is first projected onto the
        tangent of the active margin constraint (its gradient in θ by central differences on the
        host, no simulation), then halved as before."""
        theta = jnp.asarray(theta0)
        state = adam.init(theta)
        t0 = time.perf_counter()
        (loss, aux), g = grad_fn(theta)
        spent = per_run
        ex = exact_stats(aux)
        hist = [{"trial_steps": spent, "seconds": time.perf_counter() - t0, "surrogate_ms": float(loss) * 1e3,
                 "exact_ms": ex["penalised_ms"], "unsettled": ex["unsettled"], "theta": np.asarray(theta).tolist(),
                 "margins": m0}]
        best = ex["penalised_ms"]
        step, refused_margin, projections = args.lr, 0, 0
        while spent + per_run <= grad_budget:
            direction, state = adam.update(g, state)
            d = -step * np.asarray(direction)
            th = np.asarray(theta)
            if project and not margins_of(th + d, names, plant, limits)["ok"]:
                h = 1e-3
                grad_s = np.array([(slack(th + h * e) - slack(th - h * e)) / (2 * h) for e in np.eye(len(th))])
                inward = float(d @ grad_s)
                if inward < 0 and np.all(np.isfinite(grad_s)) and grad_s @ grad_s > 0:
                    d = d - inward / float(grad_s @ grad_s) * grad_s
                    projections += 1
            for k in range(4):
                cand = jnp.asarray(th + d / 2 ** k)
                mc = margins_of(np.asarray(cand), names, plant, limits)
                if mc["ok"]:
                    break
                refused_margin += 1
            else:
                state, step = adam.init(theta), step / 2
                if step < args.lr / 64:
                    break
                continue
            (c_loss, c_aux), c_g = grad_fn(cand)
            spent += per_run
            c_ex = exact_stats(c_aux)
            theta, loss, g, ex = cand, c_loss, c_g, c_ex
            hist.append({"trial_steps": spent, "seconds": time.perf_counter() - t0, "surrogate_ms": float(loss) * 1e3,
                         "exact_ms": ex["penalised_ms"], "unsettled": ex["unsettled"], "theta": np.asarray(theta).tolist(),
                         "margins": mc})
            best = min(best, ex["penalised_ms"])
        seconds = time.perf_counter() - t0
        print(f"gradient{' (projected)' if project else ''}: {len(hist)} accepted iterates, {spent / 1e6:.0f} M trial-steps, "
              f"{seconds:.0f} s, training {hist[0]['exact_ms']:.2f} -> {best:.2f} ms", flush=True)
        return {"lr": args.lr, "projected": project, "budget_trial_steps": grad_budget, "spent_trial_steps": spent,
                "seconds": seconds, "accepted_iterates": len(hist), "refused_by_margins": refused_margin,
                "projections": projections, "history": hist}

    grad_runs = {"gradient": descend(False), "gradient_projected": descend(True)}

    # ---- CMA-ES ------------------------------------------------------------------------------
    es = cma.CMAEvolutionStrategy(theta0.tolist(), args.sigma0, {"seed": 1 + args.seed, "verbose": -9})
    c_hist: list[dict[str, Any]] = []
    c_spent, evals, worst, refused_c = 0, 0, 0.0, 0
    best_c = (math.inf, theta0, m0)
    t0 = time.perf_counter()
    while evals < args.cma_evals:
        xs = es.ask()
        vals = []
        for x in xs:
            mc = margins_of(np.asarray(x), names, plant, limits)
            if not mc["ok"]:
                refused_c += 1
                vals.append(None)
                continue
            if evals >= args.cma_evals:
                vals.append(None)
                continue
            _, aux = fwd_fn(jnp.asarray(x))
            evals += 1
            c_spent += per_run
            e = exact_stats(aux)
            worst = max(worst, e["penalised_ms"])
            vals.append(e["penalised_ms"])
            if e["penalised_ms"] < best_c[0]:
                best_c = (e["penalised_ms"], np.asarray(x), mc)
            c_hist.append({"trial_steps": c_spent, "seconds": time.perf_counter() - t0, "best_ms": best_c[0],
                           "theta": best_c[1].tolist(), "margins": best_c[2]})
        es.tell(xs, [v if v is not None else worst + 1e3 for v in vals])
    c_seconds = time.perf_counter() - t0
    print(f"CMA-ES: {evals} runs, {c_spent / 1e6:.0f} M trial-steps, {c_seconds:.0f} s, best training {best_c[0]:.2f} ms, "
          f"{refused_c} candidates refused by the margins", flush=True)

    # ---- hold-out at budget marks ------------------------------------------------------------
    c_budget = c_spent
    marks = sorted({int(round(c_budget * f / per_run)) * per_run for f in (0.05, 0.1, 0.2, 0.5, 1.0)} | {grad_budget})

    def best_at(hist, key, budget):
        # the best accepted setting among iterates within the budget (gradient: by exact training mean)
        ok = [h for h in hist if h["trial_steps"] <= budget]
        if not ok:
            return None
        if key == "exact_ms":
            return min(ok, key=lambda h: h["exact_ms"])
        return ok[-1]

    start_ho = holdout(theta0)
    table = []
    for b in marks:
        row: dict[str, Any] = {"trial_steps": b}
        for name, hist, key in ([(n, r["history"], "exact_ms") for n, r in grad_runs.items()] + [("cma_es", c_hist, "best_ms")]):
            h = best_at(hist, key, b)
            if h is None or (name != "cma_es" and b > grad_budget):
                row[name] = None
                continue
            th = np.asarray(h["theta"])
            ho = holdout(th)
            row[name] = {"training_ms": h[key], "holdout": ho, "theta": th.tolist(), "values": L.controller_values(names, th),
                         "margins": h["margins"], "seconds": h["seconds"]}
        table.append(row)
        print(f"{b / 1e6:7.1f} M: " + "  ".join(
            f"{n} {'-' if row[n] is None else format(row[n]['holdout']['penalised_ms'], '.3f')} ms" for n in (*grad_runs, "cma_es")), flush=True)
    cma_final = table[-1]["cma_es"]["holdout"]["penalised_ms"]
    at_fraction = {n: next(r[n] for r in table if r["trial_steps"] == grad_budget) for n in grad_runs}
    g_name = min((n for n in grad_runs if at_fraction[n] is not None),
                 key=lambda n: at_fraction[n]["holdout"]["penalised_ms"], default="gradient")
    g_final = at_fraction[g_name]
    target_met = g_final is not None and g_final["holdout"]["penalised_ms"] <= cma_final
    doc = {"date": _dt.date.today().isoformat(), "host": platform.node(), "cpu_count": os.cpu_count(), "jax": jax.__version__,
           "load": os.getloadavg()[0], "parameters": list(names), "plant": {"mass_kg": L.MASS, "mode_hz": mode.frequency_hz,
           "mode_damping": mode.damping, "participation_motor": mode.motor, "participation_encoder": mode.encoder,
           "encoder_q_m": enc["encoder_q"], "noise_std_m": enc["noise_std"]},
           "trials": args.trials, "steps": args.steps, "seed": args.seed, "holdout_seed": args.holdout_seed,
           "holdout_trials": args.holdout_trials, "tolerance_nm": args.tolerance_nm,
           "limits": {"min_gain_margin_db": limits[0], "min_phase_margin_deg": limits[1]},
           "start": {"holdout": start_ho, "training_ms": grad_runs["gradient"]["history"][0]["exact_ms"], "margins": m0},
           **grad_runs, "best_gradient": g_name,
           "cma_es": {"sigma0": args.sigma0, "popsize": es.popsize, "runs": evals, "spent_trial_steps": c_spent,
                      "seconds": c_seconds, "refused_by_margins": refused_c},
           "table": table, "cma_final_holdout_ms": cma_final,
           "gradient_at_fraction_holdout_ms": None if g_final is None else g_final["holdout"]["penalised_ms"],
           "grad_fraction": args.grad_fraction, "target_met": bool(target_met),
           "every_accepted_setting_keeps_the_margins": all(h["margins"]["ok"] for r in grad_runs.values() for h in r["history"] + c_hist),
           "seconds": time.perf_counter() - t_start}
    write_json_atomic(args.out, doc)
    print(f"target (gradient at {args.grad_fraction:g} of CMA-ES's budget reaches its final hold-out mean): "
          f"{target_met}; wrote {args.out} ({doc['seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
