"""The Levenberg–Marquardt step's normal equations accumulated over windows of the log
(identification.fit.windowed_normal_equations: memory bounded by the window, not by the log's
length) equal the whole-array JᵀJ, Jᵀr, rᵀr of the residual Jacobian, and a fit with them equals
the whole-array fit."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from identification import fit as F
from identification import inverse_dynamics as M


def _traj(seed: int, n: int) -> M.Trajectory:
    """A synthetic log's trajectory: a quantised random walk driving the friction state, random
    derivatives and force, a gap of zero weight and zero-weight ends."""
    rng = np.random.default_rng(seed)
    x = np.cumsum(rng.normal(0, 20e-9, n) * (rng.uniform(size=n) < 0.7))
    x = 61e-12 * np.round((x + 0.05) / 61e-12)
    w = np.ones(n)
    w[:7] = w[-7:] = 0.0
    w[n // 3:n // 3 + 50] = 0.0
    return M.Trajectory(*M.branches(x, refine=True), velocity=rng.normal(0, 1e-3, n), acceleration=rng.normal(0, 0.1, n),
                        force=rng.normal(0, 0.5, n), weight=w, smooth_c=np.float64(M.SMOOTH_C))


def _scale() -> F.Scale:
    return F.Scale(*(jnp.asarray(v) for v in (8e6, 0.62, 1.8, 300.0, 0.0, 0.0, 0.62, 0.3)))


@pytest.mark.slow  # ~7 s, nearly all compilation
@pytest.mark.parametrize("window", [700])  # several windows, the last one partial
def test_windowed_normal_equations_equal_the_whole_array_sums(window):
    tr = jax.tree.map(jnp.asarray, _traj(0, 3000))
    mask, fixed = jnp.ones(5, bool), jnp.zeros(5)
    th = jnp.array([0.1, -0.05, 0.02, 0.3, -0.2])
    r, J = jax.jit(F.residual_jacobian)(th, tr, _scale(), mask, fixed)
    v, g, H = jax.jit(F.normal_equations, static_argnames="window")(th, tr, _scale(), mask, fixed, window=window)
    r, J = np.asarray(r), np.asarray(J)
    assert np.isclose(float(v), float(r @ r), rtol=1e-12, atol=0)
    d = np.sqrt(np.diag(J.T @ J))
    np.testing.assert_allclose(np.asarray(g) / d, (J.T @ r) / d, rtol=0, atol=1e-12 * np.sqrt(r @ r))
    np.testing.assert_allclose(np.asarray(H) / np.outer(d, d), (J.T @ J) / np.outer(d, d), rtol=0, atol=1e-12)


@pytest.mark.slow
def test_lm_fit_over_windows_equals_the_whole_array_fit():
    from identification.api import _as_log, prepare_log

    prep = prepare_log(_as_log("data/example.mcap", {}))
    opts = F.FitOptions(starts=2)
    mask, fixed = jnp.asarray(opts.fit_mask()), jnp.asarray(opts.fixed_values())
    _, scale, _ = F.initial_guess(prep, opts)
    data = (jax.tree.map(jnp.asarray, prep.traj), F.Scale(*(jnp.asarray(np.asarray(x)) for x in scale)), mask, fixed)
    th0 = F.start_points(opts.starts, opts.fit_mask())[None]
    windowed = F.Problem(F.objective, F.residual_jacobian, functools.partial(F.normal_equations, window=4096))
    assert prep.traj.weight.size > 4096 * 8  # many windows
    whole, _ = F.run_lm(F.DAHL, opts, th0, lambda i: data, "whole")
    win, _ = F.run_lm(windowed, opts, th0, lambda i: data, "windows")
    assert np.all(np.asarray(whole.done)) and np.all(np.asarray(win.done))
    np.testing.assert_allclose(np.asarray(win.theta), np.asarray(whole.theta), rtol=0, atol=1e-10)  # θ ~ log p: relative
    np.testing.assert_allclose(np.asarray(win.value), np.asarray(whole.value), rtol=1e-10)
