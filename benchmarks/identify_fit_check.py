"""The absolute fit check (``diagnostics.fit_check``): false refusals on correct-model logs, and
what ``niasa identify`` says on logs with the effects real machines have.

    .venv/bin/python benchmarks/identify_fit_check.py [--part all|dahl|effects] [--seeds 2] [--out benchmarks/results/identify_fit_check.json]
    (held-out correct-model seeds: --part dahl --rates 4000 --seeds 2 --first-seed 4 --seeds-every-rate)

Logs of the independent simulator (``tests/independent_sim.py``, cached in ``benchmarks/.cache``),
each fitted with ``identification.identify``'s defaults:

* **Correct model (Dahl)** — the check must pass: servo rates 8, 4, 2 and 1 kHz (PID gains scaled
  with the rate: a 160, 80, 40, 20 Hz loop), force noise 0, 0.01 and 0.05 N (F_C 0.62 N), µm moves
  (1 µm .. 5 mm, 10 %-off feedforward mass) and settle-and-dwell moves (1–5 mm), short (8 moves)
  and long (20 moves) logs, ``--seeds`` seeds each (8 kHz), one seed at 4 and 2 kHz.
* **Wrong model or real-machine effects** (issue 21 item 3; 0.01 N force noise, 8 moves, µm and
  settle-and-dwell moves): Dahl shape i = 2, LuGre (F_S/F_C 1.2, σ₁ 300 N·s/m; and with no
  Stribeck fall, F_S = F_C: σ₁'s pre-sliding damping its only difference from Dahl's law), Maxwell-slip; asymmetric Coulomb levels
  (F_C− 10 % and 43 % above F_C+, like the real device's 14 / 20 kN); a Stribeck level (F_S/F_C
  1.1 and 1.5, v_s 1 mm/s); lost motion (5 encoder counts and 1 µm of backlash in a stiff contact,
  encoder on the motor); a compliant transmission (0.6 kg motor, 1.2 kg load, 50 N/µm: 1.9 kHz,
  encoder on either side); a load cell on that compliant drive (its own 0.01 N noise).  Each is
  either fitted within the accuracy targets (σ ±1 %, F_C ±0.5 %, against the truth's σ and mean
  Coulomb level) or should be refused.

Printed per group: logs, the fit check's statistic (unexplained rms force beyond the noise floor, %
of F̂_C; its lower bound at 3 standard errors decides), refusals by the fit check, σ and F_C errors,
nominal usable, and what the residual follows (the reason's hint) on refused logs.  A log the
default fits by simulation error (1–2 kHz) is judged by that fit's own check
(``simulation_error.fit_check``, :func:`identification.simfit.fit_check`); its row also keeps the
gates of method auto and whether it would be usable but for that check, so that ``--rescore``
recomputes the check exactly from the stored sums.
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
from identification.structure import FIT_CHECK_REL_F_C  # noqa: E402
from niasa_jax.io_utils import write_json_atomic  # noqa: E402

T = L.S.Truth
RATES = (8000.0, 4000.0, 2000.0, 1000.0)


def gains(rate: float) -> dict:
    """PID gains for a 1.8 kg stage at servo rate ``rate`` [Hz]: the 8 kHz defaults of the simulator,
    else a loop at rate/50 (ζ 0.6, integral time 0.1 s)."""
    if rate == 8000.0:
        return {}
    wn = 2 * math.pi * rate / 50
    kp = 1.8 * wn**2
    return dict(kp=kp, kd=2 * 0.6 * math.sqrt(kp * 1.8), ki=kp / 0.1)


def dahl_groups(seeds: int, rates=RATES, first_seed: int = 1, every_rate: bool = False) -> list[tuple[str, str, list[L.LogSpec]]]:
    """The correct-model groups: ``seeds`` seeds from ``first_seed`` at 8 and 1 kHz (at every rate
    with ``every_rate``), one at the others."""
    out = []
    for rate in rates:
        sd = range(first_seed, first_seed + (seeds if every_rate or rate in (8000.0, 1000.0) else 1))
        for sched in ("settle", "micro"):
            for moves in (8, 20):
                specs = [L.LogSpec(T(substeps=32, sigma=8e6, f_c=0.62, mass=1.8, servo_rate=rate, force_noise_std=n,
                                     ff_mass=1.98 if sched == "micro" else 0.0, **gains(rate)), sched, seed, moves)
                         for seed in sd for n in (0.0, 0.01, 0.05)]
                out.append((f"Dahl, {rate / 1000:g} kHz, {'um moves' if sched == 'micro' else 'settle-and-dwell'}, {moves} moves",
                            "pass", specs))
    return out


COMPLIANT = dict(transmission_stiffness=5e7, transmission_damping=300.0, motor_mass=0.6, mass=1.2)
STIFF_CONTACT = dict(transmission_stiffness=1e9, transmission_damping=300.0, motor_mass=0.6, mass=1.2, encoder_side="motor")
EFFECTS = [
    ("Dahl shape i = 2", dict(shape=2.0), "refuse"),
    ("LuGre", dict(friction="lugre"), "refuse"),
    ("LuGre, no Stribeck fall (F_S = F_C)", dict(friction="lugre", lugre_stribeck_ratio=1.0), "refuse"),
    ("Maxwell-slip, 8 elements", dict(friction="maxwell_slip"), "refuse"),
    ("asymmetric Coulomb, F_C- = 1.1 F_C+", dict(f_c_negative=0.682), "either"),
    ("asymmetric Coulomb, F_C- = 1.43 F_C+", dict(f_c_negative=0.886), "either"),
    ("Stribeck F_S/F_C 1.1, v_s 1 mm/s", dict(stribeck_ratio=1.1), "either"),
    ("Stribeck F_S/F_C 1.5, v_s 1 mm/s", dict(stribeck_ratio=1.5), "either"),
    ("lost motion 5 counts (0.3 nm), encoder on motor", dict(STIFF_CONTACT, backlash=5 * 61e-12), "either"),
    ("lost motion 1 um, encoder on motor", dict(STIFF_CONTACT, backlash=1e-6), "either"),
    ("compliant drive 1.9 kHz, encoder on load", dict(COMPLIANT), "either"),
    ("compliant drive 1.9 kHz, encoder on motor", dict(COMPLIANT, encoder_side="motor"), "either"),
    ("load cell (0.01 N) on the compliant drive, encoder on motor", dict(COMPLIANT, encoder_side="motor", load_cell=True,
                                                                         load_cell_noise_std=0.01), "either"),
]


def effect_groups(seeds: int, rate: float = 8000.0, want_only: str | None = None, moves: int = 8,
                  match: str | None = None, first_seed: int = 1) -> list[tuple[str, str, list[L.LogSpec]]]:
    """The effects' logs at servo rate ``rate`` (PID gains as the Dahl part's); ``want_only``:
    only the effects of that verdict ("refuse": the wrong friction laws); ``match``: only those
    whose name contains it; ``seeds`` settle-and-dwell seeds from ``first_seed`` and one µm-move log
    (seed ``first_seed``)."""
    out = []
    base = dict(substeps=32, sigma=8e6, f_c=0.62, mass=1.8, force_noise_std=0.01)
    if rate != 8000.0:
        base.update(servo_rate=rate, **gains(rate))
    for name, kw, want in EFFECTS:
        if (want_only and want != want_only) or (match and match not in name):
            continue
        specs = [L.LogSpec(T(**{**base, **kw}), "settle", seed, moves) for seed in range(first_seed, first_seed + seeds)]
        specs += [L.LogSpec(T(**{**base, "ff_mass": 1.98, **kw}), "micro", first_seed, moves)]
        label = name if rate == 8000.0 else f"{name}, {rate / 1000:g} kHz, {moves} moves"
        out.append((label, want, specs))
    return out


def truth_numbers(t) -> dict:
    """σ as the encoder sees it (through the transmission's spring, in series, when the encoder is
    on the motor), the mean Coulomb level, the mass the force sees, the offset of the mean level."""
    fcn = t.f_c_negative if t.f_c_negative > 0 else t.f_c
    mass = t.mass if (t.load_cell or t.transmission_stiffness <= 0) else t.mass + t.motor_mass
    sigma = t.sigma
    if t.transmission_stiffness > 0 and t.encoder_side == "motor":
        sigma = t.sigma * t.transmission_stiffness / (t.sigma + t.transmission_stiffness)
    return {"sigma": sigma, "f_c": 0.5 * (t.f_c + fcn), "mass": mass, "offset": t.force_offset + 0.5 * (t.f_c - fcn)}


def _truth_of_log(path: str):
    """The simulator's Truth from a cached log's metadata (``truth`` record, strings)."""
    import dataclasses

    from identification.mcap import load_log

    md = load_log(path).metadata["truth"]
    kw = {}
    for f in dataclasses.fields(T):
        if f.name in md:
            v = md[f.name]
            kw[f.name] = (v == "True") if f.type in ("bool", bool) else (v if f.type in ("str", str) else type(f.default)(float(v)))
    return T(**kw)


def score(path: str, spec: L.LogSpec) -> dict:
    doc = identify(path).document
    ps, fc = doc["parameters"], doc["diagnostics"]["fit_check"]
    tn = truth_numbers(spec.truth)
    return {"log": os.path.relpath(path, os.path.join(HERE, "..")), "truth": tn, "schedule": spec.schedule, "moves": spec.moves,
            "servo_rate_hz": spec.truth.servo_rate, "force_noise_std_N": spec.truth.force_noise_std,
            "sigma_error": ps["sigma"]["value"] / tn["sigma"] - 1.0, "f_c_error": ps["f_c"]["value"] / tn["f_c"] - 1.0,
            "mass_error": ps["mass"]["value"] / tn["mass"] - 1.0, "offset_N": ps["force_offset"]["value"],
            "fit_check": {k: fc.get(k) for k in ("value", "lower_bound", "lower_bound_rel_force_std", "residual_rms_N", "noise_floor_rms_N", "unexplained_rms_N",
                                                 "band_hz", "passed", "follows", "follows_explained_fraction")},
            "method": doc.get("method"), "simulation_error": _sim_summary(doc.get("simulation_error")),
            # the check that judges the adopted method: a rate-limited log fitted by simulation error is judged by its own
            # (the inverse-dynamics fit check's residual is the rate's, on every such log)
            "refused_by_fit_check": (not fc["passed"]) if doc.get("method") != "simulation_error" else
            bool((doc["simulation_error"].get("fit_check") or {}).get("passed") is False),
            "refused_by_inverse_dynamics_fit_check": not fc["passed"],
            "usable_but_for_simulation_error_fit_check": _usable_but_for_sim_check(doc),
            "refused_by_shape_test": bool(doc.get("method") == "simulation_error" and (doc["simulation_error"].get("shape_test") or {}).get("passed") is False),
            "usable_if_certified": _usable_if_certified(doc),
            "model_error": "model_error" in ps["sigma"].get("failed_checks", []),
            "shift_tests": (ps["sigma"].get("model_error") or {}).get("shift_tests"),  # identification.structure.shift_tests
            "usable": doc["nominal"]["usable"], "reason": doc["nominal"]["reason"],
            "relative_error": doc["fit"]["relative_error"]}


def _sim_summary(sim: dict | None) -> dict | None:
    """What a row keeps of the simulation-error block: the fit's report, its gates and its fit check."""
    if not sim:
        return None
    return {"fit": sim.get("fit"), "gates": sim.get("gates"), "consistency": sim.get("consistency"), "fit_check": sim.get("fit_check"),
            "shape_test": sim.get("shape_test"), "sliding_level": sim.get("sliding_level")}


