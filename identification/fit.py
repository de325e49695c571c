r"""Gradient-based fit of the nominal model (σ, F_C, m, b, offset) to one or many stage logs.

Parameterisation (house style: positive parameters are fitted in log/softplus space, never
clipped).  With the initial guess $p^0$ of each log and the unconstrained vector $\theta \in
\mathbb R^5$ (starting near 0):

| parameter | map |
|---|---|
| σ, F_C, m | $p = p^0 e^{\theta}$ |
| b | $b = b^0 + s_b\,\theta$, $s_b = \hat F_C / \mathrm{rms}(\dot x)$ (signed: see below) |
| offset | $u_0 = u_0^0 + \hat F_C\,\theta$ |

The viscous coefficient is physically ≥ 0 but b = 0 is a legitimate value (the simulated plants
have none), and it sits at the end of softplus space: L-BFGS then spends its iterations chasing
θ_b → −∞ (measured: 40 iterations, θ_b reaching −16, on a 40,000-sample log) and the interval is
meaningless.  b enters the force linearly, so it is fitted as a signed linear coefficient; a clearly
negative b is reported as what it is, a model error.

Fixed parameters (``fixed``) replace the map's output, so their gradient is exactly zero.  The
objective is the mean squared force residual (:func:`identification.inverse_dynamics.loss`) divided by the
mean squared force, so its value is the squared relative force error.

Optimiser (``FitOptions.optimizer``): ``"lm"`` (default), Levenberg–Marquardt on the force
residuals with the structured Jacobian of :func:`semilinear_jacobian` (:func:`_make_lm`; its step
:func:`identification.lsq.damped_step`, shared with :mod:`identification.simfit`; JᵀJ, Jᵀr and rᵀr
summed over windows of :data:`WINDOW` samples, :func:`normal_equations`), or
``"adam_lbfgs"``: ``optax.adam`` for ``adam_steps`` steps (stopped early once no start improves the
objective by more than ``adam_rtol`` over a chunk), then ``optax.lbfgs`` (zoom line search,
``optax.value_and_grad_from_state``) until the gradient norm falls below ``gtol`` or the relative
objective change below ``ftol`` or ``max_iter``.  Both reach the same optimum (tested against
scipy's ``least_squares``); LM needs ~5 Jacobian passes where Adam + L-BFGS needs ~200 gradient
evaluations (``docs/identification.md``, Speed).  Several starts (σ spread ×4 per start around the
guess) run at once; the best one per log is kept.  Logs,
padded to one length with zero weight, are fitted in one vmapped computation (vmap over logs and
over starts); ``pooled`` fits one parameter set to all logs together.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import sys
import time
from typing import TYPE_CHECKING, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

if TYPE_CHECKING:  # imported where Adam + L-BFGS run: the default fit (LM) does not need it (0.13 s of a process's start)
    import optax

from niasa_jax.errors import NiasaError

from niasa_jax.models.friction import Dahl

from .inverse_dynamics import reversal_starts as reversal_starts  # (re-exported: its home until the blocked branches)
from .inverse_dynamics import (PARAM_NAMES, ModelParams, Prepared, Trajectory, branch_starts, device_padded, friction_branches, loss, pad_lengths,
                               pad_stack, smooth_average)
from . import store
from .lsq import damped_step

LOG_PARAMS = ("sigma", "f_c", "mass")
OPTIMIZERS = ("lm", "adam_lbfgs")
#: a parameter neither fitted nor fixed stays at this value (σ and F_C must be one or the other)
NOT_FITTED_DEFAULTS = {"mass": 1.0, "viscous": 0.0, "offset": 0.0}


class Scale(NamedTuple):
    """Per-log scales of the parameter map; each field shape () (or (L,) batched)."""

    sigma: jax.Array  # σ⁰ [N/m]
    f_c: jax.Array  # F_C⁰ [N]
    mass: jax.Array  # m⁰ [kg]
    viscous: jax.Array  # s_b [N·s/m]
    viscous_0: jax.Array  # b⁰ [N·s/m]
    offset: jax.Array  # u_0⁰ [N]
    force_scale: jax.Array  # F̂_C, scale of the offset step [N]
    loss_scale: jax.Array  # mean squared force [N²]


@dataclasses.dataclass(frozen=True)
class FitOptions:
    """What to fit and how long.  ``fixed`` maps parameter names to values in natural units."""

    fit: tuple[str, ...] = PARAM_NAMES
    fixed: tuple[tuple[str, float], ...] = ()
    starts: int = 3
    optimizer: str = "lm"  # OPTIMIZERS: Levenberg–Marquardt (default) or optax Adam + L-BFGS
    adam_steps: int = 150
    adam_lr: float = 0.05
    adam_rtol: float = 1e-3
    max_iter: int = 200
    gtol: float = 1e-9
    ftol: float = 1e-13
    lm_tol: float = 1e-12  # LM stops once the Gauss–Newton step would lower the objective by < lm_tol of it
    chunk: int = 25
    verbose: bool = False

    def fit_mask(self) -> np.ndarray:
        fixed = dict(self.fixed)
        return np.array([(n in self.fit) and (n not in fixed) for n in PARAM_NAMES])

    def fixed_values(self) -> np.ndarray:
        """Values of the parameters not fitted: ``fixed`` where given, else m 1 kg, b 0, offset 0
        (σ and F_C have no default: :func:`validate_options` asks for them)."""
        fixed = dict(self.fixed)
        return np.array([float(fixed.get(n, NOT_FITTED_DEFAULTS.get(n, 0.0))) for n in PARAM_NAMES])


def validate_options(opts: FitOptions) -> None:
    """Raise :class:`NiasaError` for unknown parameter names or impossible fixed values."""
    for n in opts.fit:
        if n not in PARAM_NAMES:
            raise NiasaError(f"--fit: unknown parameter {n!r}; expected a comma-separated subset of {','.join(PARAM_NAMES)}")
    for n, v in opts.fixed:
        if n not in PARAM_NAMES:
            raise NiasaError(f"fixed parameter {n!r} unknown; expected one of {', '.join(PARAM_NAMES)}")
        if not math.isfinite(v) or (n in LOG_PARAMS and v <= 0) or (n == "viscous" and v < 0):
            raise NiasaError(f"fixed value of {n} must be finite and {'> 0' if n in LOG_PARAMS else '>= 0' if n == 'viscous' else 'a number'}, got {v}")
    if opts.optimizer not in OPTIMIZERS:
        raise NiasaError(f"--optimizer must be one of {', '.join(OPTIMIZERS)}, got {opts.optimizer!r}")
    if opts.starts < 1 or opts.max_iter < 0 or opts.adam_steps < 0:
        raise NiasaError("--starts must be >= 1, --max-iter >= 0 and --adam-steps >= 0")
    if not opts.fit_mask().any():
        raise NiasaError("nothing to fit: every parameter is fixed")
    fixed = dict(opts.fixed)
    for n, flag in (("sigma", "--sigma"), ("f_c", "--f-c")):
        if n not in opts.fit and n not in fixed:  # the friction model has no neutral value to hold it at
            raise NiasaError(f"--fit leaves {n} out without a value: fit it or fix it with {flag}")


# ----------------------------------------------------------------------------------------------
# parameter map


def to_params(theta: jax.Array, scale: Scale, fit_mask: jax.Array, fixed: jax.Array) -> ModelParams:
    """θ (5,) -> :class:`ModelParams` (natural units); fixed entries take ``fixed``."""
    free = jnp.stack([
        scale.sigma * jnp.exp(theta[0]),
        scale.f_c * jnp.exp(theta[1]),
        scale.mass * jnp.exp(theta[2]),
        scale.viscous_0 + scale.viscous * theta[3],
        scale.offset + scale.force_scale * theta[4],
    ])
    p = jnp.where(fit_mask, free, fixed)
    return ModelParams(*(p[i] for i in range(5)))


@jax.jit
def _exp(theta: jax.Array) -> jax.Array:
    return jnp.exp(theta)


def natural_params(theta: np.ndarray, scale: Scale, fit_mask: np.ndarray, fixed: np.ndarray) -> np.ndarray:
    """:func:`to_params` of one θ (5,) on the host, natural (5,), the same bits as its op-by-op JAX
    evaluation: the exponentials by XLA (NumPy's ``exp`` differs from XLA's in the last bit for about
    one value in eight; XLA's is the same for a scalar and a vector), in one compiled program stored
    on disk (:func:`niasa_jax.engine.program_cache.call`), each product and sum rounded as JAX's
    separate ops round them (one jitted ``to_params`` contracts ``offset + force_scale·θ`` into an FMA,
    1 ulp off); op by op it was nine small programs to lower and load in every process."""
    from niasa_jax.engine import program_cache

    th = np.asarray(theta, np.float64)
    e = np.asarray(program_cache.call(_exp, "fit_exp", None, jax.device_put(th)))
    sc = Scale(*(np.float64(x) for x in scale))
    free = np.array([sc.sigma * e[0], sc.f_c * e[1], sc.mass * e[2], sc.viscous_0 + sc.viscous * th[3],
                     sc.offset + sc.force_scale * th[4]], np.float64)
    return np.where(np.asarray(fit_mask, bool), free, np.asarray(fixed, np.float64))


def physical(p: np.ndarray) -> bool:
    """Whether natural parameters (5,) lie inside the map's range: σ, F_C, m finite and > 0, b and
    the offset finite (:func:`to_params` reaches nothing else; an exponent that under- or
    overflowed leaves it)."""
    p = np.asarray(p, np.float64)
    return bool(np.all(np.isfinite(p)) and np.all(p[:3] > 0))


def from_params(p: np.ndarray, scale: Scale) -> np.ndarray:
    """Inverse of :func:`to_params` for the free map (NumPy, natural (5,) -> θ (5,)); ``p`` must be
    :func:`physical` (a NiasaError-free caller checks first)."""
    if not physical(p):
        raise ValueError(f"parameters outside the physical range (sigma, F_C, m must be > 0 and finite): {np.asarray(p).tolist()}")
    return np.array([
        math.log(p[0] / float(scale.sigma)), math.log(p[1] / float(scale.f_c)), math.log(p[2] / float(scale.mass)),
        (p[3] - float(scale.viscous_0)) / float(scale.viscous),
        (p[4] - float(scale.offset)) / float(scale.force_scale),
    ])


def warm_start(p: np.ndarray | None, guess: tuple[np.ndarray, Scale, dict], mask: np.ndarray) -> np.ndarray:
    """θ (5,) of a warm start from natural parameters ``p``; where ``p`` is not :func:`physical`
    (a neighbouring fit drove m to 0, say) or its θ not finite, the log's own initial guess (θ = 0)
    instead, said in the guess's notes (``fit.notes.warm_start``)."""
    _, scale, notes = guess
    if p is not None and physical(p):
        th = from_params(np.asarray(p, np.float64), scale)
        if np.all(np.isfinite(th)):
            return th * mask
    names = ", ".join(f"{n} = {v:.3g}" for n, v in zip(PARAM_NAMES, np.asarray(p, np.float64)) if not (np.isfinite(v) and (v > 0 or n not in LOG_PARAMS))) if p is not None else ""
    notes["warm_start"] = f"the neighbouring fit to start from is outside the physical range ({names}); started from the initial guess"
    return np.zeros(5)


def objective(theta: jax.Array, traj: Trajectory, scale: Scale, fit_mask: jax.Array, fixed: jax.Array) -> jax.Array:
    """Mean squared force residual / mean squared force (squared relative error) [-]."""
    return loss(to_params(theta, scale, fit_mask, fixed), traj) / scale.loss_scale


def pooled_objective(theta: jax.Array, trajs: Trajectory, scale: Scale, fit_mask: jax.Array, fixed: jax.Array) -> jax.Array:
    """One parameter set over a batch of logs: Σ weighted squared residuals / Σ weights / scale."""
    p = to_params(theta, scale, fit_mask, fixed)
    from .inverse_dynamics import residuals

    r = jax.vmap(lambda tr: residuals(p, tr))(trajs)
    return jnp.sum(r * r) / jnp.maximum(jnp.sum(trajs.weight), 1.0) / scale.loss_scale


def semilinear_jacobian(theta: jax.Array, traj: Trajectory, natural: Callable, friction_avg: Callable, norm: jax.Array):
    r"""Residuals and their Jacobian in θ for a prediction linear in (m, b, u_0), one pass.

    ``natural(θ) -> (lin, fric)``: lin = (m, b, u_0) (3,), fric the friction model's parameters (K,),
    both natural units; ``friction_avg(fric)`` the triangle-averaged friction force N[F_r] (n,) [N].
    Returns ``r = norm·w·(Z[u] − m â − b v̂ − u_0 − N[F_r])`` (n,) and ``J = ∂r/∂θ`` (n, P), with
    ``J = −norm·w·(X ∂lin/∂θ + ∂N[F_r]/∂fric · ∂fric/∂θ)``, X = [â, v̂, 1]: only the K friction
    parameters are carried as tangents through the friction scan (``jax.jacfwd`` of all P would push
    P tangents through it, three of them zero).
    """
    lin, fric = natural(theta)
    dlin, dfric = jax.jacfwd(natural)(theta)
    D, fr = jax.jacfwd(lambda f: (friction_avg(f),) * 2, has_aux=True)(fric)  # (n, K), (n,): primal once
    X = jnp.stack([traj.acceleration, traj.velocity, jnp.ones_like(traj.velocity)], axis=1)
    c = norm * traj.weight
    r = c * (traj.force - X @ lin - fr)
    J = -c[:, None] * (X @ dlin + D @ dfric)
    return r, J


#: samples per window over which :func:`normal_equations` accumulates the LM's JᵀJ, Jᵀr, rᵀr: a
#: log up to this long is one window (the whole-array pass, as before); a longer one holds one
#: window's residuals and Jacobian at a time (measured, XLA's temporaries of the LM chunk program
#: at 1,000,000 samples: 244 MB whole-array, 24 MB in windows, most of it the branch starts' states)
WINDOW = 65536


def _dahl_friction(f):
    return Dahl.params(f[0], f[1])


def _dahl_parts(theta, traj, scale, fit_mask, fixed):
    def natural(th):
        p = to_params(th, scale, fit_mask, fixed)
        return jnp.stack([p.mass, p.viscous, p.offset]), jnp.stack([p.sigma, p.f_c])

    def friction_avg(f):
        fr = friction_branches(Dahl(), _dahl_friction(f), traj.branch_dx, traj.branch, traj.disp, reset=traj.branch_reset)
        return smooth_average(fr, traj.smooth_c)

    return natural, friction_avg


def residual_jacobian(theta: jax.Array, traj: Trajectory, scale: Scale, fit_mask: jax.Array, fixed: jax.Array):
    """Scaled residuals (n,) and Jacobian (n, 5) of one log: Σ r² = :func:`objective`."""
    natural, friction_avg = _dahl_parts(theta, traj, scale, fit_mask, fixed)
    norm = jax.lax.rsqrt(jnp.maximum(jnp.sum(traj.weight), 1.0) * scale.loss_scale)
    return semilinear_jacobian(theta, traj, natural, friction_avg, norm)


def pooled_residual_jacobian(theta: jax.Array, trajs: Trajectory, scale: Scale, fit_mask: jax.Array, fixed: jax.Array):
    """The same for one parameter set over a batch of logs: r (L·n,), J (L·n, 5); Σ r² =
    :func:`pooled_objective`."""
    norm = jax.lax.rsqrt(jnp.maximum(jnp.sum(trajs.weight), 1.0) * scale.loss_scale)

    def one(tr):
        natural, friction_avg = _dahl_parts(theta, tr, scale, fit_mask, fixed)
        return semilinear_jacobian(theta, tr, natural, friction_avg, norm)

    r, J = jax.vmap(one)(trajs)
    return r.reshape(-1), J.reshape(-1, J.shape[-1])


def windowed_normal_equations(theta: jax.Array, traj: Trajectory, natural: Callable, model, params_of: Callable, norm: jax.Array,
                              window: int):
    r"""$r^\top r$, $J^\top r$ (P,) and $J^\top J$ (P, P) of :func:`semilinear_jacobian`'s r and J for the
    rate-independent friction ``model`` (``params_of(fric)`` its parameters), summed over windows of
    ``window`` samples, so that one window's residuals and Jacobian are held at a time.

    The windows are independent given the friction state at every branch start: one ``lax.scan``
    over the branches (:func:`identification.inverse_dynamics.branch_starts`) gives those states and
    their derivatives in the K friction parameters (B, K), and each sample follows from its branch's
    start in closed form (as :func:`friction_branches`).  A window reads one sample either side of
    it (the triangle average N[F_r] of :func:`smooth_average`, whose two end samples of the log stay
    unchanged); the last window's samples beyond the log have zero weight.  Equal to the whole-array
    sums to rounding (the order of the sums differs; tested)."""
    lin, fric = natural(theta)
    dlin, dfric = jax.jacfwd(natural)(theta)  # (3, P), (K, P)
    n = traj.weight.shape[0]

    def starts_of(f):
        return branch_starts(model, params_of(f), traj.branch_dx, reset=traj.branch_reset)

    dz0, z0 = jax.jacfwd(lambda f: (starts_of(f),) * 2, has_aux=True)(fric)  # (B, ..., K), (B, ...): primal once
    c_avg = traj.smooth_c
    zero = jnp.zeros((), jnp.result_type(theta, float))
    P = theta.shape[-1]
    ar = jnp.arange(window)
    halo = jnp.arange(window + 2) - 1

    def body(acc, k0):
        idx = k0 + ar
        h = jnp.clip(k0 + halo, 0, n - 1)
        ic = jnp.minimum(idx, n - 1)
        ends = (idx == 0) | (idx == n - 1)
        w = jnp.where(idx < n, traj.weight[ic], 0.0)
        return window_sums(acc, model, params_of, lin, dlin, fric, dfric, z0, dz0, norm, c_avg, traj.branch[h], traj.disp[h],
                           traj.acceleration[ic], traj.velocity[ic], traj.force[ic], w, ends), None

    init = (zero, jnp.zeros((P,), zero.dtype), jnp.zeros((P, P), zero.dtype))
    (v, g, H), _ = jax.lax.scan(body, init, jnp.arange(-(-n // window)) * window)
    return v, g, H


def window_sums(acc, model, params_of: Callable, lin, dlin, fric, dfric, z0, dz0, norm, c_avg, b, d, a, v, f, w, ends):
    """One window's contribution to (Σr², Jᵀr, JᵀJ) of :func:`windowed_normal_equations`, added to
    ``acc``: ``b``, ``d`` the branch and displacement of the window's samples and one either side
    (W + 2,), ``a``, ``v``, ``f``, ``w`` its acceleration, velocity, averaged force and weight (W,)
    (weight 0 beyond the log), ``ends`` its samples that are the log's first or last."""
    zs = jax.tree.map(lambda x: x[b], z0)
    dzs = jax.tree.map(lambda x: x[b], dz0)

    def avg(fv):
        # the start states as a function of f, linear with their derivatives at fric (exactly zs there)
        z = jax.tree.map(lambda x, dx: x + dx @ (fv - fric), zs, dzs)
        pf = params_of(fv)
        fh = model.force(pf, model.update(pf, z, d, 1.0))  # (window + 2,): the halo around the window
        inner = smooth_average(fh, c_avg)[1:-1]  # the window's samples, each averaged with its neighbours
        return jnp.where(ends, fh[1:-1], inner)

    D, fr = jax.jacfwd(lambda fv: (avg(fv),) * 2, has_aux=True)(fric)  # (window, K), (window,)
    X = jnp.stack([a, v, jnp.ones_like(a)], axis=1)
    c = norm * w
    r = c * (f - X @ lin - fr)
    J = -c[:, None] * (X @ dlin + D @ dfric)
    vv, g, H = acc
    return vv + r @ r, g + J.T @ r, H + J.T @ J


def normal_equations(theta: jax.Array, traj: Trajectory, scale: Scale, fit_mask: jax.Array, fixed: jax.Array, window: int = WINDOW):
    """(Σr², Jᵀr, JᵀJ) of :func:`residual_jacobian` for the Levenberg–Marquardt step: a log of at
    most ``window`` samples in one whole-array pass (the same operations as ``r @ r``, ``J.T @ r``,
    ``J.T @ J`` of that function), a longer one by :func:`windowed_normal_equations` (memory bounded
    by the window, not by the log)."""
    natural, friction_avg = _dahl_parts(theta, traj, scale, fit_mask, fixed)
    norm = jax.lax.rsqrt(jnp.maximum(jnp.sum(traj.weight), 1.0) * scale.loss_scale)
    if traj.weight.shape[0] <= window:  # static: the shape decides
        r, J = semilinear_jacobian(theta, traj, natural, friction_avg, norm)
        return r @ r, J.T @ r, J.T @ J
    return windowed_normal_equations(theta, traj, natural, Dahl(), _dahl_friction, norm, window)


class Problem(NamedTuple):
    """A least-squares problem for the optimisers, all functions of ``(θ, *data)``:
    ``objective`` → Σ r² (Adam + L-BFGS), ``jacobian`` → (r, ∂r/∂θ); ``normal`` → (Σr², Jᵀr, JᵀJ)
    (Levenberg–Marquardt; None: formed from ``jacobian``)."""

    objective: Callable
    jacobian: Callable
    normal: Callable | None = None


DAHL = Problem(objective, residual_jacobian, normal_equations)
DAHL_POOLED = Problem(pooled_objective, pooled_residual_jacobian)


# ----------------------------------------------------------------------------------------------
# initial guess (host side)


#: samples of the reversals' ranges that :func:`_halfway_sigmas` indexes at a time (memory: its index
#: arrays are as long as the ranges, several times the log's length at once in one go)
HALFWAY_SAMPLES = 1 << 18


def _halfway_sigmas(fr: np.ndarray, drive: np.ndarray, k: np.ndarray, s: np.ndarray, e: np.ndarray, fc: float) -> np.ndarray:
    """σ = F_C ln 2 / Δx of each reversal ``k`` (direction ``s``, branch ending before ``e``; the
    ranges ``[k, e)`` are disjoint and increasing) whose friction estimate ``fr`` reaches half of its
    way to the new saturation, in reversal order (those with Δx ≤ 0 or no half-way sample dropped).

    Vectorised over the reversals (a 1,000,000-sample log has ~80,000 of them: a Python loop took
    1 s per guess), with the same floating-point operations per sample as that loop, so the same
    bits."""
    if k.size == 0:
        return np.zeros(0)
    lengths = e - k
    cuts = np.unique(np.searchsorted(np.cumsum(lengths), np.arange(1, -(-int(lengths.sum()) // HALFWAY_SAMPLES)) * HALFWAY_SAMPLES))
    # a long log: groups of reversals of about HALFWAY_SAMPLES samples each (the same operations per reversal)
    parts = [g for g in np.split(np.arange(k.size), cuts) if g.size]
    out = []
    for g in parts:
        out.append(_halfway_group(fr, drive, k[g], s[g], e[g], fc))
        store.release()  # a disk-backed log's pages of the group (identification.store)
    return np.concatenate(out)


def _halfway_group(fr: np.ndarray, drive: np.ndarray, k: np.ndarray, s: np.ndarray, e: np.ndarray, fc: float) -> np.ndarray:
    """:func:`_halfway_sigmas` of one group of reversals."""
    f0 = fr[k - 1]
    target = 0.5 * (fc - s * f0)
    lengths = e - k
    seg = np.repeat(np.arange(k.size), lengths)  # which reversal each sample of the ranges belongs to
    idx = np.arange(seg.size) - np.repeat(np.cumsum(lengths) - lengths, lengths) + k[seg]  # the sample itself
    hit = s[seg] * (fr[idx] - f0[seg]) >= target[seg]
    first = np.full(k.size, -1)
    at = np.flatnonzero(hit)
    lead = np.concatenate([[True], seg[at][1:] != seg[at][:-1]]) if at.size else np.zeros(0, bool)  # seg is sorted
    first[seg[at[lead]]] = idx[at[lead]]
    got = first >= 0
    dxh = s[got] * (drive[first[got]] - drive[k[got] - 1])
    return fc * math.log(2.0) / dxh[dxh > 0]


def _regression_blocked(a: np.ndarray, v: np.ndarray, f: np.ndarray, moving: np.ndarray, use: list[str], values: dict) -> np.ndarray:
    """:func:`initial_guess`'s least squares of the force on the columns ``use`` of [ẍ, ẋ, sgn ẋ, 1]
    over the ``moving`` samples (the others' ``values`` subtracted), a window at a time: the
    triangular factor R of the columns and Qᵀy updated by a QR of [R; the window's rows] (a
    backward-stable least squares as ``lstsq``'s, to rounding; no column of the log's length)."""
    k = len(use)
    R, z = np.zeros((0, k)), np.zeros(0)
    for s, e in store.spans(0, moving.size):
        m = moving[s:e]
        if not m.any():
            continue
        cols = {"mass": a[s:e][m], "viscous": v[s:e][m]}
        cols["f_c"], cols["offset"] = np.sign(cols["viscous"]), np.ones(cols["mass"].size)
        y = f[s:e][m].copy()
        for name, col in cols.items():
            if name not in use:
                y -= values[name] * col
        if not k:
            continue
        Q, R = np.linalg.qr(np.vstack([R, np.stack([cols[n] for n in use], axis=1)]))
        z = Q.T @ np.concatenate([z, y])
    if not k:
        return np.zeros(0)
    coef, *_ = np.linalg.lstsq(R, z, rcond=None)
    return coef


def initial_guess(prep: Prepared, opts: FitOptions) -> tuple[np.ndarray, Scale, dict]:
    """Natural-unit initial guess (5,), the parameter scales, and notes on how it was obtained.

    m, b, F_C, offset: least squares of the force on ``[ẍ, ẋ, sgn ẋ, 1]`` over samples in steady
    motion (|ẋ| above 5 % of its maximum: friction saturated at ±F_C).  σ: for each reversal of the
    drive position following a saturated branch, the displacement Δx at which the friction estimate
    (force − mẍ − bẋ − offset) has covered half of its way to the new saturation gives
    $\\sigma = F_C \\ln 2 / \\Delta x$ (eq. 20 with y → y/2); the median over reversals is used.
    """
    tr = prep.traj
    fixed = dict(opts.fixed)
    size = tr.weight.shape[0]
    long = size > STREAM_SAMPLES  # a long log: every sum a window at a time (their order differs; no array of the log's length)
    w = store.positive(tr.weight)
    v, a, f = tr.velocity, tr.acceleration, tr.force
    if long:
        vmax = max((float(np.max(np.abs(v[s:e][w[s:e]]), initial=0.0)) for s, e in store.spans(0, size)), default=0.0)
        moving = np.empty(size, bool)
        for s, e in store.spans(0, size):
            moving[s:e] = w[s:e] & (np.abs(v[s:e]) > 0.05 * vmax) if vmax > 0 else w[s:e]
    else:
        vmax = np.max(np.abs(v[w])) if w.any() else 0.0
        moving = w & (np.abs(v) > 0.05 * vmax) if vmax > 0 else w
    if moving.sum() < 8:
        moving = w
    defaults = {"mass": 1.0, "viscous": 0.0, "f_c": 1.0, "offset": 0.0}
    use = [name for name in defaults if not (name in fixed or name not in opts.fit)]
    est = {n: fixed.get(n) for n in defaults}
    if long:
        coef = _regression_blocked(a, v, f, moving, use, {k: fixed.get(k, x) for k, x in defaults.items()})
    else:
        # the regression's columns on the moving samples only (memory: no sign and ones columns of the log's length)
        cols = {"mass": lambda: a[moving], "viscous": lambda: v[moving], "f_c": lambda: np.sign(v[moving]),
                "offset": lambda: np.ones(int(np.count_nonzero(moving)))}
        y = f[moving].copy()
        for name, col in cols.items():
            if name not in use:
                y -= fixed.get(name, defaults[name]) * col()
        if use:
            X = np.stack([cols[n]() for n in use], axis=1)
            coef, *_ = np.linalg.lstsq(X, y, rcond=None)
    if use:
        est.update(dict(zip(use, coef)))
    notes = {}
    fc = est["f_c"] if est["f_c"] is not None else 1.0
    if not (fc > 0):
        notes["f_c"] = f"regression gave F_C = {fc:.3g} N; started from |force| median instead"
        fc = float(np.median(np.abs(f[moving]))) or 1.0
    fc = float(fixed.get("f_c", fc))
    mass = est["mass"] if est["mass"] is not None else 1.0
    if not (mass > 0):
        notes["mass"] = f"regression gave m = {mass:.3g} kg; started from 1 kg"
        mass = 1.0
    if long:
        vrms = float(np.sqrt(sum(float(np.sum(v[s:e][w[s:e]] ** 2)) for s, e in store.spans(0, size)) / max(int(np.count_nonzero(w)), 1))) or 1.0
    else:
        vrms = float(np.sqrt(np.mean(v[w] ** 2))) or 1.0
    sb = fc / vrms
    visc = float(est["viscous"] if est["viscous"] is not None else 0.0)
    off = float(est["offset"] if est["offset"] is not None else 0.0)

    # σ from the half-way displacement after reversals from saturation
    # f − m a − b v − u_0, in place (the same operations in the same order, one temporary)
    fr = store.empty(size)
    for s, e in store.spans(0, size):  # a window at a time (disk-backed for a long log): the same operations per sample
        np.multiply(mass, a[s:e], out=fr[s:e])
        np.subtract(f[s:e], fr[s:e], out=fr[s:e])
        fr[s:e] -= visc * v[s:e]
        fr[s:e] -= off
    starts, dirs = reversal_starts(prep.drive)
    ends = np.append(starts[1:], len(f))
    # only reversals from a saturated branch (previous force at least half-way to -s F_C), in the weighted part
    before = np.maximum(starts - 1, 0)
    ok = (starts >= 1) & (store.take(tr.weight, before) != 0) & (dirs * store.take(fr, before) <= -0.5 * fc)
    sig = _halfway_sigmas(fr, prep.drive, starts[ok], dirs[ok], ends[ok], fc)
    if "sigma" in fixed:
        sigma = float(fixed["sigma"])
    elif sig.size:
        sigma = float(np.median(sig))
        notes["sigma"] = f"half-way displacement after {len(sig)} reversal(s) from saturation"
    else:
        sigma = fc / max(100 * prep.quantum_m, 1e-7)
        notes["sigma"] = "no reversal from saturation with a resolved transition: guessed F_C / (100 counts)"
    p0 = np.array([sigma, fc, mass, visc, off])
    for i, n in enumerate(PARAM_NAMES):
        if n in fixed:
            p0[i] = fixed[n]
    if long:
        msf = float(sum(float(np.sum(tr.weight[s:e] * f[s:e] * f[s:e])) for s, e in store.spans(0, size)) / max(store.total(tr.weight), 1.0)) or 1.0
    else:
        msf = float(np.sum(tr.weight * f * f) / max(tr.weight.sum(), 1.0)) or 1.0
    scale = Scale(*(np.float64(x) for x in (p0[0], p0[1], p0[2], sb, p0[3], p0[4], fc, msf)))
    return p0, scale, notes


def start_points(n_starts: int, fit_mask: np.ndarray, seed: int = 0) -> np.ndarray:
    """θ starts (S, 5): start 0 is the initial guess; start i moves σ by ×4^(±⌈i/2⌉) and jitters
    the other log-space parameters by 10 % (seeded)."""
    rng = np.random.default_rng(seed)
    th = np.zeros((n_starts, 5))
    for i in range(1, n_starts):
        k = (i + 1) // 2
        th[i, 0] = (1 if i % 2 else -1) * k * math.log(4.0)
        th[i, 1:3] = rng.normal(0.0, 0.1, 2)
    return th * fit_mask[None, :]


# ----------------------------------------------------------------------------------------------
# optimiser (jitted, vmapped)


class OptState(NamedTuple):
    """Per-start optimiser carry; leading axes (logs, starts) when batched."""

    theta: jax.Array  # (5,) unconstrained parameters
    adam: optax.OptState
    lbfgs: optax.OptState
    value: jax.Array  # objective at theta [-]
    prev: jax.Array  # objective one L-BFGS iteration earlier [-]
    gnorm: jax.Array  # ‖∇θ objective‖₂ [-]
    it: jax.Array  # L-BFGS iterations done
    done: jax.Array  # bool: converged


def _make_steps(obj: Callable, opts: FitOptions):
    """Adam-chunk and L-BFGS-chunk functions for one start of objective ``obj(theta, *data)``."""
    import optax

    adam = optax.adam(opts.adam_lr)
    lbfgs = optax.lbfgs()

    def init(theta, *data):
        v = obj(theta, *data)
        return OptState(theta, adam.init(theta), lbfgs.init(theta), v, v * 2 + 1, jnp.inf * v, jnp.zeros((), jnp.int32), jnp.zeros((), bool))

    def adam_chunk(st: OptState, *data) -> OptState:
        vg = jax.value_and_grad(obj)

        def body(carry, _):
            th, s = carry
            v, g = vg(th, *data)
            u, s = adam.update(g, s, th)
            return (optax.apply_updates(th, u), s), v

        (th, s), _ = jax.lax.scan(body, (st.theta, st.adam), None, length=opts.chunk)
        v = obj(th, *data)
        return st._replace(theta=th, adam=s, value=v, prev=v * 2 + 1)

    def lbfgs_chunk(st: OptState, *data) -> OptState:
        f = lambda th: obj(th, *data)  # noqa: E731
        vg = optax.value_and_grad_from_state(f)
        stop = st.it + opts.chunk

        def cond(s):
            return (~s.done) & (s.it < jnp.minimum(stop, opts.max_iter))

        def body(s):
            v, g = vg(s.theta, state=s.lbfgs)
            u, ls = lbfgs.update(g, s.lbfgs, s.theta, value=v, grad=g, value_fn=f)
            th = optax.apply_updates(s.theta, u)
            gn = jnp.sqrt(jnp.sum(g * g))
            rel = jnp.abs(s.value - v) / jnp.maximum(jnp.abs(v), 1e-300)
            done = (gn < opts.gtol) | ((rel < opts.ftol) & (s.it > 0))
            # keep the last accepted point when converged: v, g belong to s.theta
            th = jnp.where(done, s.theta, th)
            return s._replace(theta=th, lbfgs=ls, prev=s.value, value=v, gnorm=gn, it=s.it + 1, done=done)

        return jax.lax.while_loop(cond, body, st)

    return init, adam_chunk, lbfgs_chunk


class LMState(NamedTuple):
    """Levenberg–Marquardt carry of one start; leading axes (logs, starts) when batched.
    Field names shared with :class:`OptState` where they mean the same."""

    theta: jax.Array  # (P,) unconstrained parameters
    value: jax.Array  # objective Σ r² at theta [-]
    grad: jax.Array  # Jᵀr at theta (P,) (half the objective's gradient)
    hess: jax.Array  # JᵀJ at theta (P, P)
    lam: jax.Array  # Marquardt damping λ [-]
    nu: jax.Array  # growth factor of λ after a rejected step (Nielsen)
    gnorm: jax.Array  # ‖∇θ objective‖₂ = 2‖Jᵀr‖ [-]
    it: jax.Array  # iterations done (one Jacobian pass each)
    done: jax.Array  # bool: converged


def _make_lm(jac: Callable, opts: FitOptions, normal: Callable | None = None):
    """Initial-state and chunk functions of Levenberg–Marquardt for one start of ``jac(θ, *data)``
    (or of ``normal(θ, *data) -> (Σr², Jᵀr, JᵀJ)``, which the step needs alone: a windowed one holds
    no whole-log Jacobian, :func:`normal_equations`).

    Each iteration proposes the damped Gauss–Newton step (Marquardt's scaling diag JᵀJ), evaluates
    residuals and Jacobian at the trial point in one pass, and keeps it if the objective fell
    (Nielsen's damping update).  Converged when the undamped Gauss–Newton step would lower the
    objective by at most ``lm_tol`` of it (gᵀH⁻¹g ≤ lm_tol·Σr²: scale-free, a fraction of a
    standard error), or ‖∇‖ < ``gtol``, or λ > 1e16 (no step lowers the objective in float64).
    """

    if normal is None:
        def normal(theta, *data):
            r, J = jac(theta, *data)
            return r @ r, J.T @ r, J.T @ J

    def init(theta, *data):
        # no Jacobian here: the chunk's first pass (it = -1) evaluates θ itself, so that one
        # compiled program (the chunk) holds the only copy of the Jacobian pass (a separate init
        # program compiled it a second time: a third of the fit's compile time)
        dt = jnp.result_type(theta, float)
        P = jnp.shape(theta)[-1]
        one = jnp.ones((), dt)
        return LMState(theta, jnp.inf * one, jnp.zeros((P,), dt), jnp.zeros((P, P), dt), 1e-3 * one, 2.0 * one, jnp.inf * one,
                       -jnp.ones((), jnp.int32), jnp.zeros((), bool))

    def lm_chunk(st: LMState, *data) -> LMState:
        stop = jnp.maximum(st.it, 0) + opts.chunk

        def cond(s):  # a start whose objective is not finite cannot move (no step is accepted): it stops
            return (~s.done) & (jnp.isfinite(s.value) | (s.it < 0)) & (s.it < jnp.minimum(stop, opts.max_iter))

        def body(s):
            step = lm_propose(s)
            return lm_accept(s, step, *normal(s.theta + step, *data), lm_tol=opts.lm_tol, gtol=opts.gtol)

        return jax.lax.while_loop(cond, body, st)

    return init, lm_chunk


def lm_state0(theta: np.ndarray) -> LMState:
    """The state ``init`` of :func:`_make_lm` forms, made on the host and put on the device (the same
    values, dtypes and weak types: no program of its own to lower and load in every process)."""
    f = np.float64
    th = np.asarray(theta, f)
    P = th.shape[-1]
    return LMState(*(jax.device_put(x) for x in (th, f(np.inf), np.zeros(P, f), np.zeros((P, P), f), f(1e-3), f(2.0), f(np.inf),
                                                  np.int32(-1), np.bool_(False))))


def lm_propose(s: LMState) -> jax.Array:
    """The step a Levenberg–Marquardt iteration tries from ``s`` (none on the first pass, it = -1)."""
    fresh = s.it < 0  # the first pass: residuals and Jacobian at θ itself, no step
    return jnp.where(fresh, 0.0, damped_step(s.grad, s.hess, s.lam))


def lm_accept(s: LMState, step, v, g_new, h_new, *, lm_tol: float, gtol: float) -> LMState:
    """The iteration's new state from the normal equations (Σr², Jᵀr, JᵀJ) at θ + ``step``
    (:func:`_make_lm`: Nielsen's damping, the convergence tests)."""
    fresh = s.it < 0
    predicted = -(2.0 * s.grad @ step + step @ s.hess @ step)
    ok = fresh | (jnp.isfinite(v) & (v < s.value))
    rho = (s.value - v) / jnp.maximum(predicted, 1e-300)
    lam = jnp.where(fresh, s.lam, jnp.where(ok, s.lam * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3), s.lam * s.nu))
    nu = jnp.where(fresh, s.nu, jnp.where(ok, 2.0, 2.0 * s.nu))
    theta = jnp.where(ok, s.theta + step, s.theta)
    value = jnp.where(ok, v, s.value)
    g = jnp.where(ok, g_new, s.grad)
    hess = jnp.where(ok, h_new, s.hess)
    gn = -g @ damped_step(g, hess)  # what an undamped Gauss–Newton step would still gain
    gnorm = 2.0 * jnp.sqrt(g @ g)
    done = ~fresh & ((gn <= lm_tol * value) | (gnorm < gtol) | (lam > 1e16))
    return LMState(theta, value, g, hess, jnp.maximum(lam, 1e-15), nu, gnorm, s.it + 1, done)


class FitResult(NamedTuple):
    """Result of fitting one log (or the pooled set); host-side NumPy / Python values."""

    params: np.ndarray  # natural units (5,), order PARAM_NAMES
    theta: np.ndarray  # (5,)
    scale: Scale
    objective: float  # squared relative force error at the optimum [-]
    mse: float  # mean squared force residual [N²]
    iterations: int  # L-BFGS iterations of the best start (plus adam_steps Adam steps before)
    gnorm: float
    converged: bool
    start: int  # index of the best start
    start_objectives: np.ndarray  # (S,)
    seconds: float  # the whole fit, compilation included [s]
    init: np.ndarray  # initial guess, natural units (5,)
    notes: dict
    compile_seconds: float = 0.0  # of which compiling the jitted optimiser [s]


_EXECUTABLES: dict = {}


def _aot(init, adam_chunk, lbfgs_chunk, theta0, data, stored: tuple | None = None):
    """Compile the jitted pieces ahead of time for these shapes (cached; ``adam_chunk`` None for
    Levenberg–Marquardt); returns them and the compile time [s], so that the fit reports
    compilation and run time apart.  ``stored``: what names the pieces (Levenberg–Marquardt's),
    to lower them through the programs stored on disk (:mod:`niasa_jax.engine.program_cache`: a
    later process loads them instead of tracing and lowering them again)."""
    leaves, tree = jax.tree.flatten((theta0, data))
    key = (init, adam_chunk, lbfgs_chunk, tree, tuple((np.shape(x), str(getattr(x, 'dtype', type(x)))) for x in leaves))
    if key in _EXECUTABLES:
        return _EXECUTABLES[key], 0.0
    t0 = time.perf_counter()
    st = jax.eval_shape(init, theta0, *data)
    if stored is not None and adam_chunk is None:  # Levenberg–Marquardt: its first state is made on the host (lm_state0)
        from niasa_jax.engine import program_cache

        program_cache.register(Trajectory, Scale, LMState)
        fns = (None, None, program_cache.lower(lbfgs_chunk, "lm_chunk", stored, (st, *data)).compile())
    else:
        fns = (init.lower(theta0, *data).compile(), adam_chunk.lower(st, *data).compile() if adam_chunk is not None else None,
               lbfgs_chunk.lower(st, *data).compile())
    if len(_EXECUTABLES) > 16:
        _EXECUTABLES.clear()
    _EXECUTABLES[key] = fns
    return fns, time.perf_counter() - t0


def run_optimizer(init, adam_chunk, lbfgs_chunk, theta0, data, opts: FitOptions, label: str):
    """Drive the compiled chunks from the host with a progress line; returns the final OptState
    and the compile time [s]."""
    (init, adam_chunk, lbfgs_chunk), compile_s = _aot(init, adam_chunk, lbfgs_chunk, theta0, data)
    st = init(theta0, *data)
    n_adam = -(-opts.adam_steps // opts.chunk) if opts.adam_steps and adam_chunk is not None else 0
    name = "L-BFGS" if adam_chunk is not None else "LM"
    t0 = time.perf_counter()
    live = opts.verbose and sys.stderr.isatty()  # redraw a progress line only on a terminal
    prev = np.asarray(st.value)
    for k in range(n_adam):
        st = adam_chunk(st, *data)
        now = np.asarray(st.value)
        # Adam only has to bring every start into L-BFGS's basin: stop once no start improves by
        # more than adam_rtol over a chunk
        stalled = np.all(np.abs(prev - now) <= opts.adam_rtol * np.abs(now))
        prev = now
        if live:
            print(f"\r  {label}: Adam {min((k + 1) * opts.chunk, opts.adam_steps)}/{opts.adam_steps}  "
                  f"best rel. error {math.sqrt(float(jnp.min(st.value))):.4%}  ({time.perf_counter() - t0:.1f} s)", end="", file=sys.stderr, flush=True)
        if stalled:
            break
    while True:
        st = lbfgs_chunk(st, *data)
        it, done = np.asarray(st.it), np.asarray(st.done)
        stuck = ~np.isfinite(np.asarray(st.value)) if adam_chunk is None else False  # LM stops such a start
        finished = bool(np.all(done | stuck | (it >= opts.max_iter)))
        if live or (opts.verbose and finished):  # a live line on a terminal, one final line in a log
            print(f"\r  {label}: {name} {int(it.max())}/{opts.max_iter}, converged {int(done.sum())}/{done.size}, "
                  f"best rel. error {math.sqrt(float(jnp.min(st.value))):.4%}  ({time.perf_counter() - t0:.1f} s)   ", end="", file=sys.stderr, flush=True)
        if finished:
            break
    if opts.verbose:
        print(file=sys.stderr)
    return st, compile_s


@functools.lru_cache(maxsize=16)  # the jitted closures are reused, so repeated fits do not recompile
def compiled_optimizer(problem: Problem, opts: FitOptions, batch_axes: int):
    """Jitted (init, adam_chunk, chunk) of ``opts.optimizer`` for ``problem``, vmapped over starts
    (and logs when ``batch_axes``); ``adam_chunk`` is None for Levenberg–Marquardt."""
    if opts.optimizer == "lm":
        init, chunk = _make_lm(problem.jacobian, opts, problem.normal)
        steps = [init, None, chunk]
    else:
        steps = list(_make_steps(problem.objective, opts))

    # (starts) over theta, data shared; then (logs) over everything
    def over_starts(f):
        return jax.vmap(f, in_axes=(0,) + (None,) * 4)

    fns = [None if f is None else over_starts(f) for f in steps]
    if batch_axes:
        fns = [None if f is None else jax.vmap(f, in_axes=(0, 0, 0, None, None)) for f in fns]
    return [None if f is None else jax.jit(f) for f in fns]


def compiled_lm(problem: Problem, opts: FitOptions):
    """Jitted (init, chunk) of Levenberg–Marquardt for ONE start of one log of ``problem`` (no vmap):
    :func:`run_lm` runs every (log, start) of a batch through this one program.  Keyed by the
    options the iteration reads (chunk, max_iter, lm_tol, gtol) only: a warm-started fit
    (``starts=1``) or other parameters to fit (data: the mask) reuse the compiled program."""
    return _compiled_lm(problem, opts.chunk, opts.max_iter, opts.lm_tol, opts.gtol)


@functools.lru_cache(maxsize=16)  # the jitted closures are reused, so repeated fits do not recompile
def _compiled_lm(problem: Problem, chunk: int, max_iter: int, lm_tol: float, gtol: float):
    init, step = _make_lm(problem.jacobian, FitOptions(chunk=chunk, max_iter=max_iter, lm_tol=lm_tol, gtol=gtol), problem.normal)
    return jax.jit(init), jax.jit(step)


def lm_program_static(problem: Problem, opts: FitOptions) -> tuple:
    """What determines :func:`compiled_lm`'s two programs besides the sources and the argument shapes:
    the key under which :mod:`niasa_jax.engine.program_cache` stores them (the functions by name, not
    by ``repr``, which holds an address that changes from process to process)."""
    return ("lm", tuple(None if f is None else _function_name(f) for f in problem), opts.chunk, opts.max_iter,
            opts.lm_tol, opts.gtol)


def _function_name(f) -> str:
    """A process-independent name of a :class:`Problem`'s function: ``module.qualname``, and for a
    ``functools.partial`` (e.g. ``normal_equations`` with another ``window``) its function's name with
    its bound arguments."""
    if isinstance(f, functools.partial):
        return f"{_function_name(f.func)}{f.args!r}{sorted(f.keywords.items())!r}"
    return f"{f.__module__}.{f.__qualname__}"


def run_lm(problem: Problem, opts: FitOptions, theta0: np.ndarray, data_of: Callable[[int], tuple], label: str):
    """Levenberg–Marquardt on every start of every log, one start at a time through one compiled
    program (:func:`compiled_lm`), driven from the host a chunk per round, log after log; returns
    the final :class:`LMState` stacked to leading axes (logs, starts) and the compile time [s].

    ``theta0`` (L, S, P); ``data_of(i)`` the data tuple of log i (device arrays of one padded
    length), made when its starts run and dropped after them, so one log's copy is held at a time.
    One start at a time instead of vmapped over the batch: a start that has converged costs nothing
    more (a vmapped loop runs every start until the slowest stops: measured 54 start-iterations
    where the starts needed 41, 1,000,000-sample log, 3 logs × 3 starts), the compiled program does
    not depend on the batch's size (the first fit, the drive search, the probes and the held-out
    folds share it: one compilation instead of one per batch shape), and one start's normal
    equations are formed at a time (for a log longer than :data:`WINDOW`, one window's Jacobian
    at a time) instead of the batch's (L·S, n, P) Jacobian.  Each start's result is what it
    would be alone (the order of the starts changes nothing)."""
    init, chunk = compiled_lm(problem, opts)
    stored = lm_program_static(problem, opts)
    L, S = theta0.shape[:2]
    live = opts.verbose and sys.stderr.isatty()  # redraw a progress line only on a terminal
    t0 = time.perf_counter()
    states: dict = {}
    compile_s = 0.0
    for i in range(L):
        data = data_of(i)
        if i == 0:
            (_, _, chunk), compile_s = _aot(init, None, chunk, jax.device_put(np.asarray(theta0[0, 0], np.float64)), data, stored)
        active = [(i, j) for j in range(S)]
        for e in active:
            states[e] = lm_state0(theta0[e])
        while active:
            for e in active:  # dispatched without waiting: the next start's chunk queues behind this one
                states[e] = chunk(states[e], *data)
            active = [e for e in active if not (bool(states[e].done) or not bool(jnp.isfinite(states[e].value))
                                                or int(states[e].it) >= opts.max_iter)]
            if live or (opts.verbose and i == L - 1 and not active):
                its = [int(st.it) for st in states.values()]
                done = sum(bool(st.done) for st in states.values())
                best = min(float(st.value) for st in states.values())
                print(f"\r  {label}: log {i + 1}/{L}, LM {max(its)}/{opts.max_iter}, converged {done}/{L * S}, best rel. error "
                      f"{math.sqrt(best):.4%}  ({time.perf_counter() - t0:.1f} s)   ", end="", file=sys.stderr, flush=True)
        del data
    if opts.verbose:
        print(file=sys.stderr)
    # stacked on the host (the caller reads them there): each jnp.stack/reshape of a new shape is a program of
    # its own to trace, lower and load, 20 of them in a process (0.2 s)
    st = jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]).reshape((L, S) + np.shape(xs[0])),
                      *(states[(i, j)] for i in range(L) for j in range(S)))
    return st, compile_s


#: a log longer than this is fitted with its arrays on the host, one window at a time on the
#: device (:func:`run_lm_streamed`); a shorter one as one device copy (:func:`run_lm`; faster: no
#: host round trip per window)
STREAM_SAMPLES = 1 << 21


@functools.lru_cache(maxsize=4)
def _streamed_programs(lm_tol: float, gtol: float):
    """The jitted pieces of :func:`run_lm_streamed`: the prologue of an LM pass (the parameter map's
    values and derivatives, the friction state at every branch start and its derivative), one
    window's normal-equation sums (:func:`window_sums`), the step and the state update."""
    model, params_of = Dahl(), _dahl_friction

    def prologue(theta, branch_dx, scale, fit_mask, fixed, reset=None):
        natural, _ = _dahl_parts(theta, None, scale, fit_mask, fixed)
        lin, fric = natural(theta)
        dlin, dfric = jax.jacfwd(natural)(theta)
        dz0, z0 = jax.jacfwd(lambda f: (branch_starts(model, params_of(f), branch_dx, reset=reset),) * 2, has_aux=True)(fric)
        return lin, dlin, fric, dfric, z0, dz0

    def window(acc, pro, norm, c_avg, b, d, a, v, f, w, ends):
        lin, dlin, fric, dfric, z0, dz0 = pro
        return window_sums(acc, model, params_of, lin, dlin, fric, dfric, z0, dz0, norm, c_avg, b, d, a, v, f, w, ends)

    def init(theta):
        dt = jnp.result_type(theta, float)
        P = jnp.shape(theta)[-1]
        one = jnp.ones((), dt)
        return LMState(theta, jnp.inf * one, jnp.zeros((P,), dt), jnp.zeros((P, P), dt), 1e-3 * one, 2.0 * one, jnp.inf * one,
                       -jnp.ones((), jnp.int32), jnp.zeros((), bool))

    return (jax.jit(prologue), jax.jit(window), jax.jit(init), jax.jit(lm_propose),
            jax.jit(functools.partial(lm_accept, lm_tol=lm_tol, gtol=gtol)))


def run_lm_streamed(opts: FitOptions, theta0: np.ndarray, preps: list[Prepared], scales: list[Scale], mask: np.ndarray,
                    fixed: np.ndarray, label: str, window: int | None = None):
    """:func:`run_lm` with each log's arrays on the host: every pass of an iteration is one scan over
    the branches (the friction state at each branch start) and then :func:`window_sums` of one
    window of ``window`` samples at a time, its slice of the log copied to the device for the call
    (memory: a window's arrays and the branch starts, not the log's device copy).  The same
    iteration (:func:`lm_propose`, :func:`lm_accept`) and the same windows as the compiled
    :func:`windowed_normal_equations`, summed in the same order; returns the stacked
    :class:`LMState` (logs, starts) and the compile time [s]."""
    from .inverse_dynamics import windows

    window = WINDOW if window is None else int(window)
    prologue, win, init, propose, accept = _streamed_programs(float(opts.lm_tol), float(opts.gtol))
    L, S = theta0.shape[:2]
    m, fx = jnp.asarray(mask), jnp.asarray(fixed)
    states: dict = {}
    t0 = time.perf_counter()
    compile_s = 0.0
    for i, prep in enumerate(preps):
        tr = prep.traj
        n = int(tr.weight.shape[0])
        bdx = jax.device_put(np.asarray(tr.branch_dx))
        brs = None if tr.branch_reset is None else jax.device_put(np.asarray(tr.branch_reset))
        sc = Scale(*(jnp.asarray(np.asarray(x)) for x in scales[i]))
        norm = jax.lax.rsqrt(jnp.maximum(jnp.asarray(store.total(tr.weight)), 1.0) * sc.loss_scale)
        c_avg = jnp.asarray(tr.smooth_c)

        def normal(theta):
            pro = prologue(theta, bdx, sc, m, fx, brs)
            zero = jnp.zeros((), theta.dtype)
            acc = (zero, jnp.zeros(theta.shape, theta.dtype), jnp.zeros(theta.shape * 2, theta.dtype))
            for _, h, ic, w, ends in windows(n, window, tr.weight):
                acc = win(acc, pro, norm, c_avg, tr.branch[h], tr.disp[h], tr.acceleration[ic], tr.velocity[ic], tr.force[ic], w, ends)
            return acc

        for j in range(S):
            if i == 0 and j == 0:  # the first pass compiles the programs (timed apart, as run_lm does)
                tc = time.perf_counter()
                jax.block_until_ready(normal(init(jnp.asarray(theta0[0, 0])).theta))
                compile_s = time.perf_counter() - tc
            st = init(jnp.asarray(theta0[i, j]))
            while not bool(st.done) and (int(st.it) < 0 or bool(jnp.isfinite(st.value))) and int(st.it) < opts.max_iter:
                step = propose(st)
                st = accept(st, step, *normal(st.theta + step))
            states[(i, j)] = st
        if opts.verbose:
            best = min(float(states[(i, j)].value) for j in range(S))
            print(f"  {label}: log {i + 1}/{L}, LM (streamed) {max(int(states[(i, j)].it) for j in range(S))}/{opts.max_iter}, "
                  f"best rel. error {math.sqrt(best):.4%}  ({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
    # stacked on the host (the caller reads them there): each jnp.stack/reshape of a new shape is a program of
    # its own to trace, lower and load, 20 of them in a process (0.2 s)
    st = jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]).reshape((L, S) + np.shape(xs[0])),
                      *(states[(i, j)] for i in range(L) for j in range(S)))
    return st, compile_s


def fit_logs(preps: list[Prepared], opts: FitOptions = FitOptions(), start_from: list[np.ndarray] | None = None,
             lengths: tuple[int | None, ...] | None = None) -> list[FitResult]:
    """Fit each prepared log separately, all in one batched (vmapped over logs and starts) run.

    ``start_from``: natural parameters (5,) per log to start from, one start each (a warm start
    from a neighbouring fit, e.g. the same log with another drive cutoff); default
    ``opts.starts`` starts around each log's initial guess.  ``lengths``: what each field is padded
    to (Levenberg–Marquardt; at least :func:`~identification.inverse_dynamics.pad_lengths` of the
    batch, the default): a log fitted alone padded as in a larger batch."""
    validate_options(opts)
    if start_from is not None:
        opts = dataclasses.replace(opts, starts=1)
    mask = opts.fit_mask()
    fixed = opts.fixed_values()
    t0 = time.perf_counter()
    guesses = [initial_guess(p, opts) for p in preps]
    if start_from is None:
        th0 = np.stack([start_points(opts.starts, mask) for _ in preps])
    else:
        th0 = np.stack([warm_start(p, g, mask)[None, :] for p, g in zip(start_from, guesses)])
    label = f"{len(preps)} log(s) x {opts.starts} start(s)"
    if opts.optimizer == "lm" and max(p.traj.weight.shape[0] for p in preps) > STREAM_SAMPLES:
        st, compile_s = run_lm_streamed(opts, th0, preps, [g[1] for g in guesses], mask, fixed, label)
    elif opts.optimizer == "lm":
        # device_put, not jnp.asarray: the same arrays without a copying program of their own (jit(stage),
        # one per shape to trace, lower and load in every process)
        m, fx = jax.device_put(np.asarray(mask)), jax.device_put(np.asarray(fixed))
        own = pad_lengths([p.traj for p in preps])
        if lengths is None:
            lengths = own
        elif any(a is not None and (b is None or a > b) for a, b in zip(own, lengths)):
            raise ValueError(f"fit_logs: lengths {lengths} shorter than the batch's {own}")

        def data_of(i):  # log i padded to the batch's shapes, on the device only while its starts run
            return (device_padded(preps[i].traj, lengths), Scale(*(jax.device_put(np.asarray(x)) for x in guesses[i][1])),
                    m, fx)

        st, compile_s = run_lm(DAHL, opts, th0, data_of, label)
    else:
        trajs = pad_stack([p.traj for p in preps])
        scales = Scale(*(np.stack([np.asarray(g[1][i]) for g in guesses]) for i in range(len(Scale._fields))))
        init, adam_chunk, lbfgs_chunk = compiled_optimizer(DAHL, opts, batch_axes=1)
        data = (trajs, scales, jnp.asarray(mask), jnp.asarray(fixed))
        st, compile_s = run_optimizer(init, adam_chunk, lbfgs_chunk, jnp.asarray(th0), data, opts, label)
    values = np.asarray(st.value)
    seconds = time.perf_counter() - t0
    out = []
    for i, (p0, scale, notes) in enumerate(guesses):
        out.append(_result(st, (i,), values[i], scale, mask, fixed, p0, notes, seconds, compile_s))
    return out


def fit_pooled(preps: list[Prepared], opts: FitOptions = FitOptions()) -> FitResult:
    """Fit one shared parameter set to all logs (initial guess from the first log's scales)."""
    validate_options(opts)
    mask = opts.fit_mask()
    fixed = opts.fixed_values()
    t0 = time.perf_counter()
    guesses = [initial_guess(p, opts) for p in preps]
    p0 = np.median(np.stack([g[0] for g in guesses]), axis=0)
    sc = [g[1] for g in guesses]
    scale = Scale(p0[0], p0[1], p0[2], np.median([s.viscous for s in sc]), p0[3], p0[4], p0[1],
                  float(np.mean([s.loss_scale for s in sc])))
    trajs = pad_stack([p.traj for p in preps])
    th0 = start_points(opts.starts, mask)
    init, adam_chunk, lbfgs_chunk = compiled_optimizer(DAHL_POOLED, opts, batch_axes=0)
    data = (trajs, scale, jnp.asarray(mask), jnp.asarray(fixed))
    st, compile_s = run_optimizer(init, adam_chunk, lbfgs_chunk, jnp.asarray(th0), data, opts, f"pooled fit of {len(preps)} logs")
    return _result(st, (), np.asarray(st.value), scale, mask, fixed, p0, {"pooled": f"{len(preps)} logs"}, time.perf_counter() - t0,
                   compile_s)


def _result(st, idx, values, scale, mask, fixed, p0, notes, seconds, compile_seconds) -> FitResult:
    vals = np.where(np.isfinite(values), values, np.inf)
    best = int(np.argmin(vals))
    theta = np.asarray(st.theta[idx + (best,)])
    params = natural_params(theta, scale, mask, fixed)
    obj = float(vals[best])
    return FitResult(params=params, theta=theta, scale=scale, objective=obj, mse=obj * float(scale.loss_scale),
                     iterations=int(np.asarray(st.it[idx + (best,)])), gnorm=float(np.asarray(st.gnorm[idx + (best,)])),
                     converged=bool(np.asarray(st.done[idx + (best,)])), start=best, start_objectives=np.asarray(values),
                     seconds=seconds, init=p0, notes=notes, compile_seconds=compile_seconds)
