r"""Does NIASA hold when friction is not Dahl?  Mismatch maps over the fleet (``niasa robustness``).

For each *truth* (the plant's friction model: Dahl, Dahl with i = 2, LuGre, Maxwell-slip, GMS,
position-dependent Dahl) and each point of two maps,

- **δ × τ_d**: the controller's σ̂ = (1 + δ)·σ of each trial's own truth (the paper's multiplicative
  mismatch, eqs. 29–34, applied stage by stage), F̂_C = F_C;
- **F̂_C error × τ_d**: F̂_C = (1 + ε)·F_C, σ̂ = σ;

this runs a Monte Carlo of the fleet (``trials`` moves, σ, F_C, mass, feedforward error ... drawn
per trial as in ``niasa montecarlo``; the same trials at every point and for every truth), all points
of a truth batched through one compiled program (:mod:`niasa_jax.engine.grid`).  The factory PID baseline
does not depend on the grid: it runs once per truth on ``pid_trials`` ≥ ``trials`` of the same
trials.  A third, one-point "map" is the paper's *deployed* controller (fixed σ̂ = 4 N/µm,
F̂_C = 0.6 N, τ_d = 10 ms: the config's controller) on the same fleet.

Statistics per point and tolerance follow ``niasa montecarlo``: ``mean_ms`` over settled trials,
``p95_ms`` counting unsettled trials as longer than the record (None when the quantile falls on
one), ``unsettled_fraction``, ``reduction_pct`` = 100 (1 − mean/mean_PID), and ``mean_ci95_rel``,
the half-width of the 95 % confidence interval of the mean relative to it (1.96 s/√n/mean).
"""

from __future__ import annotations

import math
import time
from typing import Any, Callable, Sequence

import numpy as np

# name -> config overrides of the truth (on top of the study's config)
TRUTHS: dict[str, dict[str, Any]] = {
    "dahl": {"friction": {"model": "dahl"}},
    "dahl_i2": {"friction": {"model": "dahl_shape", "shape": 2.0}},
    "lugre": {"friction": {"model": "lugre"}},
    "maxwell_slip": {"friction": {"model": "maxwell_slip"}},
    "gms": {"friction": {"model": "gms"}},
    "dahl_position": {"friction": {"model": "dahl_position"}},
}
TRUTH_LABELS = {"dahl": "Dahl (i = 1, the model NIASA assumes)", "dahl_i2": "Dahl, shape i = 2", "lugre": "LuGre",
                "maxwell_slip": "Maxwell-slip (8 elements)", "gms": "generalized Maxwell-slip + Stribeck",
                "dahl_position": "Dahl with σ(x), F_C(x) along the travel"}
# The five kinds; Maxwell-slip as its generalized form with a Stribeck curve (gms), the plain
# elastoplastic one on request (truths=[..., "maxwell_slip"]).
DEFAULT_TRUTHS = ("dahl", "dahl_i2", "lugre", "gms", "dahl_position")
DEFAULT_TRIALS = 600  # per grid point: the median cell's NIASA mean at ±3 … ±10 nm to ±5 % at 95 % confidence
DELTAS = (-0.75, -0.5, -0.25, 0.0, 0.5, 1.0, 2.0)
F_C_ERRORS = (-0.3, -0.15, 0.0, 0.15, 0.3)
TAUS_MS = (2.0, 4.0, 7.0, 10.0, 15.0, 25.0)
MAPS = ("delta_tau", "f_c_error_tau")
STATS = ("mean_ms", "p95_ms", "unsettled_fraction", "reduction_pct", "mean_ci95_rel")


def truth_study(study: Any, truth: str) -> Any:
    """The :class:`niasa_jax.Study` with the plant's friction replaced by ``truth``'s (validated)."""
    return study.replace(**TRUTHS[truth])


def grid_points(deltas, f_c_errors, taus_ms) -> tuple[list[dict[str, float]], dict[str, np.ndarray]]:
    """The controller settings of both maps and the deployed point, and where each map's cells are
    in that list (``index[map]`` has the map's shape [rows, τ_d])."""
    points: list[dict[str, float]] = []
    seen: dict[tuple[float, float, float], int] = {}

    def add(delta: float, eps: float, tau_ms: float) -> int:
        key = (delta, eps, tau_ms)
        if key not in seen:
            seen[key] = len(points)
            points.append({"tau_d": tau_ms * 1e-3, "sigma_scale": 1.0 + delta, "sigma_offset": 0.0,
                           "f_c_scale": 1.0 + eps, "f_c_offset": 0.0})
        return seen[key]

    index = {"delta_tau": np.array([[add(d, 0.0, t) for t in taus_ms] for d in deltas]),
             "f_c_error_tau": np.array([[add(0.0, e, t) for t in taus_ms] for e in f_c_errors])}
    points.append({})  # deployed: the config's own fixed σ̂, F̂_C, τ_d
    index["deployed"] = np.array(len(points) - 1)
    return points, index