def _usable_but_for_sim_check(doc: dict) -> bool:
    """Whether the nominal would be usable without the simulation-error fit check's verdict (and
    with simulation-error fits certified): every other gate passed and σ, F_C identified by their
    intervals (the fits do not depend on the check, so a rescore at another threshold is exact)."""
    sim = doc.get("simulation_error")
    if doc.get("method") != "simulation_error" or not sim or not sim.get("gates"):
        return bool(doc["nominal"]["usable"])
    others = all(v for k, v in sim["gates"].items() if k not in ("fit_check", "certified"))
    return bool(others and doc["fit"]["converged"] and all(sim["parameters"][n]["identified"] for n in ("sigma", "f_c")))


def _usable_if_certified(doc: dict) -> bool:
    """Whether the nominal would be usable with simulation-error fits certified
    (``identification.api.CERTIFY_SIMULATION_ERROR``): every other gate of method auto passed, the
    fit converged and σ, F_C identified by their intervals."""
    sim = doc.get("simulation_error")
    if doc.get("method") != "simulation_error" or not sim or not sim.get("gates"):
        return bool(doc["nominal"]["usable"])
    others = all(v for k, v in sim["gates"].items() if k != "certified")
    return bool(others and doc["fit"]["converged"] and all(sim["parameters"][n]["identified"] for n in ("sigma", "f_c")))


