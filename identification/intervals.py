r"""95 % intervals of fitted parameters whose residuals are correlated in time.

The residuals of a closed-loop, filtered log are strongly autocorrelated (filtered derivatives, the
controller's reaction to its own noise) and carry model-approximation error that repeats move by
move.  Four methods, compared by their measured coverage on the independent simulator's logs
(``benchmarks/identify_coverage.py``, ``docs/identification.md``):

* ``"jackknife"`` (default of :func:`identification.identify`): leave-one-move-out, linearised
  (:func:`jackknife_cov`); wider than the sandwich when one move carries much of the information.
* ``"sandwich"``: the cluster-robust ("sandwich") covariance with the log's **moves as
  clusters**, in the fit coordinates $u$ (log p for σ, F_C, m; p/ref for b and the offset):

  $$\operatorname{Cov}(u) = \frac{G}{G-1}\,H^{-1}\Big(\sum_g s_g s_g^\top\Big)H^{-1},\qquad
  H = J^\top J,\quad s_g = J_g^\top r_g,$$

  with $J = \partial r/\partial u$ and $G$ moves; the half-width is $t_{G-1,\,0.975}$ standard
  errors.  Whatever the correlation inside a move, the per-move scores $s_g$ are nearly
  independent (each move ends in a dwell), so no correlation length has to be guessed.
* ``"bootstrap"``: a block bootstrap over the same moves: each replicate draws G moves with
  replacement and refits by Gauss–Newton from the optimum (vmapped over replicates); percentile
  interval.  Slower; it also sees the model's curvature.  A log linearised window by window forms
  each replicate's normal equations from per-move sums instead of an (n_rep, n) weight matrix
  (:func:`identification.report.bootstrap_deltas_windowed`; the same draws, :func:`bootstrap_counts`).
* ``"gauss_newton"`` (the former method): $\kappa s^2 H^{-1}$ with $\kappa = 1 + 2\sum\rho_\ell$ the
  residual autocorrelation factor.  It assumes one stationary correlation, which closed-loop logs
  do not have; its coverage is measured, not chosen.

Moves are found from the commanded position (a move starts where the command starts to change
after a rest) or, without a command, from the low-passed velocity; a log with fewer than
``MIN_BLOCKS`` moves (EMPS: continuous motion) is cut into ``FALLBACK_BLOCKS`` equal blocks.
"""

from __future__ import annotations

import math

import numpy as np

from . import store

INTERVAL_METHODS = ("sandwich", "jackknife", "bootstrap", "gauss_newton")
MIN_BLOCKS = 8
FALLBACK_BLOCKS = 20
Z975 = 1.959963984540054


