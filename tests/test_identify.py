"""Tests of the identifier (identification.inverse_dynamics / fit / report, ``niasa identify``).

Parameter recovery (the ``sims`` fixture) is measured on logs of tests/independent_sim.py, which
shares no code with the package; the project's own simulator (``niasa_jax.logsim``) writes only the
logs of the optimiser tests (gradient, Jacobian, Levenberg–Marquardt against scipy) and of the
force-timing metadata tests, where the log is just input data."""

from __future__ import annotations

import json
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import figcheck
import independent_sim as S
from identification import inverse_dynamics as M
from identification.fit import FitOptions, fit_logs, initial_guess, objective, to_params
from identification.report import analyse, autocorrelation_factor, nominal_block
from niasa_jax.studies.logsim import simulate_log

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EMPS_MCAP = os.path.join(ROOT, "data", "emps.mcap")
PUBLISHED = {"mass": 95.1089, "viscous": 203.5034, "f_c": 20.3935, "force_offset": -3.1648}


def _sim_prep(seed, moves=20, **kw):
    d = simulate_log(moves, seed, force_noise_std=0.01, **kw)
    return M.prepare(d["t"], d["position"], d["force"], quantum_m=61e-12, sample_rate_hz=8000.0), d


def _independent_prep(seed, moves=12, **kw):
    """A log of the independent simulator: micro moves (1 um .. 5 mm) under PID with a 10 %-off
    feedforward mass, 0.01 N force noise, 61 pm encoder, zoh force (as `niasa log` makes)."""
    tr = S.Truth(substeps=32, force_noise_std=0.01, ff_mass=1.1 * kw.get("mass", 1.8), **kw)
    res = S.simulate(tr, S.micro_moves(np.random.default_rng(seed), n_moves=moves), seed)
    return M.prepare(res["t"], res["position"], res["force"], quantum_m=61e-12, sample_rate_hz=8000.0)


@pytest.fixture(scope="module")
def sims():
    """Two Dahl logs of the independent simulator, sigma = 4 and 16 N/um, fitted together (batched)
    once for several tests."""
    truths = [dict(sigma=4e6, f_c=0.62, mass=1.8, force_offset=0.05), dict(sigma=16e6, f_c=0.8, mass=1.5, force_offset=-0.02)]
    preps = [_independent_prep(11 + i, **t) for i, t in enumerate(truths)]
    res = fit_logs(preps, FitOptions())
    return truths, preps, res


# ----------------------------------------------------------------------------------------------
# model pieces against independent references


def test_branch_scan_equals_sample_scan_and_numpy():
    rng = np.random.default_rng(0)
    # a random walk with reversals of every size, quantised to 61 pm
    x = np.cumsum(rng.normal(0, 20e-9, 3000) * (rng.uniform(size=3000) < 0.7))
    x = 61e-12 * np.round((x + 0.05) / 61e-12)
    dx, branch, disp, bdx = M.branches(x)
    sigma, f_c = 8e6, 0.62
    a = np.asarray(M.dahl_force(jnp.asarray(dx), sigma, f_c))
    b = np.asarray(M.dahl_force_branches(jnp.asarray(bdx), jnp.asarray(branch), jnp.asarray(disp), sigma, f_c))
    ref = S.dahl_branch_forces(x, sigma, f_c)
    np.testing.assert_allclose(a, ref, atol=1e-12)
    np.testing.assert_allclose(b, ref, atol=1e-10)
    assert np.all(np.abs(b) <= f_c + 1e-12)


def test_play_operator_matches_loop():
    rng = np.random.default_rng(1)
    x = np.cumsum(rng.normal(0, 1.0, 500))
    h = 1.5
    y, ref = x[0], []
    for v in x:
        y = min(max(y, v - h), v + h)
        ref.append(y)
    np.testing.assert_allclose(M.play_operator(x, h), ref, atol=1e-12)
    # one-count chatter leaves a one-count play operator at rest
    chatter = 0.1 + 61e-12 * np.array([0, 1, 0, 1, 1, 0, 1, 0])
    assert np.ptp(M.play_operator(chatter, 61e-12)) == 0.0


def test_prepare_respects_segments():
    n = 400
    t = np.arange(n) / 1000.0
    x = np.sin(2 * np.pi * t)
    x[200:] += 1.0  # a jump at the gap must not be differenced
    prep = M.prepare(t, x, np.zeros(n), segments=((0, 200), (200, n)), sample_rate_hz=1000.0, quantum_m=1e-9, cutoff_hz=100.0)
    w = prep.traj.weight
    assert w[:20].sum() == 0 and w[180:220].sum() == 0 and w[60:140].all()
    assert np.max(np.abs(prep.traj.velocity[w > 0])) < 7.0  # 2π, no spike from the jump


def test_gradient_matches_finite_differences():
    prep, _ = _sim_prep(3, sigma=8e6, f_c=0.62, mass=1.8)
    opts = FitOptions()
    _, scale, _ = initial_guess(prep, opts)
    traj, sc = jax.tree.map(jnp.asarray, prep.traj), jax.tree.map(jnp.asarray, scale)
    mask, fixed = jnp.asarray(opts.fit_mask()), jnp.asarray(opts.fixed_values())
    f = jax.jit(lambda th: objective(th, traj, sc, mask, fixed))
    th = jnp.array([0.3, -0.2, 0.1, 0.5, -0.3])
    g = np.asarray(jax.grad(f)(th))
    for i in range(5):
        e = np.zeros(5)
        e[i] = 1e-5
        fd = (float(f(th + e)) - float(f(th - e))) / 2e-5
        assert abs(g[i] - fd) <= 1e-5 * max(abs(fd), 1e-3), (i, g[i], fd)


