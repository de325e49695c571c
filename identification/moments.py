r"""The checks' linearisation of a long log, window by window: the residuals' Jacobian reduced to
the per-move moments the intervals and the structure checks use, never held whole.

:func:`identification.report.linearise` forms the residuals $r$ (n,) and their Jacobian
$J = \partial r/\partial \Delta u$ (n, k) in the fit coordinates at the optimum; the checks read
$J$ only through sums: per move g, $H_g = J_g^\top J_g$ and the score $s_g = J_g^\top r_g$
(:mod:`identification.intervals`), the column sums of $J^2$ (a Jacobian column that is not finite), and for
the structure checks (:mod:`identification.structure`) the cross moments with the feature
columns $C$ (:func:`identification.structure.features` and the fit check's direction and jerk
columns): $J^\top C$, then, with $M = H^{-1}J^\top C$, the moments of $\tilde C = C - JM$ per move
and in all.  A log longer than :data:`WINDOW` samples is linearised here, one window at a time
(:class:`WindowPass`): the Dahl state at every branch start and its derivative in (σ, F_C) come
from one scan over the branches, and each window's samples follow from their branch's start in
closed form (as :func:`identification.fit.windowed_normal_equations` does for the fit), one
sample either side for the triangle average N[F_r].  Two passes: the first accumulates the
moments of $J$ and $J^\top C$, the second forms $\tilde C$ row by row (not from the moments of
$[J\ C]$, whose difference would cancel where a column lies nearly in $J$'s span).  The sums are
taken in another order than the whole-array ones: equal to rounding (``tests/test_streamed.py``);
a log of at most one window is linearised whole, as before, bit for bit.
"""

from __future__ import annotations

import functools
from typing import Iterator, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from niasa_jax.models.friction import Dahl
from niasa_jax.models.friction.dahl import DahlState

from .fit import LOG_PARAMS  # fitted in log p
from . import store
from .inverse_dynamics import PARAM_NAMES, Prepared, smooth_average, windows



def p_at(delta, p_hat, du, idx: tuple[int, ...]):
    """Natural parameters (5,) at the fit-coordinate step Δu = ``delta`` (k,) from the optimum
    ``p_hat``: log parameters p̂·e^Δu, linear ones p̂ + du·Δu (``idx``: the fitted parameters)."""
    is_log = np.array([PARAM_NAMES[i] in LOG_PARAMS for i in idx])
    ii = np.asarray(idx, dtype=np.int64)
    p_hat, du = jnp.asarray(p_hat), jnp.asarray(du)
    step = jnp.where(is_log, p_hat[ii] * jnp.expm1(delta), du[ii] * delta)
    return p_hat + step @ jnp.asarray(np.eye(5)[ii])


#: samples per window of the checks' linearisation (a log up to this long is linearised whole)
WINDOW = 65536

def _run(fn, name: str, static, *args):
    """``fn(*args)`` through its compiled program, lowered through the programs stored on disk
    (:func:`niasa_jax.engine.program_cache.call`): a process with a filled cache loads the checks'
    windowed programs instead of tracing and lowering them."""
    from niasa_jax.engine import program_cache

    return program_cache.call(fn, name, static, *args)


@jax.jit
def _dahl_starts(fric: jax.Array, branch_dx: jax.Array, reset: jax.Array | None = None):
    """The Dahl force at every branch start (B,) and its derivative in (σ, F_C) (B, 2)."""
    from .inverse_dynamics import branch_starts

    def starts(f):
        return branch_starts(Dahl(), Dahl.params(f[0], f[1]), branch_dx, reset=reset).force

    dz, z = jax.jacfwd(lambda f: (starts(f),) * 2, has_aux=True)(fric)
    return z, dz


