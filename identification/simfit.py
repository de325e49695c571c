r"""Fit by simulation error (multiple shooting): the plant driven by the logged force, compared with
the logged position over short windows whose initial states are fitted too.

The inverse dynamic model (:mod:`identification.inverse_dynamics`) differentiates a quantised position; when
the pre-rolling resonance $\sqrt{2\sigma/m}$ approaches the band a low-pass of the encoder can keep
(σ = 16 N/µm on 1.2 kg: 820 Hz), the acceleration estimate loses it and the fit is biased whatever
the cutoff, and an unlogged disturbance that moves the stage correlates the regressors with the
equation error.  Here nothing is differentiated: the simulator's own plant
(:func:`niasa_jax.simulate.plant_substep`, velocity Verlet with the friction model's exact update,
any model of ``niasa_jax.friction``) is driven by the logged force — held over each period for
``force_timing="zoh"``, linearly interpolated for ``"sampled"`` — and the predicted position is
compared with the encoder:

$$\min_{\theta,\,s_1..s_J}\ \sum_j \sum_{i=0}^{W} \big(x^{enc}_{k_j+i} - x^{sim}_i(\theta, s_j)\big)^2 / q^2 ,$$

over J windows of W servo periods, each starting from its own fitted state $s_j = (x_0, v_0, F_0)$
(initialised from the low-passed position, its velocity and the inverse-dynamics friction force).
The global parameters θ (σ, F_C, m, b, offset; σ, F_C, m in log space) and all $s_j$ are solved
jointly by Levenberg–Marquardt: one forward-mode pass (``jax.jacfwd``, 8 tangents through the
``lax.scan`` of each window, vmapped over windows) gives every window's Jacobian, and the 3×3
blocks of the local states are eliminated by their Schur complement, so a step costs one solve of
a 5×5 system (the damped step of :func:`identification.lsq.damped_step`, as the inverse-dynamics fit's).  The start is the inverse-dynamics estimate.

Fit check (:func:`fit_check`, :func:`misfit_moments`, :func:`force_noise`): the windows' residual
against its expectation under the model — encoder quantisation plus the logged force's white noise
(estimated from the force alone) driven through each window's force Jacobian, less what its local
states absorb —, the unexplained misfit as the friction force σ̂·q per count relative to F̂_C.

Intervals: the cluster-robust sandwich of :mod:`identification.intervals` on the reduced
(local-states-profiled) Jacobian, with the log's moves as clusters.  Substeps: enough for
$\omega_{max}h \le 0.1$ at the start estimate ($\omega_{max} = \sqrt{k_{max}/m}$; Verlet's
frequency error is $(\omega h)^2/24$), between 4 and 16.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from niasa_jax.models.friction import MODELS as FRICTION_MODELS
from niasa_jax.models.friction import friction_params
from niasa_jax.engine.simulate import PlantState, StageParams, plant_substep

from .fit import LOG_PARAMS
from .intervals import sandwich_cov, t_quantile_975
from .inverse_dynamics import PARAM_NAMES, Prepared, friction_branches
from .lsq import damped_step

#: ridge of a window's 3x3 normal matrix, relative to its largest diagonal entry (see _local_damping)
LOCAL_RIDGE = 1e-12


@dataclasses.dataclass(frozen=True)
class SimFitOptions:
    """Static choices of the simulation-error fit."""

    window: int | None = None  # servo periods per window; None: from window_s and the log's moves (window_length)
    window_s: float = 0.008  # window duration [s] when ``window`` is None (64 periods at 8 kHz, 8 at 1 kHz)
    min_window: int = 4  # periods per window at least ...
    max_window: int = 64  # ... and at most
    windows_per_move: int = 2  # shorter windows (down to min_window) until each move holds this many on average
    max_windows: int = 4000  # windows used at most (evenly spread over the log)
    max_iter: int = 100  # Gauss–Newton iterations of the global parameters (a slow log's flat misfit needs more than 30)
    local_iter: int = 20  # local-only iterations (θ fixed) before them ...
    polish_iter: int = 5  # ... and after each global step
    grid: int = 17  # initial-friction offsets tried per window before the local iterations
    rtol: float = 1e-10  # stop when the cost falls by less than this (relative) ...
    step_tol: float = 1e-7  # ... or the largest step of the global coordinates is below this
    substeps: int | None = None  # None: from omega_max h <= 0.1
    friction: str = "dahl"
    prerolling_only: bool = True  # only windows that (nearly) never slide: see choose_windows
    outlier_ratio: float = 10.0  # windows whose rms misfit at the fit exceeds this x the median's are dropped, the fit resumed (0: none)
    saturation: float = 0.97  # a sample slides when |F_r| >= saturation * F_C at the start estimate


class Windows(NamedTuple):
    """The log cut into J windows of W + 1 samples (arrays with leading axis J)."""

    force: jax.Array  # logged force at the window's samples [N], (J, W + 1)
    position: jax.Array  # encoder position minus ``origin`` [m], (J, W + 1)
    x0: jax.Array  # initial position estimate minus ``origin`` [m], (J,)
    v0: jax.Array  # initial velocity estimate [m/s], (J,)
    f0: jax.Array  # initial friction force estimate [N], (J,)


class SimFitResult(NamedTuple):
    params: np.ndarray  # natural units (5,), order PARAM_NAMES
    cost: float  # mean squared position error [counts²]
    rms_counts: float  # its root
    iterations: int
    converged: bool
    seconds: float
    compile_seconds: float
    windows: int
    window: int
    substeps: int
    cov_u: np.ndarray  # sandwich covariance of the fitted coordinates (k, k)
    dof: int
    fitted: tuple[str, ...]
    ref: dict  # linear-parameter references (viscous, offset) of the u coordinates
    starts: np.ndarray  # first sample of each window, (J,)
    window_rms: np.ndarray  # rms position error of each window [counts], (J,)
    moments: dict | None = None  # the fit check's sums (misfit_moments), None if not computed
    shape: dict | None = None  # the omitted-shape score test (shape_test), None if not computed
    dropped: int = 0  # windows dropped as outliers (SimFitOptions.outlier_ratio)


def choose_windows(prep: Prepared, window: int, max_windows: int, sliding: np.ndarray | None = None,
                   max_sliding: int = 4) -> np.ndarray:
    """Start samples of non-overlapping windows of ``window`` periods inside the usable samples
    (weight 1 throughout: no gap, no filter edge), at most ``max_windows``, evenly spread.  With
    ``sliding`` (bool per sample), a window is kept only if at most ``max_sliding`` of its samples
    slide."""
    w = prep.traj.weight > 0
    starts = []
    # runs of usable samples
    edges = np.flatnonzero(np.diff(np.concatenate([[0], w.astype(np.int8), [0]])))
    for a, b in zip(edges[::2], edges[1::2]):
        starts.extend(range(a, b - window, window))
    starts = np.asarray(starts, np.int64)
    if sliding is not None and starts.size:
        c = np.concatenate([[0], np.cumsum(sliding)])
        starts = starts[(c[starts + window + 1] - c[starts]) <= max_sliding]
    if starts.size > max_windows:
        starts = starts[np.round(np.linspace(0, starts.size - 1, max_windows)).astype(np.int64)]
    return starts


def window_length(prep: Prepared, opts: SimFitOptions, sliding: np.ndarray | None = None) -> tuple[int, np.ndarray]:
    """Periods per window and the windows' first samples.  ``opts.window`` when given; else
    ``opts.window_s`` in periods (clipped to ``min_window`` … ``max_window``), halved while the log's
    moves hold fewer than ``windows_per_move`` (pre-rolling) windows each on average — a window must
    fit between a move's reversal and its sliding, whatever the rate.

    Raises NiasaError when not even 2 windows of ``min_window`` periods fit (too short a log, or
    no rest between slides)."""
    from niasa_jax.errors import NiasaError

    fs = prep.sample_rate_hz
    moves = int(np.unique(prep.blocks[prep.traj.weight > 0]).size) if prep.blocks is not None else 1
    need = max(2, opts.windows_per_move * moves)
    if opts.window is not None:
        W = int(opts.window)
        starts = choose_windows(prep, W, opts.max_windows, sliding)
    else:
        W = int(min(opts.max_window, max(opts.min_window, round(opts.window_s * fs))))
        starts = choose_windows(prep, W, opts.max_windows, sliding)
        while starts.size < need and W // 2 >= opts.min_window:
            W //= 2
            starts = choose_windows(prep, W, opts.max_windows, sliding)
    if starts.size < 2:
        raise NiasaError(f"too few windows for a simulation-error fit: {starts.size} window(s) of {W} samples ({W / fs * 1e3:.3g} ms) "
                         f"without sliding in {int(prep.traj.weight.sum())} usable samples; it needs >= 2 (a longer log, or dwells "
                         "between moves)")
    return W, starts


def make_windows(prep: Prepared, starts: np.ndarray, window: int, p0: np.ndarray, friction: str) -> tuple[Windows, np.ndarray]:
    """Cut the log; initial states from the low-passed position/velocity and the friction force of
    the inverse dynamic model at ``p0``.  Returns the windows and each window's origin [m]."""
    idx = starts[:, None] + np.arange(window + 1)[None, :]
    origin = prep.position[starts]
    force = prep.raw_force if prep.raw_force is not None else prep.traj.force
    model = FRICTION_MODELS[friction]
    fr = np.asarray(friction_branches(model, friction_params(friction, p0[0], p0[1]), jnp.asarray(prep.traj.branch_dx),
                                      jnp.asarray(prep.traj.branch), jnp.asarray(prep.traj.disp)))
    win = Windows(force=force[idx], position=prep.position[idx] - origin[:, None], x0=prep.drive[starts] - origin,
                  v0=prep.traj.velocity[starts], f0=fr[starts])
    return win, origin


