"""The engine's speed changes keep its numbers: the float64 exp of the Dahl update, the vector width."""

import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from niasa_jax.models.friction.dahl import dahl_step, exp_neg

ROOT = Path(__file__).resolve().parents[1]


def test_exp_neg_within_one_ulp_of_libm():
    """Against NumPy's (glibc's) exp, on a grid of [0, 40] and a log grid down to 1e-20; beyond 40
    1 − e^{−a} is exactly 1 either way; the gradient is −e^{−a}."""
    a = np.concatenate([np.linspace(0.0, 40.0, 400_001), np.logspace(-20, np.log10(40.0), 200_000)])
    # the log grid's end is 10**log10(40), which rounds to 40.000000000000014 with some libm's pow:
    # past the clamp, checked below with 1 - e^{-a}; this check's domain is [0, 40]
    a = a[a <= 40.0]
    got = np.asarray(jax.jit(exp_neg)(a))
    ref = np.exp(-a)
    assert np.max(np.abs(got - ref) / np.spacing(ref)) <= 1.0
    big = np.array([40.0, 40.5, 100.0, 1e6])
    np.testing.assert_array_equal(1.0 - np.asarray(exp_neg(big)), 1.0 - np.exp(-big))
    g = jax.vmap(jax.grad(lambda x: exp_neg(x)))(jnp.asarray([0.0, 0.3, 5.0]))
    np.testing.assert_allclose(g, -np.exp(-np.array([0.0, 0.3, 5.0])), rtol=1e-15)
    # float32 keeps XLA's exp
    np.testing.assert_array_equal(exp_neg(jnp.float32(0.7)), jnp.exp(-jnp.float32(0.7)))


def test_dahl_step_matches_the_closed_form():
    """F' = sF_C − (sF_C − F0) e^{−σ|dx|/F_C} (eqs. 20–23) in NumPy, over both directions and saturation."""
    rng = np.random.default_rng(0)
    f0 = rng.uniform(-0.62, 0.62, 10_000)
    dx = rng.normal(0, 1e-7, 10_000) * rng.choice([1e-3, 1.0, 1e3], 10_000)
    sigma, fc = 8e6, 0.62
    s = np.sign(dx)
    ref = s * fc - (s * fc - f0) * np.exp(-sigma * np.abs(dx) / fc)
    got = np.asarray(jax.jit(dahl_step)(f0, dx, sigma, fc))
    np.testing.assert_allclose(got, np.where(dx == 0, f0, ref), rtol=0, atol=4e-16)


_RUN = """
import sys, numpy as np, jax
jax.config.update("jax_enable_x64", True)
from niasa_jax.config import load_config
from niasa_jax.engine.batch import build_study, run_trials
out = {}
for prec in ("float64", "float32"):
    cfg = load_config(overrides={"sim": {"precision": prec, "record_s": 0.2}})
    study, dyn = build_study(cfg, "niasa")
    r = run_trials(study, dyn, np.asarray(cfg["sim"]["tolerances_nm"], float) * 1e-9, 5, np.arange(1024))
    out.update({f"{prec}_{k}": r[k] for k in ("final_position", "settle_index", "reversals", "peak_overshoot")})
np.savez(sys.argv[1], **out)
"""


def test_512_bit_vectors_give_the_same_bits(tmp_path):
    """``niasa`` prefers 512-bit vectors on AVX-512 hosts (cli.configure_jax_host): the same trials with
    XLA's default width and with 512 bits, in two processes, are identical bit for bit."""
    runs = {}
    for width in ("default", "512"):
        flags = "--xla_force_host_platform_device_count=2"
        if width == "512":
            flags += " --xla_cpu_prefer_vector_width=512"
        out = tmp_path / f"{width}.npz"
        env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
        subprocess.run([sys.executable, "-c", _RUN, str(out)], check=True, env=env, cwd=ROOT)
        runs[width] = np.load(out)
    for k in runs["default"].files:
        np.testing.assert_array_equal(runs["512"][k], runs["default"][k], err_msg=k)