@functools.partial(jax.jit, static_argnames=("idx",))
def _window(delta, p_hat, du, zs, dzs, disp, acc, vel, force, weight, ends, c_avg, idx):
    """One window's residuals r (W,), Jacobian ∂r/∂Δu (W, k) and Dahl force F_r (W,) at Δu =
    ``delta`` (the operations of :func:`identification.inverse_dynamics.residuals`): ``zs``, ``dzs``
    the start force of each halo sample's branch (W + 2,) and its derivative in (σ, F_C);
    ``disp`` (W + 2,) the displacements from those starts; ``ends`` marks the log's two end
    samples (no triangle average there)."""
    fric0 = p_hat[:2]

    def r_of(dl):
        pv = p_at(dl, p_hat, du, idx)
        f = pv[:2]
        fp = Dahl.params(f[0], f[1])
        z = zs + dzs @ (f - fric0)  # the start forces as functions of (σ, F_C), exact at the optimum with their derivatives
        fh = Dahl().update(fp, DahlState(force=z), disp, 1.0).force
        fr = jnp.where(ends, fh[1:-1], smooth_average(fh, c_avg)[1:-1])
        pred = pv[2] * acc + pv[3] * vel + fr + pv[4]
        return weight * (force - pred), fh[1:-1]

    J, (r, fr) = jax.jacfwd(lambda dl: (r_of(dl)[0], r_of(dl)), has_aux=True)(delta)
    return r, J, fr


@functools.lru_cache(maxsize=8)
def _window_program(idx: tuple[int, ...]):
    """:func:`_window` with the fitted parameters ``idx`` bound (a jitted function of the arrays alone)."""
    return jax.jit(functools.partial(_window, idx=idx))


def branches_used(branch: np.ndarray) -> int:
    """``np.max(branch, initial=0) + 1``, a window at a time (a disk-backed log's pages handed back:
    identification.store)."""
    return max((int(np.max(branch[a:b])) for a, b in store.spans(0, branch.shape[0])), default=0) + 1


class Window(NamedTuple):
    """One window of :class:`WindowPass`: rows ``a:b`` of the log."""

    a: int
    b: int
    r: np.ndarray  # residuals (b − a,) [N]
    J: np.ndarray  # ∂r/∂Δu (b − a, k)
    fr: np.ndarray  # Dahl friction force at the optimum (b − a,) [N]


class WindowPass:
    """The residuals, their Jacobian in Δu and the Dahl force at ``p`` of a prepared log, one window
    of ``window`` samples at a time (module docstring); iterate for :class:`Window` s.  ``fb``: the
    Dahl force at each branch start (B,) [N]."""

    def __init__(self, prep: Prepared, p: np.ndarray, du: np.ndarray, idx: list[int], window: int = WINDOW):
        tr = prep.traj
        self.prep, self.window, self.idx = prep, int(window), tuple(idx)
        self.n = int(tr.weight.shape[0])
        used = branches_used(tr.branch)  # the branches samples belong to (the rest is padding)
        # (device_put, not jnp.asarray: no copying program of its own to lower and load in every process)
        z, dz = _run(_dahl_starts, "moments_dahl_starts", None, jax.device_put(np.asarray(p[:2], np.float64)),
                     jax.device_put(np.asarray(tr.branch_dx)), _reset(tr))
        # copies of the branches samples belong to (a view would keep the padded device buffers alive)
        self.fb, self.dfb = np.array(np.asarray(z)[:used]), np.array(np.asarray(dz)[:used])
        del z, dz
        self.args = tuple(jax.device_put(x) for x in (np.zeros(len(idx)), np.asarray(p, np.float64), np.asarray(du, np.float64)))
        self.program = _window_program(self.idx)

    def __iter__(self) -> Iterator[Window]:
        tr, n, W = self.prep.traj, self.n, self.window
        for a, h, ic, w, ends in windows(n, W, tr.weight):
            b = min(a + W, n)
            br = tr.branch[h]
            r, J, fr = _run(self.program, "moments_window", self.idx, *self.args, self.fb[br], self.dfb[br], tr.disp[h],
                            tr.acceleration[ic], tr.velocity[ic], tr.force[ic], w, ends, tr.smooth_c)
            m = b - a
            yield Window(a, b, np.asarray(r)[:m], np.asarray(J)[:m], np.asarray(fr)[:m])