def _substeps(p0: np.ndarray, friction: str, fs: float) -> int:
    kmax = float(FRICTION_MODELS[friction].max_stiffness(friction_params(friction, p0[0], p0[1])))
    omega = math.sqrt(max(kmax, 0.0) / p0[2])
    return int(min(16, max(4, math.ceil(omega / (0.1 * fs)))))


class _Spec(NamedTuple):
    """Static structure of one simulation-error problem (hashable: the jit cache key)."""

    friction: str
    substeps: int
    window: int
    sampled: bool


class _NestedState(NamedTuple):
    force: jax.Array  # Dahl friction force F [N]
    rate: jax.Array  # its rate over the last substep dF/dt [N/s]
    y_rev: jax.Array  # 1 - s F_r / F_C at the last reversal (F_r its force, s the new direction) [-], 2 from saturation
    direction: jax.Array  # sign of the last nonzero increment [-]


class _NestedParams(NamedTuple):
    sigma: jax.Array  # [N/m]
    f_c: jax.Array  # [N]
    kappa: jax.Array  # shape exponent minus one, i − 1 [-] (first order)
    beta: jax.Array  # pre-sliding damping time σ₁/σ [s]
    lam: jax.Array  # reversal-stiffness exponent λ [-] (0: Dahl, 1: Masing's rule)


#: the nested directions of the omitted-shape score test (shape_test), in the order of its vectors
NEST_DIRECTIONS = ("shape_exponent", "presliding_damping", "reversal_stiffness")


@dataclasses.dataclass(frozen=True)
class _DahlNested:
    r"""Dahl's law (i = 1) with three extra parameters that nest it at (κ, β, λ) = 0, the
    directions of :func:`shape_test`.  Only its tangent at 0 is used.

    * κ = i − 1, Dahl's shape exponent, to first order: the exact branch of
      $dy/da = -y^{i}$ ($y = 1 - sF/F_C$, $a = \sigma|\Delta x|/F_C$) is $y' = (y^{1-i} + (i-1)a)^{1/(1-i)}$,
      whose derivative in i at i = 1 gives $y' = y e^{-a}\,(1 + \kappa(a^2/2 - a\ln y))$: a stiffness
      that falls faster (i > 1) or slower between reversals.
    * β: LuGre's bristle damping σ₁ż with ż ≈ Ḟ/σ (the friction rate over the last substep), a
      damping of pre-sliding motion only; the stage's viscous b acts at every velocity.
    * λ: the stiffness after a reversal.  Dahl's is $\sigma y_r$ ($y_r = 1 + |F_r|/F_C$ at the
      reversal force $F_r$: σ from rest, 2σ from saturation); Masing's rule (a Maxwell-slip law,
      whose reversal curves are its virgin curve doubled) has the same stiffness after every
      reversal.  $a \to a\,(2/y_r)^\lambda$: at λ = 1 every reversal starts at 2σ."""

    name: str = "dahl_nested"

    def init(self, params: _NestedParams, force0: jax.Array) -> _NestedState:
        z = jnp.zeros_like(force0)
        return _NestedState(jnp.clip(force0, -params.f_c, params.f_c), z, z + 2.0, z)

    def update(self, params: _NestedParams, state: _NestedState, dx: jax.Array, dt: jax.Array) -> _NestedState:
        F = state.force
        sgn = jnp.sign(dx)
        reversal = (sgn != 0) & (sgn != state.direction)
        y_rev = jnp.where(reversal, 1.0 - sgn * F / params.f_c, state.y_rev)
        a = (params.sigma / params.f_c) * jnp.abs(dx) * jnp.exp(params.lam * jnp.log(2.0 / jnp.clip(y_rev, 1e-3, 2.0)))
        e = jnp.exp(-a)
        y = jnp.maximum(1.0 - sgn * F / params.f_c, 0.0)
        ylogy = jnp.where(y > 0, y * jnp.log(jnp.where(y > 0, y, 1.0)), 0.0)
        F1 = F + (sgn * params.f_c - F) * (1.0 - e) - sgn * params.f_c * e * params.kappa * (y * a * a / 2.0 - a * ylogy)
        return _NestedState(F1, (F1 - F) / dt, y_rev, jnp.where(sgn != 0, sgn, state.direction))

    def force(self, params: _NestedParams, state: _NestedState) -> jax.Array:
        return state.force + params.beta * state.rate


def _simulate_window(spec: _Spec, p: jax.Array, s: jax.Array, force: jax.Array, dt: jax.Array,
                     nest: jax.Array | None = None) -> jax.Array:
    """Position [m] at the W + 1 samples of one window from state s = (x0, v0, F0); p natural (5,).
    ``nest`` (κ, β): Dahl's law nested in :class:`_DahlNested` (``spec.friction`` "dahl" only)."""
    if nest is None:
        model: Any = FRICTION_MODELS[spec.friction]
        fparams: Any = friction_params(spec.friction, p[0], p[1])
    else:
        model, fparams = _DahlNested(), _NestedParams(p[0], p[1], nest[0], nest[1], nest[2])
    stage = StageParams(p[2], p[3], jnp.inf, 0.0, 0.0, 0.0)
    h = dt / spec.substeps
    u = force - p[4]  # what the plant got: the logged force minus the offset

    def body(st, k):
        for i in range(spec.substeps):
            if spec.sampled:  # a sampled smooth force: linear between samples, at the substep middle
                frac = (i + 0.5) / spec.substeps
                ui = u[k] + frac * (u[k + 1] - u[k])
            else:  # zero-order hold
                ui = u[k]
            st = plant_substep(model, fparams, stage, st, ui, h)
        return st, st.position

    st0 = PlantState(s[0], s[1], model.init(fparams, s[2]))
    _, xs = jax.lax.scan(body, st0, jnp.arange(spec.window))
    return jnp.concatenate([s[:1], xs])


class _Maps(NamedTuple):
    """Scales of the fit coordinates (arrays, so that a new log does not recompile)."""

    p0: jax.Array  # (5,) start parameters
    du: jax.Array  # (5,) dp/du of the linear ones (viscous, offset); log ones use p0
    is_log: jax.Array  # (5,) bool
    mask: jax.Array  # (5,) bool, fitted
    q: jax.Array  # position unit [m] (encoder count)
    v_unit: jax.Array  # velocity unit [m/s]
    dt: jax.Array  # servo period [s]


