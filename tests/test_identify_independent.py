"""Identification on logs that this project's code did not write: the independent simulator
(tests/independent_sim.py), written as MCAP with identification.write_log (issue 10)."""

from __future__ import annotations

import numpy as np
import pytest

import identification
import independent_sim as S
from identification.mcap import write_log


def _write(path, res):
    write_log(path, res["t"], res["position"], res["force"], res["command"], metadata=res["metadata"])
    return str(path)


@pytest.fixture(scope="module")
def zoh_log(tmp_path_factory):
    """Issue 10's first case on 8 settle-and-dwell moves: σ 6.3 N/µm, F_C 0.71 N, m 1.8 kg, b 0,
    the logged force held over the servo period (zoh), no force noise."""
    truth = S.Truth(sigma=6.3e6, f_c=0.71, mass=1.8, substeps=32)
    res = S.simulate(truth, S.settle_and_dwell(np.random.default_rng(3), n_moves=8), 3)
    return _write(tmp_path_factory.mktemp("zoh") / "zoh.mcap", res), truth


def _errors(result, truth):
    ps = result.parameters
    return {"sigma": ps["sigma"]["value"] / truth.sigma - 1, "f_c": ps["f_c"]["value"] / truth.f_c - 1,
            "mass": ps["mass"]["value"] / truth.mass - 1}


def test_zoh_log_meets_the_targets_and_the_wrong_timing_does_not(zoh_log):
    path, truth = zoh_log
    res = identification.identify(path, starts=1)
    err = _errors(res, truth)
    assert res.document["log"]["force_timing"] == "zoh"
    assert abs(err["sigma"]) < 0.01 and abs(err["f_c"]) < 0.005 and abs(err["mass"]) < 0.005, err
    lo, hi = res.parameters["viscous"]["ci95"]
    assert lo <= 0.0 <= hi, (lo, hi)  # b = 0 inside its interval
    assert res.nominal["usable"], res.nominal
    # the same log with the timing declared wrong: sigma misses the 1 % target (issue 10 measured +5 %)
    wrong = identification.identify(path, starts=1, force_timing="sampled")
    assert wrong.document["log"]["force_timing"] == "sampled"
    assert abs(_errors(wrong, truth)["sigma"]) > 0.01, _errors(wrong, truth)
    assert wrong.fit["relative_error"] > 1.5 * res.fit["relative_error"]


def test_random_disturbance_needs_the_drive_bandwidth_the_residual_picks(tmp_path):
    """Issue 10's third case on 8 moves: an unlogged random force (0.005 N, white per servo period)
    keeps the stage vibrating at its pre-rolling resonance (820 Hz) while it dwells, and the Dahl
    force relaxes cycle by cycle.  A drive low-passed at the derivative cutoff (1.2 kHz) drops that
    motion and σ comes out 5–7 % high; the default picks the drive cutoff by least residual."""
    truth = S.Truth(sigma=16e6, f_c=0.55, mass=1.2, disturbance_std=0.005, substeps=32)
    path = _write(tmp_path / "dist.mcap", S.simulate(truth, S.settle_and_dwell(np.random.default_rng(3), n_moves=8), 3))
    res = identification.identify(path, starts=1)
    drive = res.fit["drive"]
    cands = {c["cutoff_hz"]: c["rms_residual_N"] for c in drive["candidates"]}
    assert sorted(cands) == [1200.0, 1800.0, 2400.0, 3200.0]
    assert drive["chosen_by"] == "least residual" and cands[drive["cutoff_hz"]] == min(cands.values())
    assert drive["cutoff_hz"] > 1200.0
    err = _errors(res, truth)
    assert abs(err["sigma"]) < 0.01 and abs(err["f_c"]) < 0.005 and abs(err["mass"]) < 0.005, err
    assert res.parameters["sigma"]["ci95"][0] <= truth.sigma <= res.parameters["sigma"]["ci95"][1]
    lo, hi = res.parameters["viscous"]["ci95"]
    assert lo <= 0.0 <= hi, (lo, hi)
    # the drive held at the derivative cutoff (the former default): the bias the choice removes
    fixed = identification.identify(path, starts=1, drive_cutoff_hz=1200.0, approximation=False, model_check=False)
    assert fixed.fit["drive"]["cutoff_hz"] == 1200.0 and fixed.fit["drive"]["chosen_by"] == "--drive-cutoff-hz"
    assert _errors(fixed, truth)["sigma"] > 0.03, _errors(fixed, truth)
    assert fixed.fit["rmse_N"] == pytest.approx(cands[1200.0], rel=1e-6)


