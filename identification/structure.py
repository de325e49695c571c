r"""Model error said out loud: does the force residual still follow the friction state?

A correct friction model leaves residuals (noise, quantisation, filter error) that no function of
the pre-rolling state can predict beyond what the fitted parameters already absorbed.  A wrong one
(Maxwell-slip, LuGre, a Dahl curve of another shape) leaves structure along the hysteresis
curve.  The check regresses the residuals $r$ on feature columns $Z$ of the friction state with
the model's own tangent space $J$ partialled out:

$$\tilde Z = Z - J (J^\top J)^{-1} J^\top Z,\qquad \hat\beta = (\tilde Z^\top\tilde Z)^{-1}\tilde Z^\top r,$$

and tests $\beta = 0$ with the cluster-robust (moves as clusters) Wald statistic, referred to an
$F(p,\,G-p)$ distribution (reported; with ~20 moves and 6 features it has little power), and
measures how much of the residual the features explain.  Features, per sample of a monotone branch
that started at force $F_b$ (in units of the branch's distance to saturation $y_b = 1 - sF_b/F_C$)
and has moved $\xi = \sigma|x - x_b|/F_C$ since:

* $z_0 = \partial F/\partial i$ at $i = 1$ of Dahl's shape factor: $-sF_C\,y\,\xi(\xi/2 - \ln y_b)$
  with $y = y_b e^{-\xi}$ — the score of the one-parameter family ``dahl_shape``;
* $z_j = sF_C\,y_b\,\phi_j(\xi)$, hat functions $\phi_j$ on knots ``KNOTS`` (a free virgin curve).

The linearised shift of every fitted coordinate that the features would cause,
$\Delta u = -(J^\top J)^{-1}J^\top Z\hat\beta$, says how much the estimate depends on the model's
curve shape.  **Misfit dominates** when the features explain more than ``MISFIT_FRACTION`` (half)
of the residual sum of squares — the structured part of the residual outweighs everything else;
under a correct model they explain about (features)/(effective samples), a few percent at most.
σ is then reported **not identified** if its shift also exceeds both its interval's half-width and
``SIGMA_SHIFT_REL`` (the percent level at which σ matters to NIASA's gain).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .intervals import block_scores, f_sf

KNOTS = (0.0, 0.5, 1.0, 2.0, 3.5, 6.0)
MISFIT_FRACTION = 0.5
SIGMA_SHIFT_REL = 0.01


@jax.jit
def _dahl_force_and_starts(sigma, f_c, branch_dx, branch, disp):
    """Dahl force at every sample and at every branch start (one compiled program for any log of
    these shapes; eager scans would compile anew on each call)."""
    from niasa_jax.friction import Dahl

    from .model import branch_starts, friction_branches

    fp = Dahl.params(sigma, f_c)
    return (friction_branches(Dahl(), fp, branch_dx, branch, disp),
            Dahl().force(fp, branch_starts(Dahl(), fp, branch_dx)))


def features(prep, sigma: float, f_c: float) -> np.ndarray:
    """Feature columns Z (n, 1 + len(KNOTS) − 1) of the Dahl pre-rolling state (module docstring)."""
    tr = prep.traj
    fr, fb = (np.asarray(a) for a in _dahl_force_and_starts(jnp.asarray(sigma), jnp.asarray(f_c), jnp.asarray(tr.branch_dx),
                                                             jnp.asarray(tr.branch), jnp.asarray(tr.disp)))
    fb = fb[tr.branch]
    s = np.sign(tr.disp)  # the branch's direction (samples with disp = 0 have all features 0)
    yb = np.clip(1.0 - s * fb / f_c, 1e-12, 2.0)
    xi = sigma * np.abs(tr.disp) / f_c
    y = np.clip(1.0 - s * fr / f_c, 0.0, 2.0)
    cols = [-s * f_c * y * xi * (0.5 * xi - np.log(yb))]
    k = np.asarray(KNOTS)
    for j in range(1, k.size):
        lo, mid = k[j - 1], k[j]
        hi = k[j + 1] if j + 1 < k.size else np.inf
        up = np.clip((xi - lo) / (mid - lo), 0.0, 1.0)
        down = np.clip((hi - xi) / (hi - mid), 0.0, 1.0) if np.isfinite(hi) else np.ones_like(xi)
        cols.append(s * f_c * yb * np.minimum(up, down))
    return np.stack(cols, axis=1) * tr.weight[:, None]


def structure_check(J: np.ndarray, r: np.ndarray, blocks: np.ndarray, Z: np.ndarray) -> dict:
    """Cluster-robust test that the residuals ``r`` do not follow the feature columns ``Z``
    beyond the fitted tangent space ``J``; returns the statistic, p-value, the fraction of the
    residual sum of squares the features explain, and the linearised shift Δu of each fitted
    coordinate."""
    H = J.T @ J
    Hinv = np.linalg.pinv(H, rcond=1e-12, hermitian=True)
    Zt = Z - J @ (Hinv @ (J.T @ Z))
    # drop feature columns that the tangent space or the data do not leave (all zero)
    scale = np.sqrt(np.sum(Zt * Zt, axis=0))
    keep = scale > 1e-9 * max(scale.max(initial=0.0), 1e-300)
    Zt, Zk = Zt[:, keep] / scale[keep], Z[:, keep] / scale[keep]
    p = Zt.shape[1]
    if p == 0:
        return {"statistic": 0.0, "p_value": 1.0, "explained_fraction": 0.0, "shift_u": np.zeros(J.shape[1]), "features": 0}
    A = Zt.T @ Zt
    Ainv = np.linalg.pinv(A, rcond=1e-10, hermitian=True)
    beta = Ainv @ (Zt.T @ r)
    S = block_scores(Zt, r, blocks)
    G = S.shape[0]
    V = Ainv @ (S.T @ S) @ Ainv * (G / max(G - 1, 1))
    W = float(beta @ np.linalg.pinv(V, rcond=1e-12, hermitian=True) @ beta)
    d2 = max(G - p, 1)
    Fstat = W * d2 / (p * max(G - 1, 1))
    fitted = Zt @ beta
    rss = float(r @ r)
    shift = -Hinv @ (J.T @ (Zk @ beta))
    return {"statistic": Fstat, "p_value": f_sf(Fstat, p, d2), "explained_fraction": float(fitted @ fitted) / max(rss, 1e-300),
            "shift_u": shift, "features": int(p), "moves": int(G)}
