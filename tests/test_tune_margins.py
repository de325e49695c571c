"""niasa tune --gains' margin check (niasa_jax.studies.tune.margin_check): the margins of the loop
linearised at the study's nominal plant against a frequency response computed here with scipy
(cont2discrete of the plant written from its equations, freqz of the PID's polynomials, crossovers
by brentq), and settings known to violate the limits refused."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.optimize import brentq
from scipy.signal import cont2discrete, freqz

from niasa_jax.config.study import Study
from niasa_jax.errors import NiasaError
from niasa_jax.studies import tune as T
from test_margins import pid_polys
from test_structure import reference_matrices

TS = 1.0 / 8000.0


def scipy_margins(a, b, c, kp, ki, kd, delay=False, kf=0.0):
    """(phase margin [deg], gain margin [dB]) of the PID (+ delay) on the plant (A, B[:, :2] = command,
    friction; C rows encoder, friction), friction a spring kf at the contact, from scipy alone."""
    a = a + kf * np.outer(b[:, 1], c[1])
    ad, bd, cd, _, _ = cont2discrete((a, b[:, :1], c[:1], np.zeros((1, 1))), TS, method="zoh")
    num, den = pid_polys(kp, ki, kd, TS, delay)

    def loop(f):
        f = np.atleast_1d(f)
        z = np.exp(2j * np.pi * f * TS)
        hp = (cd @ np.linalg.solve(z[:, None, None] * np.eye(len(ad)) - ad, np.broadcast_to(bd, (len(z),) + bd.shape)))[:, 0, 0]
        return hp * freqz(num, den, worN=2 * np.pi * f * TS)[1]

    f = np.geomspace(1.0, 3995.0, 1201)
    lf = loop(f)
    gc = [brentq(lambda x: abs(loop(x)[0]) - 1, f[i], f[i + 1], xtol=1e-12) for i in np.nonzero(np.diff(np.sign(np.abs(lf) - 1)))[0]]
    pm = min(abs((180 + np.degrees(np.angle(loop(x)[0])) + 180) % 360 - 180) for x in gc)
    pc = [brentq(lambda x: loop(x)[0].imag, f[i], f[i + 1], xtol=1e-12) for i in np.nonzero(np.diff(np.sign(lf.imag)))[0]
          if lf.real[i] < 0 and lf.real[i + 1] < 0]
    gms = [-20 * np.log10(abs(loop(x)[0])) for x in pc]
    return pm, min(g for g in gms if g > 0)


@pytest.mark.parametrize("delay", [False, True])
def test_pid_margins_at_the_rigid_nominal_plant_against_scipy(delay):
    study = Study().replace(servo={"computational_delay": delay})
    v = T.controller_values(study)
    got = T.margin_check(study, "pid", {})
    a, b, c = reference_matrices("rigid", m=1.8)
    pm, gm = scipy_margins(a, b, c, v["kp"], v["ki"], v["kd"], delay)
    assert got["margins"]["phase_margin_deg"] == pytest.approx(pm, abs=1e-6)
    assert got["margins"]["gain_margin_db"] == pytest.approx(gm, abs=1e-6)
    # the factory PID: PM 30.8°, accepted; with the computational delay PM 25.5° < 30°: refused
    assert got["ok"] == (not delay) and (delay == ("phase margin" in (got["refusal"] or "")))
    assert T.margin_check(study, "pid", {}, T.MarginLimits(6.0, 25.0))["ok"]  # the limit is the caller's


def test_niasa_margins_and_settings_that_violate_them():
    study = Study()
    v = T.controller_values(study)
    a, b, c = reference_matrices("rigid", m=1.8)
    got = T.margin_check(study, "niasa", {})
    ki = (v["sigma_hat"] + v["kp"]) / v["tau_d"]  # eq. 13 near a reversal, on the pre-sliding spring sigma_hat
    pm, gm = scipy_margins(a, b, c, v["kp"], ki, v["kd"], kf=v["sigma_hat"])
    assert got["ok"] and got["margins"]["phase_margin_deg"] == pytest.approx(pm, abs=1e-6)
    assert got["margins"]["gain_margin_db"] == pytest.approx(gm, abs=1e-6)
    # the sliding loop is reported: k_I = k_P / tau_d on the bare mass
    pm_s, _ = scipy_margins(a, b, c, v["kp"], v["kp"] / v["tau_d"], v["kd"])
    assert got["sliding"]["phase_margin_deg"] == pytest.approx(pm_s, abs=1e-6)
    # k_P and k_D up 15x: stable, PM 31°, but the gain margin (29.4 dB at the paper's gains) is 5.9 dB
    hot = T.margin_check(study, "niasa", {"kp": 15 * v["kp"], "kd": 15 * v["kd"]})
    pm, gm = scipy_margins(a, b, c, 15 * v["kp"], (v["sigma_hat"] + 15 * v["kp"]) / v["tau_d"], 15 * v["kd"], kf=v["sigma_hat"])
    assert hot["margins"]["stable"] and hot["margins"]["gain_margin_db"] == pytest.approx(gm, abs=1e-6) and gm < 6.0 < pm - 24
    assert not hot["ok"] and hot["refusal"].startswith("gain margin")
    # k_P up 3x alone: PM 19.7° < 30°
    lean = T.margin_check(study, "niasa", {"kp": 3 * v["kp"]})
    assert not lean["ok"] and lean["refusal"].startswith("phase margin") and 19 < lean["margins"]["phase_margin_deg"] < 20


def test_structured_nominal_plant_when_the_study_has_structure():
    if "structure" not in {f.name for f in dataclasses.fields(Study)}:
        pytest.skip("this Study has no [structure] section (struct23's branch adds it)")
    study = Study().replace(structure={"mode_frequency_hz": [800.0], "mode_damping": [0.02],
                                       "mode_motor_participation": [1.0], "mode_encoder_participation": [1.0]})
    config, params, text = T.nominal_plant(study)
    assert config.modes == 1 and "800 Hz" in text
    v = T.controller_values(study)
    a, b, c = reference_matrices("modal", m=1.8, modes=[(800.0, 0.02, 1.0, 1.0)])
    pm, gm = scipy_margins(a, b, c, v["kp"], v["ki"], v["kd"])
    got = T.margin_check(study, "pid", {})
    assert got["margins"]["phase_margin_deg"] == pytest.approx(pm, abs=1e-6)
    assert got["margins"]["gain_margin_db"] == pytest.approx(gm, abs=1e-6)
    # the structure map's cell (first mode at 1.7 kHz, 1 %) is this check with that mode (one code):
    # both loops against scipy, NIASA's with eq. 13's gain on the pre-sliding spring sigma_hat
    from niasa_jax.studies.structure_map import _cell_margins

    cell = _cell_margins(study, 1700.0, 0.01)
    a, b, c = reference_matrices("modal", m=1.8, modes=[(1700.0, 0.01, 1.0, 1.0)])
    for ctl, ki, kf in (("pid", v["ki"], 0.0), ("niasa", (v["sigma_hat"] + v["kp"]) / v["tau_d"], v["sigma_hat"])):
        pm, gm = scipy_margins(a, b, c, v["kp"], ki, v["kd"], kf=kf)
        assert cell[ctl]["phase_margin_deg"] == pytest.approx(pm, abs=1e-6), ctl
        assert cell[ctl]["gain_margin_db"] == pytest.approx(gm, abs=1e-6), ctl
    with pytest.raises(NiasaError, match="first_mode"):
        T.nominal_plant(study.replace(structure={"two_mass": True, "mode_frequency_hz": [], "mode_damping": [],
                                                 "mode_motor_participation": [], "mode_encoder_participation": []}),
                        first_mode=(1000.0, 0.02))


@pytest.mark.slow
def test_tune_gains_refuses_a_start_below_the_margins():
    study = Study().replace(sim={"record_s": 0.3, "tolerances_nm": [10]})
    with pytest.raises(NiasaError, match="margin check"):
        T.tune(study, tolerance_nm=10, gains=True, trials=2, iterations=1, holdout_trials=4,
               margins=T.MarginLimits(gain_db=30.0))  # NIASA's gain margin at the start: 29.4 dB