class Moments(NamedTuple):
    """Sums over a log of its residuals' Jacobian J (n, k), per move (the moves of ``uniq``, in order)."""

    uniq: np.ndarray  # the block (move) indices of the log, sorted (G,)
    Hg: np.ndarray  # J_gᵀJ_g (G, k, k)
    S: np.ndarray  # J_gᵀr_g (G, k)
    col_sq: np.ndarray  # Σ J² per column (k,) (not finite: a column the fit ran to the edge of floating point)

    @property
    def H(self) -> np.ndarray:
        return self.Hg.sum(axis=0)

    def zero_columns(self, blind: np.ndarray) -> Moments:
        """The moments of J with the columns ``blind`` set to 0."""
        keep = (~blind).astype(np.float64)
        Hg = np.where(np.outer(keep, keep)[None] > 0, self.Hg, 0.0)
        S = np.where(keep[None] > 0, self.S, 0.0)
        return self._replace(Hg=Hg, S=S, col_sq=np.where(keep > 0, self.col_sq, 0.0))


def runs(inv: np.ndarray):
    """``(g, start, stop)`` for each run of equal block positions in a window's ``inv`` (moves in
    time order: one run per move the window overlaps; any order stays correct, in more runs)."""
    if inv.size == 0:
        return []
    cuts = np.flatnonzero(inv[1:] != inv[:-1]) + 1
    starts, stops = np.r_[0, cuts], np.r_[cuts, inv.size]
    return zip(inv[starts].tolist(), starts.tolist(), stops.tolist())


def dot(a: np.ndarray, b: np.ndarray) -> float:
    """Σ a·b without BLAS (``np.sum`` of the products): a long log's block sums are many short dot
    products, and OpenBLAS spreads each over threads that wait on each other on a loaded host."""
    return float(np.sum(a * b))


def block_index(blocks: np.ndarray, a: int, b: int, uniq: np.ndarray) -> np.ndarray:
    """Rows ``a:b``' position in ``uniq`` (the sorted block indices)."""
    return np.searchsorted(uniq, blocks[a:b])


@jax.jit
def _starts_only(fric: jax.Array, branch_dx: jax.Array, reset: jax.Array | None = None) -> jax.Array:
    from .inverse_dynamics import branch_starts

    return branch_starts(Dahl(), Dahl.params(fric[0], fric[1]), branch_dx, reset=reset).force


def _reset(tr) -> jax.Array | None:
    """A trajectory's branch resets on the device (None: none, the programs as without them)."""
    return None if tr.branch_reset is None else jax.device_put(np.asarray(tr.branch_reset))


@jax.jit
def _window_ss(pv, zs, disp, acc, vel, force, weight, ends, c_avg):
    """Σ r² of one window (:func:`_window`'s residuals at the natural parameters ``pv`` (5,))."""
    fp = Dahl.params(pv[0], pv[1])
    fh = Dahl().update(fp, DahlState(force=zs), disp, 1.0).force
    fr = jnp.where(ends, fh[1:-1], smooth_average(fh, c_avg)[1:-1])
    r = weight * (force - (pv[2] * acc + pv[3] * vel + fr + pv[4]))
    return jnp.sum(r * r)


@jax.jit
def _window_friction(pv, zs, disp, ends, c_avg):
    """One window's triangle-averaged Dahl force N[F_r] (W,) at the natural parameters ``pv`` (5,): the
    friction part of :func:`_window_ss`."""
    fp = Dahl.params(pv[0], pv[1])
    fh = Dahl().update(fp, DahlState(force=zs), disp, 1.0).force
    return jnp.where(ends, fh[1:-1], smooth_average(fh, c_avg)[1:-1])


@jax.jit
def _window_ss_given(pv, fr, acc, vel, force, weight):
    """:func:`_window_ss` from the window's N[F_r] (:func:`_window_friction`): the same operations on
    the same numbers (equal bit for bit, tests/test_identify_cache.py)."""
    r = weight * (force - (pv[2] * acc + pv[3] * vel + fr + pv[4]))
    return jnp.sum(r * r)