def _log_noise(path: str) -> dict:
    """identification.simfit.force_noise of a log's force over its used samples (the default
    preparation; the fit's own differs only in the drive cutoff, which moves no sample's weight
    but the filter edges')."""
    from identification.api import prepare_log
    from identification.mcap import load_log
    from identification.simfit import force_noise

    prep = prepare_log(load_log(path))
    return force_noise(prep.raw_force if prep.raw_force is not None else prep.traj.force, prep.traj.weight)


def judge(g: dict) -> dict:
    """The fit check that judges a row: the simulation-error fit's where the log was fitted so."""
    if g.get("method") == "simulation_error" and (g.get("simulation_error") or {}).get("fit_check"):
        return g["simulation_error"]["fit_check"]
    return g["fit_check"]


def _rescore_shape_test(g: dict) -> None:
    """A simulation-error row's shape test at the current rule (``simfit.shape_test_verdict``): its
    statistics do not depend on the rule; a row from before the resolution rule gets it from its stored
    standard errors (the damping direction's scale to its damping ratio is the stored ratio of the two).
    The rule only adds refusals, so a row usable before stays usable only if the test still passes."""
    from identification.simfit import FIT_CHECK_Z, shape_test_reason, shape_test_verdict

    sim = g.get("simulation_error") or {}
    st = sim.get("shape_test")
    if g.get("method") != "simulation_error" or not st:
        return
    if "resolution_over_material" not in st:
        to_ratio = st["damping_ratio"] / st["estimate"][1] if st["estimate"][1] else math.inf
        scale = [1.0, abs(to_ratio), 1.0][: len(st["se"])]
        st["resolution_over_material"] = [FIT_CHECK_Z * e * c / m for e, c, m in zip(st["se"], scale, st["material"])]
    st.update(shape_test_verdict(st["p_value"], st["lean_over_material"], st["resolution_over_material"]))
    if sim.get("gates") and "shape_test" in sim["gates"]:
        sim["gates"]["shape_test"] = st["passed"]
    g["refused_by_shape_test"] = not st["passed"]
    if not st["passed"]:
        if g.get("usable") or g.get("usable_if_certified"):  # newly refused: the shape test's reason
            g["reason"] = f"sigma not identified (simulation error: {shape_test_reason(st)})"
        g["usable"] = g["usable_if_certified"] = g["usable_but_for_simulation_error_fit_check"] = False


