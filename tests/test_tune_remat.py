"""Segment checkpointing of a scan (niasa_jax.engine.remat, what `niasa tune --ad reverse` uses):
the same values bit for bit without AD, and the gradient of a nonlinear recursion against its
hand-written adjoint and central differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from niasa_jax.engine import remat


def _body(theta):
    a, b = theta[0], theta[1]

    def body(x, k):
        x = a * x + b * jnp.sin(x) + 0.01 * k
        return x, x * x

    return body


def _loss(theta, mode, n=53):
    xs = jnp.arange(n, dtype=jnp.float64)
    x, ys = remat.scan(_body(theta), jnp.asarray(0.3, jnp.float64), xs, mode)
    return x + jnp.sum(ys), ys


def _adjoint_numpy(theta, n=53):
    """d/dθ (x_N + Σ x_k²) of x_k = a x_{k-1} + b sin x_{k-1} + 0.01 k by a backward sweep written out."""
    a, b = theta
    x = [0.3]
    for k in range(n):
        x.append(a * x[-1] + b * np.sin(x[-1]) + 0.01 * k)
    lam, ga, gb = 1.0, 0.0, 0.0  # λ = dL/dx_k, from k = n down
    for k in range(n, 0, -1):
        lam = lam + 2.0 * x[k]  # Σ x_k² term
        ga, gb = ga + lam * x[k - 1], gb + lam * np.sin(x[k - 1])
        lam = lam * (a + b * np.cos(x[k - 1]))
    return np.array([ga, gb])


@pytest.mark.parametrize("mode", [7, 60])  # segments with a tail; one segment longer than the scan
def test_checkpointed_scan_same_bits_and_gradient_as_the_adjoint(mode):
    with jax.enable_x64(True):
        theta = jnp.asarray([0.9, 0.05])
        ref, ref_ys = jax.jit(lambda t: _loss(t, 0))(theta)
        got, got_ys = jax.jit(lambda t, m=mode: _loss(t, m))(theta)
        assert float(got) == float(ref)  # without AD: the plain scan, bit for bit
        np.testing.assert_array_equal(np.asarray(got_ys), np.asarray(ref_ys))
        g = np.asarray(jax.jit(jax.grad(lambda t, m=mode: _loss(t, m)[0]))(theta))
        adj = _adjoint_numpy(np.asarray(theta))
        np.testing.assert_allclose(g, adj, rtol=1e-12)
        h = 1e-6
        fd = [(float(_loss(theta.at[j].add(h), 0)[0]) - float(_loss(theta.at[j].add(-h), 0)[0])) / (2 * h) for j in range(2)]
        np.testing.assert_allclose(g, fd, rtol=1e-6)


def test_segment_length_is_the_rounded_square_root():
    assert [remat.segment_length(n) for n in (1, 4, 2400, 4000, 8000)] == [2, 2, 49, 63, 89]