def test_structured_jacobian_equals_jacfwd_of_the_residuals():
    """The Levenberg–Marquardt Jacobian carries only the friction parameters through the friction
    scan: it must equal jax.jacfwd of the plain residual vector, and Σ r² the objective."""
    from identification.fit import residual_jacobian

    prep, _ = _sim_prep(3, moves=6, sigma=8e6, f_c=0.62, mass=1.8)
    traj = jax.tree.map(jnp.asarray, prep.traj)
    structured = jax.jit(residual_jacobian)
    plain = jax.jit(lambda t, sc, mask, fixed: M.residuals(to_params(t, sc, mask, fixed), traj))
    plain_jac = jax.jit(jax.jacfwd(plain))
    for opts in (FitOptions(), FitOptions(fit=("sigma", "f_c", "offset"), fixed=(("mass", 1.8),))):
        _, scale, _ = initial_guess(prep, opts)
        sc = jax.tree.map(jnp.asarray, scale)
        mask, fixed = jnp.asarray(opts.fit_mask()), jnp.asarray(opts.fixed_values())
        th = jnp.array([0.3, -0.2, 0.1, 0.5, -0.3])
        r, J = structured(th, traj, sc, mask, fixed)
        norm = 1.0 / math.sqrt(float(np.sum(prep.traj.weight)) * float(scale.loss_scale))
        np.testing.assert_allclose(r, plain(th, sc, mask, fixed) * norm, rtol=0, atol=1e-12 * float(jnp.max(jnp.abs(r))))
        J_ref = plain_jac(th, sc, mask, fixed) * norm
        np.testing.assert_allclose(J, J_ref, rtol=0, atol=1e-10 * float(jnp.max(jnp.abs(J_ref))))
        assert abs(float(r @ r) / float(objective(th, traj, sc, mask, fixed)) - 1) < 1e-12
        assert not np.any(np.asarray(J)[:, ~np.asarray(mask)])  # a fixed parameter has no column


def test_levenberg_marquardt_reaches_scipys_least_squares_optimum():
    """Independent optimiser as the reference: scipy's trust-region least squares on the same
    residual vector; the LM fit (default) and Adam + L-BFGS must both reach its optimum."""
    from scipy.optimize import least_squares

    prep, _ = _sim_prep(5, moves=8, sigma=6e6, f_c=0.55, mass=1.6, force_offset=0.02)
    opts = FitOptions()
    _, scale, _ = initial_guess(prep, opts)
    traj, sc = jax.tree.map(jnp.asarray, prep.traj), jax.tree.map(jnp.asarray, scale)
    mask, fixed = jnp.asarray(opts.fit_mask()), jnp.asarray(opts.fixed_values())
    res = jax.jit(lambda t: M.residuals(to_params(t, sc, mask, fixed), traj))
    jac = jax.jit(jax.jacfwd(lambda t: M.residuals(to_params(t, sc, mask, fixed), traj)))
    ref = least_squares(lambda t: np.asarray(res(jnp.asarray(t))), np.zeros(5), jac=lambda t: np.asarray(jac(jnp.asarray(t))),
                        xtol=1e-15, ftol=1e-15, gtol=1e-15, method="trf")
    p_ref = np.asarray(jnp.stack(to_params(jnp.asarray(ref.x), sc, mask, fixed)))
    (lm,) = fit_logs([prep], FitOptions())
    (ab,) = fit_logs([prep], FitOptions(optimizer="adam_lbfgs", starts=1))
    assert lm.converged and lm.iterations < 30
    for r in (lm, ab):
        np.testing.assert_allclose(r.params[:3], p_ref[:3], rtol=1e-7)
        np.testing.assert_allclose(r.params[3:], p_ref[3:], rtol=0, atol=1e-7 * float(scale.f_c))
        assert abs(r.objective / (2 * ref.cost / float(np.sum(prep.traj.weight)) / float(scale.loss_scale)) - 1) < 1e-10


def test_levenberg_marquardt_from_a_far_sigma():
    """σ guessed 12× too small: one of the default starts (σ × 4^±1 around the guess) must reach the
    optimum of a start at the guess that is right."""
    import identification.fit as F

    prep, _ = _sim_prep(3, sigma=8e6, f_c=0.62, mass=1.8)
    (good,) = fit_logs([prep], FitOptions())
    real_guess = F.initial_guess

    def bad_guess(p, o):
        p0, scale, notes = real_guess(p, o)
        p0 = p0.copy()
        p0[0] /= 12.0
        return p0, scale._replace(sigma=np.float64(p0[0])), notes

    F.initial_guess = bad_guess
    try:
        (far,) = fit_logs([prep], FitOptions())
    finally:
        F.initial_guess = real_guess
    assert far.converged
    np.testing.assert_allclose(far.params[:3], good.params[:3], rtol=1e-7)


# ----------------------------------------------------------------------------------------------
# recovery, batching, identifiability


def test_recovers_sigma_and_fc(sims):
    """Measured errors (seeds 11, 12): sigma -0.16 % / -0.22 %, F_C +0.04 % / +0.06 %, m -0.002 % /
    -0.011 %, offset +0.4 / -0.8 mN; held to issue 10's targets (1 %, 0.5 %, 0.5 %) and 3 mN, and
    the 95 % intervals of sigma and F_C hold the truth."""
    truths, preps, res = sims
    for t, prep, r in zip(truths, preps, res):
        p = dict(zip(M.PARAM_NAMES, r.params))
        assert r.converged
        assert abs(p["sigma"] / t["sigma"] - 1) < 0.01, (p["sigma"], t["sigma"])
        assert abs(p["f_c"] / t["f_c"] - 1) < 0.005, (p["f_c"], t["f_c"])
        assert abs(p["mass"] / t["mass"] - 1) < 0.005
        assert abs(p["offset"] - t["force_offset"]) < 0.003
        a = analyse(prep, r, FitOptions())["parameters"]
        assert a["sigma"]["identified"] and a["f_c"]["identified"], a["sigma"]
        for k in ("sigma", "f_c"):
            lo, hi = a[k]["ci95"]
            assert lo <= t[k] <= hi, (k, lo, t[k], hi)


def test_batched_fit_equals_single_fits(sims):
    _, preps, res = sims
    (alone,) = fit_logs([preps[1]], FitOptions())
    np.testing.assert_allclose(alone.params, res[1].params, rtol=1e-6)


def test_fixed_parameters_stay_fixed(sims):
    truths, preps, _ = sims
    opts = FitOptions(fit=("sigma", "f_c", "offset"), fixed=(("mass", 1.8),), starts=1)
    (r,) = fit_logs([preps[0]], opts)
    p = dict(zip(M.PARAM_NAMES, r.params))
    assert p["mass"] == 1.8 and p["viscous"] == 0.0
    assert abs(p["sigma"] / truths[0]["sigma"] - 1) < 0.01  # measured -0.17 % (mass fixed at its truth)
    a = analyse(preps[0], r, opts)["parameters"]
    assert a["mass"]["fixed"] and not a["mass"]["identified"]