def rescore(rows: list[dict]) -> list[dict]:
    """The verdicts of stored rows at the current thresholds (the fits do not depend on them): a log
    is refused when its lower bound exceeds either threshold; a lower threshold only adds refusals,
    so ``usable`` stays the stored one and not refused (exact when the threshold went down).  A log
    fitted by simulation error: its fit check recomputed from the stored sums (exact), usable when
    it passes and every other verdict did (``usable_but_for_simulation_error_fit_check``)."""
    from identification.simfit import fit_check as sim_fit_check
    from identification.simfit import fit_check_reason as sim_fit_check_reason
    from identification.structure import FIT_CHECK_REL_FORCE

    for r in rows:
        for g in r["logs"]:
            _rescore_shape_test(g)
            tn = truth_numbers(_truth_of_log(os.path.join(HERE, "..", g["log"])))  # the truth as truth_numbers says now
            for key, name in (("sigma", "sigma_error"), ("f_c", "f_c_error"), ("mass", "mass_error")):
                g[name] = (1.0 + g[name]) * g["truth"][key] / tn[key] - 1.0
            g["truth"] = tn
            fc = g["fit_check"]
            if g.get("method") == "simulation_error" and (g["simulation_error"] or {}).get("fit_check"):
                # the simulation-error fit check, recomputed exactly from its stored sums at the current thresholds
                old = g["simulation_error"]["fit_check"]
                noise = {"noise_std_N": old["force_noise_std_N"], "floor_N2": 1.0, "floor_se_N2": old["noise_floor_rel_se"],
                         "estimator": old.get("noise_estimator")}
                if noise["estimator"] != "mad_third_difference":  # a run before the robust noise estimate: from the log again
                    noise = _log_noise(os.path.join(HERE, "..", g["log"]))
                new = sim_fit_check(old["moments"], noise, **old["inputs"])
                g["simulation_error"]["fit_check"] = new
                g["refused_by_fit_check"] = not new["passed"]
                g["usable"] = bool(g["usable_but_for_simulation_error_fit_check"] and new["passed"])
                if g["usable_but_for_simulation_error_fit_check"] and not new["passed"]:  # now the fit check's reason
                    g["reason"] = f"sigma not identified (simulation error: {sim_fit_check_reason(new)})"
                continue
            g["refused_by_fit_check"] = bool(fc["lower_bound"] > FIT_CHECK_REL_F_C or (fc.get("lower_bound_rel_force_std") or 0.0) > FIT_CHECK_REL_FORCE)
            g["usable"] = bool(g["usable"] and not g["refused_by_fit_check"])
        r["refused"] = sum(g["refused_by_fit_check"] for g in r["logs"])
        r["usable"] = sum(g["usable"] for g in r["logs"])
        r["within_targets"] = sum(abs(g["sigma_error"]) <= 0.01 and abs(g["f_c_error"]) <= 0.005 for g in r["logs"])
    return rows


