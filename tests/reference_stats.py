r"""Textbook standard errors of a reduction of paired means, for tests; imports nothing from ``niasa_jax``.

Paired moves i = 1..n, settling times $P_i$ (baseline) and $N_i$ (new controller), reduction
$R = 100(1 - r)$ [%] with $r = \bar N/\bar P$.

* Delta method (first-order Taylor expansion of the ratio of two means about the true means,
  e.g. Cochran, *Sampling Techniques*, ratio estimator): $\hat r - r \approx \frac{1}{\bar P}
  \frac{1}{n}\sum_i (N_i - rP_i)$, hence $\mathrm{se}(\hat r) = s_d/(\sqrt n\,\bar P)$ with $s_d$ the
  sample standard deviation (divisor n − 1) of $d_i = N_i - \hat r P_i$; $\mathrm{se}(R) = 100\,\mathrm{se}(\hat r)$.
* Jackknife (leave one pair out; Efron & Tibshirani ch. 11):
  $\mathrm{se}^2 = \frac{n-1}{n}\sum_i (R_{(i)} - \bar R_{(\cdot)})^2$.  A different estimator, equal
  to the delta method to first order: with n in the hundreds the two agree within a few per cent.
* Unsettled trials (infinite times) under one controller only: each mean is over its own settled
  trials; the linearisation per trial is $w_i = (u^N_i/n_N - r\,u^P_i/n_P)/\bar P$ with
  $u_i = t_i - \bar t$ on settled trials and 0 otherwise, $\mathrm{Var}(\hat r) = \frac{n}{n-1}\sum_i w_i^2$.
"""

from __future__ import annotations

import math

import numpy as np


def delta_se_pct(p, n) -> float:
    """Delta-method standard error [percentage points] of 100 (1 − mean N / mean P), all trials settled."""
    p, n = np.asarray(p, float), np.asarray(n, float)
    r = n.mean() / p.mean()
    d = n - r * p
    s_d = math.sqrt(sum((di - d.mean()) ** 2 for di in d) / (d.size - 1))
    return 100.0 * s_d / (math.sqrt(p.size) * p.mean())


def jackknife_se_pct(p, n) -> float:
    """Leave-one-pair-out jackknife standard error [percentage points] of the same reduction."""
    p, n = np.asarray(p, float), np.asarray(n, float)
    k = p.size
    sp, sn = p.sum(), n.sum()
    loo = 100.0 * (1.0 - (sn - n) / (sp - p))  # each pair left out in turn (the means' n − 1 cancel)
    return math.sqrt((k - 1) / k * np.sum((loo - loo.mean()) ** 2))


def influence_var(tp, tn) -> float:
    """Var(mean_N / mean_P) by the per-trial linearisation with unsettled (inf) trials (module docstring)."""
    tp, tn = np.asarray(tp, float), np.asarray(tn, float)
    k = len(tp)
    sp, sn = np.isfinite(tp), np.isfinite(tn)
    mp, mn = tp[sp].mean(), tn[sn].mean()
    up = np.where(sp, np.where(sp, tp, 0) - mp, 0.0)
    un = np.where(sn, np.where(sn, tn, 0) - mn, 0.0)
    r = mn / mp
    w = (un / sn.sum() - r * up / sp.sum()) / mp
    return k / (k - 1) * np.sum(w ** 2)
