r"""Which friction model does the log follow?  Candidate forms fitted alike, scored on held-out moves.

``identify(..., models="dahl,dahl_shape,lugre,maxwell_slip")`` (``niasa identify --models``) fits
every candidate with the inverse-dynamics machinery of :mod:`identification.inverse_dynamics` /
:mod:`identification.fit` — the same triangle-averaged force prediction
$Z[u]_k = m\hat a_k + b\hat v_k + N[F_r]_k + u_0$, the same optimiser, the same parameter map for
σ, F_C, m, b, u_0 — with the friction force $F_r$ computed by the **simulator's own friction models**
(``niasa_jax.friction``: the object from ``MODELS[name]``, its parameters from
``friction_params(name, ...)``; no equation is written twice):

| candidate | parameters beyond σ, F_C | how F_r is driven along the filtered position |
|---|---|---|
| ``dahl`` | — | branch by branch (``model.friction_branches``) |
| ``dahl_shape`` | shape factor i (log) | branch by branch |
| ``maxwell_slip`` | — (``elements`` from the config, elements from ``maxwell_slip_like_dahl``) | branch by branch |
| ``lugre`` | σ1 (linear), F_S/F_C (log), v_s (log) | one ``lax.scan`` over the samples: ``update(params, z, Δx_k, T)`` (rate dependent) |

σ is each model's initial virgin-curve stiffness (Dahl's σ, LuGre's σ0, Maxwell-slip's Σk_j) and
F_C its sliding level (Maxwell-slip's Σf_j), so the NIASA nominal σ̂, F̂_C of any candidate are
its σ, F_C.

**Held-out moves.**  The log's moves (``Prepared.blocks``, from the commanded position) are dealt
in log order to ``FOLDS`` = 2 folds in pairs (move j to fold ⌊j/2⌋ mod 2): settle-and-dwell logs
alternate direction, and a fold of one direction only would score the other direction's
extrapolation (measured: Dahl on a Dahl-shape log, held-out error 8.9 % against 4.1 % fitted, the
offset absorbing the direction-dependent misfit).  Each candidate is fitted once on
every fold's complement and scored on the fold: every move is scored exactly once, by parameters
that never saw it.  The samples within ``guard`` (the filter's edge, ⌈2 f_s/f_c⌉ samples) of a
boundary between moves of different folds are dropped from both fitting and scoring, so no
filtered sample mixes the two.  The friction state is still driven by the measured position
through every move (the input is known; only the force is scored).  The held-out relative error
is $\sqrt{\sum_g \mathrm{SSE}_g / \sum_g \sum_k Z[u]_k^2}$ over the scored moves g.

**Choice.**  ``best`` has the smallest held-out error.  Another candidate is *worse* when its excess
$D = \sum_g (\mathrm{SSE}_{m,g} - \mathrm{SSE}_{best,g}) / \sum Z^2$ exceeds ``Z_MARGIN`` = 2 of its
standard error $\sqrt{G/(G-1)\sum_g (d_g - \bar d)^2}$ over moves (a paired comparison: the moves
are nearly independent, each ends in a dwell) *or* it does worse on so many of the G moves that a
one-sided sign test rejects chance at ``SIGN_P`` = 0.025 (the per-move differences are heavy-tailed:
a few moves can carry the spread: on a Dahl log Maxwell-slip's 12× larger held-out error had
z = 2.0 and counted as not separable), and the excess exceeds
``MIN_EXCESS`` of the best's squared error (a
nested model whose extra parameter sits at the nesting value predicts the same force to rounding;
its z is then noise).  The candidates not worse than ``best`` are the
ones the data cannot separate from it; the preferred model is the only one of them, or the one
that the others all contain as a special case (Dahl is LuGre with σ1 = 0, F_S = F_C and Dahl-shape
with i = 1: extra parameters that do not lower the held-out error are not preferred); otherwise
``preferred_model`` is ``null`` and ``preferred_reason`` gives the margins.

**BIC** (reported, not used for the choice): $N_e \ln(\mathrm{RSS}/N) + k\ln N_e$ of the fit to the
whole log, with one effective sample count $N_e = N/\kappa$ for all candidates (κ the largest
residual-autocorrelation factor of the candidates): the residuals of filtered derivatives are
correlated, and N samples would overstate the evidence by κ.

**Identified?**  Each candidate's parameters get ``identified`` like the Dahl fit's: the interval
width limit, and for σ the residual-structure check of :mod:`identification.structure` on the
candidate's own residuals and tangent.  Maxwell-slip's element layout (``maxwell_slip_like_dahl``,
``elements`` from the config) is assumed, not fitted, and σ (its slope before the first break)
depends on it: a refit with twice the elements that moves σ by more than its interval marks σ not
identified (``layout``).  The nominal model taken from a preferred non-Dahl candidate is usable
only when its σ and F_C are identified.

**Intervals** of each candidate's parameters: the method of :mod:`identification.intervals` chosen
by ``interval`` (default leave-one-move-out jackknife) on the Jacobian of the residuals in the fit
coordinates, plus the derivative filter's systematic part (the fit at 4/3 of the cutoff) as for
the Dahl fit.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import sys
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from niasa_jax.config.study import FrictionSection
from niasa_jax.errors import NiasaError
from niasa_jax.models.friction import MODELS, friction_params

from .fit import (FitOptions, Problem, Scale, compiled_optimizer, run_optimizer, from_params, initial_guess, physical, semilinear_jacobian, start_points,
                  to_params)
from .intervals import Z975, autocorrelation_factor
from .inverse_dynamics import PARAM_NAMES, PARAM_UNITS, Prepared, friction_branches, pad_stack, smooth_average

__all__ = ["CANDIDATES", "FOLDS", "Z_MARGIN", "compare_models", "heldout_masks", "nominal_friction", "parse_models",
           "predict_force"]

FOLDS = 2
Z_MARGIN = 2.0
SIGN_P = 0.025  # one-sided sign test over moves: the level of Z_MARGIN = 2 for a normal statistic
MIN_EXCESS = 1e-3  # and by more than this fraction of the best's held-out squared error (0.05 % of its rms)
MAXWELL_ELEMENTS = FrictionSection().elements  # the study default [friction] elements
BASE_JSON = {"sigma": "sigma", "f_c": "f_c", "mass": "mass", "viscous": "viscous", "offset": "force_offset"}
SHAPE_START = 1.05  # off i = 1, where the closed form's 1/(1 - i) loses the gradient's precision
LOG_BASE = (True, True, True, False, False)  # σ, F_C, m fitted as log p; b, u_0 linear (identification.fit)


class Extra(NamedTuple):
    """A friction parameter beyond σ and F_C."""

    name: str  # JSON name in the candidate's "parameters"
    key: str  # its key in the [friction] section of niasa_jax.config.DEFAULTS
    unit: str
    log: bool  # fitted as log p (else linear, step the viscous scale F_C / rms(v))
    start: float  # starting value (the nested model's value where there is one)


class Candidate(NamedTuple):
    name: str  # niasa_jax.friction registry name
    extras: tuple[Extra, ...]
    nests: tuple[str, ...]  # candidates that are special cases of this one
    rate_dependent: bool  # needs the per-sample scan (update uses dt)
    sigma_start: float  # factor on the Dahl half-way σ guess (Maxwell-slip: Masing's 2, module docstring of fit)
    elements: int = MAXWELL_ELEMENTS  # Maxwell-slip element count (static)


CANDIDATES: dict[str, Candidate] = {
    "dahl": Candidate("dahl", (), (), False, 1.0),
    "dahl_shape": Candidate("dahl_shape", (Extra("shape", "shape", "-", True, SHAPE_START),), ("dahl",), False, 1.0),
    "lugre": Candidate("lugre", (Extra("lugre_sigma1", "lugre_sigma1_Ns_per_m", "N*s/m", False, 0.0),
                                 Extra("lugre_stribeck_ratio", "lugre_stribeck_ratio", "-", True, 1.0),
                                 Extra("lugre_stribeck_velocity", "lugre_stribeck_velocity_m_s", "m/s", True, 1e-3)),
                       ("dahl",), True, 1.0),
    # A reversal from saturation retraces the virgin curve stretched by 2 (Masing): the Dahl
    # half-way guess sees half the initial stiffness.
    "maxwell_slip": Candidate("maxwell_slip", (), (), False, 2.0),
}


def parse_models(models) -> tuple[str, ...]:
    """``"dahl,lugre"`` or a list -> validated candidate names (order kept, duplicates dropped)."""
    items = models.split(",") if isinstance(models, str) else list(models)
    names = tuple(dict.fromkeys(n.strip() for n in items if n.strip()))
    bad = [n for n in names if n not in CANDIDATES]
    if bad or not names:
        raise NiasaError(f"--models: unknown model {bad[0] if bad else '(none)'!r}; expected a comma-separated subset of "
                         f"{','.join(CANDIDATES)}")
    return names


# ----------------------------------------------------------------------------------------------
# jitted core (one log): parameters, friction force, prediction, objective


class CandScale(NamedTuple):
    """Per-log scales of a candidate's parameter map (a batch adds a leading axis)."""

    base: Scale  # σ, F_C, m, b, u_0 as in identification.fit
    extra_0: jax.Array  # (E,) starting values of the extras
    extra_step: jax.Array  # (E,) linear extras' step per unit θ (log extras: unused)
    dt: jax.Array  # sample period [s] (the rate-dependent update's time step)