@pytest.mark.slow  # ~60 s on an idle 2-core machine (the 8-element Maxwell-slip plant at 32 RK4 substeps)
def test_maxwell_slip_log_gets_sigma_not_identified(tmp_path):
    """A Maxwell-slip plant (not Dahl): the residual-structure check calls the misfit out and the
    nominal model refuses, naming the check."""
    truth = S.Truth(friction="maxwell_slip", sigma=8e6, f_c=0.62, mass=1.8, substeps=32, force_noise_std=0.01)
    res = S.simulate(truth, S.settle_and_dwell(np.random.default_rng(4), n_moves=10), 4)
    out = identification.identify(_write(tmp_path / "ms.mcap", res), starts=1)
    sigma = out.parameters["sigma"]
    assert sigma["identified"] is False and "model_error" in sigma["failed_checks"], sigma
    assert "model error" in sigma["reason"]
    assert out.nominal["usable"] is False and "sigma.model_error" in out.nominal["failed_checks"]


@pytest.mark.slow
def test_interval_coverage_on_eight_seeds(tmp_path):
    """Eight seeds of one truth (σ 8 N/µm, b 2 N·s/m, 0.01 N force noise): every fitted parameter's
    95 % interval holds the truth in at least 6 of 8 logs (a correct 95 % interval fails this
    with probability 0.6 %; the full coverage run is benchmarks/identify_coverage.py)."""
    truths = [S.Truth(sigma=8e6, f_c=0.62, mass=1.8, viscous=2.0, force_noise_std=0.01, substeps=32)] * 8
    seeds = list(range(20, 28))
    # one trial at a time: the simulator's one-trial path (Python floats) is ~30x faster per trial than a batch of 8
    paths = [_write(tmp_path / f"c{i}.mcap", S.simulate(t, S.settle_and_dwell(np.random.default_rng(s), n_moves=12), s))
             for i, (t, s) in enumerate(zip(truths, seeds))]
    out = identification.identify(paths, starts=1)
    covered = {k: 0 for k in ("sigma", "f_c", "mass", "viscous")}
    t = truths[0]
    for e in out.document["logs"]:
        for k, tv in (("sigma", t.sigma), ("f_c", t.f_c), ("mass", t.mass), ("viscous", t.viscous)):
            lo, hi = e["parameters"][k]["ci95"]
            covered[k] += lo <= tv <= hi
    assert min(covered.values()) >= 6, covered


@pytest.mark.slow
def test_simulation_error_fit_recovers_the_truth(zoh_log):
    """The multiple-shooting fit (the simulator's own Verlet plant and Dahl model, driven by the
    logged force) started from the inverse-dynamics estimate lands on the truth."""
    path, truth = zoh_log
    res = identification.identify(path, starts=1, method="simulation_error")
    err = _errors(res, truth)
    assert abs(err["sigma"]) < 0.01 and abs(err["f_c"]) < 0.005 and abs(err["mass"]) < 0.005, err
    sim = res.entry["simulation_error"]["fit"]
    assert sim["rms_counts"] < 1.0, sim  # the encoder's own quantisation is 0.29 counts rms


@pytest.mark.slow  # ~20 s on a 2-core machine
def test_lugre_on_um_moves_gets_sigma_not_identified(tmp_path):
    """µm moves, where the residual is mostly noise and the in-sample check has no power: a LuGre
    plant (Stribeck F_S/F_C 1.2, bristle damping 300 N·s/m) is called out by the held-out misfit."""
    truth = S.Truth(friction="lugre", sigma=8e6, f_c=0.62, mass=1.8, substeps=32, force_noise_std=0.01, ff_mass=1.98)
    res = S.simulate(truth, S.micro_moves(np.random.default_rng(6), n_moves=12, servo_rate=truth.servo_rate), 6)
    out = identification.identify(_write(tmp_path / "lugre.mcap", res), starts=1)
    sigma = out.parameters["sigma"]
    assert sigma["model_error"]["misfit_rel_f_c"] > 0.01, sigma["model_error"]
    assert sigma["identified"] is False and "model_error" in sigma["failed_checks"], sigma
    assert out.nominal["usable"] is False and "sigma.model_error" in out.nominal["failed_checks"]