def test_parameter_map_positive():
    sc = jax.tree.map(jnp.asarray, initial_guess(_tiny_prep(), FitOptions())[1])
    p = to_params(jnp.array([-50.0, -50.0, -50.0, 0.0, 0.0]), sc, jnp.ones(5, bool), jnp.zeros(5))
    assert float(p.sigma) > 0 and float(p.f_c) > 0 and float(p.mass) > 0


def _tiny_prep():
    t = np.arange(2000) / 1000.0
    x = 1e-3 * np.sin(2 * np.pi * t)
    f = 2.0 * np.gradient(np.gradient(x, t), t) + 0.5 * np.sign(np.cos(2 * np.pi * t))
    return M.prepare(t, x, f, quantum_m=1e-9)


def test_autocorrelation_factor():
    rng = np.random.default_rng(0)
    assert autocorrelation_factor(rng.normal(size=20000)) < 1.2
    ar = np.convolve(rng.normal(size=20000), np.ones(20) / 20, mode="same")
    assert 15 < autocorrelation_factor(ar) < 50  # moving average of 20: κ ≈ 20


def _emps_log_args():
    if os.path.exists(EMPS_MCAP):
        return [EMPS_MCAP]
    pytest.skip("data/emps.mcap not present")


def _published_pipeline(zoh: bool) -> np.ndarray:
    """The EMPS reference identification re-run independently (scipy): 4th-order Butterworth
    filtfilt at 100 Hz of position and force, central differences, decimation by 10, least squares
    of the force on [q'', q', sign q', 1].  ``zoh``: the force first averaged over the hold seen by
    the acceleration, (u_k-1 + u_k)/2."""
    import scipy.signal as ss

    from identification.mcap import load_log

    log = load_log(_emps_log_args()[0])
    u = log.force.copy()
    if zoh:
        u[1:] = 0.5 * (u[1:] + u[:-1])
    b, a = ss.butter(4, 100 / 500)
    q = ss.filtfilt(b, a, log.position)
    v = np.gradient(q, 1e-3)
    acc = np.gradient(v, 1e-3)
    z = ss.filtfilt(b, a, u)
    sl = slice(100, -100, 10)
    X = np.stack([acc[sl], v[sl], np.sign(v[sl]), np.ones(v[sl].size)], axis=1)
    return np.linalg.lstsq(X, z[sl], rcond=None)[0]


