"""niasa tune: the surrogate, its gradient against finite differences, the ringing check, the
hold-out seed by construction, tuned.toml round trips."""

import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from niasa_jax.studies import tune as T
from niasa_jax.config import load_config
from niasa_jax.errors import NiasaError
from niasa_jax.engine.batch import local_mesh, build_study
from niasa_jax.config.study import Study
from niasa_jax.config.toml_io import dumps

SHORT = {"sim": {"record_s": 0.3, "tolerances_nm": [3, 10]}}


def _last_exit_numpy(e, k_end, tol, dt):
    out = np.nonzero(np.abs(e[k_end:]) > tol)[0]
    return 0.0 if out.size == 0 else (out[-1] + 1) * dt


def test_soft_settle_time_is_the_exact_time_without_shoulder_samples():
    rng = np.random.default_rng(0)
    tol, w, dt = 10e-9, 0.25, 1.25e-4
    soft = jax.jit(T.soft_settle_time)
    for _ in range(20):
        n, k_end = 400, int(rng.integers(0, 100))
        e = rng.choice([-1, 1], n) * np.where(rng.uniform(size=n) < 0.5, rng.uniform(0, 0.7, n), rng.uniform(1.01, 30, n)) * tol
        e[int(rng.integers(k_end, n)):] *= 0.1  # settled for good at some sample
        got = float(soft(jnp.asarray(e), k_end, tol, w, dt))
        assert got == pytest.approx(_last_exit_numpy(e, k_end, tol, dt), abs=1e-15)
    # A sample in the shoulder (1 - w) tol < |e| < tol counts a fraction of a sample, o = smootherstep.
    e = np.zeros(50)
    e[20] = 0.875 * tol  # u = 0.5 -> o = 0.5
    assert float(soft(jnp.asarray(e), 0, tol, w, dt)) == pytest.approx(0.5 * 21 * dt, rel=1e-12)


def _objective_fn(controller, names, mode, trials=8):
    cfg = load_config(overrides=SHORT)
    study, dyn = build_study(cfg, controller)
    mesh = local_mesh(None)
    fn = T.value_and_grad_fn(T.Objective(study, names, mode), mesh)
    idx = jax.device_put(jnp.arange(trials, dtype=jnp.uint32),
                         jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("trials")))
    args = (jnp.asarray(3, jnp.uint32), dyn, jnp.asarray(10e-9), jnp.asarray(T.DEFAULT_WIDTH))
    return (lambda th: fn(th, idx, *args)), T.controller_values(cfg)


def _check_fd(fn, theta, h=1e-6):
    loss, g, _ = fn(theta)
    assert float(loss) > 0 and np.all(np.asarray(g) != 0)
    for j in range(theta.shape[0]):
        e = jnp.zeros_like(theta).at[j].set(h)
        fd = (float(fn(theta + e)[0]) - float(fn(theta - e)[0])) / (2 * h)
        assert float(g[j]) == pytest.approx(fd, rel=1e-4), j


def test_surrogate_gradient_matches_central_differences_forward_mode():
    names = ("tau_d", "sigma_hat", "f_c_hat", "kp", "kd")
    fn, v = _objective_fn("niasa", names, "forward")
    for point in ({}, {"tau_d": 5e-3, "sigma_hat": 9e6, "f_c_hat": 0.7}):
        _check_fd(fn, jnp.log(jnp.asarray([{**v, **point}[n] for n in names])))


@pytest.mark.slow
def test_surrogate_gradient_matches_central_differences_reverse_mode_and_pid():
    names = ("tau_d", "sigma_hat", "f_c_hat")
    fn, v = _objective_fn("niasa", names, "reverse")
    fwd, _ = _objective_fn("niasa", names, "forward")
    theta = jnp.log(jnp.asarray([7e-3, 5e6, 0.55]))
    _check_fd(fn, theta)
    np.testing.assert_allclose(np.asarray(fn(theta)[1]), np.asarray(fwd(theta)[1]), rtol=1e-9)
    fn, v = _objective_fn("pid", ("ki",), "forward")
    _check_fd(fn, jnp.log(jnp.asarray([v["ki"]])))


def test_ringing_and_unstable_settings_fail_the_exact_check():
    cfg = load_config(overrides=SHORT)
    v = T.controller_values(cfg)
    good, ringing, unstable = T.exact_check(cfg, "niasa", [v, {**v, "tau_d": 2e-3}, {**v, "tau_d": 0.5e-3}], 0, 32,
                                             10e-9, T.DEFAULT_MAX_REVERSALS)
    assert good["ok"] and good["max_reversals"] <= 9
    assert not ringing["ok"] and ringing["max_reversals"] > T.DEFAULT_MAX_REVERSALS
    assert not unstable["ok"] and unstable["unsettled"] == 32


def test_holdout_seed_is_never_the_training_seed():
    assert T.holdout_seed_for(4, None) == 5
    assert T.holdout_seed_for(4, 9) == 9
    with pytest.raises(NiasaError, match="hold-out"):
        T.holdout_seed_for(4, 4)


