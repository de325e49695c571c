"""``niasa paper``: reproduce the paper's Section V simulations and its Section VI experiment.

Writes into ``--out DIR`` (every file atomically):

- ``error_dynamics.json``: Section V settling times, massless and with mass, per δ and tolerance;
- ``robust_stability.json`` + ``fig_robust_map.png``: the δ × τ_d study;
- ``fig3_dahl.png``, ``fig7_massless.png``, ``fig8_with_mass.png``;
- ``experiment.json`` + ``fig10_settling.png``: the simulated 250-move experiment (Fig. 10);
- ``fig11_settling_error.png``, ``fig5_force_decomposition.png``, ``fig6_force_displacement.png``:
  one typical move;
- ``report.md``: the reproduced numbers beside the paper's, with the figures.
"""

from __future__ import annotations

import argparse
import math
import platform
import re
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ...errors import NiasaError

if TYPE_CHECKING:
    from ...config.study import Study

DEFAULT_DELTAS = "-0.5,0,0.5,1"
FAST_MOVES = 24
FAST_HORIZON_MS = 80.0
FAST_MAP: dict[str, Any] = {"deltas": [-0.5, 0.0, 1.0], "tau_ms": [4.0, 10.0], "horizon_ms": 100.0}
FIGURES = {
    "fig3": "fig3_dahl.png",
    "fig7": "fig7_massless.png",
    "fig8": "fig8_with_mass.png",
    "map": "fig_robust_map.png",
    "fig10": "fig10_settling.png",
    "fig11": "fig11_settling_error.png",
    "fig5": "fig5_force_decomposition.png",
    "fig6": "fig6_force_displacement.png",
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    # Every option is parsed in run() so that a bad value is one NiasaError line, not argparse usage.
    # A value like "-0.5,0,1" must not read as an option: argparse's own negative-number test only
    # accepts a single number, so widen it to anything that starts with "-digit" or "-.digit".
    p._negative_number_matcher = re.compile(r"^-\.?\d")
    p.add_argument("--out", required=True, help="output directory (created; files are written atomically)")
    p.add_argument("--deltas", default=DEFAULT_DELTAS, help=f"stiffness uncertainties δ > -1, comma-separated (default {DEFAULT_DELTAS})")
    p.add_argument("--tau-ms", default="4", help="design time constant τ_d of Section V [ms] (default 4)")
    p.add_argument("--tolerances-nm", default="1,3,10", help="Section V settling bands [nm] (default 1,3,10)")
    p.add_argument("--horizon-ms", default=None,
                   help="Section V simulated horizon [ms] (default: automatic, doubled until settled)")
    p.add_argument("--moves", default=None, help=f"simulated experiment moves (default 250; {FAST_MOVES} with --fast)")
    p.add_argument("--seed", default="0", help="seed of the move draws, 0 <= seed < 2**32 (default 0)")
    p.add_argument("--fast", action="store_true",
                   help=f"quick variant for tests: {FAST_MOVES} moves, {FAST_HORIZON_MS:g} ms Section V horizon, small δ × τ_d map")


# ---------------------------------------------------------------------------------------------- options


def _number_list(text: str, option: str, what: str) -> list[tuple[str, float]]:
    items = [x.strip() for x in str(text).split(",")]
    if not items or any(x == "" for x in items):
        raise NiasaError(f"{option}: expected comma-separated numbers ({what}), got {text!r}")
    out = []
    for x in items:
        try:
            v = float(x)
        except ValueError:
            raise NiasaError(f"{option}: {x!r} is not a number; expected comma-separated numbers ({what})") from None
        if not math.isfinite(v):
            raise NiasaError(f"{option}: {x!r} is not finite; expected {what}")
        out.append((x, v))
    if len({v for _, v in out}) != len(out):
        raise NiasaError(f"{option}: repeated value in {text!r}; expected distinct {what}")
    return out


def _positive(text: str, option: str, unit: str) -> float:
    try:
        v = float(text)
    except (TypeError, ValueError):
        raise NiasaError(f"{option}: expected a positive number in {unit}, got {text!r}") from None
    if not (v > 0 and math.isfinite(v)):
        raise NiasaError(f"{option}: expected a positive number in {unit} (> 0), got {text!r}")
    return v


def parse_options(args: argparse.Namespace) -> dict[str, Any]:
    """Validate the options; raise :class:`NiasaError` naming the option and the accepted range."""
    deltas = _number_list(args.deltas, "--deltas", "each δ > -1, e.g. -0.5,0,0.5,1")
    bad = [s for s, v in deltas if v <= -1]
    if bad:
        raise NiasaError(f"--deltas: δ = {bad[0]} is out of range; every δ must be > -1 (true stiffness σ̂(1+δ) > 0)")
    tols = _number_list(args.tolerances_nm, "--tolerances-nm", "positive tolerances in nm, e.g. 1,3,10")
    bad = [s for s, v in tols if v <= 0]
    if bad:
        raise NiasaError(f"--tolerances-nm: {bad[0]} is out of range; tolerances must be > 0 nm")
    tau = _positive(args.tau_ms, "--tau-ms", "ms")
    horizon = None if args.horizon_ms is None else _positive(args.horizon_ms, "--horizon-ms", "ms")
    if args.moves is None:
        moves = FAST_MOVES if args.fast else 250
    else:
        try:
            moves = int(args.moves)
        except ValueError:
            raise NiasaError(f"--moves: expected a positive integer (>= 1), got {args.moves!r}") from None
        if moves < 1:
            raise NiasaError(f"--moves: expected a positive integer (>= 1), got {args.moves!r}")
    try:
        seed = int(args.seed)
    except ValueError:
        raise NiasaError(f"--seed: expected an integer in [0, 2**32), got {args.seed!r}") from None
    if not 0 <= seed < 2**32:
        raise NiasaError(f"--seed: expected an integer in [0, 2**32), got {args.seed!r}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise NiasaError(f"--out: '{out}' exists and is not a directory; give a new or existing directory")
    for parent in out.parents:
        if parent.exists():
            if not parent.is_dir():
                raise NiasaError(f"--out: '{parent}' is not a directory, so '{out}' cannot be created")
            break
    return {"deltas": deltas, "tolerances": tols, "tau_ms": tau, "horizon_ms": horizon, "moves": moves,
            "seed": seed, "out": out, "fast": bool(args.fast)}


# ---------------------------------------------------------------------------------------------- run


class _Steps:
    """``[i/n] what ... done in s`` lines on stdout for the slow steps."""

    def __init__(self, n: int):
        self.n, self.i, self.t0 = n, 0, time.perf_counter()

    def start(self, what: str) -> None:
        self.i += 1
        self.t = time.perf_counter()
        print(f"[{self.i}/{self.n}] {what} ...", end="", flush=True)

    def done(self) -> None:
        print(f" {time.perf_counter() - self.t:.1f} s", flush=True)


def _robust_map_arrays(rs: dict[str, Any]) -> dict[str, Any]:
    import numpy as np

    wm = rs["with_mass"]
    return {"status": np.asarray(wm["status"]), "delta": np.asarray(wm["delta"]), "tau_ms": np.asarray(wm["tau_ms"]),
            "settling_ms": np.asarray([[np.nan if v is None else v for v in row] for row in wm["settling_ms"]], float),
            "tol_nm": wm["tol_nm"], "horizon_ms": wm["horizon_ms"]}


def run(args: argparse.Namespace) -> int:
    opt = parse_options(args)
    import jax

    from ...studies import experiment
    from ...studies import error_dynamics as paper
    from ...plots import experiment as plots_experiment
    from ...plots import error_dynamics as plots_paper
    from ...io_utils import write_json_atomic
    from ...progress import Progress

    out: Path = opt["out"]
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise NiasaError(f"--out: cannot create directory '{out}': {exc.strerror}") from None
    from ..outputs import check_dir

    check_dir("--out", out)  # writable, before any simulation
    t_start = time.perf_counter()
    steps = _Steps(6)
    delta_keys = [s for s, _ in opt["deltas"]]
    tol_keys = [s for s, _ in opt["tolerances"]]
    horizon = opt["horizon_ms"] if opt["horizon_ms"] is not None else (FAST_HORIZON_MS if opt["fast"] else None)

    steps.start(f"Section V error dynamics, δ = {','.join(delta_keys)}, τ_d = {opt['tau_ms']:g} ms")
    ed = paper.error_dynamics_results(delta_keys, opt["tau_ms"], tol_keys, horizon_ms=horizon)
    write_json_atomic(out / "error_dynamics.json", ed)
    steps.done()

    steps.start("Section V robust stability (δ × τ_d map)")
    rs = paper.robust_stability_results(**(FAST_MAP if opt["fast"] else {}))
    write_json_atomic(out / "robust_stability.json", rs)
    plots_paper.fig_robust_map(out / FIGURES["map"], _robust_map_arrays(rs))
    steps.done()

    steps.start("Figs. 3, 7, 8")
    plots_paper.fig3_dahl(out / FIGURES["fig3"])
    fig_h = (40.0, 60.0) if horizon is None else (min(40.0, horizon), min(60.0, horizon))
    plots_paper.fig7_massless(out / FIGURES["fig7"], delta_keys, opt["tau_ms"], fig_h[0])
    plots_paper.fig8_with_mass(out / FIGURES["fig8"], delta_keys, opt["tau_ms"], fig_h[1])
    steps.done()

    study = experiment.experiment_config()
    moves, seed = opt["moves"], opt["seed"]
    steps.start(f"Section VI experiment: {moves} moves x {len(experiment.CONTROLLERS)} controllers")
    total = moves * len(experiment.CONTROLLERS)
    with Progress(total, "moves") as bar:
        done = [0]

        def tick(n: int) -> None:
            bar.update(n)
            done[0] += n
            if not bar.enabled:  # no terminal: one count per finished chunk on the step line
                print(f" {done[0]}/{total}", end="", flush=True)

        if bar.enabled:
            print("", flush=True)
        ex = experiment.run_experiment(study, moves, seed, progress=tick)
    steps.done()
    tol_fig = [experiment.tolerance_key(t) for t in ex["tolerances_nm"]]
    k3 = 0  # the ±3 nm column (the smallest Fig. 10 tolerance)

    steps.start("typical move: traces for Figs. 5, 6, 11")
    idx = experiment.typical_move(ex["per_trial"]["pid"]["settle_time"][:, k3], ex["per_trial"]["niasa"]["settle_time"][:, k3])
    traces = experiment.move_traces(study, seed, idx, ("pid", "niasa"))
    tau_d = float(study.controller.tau_d_s)
    tol3 = float(ex["tolerances_nm"][k3])
    plots_experiment.fig11_settling_error(out / FIGURES["fig11"], traces, tau_d, tol3, k3,
                                          title=f"Typical settling after a 5 mm move (move {idx} of {moves}, Fig. 11)")
    plots_experiment.fig5_force_decomposition(out / FIGURES["fig5"], traces, tol3, k3,
                                              title=f"Force decomposition of move {idx}, eq. 3 (Fig. 5)")
    plots_experiment.fig6_force_displacement(out / FIGURES["fig6"], traces, k3,
                                             title=f"Force vs position error while settling, move {idx} (Fig. 6)")
    steps.done()

    steps.start("experiment.json, Fig. 10, report.md")
    keep = ("mean_ms", "std_ms", "sem_ms", "median_ms", "p95_ms", "settled_fraction", "unsettled",
            "inside_at_profile_end_fraction")
    typical = {"index": idx, **{c: experiment.describe_move(tr, k3) for c, tr in traces.items()}}
    exp_json = {
        "moves": moves,
        "seed": seed,
        "tolerances_nm": ex["tolerances_nm"],
        "controllers": {c: {t: {k: s[k] for k in keep} for t, s in ex["summary"][c].items()} for c in experiment.CONTROLLERS},
        "reduction_pct": ex["reduction_pct"],
        "reduction_pct_vs_pi_tau": ex["reduction_pct_vs_pi_tau"],
        "reduction_se_pct": ex["reduction_se_pct"],
        "typical_move": typical,
        "paper": experiment.PAPER,
        "config": experiment.config_for_json(study),
        "seconds": ex["seconds"],
    }
    write_json_atomic(out / "experiment.json", exp_json)
    plots_experiment.fig10_settling(out / FIGURES["fig10"], exp_json["controllers"],
                                    title=f"{moves} simulated 5 mm moves (seed {seed}): mean (solid) ± 1 std (dashed) (Fig. 10)")
    wall = time.perf_counter() - t_start
    text = render_report(opt, ed, rs, exp_json, study, wall, f"{jax.local_device_count()} {jax.default_backend()}")
    from ...io_utils import atomic_path

    with atomic_path(out / "report.md") as tmp:
        tmp.write_text(text, encoding="utf-8")
    steps.done()

    print_summary(ed, exp_json, tol_fig, wall, out)
    return 0


# ---------------------------------------------------------------------------------------------- text


def _f(v: float | None, nd: int = 1, unit: str = "") -> str:
    return "—" if v is None else f"{v:.{nd}f}{unit}"


def print_summary(ed: dict, ex: dict, tols: list[str], wall: float, out: Path, file=sys.stdout) -> None:
    c = ex["controllers"]
    print(f"\nSimulated experiment, {ex['moves']} moves (seed {ex['seed']}): settling after the profile end [ms]", file=file)
    head = f"{'tol [nm]':>8} | {'PID mean±std':>15} | {'PI k_P/τ_d':>10} | {'NIASA mean±std':>15} | {'red. vs PID':>11} | {'vs PI':>6}"
    print(head, file=file)
    print("-" * len(head), file=file)
    for t in tols:
        p, q, n = c["pid"][t], c["pi_tau"][t], c["niasa"][t]
        print(f"{t:>8} | {_f(p['mean_ms']):>7} ± {_f(p['std_ms']):<5} | {_f(q['mean_ms']):>10} | "
              f"{_f(n['mean_ms']):>7} ± {_f(n['std_ms']):<5} | {_f(ex['reduction_pct'][t], 1, ' %'):>11} | "
              f"{_f(ex['reduction_pct_vs_pi_tau'][t], 0, ' %'):>6}", file=file)
    print("paper: 80.5–87.4 % reduction over 3–100 nm; Fig. 5 PID example settles to ±3 nm 188 ms after the profile end",
          file=file)
    print(f"\nSection V, τ_d = {ed['tau_ms']:g} ms: settling [ms] massless / with mass", file=file)
    tk = list(next(iter(ed["massless"].values())))
    print(f"{'δ':>6} | " + " | ".join(f"{k + ' nm':>15}" for k in tk), file=file)
    for d in ed["massless"]:
        print(f"{d:>6} | " + " | ".join(f"{_f(ed['massless'][d][k], 2):>6} / {_f(ed['with_mass'][d][k], 2):<6}" for k in tk),
              file=file)
    print(f"\nwrote {out}/ (report.md, JSON, figures) in {wall:.1f} s", file=file)


def _lo(d: dict) -> float | None:
    vals = [v for v in d.values() if v is not None]
    return min(vals) if vals else None


def _hi(d: dict) -> float | None:
    vals = [v for v in d.values() if v is not None]
    return max(vals) if vals else None


def _in_range(v: float | None, lo: float, hi: float) -> str:
    if v is None:
        return "n/a"
    return "inside" if lo <= v <= hi else ("above" if v > hi else "below")


def render_report(opt: dict, ed: dict, rs: dict, ex: dict, study: Study, wall: float, devices: str) -> str:
    """report.md: the reproduced numbers beside the paper's, what differs and why, the figures."""
    P = ex["paper"]
    c = ex["controllers"]
    tols = list(c["pid"])
    red = ex["reduction_pct"]
    lo, hi = _lo(red), _hi(red)
    t3 = tols[0]
    pid3, nia3 = c["pid"][t3], c["niasa"][t3]
    tm = ex["typical_move"]
    ki = ex["config"]["controller"]["ki_resolved_N_per_m_s"]
    kp = float(study.controller.kp_N_per_m)
    tau_d = float(study.controller.tau_d_s)
    cmd = f"niasa paper --out {opt['out']}" + (" --fast" if opt["fast"] else "") + \
        f" --moves {ex['moves']} --seed {ex['seed']} --deltas {','.join(s for s, _ in opt['deltas'])} --tau-ms {opt['tau_ms']:g}"
    L: list[str] = []
    a = L.append
    a("# NIASA paper, reproduced in simulation\n")
    a(f"Generated by `{cmd}` in {wall:.0f} s on {platform.node() or 'this host'} ({devices} device(s))."
      + (" **Fast variant (`--fast`): few moves and short horizons, numbers are for testing only.**" if opt["fast"] else "")
      + "\n")
    a("## Section VI: the experiment (Fig. 10)\n")
    a(f"{ex['moves']} simulated 5 mm moves up and down the 100 mm travel (m = 1.8 kg, 8 kHz, profile "
      f"{1e3 * study.move.duration_s:.0f} ms), each with its own Dahl σ (log-uniform 4–16 N/µm), F_C (≈ 0.62 N), "
      "initial friction state, start, direction and acceleration-feedforward mass error (uniform ±20 %). "
      "Controllers: the factory-like PID; the same PID with NIASA (σ̂ = 4 N/µm, F̂_C = 0.6 N, τ_d = 10 ms); and, "
      "as a second baseline, the same PID with the same-τ integral gain k_I = k_P/τ_d (NIASA with σ̂ = 0). "
      "Every controller sees the same moves. Settling: time after the profile end until the measured error "
      "stays within ±tol. Means and std are over settled moves (see settled fraction); ± after a mean is its "
      "standard error (std/√n), ± after a reduction is its paired standard error (delta method).\n")
    a("| tol [nm] | PID mean ± std [ms] | same-τ PI mean [ms] | PID + NIASA mean ± std [ms] | settled PID / NIASA | "
      "reduction vs PID | reduction vs same-τ PI | paper |")
    a("|---|---|---|---|---|---|---|---|")
    for i, t in enumerate(tols):
        p, q, n = c["pid"][t], c["pi_tau"][t], c["niasa"][t]
        se = ex["reduction_se_pct"][t]
        a(f"| {t} | {_f(p['mean_ms'])} (±{_f(p['sem_ms'])}) ± {_f(p['std_ms'])} | {_f(q['mean_ms'])} | "
          f"{_f(n['mean_ms'])} (±{_f(n['sem_ms'])}) ± {_f(n['std_ms'])} | "
          f"{100 * (p['settled_fraction'] or 0):.0f} % / {100 * (n['settled_fraction'] or 0):.0f} % | "
          f"**{_f(red[t], 1, ' %')}** ± {_f(se, 1)} | {_f(ex['reduction_pct_vs_pi_tau'][t], 1, ' %')} | "
          + (f"{P['reduction_pct_min']}–{P['reduction_pct_max']} % (range over 3–100 nm)" if i == 0 else "″") + " |")
    a("")
    a("**Against the paper.**\n")
    a(f"- Reduction of the mean settling time, PID → PID + NIASA, over ±{tols[0]} … ±{tols[-1]} nm: "
      f"**{_f(lo)}–{_f(hi)} %** here, against **{P['reduction_pct_min']}–{P['reduction_pct_max']} %** in the paper "
      f"(lower end {_in_range(lo, P['reduction_pct_min'], P['reduction_pct_max'])}, upper end "
      f"{_in_range(hi, P['reduction_pct_min'], P['reduction_pct_max'])} the paper's range). "
      f"The paired standard error of each reduction is {_f(_lo(ex['reduction_se_pct']))}"
      f"–{_f(_hi(ex['reduction_se_pct']))} percentage points at {ex['moves']} moves, "
      "so differences of a point or two are sampling noise; the paper gives no error bars on its reduction.")
    a(f"- PID settling to ±{t3} nm: mean **{_f(pid3['mean_ms'])} ms** (standard error {_f(pid3['sem_ms'])} ms, "
      f"std {_f(pid3['std_ms'])} ms, median {_f(pid3['median_ms'])} ms) against the **{P['fig5_pid_settle_3nm_ms']:.0f} ms** of "
      f"the paper's Fig. 5 example ({P['fig5_profile_end_ms']:.0f} ms → {P['fig5_settled_at_ms']:.0f} ms). The paper's 188 ms is "
      "one move, not a mean; our moves spread widely (std comparable to the mean), and our typical move (the one "
      f"closest to both the PID and the NIASA median, move {tm['index']}) settles in {_f(tm['pid']['settle_ms'])} ms with PID and "
      f"{_f(tm['niasa']['settle_ms'])} ms with PID + NIASA ({1e3 * study.move.duration_s:.0f} ms → "
      f"{_f(None if tm['pid']['settle_ms'] is None else 1e3 * study.move.duration_s + tm['pid']['settle_ms'], 0)} ms).")
    a(f"- PID + NIASA to ±{t3} nm: {_f(nia3['mean_ms'])} ± {_f(nia3['std_ms'])} ms; the ideal first-order response "
      f"(eq. 14, τ_d = {1e3 * tau_d:g} ms) needs τ_d·ln(|e(T)|/tol), e.g. {1e3 * tau_d * math.log(100 / 3):.0f} ms from 100 nm.")
    a("")
    a("**Why the numbers differ.**\n")
    a(f"- *The factory PID's integral gain is not in the paper.* Only k_P = 0.8 N/µm and k_D = 8.5e−4 N·s/µm are given "
      f"(Table I). Our \"factory\" choice puts the integrator zero one decade below the PD crossover: "
      f"k_I = {ki:.3g} N/(m·s) (integral time k_P/k_I = {1e3 * kp / ki:.1f} ms). The absolute PID times, and so the "
      "reduction, scale with that choice. The same-τ PI column (k_I = k_P/τ_d = "
      f"{kp / tau_d:.3g} N/(m·s)) shows NIASA's gain against a PID whose integral is as fast as NIASA's design "
      f"time constant: {_f(_lo(ex['reduction_pct_vs_pi_tau']))}–"
      f"{_f(_hi(ex['reduction_pct_vs_pi_tau']))} %.")
    a("- *The simulated friction is Dahl (i = 1) with σ and F_C drawn per move* over the measured range; the "
      "controller's model uses σ̂ = 4 N/µm, so the true stiffness is 1–4× the nominal (δ ∈ [0, 3]). Real "
      "crossed-roller bearings are not exactly Dahl and their parameters drift along the travel.")
    a("- *The feedforward mass error decides the regime* (NOTES.md, \"reversals during settling\"). With "
      "acceleration feedforward ±20 % off, each move ends with a small error of either sign, settling needs "
      "reversals, and the pre-rolling stiffness that NIASA's integral gain follows takes over — the paper's regime. "
      "Without feedforward, or with a perfect one, the stage creeps onto the target with saturated friction and NIASA "
      "is worth only a few percent over the same-τ PI (NOTES.md's single-move check). The paper does not state its "
      "drive's feedforward, so our ±20 % is a choice.")
    big = tols[-1]
    a(f"- *The trend over tolerance.* Here the reduction grows with the tolerance, from {_f(red[tols[0]])} % at "
      f"±{tols[0]} nm to {_f(red[big])} % at ±{big} nm. At ±{big} nm "
      f"{100 * c['niasa'][big]['inside_at_profile_end_fraction']:.0f} % of the NIASA moves and "
      f"{100 * c['pid'][big]['inside_at_profile_end_fraction']:.0f} % of the PID moves are already inside the band "
      "when the profile ends (settling time 0), so the mean there is a ratio of small numbers set by the PID's slow "
      f"tail (PID median {_f(c['pid'][big]['median_ms'])} ms, 95th percentile {_f(c['pid'][big]['p95_ms'])} ms). "
      "The paper does not say at which tolerance its 80.5 % and 87.4 % fall, so only the range can be compared.")
    paper_moves = P["moves"]
    as_paper = "as in the paper" if ex["moves"] == paper_moves else f"the paper has {paper_moves}"
    a(f"- *Sampling:* {ex['moves']} moves ({as_paper}) leave a standard error on each mean (column ± above); "
      "another seed moves the reductions by about that much.")
    a("- *No encoder noise, no motor/amplifier dynamics*, and a cycloidal profile standing in for Fig. 4's.")
    a("")
    a(f"![Fig. 10](./{FIGURES['fig10']})\n")
    a(f"Fig. 11 (typical move {tm['index']}: σ = {tm['pid']['sigma_N_per_um']:.1f} N/µm, F_C = {tm['pid']['f_c_N']:.2f} N, "
      f"feedforward mass error {100 * tm['pid']['mass_error']:+.0f} %, error at the profile end "
      f"{tm['pid']['error_at_profile_end_nm']:.0f} nm with PID, {tm['niasa']['error_at_profile_end_nm']:.0f} nm with NIASA; "
      f"{tm['pid']['reversals']} / {tm['niasa']['reversals']} reversals after the profile end). The ideal response starts "
      "from NIASA's error at the profile end.\n")
    a(f"![Fig. 11](./{FIGURES['fig11']})\n")
    a("Fig. 5: motor force u, inertial part m·ẍ (from the traced velocity) and frictional part u − m·ẍ of the same move; "
      "dotted: the simulator's true F_r. As in the paper, inertia dominates during the move and friction during settling.\n")
    a(f"![Fig. 5](./{FIGURES['fig5']})\n")
    a("Fig. 6: force against position error while settling — the partial hysteresis loops of pre-rolling friction.\n")
    a(f"![Fig. 6](./{FIGURES['fig6']})\n")
    a("## Section V: error-dynamics simulations (Figs. 7, 8)\n")
    tk = list(next(iter(ed["massless"].values())))
    a(f"Table I (m = 1.5 kg, σ̂ = 8 N/µm, F_C = 1 N, k_P = 0.8 N/µm, k_D = 8.5e−4 N·s/µm, e0 = 62.5 nm from rest), "
      f"τ_d = {ed['tau_ms']:g} ms, RK4 with h = 10 µs, true stiffness σ̂(1 + δ). Settling time [ms] to each tolerance; "
      "with mass uses the corrected third-order eqs. 37/38 (docs/paper.md). The paper shows these as curves only "
      "(no numbers); the ideal e0·exp(−t/τ_d) needs τ_d·ln(e0/tol).\n")
    a("| δ | " + " | ".join(f"massless {k} nm" for k in tk) + " | " + " | ".join(f"with mass {k} nm" for k in tk) + " |")
    a("|---|" + "---|" * (2 * len(tk)))
    for d in ed["massless"]:
        a(f"| {d} | " + " | ".join(_f(ed["massless"][d][k], 2) for k in tk) + " | "
          + " | ".join(_f(ed["with_mass"][d][k], 2) for k in tk) + " |")
    a("| ideal | " + " | ".join(_f(float(ed["tau_ms"]) * math.log(62.5 / float(k)), 2) for k in tk) + " | " + " | " * (len(tk) - 1) + " |")
    a("")
    a("Against the paper's claims: the massless case with δ = 0 is the ideal response (same numbers as the ideal row); "
      "massless δ = −0.5 settles faster than ideal (\"increased settling rate\"); with mass δ = −0.5 rings and settles "
      "later; δ ∈ {0, 0.5, 1} converge in similar times with and without mass.\n")
    a(f"![Fig. 7](./{FIGURES['fig7']})\n")
    a(f"![Fig. 8](./{FIGURES['fig8']})\n")
    wm = rs["with_mass"]
    a(f"Robust stability (robust_stability.json): massless, every δ in {rs['massless']['delta']} converges monotonically "
      f"({'yes' if all(rs['massless']['converged']) and all(rs['massless']['monotone']) else 'NO'}); with mass, the "
      f"δ × τ_d map below (settling to ±{wm['tol_nm']:g} nm within {wm['horizon_ms']:g} ms; diverged cells: "
      f"{sum(sum(bool(x) for x in row) for row in wm['diverged'])} of {len(wm['delta']) * len(wm['tau_ms'])}).\n")
    a(f"![robust-stability map](./{FIGURES['map']})\n")
    a(f"![Fig. 3](./{FIGURES['fig3']})\n")
    return "\n".join(L) + "\n"
