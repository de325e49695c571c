"""Section V error dynamics (niasa_jax.paper): closed forms, convergence order, independent references."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import figcheck
from niasa_jax.studies import error_dynamics as P
from niasa_jax.plots import error_dynamics as PP
from niasa_jax.errors import NiasaError
from reference_servo import dahl_step

TAB = P.TableI()
TOL = jnp.array([1e-9, 3e-9, 10e-9])
# Shared scan lengths: n_steps is static, so reusing a few lengths keeps compilations (and the
# test time) down.
N_ML = 4000  # massless runs
N_M = 3000  # runs with mass (30 ms at h = 10 µs)


def _ivp_direct(p: P.TableI, delta: float, t_eval: np.ndarray):
    """Eq. 3 + eq. 17 + Dahl ODE with solve_ivp (DOP853, rtol 1e-12), restarted at every reversal.

    Between reversals sgn(ẋ) = s is a constant, so each segment is smooth; the event ẋ = 0 ends
    the segment and the next one starts from the same state with s -> -s (force continuous).
    """
    sig = p.sigma_hat * (1 + delta)

    def f(t, z, s):
        x, v, i, fr, fh = z
        e = -x
        u = i + p.k_p * e - p.k_d * v
        kh = p.sigma_hat * (1 - s * fh / p.f_c)
        return [v, (u - fr) / p.m, (kh + p.k_p) * e / p.tau_d, sig * (1 - s * fr / p.f_c) * v, kh * v]

    def ev(t, z, s):
        return s * z[1]

    ev.terminal, ev.direction = True, -1
    z = [-p.e0, 0.0, p.f0 - p.k_p * p.e0, p.f0, p.f0_hat]
    s, t0, t_end = 1.0, 0.0, t_eval[-1] * (1 + 1e-12)
    ts, es, fs, n_rev = [], [], [], 0
    while True:
        te = t_eval[t_eval >= t0]
        sol = solve_ivp(f, (t0, t_end), z, method="DOP853", rtol=1e-12,
                        atol=[1e-21, 1e-18, 1e-15, 1e-15, 1e-15], args=(s,), events=ev, t_eval=te)
        ts.append(sol.t)
        es.append(-sol.y[0])
        fs.append(sol.y[3])
        if sol.status != 1:
            break
        t0, z, s, n_rev = sol.t_events[0][0], sol.y_events[0][0], -s, n_rev + 1
    return np.concatenate(ts), np.concatenate(es), np.concatenate(fs), n_rev


def test_massless_delta0_is_ideal_exponential():
    # δ = 0 and F0 = F̂0: true and model stiffness are identical, so ė = −e/τ_d exactly (eq. 14).
    tr, mt = P.simulate(TAB, 0.0, N_ML, 1e-5, TOL, mass=False)
    t, e = np.asarray(tr.t), np.asarray(tr.e)
    ideal = TAB.e0 * np.exp(-t / TAB.tau_d)
    assert np.max(np.abs(e - ideal) / ideal) < 1e-10  # measured 3.7e-12 (RK4 truncation, h/τ = 2.5e-3)
    assert int(mt.n_rev) == 0
    # settling of the ideal exponential: τ ln(e0/tol)
    assert P.settling_ms(t, e, 1e-9) == pytest.approx(4.0 * math.log(62.5), rel=1e-6)  # linear interpolation between samples


def _order(values):
    d1, d2 = abs(values[0] - values[1]), abs(values[1] - values[2])
    return math.log2(d1 / d2)


def test_rk4_fourth_order_smooth_massless():
    # δ = 1: the stiffness ratio changes along the branch (a smooth nonlinear case).  Same n_steps
    # for every h (one compilation); compare e at the common time T = 20 ms.
    vals = [float(P.simulate(TAB, 1.0, N_ML, h, TOL, mass=False)[0].e[int(round(0.02 / h))]) for h in (4e-4, 2e-4, 1e-4)]
    assert 3.7 < _order(vals) < 4.3


def test_rk4_fourth_order_with_mass_through_reversals():
    # Step splitting at the located reversal keeps 4th order although the stiffness jumps there.
    # T = 30 ms: 16 reversals at δ = −0.5.
    vals, revs = [], []
    for h in (4e-5, 2e-5, 1e-5):
        k = int(round(0.03 / h))
        tr, _ = P.simulate(TAB, -0.5, N_M, h, TOL, mass=True)
        vals.append(float(tr.e[k]))
        revs.append(int(np.sum(np.diff(np.asarray(tr.s)[: k + 1]) != 0)))
    assert revs[0] == revs[1] == revs[2] == 16
    assert 3.7 < _order(vals) < 4.3


@pytest.mark.parametrize("delta", [-0.5, 0.0, 1.0])
def test_third_order_model_matches_direct_and_solve_ivp(delta):
    h, n = 1e-5, N_M
    tr, mt = P.simulate(TAB, delta, n, h, TOL, mass=True)
    _, e_direct = P.simulate_direct(TAB, delta, n, h)
    t_eval = np.arange(301) * 1e-4
    t_ref, e_ref, f_ref, n_rev = _ivp_direct(TAB, delta, t_eval)
    k = np.round(t_ref / h).astype(int)
    e3 = np.asarray(tr.e)[k]
    # third-order branch model vs eq. 3 + eq. 17 (solve_ivp with reversal events): measured ≤ 1.5e-16 m
    assert np.max(np.abs(e3 - e_ref)) < 1e-15
    assert int(mt.n_rev) == n_rev
    # the force carried on the branches equals the integrated Dahl ODE: branch switching is right
    assert np.max(np.abs(np.asarray(tr.force)[k] - f_ref)) < 5e-9  # measured 1.2e-9 N (= 2σ × 1e-16 m)
    # fixed-step RK4 on the Dahl ODE state (kink at ẋ = 0: low order at reversals): measured ≤ 1.6e-11 m
    assert np.max(np.abs(np.asarray(e_direct)[k] - e_ref)) < 3e-11


def test_branch_switch_conserves_force():
    tr, mt = P.simulate(TAB, -0.5, N_M, 1e-5, TOL, mass=True)
    s, f, fh, e = (np.asarray(a) for a in (tr.s, tr.force, tr.force_hat, tr.e))
    k = np.nonzero(np.diff(s) != 0)[0]  # steps containing a reversal
    assert len(k) == int(mt.n_rev) > 5
    e_b = np.asarray(tr.e_b)
    sig = TAB.sigma_hat * 0.5
    # |ΔF| over a step is bounded by the Dahl stiffness (≤ 2σ) times the path length, which for a
    # reversal step runs e_j -> e_b (new branch origin) -> e_{j+1}: no jump at the switch.
    path = np.abs(e_b[k + 1] - e[k]) + np.abs(e[k + 1] - e_b[k + 1])
    assert np.all(np.abs(f[k + 1] - f[k]) <= 2 * sig * path * (1 + 1e-9) + 1e-15)
    assert np.all(np.abs(fh[k + 1] - fh[k]) <= 2 * TAB.sigma_hat * path * (1 + 1e-9) + 1e-15)
    # ... while the stiffness does jump, from σ*(1 − s F/F_C) to σ*(1 + s F/F_C) (s = old direction):
    # by 2σ*|F|/F_C: here |F| ≈ 0.1–0.2 N at every reversal, a 20–40 % stiffness jump.
    f_at = np.array([float(P.branch_force(e_b[j + 1], e[j], f[j], s[j], sig, TAB.f_c)[0]) for j in k])
    _, k_after = P.branch_force(e_b[k + 1], e_b[k + 1], f_at, s[k + 1], sig, TAB.f_c)
    k_before = sig * (1 - s[k] * f_at / TAB.f_c)
    np.testing.assert_allclose(np.asarray(k_after) + k_before, 2 * sig, rtol=1e-12)
    assert np.all(np.abs(np.asarray(k_after) - k_before) > 0.1 * sig)


def test_step_switches_branch_with_old_branch_force():
    # One step across a reversal: the new branch's F_b, F̂_b are the old branches' values at e_b.
    tr, _ = P.simulate(TAB, 0.0, N_M, 1e-5, TOL, mass=True)
    s = np.asarray(tr.s)
    j = int(np.nonzero(np.diff(s) != 0)[0][0])
    # rebuild the carry at sample j by stepping the step function alone
    c = _carry_after(j)
    c1 = _advance(c, 1)
    assert float(c1.br.s) == -float(c.br.s)
    f_old, _ = P.branch_force(c1.br.e_b, c.br.e_b, c.br.f_b, c.br.s, TAB.sigma_hat, TAB.f_c)
    fh_old, _ = P.branch_force(c1.br.e_b, c.br.e_b, c.br.fh_b, c.br.s, TAB.sigma_hat, TAB.f_c)
    assert float(c1.br.f_b) == pytest.approx(float(f_old), abs=1e-15)
    assert float(c1.br.fh_b) == pytest.approx(float(fh_old), abs=1e-15)
    # the single step reproduces the scan
    assert float(c1.y[0]) == pytest.approx(float(tr.e[j + 1]), abs=1e-20)


@jax.jit
def _advance(c: P.Carry, j) -> P.Carry:
    return jax.lax.fori_loop(0, j, lambda _, c: P.step(c, TAB, jnp.asarray(0.0), jnp.asarray(1e-5), TOL, True), c)


def _carry_after(j: int) -> P.Carry:
    return _advance(P.initial_carry(TAB, TOL, True), j)


DELTAS, TAUS = [-0.5, 0.0, 1.0], [4e-3, 10e-3]


@pytest.fixture(scope="module")
def batch():
    return P.simulate_batch(TAB, DELTAS, TAUS, N_M, 1e-5, TOL, mass=True)


def test_vmap_equals_loop(batch):
    tr, mt = batch
    for i, d in enumerate(DELTAS):
        for j, tau in enumerate(TAUS):
            tr1, mt1 = P.simulate(TAB._replace(tau_d=tau), d, N_M, 1e-5, TOL, mass=True)
            np.testing.assert_allclose(np.asarray(tr.e)[i, j], np.asarray(tr1.e), rtol=1e-13, atol=1e-20)  # 1e-11 nm: XLA fusion differs under vmap
            assert int(mt.n_rev[i, j]) == int(mt1.n_rev)


def test_settling_trace_and_carry_agree(batch):
    tr, mt = batch
    carry_ms = P.metrics_settling_ms(mt)
    n_none = 0
    for i in range(len(DELTAS)):
        for j in range(len(TAUS)):
            for k, tol in enumerate(np.asarray(TOL)):
                ms = P.settling_ms(np.asarray(tr.t)[i, j], np.asarray(tr.e)[i, j], float(tol))
                if ms is None:
                    n_none += 1
                    assert np.isnan(carry_ms[i, j, k])
                else:
                    assert ms == pytest.approx(float(carry_ms[i, j, k]), abs=1e-9)
    assert 0 < n_none < carry_ms.size  # both settled and not-yet-settled cases in 30 ms
    # not settled within a too-short horizon -> None / NaN
    assert P.settling_ms(np.array([0.0, 1.0]), np.array([5e-9, 4e-9]), 1e-9) is None
    assert P.settling_ms(np.array([0.0, 1.0]), np.array([5e-10, 4e-10]), 1e-9) == 0.0


def test_error_dynamics_results_structure_and_keys():
    r = P.error_dynamics_results(["-0.5", "0"], 4.0, ["1", "10"], horizon_ms=20.0)
    assert set(r) >= {"tau_ms", "massless", "with_mass"}
    assert r["tau_ms"] == 4.0
    assert set(r["massless"]) == {"-0.5", "0"} and set(r["massless"]["0"]) == {"1", "10"}
    assert r["massless"]["0"]["1"] == pytest.approx(4.0 * math.log(62.5), rel=1e-6)  # linear interpolation between samples
    assert r["with_mass"]["-0.5"]["1"] is None  # still ringing at 20 ms (settles at ~53 ms)
    assert r["with_mass"]["-0.5"]["10"] is not None
    with pytest.raises(NiasaError):
        P.error_dynamics_results(["-1"], 4.0, ["1"])


def test_massless_robust_stability_grid():
    deltas = np.array([-0.95, -0.5, 0.0, 1.0, 4.0, 10.0])
    r = P.massless_stability(deltas, 4e-3, horizon=0.08)
    assert np.all(r["converged"]) and np.all(r["monotone"])


def test_figures_plot_their_data(tmp_path, batch, monkeypatch):
    """What each Section V figure plots, against references: Fig. 3's loop against the Dahl branch
    formula (eqs. 20/21, tests/reference_servo.py); Fig. 7's δ = 0 trace against the closed form
    e0 e^{-t/τ_d} (eq. 14, exact when massless); the traces and map passed in; and the PNGs' pixel
    sizes (figsize × dpi) with ink on them."""
    figs = figcheck.capture(monkeypatch, PP)
    tr, mt = batch  # reuse the batched run (no extra compilation)
    PP.fig3_dahl(tmp_path / "f3.png", n=400)
    PP.fig7_massless(tmp_path / "f7.png", ("0", "1"), horizon_ms=10.0, dt=4e-5)
    e = np.asarray(tr.e)[:, 0]
    PP.plot_error_traces(tmp_path / "f8.png", np.asarray(tr.t)[0, 0], {f"δ = {d}": e[i] for i, d in enumerate(DELTAS)},
                         4.0, TAB.e0, "with mass")
    rmap = P.ringing_summary(mt, DELTAS, TAUS, 0.03, 1.0, TAB.e0)
    assert rmap["status"].shape == (3, 2)
    PP.fig_robust_map(tmp_path / "map.png", rmap)
    assert sorted(figs) == ["f3.png", "f7.png", "f8.png", "map.png"]

    (label, (x_nm, f)), *_ = figcheck.lines(figs["f3.png"]).items()
    x = PP.back_and_forth(400)
    ref = [0.0]
    for dx in np.diff(x):
        ref.append(dahl_step(ref[-1], float(dx), 8e6, 1.0))
    np.testing.assert_allclose(x_nm, 1e9 * x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(f, ref, rtol=0, atol=1e-12)
    assert "σ = 8 N/µm" in label and f.max() > 0.9 and f.min() < -0.6  # the loop reaches both branches

    f7 = figcheck.lines(figs["f7.png"])
    assert [k for k in f7 if not k.startswith("_")] == ["δ = 0", "δ = 1", r"ideal $e_0 e^{-t/\tau_d}$"]
    t_ms, e0_nm = f7["δ = 0"]
    assert t_ms[-1] == pytest.approx(10.0, abs=0.05)
    ideal = 1e9 * TAB.e0 * np.exp(-t_ms / 4.0)
    np.testing.assert_allclose(e0_nm, ideal, rtol=0, atol=2e-8)  # RK4 at 40 us: measured 1.9e-9 nm
    np.testing.assert_allclose(f7[r"ideal $e_0 e^{-t/\tau_d}$"][1], ideal, rtol=1e-14)
    slow = f7["δ = 1"][1]  # a stiffer truth than the model: a slower decay (eq. 35), same start
    assert slow[0] == e0_nm[0] and np.all(slow[1:] > e0_nm[1:])

    f8 = figcheck.lines(figs["f8.png"])
    for i, d in enumerate(DELTAS):
        np.testing.assert_array_equal(f8[f"δ = {d}"][1], 1e9 * e[i])
    img = figs["map.png"].axes[0].get_images()[0].get_array()
    np.testing.assert_array_equal(np.asarray(img), rmap["status"])
    texts = [t.get_text() for t in figs["map.png"].axes[0].texts]
    assert texts == ["—" if not np.isfinite(v) else f"{v:.0f}" for v in np.asarray(rmap["settling_ms"]).ravel()]

    for name, (w_in, h_in) in (("f3.png", (5.5, 4)), ("f7.png", (6, 4)), ("f8.png", (6, 4)),
                               ("map.png", tuple(figs["map.png"].get_size_inches()))):
        assert figcheck.png_check(tmp_path / name) == (round(150 * h_in), round(150 * w_in)), name


def test_dahl_loop_saturates_and_is_continuous():
    x = PP.back_and_forth(400)
    f = PP.dahl_loop(x)
    assert np.all(np.abs(f) <= 1.0 + 1e-12)
    assert np.max(np.abs(np.diff(f))) <= 2 * 8e6 * np.max(np.abs(np.diff(x))) + 1e-12


def test_float32_agrees_with_float64():
    # Error coordinates keep nm-sized numbers, so float32 is usable; run it in a fresh process
    # (this session has x64 enabled by conftest).
    import os
    import subprocess
    import sys

    code = ("import numpy as np; from niasa_jax import paper as P; "
            "tr, mt = P.simulate(P.TableI(), -0.5, 3000, 1e-5, np.array([1e-9]), True); "
            "print(tr.e.dtype, float(tr.e[-1]), int(mt.n_rev))")
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_ENABLE_X64="0")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout.split()
    tr, mt = P.simulate(TAB, -0.5, N_M, 1e-5, TOL, mass=True)
    assert out[0] == "float32"
    assert int(out[2]) == int(mt.n_rev)
    assert abs(float(out[1]) - float(tr.e[-1])) < 1e-13  # measured 2e-15 m (e0 = 6.25e-8 m)