def t_quantile_975(dof: float) -> float:
    """Two-sided 95 % quantile of Student's t with ``dof`` degrees of freedom: the root of
    P(|T| > t) = I_{ν/(ν+t²)}(ν/2, 1/2) = 0.05, by bisection (tested against scipy)."""
    if not math.isfinite(dof) or dof > 1e7:
        return Z975
    v = float(max(dof, 1.0))
    lo, hi = Z975, 20.0
    while betainc(v / 2.0, 0.5, v / (v + hi * hi)) > 0.05:
        hi *= 2.0
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        if betainc(v / 2.0, 0.5, v / (v + mid * mid)) > 0.05:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def betainc(a: float, b: float, x: float) -> float:
    """Regularised incomplete beta function I_x(a, b) (Lentz's continued fraction; tested
    against scipy)."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    lbeta = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b)
    front = math.exp(lbeta + a * math.log(x) + b * math.log1p(-x))
    if x > (a + 1.0) / (a + b + 2.0):
        return 1.0 - betainc(b, a, 1.0 - x)
    tiny = 1e-300
    f, c, d = 1.0, 1.0, 0.0
    for i in range(400):
        m = i // 2
        if i == 0:
            num = 1.0
        elif i % 2 == 0:
            num = m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m))
        else:
            num = -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1))
        d = 1.0 + num * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + num / (c if abs(c) > tiny else tiny)
        f *= c * d
        if abs(1.0 - c * d) < 1e-14:
            break
    return front * (f - 1.0) / a


def f_sf(x: float, d1: float, d2: float) -> float:
    """Survival function of the F(d1, d2) distribution at x."""
    if x <= 0:
        return 1.0
    return betainc(d2 / 2.0, d1 / 2.0, d2 / (d2 + d1 * x))


def move_blocks(n: int, weight: np.ndarray, *, command: np.ndarray | None = None, velocity: np.ndarray | None = None,
                sample_rate_hz: float = 1.0, min_rest_s: float = 0.01) -> np.ndarray:
    """Block index (int, shape (n,)) of every sample: one block per move and the rest after it.

    A move starts where the command (or, without one, |velocity| above 5 % of its maximum) starts
    to change after at least ``min_rest_s`` at rest; samples before the first move join it.  With
    fewer than ``MIN_BLOCKS`` moves holding used samples, ``FALLBACK_BLOCKS`` equal blocks of used
    samples instead.
    """
    rest = max(1, int(round(min_rest_s * sample_rate_hz)))
    starts = _move_starts(n, command, velocity, rest)
    blocks = None
    if starts is not None:
        b = store.zeros(n, np.int32)  # int32: a prepared log holds one block index per sample
        b[starts[1:]] = 1
        if store.on_disk(n):  # np.cumsum in place, a window at a time (integers: the same indices)
            carry = 0
            for a, e in store.spans(0, n):
                np.cumsum(b[a:e], out=b[a:e])
                b[a:e] += carry
                carry = int(b[e - 1])
            blocks = b
        else:
            blocks = np.cumsum(b, dtype=np.int32)
        if distinct_used(blocks, weight) < MIN_BLOCKS:
            blocks = None
    if blocks is None:
        used = np.cumsum(weight > 0)
        total = max(int(used[-1]), 1) if n else 1
        blocks = np.minimum((used * FALLBACK_BLOCKS) // (total + 1), FALLBACK_BLOCKS - 1).astype(np.int32)
    return blocks


def _move_starts(n: int, command: np.ndarray | None, velocity: np.ndarray | None, rest: int) -> np.ndarray | None:
    """The samples where :func:`move_blocks`' moves start (None: nothing moves): the moving samples
    (the command changed since the sample before, or |velocity| above 5 % of its maximum) more
    than ``rest`` samples after the moving sample before them, and the first moving sample; a
    window at a time (no mask or index array of the log's length)."""
    step = store.WINDOW
    if command is not None and _extent(command) > 0:
        def moving(a: int, e: int) -> np.ndarray:  # [False, diff(command) != 0] of samples a … e−1
            m = np.zeros(e - a, bool)
            lo = max(a, 1)
            m[lo - a:] = command[lo:e] != command[lo - 1:e - 1]
            return m
    elif velocity is not None and _any(velocity):
        vmax = max(float(np.max(np.abs(velocity[a:e]))) for a, e in store.spans(0, n, step))
        def moving(a: int, e: int) -> np.ndarray:
            return np.abs(velocity[a:e]) > 0.05 * vmax
    else:
        return None
    starts, last = [], None
    for a, e in store.spans(0, n, step):
        idx = a + np.nonzero(moving(a, e))[0]
        if not idx.size:
            continue
        prev = np.concatenate([[idx[0] if last is None else last], idx[:-1]])
        keep = idx - prev > rest
        if last is None:
            keep[0] = True
        starts.append(idx[keep])
        last = int(idx[-1])
    return np.concatenate(starts) if starts else None


def _extent(a: np.ndarray) -> float:
    """``np.ptp(a)``, a window at a time (max and min: the same value)."""
    hi = max(float(np.max(a[s:e])) for s, e in store.spans(0, a.shape[0]))
    lo = min(float(np.min(a[s:e])) for s, e in store.spans(0, a.shape[0]))
    return hi - lo


def _any(a: np.ndarray) -> bool:
    return any(bool(np.any(a[s:e])) for s, e in store.spans(0, a.shape[0]))


def distinct_used(blocks: np.ndarray, weight: np.ndarray, step: int = 1 << 16) -> int:
    """``np.unique(blocks[weight > 0]).size``, a block of samples at a time (the distinct values of
    each block, then of those: the same count without a compressed, sorted copy of the log)."""
    if blocks.size <= step:
        return int(np.unique(blocks[weight > 0]).size)
    parts = [np.unique(blocks[a:e][weight[a:e] > 0]) for a, e in store.spans(0, blocks.size, step)]
    return int(np.unique(np.concatenate(parts)).size)


def block_scores(J: np.ndarray, r: np.ndarray, blocks: np.ndarray) -> np.ndarray:
    """Per-block scores $s_g = J_g^\\top r_g$, shape (G, k), over the blocks that hold residuals."""
    _, inv = np.unique(blocks, return_inverse=True)
    S = _block_scores(inv, J, r)
    return S[np.any(S != 0, axis=1)]


def _block_scores(inv: np.ndarray, J: np.ndarray, r: np.ndarray) -> np.ndarray:
    """:func:`_block_sums` of ``J * r[:, None]`` (G, k), a column at a time (the same products and
    sums, so the same bits, without that (n, k) array)."""
    G = int(inv.max()) + 1 if inv.size else 0
    k = J.shape[1]
    out = np.empty((G, k))
    for j in range(k):
        out[:, j] = np.bincount(inv, weights=J[:, j] * r, minlength=G)
    return out


def _block_sums(inv: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Per-block column sums of ``X`` (n, ...) over the block index ``inv`` (n,): shape (G, ...).

    ``np.bincount`` adds each column in sample order from 0, as ``np.add.at`` does (so the same
    bits), ~50× faster on 1,000,000 samples."""
    G = int(inv.max()) + 1 if inv.size else 0
    flat = X.reshape(X.shape[0], -1)
    out = np.stack([np.bincount(inv, weights=flat[:, j], minlength=G) for j in range(flat.shape[1])], axis=1) if flat.shape[1] else np.zeros((G, 0))
    return out.reshape((G,) + X.shape[1:])


def sandwich_cov(J: np.ndarray, r: np.ndarray, blocks: np.ndarray) -> tuple[np.ndarray, int]:
    """Cluster-robust covariance of u (k, k) and its degrees of freedom G − 1 (module docstring)."""
    H_inv = np.linalg.pinv(J.T @ J, rcond=1e-12, hermitian=True)
    S = block_scores(J, r, blocks)
    G = S.shape[0]
    meat = S.T @ S * (G / max(G - 1, 1))
    return H_inv @ meat @ H_inv, max(G - 1, 1)


def jackknife_cov(J: np.ndarray, r: np.ndarray, blocks: np.ndarray) -> tuple[np.ndarray, int]:
    """Leave-one-move-out (linearised jackknife, "CR3") covariance of u and G − 1 dof:
    $\\frac{G-1}{G}\\sum_g \\delta_g\\delta_g^\\top$, $\\delta_g = (H - H_g)^{-1}s_g$ the Gauss–Newton change
    of u when move g is left out.  A move that carries much of the information (large $H_g$)
    widens the interval more than in the plain sandwich, which is anti-conservative with few
    clusters."""
    _, inv = np.unique(blocks, return_inverse=True)
    return jackknife_cov_moments(_block_gram(inv, J), _block_scores(inv, J, r))


def sandwich_cov_moments(H: np.ndarray, S: np.ndarray) -> tuple[np.ndarray, int]:
    """:func:`sandwich_cov` from the moments of J: JᵀJ ``H`` (k, k) and the per-block scores ``S``
    (G, k; blocks without residuals have zero scores and drop out)."""
    H_inv = np.linalg.pinv(H, rcond=1e-12, hermitian=True)
    S = S[np.any(S != 0, axis=1)]
    G = S.shape[0]
    meat = S.T @ S * (G / max(G - 1, 1))
    return H_inv @ meat @ H_inv, max(G - 1, 1)


def jackknife_cov_moments(Hg: np.ndarray, S: np.ndarray) -> tuple[np.ndarray, int]:
    """:func:`jackknife_cov` from the per-block moments of J: J_gᵀJ_g ``Hg`` (G, k, k) and the scores ``S`` (G, k)."""
    k = S.shape[1]
    keep = np.any(S != 0, axis=1)
    Hg, S = Hg[keep], S[keep]
    H = Hg.sum(axis=0)
    G = S.shape[0]
    d = np.stack([np.linalg.lstsq(H - Hg[g], S[g], rcond=1e-12)[0] for g in range(G)]) if G else np.zeros((0, k))
    d = d - d.mean(axis=0)
    return (G - 1) / max(G, 1) * d.T @ d, max(G - 1, 1)


def _block_gram(inv: np.ndarray, J: np.ndarray) -> np.ndarray:
    """Per-block $J_g^\\top J_g$ (G, k, k), the same sums as :func:`_block_sums` of ``J[:, :, None] *
    J[:, None, :]`` (bit for bit: the products commute exactly) without that (n, k, k) array (200 MB
    at 1,000,000 samples): one column pair at a time, the upper triangle mirrored."""
    G = int(inv.max()) + 1 if inv.size else 0
    k = J.shape[1]
    out = np.empty((G, k, k))
    for a in range(k):
        for b in range(a, k):
            out[:, a, b] = out[:, b, a] = np.bincount(inv, weights=J[:, a] * J[:, b], minlength=G)
    return out


def autocorrelation_factor(r: np.ndarray, threshold: float = 0.05) -> float:
    """κ = 1 + 2 Σ ρ_ℓ over the initial run of lags with ρ_ℓ > ``threshold`` (≥ 1)."""
    r = np.asarray(r, np.float64)
    r = r - r.mean()
    n = r.size
    if n < 4 or not np.any(r):
        return 1.0
    m = 1 << int(math.ceil(math.log2(2 * n)))
    # each log-length buffer dropped once used (memory: the transforms are ~3.4x the residuals each,
    # and three of them were alive at once); the same operations
    f = np.fft.rfft(r, m)
    del r
    power = f * np.conj(f)
    del f
    ac = np.fft.irfft(power, m)[: n // 2]
    del power
    rho = ac / ac[0]
    below = np.nonzero(rho[1:] <= threshold)[0]
    k = int(below[0]) if below.size else rho.size - 1
    return float(max(1.0, 1.0 + 2.0 * rho[1 : 1 + k].sum()))


#: samples per block of :func:`autocorrelation_factor_blocked`
ACF_BLOCK = 65536


def autocorrelation_factor_blocked(r: np.ndarray, threshold: float = 0.05, block: int = ACF_BLOCK, max_lag: int = 256) -> float:
    """:func:`autocorrelation_factor` of a long series without its transform: the autocovariance at
    lags 0 … L summed over blocks of ``block`` samples (each block's products with the L samples
    after it, one transform of ``block`` + L each), L doubled from ``max_lag`` until ρ falls to
    ``threshold`` within it (at most n/2, as the one transform); the mean removed block by block.
    The same κ to rounding (the sums are in another order)."""
    r = np.asarray(r, np.float64)
    n = r.size
    if n <= block:
        return autocorrelation_factor(r, threshold)
    mean = float(np.sum(r)) / n
    if not np.any(r):
        return 1.0
    L = min(max_lag, n // 2)
    while True:
        m = 1 << int(math.ceil(math.log2(block + L + 1)))
        ac = np.zeros(L + 1)
        for a in range(0, n, block):
            x = r[a:a + block] - mean
            y = r[a:a + block + L] - mean
            # Σ_i x_i y_{i+ℓ}, ℓ = 0 … L: the cross-correlation of the block with it and the L samples after it
            fx, fy = np.fft.rfft(x, m), np.fft.rfft(y, m)
            ac += np.fft.irfft(np.conj(fx) * fy, m)[:L + 1]
        if ac[0] <= 0:
            return 1.0
        rho = ac / ac[0]
        below = np.nonzero(rho[1:] <= threshold)[0]
        if below.size or L >= n // 2 - 1:
            k = int(below[0]) if below.size else rho.size - 1
            return float(max(1.0, 1.0 + 2.0 * rho[1:1 + k].sum()))
        L = min(2 * L, n // 2 - 1)


def gauss_newton_cov_moments(H: np.ndarray, r: np.ndarray, weight: np.ndarray) -> tuple[np.ndarray, float]:
    """:func:`gauss_newton_cov` from JᵀJ ``H`` (a long log's columns a window at a time)."""
    N = store.total(weight)
    k = H.shape[0]
    s2 = float(r @ r) / max(N - k, 1.0)
    kappa = autocorrelation_factor_blocked(store.used(r, weight))
    return kappa * s2 * np.linalg.pinv(H, rcond=1e-12, hermitian=True), kappa


def gauss_newton_cov(J: np.ndarray, r: np.ndarray, weight: np.ndarray) -> tuple[np.ndarray, float]:
    """κ s² (JᵀJ)⁻¹ (the former method) and κ."""
    N = float(weight.sum())
    k = J.shape[1]
    s2 = float(r @ r) / max(N - k, 1.0)
    kappa = autocorrelation_factor(r[weight > 0])
    return kappa * s2 * np.linalg.pinv(J.T @ J, rcond=1e-12, hermitian=True), kappa


def bootstrap_counts(G: int, n_rep: int, seed: int = 0) -> np.ndarray:
    """(n_rep, G) draws of a block bootstrap over G blocks: how often each replicate drew each block
    (G draws with replacement per replicate, in the order of the sorted block indices)."""
    rng = np.random.default_rng(seed)
    return np.stack([np.bincount(rng.integers(0, G, G), minlength=G) for _ in range(n_rep)])


def bootstrap_weights(blocks: np.ndarray, n_rep: int, seed: int = 0) -> np.ndarray:
    """(n_rep, n) sample weights of a block bootstrap: each replicate draws the G blocks with
    replacement; a sample's weight is how often its block was drawn (:func:`bootstrap_counts`)."""
    uniq, inv = np.unique(blocks, return_inverse=True)
    return bootstrap_counts(uniq.size, n_rep, seed)[:, inv].astype(np.float64)
