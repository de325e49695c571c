r"""Uncertainty, identifiability, the nominal-model file and the report figure.

95 % intervals (:mod:`identification.intervals`) use $J = \partial r/\partial u$ of the residuals
at the optimum (one forward-mode pass through the friction scan per fitted parameter), in the fit's
coordinates $u$ — $\log p$ for σ, F_C, m and $p/\mathrm{ref}$ for the linear b and offset.  The
default is the leave-one-move-out jackknife over the log's moves plus the derivative filter's
approximation part (chosen by measured coverage, ``docs/identification.md``); the interval is formed in $u$ and mapped back (exponentiated for the
log parameters, so always positive for σ, F_C and m).

A fitted parameter is **not identified** when any of these holds:

* its 95 % relative half-width exceeds 50 % (log parameters: the half-width of log p; b and
  offset: relative to max(|p|, reference), reference F̂_C for the offset and F̂_C/rms(ẋ) for b);
* the curvature is numerically zero (an eigenvalue of the scaled $J^\top J$ below 1e−12 of the largest);
* the loss is insensitive: changing the parameter by ×2 and ×½ (b, offset: ± reference) raises the
  mean squared residual by less than its own sampling scatter $\mathrm{MSE}\sqrt{2\kappa/N}$
  (κ the residual autocorrelation factor);
* σ only: fewer than ``MIN_PREROLLING_REVERSALS`` reversals whose pre-rolling transition
  (displacement up to 3 F_C/σ from the reversal) is resolved by at least 5 moving samples;
* σ only: the residual-structure check (:mod:`identification.structure`) finds model error: the
  misfit dominates the residual and would move σ by more than its interval and 1 %, or on moves it
  was not fitted to it still predicts a force of more than 1 % of F_C;
* σ and F_C: the fit check (:func:`identification.structure.fit_check`, ``diagnostics.fit_check``)
  finds that the model does not explain the log: the force it leaves unexplained below the
  derivative cutoff, beyond a noise floor estimated from the logged force alone, exceeds 1 % of F_C
  or 10 % of the force's standard deviation (at 3 standard errors), whatever the number of moves.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from niasa_jax.errors import NiasaError

from . import store
from .fit import LOG_PARAMS, FitOptions, FitResult, reversal_starts, physical
from .intervals import (INTERVAL_METHODS, Z975, distinct_used, autocorrelation_factor, autocorrelation_factor_blocked, bootstrap_weights,
                        gauss_newton_cov, gauss_newton_cov_moments, jackknife_cov, jackknife_cov_moments, sandwich_cov,
                        sandwich_cov_moments, t_quantile_975)
from .mcap import count_reversals
from .moments import p_at as _p_at
from .moments import windowed_sum_of_squares
from .inverse_dynamics import PARAM_NAMES, PARAM_UNITS, ModelParams, Prepared, dahl_force, predict_force, residuals
from .structure import (add_follows, features, fit_check, fit_check_reason, inertia_feature, null_residual, residual_follows, residual_follows_moments,
                        structure_check, structure_check_moments, verdict, windowed_cross, windowed_tilde)
from .structure import summary as model_error_summary

__all__ = ["analyse", "autocorrelation_factor", "fit_block", "log_summary", "nominal_block", "plot_report"]

MAX_REL_HALF_WIDTH = 0.5
MIN_PREROLLING_REVERSALS = 10
TRANSITION_WIDTHS = 3.0  # pre-rolling transition: displacement up to this many F_C/σ
MIN_TRANSITION_SAMPLES = 5
F_C_ABOVE_FORCE = 2.0  # F_C beyond this × the largest logged force: no sliding bounds it
JSON_NAMES = {"sigma": "sigma", "f_c": "f_c", "mass": "mass", "viscous": "viscous", "offset": "force_offset"}


def _np_traj(prep: Prepared):
    # device_put: jnp.asarray held a second, staging copy of each array (inverse_dynamics.device_padded)
    return jax.tree.map(jax.device_put, prep.traj)


def _all_finite(a: np.ndarray, rows: int = 65536) -> bool:
    """``np.all(np.isfinite(a))`` a block of rows at a time (no mask of the whole array)."""
    return all(bool(np.isfinite(a[i:i + rows]).all()) for i in range(0, a.shape[0], rows))


def counting_position(prep: Prepared, counts: float = 3.0) -> np.ndarray:
    """The encoder position through a play operator of ``counts`` encoder counts: its reversals
    are real reversals, not quantisation chatter or filter ripple (as in ``niasa inspect``)."""
    from .inverse_dynamics import play_operator

    return play_operator(prep.position, counts * prep.quantum_m)


def sigma_excitation(prep: Prepared, sigma: float, f_c: float) -> dict:
    """How well the log excites σ: reversals of the encoder position (3-count play operator), how
    many of them have their pre-rolling transition (0 … 3 F_C/σ) resolved by ≥ 5 moving samples,
    and how many are small (the whole excursion to the next reversal < 3 F_C/σ)."""
    width = TRANSITION_WIDTHS * f_c / sigma if sigma > 0 else math.inf
    xc = counting_position(prep)
    starts, dirs = reversal_starts(xc)
    ends = np.append(starts[1:], xc.size)
    moving = np.zeros(xc.size, bool)  # [False, diff(xc) != 0], a block at a time
    for a in range(0, xc.size - 1, 1 << 16):
        moving[a + 1:a + (1 << 16) + 1] = np.diff(xc[a:a + (1 << 16) + 1]) != 0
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


class _Reasons:
    """Failed identifiability checks: a short code (JSON ``failed_checks``) and a sentence each."""

    def __init__(self):
        self.codes: list[str] = []
        self.texts: list[str] = []

    def append(self, code: str, text: str) -> None:
        self.codes.append(code)
        self.texts.append(text)

    def __bool__(self) -> bool:
        return bool(self.codes)


def _u_map(p_hat: np.ndarray, du: np.ndarray, idx: list[int]):
    """:func:`_p_at` as a function of Δu alone, for this optimum and these steps."""
    return lambda delta: _p_at(delta, p_hat, du, tuple(idx))


@functools.partial(jax.jit, static_argnames=("idx", "residual_fn"))
def _residuals_and_jacobian(delta, p_hat, du, traj, idx, residual_fn):
    """r (n,) and ∂r/∂Δu (n, k) at Δu = ``delta``; the log is an argument, so one compiled program
    serves every log of the same length (a closure over it would bake the log in as constants and
    compile again for each one)."""

    def r_of(d):
        pv = _p_at(d, p_hat, du, idx)
        return residual_fn(ModelParams(*(pv[i] for i in range(5))), traj)

    return r_of(delta), jax.jacfwd(r_of)(delta)


@functools.partial(jax.jit, static_argnames=("residual_fn",))
def _sum_of_squares(pv, traj, residual_fn):
    return jnp.sum(residual_fn(ModelParams(*(pv[i] for i in range(5))), traj) ** 2)


def linearise(prep: Prepared, p: np.ndarray, mask: np.ndarray, residual_fn=residuals, window: int | None = None,
              cross: tuple | None = None) -> dict:
    """Residuals r (n,), their Jacobian J (n, k) in the fit coordinates u at ``p``, and the maps
    (``du``: dp/du per parameter; ``ref``: the linear parameters' references; ``r_of_delta``).

    A log longer than ``window`` (default :data:`identification.moments.WINDOW`) samples, with the
    default (Dahl) residuals, is linearised window by window (:func:`windowed_linearisation`): J
    is not formed whole; ``moments`` and ``pass`` stand for it (``J`` None); with ``cross`` (σ, F_C,
    σ's column: :func:`identification.structure.windowed_cross`' arguments) the same pass also sums
    JᵀC (``cross``: a :class:`~identification.structure.CrossSums`, J's columns as formed).

    ``traj`` is the host-side trajectory: the compiled passes take it as an argument (copied to the
    device for the call and dropped after it), so no device copy of the log (~7 arrays of n) is
    held through the checks; ``r_of_delta`` (traced inside the bootstrap's program, where the log
    must be a device array, not a constant) makes its device copy at its first call, outside any trace."""
    from .fit import STREAM_SAMPLES
    from .moments import WINDOW

    window = WINDOW if window is None else int(window)
    traj = prep.traj
    device: list = []
    w = prep.traj.weight
    N = store.total(w)
    if w.shape[0] > STREAM_SAMPLES:  # a long log: Σ w v² a window at a time (its sum in another order)
        wv2 = sum(float(np.sum(w[a:b] * prep.traj.velocity[a:b] ** 2)) for a, b in store.spans(0, w.shape[0]))
    else:
        wv2 = np.sum(w * prep.traj.velocity**2)
    vrms = float(np.sqrt(wv2 / max(N, 1.0))) or 1.0
    ref = {"offset": abs(p[1]) or 1.0, "viscous": (abs(p[1]) or 1.0) / vrms}
    du = np.array([p[i] if PARAM_NAMES[i] in LOG_PARAMS else ref[PARAM_NAMES[i]] for i in range(5)])
    idx = [i for i in range(5) if mask[i]]
    p_of = _u_map(p, du, idx)

    def r_of_delta(delta, tr=None):
        if tr is None:
            if not device:  # concrete even where the first call is traced (bootstrap_deltas' jit): a traced copy cached here
                with jax.ensure_compile_time_eval():  # would leak into every later program (UnexpectedTracerError)
                    device.append(_np_traj(prep))
            tr = device[0]
        pv = p_of(delta)
        return residual_fn(ModelParams(*(pv[i] for i in range(5))), tr)

    common = {"du": du, "ref": ref, "idx": idx, "r_of_delta": r_of_delta, "p_of": p_of, "traj": traj, "N": N, "w": np.asarray(w)}
    if idx and residual_fn is residuals and traj.weight.shape[0] > window:
        return common | windowed_linearisation(prep, p, du, idx, window, cross)
    if idx:  # one compiled pass for residuals and Jacobian (eagerly, every scan would compile on its own)
        r, J = _residuals_and_jacobian(jnp.zeros(len(idx)), jnp.asarray(p, jnp.float64), jnp.asarray(du, jnp.float64), traj,
                                       tuple(idx), residual_fn)
        r, J = np.asarray(r), np.asarray(J)
    else:
        r = np.asarray(residual_fn(ModelParams(*(jnp.asarray(p[i]) for i in range(5))), traj))
        J = np.zeros((r.size, 0))
    return {"r": r, "J": J} | common


def windowed_linearisation(prep: Prepared, p: np.ndarray, du: np.ndarray, idx: list[int], window: int, cross: tuple | None = None) -> dict:
    """:func:`linearise`'s r and, instead of J, its per-move moments (:class:`identification.moments.Moments`)
    and the :class:`~identification.moments.WindowPass` that forms J again window by window (for the
    structure checks), one window at a time (``J`` is None); with ``cross`` also JᵀC in the same
    pass (:class:`~identification.structure.CrossSums`: one pass over the log's windows fewer)."""
    from .moments import Moments, WindowPass, block_index, runs
    from .structure import CrossSums

    wp = WindowPass(prep, p, du, idx, window)
    acc = None if cross is None else CrossSums(prep, wp.fb, *cross)
    n, k = wp.n, len(idx)
    blocks = prep.blocks if prep.blocks is not None else np.zeros(n, np.int64)
    uniq = _distinct(blocks)
    G = uniq.size
    r = store.empty(n)  # disk-backed for a long log (identification.store)
    Hg, S, col_sq = np.zeros((G, k, k)), np.zeros((G, k)), np.zeros(k)
    with np.errstate(over="ignore", invalid="ignore"):
        for win in wp:
            r[win.a:win.b] = win.r
            for g, a, b in runs(block_index(blocks, win.a, win.b, uniq)):  # each move's rows of the window
                Jg = win.J[a:b]
                Hg[g] += Jg.T @ Jg
                S[g] += Jg.T @ win.r[a:b]
            col_sq += np.sum(win.J ** 2, axis=0)
            if acc is not None:
                acc.add(win, win.J)
    return {"r": r, "J": None, "moments": Moments(uniq, Hg, S, col_sq), "pass": wp, "cross": acc}


def bootstrap_deltas(lin: dict, blocks: np.ndarray, n_rep: int = 200, seed: int = 0, iterations: int = 3) -> np.ndarray:
    """Block-bootstrap replicates of Δu (n_rep, k): each replicate reweights the moves (drawn with
    replacement) and refits by ``iterations`` Gauss–Newton steps from the optimum, vmapped over
    replicates (in chunks that keep the Jacobians under ~100 MB)."""
    W = jnp.asarray(bootstrap_weights(blocks, n_rep, seed))
    r_of = lin["r_of_delta"]
    k = len(lin["idx"])
    jac = jax.jacfwd(r_of)

    def refit(wb):
        def step(delta, _):
            r = r_of(delta)
            J = jac(delta)
            A = J.T @ (wb[:, None] * J)
            g = J.T @ (wb * r)
            return delta - jnp.linalg.solve(A + 1e-12 * jnp.trace(A) / k * jnp.eye(k), g), None

        delta, _ = jax.lax.scan(step, jnp.zeros(k), None, length=iterations)
        return delta

    n = lin["r"].size
    chunk = int(max(1, min(n_rep, 12_000_000 // max(n * k, 1))))
    return np.asarray(jax.jit(lambda W: jax.lax.map(refit, W, batch_size=chunk))(W))


def bootstrap_deltas_windowed(lin: dict, n_rep: int = 200, seed: int = 0, iterations: int = 3) -> np.ndarray:
    r""":func:`bootstrap_deltas` of a log linearised window by window (:func:`windowed_linearisation`),
    in memory independent of the log's length: a replicate reweights the moves, so its weighted
    normal equations are sums over moves, $A_b = \sum_g c_{bg} J_g^\top J_g$ and
    $g_b = \sum_g c_{bg} J_g^\top r_g$ ($c_{bg}$ how often replicate b drew move g,
    :func:`identification.intervals.bootstrap_counts`: the same draws for the same seed).  The first
    Gauss–Newton step (every replicate at the optimum) is formed from the linearisation's per-move
    moments; each later one re-evaluates r and J at each replicate's Δu window by window
    (:class:`identification.moments.WindowPass` about the replicate's parameters: the Dahl force at
    every branch start from one scan over the branches at its σ, F_C), one replicate at a time,
    summing $J^\top\mathrm{diag}(c_b)J$ and $J^\top\mathrm{diag}(c_b)r$ window by window.  Equal
    to :func:`bootstrap_deltas` to rounding (``tests/test_store.py``)."""
    from .intervals import bootstrap_counts
    from .moments import WindowPass, block_index

    mom, wp = lin["moments"], lin["pass"]
    idx, du, p_of = list(lin["idx"]), np.asarray(lin["du"], np.float64), lin["p_of"]
    k = len(idx)
    counts = bootstrap_counts(mom.uniq.size, n_rep, seed).astype(np.float64)
    prep = wp.prep
    blocks = prep.blocks if prep.blocks is not None else np.zeros(wp.n, np.int64)

    def step(delta, A, g):  # delta − (A + ridge)⁻¹ g, bootstrap_deltas' step (each replicate: A (…, k, k), g (…, k))
        ridge = 1e-12 * np.trace(A, axis1=-2, axis2=-1)[..., None, None] / k * np.eye(k)
        return delta - np.linalg.solve(A + ridge, g[..., None])[..., 0]

    delta = np.zeros((n_rep, k))
    if iterations >= 1:
        delta = step(delta, np.einsum("bg,gij->bij", counts, mom.Hg), counts @ mom.S)
    for _ in range(max(iterations - 1, 0)):
        for i in range(n_rep):
            # Δu = 0 about the replicate's natural parameters: the Jacobian in the same fit coordinates
            # (log p: ∂/∂u = p ∂/∂p at p; linear: du), r at the replicate's parameters
            A, g = np.zeros((k, k)), np.zeros(k)
            for win in WindowPass(prep, np.asarray(p_of(jnp.asarray(delta[i])), np.float64), du, idx, wp.window):
                Jc = win.J * counts[i, block_index(blocks, win.a, win.b, mom.uniq)][:, None]
                A += Jc.T @ win.J
                g += Jc.T @ win.r
            delta[i] = step(delta[i], A, g)
    return delta


def interval_u(lin: dict, blocks: np.ndarray, p: np.ndarray, interval: str, *, p_alt: np.ndarray | None = None,
               n_boot: int = 200, seed: int = 0) -> tuple[np.ndarray, np.ndarray, dict]:
    """95 % interval of the fitted coordinates u around the optimum, ``(lo_u, hi_u, diagnostics)``.

    ``lin`` is :func:`linearise`'s result at ``p``; ``interval`` one of
    :data:`identification.intervals.INTERVAL_METHODS`; ``p_alt`` (natural units (5,), or a list of
    them) the same parameters from fits at other cutoffs, whose largest difference is added (×1.96,
    in quadrature) as the derivative filter's systematic part.  One linearisation serves every method
    (``benchmarks/identify_coverage.py`` compares them on the same fits)."""
    if interval not in INTERVAL_METHODS:
        raise ValueError(f"interval method must be one of {', '.join(INTERVAL_METHODS)}, got {interval!r}")
    r, J, du, idx = lin["r"], lin["J"], lin["du"], lin["idx"]
    mom = lin.get("moments")  # a long log: the moments of J stand for it (windowed_linearisation)
    diag: dict[str, Any] = {}
    if interval in ("sandwich", "jackknife"):
        if mom is not None:
            cov, dof = jackknife_cov_moments(mom.Hg, mom.S) if interval == "jackknife" else sandwich_cov_moments(mom.H, mom.S)
        else:
            cov, dof = (jackknife_cov if interval == "jackknife" else sandwich_cov)(J, r, blocks)
        h = t_quantile_975(dof) * np.sqrt(np.maximum(np.diag(cov), 0.0))
        lo_u, hi_u = -h, h
    elif interval == "gauss_newton":
        cov, _ = gauss_newton_cov(J, r, lin["w"]) if mom is None else gauss_newton_cov_moments(mom.H, r, lin["w"])
        h = Z975 * np.sqrt(np.maximum(np.diag(cov), 0.0))
        lo_u, hi_u = -h, h
    else:
        # a log linearised window by window (its J not formed): the replicates from per-move sums
        reps = bootstrap_deltas(lin, blocks, n_boot, seed) if mom is None else bootstrap_deltas_windowed(lin, n_boot, seed)
        diag["bootstrap_replicates"] = int(reps.shape[0])
        lo_u, hi_u = np.percentile(reps, 2.5, axis=0), np.percentile(reps, 97.5, axis=0)
    if p_alt is not None:
        probes = [np.asarray(a, np.float64) for a in (p_alt if isinstance(p_alt, (list, tuple)) else [p_alt])]
        # each probe's shift in the fit coordinates; several probes (cutoffs on both sides): the largest.
        # A probe (or the fit) outside the physical range (σ, F_C or m not > 0, anything not finite)
        # gives no shift: infinite, so that no interval is claimed, and said in ``approximation_failed``
        shifts = np.array([[_shift(pa[i], p[i], du[i], PARAM_NAMES[i] in LOG_PARAMS) for i in idx] for pa in probes])
        sys_u = np.max(np.abs(shifts), axis=0)
        diag["approximation_u"] = sys_u.tolist()
        bad = {PARAM_NAMES[i]: [float(pa[i]) for pa in probes] for j, i in enumerate(idx) if not math.isfinite(sys_u[j])}
        if bad:
            diag["approximation_failed"] = bad
        lo_u = -np.hypot(lo_u, Z975 * sys_u)
        hi_u = np.hypot(hi_u, Z975 * sys_u)
    return np.asarray(lo_u, np.float64), np.asarray(hi_u, np.float64), diag


def _shift(probe: float, value: float, du: float, log: bool) -> float:
    """A probe's shift from the optimum in the fit coordinate: log(probe/value) for σ, F_C, m,
    (probe − value)/du for b and the offset; ∞ where that is not a finite number."""
    if log:
        ok = math.isfinite(probe) and math.isfinite(value) and probe > 0 and value > 0
        return math.log(probe / value) if ok else math.inf
    d = (probe - value) / du if du and math.isfinite(du) else math.inf
    return d if math.isfinite(d) else math.inf


def natural_interval(name: str, value: float, a: float, b: float, ref: dict) -> tuple[float, float]:
    """The interval ``[a, b]`` of the fit coordinate u mapped back to natural units: exponentiated
    for σ, F_C, m (so always positive), ``value + ref·u`` for b and the offset."""
    if name in LOG_PARAMS:
        return (value * math.exp(a) if a > -700 else 0.0), (value * math.exp(b) if b < 700 else math.inf)
    return value + a * ref[name], value + b * ref[name]


def analyse(prep: Prepared, res: FitResult, opts: FitOptions, *, interval: str = "jackknife", n_boot: int = 200,
            seed: int = 0, residual_fn=residuals, p_alt: np.ndarray | None = None, model_check: bool = True,
            lin: dict | None = None, model_hint: str | None = None) -> dict:
    """Intervals and identifiability for one fitted log; returns a JSON-ready ``parameters`` dict
    plus diagnostics.

    Args:
        interval: one of :data:`identification.intervals.INTERVAL_METHODS`.
        p_alt: the same parameters estimated with other, equally valid approximations (fits at other
            low-pass cutoffs, natural units (5,), or a list of them); the largest |difference| in the
            fit coordinates is added (×1.96, in quadrature) to each half-width as the approximation's
            systematic part.
        model_check: run the residual-structure check (:mod:`identification.structure`).
        lin: :func:`linearise` at ``res.params`` if already computed (it is the costly part).
        model_hint: what a model-error verdict tells the user to do (default: another friction
            model or force timing; a log whose pre-rolling resonance lies above the derivative
            cutoff gets that instead, :func:`identification.api.prerolling_resonance`).
    """
    if interval not in INTERVAL_METHODS:
        raise ValueError(f"interval method must be one of {', '.join(INTERVAL_METHODS)}, got {interval!r}")
    p = np.asarray(res.params, np.float64)
    mask = opts.fit_mask()
    fixed_names = {n for n, _ in opts.fixed}
    fitted = [i for i in range(5) if mask[i]]
    # a long log's JᵀC for the structure checks, summed in the linearisation's pass (a pass fewer)
    cross = (float(p[0]), float(p[1]), fitted.index(0)) if model_check and mask[0] and mask[1] and physical(p) else None
    lin = lin if lin is not None else linearise(prep, p, mask, residual_fn, cross=cross)
    if not np.all(np.isfinite(lin["r"])):  # the LM keeps only finite objectives: this is a caller's fit gone wrong
        raise NiasaError(f"the force model is not finite at the fitted parameters ({', '.join(f'{n} {v:.3g}' for n, v in zip(PARAM_NAMES, p))})")
    # a parameter the fit ran to the edge of floating point (F_C → 1e200 on a log that never slides)
    # has a Jacobian column that is not finite: no curvature there (its interval is then infinite)
    mom = lin.get("moments")  # a long log: J's moments stand for it (windowed_linearisation)
    with np.errstate(over="ignore", invalid="ignore"):
        blind = ~np.isfinite(np.sum(lin["J"] ** 2, axis=0) if mom is None else mom.col_sq)
    if blind.any():
        lin = {**lin, "J": np.where(blind[None, :], 0.0, lin["J"])} if mom is None else {**lin, "moments": mom.zero_columns(blind)}
        mom = lin.get("moments")
    r, J, ref, idx, N = lin["r"], lin["J"], lin["ref"], lin["idx"], lin["N"]
    # max |force| over the used samples, a block at a time (the max is the same in any order)
    f_max = max((float(np.max(np.abs(prep.traj.force[a:a + 65536][prep.traj.weight[a:a + 65536] > 0]), initial=0.0))
                 for a in store.starts(0, prep.traj.force.shape[0], 65536)), default=0.0)
    w = prep.traj.weight
    blocks = prep.blocks if prep.blocks is not None else np.zeros(r.size, np.int64)
    # Σ r²: a long log a block at a time (its sums in another order; no r² of the log's length)
    rss = float(np.sum(r * r)) if mom is None else sum(float(np.sum(r[a:a + 65536] ** 2)) for a in store.starts(0, r.size, 65536))
    k = len(idx)
    kappa = autocorrelation_factor_blocked(store.used(r, w))
    out: dict[str, Any] = {}
    diag: dict[str, Any] = {"kappa_autocorrelation": kappa, "effective_samples": N / kappa,
                            "residual_variance_N2": rss / max(N - k, 1.0), "interval_method": interval}
    lo_u = hi_u = None
    if k:
        JtJ = J.T @ J if mom is None else mom.H
        ev = np.linalg.eigvalsh(JtJ)
        diag["curvature_eigenvalues"] = ev.tolist()
        diag["curvature_singular"] = bool(ev.min() <= 1e-12 * max(ev.max(), 1e-300))
        diag["moves"] = (sandwich_cov(J, r, blocks) if mom is None else sandwich_cov_moments(mom.H, mom.S))[1] + 1
        lo_u, hi_u, more = interval_u(lin, blocks, p, interval, p_alt=p_alt, n_boot=n_boot, seed=seed)
        diag.update(more)
    # the absolute verdict of fit (identification.structure.fit_check): against the log's own noise
    band = dict(force=prep.traj.force, sample_rate_hz=prep.sample_rate_hz, cutoff_hz=prep.cutoff_hz)
    fcheck = fit_check(r, w, prep.raw_force, prep.force_timing, float(p[1]), k, **band)
    sigma_column = idx.index(0) if 0 in idx else None
    check = Z = None
    # the shift verdict's null: the derivative filter's own shift, on a correct-model copy of the log (structure.null_residual)
    null, null_info = null_residual(prep, p) if (model_check and k and mask[0] and mask[1]) else (None, {})
    if mom is not None:  # a long log: both checks from the moments of the feature columns, window by window
        want_structure = bool(model_check and k and mask[0] and mask[1])
        want_follows = not fcheck["passed"] and physical(p)
        tilde = None
        if (want_structure or want_follows) and physical(p):
            pre = lin.get("cross")
            if pre is not None and pre.JtC is not None and not blind.any() and (pre.sigma, pre.f_c, pre.sigma_column) == (
                    float(p[0]), float(p[1]), sigma_column):  # (J's columns as formed: the same sums)
                JtC, finite = pre.JtC, pre.finite
            else:
                JtC, finite = windowed_cross(lin["pass"], blind, float(p[0]), float(p[1]), sigma_column)
            if finite:
                M = np.linalg.pinv(mom.H, rcond=1e-12, hermitian=True) @ JtC
                tilde = windowed_tilde(lin["pass"], blind, M, float(p[0]), float(p[1]), sigma_column, mom.uniq,
                                       null if want_structure else None)
        if want_structure:
            if tilde is not None:
                check = structure_check_moments(mom.H, JtC, tilde, N) | {"filter_null": null_info}
                diag["model_check"] = {key: (v.tolist() if isinstance(v, np.ndarray) else v) for key, v in check.items()}
            else:
                diag["model_check"] = {"skipped": "the fitted sigma and F_C give no finite friction state"}
        if want_follows:
            add_follows(fcheck, residual_follows_moments(tilde) if tilde is not None else
                        {"prerolling": 0.0, "velocity": 0.0, "direction": 0.0, "jerk": 0.0})
    elif model_check and k and mask[0] and mask[1]:
        Z = features(prep, float(p[0]), float(p[1])) if physical(p) else None
        inertia = inertia_feature(prep, float(p[0]), float(p[1])) if Z is not None else None
        if Z is not None and _all_finite(Z) and _all_finite(inertia):
            check = structure_check(J, r, blocks, Z, N, inertia=inertia, null=null) | {"filter_null": null_info}
            diag["model_check"] = {key: (v.tolist() if isinstance(v, np.ndarray) else v) for key, v in check.items()}
            Z = None  # (memory: 13 columns of the log) residual_follows forms it again if the fit check fails
        else:  # sigma or F_C at 0 or beyond floating point: no pre-rolling state to test against (they are not identified)
            Z = None
            diag["model_check"] = {"skipped": "the fitted sigma and F_C give no finite friction state"}
    if mom is None and not fcheck["passed"] and physical(p):  # name what the residual follows (only then: it costs a regression)
        add_follows(fcheck, residual_follows(J, r, prep, float(p[0]), float(p[1]), Z, sigma_column))
    diag["fit_check"] = fcheck
    mse = rss / max(N, 1.0)
    noise = mse * math.sqrt(2.0 * kappa / max(N, 1.0))
    diag["loss_noise_N2"] = noise
    traj = lin["traj"]

    friction: dict = {}  # a long log's windows' friction force at the fitted σ, F_C (the rises of m, b, offset share it)

    def lossf(pv, same_friction: bool = False):
        if mom is not None:  # a long log: window by window (identification.moments)
            return windowed_sum_of_squares(prep, np.asarray(pv, np.float64), lin["pass"].window,
                                           friction if same_friction else None) / max(N, 1.0)
        return _sum_of_squares(jnp.asarray(pv, jnp.float64), traj, residual_fn) / max(N, 1.0)

    for i, name in enumerate(PARAM_NAMES):
        entry: dict[str, Any] = {"value": float(p[i]), "unit": PARAM_UNITS[name], "ci95": None, "identified": False}
        if name in fixed_names or not mask[i]:
            entry["fixed"] = True
            entry["reason"] = "fixed by the user" if name in fixed_names else "not fitted (--fit)"
            out[JSON_NAMES[name]] = entry
            continue
        j = idx.index(i)
        a, b = float(lo_u[j]), float(hi_u[j])
        h = 0.5 * (b - a) if math.isfinite(b - a) else math.inf
        reasons = _Reasons()
        lo, hi = natural_interval(name, float(p[i]), a, b, ref)
        if name in LOG_PARAMS:
            rel = h
            trials = [p[i] * 2.0, p[i] * 0.5]
        else:
            rel = h * ref[name] / max(abs(p[i]), ref[name])
            trials = [p[i] + ref[name], p[i] - ref[name]]
        rises = []
        for tv in trials:
            q = p.copy()
            q[i] = tv
            rises.append(float(lossf(jnp.asarray(q), name not in ("sigma", "f_c"))) - mse)
        entry["rel_half_width"] = float(rel)
        entry["loss_rise_N2"] = rises
        if name in LOG_PARAMS and not (math.isfinite(p[i]) and p[i] > 0) or not math.isfinite(p[i]) or blind[j]:
            reasons.append("physical_range", f"the fit drove {name} to {p[i]:.3g} {PARAM_UNITS[name]}, outside the physical range "
                           f"(the force does not resolve it{'; fix it with --mass' if name == 'mass' else ''})")
        elif name == "f_c" and p[i] > F_C_ABOVE_FORCE * f_max:
            reasons.append("physical_range", f"F_C = {p[i]:.3g} N is above every logged force (max {f_max:.3g} N): the stage never "
                           "slid, nothing bounds F_C")
        failed_probe = (diag.get("approximation_failed") or {}).get(name)
        if failed_probe is not None:
            reasons.append("approximation_probe", f"no interval: the fits at other derivative cutoffs gave {name} = "
                           f"{', '.join(f'{v:.3g}' for v in failed_probe)} (outside the physical range)")
        elif not math.isfinite(rel) or rel > MAX_REL_HALF_WIDTH:
            reasons.append("interval_width", f"95% interval too wide (relative half-width {rel:.3g} > {MAX_REL_HALF_WIDTH})")
        if diag.get("curvature_singular") and h > 0.05:
            reasons.append("curvature", "curvature numerically zero")
        if min(rises) < noise:
            reasons.append("loss_insensitive", f"loss insensitive: x2 / x0.5 changes the MSE by {min(rises):.3g} N^2 < noise {noise:.3g} N^2")
        if name in ("sigma", "f_c") and not fcheck["passed"]:
            reasons.append("fit_check", fit_check_reason(fcheck))
        if name == "sigma" and check is not None:
            entry["model_error"] = model_error_summary(check, float(p[1]))  # σ is coordinate 0 (the check needs it fitted)
            why = verdict(check, float(p[1]), h, **({"hint": model_hint} if model_hint else {}),  # the filter's part: as the interval adds it
                          approximation=Z975 * float(diag["approximation_u"][j]) if "approximation_u" in diag else 0.0)
            if why:
                reasons.append("model_error", why)
        if name == "sigma":
            exc = sigma_excitation(prep, float(p[0]), float(p[1]))
            entry["excitation"] = exc
            if exc["prerolling_resolved"] < MIN_PREROLLING_REVERSALS:
                reasons.append(
                    "prerolling_reversals", f"only {exc['prerolling_resolved']} reversal(s) with a resolved pre-rolling transition "
                    f"(0..{TRANSITION_WIDTHS:g} F_C/sigma = {exc['transition_width_m']:.3g} m, >= {MIN_TRANSITION_SAMPLES} moving samples); "
                    f"need >= {MIN_PREROLLING_REVERSALS}"
                )
        if math.isfinite(lo) and math.isfinite(hi):
            entry["ci95"] = [float(lo), float(hi)]
        entry["identified"] = not reasons
        if reasons:
            entry["reason"] = "; ".join(reasons.texts)
            entry["failed_checks"] = list(reasons.codes)
        out[JSON_NAMES[name]] = entry
    return {"parameters": out, "diagnostics": diag}


def _distinct(blocks: np.ndarray) -> np.ndarray:
    """``np.unique(blocks)``: of a long log the distinct values of each window, then of those (the same values)."""
    if not store.on_disk(blocks.shape[0]):
        return np.unique(blocks)
    return np.unique(np.concatenate([np.unique(blocks[a:b]) for a, b in store.spans(0, blocks.shape[0])]))


def log_summary(log_info: dict, prep: Prepared) -> dict:
    """The ``log`` block: path, samples, duration, reversals (3-count hysteresis), rate, segments."""
    q = prep.quantum_m
    n_rev, _ = count_reversals(prep.position, 3.0 * q) if q > 0 else (0, None)
    return {
        "path": log_info.get("path"), "samples": int(prep.position.size), "duration_s": float(prep.t[-1] - prep.t[0]),
        "reversals": int(n_rev), "reversal_hysteresis_m": 3.0 * q, "sample_rate_hz": prep.sample_rate_hz,
        "encoder_quantum_m": q, "cutoff_hz": prep.cutoff_hz, "segments": log_info.get("segments"),
        "gaps": log_info.get("gaps", 0), "used_samples": int(store.total(prep.traj.weight)), "force_timing": prep.force_timing,
        "force_timing_source": log_info.get("force_timing_source"),
        "moves": distinct_used(prep.blocks, prep.traj.weight) if prep.blocks is not None else None,
        "warnings": list(log_info.get("warnings", ())),  # e.g. "unfinished log: ..." (StageLog.warnings)
    }


def fit_block(res: FitResult, opts: FitOptions) -> dict:
    """The ``fit`` block of one result."""
    return {
        "rmse_N": math.sqrt(res.mse), "relative_error": math.sqrt(res.objective), "iterations": res.iterations,
        "optimizer": "LM" if opts.optimizer == "lm" else "L-BFGS",
        "adam_steps": opts.adam_steps if opts.optimizer == "adam_lbfgs" else 0, "converged": res.converged, "gradient_norm": res.gnorm,
        "criterion": (f"Levenberg-Marquardt stops once a Gauss-Newton step would lower the objective by < {opts.lm_tol:g} of it, "
                      f"or ||grad|| < {opts.gtol:g} (objective = MSE / mean force^2), max {opts.max_iter} iterations"
                      if opts.optimizer == "lm" else
                      f"L-BFGS stops at ||grad|| < {opts.gtol:g} or relative loss change < {opts.ftol:g} (objective = MSE / mean force^2), max {opts.max_iter} iterations"),
        "seconds": res.seconds, "compile_seconds": res.compile_seconds, "run_seconds": res.seconds - res.compile_seconds,
        "starts": int(len(res.start_objectives)), "best_start": res.start,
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
    reasons, failed = [], []
    if not entry["fit"]["converged"]:
        reasons.append("the fit did not converge")
        failed.append("fit.converged")
    for n in ("sigma", "f_c"):
        if not ps[n]["identified"]:
            reasons.append(f"{n} not identified ({ps[n].get('reason', '')})")
            failed += [f"{n}.{c}" for c in ps[n].get("failed_checks", ["identified"])]
    return {
        "sigma_hat_N_per_m": ps["sigma"]["value"], "f_c_hat_N": ps["f_c"]["value"], "usable": not reasons,
        "reason": "; ".join(reasons) if reasons else ("pooled fit: converged, sigma and f_c identified" if several else "converged, sigma and f_c identified"),
        "failed_checks": failed, "source": "pooled" if several else "single log",
    }


# ----------------------------------------------------------------------------------------------
# figure


def _every(x: np.ndarray, step: int) -> np.ndarray:
    """``x[::step]`` (a copy), a disk-backed column a window at a time (identification.store)."""
    if not store.on_disk(x.shape[0]):
        return x[::step]
    width = step * max(store.WINDOW // step, 1)
    return np.concatenate([np.array(x[a:b:step]) for a, b in store.spans(0, x.shape[0], width)])


def plot_report(path: str, items: list[tuple[str, Prepared, np.ndarray]], *, max_loops: int = 6) -> None:
    """Report figure: measured vs predicted force, force–displacement loops after reversals with the
    fitted Dahl model over them (paper Fig. 6), residuals.  One row per log."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from niasa_jax.io_utils import savefig_atomic

    from .fit import STREAM_SAMPLES
    from .moments import windowed_prediction

    fig, axes = plt.subplots(len(items), 3, figsize=(15, 3.6 * len(items)), squeeze=False)
    for row, (label, prep, p) in zip(axes, items):
        tr = prep.traj
        long = tr.weight.shape[0] > STREAM_SAMPLES  # a long log: window by window, its columns disk-backed (identification.store)
        if long:
            pred, fr_model = windowed_prediction(prep, np.asarray(p, np.float64))
        else:
            traj = _np_traj(prep)
            mp = ModelParams(*(jnp.asarray(v) for v in p))
            pred = np.asarray(predict_force(mp, traj))
            fr_model = np.asarray(dahl_force(traj.dx, mp.sigma, mp.f_c))
        w = store.positive(tr.weight)
        t = prep.t
        step = max(1, t.size // 20000)
        ts, fs, ps, ws = (_every(x, step) for x in (t, tr.force, pred, w))
        ax = row[0]
        ax.plot(ts, fs, lw=0.6, label="measured")
        ax.plot(ts, ps, lw=0.6, label="predicted")
        ax.set(xlabel="t [s]", ylabel="force [N]", title=f"{label}: force")
        ax.legend(loc="upper right", fontsize=8)

        def fr_meas(a: int, b: int) -> np.ndarray:  # friction estimate from the data: force - m a - b v - offset
            return tr.force[a:b] - p[2] * tr.acceleration[a:b] - p[3] * tr.velocity[a:b] - p[4]

        ax = row[1]
        xc = counting_position(prep)
        starts, dirs = reversal_starts(xc)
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
            ax.plot(xs, fr_meas(k - 1, k + m), ".", ms=2, alpha=0.5)
            ax.plot(xs, fr_model[k - 1 : k + m], "k-", lw=0.8)
        ax.set(xlabel="displacement from reversal [nm]", ylabel="friction force [N]",
               title=f"pre-rolling after reversals (dots: data, lines: Dahl sigma={p[0]:.3g} N/m)")
        ax = row[2]
        if long:  # the rms over the used samples a window at a time
            sq = [(float(np.sum((tr.force[a:b] - pred[a:b])[w[a:b]] ** 2)), int(np.count_nonzero(w[a:b]))) for a, b in store.spans(0, w.size)]
            rms = math.sqrt(sum(x for x, _ in sq) / sum(c for _, c in sq)) if any(c for _, c in sq) else math.nan
        else:
            rms = float(np.sqrt(np.nanmean(np.where(w, tr.force - pred, np.nan) ** 2)))
        ax.plot(ts, np.where(ws, fs - ps, np.nan), lw=0.5)
        ax.set(xlabel="t [s]", ylabel="residual [N]", title=f"residuals (rms {rms:.3g} N)")
    fig.tight_layout()
    savefig_atomic(fig, path, dpi=110)
    plt.close(fig)
