"""`niasa log`'s logs (niasa_jax.studies.logsim.simulate_log) against the identifier (issue 21).

Two findings, measured (docs/identification.md, "`niasa log`'s own logs"; benchmarks/logsim_identify.py):

* A caller without JAX's float64 got a float32 log: absolute positions near 0.05 m have a float32
  spacing of 3.7 nm, 61 counts of the 61 pm encoder, and identify refused that log (σ −3 %,
  F_C +8 %, fit check).  simulate_log now runs under ``jax.enable_x64`` whatever the global
  setting: the first test checks the positions lie on the encoder's grid (plain arithmetic: a
  count is ``q · integer``), bit for bit equal to the float64 run.
* With float64, a 20-move NIASA log is identified at σ +0.4 … +0.9 %, F_C +0.3 … +0.7 % (6 seeds):
  the stage hunts by 1–2 counts in every dwell (NIASA's limit cycle with the 61 pm quantiser,
  thousands of count reversals) and the logged counts do not carry that pre-rolling motion.  The
  same simulation with its position logged at 1 pm is identified within 0.1 %: the simulator's
  dynamics and the identifier's model agree, the error is the encoder's.  The slow test asserts both
  against the truth given to the simulator.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest

from niasa_jax.studies.logsim import simulate_log

Q = 61e-12  # the simulator's default encoder resolution [m]


def test_simulate_log_is_float64_without_global_x64():
    kw = dict(min_distance=1e-6, distance=2e-6, dwell_s=0.01)
    with jax.enable_x64(False):  # a Python caller that never turned float64 on
        d32 = simulate_log(2, 0, **kw)
    d64 = simulate_log(2, 0, **kw)  # the suite runs with float64 on (conftest)
    for key in ("position", "force", "true_position", "friction_force"):
        assert d32[key].dtype == np.float64, key
        np.testing.assert_array_equal(d32[key], d64[key], err_msg=key)
    counts = d32["position"] / Q
    # on the grid: float32 at 0.05 m is off by up to half its 3.7 nm spacing, ~30 counts
    assert np.max(np.abs(counts - np.round(counts))) < 1e-6
    assert np.max(np.abs(d32["position"] - d32["true_position"])) <= 0.5 * Q * (1 + 1e-9)
    # the move of 1-2 um is resolved in counts (float32 would hold a handful of distinct values)
    assert np.unique(d32["position"]).size > 100


def test_logsim_pid_equals_the_independent_simulator():
    """The same moves under the same PID (k_P, k_D of the study defaults, k_I = config.auto_ki,
    feedforward mass +10 %, 61 pm, zoh): logsim's velocity Verlet (4 substeps) against
    tests/independent_sim.py's RK4 (32), both from rest with zero friction.  Measured: true positions
    within 0.33 nm, logged forces within 0.97 mN; at 16 substeps 0.10 nm (the difference is logsim's
    integration error, which falls with its step as h^2)."""
    import independent_sim as S

    from niasa_jax.config import auto_ki
    from niasa_jax.config.study import ControllerSection
    from niasa_jax.studies.logsim import move_schedule

    c, mass, x0, dwell, n, seed = ControllerSection(), 1.8, 0.05, 0.02, 3, 0
    moves = move_schedule(n, np.random.default_rng(seed), distance=5e-3, min_distance=1e-6, duration=0.154, dwell_s=dwell,
                          travel=0.1, servo_period=1 / 8000.0, x0=x0)  # simulate_log's own draw for this seed
    rows = [(t, x - x0, d, T) for t, x, d, T in moves]
    sched = S._schedule(rows, rows[-1][0] + rows[-1][3] + dwell)
    truth = S.Truth(kp=c.kp_N_per_m, kd=c.kd_Ns_per_m, ki=auto_ki(c.kp_N_per_m, c.kd_Ns_per_m, mass), ff_mass=1.1 * mass,
                    substeps=32, encoder=Q, x0=x0)
    ref = S.simulate(truth, sched, seed)
    err = {}
    for sub in (4, 16):
        d = simulate_log(n, seed, controller="pid", dwell_s=dwell, substeps=sub)
        assert d["t"].size == ref["t"].size
        np.testing.assert_allclose(d["command"], ref["command"], rtol=0, atol=1e-15)
        err[sub] = (np.max(np.abs(d["true_position"] - ref["true_position"])), np.max(np.abs(d["force"] - ref["force"])))
    assert err[4][0] < 1e-9 and err[4][1] < 2e-3, err  # 1 nm of 1 mm moves; 2 mN = 0.3 % of F_C
    assert err[16][0] < 0.5 * err[4][0], err  # converges with logsim's step: integration, not a convention


def _identify(path):
    from identification import identify

    r = identify(str(path))
    ps = r.parameters
    return r, {k: ps[k]["value"] for k in ("sigma", "f_c")}


@pytest.mark.slow
def test_niasa_log_20_moves_against_the_truth(tmp_path):
    """`niasa log --moves 20` (seed 0, the defaults: σ 8 N/µm, F_C 0.62 N, 61 pm, NIASA) and the same
    simulation with its position logged at 1 pm; ~1 min under load."""
    from identification.mcap import load_log, write_log
    from niasa_jax.cli import main

    path = tmp_path / "log20.mcap"
    assert main(["log", "--out", str(path), "--moves", "20", "--seed", "0"]) == 0
    truth = {"sigma": 8e6, "f_c": 0.62}
    log = load_log(path)
    assert log.metadata["truth"]["sigma_N_per_m"] == "8000000.0"
    r, val = _identify(path)
    # the 61 pm log: usable, sigma within its target (6 seeds: +0.41 ... +0.86 %; F_C +0.32 ... +0.68 %,
    # so F_C's +-0.5 % is not asserted here: that share is the quantiser's, the 1 pm log below)
    assert r.nominal["usable"], r.nominal["reason"]
    assert abs(val["sigma"] / truth["sigma"] - 1) < 0.01
    sigma_61pm = val["sigma"]

    # the same simulation, its position logged at 1 pm: the accuracy targets, with room
    d = simulate_log(20, 0)
    np.testing.assert_array_equal(d["position"], log.position)  # the CLI wrote this simulation
    q = 1e-12
    md = {k: dict(v) for k, v in d["metadata"].items()}
    md["stage"]["encoder_resolution_m"] = str(q)
    fine = tmp_path / "log20_1pm.mcap"
    write_log(str(fine), d["t"], q * np.round(d["true_position"] / q), d["force"], d["command"], metadata=md)
    r, val = _identify(fine)
    assert r.nominal["usable"], r.nominal["reason"]
    # within the targets (sigma 1 %, F_C 0.5 %) and tighter: 6 seeds measured |error| <= 0.07 %, so a
    # bound of 0.2 % tells the encoder's share (sigma +0.86 % on this seed at 61 pm) from the rest
    assert abs(val["sigma"] / truth["sigma"] - 1) < 0.002  # measured -0.04 %
    assert abs(val["f_c"] / truth["f_c"] - 1) < 0.002  # measured -0.02 %
    assert abs(sigma_61pm / truth["sigma"] - 1) > 0.002  # the 61 pm log's error is the encoder's