def point_stats(settle_time_s: np.ndarray, pid_mean_ms: float | None) -> dict[str, float | None]:
    """Statistics of one point's settling times [s] (+inf = unsettled) at one tolerance."""
    from ..engine.batch import summarize_tolerance

    s = summarize_tolerance(settle_time_s)
    ok = np.isfinite(settle_time_s)
    ci = None
    if ok.sum() > 1 and s["mean_ms"]:
        ci = 1.96 * s["std_ms"] / math.sqrt(ok.sum()) / s["mean_ms"]
    red = None if (pid_mean_ms in (None, 0) or s["mean_ms"] is None) else 100.0 * (1.0 - s["mean_ms"] / pid_mean_ms)
    return {"mean_ms": s["mean_ms"], "p95_ms": s["p95_ms"], "unsettled_fraction": 1.0 - s["settled_fraction"],
            "reduction_pct": red, "mean_ci95_rel": ci}


def run_truth(study: Any, truth: str, *, trials: int, pid_trials: int, seed: int, deltas, f_c_errors, taus_ms,
              progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Both maps, the deployed point and the PID baseline for one truth (JSON-ready).

    The baseline is :func:`niasa_jax.montecarlo` of the truth's study (``controllers="pid"``); the
    grid runs through the same engine with :mod:`niasa_jax.engine.grid` (the public API has no grids)."""
    from ..engine.runner import montecarlo
    from ..engine.fleet import run_study
    from ..engine.batch import tolerance_key

    tstudy = truth_study(study, truth)
    tol_nm = tstudy.tolerances_nm
    pid = montecarlo(tstudy, trials=pid_trials, seed=seed, controllers="pid", keep_trials=False,
                     progress=progress if progress is not None else False).summary["pid"]
    points, index = grid_points(deltas, f_c_errors, taus_ms)
    st = run_study(tstudy, ["niasa"], trials, seed, grid=points, keep_trials=("settle_time",),
                   progress=progress)["per_trial"]["niasa"]["settle_time"]  # [point, trial, tolerance]
    out: dict[str, Any] = {"label": TRUTH_LABELS.get(truth, truth), "overrides": TRUTHS[truth], "pid": {}, "niasa": {}}
    for j, t in enumerate(tol_nm):
        key = tolerance_key(t)
        ps = pid[key]
        out["pid"][key] = {"mean_ms": ps["mean_ms"], "p95_ms": ps["p95_ms"],
                           "unsettled_fraction": 1.0 - ps["settled_fraction"], "trials": pid_trials}
        per_point = [point_stats(st[k, :, j], ps["mean_ms"]) for k in range(len(points))]
        entry: dict[str, Any] = {}
        for name in MAPS:
            idx = index[name]
            entry[name] = {s: [[per_point[k][s] for k in row] for row in idx] for s in STATS}
        entry["deployed"] = per_point[int(index["deployed"])]
        out["niasa"][key] = entry
    return out


def maps(study: Any = None, truths: Sequence[str] | None = None, *, trials: int | None = None,
         pid_trials: int | None = None, seed: int = 0, deltas: Sequence[float] = DELTAS,
         f_c_errors: Sequence[float] = F_C_ERRORS, taus_ms: Sequence[float] = TAUS_MS,
         progress: bool | Callable[[int], None] = False) -> dict[str, Any]:
    """The robustness maps of ``study``'s fleet for each truth: the ``robustness.json`` document.

    ``niasa robustness`` is this function plus files (JSON, :func:`report_markdown`, heat maps).
    ``truths``: names out of :data:`TRUTHS` (default the command's five); ``trials`` per grid point
    (default 600), ``pid_trials`` for each PID baseline (default max(2000, trials)); ``deltas``
    (δ = σ̂/σ − 1 > −1), ``f_c_errors`` (ε = F̂_C/F_C − 1 > −1), ``taus_ms`` (τ_d > 0 [ms]) are the
    grid axes; ``progress``: True for a bar on stderr, or a callable given each chunk's trial count.
    Every truth's study is built (and validated) before anything runs.  Runs in float64.
    """
    import jax

    from ..config.study import Study
    from ..errors import NiasaError
    from ..progress import Progress

    study = Study() if study is None else study
    if not isinstance(study, Study):
        raise NiasaError(f"study must be a niasa_jax.Study, got {type(study).__name__}")
    truths = list(DEFAULT_TRUTHS if truths is None else truths)
    bad = [t for t in truths if t not in TRUTHS]
    if bad or not truths or len(set(truths)) != len(truths):
        raise NiasaError(f"--truths / truths: unknown or repeated truth(s) {', '.join(bad) or ', '.join(truths) or '(none given)'}; "
                         f"expected distinct names out of {', '.join(TRUTHS)}")
    for name, axis, low in (("deltas", deltas, -1.0), ("f-c-errors", f_c_errors, -1.0), ("tau-ms", taus_ms, 0.0)):
        if not len(axis) or not all(math.isfinite(v) and v > low for v in axis):
            raise NiasaError(f"--{name} / {name.replace('-', '_')}: expected finite numbers > {low:g}, got {list(axis)}")
    trials = DEFAULT_TRIALS if trials is None else trials
    pid_trials = max(2000, trials) if pid_trials is None else pid_trials
    for name, v in (("trials", trials), ("pid_trials", pid_trials)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise NiasaError(f"{name} must be a positive integer, got {v!r}")
    deltas, f_c_errors, taus_ms = (tuple(float(v) for v in a) for a in (deltas, f_c_errors, taus_ms))
    for truth in truths:  # fail on a bad combination before spending the compute
        truth_study(study, truth)
    n_points = len(grid_points(deltas, f_c_errors, taus_ms)[0])
    total = len(truths) * (pid_trials + n_points * trials)
    t0 = time.perf_counter()
    bar = Progress(total, "trials", enabled=None if progress is True else False)
    out_truths = {}
    with jax.enable_x64(True), bar:
        for truth in truths:
            out_truths[truth] = run_truth(study, truth, trials=trials, pid_trials=pid_trials, seed=seed, deltas=deltas,
                                          f_c_errors=f_c_errors, taus_ms=taus_ms,
                                          progress=progress if callable(progress) else bar.update)
    return {"axes": {"delta": list(deltas), "f_c_error": list(f_c_errors), "tau_d_ms": list(taus_ms),
                     "tolerances_nm": study.tolerances_nm},
            "trials": trials, "pid_trials": pid_trials, "seed": seed, "seconds": time.perf_counter() - t0,
            "settings": n_points, "trial_steps": total * study.n_steps,
            "deployed_controller": {k: study.controller.to_dict()[k] for k in ("tau_d_s", "sigma_hat_N_per_m", "f_c_hat_N")},
            "truths": out_truths}


def _cells(res: dict[str, Any], truth: str, tol: str, name: str, stat: str) -> np.ndarray:
    return np.array([[np.nan if v is None else v for v in row] for row in res["truths"][truth]["niasa"][tol][name][stat]],
                    dtype=float)


def _span(v: np.ndarray, fmt: str) -> str:
    lo, hi = float(np.nanmin(v)), float(np.nanmax(v))
    return fmt.format(lo) if fmt.format(lo) == fmt.format(hi) else f"{fmt.format(lo)} … {fmt.format(hi)}"


def _what(red: np.ndarray, uns: np.ndarray) -> str:
    """How a set of broken cells breaks: unsettled shares, and/or the lowest reduction."""
    out = []
    if np.any(uns > 0):
        out.append(f"{_span(100 * uns[uns > 0], '{:.1f}')} % unsettled")
    low = red[(uns == 0) & ~(red >= 50)]
    if low.size:
        out.append(f"reduction {_span(low, '{:.0f}')} %")
    return "; ".join(out)


def report_markdown(res: dict[str, Any]) -> str:
    """``report.md``: where the paper's robustness claim holds and where it breaks, with numbers."""
    ax = res["axes"]
    deltas, eps, taus = np.array(ax["delta"]), np.array(ax["f_c_error"]), np.array(ax["tau_d_ms"])
    tols = list(next(iter(res["truths"].values()))["pid"])
    i_tau10 = int(np.argmin(np.abs(taus - 10.0)))
    i_d0, i_e0 = int(np.argmin(np.abs(deltas))), int(np.argmin(np.abs(eps)))
    in_claim = (deltas >= -0.5) & (deltas <= 1.0)
    L: list[str] = []
    a = L.append
    a("# NIASA robustness: mismatch maps over the fleet\n")
    a(f"{res['trials']} trials per grid point, {res['pid_trials']} for the PID baseline, seed {res['seed']}; "
      f"{res['seconds']:.0f} s. Grid: δ ∈ {ax['delta']} (σ̂ = (1 + δ)·σ of each stage's own truth), "
      f"F̂_C error ε ∈ {ax['f_c_error']} (F̂_C = (1 + ε)·F_C), τ_d ∈ {ax['tau_d_ms']} ms. "
      "Mean settling times are over settled trials, always read with the unsettled fraction; "
      "reduction = 100 (1 − mean_NIASA/mean_PID), the same trials.\n")
    a("**The paper's claims**: (i) Section V — the error converges for every δ ∈ [−0.5, 1] in similar time; "
      "(ii) Section VI — PID + NIASA cuts the mean settling time of the factory PID by 80.5 – 87.4 % "
      "(±3 … ±100 nm). Below, *holds* means: every trial settles and the reduction stays ≥ 50 %; "
      "*breaks*: some trials do not settle within the record, or NIASA is slower than the PID.\n")
    a("## At the paper's operating point (δ = 0, ε = 0, τ_d = 10 ms) and with the deployed controller\n")
    a("| truth | " + " | ".join(f"±{t} nm: reduction (deployed)" for t in tols) + " |")
    a("|---|" + "---|" * len(tols))
    for truth, tr in res["truths"].items():
        cells = []
        for t in tols:
            r = _cells(res, truth, t, "delta_tau", "reduction_pct")[i_d0, i_tau10]
            dep = tr["niasa"][t]["deployed"]["reduction_pct"]
            cells.append(f"{r:.1f} % ({'–' if dep is None else f'{dep:.1f} %'})")
        a(f"| {tr['label']} | " + " | ".join(cells) + " |")
    a("")
    a("## Over the paper's mismatch range δ ∈ [−0.5, 1], τ_d = 10 ms\n")
    a("| truth | tolerance | mean NIASA [ms] over δ (min … max) | reduction (min … max) | unsettled (max) | verdict |")
    a("|---|---|---|---|---|---|")
    for truth, tr in res["truths"].items():
        for t in tols:
            mean = _cells(res, truth, t, "delta_tau", "mean_ms")[in_claim, i_tau10]
            red = _cells(res, truth, t, "delta_tau", "reduction_pct")[in_claim, i_tau10]
            uns = _cells(res, truth, t, "delta_tau", "unsettled_fraction")[in_claim, i_tau10]
            ok = bool(np.all(uns == 0) and np.all(red >= 50))
            a(f"| {tr['label']} | ±{t} nm | {np.nanmin(mean):.1f} … {np.nanmax(mean):.1f} | "
              f"{np.nanmin(red):.1f} … {np.nanmax(red):.1f} % | {100 * np.nanmax(uns):.1f} % | {'holds' if ok else 'breaks'} |")
    a("")
    a("## Where it breaks (whole grid)\n")
    a("Per truth and tolerance, the τ_d columns with a broken cell and which mismatches break there "
      "(unsettled: share of trials not settled within the record; otherwise the reduction below 50 %).\n")
    for truth, tr in res["truths"].items():
        lines = []
        for t in tols:
            parts = []
            for name, rows, rlabel in (("delta_tau", deltas, "δ"), ("f_c_error_tau", eps, "ε")):
                red = _cells(res, truth, t, name, "reduction_pct")
                uns = _cells(res, truth, t, name, "unsettled_fraction")
                bad = (uns > 0) | ~(red >= 50)
                for j in np.nonzero(bad.any(axis=0))[0]:
                    i = np.nonzero(bad[:, j])[0]
                    where = (f"every {rlabel}" if len(i) == len(rows) else
                             f"{rlabel} = {rows[i[0]]:+g}" if len(i) == 1 else f"{rlabel} ∈ {{{', '.join(f'{rows[k]:+g}' for k in i)}}}")
                    parts.append(f"τ_d = {taus[j]:g} ms, {where} ({_what(red[i, j], uns[i, j])})")
            lines.append(f"  - ±{t} nm: " + ("holds everywhere" if not parts else "; ".join(parts)))
        a(f"- **{tr['label']}**")
        L.extend(lines)
    a("")
    a("Precision of the NIASA means (95 % confidence half-width relative to the mean, over the cells where "
      "every trial settled; each grid cell once):\n")
    a("| tolerance | median | 90th percentile | cells beyond ±5 % |")
    a("|---|---|---|---|")
    for t in tols:
        ci = []
        for truth in res["truths"]:
            entry = res["truths"][truth]["niasa"][t]
            for name, keep in (("delta_tau", deltas == deltas), ("f_c_error_tau", eps != 0)):
                c = _cells(res, truth, t, name, "mean_ci95_rel")[keep]
                u = _cells(res, truth, t, name, "unsettled_fraction")[keep]
                ci += list(c[(u == 0) & np.isfinite(c)])
        if ci:
            ci_a = np.asarray(ci)
            a(f"| ±{t} nm | {100 * np.median(ci_a):.1f} % | {100 * np.percentile(ci_a, 90):.1f} % | "
              f"{int(np.sum(ci_a > 0.05))} of {ci_a.size} |")
    a("\nThe means at ±50 and ±100 nm are a few milliseconds with many trials settling at once (0 ms), so a "
      "relative precision there needs far more trials; raise --trials for them.\n")
    a("Heat maps: `maps/<truth>_<tol>nm.png` (rows: the δ map and the ε map; columns: mean, p95, reduction, "
      "unsettled fraction); overview `robustness.png`.\n")
    return "\n".join(L) + "\n"