def report(rows: list[dict]) -> dict:
    """Print the table and the summary; return the summary."""
    print(f"\nfit check: refused when the unexplained force's lower bound exceeds {FIT_CHECK_REL_F_C:.0%} of F_C; identify defaults\n")
    print("| truth, log | logs | fit check, % of F_C (lower bound: min .. max) | refused by the fit check | sigma error (min .. max) | "
          "F_C error (min .. max) | within targets | nominal usable | residual follows (refused logs) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        lg = r["logs"]
        lo = [judge(g)["lower_bound"] for g in lg]
        se, fe = [g["sigma_error"] for g in lg], [g["f_c_error"] for g in lg]
        fol = sorted({judge(g).get("follows") or "-" for g in lg if g["refused_by_fit_check"]})
        want = {"pass": "want 0", "refuse": "want all", "either": "or within targets"}[r["want"]]
        print(f"| {r['group']} | {r['n']} | {100 * min(lo):.2f} .. {100 * max(lo):.2f} | {r['refused']} of {r['n']} ({want}) | "
              f"{100 * min(se):+.2f} .. {100 * max(se):+.2f} % | {100 * min(fe):+.2f} .. {100 * max(fe):+.2f} % | {r['within_targets']} | "
              f"{r['usable']} | {', '.join(fol) or '-'} |")
    dahl = [g for r in rows if r["want"] == "pass" for g in r["logs"]]
    wrong = [(r, g) for r in rows if r["want"] != "pass" for g in r["logs"]]
    summary = {}
    if dahl:
        summary["false_refusals"] = sum(g["refused_by_fit_check"] for g in dahl)
        summary["correct_model_logs"] = len(dahl)
        for rate in RATES:
            sub = [g for g in dahl if g["servo_rate_hz"] == rate]
            if sub:
                summary[f"false_refusals_{rate / 1000:g}kHz"] = f"{sum(g['refused_by_fit_check'] for g in sub)} of {len(sub)}"
        sim = [g for g in dahl if g.get("method") == "simulation_error"]
        if sim:  # the simulation-error fit check's refusals of fits that every other verdict passes (the rest are off anyway)
            otherwise = [g for g in sim if g.get("usable_but_for_simulation_error_fit_check")]
            summary["simulation_error_refused"] = f"{sum(g['refused_by_fit_check'] for g in sim)} of {len(sim)}"
            summary["simulation_error_refused_otherwise_usable"] = f"{sum(g['refused_by_fit_check'] for g in otherwise)} of {len(otherwise)}"
            summary["simulation_error_refused_sigma_error_min"] = min((abs(g["sigma_error"]) for g in sim if g["refused_by_fit_check"]), default=None)
        above = [g for g in dahl if g["servo_rate_hz"] > 1000.0]
        summary["false_refusals_above_1kHz"] = f"{sum(g['refused_by_fit_check'] for g in above)} of {len(above)}"
        summary["correct_model_usable_outside_targets"] = sum(g["usable"] and not (abs(g["sigma_error"]) <= 0.01 and abs(g["f_c_error"]) <= 0.005)
                                                              for g in dahl)
        print(f"\nfalse refusals on correct-model logs: {summary['false_refusals']} of {len(dahl)} "
              f"({100 * summary['false_refusals'] / len(dahl):.1f} %); above 1 kHz {summary['false_refusals_above_1kHz']}; "
              f"usable with sigma or F_C outside the targets: {summary['correct_model_usable_outside_targets']}")
    if wrong:
        # usable: the nominal's verdict (a refusal by the fit check makes it False; on a rate-limited log that the
        # default fits by simulation error, the simulation-error fit's own verdicts decide instead)
        bad = [g for r, g in wrong if g["usable"] and not (abs(g["sigma_error"]) <= 0.01 and abs(g["f_c_error"]) <= 0.005)]
        summary["wrong_model_logs"] = len(wrong)
        summary["refused"] = sum(g["refused_by_fit_check"] for _, g in wrong)
        summary["usable_outside_targets"] = len(bad)
        print(f"wrong-model / effect logs: {summary['refused']} of {len(wrong)} refused by the fit check; "
              f"usable outside the targets: {len(bad)}")
    return summary


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--part", choices=("all", "dahl", "effects"), default="all")
    ap.add_argument("--seeds", type=int, default=2, help="seeds per setting at 8 and 1 kHz and per effect (default 2)")
    ap.add_argument("--first-seed", type=int, default=1, help="the Dahl part's first seed (default 1; held-out runs: a seed not used before)")
    ap.add_argument("--seeds-every-rate", action="store_true", help="--seeds seeds at every rate of the Dahl part (default: at 8 and 1 kHz, one at the others)")
    ap.add_argument("--rates", default=",".join(f"{r:g}" for r in RATES), help="servo rates of the Dahl part [Hz] (default all)")
    ap.add_argument("--effects-rate", type=float, default=8000.0, help="servo rate of the effects part [Hz] (default 8000)")
    ap.add_argument("--effects-want", choices=("refuse", "either"), default=None, help="only the effects of this verdict (default all)")
    ap.add_argument("--effects-match", default=None, help="only the effects whose name contains this text (default all)")
    ap.add_argument("--effects-moves", type=int, default=8, help="moves per effects log (default 8)")
    ap.add_argument("--simulate-only", action="store_true", help="write the logs to the cache and stop")
    ap.add_argument("--rescore", nargs="+", metavar="JSON", help="recompute the verdicts of stored results at the current "
                    "thresholds (no fits; rescore() says when that is exact), print the table and write --out")
    ap.add_argument("--out", default=None, help="JSON (default benchmarks/results/identify_fit_check[_PART].json)")
    args = ap.parse_args(argv)
    out = args.out or os.path.join(HERE, "results", "identify_fit_check" + ("" if args.part == "all" else f"_{args.part}") + ".json")
    t0 = time.perf_counter()
    if args.rescore:
        import json

        srcs = [json.load(open(path)) for path in args.rescore]
        rows = [r for src in srcs for r in src["groups"]]
        summary = report(rescore(rows))
        run = {k: srcs[0][k] for k in ("seeds", "part", "total_seconds", "cpu_count", "load_average") if k in srcs[0]}  # the (first) run's
        doc = {**run, "rescored_from": args.rescore, "threshold_rel_f_c": FIT_CHECK_REL_F_C, "summary": summary, "groups": rows}
        write_json_atomic(out, doc)
        print(f"\nwrote {out}")
        return 0
    rates = tuple(float(r) for r in args.rates.split(","))
    gs = (dahl_groups(args.seeds, rates, args.first_seed, args.seeds_every_rate) if args.part in ("all", "dahl") else []) + (effect_groups(args.seeds, args.effects_rate, args.effects_want, args.effects_moves, args.effects_match) if args.part in ("all", "effects") else [])
    paths = L.make_logs([s for _, _, specs in gs for s in specs])
    if args.simulate_only:
        return 0
    it = iter(paths)
    rows = []
    for name, want, specs in gs:
        logs = []
        for spec in specs:
            logs.append(score(next(it), spec))
            g = logs[-1]
            print(f"  {name}: {os.path.basename(g['log'])} fit check {g['fit_check']['value']:.2%} (>= {g['fit_check']['lower_bound']:.2%}) "
                  f"refused {g['refused_by_fit_check']}, sigma {g['sigma_error']:+.2%}, usable {g['usable']}", file=sys.stderr, flush=True)
        rows.append({"group": name, "want": want, "logs": logs, "n": len(logs), "refused": sum(g["refused_by_fit_check"] for g in logs),
                     "usable": sum(g["usable"] for g in logs),
                     "within_targets": sum(abs(g["sigma_error"]) <= 0.01 and abs(g["f_c_error"]) <= 0.005 for g in logs)})
    summary = report(rows)
    doc = {"seeds": args.seeds, "first_seed": args.first_seed, "seeds_every_rate": args.seeds_every_rate, "part": args.part, "threshold_rel_f_c": FIT_CHECK_REL_F_C, "summary": summary, "groups": rows,
           "total_seconds": time.perf_counter() - t0, "cpu_count": os.cpu_count(), "load_average": os.getloadavg()}
    write_json_atomic(out, doc)
    print(f"\nwrote {out} ({doc['total_seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