def test_tuned_toml_reads_back_to_the_same_study(tmp_path):
    """What `niasa tune` writes (dumps of the tuned Study) is read back by --config to the same Study,
    every section included (distributions, lists, the servo section, a tuned k_I)."""
    study = Study(friction={"model": "gms", "f_c_N": {"dist": "uniform", "low": 0.55, "high": 0.7}},
                  servo={"computational_delay": True, "vibration_band_hz": [2.0, 80.0]})
    tuned = study.replace(controller={"tau_d_s": 6.123456789e-3, "sigma_hat_N_per_m": 5.5e6, "ki_N_per_m_s": 7.7e7})
    path = tmp_path / "tuned.toml"
    path.write_text(dumps(tuned.to_dict(), "a header\nsecond line"))
    assert Study.from_toml(path) == tuned
    assert load_config(path) == tuned.to_dict()


@pytest.mark.slow
def test_tune_improves_training_surrogate_and_reports_a_holdout_of_another_seed(monkeypatch):
    """By construction: spy on every simulation the tuner asks for and check which seeds they use."""
    import importlib

    import niasa_jax.engine.runner as api

    fleet = importlib.import_module("niasa_jax.engine.fleet")  # the one runner: the exact checks and montecarlo run through it

    calls, state = [], {"holdout": False}
    real_run, real_mc, real_eval, real_descend = fleet.run_study, api.montecarlo, T.evaluate, T.descend
    real_trials = importlib.import_module("niasa_jax.engine.batch").run_trials

    def spy_run(study, controllers, n_trials, seed, **kw):
        calls.append(("grid" if kw.get("grid") is not None else "plain", int(seed), state["holdout"]))
        return real_run(study, controllers, n_trials, seed, **kw)

    def spy_mc(study, trials, seed, **kw):
        calls.append(("montecarlo", int(seed), state["holdout"]))
        return real_mc(study, trials=trials, seed=seed, **kw)

    def spy_eval(*a, **kw):
        state["holdout"] = True
        try:
            return real_eval(*a, **kw)
        finally:
            state["holdout"] = False

    descents = []

    def spy_descend(cfg, controller, names, **kw):
        descents.append(kw["seed"])
        return real_descend(cfg, controller, names, **kw)

    monkeypatch.setattr(fleet, "run_study", spy_run)
    monkeypatch.setattr(api, "montecarlo", spy_mc)
    monkeypatch.setattr(T, "evaluate", spy_eval)
    monkeypatch.setattr(T, "descend", spy_descend)
    study = Study.from_dict(SHORT)
    report, tuned = T.tune(study, tolerance_nm=10.0, trials=32, iterations=4, seed=7, holdout_trials=64)
    hist = report["stages"][0]["history"]
    assert hist[-1]["surrogate_ms"] < hist[0]["surrogate_ms"]  # the tuner improves its objective ...
    assert report["holdout"]["seed"] == 8 and report["training"]["seed"] == 7
    assert descents == [7]
    assert {s for _, s, holdout in calls if not holdout} == {7}  # training checks: the training trials only
    assert {s for _, s, holdout in calls if holdout} == {8}  # hold-out: the other seed only
    assert sum(kind == "montecarlo" for kind, _, _ in calls) == 2  # before and after, the montecarlo path
    # ... and the reported hold-out numbers are those of the tuned study on seed 8.
    again = real_mc(tuned, trials=64, seed=8, controllers=("pid", "niasa")).summary["niasa"]["10"]
    assert report["holdout"]["after"] == again
    assert report["parameters"]["after"]["tau_d"] == tuned.controller.tau_d_s
    # The hold-out ringing count is that of the same 64 trials of seed 8 (reversals > max after the profile).
    rev = real_trials(*build_study(tuned, "niasa"), np.array([10e-9]), 8, np.arange(64))["reversals"]
    assert report["holdout"]["ringing"]["after"] == {"trials": int(np.sum(rev > T.DEFAULT_MAX_REVERSALS)),
                                                    "max_reversals": int(rev.max())}


@pytest.mark.slow
def test_tune_refuses_when_every_setting_rings():
    study = Study.from_dict({**SHORT, "controller": {"tau_d_s": 2e-3}})
    with pytest.raises(NiasaError, match="rings or leaves a training trial unsettled"):
        T.tune(study, tolerance_nm=10.0, trials=16, iterations=1, lr=1e-6, seed=0, holdout_trials=16)


@pytest.mark.slow
def test_tune_cli_writes_a_config_montecarlo_takes_as_it_is(tmp_path):
    short = tmp_path / "study.toml"
    short.write_text(dumps(SHORT))
    out = tmp_path / "t"
    cmd = [sys.executable, "-m", "niasa_jax.cli"]
    subprocess.run(cmd + ["tune", "--config", str(short), "--out", str(out), "--trials", "16", "--iterations", "2",
                          "--holdout-trials", "64", "--quiet"], check=True)
    rep = json.loads((out / "tune.json").read_text())
    assert set(rep) >= {"parameters", "holdout", "iterations", "trial_steps", "seconds"}
    assert set(rep["holdout"]) >= {"seed", "trials", "before", "after"}
    subprocess.run(cmd + ["montecarlo", "--config", str(out / "tuned.toml"), "--trials", "64", "--seed",
                          str(rep["holdout"]["seed"]), "--controller", "niasa", "--out", str(tmp_path / "mc.json"),
                          "--quiet"], check=True)
    mc = json.loads((tmp_path / "mc.json").read_text())
    assert mc["controllers"]["niasa"] == rep["holdout"]["by_controller"]["after"]["niasa"]  # the same numbers, every band
    bad = subprocess.run(cmd + ["tune", "--out", str(out), "--seed", "3", "--holdout-seed", "3"], capture_output=True,
                         text=True)
    assert bad.returncode == 2 and "hold-out" in bad.stderr and bad.stderr.count("\n") == 1