def _params(maps: _Maps, theta: jax.Array) -> jax.Array:
    th = jnp.where(maps.mask, theta, 0.0)
    return jnp.where(maps.is_log, maps.p0 * jnp.exp(th), maps.p0 + maps.du * th)


def _state(maps: _Maps, win_j: Windows, s: jax.Array, f_c: jax.Array) -> jax.Array:
    """Initial (x0, v0, F0) of a window from its local coordinates s.  F0 = F_C tanh(z): near
    saturation a creeping stage's position goes like log(F_C − F0), which tanh makes nearly linear
    in z (Gauss–Newton steps in F0 itself overshoot there)."""
    z0 = jnp.arctanh(jnp.clip(win_j.f0 / f_c, -0.999, 0.999))
    return jnp.stack([win_j.x0 + maps.q * s[0], win_j.v0 + maps.v_unit * s[1], f_c * jnp.tanh(z0 + s[2])])


def _residual(spec: _Spec, maps: _Maps, theta: jax.Array, s: jax.Array, win_j: Windows,
              nest: jax.Array | None = None) -> jax.Array:
    p = _params(maps, theta)
    x = _simulate_window(spec, p, _state(maps, win_j, s, p[1]), win_j.force, maps.dt, nest)
    return (win_j.position - x) / maps.q


@functools.lru_cache(maxsize=8)
def _compiled(spec: _Spec):
    """Jitted pieces for one problem structure: per-window costs, the joint Jacobian, and a
    local-only Levenberg–Marquardt sweep (θ fixed, one damping per window)."""

    def res_j(theta, s, win_j, maps):
        return _residual(spec, maps, theta, s, win_j)

    def jac_j(theta, s, win_j, maps):
        f = lambda ts: res_j(ts[:5], ts[5:], win_j, maps)  # noqa: E731
        ts = jnp.concatenate([theta, s])
        J = jax.jacfwd(f)(ts)
        return f(ts), J[:, :5], J[:, 5:]

    def local_j(theta, s, lam, win_j, maps, iterations):
        f = lambda s_: res_j(theta, s_, win_j, maps)  # noqa: E731

        def body(_, carry):
            s_, lam_, c_ = carry
            r, B = f(s_), jax.jacfwd(f)(s_)
            BtB = B.T @ B
            ds = -jnp.linalg.solve(BtB + _local_damping(BtB, lam_), B.T @ r)
            c_new = jnp.sum(f(s_ + ds) ** 2)
            ok = c_new < c_
            return jnp.where(ok, s_ + ds, s_), jnp.where(ok, lam_ / 3.0, lam_ * 10.0), jnp.where(ok, c_new, c_)

        return jax.lax.fori_loop(0, iterations, body, (s, lam, jnp.sum(f(s) ** 2)))

    def grid_j(theta, win_j, maps, dz):
        """Best start of a window's local state over a grid of friction offsets ``dz`` (z of
        F0 = F_C tanh z): for each, x0 and v0 by one linear least-squares step (the position is
        exactly linear in x0 and nearly so in v0); the grid point with the least linearised cost."""

        def one(d):
            s0 = jnp.array([0.0, 0.0, d])
            f = lambda xv: res_j(theta, jnp.concatenate([xv, s0[2:]]), win_j, maps)  # noqa: E731
            r, B = f(jnp.zeros(2)), jax.jacfwd(f)(jnp.zeros(2))
            xv = -jnp.linalg.solve(B.T @ B + 1e-12 * jnp.eye(2), B.T @ r)
            return jnp.concatenate([xv, s0[2:]]), jnp.sum((r + B @ xv) ** 2)

        S, c = jax.vmap(one)(dz)
        return S[jnp.argmin(c)]

    def force_jac_j(theta, s, win_j, maps):
        """d residual / d logged force of one window [counts/N], (W + 1, W + 1)."""
        return jax.jacfwd(lambda f: res_j(theta, s, win_j._replace(force=f), maps))(win_j.force)

    def nest_jac_j(theta, s, win_j, maps, unit):
        """d residual / d (κ, β/NEST_BETA_UNIT, λ) at 0 [counts], (W + 1, 3)."""
        return jax.jacfwd(lambda k: _residual(spec, maps, theta, s, win_j, k * unit))(jnp.zeros(3))

    over = functools.partial(jax.vmap, in_axes=(None, 0, 0, None))
    force_jac = jax.jit(over(force_jac_j))
    nest_jac = jax.jit(jax.vmap(nest_jac_j, in_axes=(None, 0, 0, None, None)))
    grid = jax.jit(jax.vmap(grid_j, in_axes=(None, 0, None, None)))
    costs = jax.jit(lambda theta, S, win, maps: jnp.sum(over(res_j)(theta, S, win, maps) ** 2, axis=1))
    jac = jax.jit(over(jac_j))
    local = jax.jit(jax.vmap(local_j, in_axes=(None, 0, 0, 0, None, None)), static_argnums=5)
    return costs, jac, local, grid, force_jac, nest_jac


def _local_damping(BtB: jax.Array, lam: jax.Array) -> jax.Array:
    """Marquardt damping λ·D of a window's 3×3 normal matrix, D = diag(BᵀB) floored at 1e-4 of
    its largest entry, plus a ridge of :data:`LOCAL_RIDGE` of that entry.  A local state the window
    barely sees (F0 while it slides, saturated) has a tiny diagonal: unfloored, its step would be
    huge, ruin every trial step and stall the window's other states.

    The ridge only keeps such a window's matrix invertible (it is also what the θ step's Schur
    complement sees, undamped): the three states' diagonals differ by ~1e6 (x0 in counts: W + 1
    counts² per count; F0 through tanh: the window's whole pre-rolling response, ~1e3 counts per
    unit), so a ridge of 1e-6 of the largest, as before, was as large as x0's and v0's own
    curvature, shrank their Gauss–Newton steps by d/(d + ridge) at every iteration and made the
    fit converge linearly, ~3 % of the cost per iteration: on the 1 kHz benchmark logs it stopped at
    its 30-iteration cap at 23 counts rms; with 1e-12 it converges in 7 (0.58 counts)."""
    d = jnp.diag(BtB)
    dmax = jnp.max(d)
    return jnp.diag(lam * jnp.maximum(d, 1e-4 * dmax) + LOCAL_RIDGE * dmax + 1e-300)


def _schur_step(r, A, B, mask, lam_theta, lam_local):
    """LM step (Δθ (5,), ΔS (J, 3)) of the joint problem, the local 3×3 blocks (damped by their
    own ``lam_local`` (J,)) eliminated by their Schur complement."""
    Bt_B = jnp.einsum("jwi,jwk->jik", B, B)
    Ci = jnp.linalg.inv(Bt_B + jax.vmap(_local_damping)(Bt_B, lam_local))
    At_B = jnp.einsum("jwi,jwk->jik", A, B)
    At_A = jnp.einsum("jwi,jwk->ik", A, A)
    At_r = jnp.einsum("jwi,jw->i", A, r)
    Bt_r = jnp.einsum("jwi,jw->ji", B, r)
    red = At_A - jnp.einsum("jik,jkl,jml->im", At_B, Ci, At_B)
    g = At_r - jnp.einsum("jik,jkl,jl->i", At_B, Ci, Bt_r)
    m = mask.astype(red.dtype)
    red = red * m[:, None] * m[None, :] + jnp.diag(1.0 - m)  # a fixed parameter: H = 1 there, no step
    dtheta = damped_step(g * m, red, lam_theta) * m
    dS = -jnp.einsum("jkl,jl->jk", Ci, Bt_r + jnp.einsum("jik,i->jk", At_B, dtheta))
    return dtheta, dS


_schur_step_jit = jax.jit(_schur_step)