def natural(cand: Candidate, theta, sc: CandScale, mask5, fixed5):
    """θ (5 + E,) -> (ModelParams, extras tuple) in natural units."""
    mp = to_params(theta[:5], sc.base, mask5, fixed5)
    ex = tuple(sc.extra_0[i] * jnp.exp(theta[5 + i]) if e.log else sc.extra_0[i] + sc.extra_step[i] * theta[5 + i]
               for i, e in enumerate(cand.extras))
    return mp, ex


def friction_model(cand: Candidate, sigma, f_c, extras):
    """The registry's model object and parameter pytree for natural σ [N/m], F_C [N], extras."""
    if cand.name == "dahl_shape":
        # the closed form divides by 1 - i: keep off i = 1 exactly (there it is Dahl; 1e-7 off it the
        # branch differs from Dahl's by ~1e-9 relative), so the fit may start on the nested model
        fp = friction_params(cand.name, sigma, f_c, shape=jnp.where(jnp.abs(extras[0] - 1.0) < 1e-7, 1.0 + 1e-7, extras[0]))
    elif cand.name == "lugre":
        fp = friction_params(cand.name, sigma, f_c, lugre_sigma1=extras[0], lugre_stribeck_ratio=extras[1], lugre_v_s=extras[2])
    elif cand.name == "maxwell_slip":
        fp = friction_params(cand.name, sigma, f_c, n_elements=cand.elements)
    else:
        fp = friction_params(cand.name, sigma, f_c)
    return MODELS[cand.name], fp


