r"""Model error said out loud: does the force residual still follow the friction state?

A correct friction model leaves residuals (noise, quantisation, filter error) that no function of
the friction state can predict beyond what the fitted parameters already absorbed.  A wrong one
(Maxwell-slip, LuGre, a Dahl curve of another shape) leaves structure along the hysteresis curve
or over the velocity.  The check regresses the residuals $r$ on feature columns $Z$ with the
model's own tangent space $J$ partialled out:

$$\tilde Z = Z - J (J^\top J)^{-1} J^\top Z,\qquad \hat\beta = (\tilde Z^\top\tilde Z)^{-1}\tilde Z^\top r.$$

Features, per sample of a monotone branch that started at force $F_b$ (in units of the branch's
distance to saturation $y_b = 1 - sF_b/F_C$) and has moved $\xi = \sigma|x - x_b|/F_C$ since,
$y = y_b e^{-\xi}$ the distance to saturation now:

* the pre-rolling state (``STATE_FEATURES`` columns):
  $z_0 = \partial F/\partial i$ at $i = 1$ of Dahl's shape factor, $-sF_C\,y\,\xi(\xi/2 - \ln y_b)$
  (the score of the one-parameter family ``dahl_shape``), and $z_j = sF_C\,y_b\,\phi_j(\xi)$, hat
  functions $\phi_j$ on knots ``KNOTS`` (a free virgin curve);
* the velocity: $\dot x\,y$ (a bristle damping, LuGre's $\sigma_1\dot z$ while pre-rolling) and
  $\operatorname{sign}(\dot x)\,F_C\,(1 - \min(y, 1))\,\psi_k(\ln|\dot x|)$, hat functions $\psi_k$ on
  ``VELOCITY_KNOTS`` knots spanning the 5–95 % quantiles of the log's speeds (a sliding friction
  level that depends on the speed: Stribeck).

Three verdicts, any of which marks σ **not identified** (``model_error``):

* **The misfit dominates** (in-sample, pre-rolling features): they explain more than
  ``MISFIT_FRACTION`` (half) of the residual sum of squares and the linearised shift of log σ they
  would cause, $\Delta u = (J^\top J)^{-1}J^\top Z\hat\beta$ (the joint fit's coordinates minus the
  model's, for residuals $r$ at the model's optimum), exceeds both σ's interval half-width
  and ``SIGMA_SHIFT_REL``.  Under a correct model the features explain about
  (features)/(effective samples); on noise-free logs the derivative filter's error follows the
  state too (up to ~45 % measured), which is why the shift must also matter.
* **The misfit is large on moves it was not fitted to** (all features, leave-one-move-out): with
  $\hat\beta_{-g}$ fitted without move $g$, the residual sum of squares that the features remove
  from the held-out move, $d_g = \lVert r_g\rVert^2 - \lVert r_g - \tilde Z_g\hat\beta_{-g}\rVert^2$,
  summed over moves, gives the structured force's rms $\sqrt{\max(\sum_g d_g, 0)/N}$.  Noise cannot
  make it large (fitted to other moves, features that follow noise *raise* the held-out error), so
  it needs no significance level; the check fires when it exceeds ``MISFIT_FORCE_REL`` (1 %) of
  $\hat F_C$.  Measured (``benchmarks/identify_model_check.py``): at most 0.54 % on Dahl logs of
  the independent simulator (µm moves and settle-and-dwell, with and without noise, an unlogged
  disturbance), at least 2.56 % on its Dahl-shape i = 2, LuGre and Maxwell-slip logs, both move
  schedules (before the drive-cutoff choice 2.65 %); on fresh seeds the threshold was not chosen on (``--first-seed 6``, before it) 0.47 % and 2.79 %.  This is the verdict with power on µm-move logs, where the residual is mostly noise
  and the in-sample fraction stays below a half.
* **A missing effect would move σ** (the shift verdict, :func:`shift_tests`, :func:`shift_verdict`):
  an effect whose force is below the 1 % thresholds can still bias σ beyond its target.  For each
  group of :data:`SHIFT_GROUPS` (the bristle damping $\dot x\,y$; the pre-rolling state columns
  with a pre-rolling inertia $\ddot x\,y$, :func:`inertia_rows`) the shift of log σ it implies,
  $\Delta u_\sigma$, net of the derivative filter's own shift on a correct-model copy of the log
  (the filter null, :func:`null_residual`), is tested against the log's leave-one-move-out jackknife
  standard error (Student t, G − 1 degrees of freedom: one linear combination, so 8 moves suffice);
  σ is not identified when p < ``SHIFT_ALPHA`` and $|\Delta u_\sigma|$ exceeds both ``SIGMA_SHIFT_REL``
  and the derivative filter's part of σ's interval half-width $h_a$ (1.96 × σ's
  ``diagnostics.approximation_u``, as identify's interval adds it; for a check built by hand
  $\sqrt{h^2 - h_s^2}$, :func:`approximation_half_width`, $h_s$ the moves' jackknife half-width of
  log σ, ``sigma_statistical_half_width``).  Not the whole
  half-width: the noise is what the t-test counts (the shift's own jackknife), the filter's error is
  not (deterministic, it follows the state: noise-free correct-model logs give t up to 7 at shifts
  of 0.1 %) and $h_a$, the fits at other cutoffs, is its measure.  Measured
  (``benchmarks/identify_fit_check.py``, docs/identification.md "The shift verdict"): seed 2's
  compliant drive seen from the motor had a shift of +3.2 % against a half-width of 4.0 % that is
  all statistical, σ +4.2 % off (the whole half-width let it through); the stiff coverage logs of
  ``benchmarks/identify_model_check.py --first-seed 6`` have shifts of 2.0–2.1 % against an $h_a$
  of 3.0 %, σ within 0.4 %.

The in-sample cluster-robust Wald statistic (moves as clusters, $F(p, G-p)$) is reported too; with
~20 moves and 6 features it has little power and decides nothing.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from . import store
from .intervals import f_sf

KNOTS = (0.0, 0.5, 1.0, 2.0, 3.5, 6.0)
STATE_FEATURES = len(KNOTS)  # z_0 and one hat per knot after the first
VELOCITY_KNOTS = 4
MISFIT_FRACTION = 0.5
SIGMA_SHIFT_REL = 0.01
MISFIT_FORCE_REL = 0.01
#: the shift verdict (module docstring): each of its two column groups refuses when the jackknife
#: t-test of σ's implied shift has a two-sided p-value below this (0.5 %: 1 % for the pair,
#: Bonferroni) and the shift exceeds ``SIGMA_SHIFT_REL`` (the accuracy target) and the derivative
#: filter's part of σ's interval half-width; chosen by measurement (``benchmarks/identify_fit_check.py``)
SHIFT_ALPHA = 0.005
#: the shift verdict's column groups, as indices of :func:`shift_columns` (the features and the
#: pre-rolling inertia column after them), with what a shift along each points to
SHIFT_GROUPS = {
    "damping": ((STATE_FEATURES,), "the bristle damping x'*y: a pre-sliding damping (LuGre sigma_1) or a compliant transmission?"),
    "prerolling_inertia": (tuple(range(STATE_FEATURES)) + (STATE_FEATURES + 1 + VELOCITY_KNOTS,),
                           "the pre-rolling curve and a pre-rolling inertia x''*y: a compliant transmission "
                           "(the encoder on the motor)?"),
}


@jax.jit
def _dahl_force_and_starts(sigma, f_c, branch_dx, branch, disp, reset=None):
    """Dahl force at every sample and at every branch start (one compiled program for any log of
    these shapes; eager scans would compile anew on each call)."""
    from niasa_jax.models.friction import Dahl

    from .inverse_dynamics import branch_starts, friction_branches

    fp = Dahl.params(sigma, f_c)
    return (friction_branches(Dahl(), fp, branch_dx, branch, disp, reset=reset),
            Dahl().force(fp, branch_starts(Dahl(), fp, branch_dx, reset=reset)))


#: rows of :func:`features` formed at a time
FEATURE_ROWS = 65536


def features(prep, sigma: float, f_c: float) -> np.ndarray:
    """Feature columns Z (n, ``STATE_FEATURES`` + 1 + ``VELOCITY_KNOTS``) of the Dahl pre-rolling state
    and of the velocity (module docstring); zero where the sample has no weight.

    Formed :data:`FEATURE_ROWS` rows at a time into Z (each element by the same operations as the
    whole-array expressions, so the same bits): the intermediates (state, displacement, hats) are
    one block's, not the log's columns again."""
    tr = prep.traj
    fr, fb = _dahl_force_and_starts(jnp.asarray(sigma), jnp.asarray(f_c), jax.device_put(np.asarray(tr.branch_dx)),
                                    jax.device_put(np.asarray(tr.branch)), jax.device_put(np.asarray(tr.disp)),
                                    None if tr.branch_reset is None else jax.device_put(np.asarray(tr.branch_reset)))
    fr, fb = np.asarray(fr), np.asarray(fb)
    setup = feature_setup(prep)
    n = fr.size
    Z = np.zeros((n, feature_count()))
    for a in range(0, n, FEATURE_ROWS):
        b = min(a + FEATURE_ROWS, n)
        feature_rows(prep, a, b, fr[a:b], fb, sigma, f_c, setup, Z[a:b])
    return Z


def feature_count() -> int:
    """Columns of :func:`features`."""
    return STATE_FEATURES + 1 + VELOCITY_KNOTS


def feature_setup(prep) -> tuple[float, np.ndarray | None]:
    """What :func:`features` reads from the whole log: the largest |velocity| and the log-speed knots
    of the Stribeck columns (None: no spread of speeds)."""
    tr = prep.traj
    v_all = np.asarray(tr.velocity, np.float64)
    if store.on_disk(v_all.shape[0]):  # a disk-backed log (identification.store): a window at a time, the same values
        vmax = max(max(float(np.max(np.abs(v_all[a:b]))) for a, b in store.spans(0, v_all.shape[0])), 1e-300)
        speed = store.compress(lambda a, b: np.abs(v_all[a:b][(tr.weight[a:b] > 0) & (v_all[a:b] != 0)]), v_all.shape[0])
        lo, hi = np.quantile(speed, [0.05, 0.95], overwrite_input=True) if speed.size else (0.0, 0.0)
        store.release()
        del speed
        lk = np.linspace(math.log(lo), math.log(hi), VELOCITY_KNOTS) if lo > 0 and hi > 1.01 * lo else None
        return vmax, lk
    vmax = max(float(np.max(np.abs(v_all))), 1e-300)
    speed = np.abs(v_all[(tr.weight > 0) & (v_all != 0)])
    lo, hi = np.quantile(speed, [0.05, 0.95]) if speed.size else (0.0, 0.0)
    del speed
    lk = np.linspace(math.log(lo), math.log(hi), VELOCITY_KNOTS) if lo > 0 and hi > 1.01 * lo else None
    # else no spread of speeds: no Stribeck columns (zero columns are dropped by the check)
    return vmax, lk


def feature_rows(prep, a: int, b: int, fr: np.ndarray, fb: np.ndarray, sigma: float, f_c: float, setup, Zb: np.ndarray) -> None:
    """Rows ``a:b`` of :func:`features` into ``Zb`` (zeros, (b − a, columns)), from the Dahl force at
    those samples ``fr`` and at every branch start ``fb``."""
    tr = prep.traj
    vmax, lk = setup
    k = np.asarray(KNOTS)
    disp = np.asarray(tr.disp[a:b])
    s = np.sign(disp)  # the branch's direction (samples with disp = 0 have all state features 0)
    yb = np.clip(1.0 - s * fb[tr.branch[a:b]] / f_c, 1e-12, 2.0)
    xi = sigma * np.abs(disp) / f_c
    y = np.clip(1.0 - s * fr / f_c, 0.0, 2.0)
    w = np.asarray(tr.weight[a:b])
    Zb[:, 0] = -s * f_c * y * xi * (0.5 * xi - np.log(yb)) * w
    for j in range(1, k.size):
        Zb[:, j] = s * f_c * yb * _hat(xi, k, j) * w
    v = np.asarray(tr.velocity[a:b], np.float64)
    Zb[:, k.size] = v * y * f_c / vmax * w  # bristle damping (scale: columns are normalised)
    if lk is not None:
        sliding = 1.0 - np.minimum(y, 1.0)
        lv = np.log(np.maximum(np.abs(v), 1e-300))
        for j in range(VELOCITY_KNOTS):
            Zb[:, k.size + 1 + j] = np.sign(v) * f_c * sliding * _hat(lv, lk, j) * w


def inertia_scale(prep) -> float:
    """The largest |acceleration| of the log (the scale of :func:`inertia_rows`' column)."""
    return max(float(np.max(np.abs(np.asarray(prep.traj.acceleration, np.float64)), initial=0.0)), 1e-300)


def inertia_rows(prep, a: int, b: int, fr: np.ndarray, f_c: float, amax: float) -> np.ndarray:
    r"""Rows ``a:b`` of the pre-rolling inertia column $\ddot x\,y$ (scaled by $F_C/\max|\ddot x|$; zero
    where the sample has no weight), from the Dahl force at those samples ``fr``: a mass that
    the force sees in pre-rolling but not in sliding.  A compliant transmission with the encoder
    on the motor puts one there: the spring's extension $\delta = (F + m_L\ddot x_L)/k$ makes the
    load's inertia $-m_L\ddot\delta \approx -(m_L/k)\,\partial F/\partial x\,\ddot x$, and $\partial F/\partial x
    = \sigma y$ on a Dahl branch."""
    tr = prep.traj
    s = np.sign(np.asarray(tr.disp[a:b]))
    y = np.clip(1.0 - s * fr / f_c, 0.0, 2.0)
    return np.asarray(tr.acceleration[a:b], np.float64) * y * f_c / amax * np.asarray(tr.weight[a:b])


def inertia_feature(prep, sigma: float, f_c: float) -> np.ndarray:
    """:func:`inertia_rows` over the whole log (n,)."""
    tr = prep.traj
    fr, _ = _dahl_force_and_starts(jnp.asarray(sigma), jnp.asarray(f_c), jax.device_put(np.asarray(tr.branch_dx)),
                                   jax.device_put(np.asarray(tr.branch)), jax.device_put(np.asarray(tr.disp)),
                                   None if tr.branch_reset is None else jax.device_put(np.asarray(tr.branch_reset)))
    return inertia_rows(prep, 0, int(tr.weight.shape[0]), np.asarray(fr), f_c, inertia_scale(prep))


def shift_columns() -> int:
    """Columns of the shift verdict: :func:`features` and the pre-rolling inertia column after them."""
    return feature_count() + 1


def _hat(x: np.ndarray, knots: np.ndarray, j: int) -> np.ndarray:
    """Hat function of knot ``j`` (1 at the knot, 0 at its neighbours); the first stays 1 below its
    knot, the last stays 1 above it."""
    up = np.clip((x - knots[j - 1]) / (knots[j] - knots[j - 1]), 0.0, 1.0) if j > 0 else np.ones_like(x)
    down = np.clip((knots[j + 1] - x) / (knots[j + 1] - knots[j]), 0.0, 1.0) if j + 1 < knots.size else np.ones_like(x)
    return np.minimum(up, down)


def _block_parts(blocks: np.ndarray) -> list:
    """The rows of each block, in block order: contiguous slices (no copies) when the moves are in
    time order, else index arrays."""
    if np.all(blocks[1:] >= blocks[:-1]):  # moves in time order: contiguous slices, no copies
        cuts = np.flatnonzero(np.diff(blocks)) + 1
        return [slice(a, b) for a, b in zip(np.r_[0, cuts], np.r_[cuts, blocks.size])]
    order = np.argsort(blocks, kind="stable")
    return np.split(order, np.flatnonzero(np.diff(blocks[order])) + 1)


#: rows per block of :func:`tall_matmul`
MATMUL_ROWS = 4096


def tall_matmul(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``A @ B`` for a tall ``A`` (n, k) and a small ``B`` (k, m), in blocks of
    :data:`MATMUL_ROWS` rows: the same products and sums per row as one call (equal bit for bit),
    but each block is small enough that OpenBLAS runs it on one thread — one (10⁶ × 5) @ (5 × 11)
    call it spreads over threads took 0.5–0.7 s on a loaded 2-core host, 10× the blocks' time."""
    A, B = np.asarray(A), np.asarray(B)
    out = np.empty((A.shape[0], B.shape[1]), np.result_type(A, B))
    for a in range(0, A.shape[0], MATMUL_ROWS):
        np.matmul(A[a:a + MATMUL_ROWS], B, out=out[a:a + MATMUL_ROWS])
    return out


def _block_moments(Zt: np.ndarray, r: np.ndarray, blocks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per block g holding used samples: Zt_gᵀZt_g (G, p, p) and Zt_gᵀr_g (G, p)."""
    A, c = [], []
    for rows in _block_parts(blocks):
        Zg, rg = Zt[rows], r[rows]
        cg = Zg.T @ rg
        if not np.any(rg) and not np.any(Zg):
            continue  # a block without used samples
        A.append(Zg.T @ Zg)
        c.append(cg)
    p, G = Zt.shape[1], len(A)  # p may be 0 (no feature column left beyond the tangent space): no -1 in the shapes
    return (np.asarray(A).reshape(G, p, p), np.asarray(c).reshape(G, p))


def _partialled_moments(J: np.ndarray, Hinv: np.ndarray, Z: np.ndarray, r: np.ndarray, parts: list, e: np.ndarray | None = None):
    """Z with the tangent space J partialled out, Z̃ = Z − J M (M = H⁻¹JᵀZ), block by block (one
    block's Z̃ held at a time, not the log's (n, q) copies of it):
    the moments (Z̃_gᵀZ̃_g, Z̃_gᵀr_g) of the kept columns scaled to unit norm over the blocks holding
    used samples, the column scales, the kept mask and M; given a second residual ``e`` (n,), the
    moments (Z̃_gᵀe_g) of it too, as a third member of the moments (else None)."""
    M = Hinv @ (J.T @ Z)
    q = Z.shape[1]
    ss = np.zeros(q)
    A, c, ce, nz_r, nz_z = [], [], [], [], []
    for rows in parts:
        Zg = Z[rows] - J[rows] @ M
        rg = r[rows]
        ss += np.sum(Zg * Zg, axis=0)
        A.append(Zg.T @ Zg)
        c.append(Zg.T @ rg)
        if e is not None:
            ce.append(Zg.T @ e[rows])
        nz_r.append(bool(np.any(rg)))
        nz_z.append(np.any(Zg != 0, axis=0))
    scale = np.sqrt(ss)
    keep = scale > 1e-9 * max(scale.max(initial=0.0), 1e-300)
    sk = scale[keep]
    used = [i for i in range(len(parts)) if nz_r[i] or np.any(nz_z[i][keep])]  # blocks without used samples drop out
    p, G = int(keep.sum()), len(used)
    Ag = np.asarray([A[i][np.ix_(keep, keep)] / np.outer(sk, sk) for i in used]).reshape(G, p, p)
    cg = np.asarray([c[i][keep] / sk for i in used]).reshape(G, p)
    eg = np.asarray([ce[i][keep] / sk for i in used]).reshape(G, p) if e is not None else None
    return (Ag, cg, eg), scale, keep, M


def heldout_misfit(Zt: np.ndarray, r: np.ndarray, blocks: np.ndarray, moments=None) -> dict:
    """Leave-one-move-out regression of ``r`` on the (partialled, scaled) columns ``Zt``: per move g
    the residual sum of squares removed from it by the coefficients fitted to the other moves,
    d_g = ‖r_g‖² − ‖r_g − Zt_g β₋g‖²; returns Σ d_g, the held-out explained fraction Σ d_g / ‖r‖²,
    and how many moves the features improved.  ``moments``: :func:`_block_moments` if computed."""
    Ag, cg = moments[:2] if moments is not None else _block_moments(Zt, r, blocks)
    A, c = Ag.sum(axis=0), cg.sum(axis=0)
    d = np.empty(Ag.shape[0])
    # the G pseudo-inverses in one stacked call (the same per-matrix eigh and products: equal bit for bit)
    Binv = np.linalg.pinv(A[None] - Ag, rcond=1e-10, hermitian=True) if d.size else Ag
    for g in range(d.size):
        b = Binv[g] @ (c - cg[g])
        d[g] = 2.0 * float(cg[g] @ b) - float(b @ Ag[g] @ b)
    total = float(d.sum())
    return {"removed_N2": total, "heldout_explained_fraction": total / max(float(r @ r), 1e-300),
            "moves_improved": int(np.sum(d > 0)), "moves": int(d.size)}


def _state_wald(Ag: np.ndarray, cg: np.ndarray, state: np.ndarray) -> tuple[np.ndarray, float, int]:
    """The in-sample test on the pre-rolling columns ``state`` from the blocks' moments of the
    partialled features (Z̃_gᵀZ̃_g ``Ag`` (G, q, q), Z̃_gᵀr_g ``cg`` (G, q)): their coefficients β, the
    cluster-robust Wald statistic as an F (moves as clusters) and its second degrees of freedom."""
    p = int(state.sum())
    A = Ag.sum(axis=0)[np.ix_(state, state)]  # Z̃ᵀZ̃ and Z̃ᵀr are the blocks' sums
    Ainv = np.linalg.pinv(A, rcond=1e-10, hermitian=True)
    beta = Ainv @ cg.sum(axis=0)[state]
    S = cg[:, state]
    S = S[np.any(S != 0, axis=1)]
    G = S.shape[0]
    V = Ainv @ (S.T @ S) @ Ainv * (G / max(G - 1, 1))
    W = float(beta @ np.linalg.pinv(V, rcond=1e-12, hermitian=True) @ beta)
    d2 = max(G - p, 1)
    return beta, W * d2 / (p * max(G - 1, 1)), d2


def shift_tests(Ag: np.ndarray, cg: np.ndarray, keep: np.ndarray, ms: np.ndarray, eg: np.ndarray | None = None) -> dict:
    r"""The shift verdict's statistics (module docstring) of each group of :data:`SHIFT_GROUPS`, from
    the blocks' moments of the partialled, unit-norm kept columns (Z̃_gᵀZ̃_g ``Ag`` (G, p, p), Z̃_gᵀr_g
    ``cg`` (G, p)) of :func:`shift_columns`, ``keep`` (which of them are kept) and
    $m = (J^\top J)^{-1}J^\top Z$ of the kept columns over their norms ``ms`` (k, p).

    Per group: the coefficients $\hat\beta = A^{-1}c$ on its columns, the linearised shift of the
    fitted coordinates if the model had them, $\Delta u = m\hat\beta$ (the joint least-squares fit's
    coordinates minus the model's: by Frisch–Waugh–Lovell, for residuals at the model's optimum),
    its leave-one-move-out jackknife $\Delta u_{-g} = m (A - A_g)^{-1}(c - c_g)$ with standard error
    $\sqrt{(G-1)/G\,\sum_g(\Delta u_{-g} - \bar{\Delta u})^2}$ and the two-sided p-value of
    $t = \Delta u_\sigma/\mathrm{se}$ on Student's t with G − 1 degrees of freedom.  Returns
    ``{group: {sigma_shift_rel, sigma_shift_se, f_c_shift_rel, f_c_shift_se, t, p_value, moves}}``
    (shifts of log σ and log F_C as relative changes, e^Δu − 1; the se in log units).

    Given ``eg`` (G, p), the moments Z̃_gᵀe_g of the filter null's residual e (:func:`null_residual`:
    the log's force less the fitted model along the unfiltered path), the shift that e implies,
    $\Delta u^e = m A^{-1}c^e$: the log's shift less the one the derivative filter produces on a
    correct-model copy of the log, $\Delta u^0 = \Delta u - \Delta u^e$ (shift is linear in the
    residual).  Its t is $\Delta u^e_\sigma$ over the log's own se (the null is a function of the log's
    encoder, a bias term: its own jackknife would add the spread that the unfiltered path's second
    difference gives the encoder's counts, noise the log's residual does not hold) on the same
    degrees of freedom: ``null_sigma_shift_rel`` ($e^{\Delta u^0_\sigma} - 1$), ``net_sigma_shift_rel``,
    ``net_t``, ``net_p_value``."""
    from .intervals import betainc

    kept = np.flatnonzero(keep)
    G = Ag.shape[0]
    A, c = Ag.sum(axis=0), cg.sum(axis=0)
    v = G - 1.0

    out = {}
    for name, (cols, _) in SHIFT_GROUPS.items():
        sub = np.flatnonzero(np.isin(kept, cols))
        if not sub.size or G < 3 or ms.shape[0] < 2:
            continue
        Ai = np.ix_(sub, sub)
        m = ms[:, sub]
        full = np.linalg.pinv(A[Ai], rcond=1e-10, hermitian=True)
        loo = [np.linalg.pinv(A[Ai] - Ag[g][Ai], rcond=1e-10, hermitian=True) for g in range(G)]
        du = m @ (full @ c[sub])
        dj = np.array([m @ (loo[g] @ (c[sub] - cg[g, sub])) for g in range(G)])
        se = np.sqrt((G - 1) / G * np.sum((dj - dj.mean(axis=0)) ** 2, axis=0))
        t = abs(float(du[0])) / float(se[0]) if se[0] > 0 else (math.inf if du[0] != 0 else 0.0)
        pv = betainc(v / 2.0, 0.5, v / (v + t * t)) if math.isfinite(t) else 0.0
        out[name] = {"sigma_shift_rel": math.expm1(float(du[0])), "sigma_shift_se": float(se[0]),
                     "f_c_shift_rel": math.expm1(float(du[1])), "f_c_shift_se": float(se[1]), "t": t, "p_value": pv, "moves": int(G)}
        if eg is not None:  # the net shift, tested against the log's own jackknife se (the null is deterministic given the log)
            de = float(m[0] @ (full @ eg.sum(axis=0)[sub]))
            te = abs(de) / float(se[0]) if se[0] > 0 else (math.inf if de != 0 else 0.0)
            out[name].update(null_sigma_shift_rel=math.expm1(float(du[0]) - de), net_sigma_shift_rel=math.expm1(de), net_t=te,
                             net_p_value=betainc(v / 2.0, 0.5, v / (v + te * te)) if math.isfinite(te) else 0.0)
    return out


def _whole_array_shift_tests(J: np.ndarray, Hinv: np.ndarray, Z: np.ndarray, inertia: np.ndarray, r: np.ndarray, parts: list,
                             e: np.ndarray | None = None) -> dict:
    """:func:`shift_tests` of a whole-array log: the features ``Z`` and the inertia column (and the
    filter null's residual ``e``, if given)."""
    X = np.concatenate([Z, np.asarray(inertia, np.float64)[:, None]], axis=1)
    (Ag, cg, eg), scale, keep, M = _partialled_moments(J, Hinv, X, r, parts, e)
    return shift_tests(Ag, cg, keep, M[:, keep] / scale[keep], eg)


def structure_check(J: np.ndarray, r: np.ndarray, blocks: np.ndarray, Z: np.ndarray, samples: float,
                    inertia: np.ndarray | None = None, null: np.ndarray | None = None) -> dict:
    """The residual-structure check (module docstring) of residuals ``r`` (used samples: ``samples``)
    against the features ``Z`` (:func:`features`) beyond the fitted tangent space ``J``.

    Returns the in-sample test on the pre-rolling columns (``statistic``, ``p_value``,
    ``explained_fraction``, ``shift_u``: the linearised shift of every fitted coordinate) and the
    held-out misfit of all columns (``misfit_rms_N``, ``heldout_explained_fraction``,
    ``moves_improved`` of ``moves``); given the pre-rolling ``inertia`` column
    (:func:`inertia_feature`), the shift verdict's ``shift_tests`` (:func:`shift_tests`; with the
    filter null's residual ``null``, :func:`null_residual`, its net shifts too)."""
    H = J.T @ J
    Hinv = np.linalg.pinv(H, rcond=1e-12, hermitian=True)
    parts = _block_parts(blocks)
    moments, scale, keep, M = _partialled_moments(J, Hinv, Z, r, parts)
    out = {"statistic": 0.0, "p_value": 1.0, "explained_fraction": 0.0, "shift_u": np.zeros(J.shape[1]), "features": 0}
    state = np.arange(Z.shape[1])[keep] < STATE_FEATURES  # the kept pre-rolling columns
    p = int(state.sum())
    if p:
        beta, Fstat, d2 = _state_wald(moments[0], moments[1], state)
        b = np.zeros(Z.shape[1])  # β on the scaled kept state columns, as coefficients of Z's own columns
        b[np.flatnonzero(keep)[state]] = beta / scale[keep][state]
        fitted2 = sum(float(np.sum((Z[rows] @ b - J[rows] @ (M @ b)) ** 2)) for rows in parts)  # ‖Z̃β‖², block by block
        out.update(statistic=Fstat, p_value=f_sf(Fstat, p, d2), explained_fraction=fitted2 / max(float(r @ r), 1e-300),
                   shift_u=Hinv @ (J.T @ (Z @ b)), features=p)
    ho = heldout_misfit(np.zeros((0, moments[1].shape[1])), r, blocks, moments)
    out.update(misfit_rms_N=math.sqrt(max(ho.pop("removed_N2"), 0.0) / max(samples, 1.0)), **ho)
    if inertia is not None:
        out["shift_tests"] = _whole_array_shift_tests(J, Hinv, Z, inertia, r, parts, null)
        out["sigma_statistical_half_width"] = _statistical_half_width(*_block_j_moments(J, r, parts))
    return out


#: the filter null's path (:func:`null_residual`): the encoder low-passed per segment at this
#: fraction of the sample rate, the widest the project filters at (``identification.api.MAX_CUTOFF_FRACTION``)
NULL_PATH_CUTOFF_FRACTION = 0.45


def null_residual(prep, p: np.ndarray) -> tuple[np.ndarray | None, dict]:
    r"""The filter null's residual e (n,) of a prepared log at fitted parameters ``p`` (natural (5,)),
    and what it is (``{"path_cutoff_hz"}``, or ``{"skipped": why}`` with e None).

    A copy of the log whose truth is the fitted model: its path $x^\ast$ is the encoder low-passed
    at :data:`NULL_PATH_CUTOFF_FRACTION` of the rate within each segment (a step over 1.5 periods
    in ``t`` splits it, as the log reader does), its force the model's with exact derivatives,
    $u^\ast_k = m\,\Delta^2x^\ast_k/T^2 + b\,(x^\ast_{k+1} - x^\ast_{k-1})/2T + N[F_r]_k + u_0$ (the
    second difference is the triangle average of the acceleration exactly; the Dahl force $F_r$ along
    the fit's own drive, as the model has it), and its encoder the log's own.  Prepared the same way
    its tangent space and columns are the log's (they depend on the position alone), and its
    residual at ``p`` is $r^\ast = w(u^\ast - \hat u)$; the shift it implies is the derivative filter's
    own, the shift of a correct model.  Shift is linear in the residual, so the log's shift less it
    is the shift of $r - r^\ast = w(Z[u] - u^\ast) = e$, returned: the log's force against the
    fitted model along the unfiltered path.  A disk-backed log's (``identification.store``) is formed
    a window at a time into a disk-backed column (:func:`_null_residual_windowed`: the same bits,
    tests/test_store.py).  Not formed (None) for a decimated or pooled log, or parameters outside
    the physical range."""
    from .fit import physical
    from .inverse_dynamics import SMOOTH_C, lowpass

    tr = prep.traj
    n = int(tr.weight.shape[0])
    if tr.branch_reset is not None:
        return None, {"skipped": "a pooled fit: no null formed, the shifts are the log's own"}
    if float(tr.smooth_c) != SMOOTH_C:
        return None, {"skipped": "a decimated log: no null formed, the shifts are the log's own"}
    pv = np.asarray(p, np.float64)
    if not physical(pv):
        return None, {"skipped": "parameters outside the physical range"}
    sigma, f_c, mass, visc, off = (float(v) for v in pv)
    fs = float(prep.sample_rate_hz)
    fc = NULL_PATH_CUTOFF_FRACTION * fs
    if store.on_disk(n):
        return _null_residual_windowed(prep, pv, fc)
    x = np.asarray(prep.position, np.float64)
    cuts = np.flatnonzero(np.diff(np.asarray(prep.t, np.float64)) > 1.5 / fs) + 1
    xs = np.empty(n)
    for s0, s1 in zip(np.r_[0, cuts], np.r_[cuts, n]):
        xs[s0:s1] = lowpass(x[s0:s1], fs, fc, offset=x[s0]) + x[s0]
    dt = 1.0 / fs
    # the Dahl force along the fit's own drive, as the model has it: along the unfiltered path the encoder's
    # one-count chatter would be reversals that relax it (measured: docs/identification.md, "The shift verdict")
    fr = np.array(_dahl_force_and_starts(jnp.asarray(sigma), jnp.asarray(f_c), jax.device_put(np.asarray(tr.branch_dx)),
                                         jax.device_put(np.asarray(tr.branch)), jax.device_put(np.asarray(tr.disp)))[0])  # (writable)
    # u* = m Δ²x*/T² + b (x*_{k+1} − x*_{k−1})/2T + N[F_r] + u_0, summed in that order in place (few columns of the log's length)
    e = np.zeros(n)
    e[1:-1] = mass * ((xs[2:] - 2.0 * xs[1:-1] + xs[:-2]) / (dt * dt))
    e[1:-1] += visc * ((xs[2:] - xs[:-2]) / (2.0 * dt))
    del xs
    fr[1:-1] += float(tr.smooth_c) * (fr[2:] - 2.0 * fr[1:-1] + fr[:-2])
    e += fr
    del fr
    e += off
    np.subtract(np.asarray(tr.force, np.float64), e, out=e)  # e = w (Z[u] − u*)
    e *= np.asarray(tr.weight, np.float64)
    if not np.all(np.isfinite(e)):
        return None, {"skipped": "the null's force is not finite"}
    return e, {"path_cutoff_hz": fc}



@jax.jit
def _dahl_force_window(sigma, f_c, zs, disp):
    """The Dahl force F_r of one window's samples (W,) from their branches' start forces ``zs`` and
    their displacements since ``disp``: the elementwise part of ``friction_branches`` (the same
    operations on the same numbers)."""
    from niasa_jax.models.friction import Dahl
    from niasa_jax.models.friction.dahl import DahlState

    return Dahl().update(Dahl.params(sigma, f_c), DahlState(force=zs), disp, 1.0).force


#: samples of :func:`_null_residual_windowed`'s windows (one compiled Dahl program of this length)
NULL_WINDOW = 1 << 16


def _null_residual_windowed(prep, pv: np.ndarray, fc: float) -> tuple[np.ndarray | None, dict]:
    """:func:`null_residual` of a disk-backed log (``identification.store``), a window at a time:
    the segments' cuts, the low-passed path (``inverse_dynamics.lowpass_blocks`` for a long segment,
    as ``lowpass`` itself does it) and e are disk-backed columns; the Dahl force along the drive
    from the branch start forces (one scan over the branches), per window with one sample either
    side for the triangle average and the differences.  The same operations on the same numbers
    as the in-memory form."""
    from . import inverse_dynamics as idyn
    from .moments import _run, _starts_only, branches_used

    tr = prep.traj
    n = int(tr.weight.shape[0])
    sigma, f_c, mass, visc, off = (float(v) for v in pv)
    fs = float(prep.sample_rate_hz)
    x, t = prep.position, prep.t
    W = int(NULL_WINDOW)
    # the segments' cuts (a step over 1.5 periods), a window of steps at a time
    cut_parts = [np.flatnonzero(np.diff(np.asarray(t[a:b + 1], np.float64)) > 1.5 / fs) + (a + 1)
                 for a, b in store.spans(0, n - 1, W)]
    cuts = np.concatenate(cut_parts) if cut_parts else np.zeros(0, np.int64)
    xs = store.empty(n)
    for s0, s1 in zip(np.r_[0, cuts].tolist(), np.r_[cuts, n].tolist()):
        seg = x[s0:s1]
        x0 = float(seg[0])
        if s1 - s0 > idyn.LOWPASS_BLOCK and not (fc >= 0.5 * fs):  # lowpass's own blocked path, written block by block
            for a, b, out in idyn.lowpass_blocks(seg, fs, fc, offset=x0):
                out += x0
                xs[s0 + a:s0 + b] = out
        else:
            xs[s0:s1] = idyn.lowpass(np.asarray(seg, np.float64), fs, fc, offset=x0) + x0
        store.release()
    used = branches_used(tr.branch)
    z0 = np.array(np.asarray(_run(_starts_only, "moments_starts_only", None, jax.device_put(np.asarray([sigma, f_c], np.float64)),
                                  jax.device_put(np.asarray(tr.branch_dx)), None)))[:used]  # (the checks' program)
    sj, fj = jnp.asarray(sigma), jnp.asarray(f_c)
    dt = 1.0 / fs
    c = float(tr.smooth_c)
    e = store.empty(n)
    finite = True
    for a, b in store.spans(0, n, W):
        h0, h1 = max(a - 1, 0), min(b + 1, n)  # the window and one sample either side
        m = h1 - h0
        zs, disp = np.zeros(W + 2), np.zeros(W + 2)  # (padded: one program for every window)
        zs[:m], disp[:m] = z0[np.asarray(tr.branch[h0:h1])], tr.disp[h0:h1]
        fh = np.array(_dahl_force_window(sj, fj, jax.device_put(zs), jax.device_put(disp)))[:m]
        xw = np.asarray(xs[h0:h1], np.float64)
        lo, hi = max(a, 1), min(b, n - 1)  # the samples of the window with a sample either side
        i0, i1 = lo - h0, hi - h0
        ew = np.zeros(b - a)
        j0, j1 = lo - a, hi - a
        if hi > lo:
            ew[j0:j1] = mass * ((xw[i0 + 1:i1 + 1] - 2.0 * xw[i0:i1] + xw[i0 - 1:i1 - 1]) / (dt * dt))
            ew[j0:j1] += visc * ((xw[i0 + 1:i1 + 1] - xw[i0 - 1:i1 - 1]) / (2.0 * dt))
            fh_in = fh[i0:i1] + c * (fh[i0 + 1:i1 + 1] - 2.0 * fh[i0:i1] + fh[i0 - 1:i1 - 1])
        fr = fh[a - h0:b - h0].copy()
        if hi > lo:
            fr[j0:j1] = fh_in
        ew += fr
        ew += off
        np.subtract(np.asarray(tr.force[a:b], np.float64), ew, out=ew)  # e = w (Z[u] − u*)
        ew *= np.asarray(tr.weight[a:b], np.float64)
        finite = finite and bool(np.all(np.isfinite(ew)))
        e[a:b] = ew
    del xs
    if not finite:
        return None, {"skipped": "the null's force is not finite"}
    return e, {"path_cutoff_hz": fc}

def _block_j_moments(J: np.ndarray, r: np.ndarray, parts: list) -> tuple[np.ndarray, np.ndarray]:
    """Per block of ``parts`` J_gᵀJ_g (G, k, k) and J_gᵀr_g (G, k)."""
    return (np.stack([J[rows].T @ J[rows] for rows in parts]) if parts else np.zeros((0, J.shape[1], J.shape[1])),
            np.stack([J[rows].T @ r[rows] for rows in parts]) if parts else np.zeros((0, J.shape[1])))


def _statistical_half_width(Hg: np.ndarray, S: np.ndarray) -> float:
    """The statistical part of σ's 95 % half-width (log σ, coordinate 0): the moves' jackknife
    (:func:`identification.intervals.jackknife_cov_moments`, identify's default interval) times
    Student's 97.5 % quantile on its degrees of freedom; σ's stated half-width adds the derivative
    filter's approximation part to it in quadrature (``identification.report.interval_u``)."""
    from .intervals import jackknife_cov_moments, t_quantile_975

    if S.shape[0] < 2:
        return math.inf
    cov, dof = jackknife_cov_moments(Hg, S)
    return t_quantile_975(dof) * math.sqrt(max(float(cov[0, 0]), 0.0))


def summary(check: dict, f_c: float) -> dict:
    """The JSON block ``parameters.sigma.model_error`` of a :func:`structure_check` result."""
    return {"p_value": check["p_value"], "explained_fraction": check["explained_fraction"],
            "sigma_shift_rel": float(check["shift_u"][0]), "misfit_rms_N": check["misfit_rms_N"],
            "misfit_rel_f_c": check["misfit_rms_N"] / max(abs(f_c), 1e-300),
            "heldout_explained_fraction": check["heldout_explained_fraction"],
            "moves_improved": check["moves_improved"], "moves": check["moves"],
            **({"shift_tests": check["shift_tests"]} if "shift_tests" in check else {}),
            **({"filter_null": check["filter_null"]} if "filter_null" in check else {})}


def approximation_half_width(check: dict, sigma_half_width: float) -> float:
    """The derivative filter's part of σ's stated 95 % half-width ``sigma_half_width`` (log σ): the
    stated one less, in quadrature, the check's own statistical part (the moves' jackknife,
    ``sigma_statistical_half_width``; identify's default interval, whose half-width is the two in
    quadrature, ``identification.report.interval_u``).  Without that part (a check built by hand)
    the whole stated half-width."""
    stat = check.get("sigma_statistical_half_width")
    if stat is None or not math.isfinite(stat) or not math.isfinite(sigma_half_width):
        return sigma_half_width
    return math.sqrt(max(sigma_half_width * sigma_half_width - stat * stat, 0.0))


def shift_verdict(check: dict, sigma_half_width: float = 0.0, approximation: float | None = None) -> str | None:
    """The shift verdict's reason (module docstring), or None: the most significant of the groups
    of :data:`SHIFT_GROUPS` whose σ shift (log σ) exceeds ``SIGMA_SHIFT_REL`` and the derivative
    filter's part of σ's interval half-width with p < ``SHIFT_ALPHA``: a bias the target misses and
    the filter's error does not account for.  Where the check formed the filter null
    (:func:`null_residual`), the shift and its test are the net ones (the log's shift less the
    filter's own on a correct-model copy of the log, ``net_sigma_shift_rel``, ``net_p_value``).
    The filter's part is ``approximation`` (log σ: 1.96 × ``diagnostics.approximation_u`` of σ, as
    identify's interval adds it), else :func:`approximation_half_width` of ``sigma_half_width``.
    Records in each group's entry of ``check["shift_tests"]`` (the JSON's ``shift_tests``) the
    half-widths it was compared with and whether it refuses."""
    h_a = float(approximation) if approximation is not None else approximation_half_width(check, sigma_half_width)
    hits = []
    for name, st in (check.get("shift_tests") or {}).items():
        net = "net_sigma_shift_rel" in st
        shift, pv = (st["net_sigma_shift_rel"], st["net_p_value"]) if net else (st["sigma_shift_rel"], st["p_value"])
        refuses = bool(pv < SHIFT_ALPHA and abs(shift) > SIGMA_SHIFT_REL
                       and abs(math.log1p(shift)) > h_a)
        st.update(sigma_half_width=float(sigma_half_width), approximation_half_width=float(h_a), refuses=refuses)
        if refuses:
            hits.append((pv, name, st, shift, net))
    if not hits:
        return None
    pv, name, st, shift, net = min(hits, key=lambda h: (h[0], h[1]))
    t = st["net_t"] if net else st["t"]
    what = (f"sigma would shift by {shift:+.1%} beyond the derivative filter's own shift on a correct-model copy of the log "
            f"({st['null_sigma_shift_rel']:+.1%}; the log's {st['sigma_shift_rel']:+.1%})") if net else f"sigma would shift by {shift:+.1%}"
    return (f"{what} (more than {SIGMA_SHIFT_REL:.0%} and the derivative filter's part "
            f"of its interval, +-{math.expm1(h_a):.2%} of +-{math.expm1(sigma_half_width):.2%}; jackknife over {st['moves']} moves "
            f"t = {t:.1f}, p = {pv:.1g} < {SHIFT_ALPHA:g}) along {SHIFT_GROUPS[name][1]}")


def verdict(check: dict, f_c: float, sigma_half_width: float,
            hint: str = "a friction other than Dahl's (compare models with --models) or a wrong --force-timing",
            approximation: float | None = None) -> str | None:
    """The reason σ is not identified for model error, or None (module docstring: three verdicts);
    ``hint`` ends the reason (what the user can do); ``approximation``: the derivative filter's part
    of σ's half-width (log σ) for :func:`shift_verdict`."""
    why = []
    shift = float(check["shift_u"][0])
    if check["explained_fraction"] > MISFIT_FRACTION and abs(shift) > max(sigma_half_width, SIGMA_SHIFT_REL):
        why.append(f"{check['explained_fraction']:.0%} of the force residual follows the pre-rolling state (> {MISFIT_FRACTION:.0%}: "
                   f"the misfit dominates) and a free curve shape would move sigma by {math.expm1(shift):+.1%}, more than its "
                   f"interval (+-{math.expm1(sigma_half_width):.2%}) and {SIGMA_SHIFT_REL:.0%}")
    rel = check["misfit_rms_N"] / max(abs(f_c), 1e-300)
    if rel > MISFIT_FORCE_REL:
        why.append(f"on held-out moves the force residual follows the friction state and the velocity with rms "
                   f"{check['misfit_rms_N']:.3g} N = {rel:.1%} of F_C (> {MISFIT_FORCE_REL:.0%}; "
                   f"{check['moves_improved']} of {check['moves']} moves)")
    moved = shift_verdict(check, sigma_half_width, approximation)
    if moved:
        why.append(moved)
    if not why:
        return None
    return "model error (residual-structure check): " + "; ".join(why) + "; " + hint


# ------------------------------------------------------------------------------------------------
# the fit check: does the model explain the force as far as the log's own noise allows?

#: the threshold of the fit check: the force the model leaves unexplained beyond the noise floor,
#: rms, as a fraction of F̂_C (chosen by measurement, ``benchmarks/identify_fit_check.py``)
FIT_CHECK_REL_F_C = 0.01
#: and, whatever F̂_C, as a fraction of the logged force's standard deviation (MATLAB ``compare``'s
#: normalisation): a fit that leaves 10 % of the force unexplained beyond the noise is no nominal model
FIT_CHECK_REL_FORCE = 0.10
FIT_CHECK_Z = 3.0  # the unexplained variance must exceed the threshold by this many standard errors
#: variance of the residual's noise part per unit variance of white noise on the logged force: the
#: residual compares Z[u] with the model, and Z is (u_{k-1} + u_k)/2 (zoh) or the (1, 10, 1)/12
#: average (sampled), :mod:`identification.inverse_dynamics`; the model itself never sees the logged force
NOISE_GAIN = {"zoh": 0.5, "sampled": (1.0 + 100.0 + 1.0) / 144.0}
#: for that averaged white noise, the factors of the mean's variance (1 + 2Σρ) and of the mean
#: square's (1 + 2Σρ²): zoh ρ₁ = 1/2; sampled ρ₁ = 20/102, ρ₂ = 1/102
NOISE_KAPPA = {"zoh": (2.0, 1.5), "sampled": (1.0 + 2.0 * 21.0 / 102.0, 1.0 + 2.0 * (20.0**2 + 1.0) / 102.0**2)}
D3_GAIN = 20.0  # Var(Δ³n) / Var(n) for white n: 1 + 9 + 9 + 1
#: what a residual that follows each group of feature columns points to (the reason's hint)
FOLLOWS = {
    "prerolling": "the displacement since the last reversal: lost motion, or a pre-rolling curve other than Dahl's",
    "velocity": "the velocity: a Stribeck level or a damping Dahl lacks",
    "direction": "the direction of motion: Coulomb levels that differ by direction",
    "jerk": "the jerk (a force that leads or lags the motion): a compliant transmission, a wrong force timing or a force sensor's own dynamics",
}


def force_noise_floor(force: np.ndarray, weight: np.ndarray, force_timing: str = "zoh") -> dict:
    r"""The logged force's white-noise level estimated **without the model**, from its third
    differences: $\hat s^2 = \overline{(\Delta^3 u)^2}/20$ over runs of four used samples.  A smooth
    force (moves, friction, the inertia a cycloid asks for) has a negligible third difference at a
    servo rate; what remains is sensor noise and the drive's response to encoder quantisation, force
    that no model of the low-passed motion can follow.  Returns the noise std [N], the floor of the
    residual variance it implies ($\hat s^2$ × :data:`NOISE_GAIN`) [N²] and that floor's standard
    error (from the third differences' own autocorrelation factor)."""
    f = np.asarray(force, np.float64)
    if f.size > CHECK_BLOCK:
        return _force_noise_floor_blocked(f, np.asarray(weight), force_timing, CHECK_BLOCK)
    used = np.asarray(weight) > 0
    if f.size < 8:
        return {"noise_std_N": 0.0, "floor_N2": 0.0, "floor_se_N2": 0.0, "samples": 0}
    d3 = f[3:] - 3.0 * f[2:-1] + 3.0 * f[1:-2] - f[:-3]
    ok = used[3:] & used[2:-1] & used[1:-2] & used[:-3]
    d = d3[ok]
    if d.size < 8:
        return {"noise_std_N": 0.0, "floor_N2": 0.0, "floor_se_N2": 0.0, "samples": int(d.size)}
    s2 = float(np.mean(d * d)) / D3_GAIN
    gain = NOISE_GAIN.get(force_timing, 1.0)
    # the mean square's variance: 2σ⁴(1 + 2Σρ²)/n (Gaussian); Δ³ of white noise is correlated to lag 3
    dc = d - d.mean()
    c0 = float(dc @ dc)
    rho2 = sum((float(dc[l:] @ dc[:-l]) / c0) ** 2 for l in range(1, min(11, d.size))) if c0 > 0 else 0.0
    return {"noise_std_N": math.sqrt(s2), "floor_N2": gain * s2, "floor_se_N2": gain * s2 * math.sqrt(2.0 * (1.0 + 2.0 * rho2) / d.size),
            "samples": int(d.size)}


#: samples beyond which the fit check's sums run a block of this many samples at a time (a
#: shorter log: whole-array expressions, as before, bit for bit)
CHECK_BLOCK = 1 << 16


def _third_differences(f: np.ndarray, used: np.ndarray, block: int):
    """Blocks of :func:`force_noise_floor`'s third differences over runs of four used samples, in order."""
    for a in store.starts(0, f.size - 3, block):
        b = min(a + block, f.size - 3)
        seg, u = f[a:b + 3], used[a:b + 3] > 0
        d3 = seg[3:] - 3.0 * seg[2:-1] + 3.0 * seg[1:-2] - seg[:-3]
        yield d3[u[3:] & u[2:-1] & u[1:-2] & u[:-3]]


def _force_noise_floor_blocked(f: np.ndarray, used: np.ndarray, force_timing: str, block: int = CHECK_BLOCK) -> dict:
    """:func:`force_noise_floor` a block at a time (its sums in another order): the mean square and
    mean of the third differences, then their lag-1…10 products with the last ten of the block
    before carried over."""
    count, s1, s2_ = 0, 0.0, 0.0
    for d in _third_differences(f, used, block):
        count += d.size
        s1 += float(np.sum(d))
        s2_ += float(np.sum(d * d))
    if count < 8:
        return {"noise_std_N": 0.0, "floor_N2": 0.0, "floor_se_N2": 0.0, "samples": int(count)}
    s2 = s2_ / count / D3_GAIN
    gain = NOISE_GAIN.get(force_timing, 1.0)
    mean = s1 / count
    c0 = 0.0
    lags = np.zeros(11)
    carry = np.zeros(0)
    for d in _third_differences(f, used, block):
        dc = d - mean
        c0 += float(np.sum(dc * dc))
        ext = np.concatenate([carry, dc])
        for lag in range(1, 11):
            m = max(carry.size, lag)
            if ext.size > m:
                lags[lag] += float(np.sum(ext[m:] * ext[m - lag:ext.size - lag]))
        carry = ext[-10:]
    rho2 = sum((lags[lag] / c0) ** 2 for lag in range(1, min(11, count))) if c0 > 0 else 0.0
    return {"noise_std_N": math.sqrt(s2), "floor_N2": gain * s2, "floor_se_N2": gain * s2 * math.sqrt(2.0 * (1.0 + 2.0 * rho2) / count),
            "samples": int(count)}


def _explained(Zt: np.ndarray, r: np.ndarray) -> float:
    """Fraction of ‖r‖² explained by least squares on the columns ``Zt``."""
    if Zt.shape[1] == 0:
        return 0.0
    beta, *_ = np.linalg.lstsq(Zt, r, rcond=1e-10)
    fit = Zt @ beta
    return float(fit @ fit) / max(float(r @ r), 1e-300)


def residual_follows(J: np.ndarray, r: np.ndarray, prep, sigma: float, f_c: float, Z: np.ndarray | None = None,
                     sigma_column: int | None = 0) -> dict:
    """Which motion the residual follows beyond the fitted tangent space ``J``: the fraction of the
    residual's sum of squares that each group of columns explains (least squares, J partialled
    out): ``prerolling`` (the state columns of :func:`features`), ``velocity`` (its velocity and
    Stribeck columns), ``direction`` (σ's tangent column ``sigma_column`` of J on the positive
    branches only: a pre-rolling stiffness that differs by direction) and ``jerk`` (the derivative of
    the low-passed acceleration: an inertial force that leads or lags, which m and the offset cannot
    absorb)."""
    tr = prep.traj
    Z = features(prep, sigma, f_c) if Z is None else Z
    w = np.asarray(tr.weight, np.float64)
    s = np.sign(np.asarray(tr.disp))
    jerk = np.gradient(np.asarray(tr.acceleration, np.float64)) * prep.sample_rate_hz
    extra = [(s > 0) * J[:, sigma_column] if sigma_column is not None else np.zeros_like(w), jerk * w]
    cols = np.concatenate([Z, np.stack(extra, axis=1)], axis=1)
    Hinv = np.linalg.pinv(J.T @ J, rcond=1e-12, hermitian=True) if J.shape[1] else np.zeros((0, 0))
    groups = {"prerolling": np.arange(STATE_FEATURES), "velocity": np.arange(STATE_FEATURES, Z.shape[1]),
              "direction": np.array([Z.shape[1]]), "jerk": np.array([Z.shape[1] + 1])}
    out = {}
    for name, idx in groups.items():
        sub = cols[:, idx]
        Zt = sub - tall_matmul(J, Hinv @ (J.T @ sub)) if J.shape[1] else sub
        scale = np.sqrt(np.sum(Zt * Zt, axis=0))
        keep = scale > 1e-9 * max(float(np.sqrt(np.sum(sub * sub, axis=0)).max(initial=0.0)), 1e-300)
        out[name] = _explained(Zt[:, keep] / scale[keep], r) if keep.any() else 0.0
    return out


def noise_band(force_timing: str, sample_rate_hz: float, cutoff_hz: float | None, n_grid: int = 8192) -> tuple[float, float, float]:
    r"""White noise on the logged force as the in-band residual sees it: the spectrum
    $S(\omega) = |H_Z(\omega)|^2 G(\omega)^2$ of the force average Z (:data:`NOISE_GAIN`; zoh
    $\cos^2(\omega/2)$, sampled $((10 + 2\cos\omega)/12)^2$) through the zero-phase low-pass G at
    ``cutoff_hz`` (None: no low-pass).  Returns (gain, κ₁, κ₂): the variance per unit noise variance
    $\bar S$, and the factors of the mean's and the mean square's variance, $S(0)/\bar S$ and
    $\overline{S^2}/\bar S^2$ (Parseval: $\sum_\ell \rho_\ell = S(0)/\bar S$, $\sum_\ell \rho_\ell^2 = \overline{S^2}/\bar S^2$)."""
    from .inverse_dynamics import zero_phase_butterworth_gain

    w = 2.0 * np.pi * np.fft.rfftfreq(n_grid, d=1.0)
    hz = np.cos(0.5 * w) ** 2 if force_timing == "zoh" else ((10.0 + 2.0 * np.cos(w)) / 12.0) ** 2
    g = zero_phase_butterworth_gain(n_grid, sample_rate_hz, cutoff_hz) if cutoff_hz and cutoff_hz < 0.5 * sample_rate_hz else 1.0
    S = hz * g * g
    m = float(np.mean(S))
    return m, float(S[0]) / m, float(np.mean(S * S)) / (m * m)


def fit_check(r: np.ndarray, weight: np.ndarray, raw_force: np.ndarray | None, force_timing: str, f_c: float, k: int,
              follows: dict | None = None, force: np.ndarray | None = None, sample_rate_hz: float | None = None,
              cutoff_hz: float | None = None) -> dict:
    r"""The absolute verdict of fit (``diagnostics.fit_check``): is the force residual ``r`` of a
    fit with ``k`` parameters larger than the log's own noise allows, in the band the model is
    built to explain?

    The model predicts the force from the position low-passed at the derivative cutoff
    ``cutoff_hz`` [Hz]; force above it (the inertia of moves too short for the filter, the drive's
    answer to encoder counts) is left in the residual by construction, whatever the friction law.
    So the residual is low-passed at the same cutoff (:func:`identification.inverse_dynamics.lowpass`), and its
    variance $\hat v_r = \lVert r_{lp}\rVert^2/(N - k)$ is compared with the in-band floor
    $\hat v_0 = \hat s^2\,\bar S$ of white noise of the level :func:`force_noise_floor` finds
    (model-free) through the same average and filter (:func:`noise_band`).  The unexplained force
    $\hat e = \sqrt{\max(\hat v_r - \hat v_0, 0)}$ has the lower bound
    $\hat e_- = \sqrt{\max(\hat v_r - \hat v_0 - z\,\mathrm{se}, 0)}$, se the two estimates' standard
    errors in quadrature — the residual's $\sqrt{(2\kappa_2 v_0^2 + 4\kappa_1 v_s v_0)/N}$ for that noise
    plus a deterministic misfit of mean square $v_s$, the floor's from its third differences' own
    correlation — and $z$ = :data:`FIT_CHECK_Z`.  The model does not explain the log when
    $\hat e_-/|\hat F_C|$ exceeds :data:`FIT_CHECK_REL_F_C`, or $\hat e_-$ exceeds
    :data:`FIT_CHECK_REL_FORCE` of the standard deviation of ``force`` (the averaged force, over the
    used samples): a friction model that misses the force by more than that is not a nominal
    model, however many moves the log has.  ``follows`` (:func:`residual_follows`) names what the
    residual follows, for the reason."""
    from .inverse_dynamics import lowpass

    w = store.positive(weight)  # a long log's disk-backed columns a window at a time (identification.store)
    rr = store.product(np.asarray(r, np.float64), w)
    band = cutoff_hz if (cutoff_hz and sample_rate_hz and cutoff_hz < 0.5 * sample_rate_hz) else None
    used: int
    lp2: float
    full2: float
    if rr.size > CHECK_BLOCK:  # a long log: the sums a block at a time (no low-passed or compressed copies of the log's length)
        from .inverse_dynamics import LOWPASS_BLOCK, lowpass_blocks

        blocks = store.starts(0, rr.size, CHECK_BLOCK)
        used = sum(int(np.count_nonzero(w[a:a + CHECK_BLOCK])) for a in blocks)
        full2 = sum(float(np.sum(x * x)) for x in (rr[a:a + CHECK_BLOCK][w[a:a + CHECK_BLOCK]] for a in blocks))
        if band and rr.size > LOWPASS_BLOCK:
            lp2 = 0.0
            for s0, s1, y in lowpass_blocks(rr, float(sample_rate_hz), float(band)):
                lp2 += float(np.sum(y[w[s0:s1]] ** 2))
        else:
            r_lp = lowpass(rr, float(sample_rate_hz), float(band)) if band else rr
            lp2 = sum(float(np.sum(x * x)) for x in (r_lp[a:a + CHECK_BLOCK][w[a:a + CHECK_BLOCK]] for a in blocks))
    else:
        r_lp = lowpass(rr, float(sample_rate_hz), float(band)) if band else rr
        ru, rf = r_lp[w], rr[w]
        used, lp2, full2 = ru.size, float(ru @ ru), float(rf @ rf)
        del r_lp
    del rr
    n = max(used, 1)
    vr = lp2 / max(n - k, 1)
    force_raw = np.asarray(raw_force, np.float64) if raw_force is not None else None
    nf = force_noise_floor(force_raw, weight, force_timing) if force_raw is not None else \
        {"noise_std_N": 0.0, "floor_N2": 0.0, "floor_se_N2": 0.0, "samples": 0}
    gain, k1, k2 = noise_band(force_timing, float(sample_rate_hz or 1.0), band)
    s2 = nf["noise_std_N"] ** 2
    v0 = s2 * gain
    excess = vr - v0
    vs = max(excess, 0.0)
    rel_floor_se = nf["floor_se_N2"] / nf["floor_N2"] if nf["floor_N2"] > 0 else 0.0
    se = math.hypot(math.sqrt((2.0 * k2 * v0 * v0 + 4.0 * k1 * vs * v0) / n), v0 * rel_floor_se)
    fc = max(abs(float(f_c)), 1e-300)
    stat = math.sqrt(vs) / fc
    lower = math.sqrt(max(excess - FIT_CHECK_Z * se, 0.0)) / fc
    f_std = _masked_std(np.asarray(force, np.float64), w) if force is not None else 0.0
    lower_force = lower * fc / f_std if f_std > 0 else 0.0
    refuse = bool(lower > FIT_CHECK_REL_F_C or lower_force > FIT_CHECK_REL_FORCE)
    full = full2 / max(n - k, 1)
    out = {"method": ("force residual below the derivative cutoff against the in-band floor of the force noise estimated "
                      "from the logged force's third differences (model-free)"),
           "statistic": "unexplained_rms_rel_f_c", "value": stat, "lower_bound": lower, "threshold": FIT_CHECK_REL_F_C,
           "z": FIT_CHECK_Z, "verdict": "model does not explain the log" if refuse else "pass", "passed": not refuse,
           "lower_bound_rel_force_std": lower_force, "threshold_rel_force_std": FIT_CHECK_REL_FORCE, "force_std_N": f_std,
           "band_hz": band, "residual_rms_N": math.sqrt(vr), "noise_floor_rms_N": math.sqrt(max(v0, 0.0)),
           "force_noise_std_N": nf["noise_std_N"], "unexplained_rms_N": math.sqrt(vs),
           "full_band_residual_rms_N": math.sqrt(full), "full_band_noise_floor_rms_N": math.sqrt(max(nf["floor_N2"], 0.0)),
           "samples": int(used)}
    if follows:
        add_follows(out, follows)
    return out


def _masked_std(x: np.ndarray, mask: np.ndarray) -> float:
    """``np.std(x[mask])`` (0 where nothing is masked in); a long series a block at a time (two
    passes: the mean, then the mean square deviation; the sums in another order)."""
    if x.size <= CHECK_BLOCK:
        xu = x[mask]
        return float(np.std(xu)) if xu.size else 0.0
    blocks = store.starts(0, x.size, CHECK_BLOCK)
    count = sum(int(np.count_nonzero(mask[a:a + CHECK_BLOCK])) for a in blocks)
    if not count:
        return 0.0
    mean = sum(float(np.sum(x[a:a + CHECK_BLOCK][mask[a:a + CHECK_BLOCK]])) for a in blocks) / count
    dev = sum(float(np.sum((x[a:a + CHECK_BLOCK][mask[a:a + CHECK_BLOCK]] - mean) ** 2)) for a in blocks)
    return math.sqrt(dev / count)


def add_follows(check: dict, follows: dict) -> dict:
    """Name in a :func:`fit_check` result what its residual follows (:func:`residual_follows`'s
    explained fractions; the largest, if above 5 %), in place; returns ``check``."""
    check["follows_explained_fraction"] = dict(follows)
    top = max(follows, key=follows.get)
    check["follows"] = top if follows[top] > 0.05 else None
    return check


def fit_check_reason(check: dict) -> str:
    """The one-line reason σ and F_C are not identified when :func:`fit_check` refuses."""
    hint = ""
    if check.get("follows"):
        frac = check["follows_explained_fraction"][check["follows"]]
        hint = f"; {frac:.0%} of the residual follows {FOLLOWS[check['follows']]}?"
    band = f" below {check['band_hz']:.0f} Hz" if check.get("band_hz") else ""
    return (f"model does not explain the log (fit check: force residual{band} rms {check['residual_rms_N']:.3g} N against a "
            f"noise floor of {check['noise_floor_rms_N']:.3g} N from the logged force alone; unexplained "
            f"{check['unexplained_rms_N']:.3g} N = {check['value']:.1%} of F_C, at least {check['lower_bound']:.1%} "
            f"(threshold {check['threshold']:.0%}) and {check['lower_bound_rel_force_std']:.1%} of the force's std "
            f"(threshold {check['threshold_rel_force_std']:.0%}){hint})")


# ------------------------------------------------------------------------------------------------
# the same checks of a long log from its moments, window by window (identification.moments)


def check_columns(prep, win, fb: np.ndarray, sigma: float, f_c: float, setup, sigma_column: int | None, J: np.ndarray,
                  amax: float | None = None) -> np.ndarray:
    """Rows ``win.a:win.b`` of the columns C = [Z, direction, jerk, inertia] that :func:`structure_check`
    (Z, :func:`features`; Z and inertia, :func:`inertia_rows`, its shift verdict) and :func:`residual_follows`
    (Z, direction, jerk) test the residual against; ``J`` the window's Jacobian (its σ column gives
    the direction column), ``amax`` :func:`inertia_scale` (None: computed)."""
    tr = prep.traj
    a, b, n = win.a, win.b, tr.weight.shape[0]
    q = feature_count()
    C = np.zeros((b - a, q + 3))
    feature_rows(prep, a, b, win.fr, fb, sigma, f_c, setup, C[:, :q])
    w = np.asarray(tr.weight[a:b], np.float64)
    if sigma_column is not None:
        C[:, q] = (np.sign(np.asarray(tr.disp[a:b])) > 0) * J[:, sigma_column]
    # np.gradient of the acceleration (central inside, one-sided at the log's two ends), × rate
    acc = tr.acceleration
    k = np.arange(a, b)
    up, dn = np.minimum(k + 1, n - 1), np.maximum(k - 1, 0)
    g = acc[up] - acc[dn]
    inner = (k > 0) & (k < n - 1)
    g[inner] /= 2.0
    C[:, q + 1] = g * prep.sample_rate_hz * w
    C[:, q + 2] = inertia_rows(prep, a, b, win.fr, f_c, inertia_scale(prep) if amax is None else amax)
    return C


def _shift_sel(q: int) -> np.ndarray:
    """The columns of :func:`check_columns` that the shift verdict regresses on: Z and inertia
    (in :func:`shift_columns`' order)."""
    return np.r_[np.arange(q), q + 2]


def windowed_cross(wp, blind: np.ndarray, sigma: float, f_c: float, sigma_column: int | None) -> tuple[np.ndarray, bool]:
    """JᵀC (k, columns of :func:`check_columns`) over the log, one window of ``wp``
    (:class:`identification.moments.WindowPass`) at a time, J's ``blind`` columns zero; and
    whether every feature is finite."""
    acc = CrossSums(wp.prep, wp.fb, sigma, f_c, sigma_column)
    for win in wp:
        acc.add(win, np.where(blind[None, :], 0.0, win.J))
    return acc.JtC, acc.finite


class CrossSums:
    """:func:`windowed_cross`'s sums a window at a time (``add``): a pass that forms the windows
    anyway (the checks' linearisation, :func:`identification.report.windowed_linearisation`) adds
    them there instead of a pass of its own.  ``JtC`` None until a window is added."""

    def __init__(self, prep, fb: np.ndarray, sigma: float, f_c: float, sigma_column: int | None):
        self.prep, self.fb, self.sigma, self.f_c, self.sigma_column = prep, fb, sigma, f_c, sigma_column
        self.setup, self.amax = feature_setup(prep), inertia_scale(prep)
        self.sel = _shift_sel(feature_count())
        self.JtC: np.ndarray | None = None
        self.finite = True

    def add(self, win, J: np.ndarray) -> None:
        C = check_columns(self.prep, win, self.fb, self.sigma, self.f_c, self.setup, self.sigma_column, J, self.amax)
        self.finite = self.finite and bool(np.isfinite(C[:, self.sel]).all())
        part = sum(J[a:a + MATMUL_ROWS].T @ C[a:a + MATMUL_ROWS] for a in range(0, J.shape[0], MATMUL_ROWS))  # one thread per product
        self.JtC = part if self.JtC is None else self.JtC + part


def windowed_tilde(wp, blind: np.ndarray, M: np.ndarray, sigma: float, f_c: float, sigma_column: int | None, uniq: np.ndarray,
                   null: np.ndarray | None = None) -> dict:
    """The moments of C̃ = C − JM (:func:`check_columns`, M = H⁻¹JᵀC), formed row by row one window
    at a time: per block of ``uniq`` the Z and inertia part's (:func:`_shift_sel`, q + 1 columns)
    C̃_gᵀC̃_g ``A`` (G, q + 1, q + 1) and C̃_gᵀr_g ``c`` (G, q + 1), whether the block has a non-zero
    residual ``nz_r`` (G,) and non-zero C̃ columns ``nz_z`` (G, q + 1);
    over the log C̃ᵀC̃ ``gram``, C̃ᵀr ``cr``, the column sums of squares of C̃ ``ss`` and of C ``raw_sq``,
    and rᵀr ``rr``; given the filter null's residual ``null`` (n,), :func:`null_residual`, per block
    C̃_gᵀe_g of that part ``ce`` (G, q + 1)."""
    from .moments import block_index, dot, runs

    prep, fb = wp.prep, wp.fb
    setup, amax = feature_setup(prep), inertia_scale(prep)
    q, G = feature_count(), uniq.size
    sel = _shift_sel(q)
    qs, qc = sel.size, q + 3
    blocks = prep.blocks if prep.blocks is not None else np.zeros(wp.n, np.int64)
    out = {"A": np.zeros((G, qs, qs)), "c": np.zeros((G, qs)), "nz_r": np.zeros(G, bool), "nz_z": np.zeros((G, qs), bool),
           "gram": np.zeros((qc, qc)), "cr": np.zeros(qc), "ss": np.zeros(qc), "raw_sq": np.zeros(qc), "rr": 0.0}
    if null is not None:
        out["ce"] = np.zeros((G, qs))
    for win in wp:
        J = np.where(blind[None, :], 0.0, win.J)
        if "Hg" not in out:
            out["Hg"], out["S"] = np.zeros((G, J.shape[1], J.shape[1])), np.zeros((G, J.shape[1]))
        C = check_columns(prep, win, fb, sigma, f_c, setup, sigma_column, J, amax)
        out["raw_sq"] += np.sum(C * C, axis=0)
        Ct = C - tall_matmul(J, M)
        r = win.r
        for g, a, b in runs(block_index(blocks, win.a, win.b, uniq)):  # each move's rows of the window
            X, rg = Ct[a:b], r[a:b]
            P, cp = X.T @ X, X.T @ rg
            out["Hg"][g] += J[a:b].T @ J[a:b]  # (the σ jackknife's moments: _statistical_half_width)
            out["S"][g] += J[a:b].T @ rg
            out["A"][g] += P[np.ix_(sel, sel)]
            out["c"][g] += cp[sel]
            if null is not None:
                out["ce"][g] += X[:, sel].T @ null[win.a + a:win.a + b]
            out["gram"] += P
            out["cr"] += cp
            out["nz_r"][g] |= bool(np.any(rg != 0))
            out["nz_z"][g] |= np.any(X[:, sel] != 0, axis=0)
        out["rr"] += dot(r, r)
    out["ss"] = np.diag(out["gram"]).copy()
    return out


def structure_check_moments(H: np.ndarray, JtC: np.ndarray, tilde: dict, samples: float) -> dict:
    """:func:`structure_check` from the moments of a long log (:func:`windowed_cross`,
    :func:`windowed_tilde`): the same statistics, the sums in another order."""
    q = feature_count()
    Hinv = np.linalg.pinv(H, rcond=1e-12, hermitian=True)
    scale = np.sqrt(tilde["ss"][:q])
    keep = scale > 1e-9 * max(scale.max(initial=0.0), 1e-300)
    sk = scale[keep]
    used = tilde["nz_r"] | np.any(tilde["nz_z"][:, :q][:, keep], axis=1)  # blocks without used samples drop out
    p_, G = int(keep.sum()), int(used.sum())
    Ag = (tilde["A"][used][:, :q, :q][:, keep][:, :, keep] / np.outer(sk, sk)).reshape(G, p_, p_)
    cg = (tilde["c"][used][:, :q][:, keep] / sk).reshape(G, p_)
    moments = (Ag, cg)
    rr = tilde["rr"]
    out = {"statistic": 0.0, "p_value": 1.0, "explained_fraction": 0.0, "shift_u": np.zeros(H.shape[0]), "features": 0}
    state = np.arange(q)[keep] < STATE_FEATURES
    p = int(state.sum())
    if p:
        beta, Fstat, d2 = _state_wald(Ag, cg, state)
        b = np.zeros(q)
        b[np.flatnonzero(keep)[state]] = beta / scale[keep][state]
        fitted2 = float(b @ tilde["gram"][:q, :q] @ b)  # ‖Z̃β‖²
        out.update(statistic=Fstat, p_value=f_sf(Fstat, p, d2), explained_fraction=fitted2 / max(rr, 1e-300),
                   shift_u=Hinv @ (JtC[:, :q] @ b), features=p)
    ho = heldout_misfit(np.zeros((0, cg.shape[1])), np.zeros(0), np.zeros(0, np.int64), moments)
    ho["heldout_explained_fraction"] = ho["removed_N2"] / max(rr, 1e-300)
    out.update(misfit_rms_N=math.sqrt(max(ho.pop("removed_N2"), 0.0) / max(samples, 1.0)), **ho)
    # the shift verdict's columns (Z and inertia), as _partialled_moments forms them for a whole-array log
    sel = _shift_sel(q)
    xs = np.sqrt(tilde["ss"][sel])
    xkeep = xs > 1e-9 * max(xs.max(initial=0.0), 1e-300)
    xused = tilde["nz_r"] | np.any(tilde["nz_z"][:, xkeep], axis=1)
    px, Gx = int(xkeep.sum()), int(xused.sum())
    Ax = (tilde["A"][xused][:, xkeep][:, :, xkeep] / np.outer(xs[xkeep], xs[xkeep])).reshape(Gx, px, px)
    cx = (tilde["c"][xused][:, xkeep] / xs[xkeep]).reshape(Gx, px)
    ex = (tilde["ce"][xused][:, xkeep] / xs[xkeep]).reshape(Gx, px) if "ce" in tilde else None
    out["shift_tests"] = shift_tests(Ax, cx, xkeep, (Hinv @ JtC[:, sel])[:, xkeep] / xs[xkeep], ex)
    out["sigma_statistical_half_width"] = _statistical_half_width(tilde.get("Hg", np.zeros((0, 1, 1))), tilde.get("S", np.zeros((0, 1))))
    return out


def residual_follows_moments(tilde: dict) -> dict:
    """:func:`residual_follows` from the moments of a long log (:func:`windowed_tilde`)."""
    q = feature_count()
    groups = {"prerolling": np.arange(STATE_FEATURES), "velocity": np.arange(STATE_FEATURES, q),
              "direction": np.array([q]), "jerk": np.array([q + 1])}
    out = {}
    rr = max(tilde["rr"], 1e-300)
    for name, idx in groups.items():
        scale = np.sqrt(tilde["ss"][idx])
        keep = scale > 1e-9 * max(float(np.sqrt(tilde["raw_sq"][idx]).max(initial=0.0)), 1e-300)
        if not keep.any():
            out[name] = 0.0
            continue
        ik, sk = idx[keep], scale[keep]
        A = tilde["gram"][np.ix_(ik, ik)] / np.outer(sk, sk)
        c = tilde["cr"][ik] / sk
        beta = np.linalg.pinv(A, rcond=1e-12, hermitian=True) @ c
        out[name] = float(beta @ A @ beta) / rr
    return out
