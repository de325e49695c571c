"""Slow logs (issue 21 item 5): a correct-model closed-loop Dahl log of the independent simulator
(tests/independent_sim.py) at a 1 kHz servo, identified by method auto's simulation-error fit."""

from __future__ import annotations

import math

import numpy as np
import pytest

import identification
import independent_sim as S
from identification.mcap import write_log


def _gains(rate: float) -> dict:
    """PID of the fit-check benchmark's slow logs: a loop at rate/50 on 1.8 kg (ζ 0.6, integral time 0.1 s)."""
    wn = 2 * math.pi * rate / 50
    kp = 1.8 * wn**2
    return dict(kp=kp, kd=2 * 0.6 * math.sqrt(kp * 1.8), ki=kp / 0.1)


@pytest.mark.slow  # ~2-3 min on a loaded 2-core machine (the simulation-error fit's compilation most of it)
def test_1khz_settle_and_dwell_log_is_usable_within_the_targets(tmp_path):
    """20 settle-and-dwell moves at 1 kHz, no force noise (pre-rolling resonance 474 Hz above the
    150 Hz derivative cutoff): refused before ("the fit stopped at its 30 iterations without
    converging"; benchmarks/identify_fit_check.py --part dahl --rates 1000), now converged and
    usable with σ within 3 % and F_C within 1 % of the simulator's truth, mass within 0.5 %."""
    truth = S.Truth(substeps=32, sigma=8e6, f_c=0.62, mass=1.8, servo_rate=1000.0, **_gains(1000.0))
    res = S.simulate(truth, S.settle_and_dwell(np.random.default_rng([1, 7]), n_moves=20), 1)
    path = str(tmp_path / "slow.mcap")
    write_log(path, res["t"], res["position"], res["force"], res["command"], metadata=res["metadata"])
    out = identification.identify(path)
    e = out.entry
    assert e["method"] == "simulation_error", e.get("method_reason")
    ps = out.parameters
    err = {"sigma": ps["sigma"]["value"] / truth.sigma - 1, "f_c": ps["f_c"]["value"] / truth.f_c - 1,
           "mass": ps["mass"]["value"] / truth.mass - 1}
    assert abs(err["sigma"]) < 0.03 and abs(err["f_c"]) < 0.01 and abs(err["mass"]) < 0.005, err
    fit = e["simulation_error"]["fit"]
    assert fit["converged"], fit
    assert all(e["simulation_error"]["gates"].values()), e["simulation_error"]["gates"]
    assert out.nominal["usable"] is True, out.nominal["reason"]