def friction_force(cand: Candidate, sigma, f_c, extras, traj, dt):
    """Friction force [N] at every sample of ``traj``, from force 0 at sample 0."""
    model, fp = friction_model(cand, sigma, f_c, extras)
    if not cand.rate_dependent:
        return friction_branches(model, fp, traj.branch_dx, traj.branch, traj.disp, reset=traj.branch_reset)

    def body(z, d):
        z = model.update(fp, z, d, dt)
        return z, model.force(fp, z)

    z0 = model.init(fp, jnp.zeros((), jnp.result_type(traj.dx, sigma)))
    if traj.branch_reset is None:
        _, f = jax.lax.scan(body, z0, traj.dx)
        return f

    # a pooled log (inverse_dynamics.concatenate): from force 0 again at each log's first sample,
    # the first sample of a branch whose start resets
    first = jnp.concatenate([jnp.ones((1,), bool), traj.branch[1:] != traj.branch[:-1]])
    restart = first & traj.branch_reset[traj.branch]

    def body_reset(z, dr):
        d, r = dr
        return body(jax.tree.map(lambda a, b: jnp.where(r, a, b), z0, z), d)

    _, f = jax.lax.scan(body_reset, z0, (traj.dx, restart))
    return f


def predict_force(cand: Candidate, theta, traj, sc: CandScale, mask5, fixed5):
    """Predicted triangle-averaged motor force m â + b v̂ + N[F_r] + u_0 [N], shape (n,)."""
    mp, ex = natural(cand, theta, sc, mask5, fixed5)
    fr = friction_force(cand, mp.sigma, mp.f_c, ex, traj, sc.dt)
    return mp.mass * traj.acceleration + mp.viscous * traj.velocity + smooth_average(fr, traj.smooth_c) + mp.offset


def residuals(cand: Candidate, theta, traj, sc, mask5, fixed5):
    return traj.weight * (traj.force - predict_force(cand, theta, traj, sc, mask5, fixed5))


def objective(cand: Candidate, theta, traj, sc, mask5, fixed5):
    """Squared relative force error over the weighted samples (as identification.fit.objective)."""
    r = residuals(cand, theta, traj, sc, mask5, fixed5)
    return jnp.sum(r * r) / jnp.maximum(jnp.sum(traj.weight), 1.0) / sc.base.loss_scale


def residual_jacobian(cand: Candidate, theta, traj, sc, mask5, fixed5):
    """Scaled residuals (n,) and their Jacobian (n, 5 + E), Σ r² = :func:`objective`
    (:func:`identification.fit.semilinear_jacobian`: the friction parameters σ, F_C and the extras
    are the only tangents through the friction model)."""

    def nat(th):
        mp, ex = natural(cand, th, sc, mask5, fixed5)
        return jnp.stack([mp.mass, mp.viscous, mp.offset]), jnp.stack([mp.sigma, mp.f_c, *ex])

    def friction_avg(f):
        return smooth_average(friction_force(cand, f[0], f[1], tuple(f[2 + i] for i in range(len(cand.extras))), traj, sc.dt),
                              traj.smooth_c)

    norm = jax.lax.rsqrt(jnp.maximum(jnp.sum(traj.weight), 1.0) * sc.base.loss_scale)
    return semilinear_jacobian(theta, traj, nat, friction_avg, norm)


# Maxwell-slip's layout check: the same model with twice the elements (maxwell_slip_like_dahl spaces
# them evenly over 0..4 F_C/sigma, so the first break moves from 0.5 to 0.25 F_C/sigma)
LAYOUT_CHECK = CANDIDATES["maxwell_slip"]._replace(elements=2 * MAXWELL_ELEMENTS)
_PROBLEMS = {cand: Problem(functools.partial(objective, cand), functools.partial(residual_jacobian, cand))
             for cand in (*CANDIDATES.values(), LAYOUT_CHECK)}  # stable, for the jit cache


# ----------------------------------------------------------------------------------------------
# held-out split


