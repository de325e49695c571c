"""The simulation-error fit check (identification.simfit.misfit_moments, fit_check): its floor is
the expectation of the windows' residual under the model (quantisation plus force noise through the
plant, less what each window's 3 local states absorb), checked here by Monte Carlo in plain NumPy
(residual maker by least squares, not the SVD the package uses)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from identification.simfit import FIT_CHECK_REL_F_C, fit_check, misfit_moments


def _problem(rng, J=150, n=9):
    B = rng.normal(size=(J, n, 3))
    G = np.tril(rng.normal(size=(J, n, n))) * 4.0  # causal: a sample sees the forces before it
    return B, G


def _residual_maker(B):
    n = B.shape[1]
    return np.stack([np.eye(n) - b @ np.linalg.lstsq(b, np.eye(n), rcond=None)[0] for b in B])


def test_floor_is_the_residual_expectation_and_variance_under_the_model():
    rng = np.random.default_rng(5)
    B, G = _problem(rng)
    J, n, _ = B.shape
    s = 0.3  # force noise [N]
    M = _residual_maker(B)
    K = 2000
    e = rng.normal(scale=math.sqrt(1.0 / 12.0), size=(K, J, n))
    nu = rng.normal(scale=s, size=(K, J, n))
    r = np.einsum("jab,kjb->kja", M, e + np.einsum("jab,kjb->kja", G, nu))
    T = np.sum(r * r, axis=(1, 2))
    mom = misfit_moments(r[0], B, [(0, G[:70]), (70, G[70:])], rng.normal(size=(J, n)))
    assert mom["A0"] == J * (n - 3) and mom["N"] == J * n
    E = mom["A0"] / 12.0 + s * s * mom["A1"]
    var = 2.0 * (mom["A0"] / 144.0 + s * s * mom["A1"] / 6.0 + s**4 * mom["A2"])
    assert abs(T.mean() - E) < 4.0 * math.sqrt(var / K), (T.mean(), E)
    assert abs(T.var() / var - 1.0) < 0.15, (T.var(), var)


def test_verdict_passes_noise_and_measures_a_misfit():
    rng = np.random.default_rng(6)
    B, G = _problem(rng)
    J, n, _ = B.shape
    s = 0.3
    M = _residual_maker(B)
    r0 = np.einsum("jab,jb->ja", M, rng.uniform(-0.5, 0.5, (J, n)) + np.einsum("jab,jb->ja", G, rng.normal(scale=s, size=(J, n))))
    noise = {"noise_std_N": s, "floor_N2": 1.0, "floor_se_N2": 0.02}
    sigma, f_c, q = 8e6, 0.62, 61e-12  # 1 count of misfit = sigma q / F_C = 0.079 % of F_C
    x = rng.normal(size=(J, n))
    ok = fit_check(misfit_moments(r0, B, [(0, G)], x), noise, sigma, f_c, q)
    assert ok["passed"] and ok["lower_bound"] == 0.0, ok
    # a deterministic misfit of 40 counts rms beyond the local states: 3.1 % of F_C as a force
    d = np.einsum("jab,jb->ja", M, np.sin(np.arange(n))[None, :] * np.linspace(1, 2, J)[:, None])
    d *= 40.0 / math.sqrt(np.mean(d * d))
    bad = fit_check(misfit_moments(r0 + d, B, [(0, G)], x), noise, sigma, f_c, q)
    assert not bad["passed"] and "does not explain" in bad["verdict"], bad
    assert abs(bad["unexplained_rms_counts"] / 40.0 - 1.0) < 0.05, bad
    assert bad["value"] == pytest.approx(bad["unexplained_rms_counts"] * sigma * q / f_c, rel=1e-12)
    assert bad["lower_bound"] > FIT_CHECK_REL_F_C