def reduced_jacobian(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """A − B (BᵀB)⁻¹ BᵀA per window: the Jacobian of θ with the local states profiled out."""
    BtB = np.einsum("jwi,jwk->jik", B, B)
    BtA = np.einsum("jwi,jwk->jik", B, A)
    return A - np.einsum("jwi,jik,jkl->jwl", B, np.linalg.pinv(BtB, hermitian=True), BtA)


def fit_simulation(prep: Prepared, p0: np.ndarray, mask: np.ndarray, opts: SimFitOptions = SimFitOptions(),
                   verbose: bool = False, windows: tuple[int, np.ndarray] | None = None, prune: bool | None = None) -> SimFitResult:
    """Fit by simulation error from the start ``p0`` (natural units (5,), PARAM_NAMES order);
    ``mask`` (5,) says which are fitted (the others stay at ``p0``).  ``windows`` (periods per
    window, first samples): those windows instead of :func:`window_length`'s at ``p0``.  ``prune``:
    whether outlier windows are dropped and the fit resumed without them (default: only where
    ``windows`` is not given, so that fits from several starts compare on the same samples)."""
    t_start = time.perf_counter()
    fs = prep.sample_rate_hz
    q = prep.quantum_m if prep.quantum_m > 0 else 1e-9
    p0 = np.asarray(p0, np.float64).copy()
    if not p0[3] == p0[3]:
        p0[3] = 0.0
    from niasa_jax.errors import NiasaError

    from .fit import physical

    if not physical(p0):  # (no substep count, windows or friction state from a start past floating point or at 0)
        raise NiasaError("no simulation-error fit: its start is outside the physical range ("
                         + ", ".join(f"{n} {v:.3g}" for n, v in zip(PARAM_NAMES, p0)) + ")")
    S_sub = opts.substeps or _substeps(p0, opts.friction, fs)
    sliding = None
    if opts.prerolling_only:
        model = FRICTION_MODELS[opts.friction]
        fr = np.asarray(friction_branches(model, friction_params(opts.friction, p0[0], p0[1]), jnp.asarray(prep.traj.branch_dx),
                                          jnp.asarray(prep.traj.branch), jnp.asarray(prep.traj.disp)))
        sliding = np.abs(fr) >= opts.saturation * p0[1]
    W, starts = window_length(prep, opts, sliding) if windows is None else (int(windows[0]), np.asarray(windows[1], np.int64))
    opts = dataclasses.replace(opts, window=W)
    win_np, _ = make_windows(prep, starts, opts.window, p0, opts.friction)
    w = prep.traj.weight
    vrms = float(np.sqrt(np.sum(w * prep.traj.velocity**2) / max(w.sum(), 1.0))) or 1.0
    ref = {"viscous": abs(p0[1]) / vrms or 1.0, "offset": abs(p0[1]) or 1.0}
    du = np.array([0.0, 0.0, 0.0, ref["viscous"], ref["offset"]])
    maps = _Maps(*(jnp.asarray(a) for a in (p0, du, np.array([n in LOG_PARAMS for n in PARAM_NAMES]), np.asarray(mask, bool),
                                              q, q * fs, 1.0 / fs)))
    spec = _Spec(opts.friction, int(S_sub), int(opts.window), prep.force_timing == "sampled")
    costs_fn, jac_fn, local_fn, grid_fn, force_jac_fn, nest_jac_fn = _compiled(spec)
    win = jax.tree.map(jnp.asarray, win_np)
    theta = jnp.zeros(5)
    J = starts.size
    t0 = time.perf_counter()
    # local states first (θ at the start estimate): the best of a grid of initial friction
    # forces, then each window its own damped Gauss–Newton
    S = grid_fn(theta, win, maps, jnp.linspace(-1.0, 1.0, opts.grid))
    S, _, cj = local_fn(theta, S, jnp.full(J, 1e-3), win, maps, opts.local_iter)
    c = float(jnp.sum(cj))
    compile_s = time.perf_counter() - t0
    lam, it, converged = 1e-3, 0, False
    no_local_damping = jnp.zeros(J)
    for it in range(1, opts.max_iter + 1):
        # variable projection: a Gauss–Newton step of θ on the Jacobian with the local states
        # profiled out, then the local states re-solved (warm start); accepted if the profiled
        # cost fell
        r, A, B = jac_fn(theta, S, win, maps)
        while True:
            dth, _ = _schur_step_jit(r, A, B, maps.mask, lam, no_local_damping)
            # fresh local damping: a window at its optimum rejects every step and would otherwise
            # carry a huge damping into the next θ, where its optimum has moved
            S_new, _, cj_new = local_fn(theta + dth, S, jnp.full(J, 1e-3), win, maps, opts.polish_iter)
            c_new = float(jnp.sum(cj_new))
            if math.isfinite(c_new) and c_new <= c:
                break
            lam *= 10.0
            if lam > 1e12:
                break
        if not (math.isfinite(c_new) and c_new <= c):
            converged = True  # no downhill step left: at the optimum to rounding
            break
        rel = (c - c_new) / max(c, 1e-300)
        theta, S, cj, c = theta + dth, S_new, cj_new, c_new
        lam = max(lam / 10.0, 1e-9)
        if verbose:
            print(f"  simulation-error LM {it}: rms {math.sqrt(c / (J * (opts.window + 1))):.4g} counts, lambda {lam:.1e}")
        if rel < opts.rtol or float(jnp.max(jnp.abs(dth))) < opts.step_tol:
            converged = True
            break
    r, A, B = jac_fn(theta, S, win, maps)
    p = np.asarray(_params(maps, theta))
    window_rms = np.sqrt(np.mean(np.asarray(r) ** 2, axis=1))
    moving = np.ptp(np.asarray(win_np.position), axis=1) >= q  # windows at rest say nothing of σ, and fit exactly
    if (windows is None if prune is None else prune) and opts.outlier_ratio > 0 and moving.sum() >= 3:
        # a moving window whose misfit at the fit lies far beyond the typical moving window's (their
        # median, at least the encoder's quantisation 1/sqrt(12) count) is one the model cannot follow
        # from any local state near its estimate (an unmodelled event, a local state in a false
        # minimum); its sum of squares outweighs the others' and pulls θ: the fit is resumed without it
        typical = max(float(np.median(window_rms[moving])), 1.0 / math.sqrt(12.0))
        keep = ~moving | (window_rms <= opts.outlier_ratio * typical)
        if 2 <= keep.sum() < J:
            again = fit_simulation(prep, p, mask, opts, verbose=verbose, windows=(opts.window, starts[keep]), prune=False)
            return again._replace(iterations=it + again.iterations, seconds=time.perf_counter() - t_start,
                                  compile_seconds=compile_s + again.compile_seconds, dropped=int(J - keep.sum()))
    # sandwich covariance of the fitted coordinates, local states profiled out, moves as clusters
    idx = [i for i in range(5) if mask[i]]
    A_np, B_np, r_np = np.asarray(A)[:, :, idx], np.asarray(B), np.asarray(r)
    # the u coordinates at the optimum: log p (same as θ) and p/ref (θ·du/ref = θ)
    Jr = reduced_jacobian(A_np, B_np)
    blocks = prep.blocks[starts] if prep.blocks is not None else np.zeros(starts.size, np.int64)
    rows_blocks = np.repeat(blocks, opts.window + 1)
    cov, dof = sandwich_cov(Jr.reshape(-1, len(idx)), r_np.reshape(-1), rows_blocks)
    n = r_np.size
    Cp = None
    if opts.friction == "dahl":  # the shape test's directions (the nested law is Dahl's)
        Cp = nested_directions(B_np, Jr, np.asarray(nest_jac_fn(theta, S, win, maps, jnp.array([1.0, NEST_BETA_UNIT, 1.0]))))
    moments = misfit_moments(r_np, B_np, _chunked(force_jac_fn, theta, S, win, maps), np.asarray(win_np.position) / q, Cp)
    shape = None
    if Cp is not None:
        V1 = moments.pop("V1")
        # a fit that ran sigma, F_C or m past floating point (or to 0) has no finite directions to test (its
        # intervals refuse it); the fuzz benchmark's case 85 (13.6 kHz, 0.4 g stage): sigma -> inf, Cp NaN
        if np.all(np.isfinite(p)) and np.all(p[:3] > 0) and np.all(np.isfinite(Cp)) and np.all(np.isfinite(V1)):
            noise = force_noise(prep.raw_force if prep.raw_force is not None else prep.traj.force, prep.traj.weight)
            s_used = shape_test_noise(moments, noise["noise_std_N"])
            shape = shape_test(r_np, Cp, V1, s_used, sigma=float(p[0]), mass=float(p[2]))
            shape.update(force_noise_from_force_N=float(noise["noise_std_N"]), force_noise_from_residual_N=residual_noise(moments))
    return SimFitResult(params=p, cost=c / n, rms_counts=math.sqrt(c / n), iterations=it, converged=converged,
                        seconds=time.perf_counter() - t_start, compile_seconds=compile_s, windows=int(starts.size),
                        window=opts.window, substeps=int(S_sub), cov_u=cov, dof=dof,
                        fitted=tuple(PARAM_NAMES[i] for i in idx), ref=ref, starts=starts, window_rms=window_rms,
                        moments=moments, shape=shape)


#: chunk of windows whose force Jacobians are computed at once (bounds the memory at 8 kHz: 65 x 65 each)
FORCE_JAC_CHUNK = 256


def _chunked(force_jac_fn, theta, S, win: Windows, maps: _Maps):
    """The windows' force Jacobians d r / d u [counts/N], ``FORCE_JAC_CHUNK`` windows at a time
    (the last chunk padded with its last window, so one program serves every chunk): yields
    (first window, (c, W + 1, W + 1))."""
    J = int(S.shape[0])
    for a in range(0, J, FORCE_JAC_CHUNK):
        idx = np.minimum(np.arange(a, a + FORCE_JAC_CHUNK), J - 1)
        G = force_jac_fn(theta, S[idx], jax.tree.map(lambda v: v[idx], win), maps)
        yield a, np.asarray(G)[: min(FORCE_JAC_CHUNK, J - a)]


def misfit_moments(r: np.ndarray, B: np.ndarray, G_chunks, x: np.ndarray, Cp: np.ndarray | None = None) -> dict:
    r"""Sums the simulation-error fit check (:func:`fit_check`) needs, from the residual ``r``
    (J, n) [counts], the local states' Jacobian ``B`` (J, n, 3), the force Jacobians ``G``
    (:func:`_chunked`, (J, n, n) [counts/N]) and the windows' encoder positions ``x`` (J, n) [counts].

    Under the model the residual of window j is $r_j = M_j(e_j + G_j \nu_j)$: encoder quantisation
    $e$ (variance 1/12 count², white) and the logged force's white noise $\nu$ (variance $s^2$) driven
    through the plant, less what the window's own initial state absorbs ($M_j = I - P_{B_j}$, the
    residual maker of its 3 local states; the 5 global parameters, shared by all windows, are
    neglected).  So $E\,r_j^\top r_j = \mathrm{tr} M_j/12 + s^2 \lVert M_jG_j\rVert_F^2$ and, Gaussian,
    $\mathrm{Var} = 2\,\mathrm{tr}(C_j^2)$ with $C_j = M_j/12 + s^2 (M_jG_j)(M_jG_j)^\top$.  Returned: the
    residual's sum of squares ``T``, samples ``N``, ``A0`` = Σ tr M, ``A1`` = Σ ‖MG‖², ``A2`` =
    Σ ‖(MG)ᵀMG‖²_F (so E T = A0/12 + s² A1, Var T = 2 (A0/144 + s² A1/6 + s⁴ A2)), and the windows'
    rms position about their means ``motion_rms_counts``.  With ``Cp`` (J, n, m), the shape test's
    projected directions (:func:`nested_directions`, orthogonal to each window's local states), also
    ``V1`` = Σ (CpᵀG)(CpᵀG)ᵀ (m, m): the force noise's share of its scores' covariance."""
    r = np.asarray(r, np.float64)
    A0 = A1 = A2 = 0.0
    V1 = np.zeros((Cp.shape[2],) * 2) if Cp is not None else None
    for a, G in G_chunks:
        if Cp is not None:
            CG = np.einsum("jnk,jnl->jkl", Cp[a: a + G.shape[0]], G)
            V1 += np.einsum("jkl,jml->km", CG, CG)
        Bc = np.asarray(B[a: a + G.shape[0]], np.float64)
        U, sv, _ = np.linalg.svd(Bc, full_matrices=False)
        keep = sv > 1e-10 * np.max(sv, axis=1, keepdims=True)
        Q = U * keep[:, None, :]
        MG = G - np.einsum("jnk,jmk,jml->jnl", Q, Q, G)
        A0 += float(G.shape[0] * G.shape[1] - keep.sum())
        A1 += float(np.sum(MG * MG))
        H = np.einsum("jni,jnk->jik", MG, MG)
        A2 += float(np.sum(H * H))
    xc = np.asarray(x, np.float64) - np.mean(x, axis=1, keepdims=True)
    out = {"T": float(np.sum(r * r)), "N": int(r.size), "A0": A0, "A1": A1, "A2": A2,
           "motion_rms_counts": float(np.sqrt(np.mean(xc * xc)))}
    if V1 is not None:
        out["V1"] = V1
    return out


#: MAD of a standard normal: a Gaussian's std is 1.4826 x its median absolute deviation
MAD_NORMAL = 1.4826
D3_GAIN = 20.0  # Var(Δ³n) / Var(n) for white n: 1 + 9 + 9 + 1


def force_noise(force: np.ndarray, weight: np.ndarray) -> dict:
    r"""The logged force's white-noise level estimated **without the model**, robustly, from its
    third differences: $\hat s = 1.4826\,\mathrm{median}|\Delta^3 u| / \sqrt{20}$ over runs of
    four used samples.  The mean square of :func:`identification.structure.force_noise_floor`
    counts the controller's own fast force (a move's start, a feedforward step at 1 kHz) as noise:
    measured on the fit check's 1 kHz µm-move logs, 0.028 N on a noise-free log and 0.030 N on a
    0.01 N one, a floor 3x too high; that force is large on a few samples only, and the median
    ignores it (0.0001 N and 0.0103 N there; 0.0101 N on a 0.01 N settle-and-dwell log).
    Returns ``noise_std_N`` and ``floor_N2``/``floor_se_N2`` (s² and its standard error: the MAD's
    asymptotic variance 1.36 s²/n of the std, × the third differences' autocorrelation factor)."""
    f = np.asarray(force, np.float64)
    used = np.asarray(weight) > 0
    if f.size < 8:
        return {"noise_std_N": 0.0, "floor_N2": 0.0, "floor_se_N2": 0.0, "samples": 0, "estimator": "mad_third_difference"}
    d3 = f[3:] - 3.0 * f[2:-1] + 3.0 * f[1:-2] - f[:-3]
    d = d3[used[3:] & used[2:-1] & used[1:-2] & used[:-3]]
    if d.size < 8:
        return {"noise_std_N": 0.0, "floor_N2": 0.0, "floor_se_N2": 0.0, "samples": int(d.size), "estimator": "mad_third_difference"}
    sd = MAD_NORMAL * float(np.median(np.abs(d - np.median(d)))) / math.sqrt(D3_GAIN)
    # Δ³ of white noise: correlations -15/20, 6/20, -1/20 at lags 1..3; Σρ² = (225 + 36 + 1)/400
    rho2 = (225.0 + 36.0 + 1.0) / 400.0
    rel_sd = math.sqrt(1.36 * (1.0 + 2.0 * rho2) / d.size)
    return {"noise_std_N": sd, "floor_N2": sd * sd, "floor_se_N2": sd * sd * 2.0 * rel_sd, "samples": int(d.size),
            "estimator": "mad_third_difference"}


#: the simulation-error fit check's threshold: the position misfit beyond what quantisation and the
#: force noise explain, as the friction force σ̂·misfit, rms, relative to F̂_C (chosen by measurement,
#: ``benchmarks/identify_fit_check.py --rates 1000,2000`` and its 1 kHz wrong-model effects)
FIT_CHECK_REL_F_C = 0.01
FIT_CHECK_Z = 3.0  # the misfit's sum of squares must exceed the floor by this many standard errors


def residual_noise(moments: dict) -> float:
    r"""The logged force's noise [N] that the windows' residual itself implies under the model:
    $\hat s^2 = \max(T - A_0/12, 0)/A_1$ (:func:`misfit_moments`' expectation $E\,T = A_0/12 + s^2A_1$
    solved for s; inf where the noise drives no residual)."""
    T, A0, A1 = moments["T"], moments["A0"], moments["A1"]
    return math.sqrt(max(T - A0 / 12.0, 0.0) / A1) if A1 > 0 else math.inf


def shape_test_noise(moments: dict, force_noise_std_N: float) -> float:
    """The force noise [N] in the shape test's covariance: the logged force's robust estimate
    (:func:`force_noise`) or, where the windows' residual is smaller than that noise would make it,
    the residual's own (:func:`residual_noise`).  The force's third differences hold the controller's
    fast force too: on a noise-free 1 kHz log they say 0.065 N where the residual, 0.49 counts against
    a 0.24-count quantisation floor, allows a few µN — and a covariance that large leaves the test no
    power (p ≈ 1) and every direction unresolved.  The score test's usual variance is the restricted
    fit's residual; the smaller of the two keeps the force's estimate where a misfit inflates the
    residual (a wrong law)."""
    return float(min(force_noise_std_N, residual_noise(moments)))


def fit_check(moments: dict, noise: dict, sigma: float, f_c: float, quantum_m: float) -> dict:
    r"""The absolute verdict of a simulation-error fit (``simulation_error.fit_check``): does the
    windows' position residual exceed what the log allows without the model?

    The floor is :func:`misfit_moments`' expectation with the force noise $s$ estimated from the
    logged force alone (``noise``: :func:`force_noise`, the robust scale of its third differences).  The unexplained misfit $\hat e = \sqrt{\max(T - ET, 0)/N}$ counts has the lower
    bound $\hat e_- = \sqrt{\max(T - ET - z\,\mathrm{se}, 0)/N}$, se the residual's standard deviation
    under the model and the floor's own (the noise estimate's standard error) in quadrature, $z$ =
    :data:`FIT_CHECK_Z`.  As a force, $\hat\sigma q \hat e_-$ (the pre-rolling stiffness turns a
    position error into a friction-force error), relative to $\hat F_C$, against
    :data:`FIT_CHECK_REL_F_C`: the same unit and size as the inverse-dynamics fit check's."""
    s = float(noise.get("noise_std_N", 0.0))
    s2 = s * s
    rel_se = noise["floor_se_N2"] / noise["floor_N2"] if noise.get("floor_N2", 0.0) > 0 else 0.0
    T, N, A0, A1, A2 = (moments[k] for k in ("T", "N", "A0", "A1", "A2"))
    E = A0 / 12.0 + s2 * A1
    var = 2.0 * (A0 / 144.0 + s2 * A1 / 6.0 + s2 * s2 * A2)
    se = math.hypot(math.sqrt(max(var, 0.0)), s2 * A1 * rel_se)
    excess = T - E
    # F_C per count of misfit; a fit whose sigma or F_C is not finite and positive has no stiffness to turn its misfit into a
    # force (sigma -> 0 would report 0 N, a pass): refused, the statistic infinite where there is any misfit
    physical = bool(math.isfinite(sigma) and math.isfinite(f_c) and sigma > 0 and f_c > 0)
    scale = abs(float(sigma)) * float(quantum_m) / max(abs(float(f_c)), 1e-300) if physical else math.inf
    e = math.sqrt(max(excess, 0.0) / max(N, 1))
    lo = math.sqrt(max(excess - FIT_CHECK_Z * se, 0.0) / max(N, 1))
    refuse = bool(not physical or lo * scale > FIT_CHECK_REL_F_C)
    return {"method": ("windows' position residual against the floor of encoder quantisation and the logged force's noise "
                       "(the robust scale of its third differences, model-free) driven through the fitted plant"),
            "statistic": "unexplained_force_rms_rel_f_c", "value": e * scale if e > 0 else 0.0, "lower_bound": lo * scale if lo > 0 else 0.0,
            "threshold": FIT_CHECK_REL_F_C, "physical": physical,
            "z": FIT_CHECK_Z, "verdict": "model does not explain the log" if refuse else "pass", "passed": not refuse,
            "residual_rms_counts": math.sqrt(T / max(N, 1)), "floor_rms_counts": math.sqrt(max(E, 0.0) / max(N, 1)),
            "quantisation_floor_rms_counts": math.sqrt(A0 / 12.0 / max(N, 1)), "unexplained_rms_counts": e,
            "misfit_ratio": T / E if E > 0 else math.inf, "excess_z": excess / se if se > 0 else math.inf,
            "force_noise_std_N": s, "noise_estimator": noise.get("estimator"), "motion_rms_counts": moments.get("motion_rms_counts"), "samples": int(N),
            "moments": {k: moments[k] for k in ("T", "N", "A0", "A1", "A2")}, "noise_floor_rel_se": rel_se,
            "inputs": {"sigma": float(sigma), "f_c": float(f_c), "quantum_m": float(quantum_m)}}


def fit_check_reason(check: dict) -> str:
    """The one-line reason σ and F_C are not identified when :func:`fit_check` refuses."""
    if check.get("physical") is False:
        return (f"model does not explain the log (simulation-error fit check: the fit's sigma {check['inputs']['sigma']:.3g} N/m and F_C "
                f"{check['inputs']['f_c']:.3g} N are not both finite and positive, so its position misfit "
                f"({check['residual_rms_counts']:.3g} counts rms) has no stiffness to be judged as a force)")
    return (f"model does not explain the log (simulation-error fit check: position residual rms {check['residual_rms_counts']:.3g} "
            f"counts against a floor of {check['floor_rms_counts']:.3g} counts from quantisation and the logged force's noise "
            f"({check['force_noise_std_N']:.3g} N, from the force alone); unexplained {check['unexplained_rms_counts']:.3g} counts, "
            f"as sigma x misfit {check['value']:.1%} of F_C, at least {check['lower_bound']:.1%} (threshold {check['threshold']:.0%}))")


#: the unit of the nested pre-sliding damping time β in the score's coordinates [s] (scale only)
NEST_BETA_UNIT = 1e-5
#: the omitted-shape score test refuses where its p-value is below this ...
SHAPE_TEST_ALPHA = 0.001
#: ... and a lean, FIT_CHECK_Z standard errors in, exceeds its material size: |i − 1|, the damping
#: ratio β ω/2 of the pre-rolling resonance, |λ| (noise-free correct-model logs lean significantly by
#: the fit's own integrator error, ~0.005 in i and λ at 1 kHz: benchmarks/identify_fit_check.py)
SHAPE_TEST_MATERIAL = (0.2, 0.02, 0.2)
#: The test vouches for Dahl's law only where it could have seen each omitted effect at its material
#: size: FIT_CHECK_Z standard errors of every direction at most SHAPE_TEST_MATERIAL.  Measured
#: (benchmarks/identify_fit_check.py, 1 kHz, 20 settle-and-dwell moves, 0.01 N force noise): a LuGre
#: law without a Stribeck fall (damping ratio 0.056) passes the lean rule with sigma +11 ... +14 %,
#: its damping 3 standard errors of 0.11-0.12 in the damping ratio — the windows cannot tell it from
#: Dahl's, so neither can a nominal fitted to them.


#: a sample slides for the sliding-level check where its branch has run this many F̂_C/σ̂ from its
#: reversal (Dahl's force is then within 2e^{-8} ≈ 0.07 % of the Coulomb level)
SLIDING_DISPLACEMENT = 8.0
#: the sliding level may differ from the simulation-error F_C by 3 standard errors plus this (log ratio) ...
SLIDING_LEVEL_TOL = 0.05
#: ... and the sliding force may fall with the velocity (a negative viscous slope) by 3 standard errors
#: plus this fraction of F_C over the sliding samples' rms velocity
SLIDING_FALL_TOL = 0.02


def sliding_level(prep: Prepared, params: np.ndarray, f_c_ci95: tuple[float, float] | None) -> dict:
    r"""The friction where the stage slides, against the simulation-error fit's F_C (JSON
    ``simulation_error.sliding_level``).

    The simulation-error windows never slide (:func:`choose_windows`): their F_C is the level the
    pre-rolling branches saturate at.  Where the stage slides (its branch ``SLIDING_DISPLACEMENT``
    F̂_C/σ̂ past a reversal) Dahl's force is $sF_C + b\dot x$ and the inverse dynamic model needs no
    pre-rolling resonance there: $Z[u] - \hat m\ddot x = s F_C^{slide} + b^{slide}\dot x + c$ ($s = \mathrm{sgn}\,\dot x$,
    c an offset), least squares, standard errors cluster-robust by moves.  Dahl's law has one level
    and a viscous term that does not feed energy in; a law whose force falls with the velocity
    (Stribeck, LuGre: a static level above the sliding one) shows as a negative slope $b^{slide}$,
    or as a level away from the pre-rolling one.  Refused where $|\ln(F_C/F_C^{slide})|$ exceeds 3
    combined standard errors plus :data:`SLIDING_LEVEL_TOL`, or where $-b^{slide}$ exceeds 3 standard
    errors plus :data:`SLIDING_FALL_TOL` F̂_C over the sliding samples' rms velocity, and where the
    sliding level is not positive by 3 standard errors (``no_level``): Dahl's sliding force is
    $sF_C$ with $F_C > 0$, and without a level there is nothing to hold the pre-rolling F_C against."""
    from .intervals import sandwich_cov

    t = prep.traj
    sigma, f_c, m = (float(v) for v in params[:3])
    v, a, u, w = (np.asarray(x, np.float64) for x in (t.velocity, t.acceleration, t.force, t.weight))
    sl = (w > 0) & (np.abs(np.asarray(t.disp)) > SLIDING_DISPLACEMENT * abs(f_c) / max(abs(sigma), 1e-300)) & (v != 0)
    out: dict[str, Any] = {"method": ("Coulomb level and viscous slope of the sliding samples (inverse dynamics at the "
                                      "simulation-error mass) against the pre-rolling windows' F_C"), "samples": int(sl.sum()),
                           "tolerance": SLIDING_LEVEL_TOL, "fall_tolerance": SLIDING_FALL_TOL}
    blocks = prep.blocks[sl] if prep.blocks is not None else np.zeros(int(sl.sum()), np.int64)
    if sl.sum() < 20 or np.unique(blocks).size < 3 or not f_c_ci95 or min(f_c_ci95) <= 0 or not f_c > 0:
        out.update(passed=True, verdict="too few sliding samples to compare" if f_c > 0 else "no positive F_C to compare")
        return out
    X = np.stack([np.sign(v[sl]), v[sl], np.ones(int(sl.sum()))], axis=1)
    y = u[sl] - m * a[sl]
    coef = np.linalg.lstsq(X, y, rcond=None)[0]
    cov, _ = sandwich_cov(X, y - X @ coef, blocks)
    f_slide, b_slide = float(coef[0]), float(coef[1])
    se_f, se_b = (math.sqrt(max(cov[i, i], 0.0)) for i in (0, 1))
    v_rms = float(np.sqrt(np.mean(v[sl] ** 2)))
    out.update(f_c_sliding_N=f_slide, f_c_sliding_se_N=se_f, viscous_sliding_Ns_per_m=b_slide, viscous_sliding_se_Ns_per_m=se_b,
               sliding_velocity_rms_m_per_s=v_rms, f_c_prerolling_N=f_c)
    if not f_slide - 3.0 * se_f > 0:  # no Coulomb level where the stage slides: nothing vouches for the pre-rolling F_C
        out.update(no_level=True, passed=False, verdict="model does not explain the log")
        return out
    sd = math.hypot(se_f / f_slide, 0.5 * math.log(f_c_ci95[1] / f_c_ci95[0]) / 1.96)
    gap = math.log(f_c / f_slide)
    fall = -b_slide * v_rms / f_c  # the force's fall over the rms sliding velocity, relative to F_C
    level_off = bool(abs(gap) > 3.0 * sd + SLIDING_LEVEL_TOL)
    falling = bool(fall > 3.0 * se_b * v_rms / f_c + SLIDING_FALL_TOL)
    out.update(log_ratio=gap, sd=sd, fall_rel_f_c=fall, fall_se_rel_f_c=se_b * v_rms / f_c, level_off=level_off, falling=falling,
               passed=not (level_off or falling), verdict="model does not explain the log" if (level_off or falling) else "pass")
    return out


def sliding_level_reason(check: dict) -> str:
    """The one-line reason σ and F_C are not identified when :func:`sliding_level` refuses."""
    if check.get("no_level"):
        return (f"model does not explain the log (sliding level: where the stage slides ({check['samples']} samples) its Coulomb level "
                f"{check['f_c_sliding_N']:.3g} N, standard error {check['f_c_sliding_se_N']:.2g} N, is not positive by 3 standard "
                f"errors: no sliding friction to hold the pre-rolling F_C {check['f_c_prerolling_N']:.4g} N against)")
    if check.get("falling"):
        return (f"model does not explain the log (sliding level: the sliding force falls with the velocity, slope "
                f"{check['viscous_sliding_Ns_per_m']:.3g} N*s/m, {check['fall_rel_f_c']:.1%} of F_C over the rms sliding velocity "
                f"{check['sliding_velocity_rms_m_per_s']:.3g} m/s; Dahl's law has one level: a static level above the sliding one "
                "(Stribeck, LuGre)?)")
    more = "above" if check["log_ratio"] > 0 else "below"
    return (f"model does not explain the log (sliding level: the pre-rolling branches saturate at F_C {check['f_c_prerolling_N']:.4g} N, "
            f"{abs(math.expm1(check['log_ratio'])):.1%} {more} the {check['f_c_sliding_N']:.4g} N where the stage slides; Dahl's law "
            f"has one level: a static level above the sliding one (Stribeck, LuGre)?)")


#: the reversal-stiffness leans that name a reversal law (Dahl's λ = 0 … Masing's rule λ = 1, with a margin)
LAMBDA_PHYSICAL = (-1.0, 2.0)


def shape_test_reason(test: dict) -> str:
    """The one-line reason σ and F_C are not identified when :func:`shape_test` refuses: the
    direction whose lean is the most material named as the effect it suggests."""
    hint = {"shape_exponent": "Dahl's shape exponent i {:+.2g} from 1 (a stiffness that falls {} between reversals)",
            "presliding_damping": "a pre-sliding damping sigma1 {:.3g} N*s/m (LuGre's bristle damping?)",
            "reversal_stiffness": "the stiffness after a reversal, lambda {:+.2g} (Masing's rule of a Maxwell-slip law at 1)"}
    if test["verdict"] != "model does not explain the log" and not test.get("resolved", True):
        k = int(np.argmax(test["resolution_over_material"]))
        d = test["directions"][k]
        size = test["resolution_over_material"][k] * test["material"][k]
        what = {"shape_exponent": f"a shape exponent i as far as {size:.2g} from 1",
                "presliding_damping": f"a pre-sliding damping (LuGre's bristle damping) up to a damping ratio {size:.2g}",
                "reversal_stiffness": f"a stiffness after a reversal lambda up to {size:.2g} (Masing's rule at 1)"}[d]
        return (f"not certified (simulation-error shape test: the log cannot exclude {what} ({FIT_CHECK_Z:g} standard errors; "
                f"material {test['material'][k]:g}), so its windows cannot tell Dahl's law from it, "
                "which would move sigma; more moves or reversals, less force noise or a faster log resolve it)")
    k = int(np.argmax(test["lean_over_material"]))
    d = test["directions"][k]
    est = test["estimate"][k]
    what = (hint[d].format(est, "faster" if est > 0 else "slower") if d == "shape_exponent" else
            hint[d].format(test["sigma1_Ns_per_m"]) if d == "presliding_damping" else hint[d].format(est))
    if d == "reversal_stiffness" and not LAMBDA_PHYSICAL[0] <= est <= LAMBDA_PHYSICAL[1]:
        # a lean far outside any reversal law (an EMPS log: lambda -17) is a misfit of another kind that this
        # direction happens to pick up, not Masing's rule
        what = (f"the stiffness-after-a-reversal direction, lambda {est:+.2g}, far outside any reversal law (Dahl's 0, "
                "Masing's rule 1): a misfit of another kind that this direction picks up")
    return (f"model does not explain the log (simulation-error shape test: the windows' residual leans towards {what}; "
            f"score statistic {test['LM']:.3g} against chi2({test['dof']}) under the noise floor, p = {test['p_value']:.2g} < {test['alpha']:g})")


def nested_directions(B: np.ndarray, Jr: np.ndarray, C: np.ndarray) -> np.ndarray:
    """The nested directions ``C`` (J, n, m) with each window's local states (``B`` (J, n, 3)) and
    the global parameters (reduced Jacobian ``Jr`` (J, n, k)) projected out: $\tilde C$ (J, n, m)."""
    BtB = np.einsum("jwi,jwk->jik", B, B)
    BtC = np.einsum("jwi,jwk->jik", B, C)
    Cr = C - np.einsum("jwi,jik,jkl->jwl", B, np.linalg.pinv(BtB, hermitian=True), BtC)
    k = Jr.shape[2]
    H = np.einsum("jwi,jwk->ik", Jr, Jr).reshape(k, k)
    Gam = np.einsum("jwi,jwk->ik", Jr, Cr)
    return Cr - np.einsum("jwi,ik->jwk", Jr, np.linalg.pinv(H, hermitian=True) @ Gam)


def chi2_tail(x: float, m: int) -> float:
    """P(X > x) for X ~ χ²(m), m a positive integer: the regularised upper incomplete gamma
    Q(m/2, x/2) by its recurrence Q(a + 1, y) = Q(a, y) + y^a e^{-y}/Γ(a + 1) from Q(1/2, y) =
    erfc(√y) or Q(1, y) = e^{-y}."""
    if not x > 0:
        return 1.0
    y = x / 2.0
    a, q = (0.5, math.erfc(math.sqrt(y))) if m % 2 else (1.0, math.exp(-y))
    while a < m / 2.0:
        q += math.exp(a * math.log(y) - y - math.lgamma(a + 1.0))
        a += 1.0
    return min(q, 1.0)


def shape_test(r: np.ndarray, Cp: np.ndarray, V1: np.ndarray, noise_std: float, sigma: float, mass: float) -> dict:
    r"""Score (Lagrange-multiplier) test of the pre-sliding shape the Dahl fit leaves out.

    Dahl's law is nested in m = 3 directions (:class:`_DahlNested`, :data:`NEST_DIRECTIONS`): its
    shape exponent (κ = i − 1), a pre-sliding damping β (LuGre's σ₁ż) and the stiffness after a
    reversal (λ; Masing's rule of a Maxwell-slip law at λ = 1).  ``Cp`` (J, n, m) is the windows'
    residual's derivative in them at 0 at the fitted parameters with each window's local states
    and the global parameters projected out (:func:`nested_directions`).  The score is
    $g = \sum_j 	ilde C_j^	op r_j$ (m,).  Under the model, with the floor of :func:`fit_check`
    (quantisation 1/12 count², the logged force's white noise $s$ through each window's force
    Jacobian $G_j$), its covariance is $V = 	ilde C^	op	ilde C/12 + s^2\sum_j (	ilde C_j^	op G_j)
    (	ilde C_j^	op G_j)^	op$ (``V1`` the sum) and $LM = g^	op V^{-1} g \sim \chi^2(m)$.  Reported
    too: Hotelling's $T^2$ of the per-move scores (``blocks``), which needs no noise model but has
    little power with 20 moves, and the one-step estimates $-(	ilde C^	op	ilde C)^{-1} g$.  Refused where
    it leans materially (:data:`SHAPE_TEST_ALPHA`, :data:`SHAPE_TEST_MATERIAL`) and where it could not
    have seen a material lean (``resolved`` False: :data:`FIT_CHECK_Z` standard errors of a direction
    beyond its material size — the log cannot tell Dahl's law from that effect)."""
    r = np.asarray(r, np.float64)
    m = Cp.shape[2]
    gj = np.einsum("jwi,jw->ji", Cp, r)
    Hc = np.einsum("jwi,jwk->ik", Cp, Cp)
    g = gj.sum(axis=0)
    V = Hc / 12.0 + noise_std**2 * np.asarray(V1)
    LM = float(g @ np.linalg.pinv(V, hermitian=True) @ g)
    pval = chi2_tail(LM, m)
    Hi = np.linalg.pinv(Hc, hermitian=True)
    est = -Hi @ g
    se = np.sqrt(np.maximum(np.diag(Hi @ V @ Hi), 0.0))
    unit = np.array([1.0, NEST_BETA_UNIT, 1.0])[:m]
    # material: a lean of at least SHAPE_TEST_MATERIAL beyond FIT_CHECK_Z standard errors (β as the
    # damping ratio ζ = β ω/2 it gives the pre-rolling resonance ω = √(2σ/m))
    omega = math.sqrt(2.0 * max(sigma, 0.0) / mass) if mass > 0 else 0.0
    scale = np.array([1.0, NEST_BETA_UNIT * omega / 2.0, 1.0])[:m]
    lean = (np.abs(est) - FIT_CHECK_Z * se) * scale / np.asarray(SHAPE_TEST_MATERIAL[:m])
    resolution = FIT_CHECK_Z * se * scale / np.asarray(SHAPE_TEST_MATERIAL[:m])
    verdict = shape_test_verdict(pval, lean, resolution)
    return {"method": ("score test of Dahl's law nested in its shape exponent, a pre-sliding damping and the stiffness after "
                       "a reversal, against the floor of quantisation and the logged force's noise"),
            "directions": list(NEST_DIRECTIONS[:m]), "statistic": "lagrange_multiplier_chi2", "LM": LM, "dof": m, "p_value": pval,
            "alpha": SHAPE_TEST_ALPHA, "z": [float(v) for v in est / np.maximum(se, 1e-300)],
            "material": list(SHAPE_TEST_MATERIAL[:m]), "lean_over_material": [float(v) for v in lean],
            "resolution_over_material": [float(v) for v in resolution], "resolved": verdict["resolved"], "damping_ratio": float(est[1] * scale[1]) if m > 1 else None,
            "estimate": [float(v) for v in est * unit], "se": [float(v) for v in se * unit],
            "sigma1_Ns_per_m": float(est[1] * NEST_BETA_UNIT * sigma) if m > 1 else None, "force_noise_std_N": float(noise_std),
            "windows": int(gj.shape[0]), "passed": verdict["passed"], "verdict": verdict["verdict"]}


def shape_test_verdict(p_value: float, lean_over_material, resolution_over_material) -> dict:
    """:func:`shape_test`'s verdict from its statistics: refused where the residual leans materially
    (p below :data:`SHAPE_TEST_ALPHA` and a lean beyond its material size) or where a direction is not
    resolved (its :data:`FIT_CHECK_Z` standard errors beyond its material size)."""
    leans = bool(p_value < SHAPE_TEST_ALPHA and np.max(lean_over_material) > 1.0)
    resolved = bool(np.max(resolution_over_material) <= 1.0)
    return {"passed": not leans and resolved, "resolved": resolved,
            "verdict": "model does not explain the log" if leans else "pass" if resolved else "cannot tell Dahl's law from an omitted effect"}


def intervals(res: SimFitResult) -> dict[str, tuple[float, float]]:
    """95 % intervals (natural units) of the fitted parameters: t_{G−1} sandwich half-widths in
    the fit coordinates, mapped back."""
    tq = t_quantile_975(res.dof)
    out: dict[str, Any] = {}
    for j, name in enumerate(res.fitted):
        i = PARAM_NAMES.index(name)
        h = tq * math.sqrt(max(res.cov_u[j, j], 0.0))
        v = res.params[i]
        if name in LOG_PARAMS:
            out[name] = (v * math.exp(-h), v * math.exp(h) if h < 700 else math.inf)
        else:
            out[name] = (v - h * res.ref[name], v + h * res.ref[name])
    return out