def heldout_masks(prep: Prepared, folds: int = FOLDS, guard: int | None = None) -> tuple[list[np.ndarray], list[np.ndarray], dict]:
    """Fit and score weights for each fold, and the split's description.

    Returns ``(fit_weights, score_weights, split)``: lists of (n,) 0/1 arrays, one per fold, with
    ``fit_weights[f] * score_weights[f] == 0`` everywhere and every usable sample (outside the
    guard) scored in exactly one fold (module docstring).
    """
    w = np.asarray(prep.traj.weight) > 0
    n = w.size
    blocks = prep.blocks if prep.blocks is not None else np.zeros(n, np.int64)
    ids = np.unique(blocks[w])
    if ids.size < 2 * folds:
        raise NiasaError(f"--models needs at least {2 * folds} moves to hold some out, the log has {ids.size}; "
                         "record more moves, or leave out --models (the Dahl fit alone, without a held-out comparison)")
    fold = np.full(n, -1)
    fold_of = np.full(int(blocks.max()) + 1, -1)
    fold_of[ids] = (np.arange(ids.size) // 2) % folds  # pairs of moves: both directions in every fold
    fold = fold_of[blocks]
    g = int(math.ceil(2.0 * prep.sample_rate_hz / prep.cutoff_hz)) if guard is None else int(guard)
    near = np.zeros(n, bool)
    for b in np.nonzero(np.diff(fold) != 0)[0] + 1:  # boundaries between folds
        near[max(b - g, 0): b + g] = True
    use = w & ~near & (fold >= 0)
    fit_w = [(use & (fold != f)).astype(np.float64) for f in range(folds)]
    score_w = [(use & (fold == f)).astype(np.float64) for f in range(folds)]
    split = {"method": f"{folds}-fold cross-fitting over moves", "assignment": f"move j (log order) held out in fold floor(j/2) mod {folds}",
             "folds": folds, "moves": int(ids.size), "guard_samples": g,
             "fold_moves": [[int(i) for i in ids[(np.arange(ids.size) // 2) % folds == f]] for f in range(folds)],
             "fit_samples": [int(x.sum()) for x in fit_w], "scored_samples": [int(x.sum()) for x in score_w]}
    return fit_w, score_w, split


# ----------------------------------------------------------------------------------------------
# fitting a candidate (batched over the whole log, the folds and the second-cutoff copy)


def _scale(cand: Candidate, prep: Prepared, opts: FitOptions) -> tuple[np.ndarray, CandScale]:
    p0, base, _ = initial_guess(prep, opts)
    if "sigma" not in dict(opts.fixed):
        p0 = p0.copy()
        p0[0] *= cand.sigma_start
        base = base._replace(sigma=np.float64(p0[0]))
    ex0 = np.array([e.start for e in cand.extras], np.float64)
    step = np.array([0.0 if e.log else float(base.viscous) for e in cand.extras], np.float64)
    return p0, CandScale(base, ex0, step, np.float64(1.0 / prep.sample_rate_hz))


def _fit(cand: Candidate, trajs: list, scales: list[CandScale], opts: FitOptions):
    """One batched run (vmapped over trajectories and starts); best θ (L, 5 + E), objective (L,),
    converged (L,), iterations (L,), compile seconds."""
    E = len(cand.extras)
    mask5 = opts.fit_mask()
    th5 = start_points(opts.starts, mask5)
    th0 = np.concatenate([th5, np.zeros((opts.starts, E))], axis=1)
    if E and opts.starts > 1:  # later starts also jitter the extras (seeded, 10 % in their own scale)
        th0[1:, 5:] = np.random.default_rng(1).normal(0.0, 0.1, (opts.starts - 1, E))
    th0 = np.broadcast_to(th0, (len(trajs),) + th0.shape).copy()
    sc = jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *scales)
    data = (pad_stack(trajs), sc, jnp.asarray(mask5), jnp.asarray(opts.fixed_values()))
    init, adam_chunk, lbfgs_chunk = compiled_optimizer(_PROBLEMS[cand], opts, batch_axes=1)
    st, compile_s = run_optimizer(init, adam_chunk, lbfgs_chunk, jnp.asarray(th0), data, opts, f"model {cand.name}: {len(trajs)} fit(s)")
    vals = np.asarray(st.value)
    vals = np.where(np.isfinite(vals), vals, np.inf)
    best = np.argmin(vals, axis=1)
    rows = np.arange(len(trajs))
    return (np.asarray(st.theta)[rows, best], vals[rows, best], np.asarray(st.done)[rows, best], np.asarray(st.it)[rows, best],
            compile_s)


def _jnp(tree):
    return jax.tree.map(jnp.asarray, tree)


# the log is an argument of these (a closure over it would bake it in as constants and compile
# again for every log)
_predict_force = jax.jit(predict_force, static_argnums=0)


@functools.partial(jax.jit, static_argnums=0)
def _residuals_and_jacobian(cand: Candidate, theta, traj, sc, mask5, fixed5):
    """Unscaled residuals (n,) and ∂r/∂θ (n, 5 + E) of ``cand`` at θ: :func:`residual_jacobian`
    (the fit's structured Jacobian) without its normalisation."""
    r, J = residual_jacobian(cand, theta, traj, sc, mask5, fixed5)
    unscale = jnp.sqrt(jnp.maximum(jnp.sum(traj.weight), 1.0) * sc.base.loss_scale)
    return r * unscale, J * unscale


def _parameters(cand: Candidate, theta, prep: Prepared, sc: CandScale, opts: FitOptions, interval: str, theta_alt) -> tuple[dict, dict]:
    """Values and 95 % intervals (the chosen interval method in the fit coordinates θ), and the
    residual statistics of the fit to the whole log."""
    from .report import MAX_REL_HALF_WIDTH, interval_u
    from .structure import summary, verdict

    mask5 = opts.fit_mask()
    fixed5 = opts.fixed_values()
    E = len(cand.extras)
    free = np.concatenate([mask5, np.ones(E, bool)])
    idx = np.nonzero(free)[0]
    traj, scj = _jnp(prep.traj), _jnp(sc)
    m5, f5 = jnp.asarray(mask5), jnp.asarray(fixed5)
    th = jnp.asarray(theta)

    def r_of_delta(delta):
        return residuals(cand, th.at[idx].add(delta), traj, scj, m5, f5)

    r, J = _residuals_and_jacobian(cand, th, traj, scj, m5, f5)  # one compiled pass
    r, J = np.asarray(r), np.asarray(J)[:, idx]
    w = np.asarray(prep.traj.weight)
    blocks = prep.blocks if prep.blocks is not None else np.zeros(r.size, np.int64)
    lin = {"r": r, "J": J, "du": None, "idx": list(idx), "w": w, "r_of_delta": r_of_delta}
    lo, hi, _ = interval_u(lin, blocks, None, interval)  # the identifier's interval methods, in θ
    if theta_alt is not None:  # the derivative filter's systematic part, as interval_u adds it for Dahl
        sys_u = np.asarray(theta_alt)[idx] - np.asarray(theta)[idx]
        lo, hi = -np.hypot(lo, Z975 * sys_u), np.hypot(hi, Z975 * sys_u)
    mp, ex = natural(cand, th, scj, m5, f5)
    check = None
    if mask5[0] and mask5[1]:
        from .structure import features, structure_check

        check = structure_check(J, r, blocks, features(prep, float(mp.sigma), float(mp.f_c)), float(w.sum()))
    values = [float(v) for v in mp] + [float(v) for v in ex]
    names = [BASE_JSON[n] for n in PARAM_NAMES] + [e.name for e in cand.extras]
    units = [PARAM_UNITS[n] for n in PARAM_NAMES] + [e.unit for e in cand.extras]
    is_log = list(LOG_BASE) + [e.log for e in cand.extras]
    steps = [None, None, None, float(sc.base.viscous), float(sc.base.force_scale)] + [float(s) for s in sc.extra_step]
    out = {}
    fixed_names = {n for n, _ in opts.fixed}
    for j in range(5 + E):
        entry: dict[str, Any] = {"value": values[j], "unit": units[j], "ci95": None}
        if not free[j]:
            entry["fixed"] = True
            entry["reason"] = "fixed by the user" if PARAM_NAMES[j] in fixed_names else "not fitted (--fit)"
        else:
            a, b = float(lo[list(idx).index(j)]), float(hi[list(idx).index(j)])
            if is_log[j]:
                ci = [values[j] * math.exp(max(a, -700.0)), values[j] * math.exp(min(b, 700.0))]
                rel = 0.5 * (b - a)
            else:
                ci = [values[j] + a * steps[j], values[j] + b * steps[j]]
                rel = 0.5 * (b - a) * steps[j] / max(abs(values[j]), steps[j])
            if all(map(math.isfinite, ci)):
                entry["ci95"] = ci
            entry["rel_half_width"] = rel
            entry["identified"] = bool(math.isfinite(rel) and rel <= MAX_REL_HALF_WIDTH)
            if not entry["identified"]:
                _fail(entry, "interval_width", f"95% interval too wide (relative half-width {rel:.3g} > {MAX_REL_HALF_WIDTH})")
            if j == 0 and check is not None:  # the identifier's residual-structure check, on this candidate's residuals
                entry["model_error"] = summary(check, values[1])
                why = verdict(check, values[1], rel, hint=f"the {cand.name} model does not fit this friction either")
                if why:
                    _fail(entry, "model_error", why)
        out[names[j]] = entry
    N = float(w.sum())
    stats = {"rss_N2": float(r @ r), "samples": N, "kappa": autocorrelation_factor(r[w > 0]), "free_parameters": int(idx.size)}
    return out, stats


def _heldout_sse(cand: Candidate, thetas, prep: Prepared, sc: CandScale, opts: FitOptions, score_w: list[np.ndarray]):
    """Per-move held-out SSE [N²] and force sum of squares [N²] (G,) over all folds."""
    traj, scj = _jnp(prep.traj), _jnp(sc)
    m5, f5 = jnp.asarray(opts.fit_mask()), jnp.asarray(opts.fixed_values())
    pred = lambda th: _predict_force(cand, th, traj, scj, m5, f5)  # noqa: E731
    blocks = prep.blocks if prep.blocks is not None else np.zeros(traj.force.size, np.int64)
    nb = int(blocks.max()) + 1
    sse, ssf = np.zeros(nb), np.zeros(nb)
    f = np.asarray(prep.traj.force)
    for th, sw in zip(thetas, score_w):
        r = f - np.asarray(pred(jnp.asarray(th)))
        sse += np.bincount(blocks, weights=sw * r * r, minlength=nb)
        ssf += np.bincount(blocks, weights=sw * f * f, minlength=nb)
    return sse, ssf


def _layout_check(params: dict, prep: Prepared, sc: CandScale, opts: FitOptions) -> None:
    """Maxwell-slip's element layout is an assumption (``maxwell_slip_like_dahl``), not a fitted
    quantity, and σ (the slope before the first break) hangs on it: refit the whole log with twice
    the elements; σ is not identified when it moves by more than its interval's half-width and 1 %
    (measured: on a log whose elements break at 0.1…5 F_C/σ, geometric, the 8-element fit says
    σ −18 % ± 2 %)."""
    from .structure import SIGMA_SHIFT_REL

    th, _, done, _, _ = _fit(LAYOUT_CHECK, [prep.traj], [sc], dataclasses.replace(opts, starts=1))
    mp, _ = natural(LAYOUT_CHECK, jnp.asarray(th[0]), _jnp(sc), jnp.asarray(opts.fit_mask()), jnp.asarray(opts.fixed_values()))
    e = params["sigma"]
    shift = math.log(float(mp.sigma) / e["value"])
    e["layout_check"] = {"elements": LAYOUT_CHECK.elements, "sigma": float(mp.sigma), "sigma_shift_rel": math.expm1(shift),
                         "converged": bool(done[0])}
    if abs(shift) > max(e.get("rel_half_width", 0.0), SIGMA_SHIFT_REL):
        _fail(e, "layout", f"element layout: with {LAYOUT_CHECK.elements} instead of {MAXWELL_ELEMENTS} elements sigma moves by "
              f"{math.expm1(shift):+.1%}, more than its interval (+-{math.expm1(e.get('rel_half_width', 0.0)):.2%}) and "
              f"{SIGMA_SHIFT_REL:.0%}: the log's virgin curve is not this layout's")


def _fail(entry: dict, code: str, text: str) -> None:
    """Mark a parameter entry not identified, adding the check's code and sentence."""
    entry["identified"] = False
    entry["reason"] = "; ".join(filter(None, [entry.get("reason"), text]))
    entry["failed_checks"] = entry.get("failed_checks", []) + [code]


def fit_candidate(name: str, prep: Prepared, alt: Prepared | None, opts: FitOptions, interval: str, fit_w, score_w,
                  dahl_entry: dict | None = None, dahl_folds: list | None = None) -> dict:
    """Fit one candidate to each fold's fitting moves and to the whole log (and its second-cutoff
    copy), in one batch; its parameters with intervals, per-move held-out errors, BIC inputs.

    ``dahl_entry`` (for ``dahl``): the identifier's own entry for this log (same model, same
    objective), whose parameters and residual statistics are reused instead of fitting the whole
    log twice; ``dahl_folds`` (one :class:`identification.fit.FitResult` per fold): the folds already fitted by the
    identifier's own batch (:func:`identification.fit.fit_logs`, same objective), so the default
    ``models="dahl"`` adds no compilation of another optimiser.  All fits share one parameter
    scale (the whole log's), so their θ compare.
    """
    cand = CANDIDATES[name]
    t0 = time.perf_counter()
    _, sc = _scale(cand, prep, opts)
    k = len(fit_w)
    reuse = name == "dahl" and dahl_entry is not None
    trajs = [prep.traj._replace(weight=np.asarray(prep.traj.weight) * fw) for fw in fit_w]
    if not reuse:
        trajs += [prep.traj] + ([alt.traj] if alt is not None else [])
    if reuse and dahl_folds is not None:
        for j, r in enumerate(dahl_folds):
            if not physical(r.params):  # the held-out scores need every fold's fit in the shared scale
                raise NiasaError(f"--models: the Dahl fit to held-out fold {j + 1} left the physical range "
                                 f"({', '.join(f'{n} {v:.3g}' for n, v in zip(PARAM_NAMES, r.params))}); fix the parameter the log "
                                 "does not resolve (e.g. --mass) or compare models without it")
        thetas = np.stack([from_params(np.asarray(r.params, np.float64), sc.base) for r in dahl_folds])
        done, compile_s = np.array([True] * k), 0.0
    else:
        thetas, values, done, _, compile_s = _fit(cand, trajs, [sc] * len(trajs), opts)
    if reuse:
        params = dahl_entry["parameters"]
        N = float(np.sum(prep.traj.weight))
        stats = {"rss_N2": dahl_entry["fit"]["rmse_N"] ** 2 * N, "samples": N,
                 "kappa": dahl_entry["diagnostics"]["kappa_autocorrelation"],
                 "free_parameters": int(sum(1 for e in params.values() if not e.get("fixed")))}
        converged, full_rel = bool(dahl_entry["fit"]["converged"]), float(dahl_entry["fit"]["relative_error"])
        if dahl_folds is not None:
            done = np.array([bool(r.converged) for r in dahl_folds])
    else:
        params, stats = _parameters(cand, thetas[k], prep, sc, opts, interval, thetas[k + 1] if alt is not None else None)
        converged, full_rel = bool(done[k]), math.sqrt(float(values[k]))
    if name == "maxwell_slip" and not reuse and opts.fit_mask()[0]:
        _layout_check(params, prep, sc, opts)
    sse, ssf = _heldout_sse(cand, thetas[:k], prep, sc, opts, score_w)
    return {"parameters": params, "stats": stats, "sse": sse, "ssf": ssf, "converged": converged,
            "folds_converged": [bool(d) for d in done[:k]], "fit_relative_error": full_rel,
            "seconds": time.perf_counter() - t0, "compile_seconds": compile_s}


# ----------------------------------------------------------------------------------------------
# the choice, and the blocks of the output JSON

RULE = (f"held-out moves ({FOLDS}-fold cross-fitting over moves); best = smallest held-out relative error; another candidate is "
        f"worse when its excess held-out squared relative error exceeds {MIN_EXCESS:g} of the best's squared error and either "
        f"{Z_MARGIN:g} standard errors of its move-to-move paired difference or a one-sided sign test over the moves at p < {SIGN_P:g} "
        f"(it does worse on more moves than chance allows); among the candidates not worse than the best, the preferred one is the only one, or the one the others all "
        "contain as a special case (fewer parameters, no significant held-out gain from the extra ones); otherwise null")


def choose(results: dict[str, dict]) -> tuple[str | None, str, dict, list[str]]:
    """Apply :data:`RULE` to per-move held-out errors; returns (preferred or None, reason,
    comparisons, the candidates the data cannot separate from the best)."""
    err = {n: math.sqrt(r["sse"].sum() / r["ssf"].sum()) if r["ssf"].sum() > 0 else math.inf for n, r in results.items()}
    err = {n: (e if math.isfinite(e) else math.inf) for n, e in err.items()}
    best = min(err, key=err.get)
    scored = results[best]["ssf"] > 0
    total = float(results[best]["ssf"].sum())
    comps: dict[str, dict] = {}
    for n, r in results.items():
        if n == best:
            continue
        d = (r["sse"] - results[best]["sse"])[scored] / total
        G = d.size
        D = float(d.sum())
        se = float(math.sqrt(G / max(G - 1, 1) * np.sum((d - d.mean()) ** 2))) if G > 1 else math.inf
        z = D / se if se > 0 else (math.inf if D > 0 else 0.0)
        k = int(np.sum(d > 0))  # moves on which it does worse than the best
        p_sign = sum(math.comb(G, j) for j in range(k, G + 1)) / 2.0 ** G if G else 1.0
        worse = (not math.isfinite(D)) or ((z > Z_MARGIN or p_sign < SIGN_P) and D > MIN_EXCESS * err[best] ** 2)
        comps[n] = {"vs": best, "excess_squared_relative_error": D, "standard_error": se, "z": z,
                    "moves_worse": k, "moves": G, "sign_test_p": p_sign, "worse": bool(worse),
                    "heldout_relative_error_difference": err[n] - err[best]}
    tied = [best] + [n for n, c in comps.items() if not c["worse"]]

    def margin(n):
        c = comps[n]
        return f"{n} {err[n]:.4%} (excess {c['excess_squared_relative_error']:.3g} = {c['z']:.1f} SE)"

    if len(results) == 1:
        return best, f"the only candidate ({best}); held-out relative error {err[best]:.4%}", comps, tied
    others = ", ".join(margin(n) for n in comps)
    if len(tied) == 1:
        return best, (f"{best} has the smallest held-out relative error, {err[best]:.4%}; every other candidate is worse by more "
                      f"than {Z_MARGIN:g} standard errors of the move-to-move difference: {others}"), comps, tied
    simple = [s for s in tied if all(s in CANDIDATES[o].nests for o in tied if o != s)]
    if simple:
        s = simple[0]
        return s, (f"{s} is a special case of {', '.join(o for o in tied if o != s)}, whose extra parameters do not lower the "
                   f"held-out error by more than {Z_MARGIN:g} standard errors (best {best} {err[best]:.4%}; {others})"), comps, tied
    return None, (f"the data cannot separate {', '.join(tied)}: their held-out errors differ by less than {Z_MARGIN:g} standard "
                  f"errors of the move-to-move difference (best {best} {err[best]:.4%}; {others})"), comps, tied


def compare_models(prep: Prepared, alt: Prepared | None, names, opts: FitOptions, *, interval: str = "jackknife",
                   dahl_entry: dict | None = None, dahl_folds: list | None = None, verbose: bool = False) -> dict:
    """Fit every candidate in ``names`` to ``prep`` (one log, or several concatenated); returns
    the JSON blocks ``models``, ``preferred_model``, ``preferred_reason``, ``heldout_split``,
    ``model_selection``.  ``dahl_entry``, ``dahl_folds``: see :func:`fit_candidate`
    (``dahl_folds`` must have been fitted with the weights of :func:`heldout_masks` of ``prep``)."""
    names = parse_models(names)
    fit_w, score_w, split = heldout_masks(prep)
    results = {}
    for n in names:
        results[n] = fit_candidate(n, prep, alt, opts, interval, fit_w, score_w, dahl_entry if n == "dahl" else None,
                                   dahl_folds if n == "dahl" else None)
        if verbose:
            r = results[n]
            print(f"  model {n}: held-out relative error {math.sqrt(r['sse'].sum() / max(r['ssf'].sum(), 1e-300)):.4%} "
                  f"({r['seconds']:.1f} s)", file=sys.stderr)
    kappa = max(float(r["stats"]["kappa"]) for r in results.values())
    N = float(results[names[0]]["stats"]["samples"])
    Ne = N / kappa
    models = {}
    for n, r in results.items():
        st = r["stats"]
        models[n] = {"parameters": r["parameters"],
                     "heldout_relative_error": math.sqrt(r["sse"].sum() / r["ssf"].sum()) if r["ssf"].sum() > 0 else None,
                     "heldout_move_relative_errors": [math.sqrt(a / b) for a, b in zip(r["sse"], r["ssf"]) if b > 0],
                     "fit_relative_error": r["fit_relative_error"],
                     "bic": Ne * math.log(max(st["rss_N2"], 1e-300) / N) + st["free_parameters"] * math.log(Ne),
                     "free_parameters": st["free_parameters"], "converged": r["converged"], "folds_converged": r["folds_converged"],
                     "seconds": r["seconds"], "compile_seconds": r["compile_seconds"]}
    preferred, reason, comps, tied = choose(results)
    return {"models": models, "preferred_model": preferred, "preferred_reason": reason, "heldout_split": split,
            "model_selection": {"rule": RULE, "margin_standard_errors": Z_MARGIN, "comparisons": comps, "not_separable_from_best": tied,
                                "bic": f"N_e ln(RSS/N) + k ln N_e of the whole-log fit, N_e = N/kappa = {Ne:.6g} (kappa {kappa:.3g}, the "
                                       "largest residual-autocorrelation factor of the candidates); reported, not used for the choice"}}


DERIVED = {
    "dahl": "dahl fit: sigma and F_C themselves",
    "dahl_shape": "dahl_shape fit: sigma_hat = sigma, the virgin curve's slope at F = 0 (dF/dx = sigma (1 - F/F_C)^i); "
                  "f_c_hat = F_C, its saturation level",
    "lugre": "lugre fit: sigma_hat = sigma0, the slope of the quasi-static virgin curve at F = 0; f_c_hat = F_C, the sliding "
             "level above the Stribeck velocity (the level at rest is F_S = lugre_stribeck_ratio x F_C)",
    "maxwell_slip": "maxwell_slip fit: sigma_hat = sum of the element stiffnesses, the virgin curve's slope at F = 0; "
                    "f_c_hat = sum of the break forces, its saturation level",
}
FRICTION_KEYS = {"sigma": "sigma_N_per_m", "f_c": "f_c_N"}


def friction_block(name: str, params: dict) -> dict:
    """``{"model", "params", "ci95"}`` with the keys of the [friction] section of the config."""
    cand = CANDIDATES[name]
    keys = dict(FRICTION_KEYS, **{e.name: e.key for e in cand.extras})
    values = {key: params[pname]["value"] for pname, key in keys.items()}
    if name == "maxwell_slip":  # the assumed element layout (not fitted)
        values.update(elements=cand.elements)
    return {"model": name, "params": values, "ci95": {key: params[pname].get("ci95") for pname, key in keys.items()}}


def stage_block(params: dict) -> dict:
    return {"mass_kg": params["mass"]["value"], "viscous_Ns_per_m": params["viscous"]["value"],
            "ci95": {"mass_kg": params["mass"].get("ci95"), "viscous_Ns_per_m": params["viscous"].get("ci95")}}


def nominal_friction(nominal: dict, entry: dict | None, selection: dict | None = None) -> dict:
    """The nominal block with the full friction model and the stage added (``friction``, ``stage``).

    Without a model comparison, or when Dahl is preferred, they come from the identifier's own Dahl
    fit (``entry``) and the NIASA numbers are unchanged.  For another preferred model, the NIASA
    numbers are its virgin curve's initial stiffness and Coulomb level (``derived``), usable when its
    fit converged and its σ and F_C are identified (interval width; for σ also the identifier's
    residual-structure check, :mod:`identification.structure`, on this model's residuals); the Dahl fit's numbers are
    kept under ``dahl``.  When the data cannot tell, the Dahl fit is used if Dahl is among the
    candidates the data cannot separate, else the one with the smallest held-out error.
    """
    out = dict(nominal)
    if entry is None:
        return out
    chosen = "dahl"
    if selection is not None:
        pref = selection["preferred_model"]
        tied = selection["model_selection"]["not_separable_from_best"]
        chosen = pref if pref is not None else ("dahl" if "dahl" in tied else tied[0])
        out["model_choice"] = (f"preferred model {pref}" if pref is not None else
                               f"undecided among {', '.join(tied)}; using {chosen}")
    if chosen == "dahl":
        out.update(friction=friction_block("dahl", entry["parameters"]), stage=stage_block(entry["parameters"]), derived=DERIVED["dahl"])
        return out
    m = selection["models"][chosen]
    ps = m["parameters"]
    out["dahl"] = {k: nominal.get(k) for k in ("sigma_hat_N_per_m", "f_c_hat_N", "usable", "reason", "failed_checks")}
    reasons, failed = [], []
    if not m["converged"]:
        reasons.append(f"the {chosen} fit did not converge")
        failed.append(f"{chosen}.converged")
    for n in ("sigma", "f_c"):
        if not ps[n].get("identified"):
            reasons.append(f"{chosen} {n} not identified ({ps[n].get('reason', '')})")
            failed += [f"{chosen}.{n}.{c}" for c in ps[n].get("failed_checks", ["identified"])]
    out.update(sigma_hat_N_per_m=ps["sigma"]["value"], f_c_hat_N=ps["f_c"]["value"], derived=DERIVED[chosen], usable=not reasons,
               reason="; ".join(reasons) if reasons else f"{chosen} preferred on held-out moves; converged, sigma and f_c identified "
               "(interval width, residual-structure check)", failed_checks=failed, friction=friction_block(chosen, ps), stage=stage_block(ps))
    return out


def print_models(doc: dict, file=None) -> None:
    """The model table of an identify document (``niasa identify --models``)."""
    file = file or sys.stdout
    split = doc["heldout_split"]
    print(f"\nmodels (held out: {split['method']}, {split['moves']} moves, {split['assignment']}):", file=file)
    print(f"  {'model':<14}{'held-out err':>13}{'fit err':>10}{'BIC':>14}  {'z vs best':>9}  sigma [N/m]   f_c [N]", file=file)
    comps = doc["model_selection"]["comparisons"]
    for n, m in doc["models"].items():
        c = comps.get(n)
        z = "best" if c is None else f"{c['z']:.1f}"
        he = m["heldout_relative_error"]
        print(f"  {n:<14}{he if he is None else format(he, '.4%'):>13}{m['fit_relative_error']:>10.4%}{m['bic']:>14.1f}  {z:>9}  "
              f"{m['parameters']['sigma']['value']:<12.5g}  {m['parameters']['f_c']['value']:.5g}", file=file)
    print(f"  preferred: {doc['preferred_model']} - {doc['preferred_reason']}", file=file)
