r"""Uncertainty, identifiability, the nominal-model file and the report figure.

95 % intervals come from the Gauss–Newton curvature of the force residuals $r(p)$ at the optimum:
$J = \partial r/\partial u$ (``jax.jacfwd``: one forward pass through the Dahl scan with one tangent
per fitted parameter), taken in the fit's coordinates $u$ — $\log p$ for σ, F_C, m and $p/s$ for the
linear b and offset — and

$$\operatorname{Cov}(u) = \kappa\,s^2\,(J^\top J)^{-1},\qquad s^2 = \frac{\sum r^2}{N - k},\qquad
\kappa = 1 + 2\sum_{\ell \ge 1}\rho_\ell .$$

κ corrects for the residuals being strongly autocorrelated (closed-loop data, filtered
derivatives): ρ_ℓ is their autocorrelation, summed over the initial run with ρ_ℓ > 0.05, so the
effective number of independent samples is N/κ.  The interval is formed in $u$ and mapped back
(exponentiated for the log parameters), so it is always positive for σ, F_C and m.

A fitted parameter is **not identified** when any of these holds:

* its 95 % relative half-width exceeds 50 % (log parameters: 1.96·sd of log p; b and offset:
  1.96·sd relative to max(|p|, reference), reference F̂_C for the offset and F̂_C/rms(ẋ) for b);
* the curvature is numerically zero (an eigenvalue of the scaled $J^\top J$ below 1e−12 of the largest);
* the loss is insensitive: changing the parameter by ×2 and ×½ (b, offset: ± reference) raises the
  mean squared residual by less than its own sampling scatter $\mathrm{MSE}\sqrt{2\kappa/N}$;
* σ only: fewer than ``MIN_PREROLLING_REVERSALS`` reversals whose pre-rolling transition
  (displacement up to 3 F_C/σ from the reversal) is resolved by at least 5 moving samples.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .fit import FitOptions, FitResult, _reversal_starts
from .logs import count_reversals
from .model import PARAM_NAMES, PARAM_UNITS, ModelParams, Prepared, dahl_force, predict_force, residuals

MAX_REL_HALF_WIDTH = 0.5
MIN_PREROLLING_REVERSALS = 10
TRANSITION_WIDTHS = 3.0  # pre-rolling transition: displacement up to this many F_C/σ
MIN_TRANSITION_SAMPLES = 5
JSON_NAMES = {"sigma": "sigma", "f_c": "f_c", "mass": "mass", "viscous": "viscous", "offset": "force_offset"}


def _np_traj(prep: Prepared):
    return jax.tree.map(jnp.asarray, prep.traj)


def autocorrelation_factor(r: np.ndarray, threshold: float = 0.05) -> float:
    """κ = 1 + 2 Σ ρ_ℓ over the initial run of lags with ρ_ℓ > ``threshold`` (≥ 1)."""
    r = np.asarray(r, np.float64)
    r = r - r.mean()
    n = r.size
    if n < 4 or not np.any(r):
        return 1.0
    m = 1 << int(math.ceil(math.log2(2 * n)))
    f = np.fft.rfft(r, m)
    ac = np.fft.irfft(f * np.conj(f), m)[: n // 2]
    rho = ac / ac[0]
    below = np.nonzero(rho[1:] <= threshold)[0]
    k = int(below[0]) if below.size else rho.size - 1
    return float(max(1.0, 1.0 + 2.0 * rho[1 : 1 + k].sum()))


def counting_position(prep: Prepared, counts: float = 3.0) -> np.ndarray:
    """The encoder position through a play operator of ``counts`` encoder counts: its reversals
    are real reversals, not quantisation chatter or filter ripple (as in ``niasa inspect``)."""
    from .model import play_operator

    return play_operator(prep.position, counts * prep.quantum_m)


def sigma_excitation(prep: Prepared, sigma: float, f_c: float) -> dict:
    """How well the log excites σ: reversals of the encoder position (3-count play operator), how
    many of them have their pre-rolling transition (0 … 3 F_C/σ) resolved by ≥ 5 moving samples,
    and how many are small (the whole excursion to the next reversal < 3 F_C/σ)."""
    width = TRANSITION_WIDTHS * f_c / sigma if sigma > 0 else math.inf
    xc = counting_position(prep)
    starts, dirs = _reversal_starts(xc)
    ends = np.append(starts[1:], xc.size)
    moving = np.concatenate([[False], np.diff(xc) != 0])
    resolved = small = 0
    for k, s, e in zip(starts, dirs, ends):
        disp = s * (xc[k:e] - xc[k - 1])
        inside = disp <= width
        if np.count_nonzero(inside & moving[k:e]) >= MIN_TRANSITION_SAMPLES:
            resolved += 1
        if disp.max(initial=0.0) < width:
            small += 1
    return {"branch_reversals": int(starts.size), "prerolling_resolved": int(resolved), "small_reversals": int(small),
            "transition_width_m": float(width), "min_prerolling_reversals": MIN_PREROLLING_REVERSALS}


def analyse(prep: Prepared, res: FitResult, opts: FitOptions) -> dict:
    """Intervals and identifiability for one fitted log; returns a JSON-ready ``parameters`` dict
    plus diagnostics."""
    traj = _np_traj(prep)
    p = np.asarray(res.params, np.float64)
    mask = opts.fit_mask()
    fixed_names = {n for n, _ in opts.fixed}
    names = [n for n, m in zip(PARAM_NAMES, mask) if m]
    idx = [PARAM_NAMES.index(n) for n in names]
    w = prep.traj.weight
    N = float(w.sum())
    vrms = float(np.sqrt(np.sum(w * prep.traj.velocity**2) / max(N, 1.0))) or 1.0
    ref = {"offset": abs(p[1]) or 1.0, "viscous": (abs(p[1]) or 1.0) / vrms}
    # fit coordinates u: log p for the positive ones, p / ref for the linear ones
    du = np.array([p[i] if PARAM_NAMES[i] in ("sigma", "f_c", "mass") else ref[PARAM_NAMES[i]] for i in range(5)])

    def r_of(pv):
        return residuals(ModelParams(*(pv[i] for i in range(5))), traj)

    pj = jnp.asarray(p)
    r = np.asarray(r_of(pj))
    rss = float(np.sum(r * r))
    k = len(idx)
    s2 = rss / max(N - k, 1.0)
    kappa = autocorrelation_factor(r[w > 0])
    out: dict[str, Any] = {}
    diag: dict[str, Any] = {"kappa_autocorrelation": kappa, "effective_samples": N / kappa, "residual_variance_N2": s2}
    cov = None
    if k:
        tang = jnp.asarray(np.eye(5)[idx] * du[idx][:, None])  # (k, 5): d p / d u
        J = np.asarray(jax.vmap(lambda t: jax.jvp(r_of, (pj,), (t,))[1])(tang)).T  # (n, k)
        JtJ = J.T @ J
        ev = np.linalg.eigvalsh(JtJ) if k else np.zeros(0)
        diag["curvature_eigenvalues"] = ev.tolist()
        zero_curv = ev.min() <= 1e-12 * max(ev.max(), 1e-300)
        diag["curvature_singular"] = bool(zero_curv)
        cov = kappa * s2 * np.linalg.pinv(JtJ, rcond=1e-12, hermitian=True)
    mse = rss / max(N, 1.0)
    noise = mse * math.sqrt(2.0 * kappa / max(N, 1.0))
    diag["loss_noise_N2"] = noise
    lossf = jax.jit(lambda pv: jnp.sum(r_of(pv) ** 2) / max(N, 1.0))

    for i, name in enumerate(PARAM_NAMES):
        entry: dict[str, Any] = {"value": float(p[i]), "unit": PARAM_UNITS[name], "ci95": None, "identified": False}
        if name in fixed_names or not mask[i]:
            entry["fixed"] = True
            entry["reason"] = "fixed by the user" if name in fixed_names else "not fitted (--fit)"
            out[JSON_NAMES[name]] = entry
            continue
        j = idx.index(i)
        sd_u = float(math.sqrt(max(cov[j, j], 0.0))) if cov is not None else math.inf
        h = 1.96 * sd_u
        reasons = []
        if name in ("sigma", "f_c", "mass"):
            lo, hi = p[i] * math.exp(-h), p[i] * math.exp(h) if h < 700 else math.inf
            rel = h
            trials = [p[i] * 2.0, p[i] * 0.5]
        else:
            lo, hi = p[i] - h * ref[name], p[i] + h * ref[name]
            rel = h * ref[name] / max(abs(p[i]), ref[name])
            trials = [p[i] + ref[name], p[i] - ref[name]]
        rises = []
        for tv in trials:
            q = p.copy()
            q[i] = tv
            rises.append(float(lossf(jnp.asarray(q))) - mse)
        entry["rel_half_width"] = float(rel)
        entry["loss_rise_N2"] = rises
        if not math.isfinite(rel) or rel > MAX_REL_HALF_WIDTH:
            reasons.append(f"95% interval too wide (relative half-width {rel:.3g} > {MAX_REL_HALF_WIDTH})")
        if diag.get("curvature_singular") and abs(sd_u) * 1.96 > 0.05:
            reasons.append("curvature numerically zero")
        if min(rises) < noise:
            reasons.append(f"loss insensitive: x2 / x0.5 changes the MSE by {min(rises):.3g} N^2 < noise {noise:.3g} N^2")
        if name == "sigma":
            exc = sigma_excitation(prep, float(p[0]), float(p[1]))
            entry["excitation"] = exc
            if exc["prerolling_resolved"] < MIN_PREROLLING_REVERSALS:
                reasons.append(
                    f"only {exc['prerolling_resolved']} reversal(s) with a resolved pre-rolling transition "
                    f"(0..{TRANSITION_WIDTHS:g} F_C/sigma = {exc['transition_width_m']:.3g} m, >= {MIN_TRANSITION_SAMPLES} moving samples); "
                    f"need >= {MIN_PREROLLING_REVERSALS}"
                )
        if math.isfinite(lo) and math.isfinite(hi):
            entry["ci95"] = [float(lo), float(hi)]
        entry["identified"] = not reasons
        if reasons:
            entry["reason"] = "; ".join(reasons)
        out[JSON_NAMES[name]] = entry
    return {"parameters": out, "diagnostics": diag}


def log_summary(log_info: dict, prep: Prepared) -> dict:
    """The ``log`` block: path, samples, duration, reversals (3-count hysteresis), rate, segments."""
    q = prep.quantum_m
    n_rev, _ = count_reversals(prep.position, 3.0 * q) if q > 0 else (0, None)
    return {
        "path": log_info.get("path"), "samples": int(prep.position.size), "duration_s": float(prep.t[-1] - prep.t[0]),
        "reversals": int(n_rev), "reversal_hysteresis_m": 3.0 * q, "sample_rate_hz": prep.sample_rate_hz,
        "encoder_quantum_m": q, "cutoff_hz": prep.cutoff_hz, "segments": log_info.get("segments"),
        "gaps": log_info.get("gaps", 0), "used_samples": int(prep.traj.weight.sum()),
    }


def fit_block(res: FitResult, opts: FitOptions) -> dict:
    """The ``fit`` block of one result."""
    return {
        "rmse_N": math.sqrt(res.mse), "relative_error": math.sqrt(res.objective), "iterations": res.iterations,
        "adam_steps": opts.adam_steps, "converged": res.converged, "gradient_norm": res.gnorm,
        "criterion": f"L-BFGS stops at ||grad|| < {opts.gtol:g} or relative loss change < {opts.ftol:g} (objective = MSE / mean force^2), max {opts.max_iter} iterations",
        "seconds": res.seconds, "starts": int(len(res.start_objectives)), "best_start": res.start,
        "start_relative_errors": [math.sqrt(v) if math.isfinite(v) else None for v in np.asarray(res.start_objectives, float).tolist()],
        "initial_guess": {JSON_NAMES[n]: float(v) for n, v in zip(PARAM_NAMES, res.init)}, "notes": res.notes,
    }


def nominal_block(entry: dict | None, *, several: bool = False) -> dict:
    """The top-level ``nominal`` block ``niasa montecarlo --nominal`` reads.

    Usable only if the fit converged and both σ and F_C are identified; with several logs the
    pooled fit (``entry``) is used, and without one the block refuses with a reason.
    """
    if entry is None:
        return {"sigma_hat_N_per_m": None, "f_c_hat_N": None, "usable": False,
                "reason": "several logs were fitted separately; rerun with --pooled to get one nominal model" if several else "no fit"}
    ps = entry["parameters"]
    reasons = []
    if not entry["fit"]["converged"]:
        reasons.append("the fit did not converge")
    for n in ("sigma", "f_c"):
        if not ps[n]["identified"]:
            reasons.append(f"{n} not identified ({ps[n].get('reason', '')})")
    return {
        "sigma_hat_N_per_m": ps["sigma"]["value"], "f_c_hat_N": ps["f_c"]["value"], "usable": not reasons,
        "reason": "; ".join(reasons) if reasons else ("pooled fit: converged, sigma and f_c identified" if several else "converged, sigma and f_c identified"),
        "source": "pooled" if several else "single log",
    }


# ----------------------------------------------------------------------------------------------
# figure


def plot_report(path: str, items: list[tuple[str, Prepared, np.ndarray]], *, max_loops: int = 6) -> None:
    """Report figure: measured vs predicted force, force–displacement loops after reversals with the
    fitted Dahl model over them (paper Fig. 6), residuals.  One row per log."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from niasa_jax.io_utils import savefig_atomic

    fig, axes = plt.subplots(len(items), 3, figsize=(15, 3.6 * len(items)), squeeze=False)
    for row, (label, prep, p) in zip(axes, items):
        traj = _np_traj(prep)
        mp = ModelParams(*(jnp.asarray(v) for v in p))
        pred = np.asarray(predict_force(mp, traj))
        fr_model = np.asarray(dahl_force(traj.dx, mp.sigma, mp.f_c))
        w = prep.traj.weight > 0
        t = prep.t
        step = max(1, t.size // 20000)
        ax = row[0]
        ax.plot(t[::step], prep.traj.force[::step], lw=0.6, label="measured")
        ax.plot(t[::step], pred[::step], lw=0.6, label="predicted")
        ax.set(xlabel="t [s]", ylabel="force [N]", title=f"{label}: force")
        ax.legend(loc="upper right", fontsize=8)
        # friction estimate from the data: force - m a - b v - offset
        fr_meas = prep.traj.force - p[2] * prep.traj.acceleration - p[3] * prep.traj.velocity - p[4]
        ax = row[1]
        xc = counting_position(prep)
        starts, dirs = _reversal_starts(xc)
        ends = np.append(starts[1:], xc.size)
        width = 6.0 * p[1] / p[0]
        cands = []
        for k, s, e in zip(starts, dirs, ends):
            # the counting position confirms a reversal 2 x 3 counts late: start at the extreme
            k = int(np.argmax(s * -prep.drive[max(k - 50, 1) : k + 1])) + max(k - 50, 1) if k > 1 else k
            disp = s * (prep.drive[k:e] - prep.drive[k - 1])
            sel = np.nonzero(disp <= width)[0]
            if sel.size >= 5 and w[k]:
                cands.append((k, sel[-1] + 1))
        for k, m in cands[-max_loops:]:
            x0 = prep.drive[k - 1]
            xs = (prep.drive[k - 1 : k + m] - x0) * 1e9
            ax.plot(xs, fr_meas[k - 1 : k + m], ".", ms=2, alpha=0.5)
            ax.plot(xs, fr_model[k - 1 : k + m], "k-", lw=0.8)
        ax.set(xlabel="displacement from reversal [nm]", ylabel="friction force [N]",
               title=f"pre-rolling after reversals (dots: data, lines: Dahl sigma={p[0]:.3g} N/m)")
        ax = row[2]
        r = np.where(w, prep.traj.force - pred, np.nan)
        ax.plot(t[::step], r[::step], lw=0.5)
        ax.set(xlabel="t [s]", ylabel="residual [N]", title=f"residuals (rms {np.sqrt(np.nanmean(r**2)):.3g} N)")
    fig.tight_layout()
    savefig_atomic(fig, path, dpi=110)
    plt.close(fig)