def windowed_sum_of_squares(prep: Prepared, pv: np.ndarray, window: int = WINDOW, friction: dict | None = None) -> float:
    """Σ r² of :func:`identification.inverse_dynamics.residuals` at the natural parameters ``pv`` (5,),
    one window at a time (the friction state at each branch start from one scan over the branches).

    ``friction``: a dict a caller keeps across calls on one log whose σ and F_C repeat (the loss
    rises of m, b and the offset at the fitted σ, F_C): the windows' friction force at those (σ, F_C)
    is formed once and kept there (on the device, 8 B/sample; a log held on disk keeps none)."""
    tr = prep.traj
    n = int(tr.weight.shape[0])
    if friction is not None and not store.on_disk(n):
        return _sum_of_squares_given_friction(prep, np.asarray(pv, np.float64), window, friction)
    used = branches_used(tr.branch)
    z0 = np.array(np.asarray(_run(_starts_only, "moments_starts_only", None, jax.device_put(np.asarray(pv[:2], np.float64)),
                                  jax.device_put(np.asarray(tr.branch_dx)), _reset(tr)))[:used])
    pj = jax.device_put(np.asarray(pv, np.float64))
    total = 0.0
    for a, h, ic, w, ends in windows(n, window, tr.weight):
        total += float(_run(_window_ss, "moments_window_ss", None, pj, z0[tr.branch[h]], tr.disp[h], tr.acceleration[ic],
                            tr.velocity[ic], tr.force[ic], w, ends, tr.smooth_c))
    return total


def _sum_of_squares_given_friction(prep: Prepared, pv: np.ndarray, window: int, friction: dict) -> float:
    """:func:`windowed_sum_of_squares` with each window's friction force kept in ``friction`` under
    (σ, F_C, window) and read again by a later call at the same σ and F_C."""
    tr = prep.traj
    n = int(tr.weight.shape[0])
    key = (float(pv[0]), float(pv[1]), int(window))
    frs = friction.get(key)
    pj = jax.device_put(pv)
    if frs is None:
        used = branches_used(tr.branch)
        z0 = np.array(np.asarray(_run(_starts_only, "moments_starts_only", None, jax.device_put(np.asarray(pv[:2], np.float64)),
                                      jax.device_put(np.asarray(tr.branch_dx)), _reset(tr)))[:used])
        frs = [_run(_window_friction, "moments_window_friction", None, pj, z0[tr.branch[h]], tr.disp[h], ends, tr.smooth_c)
               for _, h, _, _, ends in windows(n, window, tr.weight)]
        friction[key] = frs
    total = 0.0
    for fr, (_, _, ic, w, _) in zip(frs, windows(n, window, tr.weight)):
        total += float(_run(_window_ss_given, "moments_window_ss_given", None, pj, fr, tr.acceleration[ic], tr.velocity[ic], tr.force[ic], w))
    return total


@jax.jit
def _window_prediction(pv, zs, disp, acc, vel, ends, c_avg):
    """One window's predicted force (:func:`identification.inverse_dynamics.predict_force`) and Dahl
    friction force at the natural parameters ``pv`` (5,)."""
    fp = Dahl.params(pv[0], pv[1])
    fh = Dahl().update(fp, DahlState(force=zs), disp, 1.0).force
    fr = jnp.where(ends, fh[1:-1], smooth_average(fh, c_avg)[1:-1])
    return pv[2] * acc + pv[3] * vel + fr + pv[4], fh[1:-1]


def windowed_prediction(prep: Prepared, pv: np.ndarray, window: int = WINDOW) -> tuple[np.ndarray, np.ndarray]:
    """The predicted force [N] and the Dahl friction force [N] at every sample at the natural
    parameters ``pv`` (5,), one window at a time into disk-backed columns for a long log
    (identification.store): the operations of ``predict_force`` and of the branch-wise Dahl force
    (``dahl_force_branches``: the fitted model's, from the refined branch starts), equal to them to
    rounding."""
    tr = prep.traj
    n = int(tr.weight.shape[0])
    used = branches_used(tr.branch)
    z0 = np.array(np.asarray(_run(_starts_only, "moments_starts_only", None, jax.device_put(np.asarray(pv[:2], np.float64)),
                                  jax.device_put(np.asarray(tr.branch_dx)), _reset(tr)))[:used])
    pj = jax.device_put(np.asarray(pv, np.float64))
    pred, fric = store.empty(n), store.empty(n)
    for a, h, ic, w, ends in windows(n, window, tr.weight):
        b = min(a + window, n)
        pw, fw = _run(_window_prediction, "moments_window_prediction", None, pj, z0[tr.branch[h]], tr.disp[h], tr.acceleration[ic],
                      tr.velocity[ic], ends, tr.smooth_c)
        pred[a:b], fric[a:b] = np.asarray(pw)[:b - a], np.asarray(fw)[:b - a]
    return pred, fric