def test_emps_cli_matches_published_and_sigma_not_identified(tmp_path, capsys, monkeypatch):
    """EMPS through the CLI.  The force is a drive command held over the 1 ms servo period (zoh,
    the default): M, Fv, Fc within 1 % of the published least-squares pipeline re-run with the
    hold modelled (Fc's value; the fit check marks it not identified as a nominal value); with --force-timing sampled (the published pipeline's own assumption) within
    1 % of the published values.  The hold moves Fv by +2 % and Fc by -1.4 %, and fits better
    (relative force error 4.22 % against 4.36 % with the same filter and fit)."""
    from identification.mcap import load_log
    from niasa_jax import io_utils
    from niasa_jax.cli import main

    figs = figcheck.capture(monkeypatch, io_utils)
    out = tmp_path / "emps.json"
    rc = main(["identify", *_emps_log_args(), "--out", str(out), "--quiet"])
    assert rc == 0
    doc = json.loads(out.read_text())
    ps = doc["parameters"]
    ref_zoh = dict(zip(("mass", "viscous", "f_c", "force_offset"), _published_pipeline(zoh=True)))
    for name, ref in ref_zoh.items():  # the offset is not a published target: 2 %
        assert abs(ps[name]["value"] / ref - 1) < (0.02 if name == "force_offset" else 0.01), (name, ps[name]["value"], ref)
        assert ps[name]["identified"] or name == "f_c", ps[name]
    # the model leaves 2.3 N (11 % of F_C) of the force unexplained below the cutoff, 20x the force
    # noise: the fit check (issue 21) refuses F_C as a nominal value, although it is the published one
    fc = doc["diagnostics"]["fit_check"]
    assert not fc["passed"] and fc["lower_bound"] > 0.05, fc
    assert not ps["f_c"]["identified"] and "fit_check" in ps["f_c"]["failed_checks"]
    assert doc["log"]["force_timing"] == "zoh" and doc["log"]["force_timing_source"] == "default"
    assert ps["sigma"]["identified"] is False and "reason" in ps["sigma"] and ps["sigma"]["failed_checks"]
    assert doc["nominal"]["usable"] is False and "sigma" in doc["nominal"]["reason"]
    assert any(c.startswith("sigma.") for c in doc["nominal"]["failed_checks"])
    # schema
    for name, unit in (("sigma", "N/m"), ("f_c", "N"), ("mass", "kg"), ("viscous", "N*s/m"), ("force_offset", "N")):
        e = ps[name]
        assert e["unit"] == unit and isinstance(e["identified"], bool) and set(e) >= {"value", "ci95"}
        assert e["ci95"] is None or (len(e["ci95"]) == 2 and e["ci95"][0] <= e["value"] <= e["ci95"][1])
    assert set(doc["fit"]) >= {"rmse_N", "relative_error", "iterations", "converged", "seconds", "compile_seconds", "run_seconds"}
    assert doc["compile_seconds"] >= 0 and doc["run_seconds"] > 0
    assert doc["log"]["samples"] == 24841 and doc["log"]["reversals"] == 7 and abs(doc["log"]["duration_s"] - 24.84) < 0.01
    assert set(doc["nominal"]) >= {"sigma_hat_N_per_m", "f_c_hat_N", "usable", "reason"}
    rel_zoh = doc["fit"]["relative_error"]
    # the figure: the measured force is the log's, averaged over the hold the acceleration sees
    # ((u_k-1 + u_k)/2, zoh), the residual rms the fit's rmse_N; 15 x 3.6 in at 110 dpi
    fig = figs["emps.png"]
    log = load_log(_emps_log_args()[0])
    t_plot, f_plot = figcheck.lines(fig, 0)["measured"]
    held = log.force.copy()
    held[1:] = 0.5 * (log.force[1:] + log.force[:-1])
    step = max(1, log.t.size // 20000)
    np.testing.assert_allclose(f_plot, held[::step], rtol=1e-15, atol=1e-12)
    assert fig.axes[2].get_title() == f"residuals (rms {doc['fit']['rmse_N']:.3g} N)", (fig.axes[2].get_title(), doc["fit"])
    assert figcheck.png_check(tmp_path / "emps.png") == (round(110 * 3.6), round(110 * 15))
    assert "identified" in capsys.readouterr().out

    assert main(["identify", *_emps_log_args(), "--out", str(out), "--quiet", "--no-plot", "--force-timing", "sampled"]) == 0
    doc = json.loads(out.read_text())
    assert doc["log"]["force_timing"] == "sampled" and doc["log"]["force_timing_source"] == "--force-timing"
    assert rel_zoh < 0.98 * doc["fit"]["relative_error"]  # the hold fits the drive command better (4.22 % vs 4.36 %)
    for name, ref in PUBLISHED.items():
        assert abs(doc["parameters"][name]["value"] / ref - 1) < (0.02 if name == "force_offset" else 0.01), (name, doc["parameters"][name]["value"], ref)


def test_nominal_rules():
    good = {"fit": {"converged": True}, "parameters": {"sigma": {"value": 8e6, "identified": True}, "f_c": {"value": 0.6, "identified": True}}}
    assert nominal_block(good)["usable"]
    bad = json.loads(json.dumps(good))
    bad["parameters"]["sigma"]["identified"] = False
    assert not nominal_block(bad)["usable"]
    bad = json.loads(json.dumps(good))
    bad["fit"]["converged"] = False
    assert "converge" in nominal_block(bad)["reason"]
    several = nominal_block(None, several=True)
    assert not several["usable"] and "--pooled" in several["reason"]


@pytest.mark.parametrize("content,needle", [(b"not an mcap file at all", "not an MCAP file"), (None, "no such file"), ("truncated", "truncated")])
def test_bad_logs_give_one_line_errors(tmp_path, capsys, content, needle):
    from niasa_jax.cli import main

    path = tmp_path / "bad.mcap"
    if content == "truncated":
        with open(_emps_log_args()[0], "rb") as f:
            path.write_bytes(f.read(100_000))
    elif content is not None:
        path.write_bytes(content)
    rc = main(["identify", str(path), "--out", str(tmp_path / "o.json"), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.startswith("niasa: error:") and "\n" not in err and needle in err
    assert not (tmp_path / "o.json").exists()


def test_bad_options_give_one_line_errors(tmp_path, capsys):
    from niasa_jax.cli import main

    rc = main(["identify", *_emps_log_args(), "--fit", "sigma,stiction", "--out", str(tmp_path / "o.json")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "stiction" in err and "\n" not in err
    rc = main(["identify", *_emps_log_args(), "--drive-cutoff-hz", "0", "--out", str(tmp_path / "o.json")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "--drive-cutoff-hz" in err and "\n" not in err
    assert not (tmp_path / "o.json").exists()


def test_drive_cutoff_candidates():
    from identification.api import drive_cutoffs

    assert drive_cutoffs(1200.0, 8000.0) == [1200.0, 1800.0, 2400.0, 3200.0]  # 1, 1.5, 2, 8/3 x the cutoff
    assert drive_cutoffs(3000.0, 8000.0) == [3000.0, 3600.0]  # capped at 0.45 x the rate, no duplicates
    assert drive_cutoffs(1200.0, 8000.0, drive_cutoff_hz=2000.0) == [2000.0]
    assert drive_cutoffs(1200.0, 8000.0, drive="play") == [None]
    prep = M.prepare(*_ramp_log(), sample_rate_hz=1000.0, quantum_m=1e-9, cutoff_hz=100.0, drive_cutoff_hz=300.0)
    assert prep.drive_cutoff_hz == 300.0 and prep.cutoff_hz == 100.0
    same = M.prepare(*_ramp_log(), sample_rate_hz=1000.0, quantum_m=1e-9, cutoff_hz=100.0)
    np.testing.assert_array_equal(prep.traj.velocity, same.traj.velocity)  # derivatives keep their own cutoff
    assert not np.array_equal(prep.drive, same.drive)
    wide = M.prepare(*_ramp_log(), sample_rate_hz=1000.0, quantum_m=1e-9, cutoff_hz=100.0, drive_cutoff_hz=499.0)
    x = _ramp_log()[1]  # a wider drive follows the position closer
    assert np.abs(wide.drive - x)[50:-50].max() < np.abs(prep.drive - x)[50:-50].max() < np.abs(same.drive - x)[50:-50].max()


def test_probes_fall_back_to_multi_start_only_where_the_warm_start_fails(monkeypatch):
    """``api.fit_probes``: warm starts kept where they converge; a warm start that does not converge
    (or leaves the physical range) is fitted again with ``opts.starts`` starts and keeps the lower
    objective.  The fits are stand-ins, so only the rule is tested (the fits: test_fit_speed)."""
    import types

    import identification.fit as F
    from identification.api import fit_probes

    R = types.SimpleNamespace
    ok, stalled, off = np.array([8e6, 0.6, 1.8, 0.0, 0.0]), np.array([8.1e6, 0.6, 1.8, 0.0, 0.0]), np.array([0.0, 0.6, 1.8, 0.0, 0.0])
    warm = [R(params=ok, objective=1.0, converged=True, compile_seconds=0.5), R(params=stalled, objective=2.0, converged=False, compile_seconds=0.0),
            R(params=off, objective=0.5, converged=True, compile_seconds=0.0), R(params=stalled, objective=1.0, converged=False, compile_seconds=0.0)]
    multi = [R(params=ok, objective=1.5, converged=True, compile_seconds=0.25), R(params=ok, objective=0.9, converged=True, compile_seconds=0.0),
             R(params=ok, objective=3.0, converged=True, compile_seconds=0.0)]
    calls = []

    def fake_fit_logs(preps, opts, start_from=None):
        calls.append((list(preps), start_from))
        return list(warm) if start_from is not None else multi[:len(preps)]

    monkeypatch.setattr(F, "fit_logs", fake_fit_logs)
    got, how, compile_s = fit_probes(["a", "b", "c", "d"], [ok] * 4, F.FitOptions())
    assert [c[0] for c in calls] == [["a", "b", "c", "d"], ["b", "c", "d"]]  # the multi-start only for the failed ones
    assert how == ["warm", "warm+multi", "warm+multi", "warm+multi"]
    assert [g.objective for g in got] == [1.0, 1.5, 0.9, 1.0]  # the lower objective of the two (b: multi 1.5 < 2.0)
    assert compile_s == 0.75
    assert fit_probes([], [], F.FitOptions()) == ([], [], 0.0)


def test_probes_prepared_one_at_a_time_are_padded_as_their_batch(monkeypatch):
    """``api.fit_probes`` given functions that prepare the probes: each is prepared and fitted alone,
    padded to what the batch of all of them pads to (``pad_lengths``: the padding is part of the
    compiled program); where a later probe is longer, the earlier ones are prepared and fitted again
    at its padding.  Stand-in fits: only the order and the padding are tested."""
    import types

    import identification.fit as F
    from identification.api import fit_probes
    from identification.inverse_dynamics import Trajectory, pad_lengths

    def traj(n, nb):
        z = np.zeros(n)
        return Trajectory(dx=z, branch=np.zeros(n, np.int32), disp=z, branch_dx=np.zeros(nb), velocity=z, acceleration=z,
                          force=z, weight=z, smooth_c=np.float64(1.0 / 12.0))

    probes = [types.SimpleNamespace(traj=traj(1000, 300), name="hi"), types.SimpleNamespace(traj=traj(1000, 700), name="lo")]
    made, calls = [], []

    def maker(p):
        def make():
            made.append(p.name)
            return p
        return make

    def fake_fit_logs(preps, opts, start_from=None, lengths=None):
        calls.append(([p.name for p in preps], lengths))
        return [types.SimpleNamespace(params=np.array([8e6, 0.6, 1.8, 0.0, 0.0]), objective=1.0, converged=True, compile_seconds=0.0)
                for _ in preps]

    monkeypatch.setattr(F, "fit_logs", fake_fit_logs)
    got, how, _ = fit_probes([maker(p) for p in probes], [np.ones(5)] * 2, F.FitOptions())
    joint = pad_lengths([p.traj for p in probes])
    assert joint == (1024, 1024, 1024, 704, 1024, 1024, 1024, 1024, None, None)  # bucket_length: 1000 -> 1024, 700 -> 704; no resets
    assert made == ["hi", "lo", "hi", "lo"]  # hi again once lo turned out longer
    assert calls == [(["hi"], pad_lengths([probes[0].traj])), (["hi"], joint), (["lo"], joint)]
    assert how == ["warm", "warm"] and len(got) == 2


def _ramp_log():
    t = np.arange(1000) / 1000.0
    x = 1e-6 * np.sin(2 * np.pi * 3 * t) + 2e-8 * np.sin(2 * np.pi * 240 * t)
    return t, np.round(x / 1e-9) * 1e-9, np.zeros_like(t)


def _small_micro_log(seed: int, n: int) -> M.Prepared:
    """A short log of µm motion only (no gross move that would saturate the friction state),
    quantised to 61 pm, with a force of 0.3 N tanh(v) plus noise: input data for the pooled checks."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 8000.0
    x = 1e-6 * np.sin(2 * np.pi * (3 + seed) * t + seed) + 2e-8 * np.sin(2 * np.pi * 240 * t)
    x = np.round(x / 61e-12) * 61e-12
    f = 0.3 * np.tanh(1e3 * np.gradient(x, t)) + rng.normal(0, 0.01, n)
    return M.prepare(t, x, f, quantum_m=61e-12, sample_rate_hz=8000.0)


def test_concatenated_logs_restart_the_friction_state_at_each_log():
    """The pooled log's residual (the one every check on the pooled entry reads) is the stacked
    per-log residuals that the pooled fit minimises: each log's friction state from F = 0 at its
    first sample, not carried across the junction (µm logs have no gross move to forget it at).
    References: each log's own residuals, friction forces and branch-start forces, computed alone."""
    from identification.model_choice import CANDIDATES, friction_force
    from identification.moments import windowed_sum_of_squares
    from identification.structure import _dahl_force_and_starts

    preps = [_small_micro_log(seed, 1500) for seed in (1, 2, 3)]  # one length: one compiled program per pass
    assert all(p.traj.branch_reset is None for p in preps)  # one log: no resets, every program as before
    cat = M.concatenate(preps)
    pv = np.array([8e6, 0.62, 1.8, 0.5, 0.01])
    mp = M.ModelParams(*(jnp.asarray(v) for v in pv))
    residuals = jax.jit(M.residuals)
    r = np.asarray(residuals(mp, jax.tree.map(jnp.asarray, cat.traj)))
    ref = np.concatenate([np.asarray(residuals(mp, jax.tree.map(jnp.asarray, p.traj))) for p in preps])
    scale = np.sqrt(np.mean(ref[cat.traj.weight > 0] ** 2))  # ~0.5 N
    assert np.max(np.abs(r - ref)) <= 1e-12 * scale  # state carried across the junctions (before): 0.42 N off
    # the windowed pass of the checks (moments), windows that straddle the junctions
    ss = windowed_sum_of_squares(cat, pv, window=512)
    assert abs(ss / np.sum(ref**2) - 1) < 1e-12
    # the friction force and the branch-start forces of the checks (structure), per log from F = 0
    fr, fb = _dahl_force_and_starts(8e6, 0.62, *(jnp.asarray(a) for a in (cat.traj.branch_dx, cat.traj.branch, cat.traj.disp,
                                                                            cat.traj.branch_reset)))
    per = [_dahl_force_and_starts(8e6, 0.62, *(jnp.asarray(a) for a in (p.traj.branch_dx, p.traj.branch, p.traj.disp)))
           for p in preps]
    assert np.max(np.abs(np.asarray(fr) - np.concatenate([np.asarray(f) for f, _ in per]))) <= 1e-12 * 0.62
    used = [int(p.traj.branch.max()) + 1 for p in preps]
    fb_ref = np.concatenate([np.asarray(b)[:u] for (_, b), u in zip(per, used)])
    assert np.max(np.abs(np.asarray(fb)[:sum(used)] - fb_ref)) <= 1e-12 * 0.62 and np.max(np.abs(fb_ref)) > 0.3
    # a rate-dependent model of the comparison (per-sample scan) restarts too
    cand = CANDIDATES["lugre"]
    ex = jnp.asarray([1e3, 1.2, 1e-3])
    force = jax.jit(friction_force, static_argnums=0)
    fl = np.asarray(force(cand, 8e6, 0.62, ex, jax.tree.map(jnp.asarray, cat.traj), 1 / 8000.0))
    fl_ref = np.concatenate([np.asarray(force(cand, 8e6, 0.62, ex, jax.tree.map(jnp.asarray, p.traj), 1 / 8000.0))
                             for p in preps])
    assert np.max(np.abs(fl - fl_ref)) <= 1e-12 * 0.62 and np.max(np.abs(fl_ref)) > 0.1


@pytest.mark.slow
def test_two_logs_pooled_cli(tmp_path):
    from identification.mcap import write_log
    from niasa_jax.cli import main

    paths = []
    for i in range(2):  # two logs of the independent simulator, micro moves as `niasa log` makes
        tr = S.Truth(sigma=8e6, f_c=0.62, mass=1.8, substeps=32, force_noise_std=0.01, ff_mass=1.98)
        d = S.simulate(tr, S.micro_moves(np.random.default_rng(40 + i), n_moves=10), 40 + i)
        p = tmp_path / f"log{i}.mcap"
        write_log(p, d["t"], d["position"], d["force"], d["command"], metadata=d["metadata"])
        paths.append(str(p))
    out = tmp_path / "nominal.json"
    fast = ["--starts", "1", "--adam-steps", "50", "--quiet", "--no-plot"]
    assert main(["identify", *paths, "--pooled", "--out", str(out), *fast]) == 0
    doc = json.loads(out.read_text())
    assert len(doc["logs"]) == 2 and "pooled" in doc
    assert abs(doc["pooled"]["parameters"]["sigma"]["value"] / 8e6 - 1) < 0.05
    assert doc["nominal"]["usable"] and doc["nominal"]["source"] == "pooled"
    assert main(["identify", *paths, "--out", str(out), *fast]) == 0
    assert json.loads(out.read_text())["nominal"]["usable"] is False


@pytest.mark.slow
def test_large_moves_only_sigma_not_identified():
    """Four 5 mm moves (independent simulator, exact acceleration feedforward: the stage ends each
    move without ringing): few reversals with a resolved pre-rolling transition -> sigma flagged."""
    tr = S.Truth(sigma=8e6, f_c=0.62, mass=1.8, substeps=32, force_noise_std=0.01, ff_mass=1.8)
    d = S.simulate(tr, S.settle_and_dwell(np.random.default_rng(31), n_moves=4, dmin=5e-3, dmax=5e-3), 31)
    prep = M.prepare(d["t"], d["position"], d["force"], quantum_m=61e-12, sample_rate_hz=8000.0)
    opts = FitOptions(starts=1)
    (r,) = fit_logs([prep], opts)
    a = analyse(prep, r, opts)["parameters"]
    assert a["sigma"]["identified"] is False and "reversal" in a["sigma"]["reason"]
    assert a["f_c"]["identified"] and abs(a["f_c"]["value"] / 0.62 - 1) < 0.02
    assert nominal_block({"fit": {"converged": r.converged}, "parameters": a})["usable"] is False


def test_numpy_zero_phase_lowpass_equals_scipy_filtfilt():
    """The identifier's own zero-phase Butterworth (no scipy at run time) against scipy's filtfilt."""
    import scipy.signal as ss

    from identification.inverse_dynamics import lowpass

    rng = np.random.default_rng(0)
    fs, n = 8000.0, 40000
    t = np.arange(n) / fs
    x = 0.05 + 2e-3 * np.sin(2 * np.pi * 3 * t) + 1e-6 * rng.normal(size=n) + np.cumsum(rng.normal(size=n)) * 1e-8
    b, a = ss.butter(4, 800 / (fs / 2))
    ref = ss.filtfilt(b, a, x, padlen=15)
    y = lowpass(x, fs, 800.0)
    assert np.max(np.abs(y - ref)[200:-200]) < 1e-13  # measured 5.6e-16 on a 4 mm signal
    assert np.max(np.abs(y - ref)) < 1e-6  # ends: another padding rule, same scale as the noise


def test_nominal_file_round_trips_into_montecarlo(tmp_path, capsys):
    """identify the bundled example log, then montecarlo --nominal uses its sigma_hat and F_C_hat;
    an unusable nominal file is refused with one line, never used silently."""
    from pathlib import Path

    from niasa_jax.cli import main

    example = Path(__file__).resolve().parents[1] / "data" / "example.mcap"
    nominal = tmp_path / "nominal.json"
    assert main(["identify", str(example), "--out", str(nominal), "--no-plot", "--quiet"]) == 0
    doc = json.loads(nominal.read_text())
    nom = doc["nominal"]
    assert nom["usable"] is True
    lo, hi = doc["parameters"]["viscous"]["ci95"]  # the example's truth is b = 0 (issue 10: niasa demo said -0.23 [-0.275, -0.186])
    assert lo <= 0.0 <= hi, (lo, hi)
    lo, hi = doc["parameters"]["sigma"]["ci95"]
    assert lo <= 8e6 <= hi, (lo, hi)
    assert nom["sigma_hat_N_per_m"] == pytest.approx(8e6, rel=0.05)  # the log's truth (metadata "truth")
    assert nom["f_c_hat_N"] == pytest.approx(0.62, rel=0.02)
    cfg = tmp_path / "short.toml"
    cfg.write_text("[sim]\nrecord_s = 0.3\n")
    out = tmp_path / "mc.json"
    assert main(["montecarlo", "--nominal", str(nominal), "--trials", "8", "--config", str(cfg), "--out", str(out),
                 "--quiet"]) == 0
    r = json.loads(out.read_text())
    assert r["config"]["controller"]["sigma_hat_N_per_m"] == nom["sigma_hat_N_per_m"]
    assert r["config"]["controller"]["f_c_hat_N"] == nom["f_c_hat_N"]
    capsys.readouterr()

    refused = tmp_path / "refused.json"
    refused.write_text(json.dumps({"nominal": {"usable": False, "reason": "sigma not identified"}}))
    assert main(["montecarlo", "--nominal", str(refused), "--trials", "8", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not usable" in err[0] and "sigma not identified" in err[0]


# ----------------------------------------------------------------------------------------------
# force timing, branch extremes, interval and test helpers (issue 10)


def _zoh_mass(n=4000, m=1.5, T=1 / 8000, seed=0):
    """A free mass driven by a force held over each period, integrated in closed form."""
    rng = np.random.default_rng(seed)
    u = np.convolve(rng.normal(0.0, 1.0, n), np.ones(20) / 20, mode="same")
    x, v = np.zeros(n), 0.0
    for k in range(n - 1):
        x[k + 1] = x[k] + v * T + u[k] * T * T / (2 * m)
        v += u[k] * T / m
    return np.arange(n) * T, x, u


def test_zoh_kernel_is_exact_for_a_held_force():
    """The second difference of a mass driven by a held force sees exactly (u_k-1 + u_k)/2: with
    the low-pass off, m·a_hat equals the zoh force kernel to rounding; declaring the force sampled
    leaves a half-period timing error."""
    t, x, u = _zoh_mass()
    m = 1.5
    for timing, bound in (("zoh", 1e-9), ("sampled", None)):
        prep = M.prepare(t, x, u, sample_rate_hz=8000.0, cutoff_hz=4000.0, quantum_m=1e-15, edge=2, force_timing=timing)
        w = prep.traj.weight > 0
        err = np.max(np.abs(m * prep.traj.acceleration[w] - prep.traj.force[w])) / np.max(np.abs(u))
        if bound:
            assert err < bound, err
        else:
            assert err > 1e-2, err
    with pytest.raises(Exception, match="force timing"):
        M.prepare(t, x, u, force_timing="held")


def test_force_timing_metadata_and_override():
    from identification.mcap import force_timing_of
    from niasa_jax.errors import NiasaError

    assert force_timing_of(None) == "zoh"
    assert force_timing_of({"stage": {"force_timing": "sampled"}}) == "sampled"
    assert force_timing_of({"stage": {"force_timing": "sampled"}}, "zoh") == "zoh"
    with pytest.raises(NiasaError, match="stage.force_timing"):
        force_timing_of({"stage": {"force_timing": "late"}})
    d = simulate_log(1, 0, min_distance=1e-6, distance=2e-6, dwell_s=0.01)
    assert d["metadata"]["stage"]["force_timing"] == "zoh"  # niasa log writes the key


def test_inspect_shows_force_timing(tmp_path, capsys):
    from identification.mcap import write_log
    from niasa_jax.cli import main

    d = simulate_log(1, 0, min_distance=1e-6, distance=2e-6, dwell_s=0.01)
    path = tmp_path / "log.mcap"
    write_log(path, d["t"], d["position"], d["force"], d["command"], metadata=d["metadata"])
    assert main(["inspect", str(path)]) == 0
    assert "force timing zoh (stage.force_timing)" in capsys.readouterr().out
    assert main(["inspect", str(path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["force_timing"] == "zoh"


def test_branch_extremes_refined_to_the_parabola_vertex():
    """A reversal between samples: the refined branch start is the true extreme of a parabola."""
    t = np.arange(-5, 6) + 0.3  # the extreme at t = 0 falls between samples
    x = 1.0 - 0.5 * t**2
    _, branch, disp, bdx = M.branches(np.concatenate([x, x[-1:] + 0.1]), refine=True)
    assert bdx[1] == pytest.approx(1.0 - x[0], rel=1e-12)  # start of branch 1 at the vertex x = 1
    _, _, _, bdx_raw = M.branches(np.concatenate([x, x[-1:] + 0.1]))
    assert bdx_raw[1] < bdx[1]  # the sampled extreme falls short


def test_t_quantile_and_betainc_against_scipy():
    import scipy.stats as st

    from identification.intervals import t_quantile_975
    from identification.intervals import f_sf

    for dof in (3, 5, 10, 23, 100):
        assert t_quantile_975(dof) == pytest.approx(st.t.ppf(0.975, dof), rel=1e-9)
    for x, d1, d2 in ((0.5, 5, 19), (2.7, 6, 18), (10.0, 1, 3), (1.2, 4, 100)):
        assert f_sf(x, d1, d2) == pytest.approx(st.f.sf(x, d1, d2), rel=1e-8)


def test_cluster_intervals_against_exact_leave_one_out():
    """Linear model, clustered noise: the linearised jackknife equals exact leave-one-cluster-out
    refits; the sandwich equals its textbook formula."""
    from identification.intervals import jackknife_cov, sandwich_cov

    rng = np.random.default_rng(3)
    G, per = 15, 40
    blocks = np.repeat(np.arange(G), per)
    J = rng.normal(size=(G * per, 3))
    r = rng.normal(size=G * per) + np.repeat(rng.normal(size=G), per)
    r -= J @ np.linalg.lstsq(J, r, rcond=None)[0]  # residuals at the optimum
    cov, dof = jackknife_cov(J, r, blocks)
    deltas = []
    for g in range(G):
        keep = blocks != g
        deltas.append(np.linalg.lstsq(J[keep], r[keep], rcond=None)[0])
    d = np.array(deltas)
    d -= d.mean(axis=0)
    np.testing.assert_allclose(cov, (G - 1) / G * d.T @ d, rtol=1e-10)
    assert dof == G - 1
    cs, _ = sandwich_cov(J, r, blocks)
    Hi = np.linalg.inv(J.T @ J)
    S = np.stack([J[blocks == g].T @ r[blocks == g] for g in range(G)])
    np.testing.assert_allclose(cs, G / (G - 1) * Hi @ S.T @ S @ Hi, rtol=1e-10)


def test_heldout_misfit_against_refits_without_each_move():
    """The check's held-out misfit equals explicit least-squares refits without each move; it finds
    a planted structured force (rms within 5 %) and stays near zero on noise alone."""
    from identification.structure import heldout_misfit, structure_check

    rng = np.random.default_rng(5)
    G, per = 12, 300
    blocks = np.repeat(np.arange(G), per)[::-1].copy()  # not sorted: the check must not assume it
    J = rng.normal(size=(G * per, 3))
    Z = rng.normal(size=(G * per, 4)) + 0.3 * J[:, :1]
    Zt = Z - J @ np.linalg.lstsq(J, Z, rcond=None)[0]
    Zt /= np.linalg.norm(Zt, axis=0)
    r = rng.normal(size=G * per) * 0.5 + Zt @ np.array([30.0, -10.0, 0.0, 5.0])
    got = heldout_misfit(Zt, r, blocks)
    d = []
    for g in range(G):
        out = blocks == g
        b = np.linalg.lstsq(Zt[~out], r[~out], rcond=None)[0]
        d.append(r[out] @ r[out] - np.sum((r[out] - Zt[out] @ b) ** 2))
    assert got["moves"] == G and got["moves_improved"] == sum(x > 0 for x in d)
    np.testing.assert_allclose(got["removed_N2"], sum(d), rtol=1e-9)
    np.testing.assert_allclose(got["heldout_explained_fraction"], sum(d) / (r @ r), rtol=1e-9)
    planted = np.linalg.norm(Zt @ np.array([30.0, -10.0, 0.0, 5.0])) / math.sqrt(r.size)
    # the whole check, with the features' pre-rolling columns padded to the layout it expects
    Zfull = np.concatenate([Z[:, :2], np.zeros((r.size, 4)), Z[:, 2:]], axis=1)
    r_opt = r - J @ np.linalg.lstsq(J, r, rcond=None)[0]
    chk = structure_check(J, r_opt, blocks, Zfull, float(r.size))
    assert abs(chk["misfit_rms_N"] / planted - 1) < 0.05, (chk["misfit_rms_N"], planted)
    noise = rng.normal(size=r.size)
    noise -= J @ np.linalg.lstsq(J, noise, rcond=None)[0]
    assert structure_check(J, noise, blocks, Zfull, float(r.size))["misfit_rms_N"] < 0.03  # vs noise rms 1


def test_move_blocks_from_the_command():
    from identification.intervals import move_blocks

    n = 1000
    cmd = np.zeros(n)
    for k0 in range(100, 1000, 100):  # nine moves of 20 samples, then rest
        cmd[k0:] += np.minimum(np.arange(n - k0), 20) * 1e-6
    b = move_blocks(n, np.ones(n), command=cmd, sample_rate_hz=1000.0, min_rest_s=0.01)
    assert b.max() == 8 and np.all(np.diff(b) >= 0)
    assert set(np.flatnonzero(np.diff(b)) + 1) == set(range(201, 1000, 100))  # the command's first change
    few = move_blocks(n, np.ones(n), command=np.where(np.arange(n) > 500, 1e-6, 0.0), sample_rate_hz=1000.0)
    assert np.unique(few).size == 20  # one move: equal blocks instead


def test_identify_api_equals_cli(tmp_path):
    """`niasa identify` is a thin layer over identification.identify: the same JSON (timings aside)."""
    import identification
    from niasa_jax.cli import main

    example = os.path.join(ROOT, "data", "example.mcap")
    out = tmp_path / "n.json"
    kw = ["--starts", "1", "--adam-steps", "50", "--no-plot", "--quiet"]
    assert main(["identify", example, "--out", str(out), *kw]) == 0
    cli = json.loads(out.read_text())
    res = identification.identify(example, starts=1, adam_steps=50)
    api = res.to_json()

    def same(a, b, where=""):
        if isinstance(a, dict):
            assert set(a) == set(b), where
            for k in a:
                if "seconds" not in k:
                    same(a[k], b[k], f"{where}.{k}")
        elif isinstance(a, list):
            assert len(a) == len(b), where
            for i, (x, y) in enumerate(zip(a, b)):
                same(x, y, f"{where}[{i}]")
        elif isinstance(a, float) and isinstance(b, float):
            assert a == pytest.approx(b, rel=1e-9, abs=1e-300), where
        else:
            assert a == b, where

    same(api, cli)
    assert res.parameters["sigma"]["unit"] == "N/m" and res.nominal["usable"]
    res.save(tmp_path / "again.json")
    same(json.loads((tmp_path / "again.json").read_text()), cli)
    assert set(identification.__all__) >= {"identify", "Identification", "load_log", "write_log", "StageLog"}


def test_levenberg_marquardt_on_a_toy_problem_and_a_start_that_is_not_finite():
    """_make_lm alone on y = a e^{-k t} (scipy's least_squares as the reference); a start whose
    residuals are NaN stops at once and is not reported converged, the other converges."""
    from scipy.optimize import least_squares

    import identification.fit as F

    t = np.linspace(0.0, 3.0, 60)
    y = 2.5 * np.exp(-1.3 * t) + 0.01 * np.random.default_rng(0).normal(size=t.size)

    def jac(theta, tt, yy):
        f = lambda th: yy - th[0] * jnp.exp(-th[1] * tt)  # noqa: E731
        return f(theta), jax.jacfwd(f)(theta)

    init, chunk = F._make_lm(jac, FitOptions(max_iter=100))
    run = jax.jit(jax.vmap(lambda th: chunk(init(th, t, y), t, y)))
    st = run(jnp.array([[1.0, 0.5], [np.nan, 1.0]]))
    ref = least_squares(lambda th: y - th[0] * np.exp(-th[1] * t), [1.0, 0.5], xtol=1e-15, ftol=1e-15, gtol=1e-15)
    assert bool(st.done[0]) and int(st.it[0]) < 30
    np.testing.assert_allclose(np.asarray(st.theta[0]), ref.x, rtol=1e-7)  # lm_tol: ~1e-5 standard errors here
    assert not bool(st.done[1]) and int(st.it[1]) == 0


def test_bootstrap_twice_on_one_linearisation():
    """``linearise``'s r_of_delta makes its device copy of the log at its first call, which the
    bootstrap makes inside its jit: a second bootstrap on the same linearisation (the coverage
    benchmark's +approx variants) raised UnexpectedTracerError when a traced copy was cached.  The
    two runs are the same replicates (same seed), and finite."""
    from identification.report import bootstrap_deltas, linearise

    prep = _tiny_prep()
    p = np.array([2e5, 0.5, 2.0, 0.0, 0.0])
    lin = linearise(prep, p, np.array([True, True, True, False, False]))
    blocks = np.arange(prep.traj.weight.size) // 200
    a = bootstrap_deltas(lin, blocks, n_rep=4, seed=1, iterations=1)
    b = bootstrap_deltas(lin, blocks, n_rep=4, seed=1, iterations=1)
    assert a.shape == (4, 3) and np.all(np.isfinite(a))
    np.testing.assert_array_equal(a, b)
