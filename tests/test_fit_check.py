"""The absolute fit check (identification.structure.fit_check, issue 21): a model that misses the
force far beyond what the log's own noise allows is refused, however few moves the log has; a
correct model passes.  Logs from tests/independent_sim.py (written from the equations)."""

from __future__ import annotations

import math

import numpy as np
import pytest

import identification
import independent_sim as S
from identification.mcap import write_log
from identification.inverse_dynamics import lowpass
from identification.structure import (D3_GAIN, FIT_CHECK_REL_F_C, NOISE_GAIN, NOISE_KAPPA, fit_check, fit_check_reason,
                                      force_noise_floor, noise_band)


def test_noise_floor_of_white_noise_on_a_smooth_force():
    """Var(Δ³n) = 20 s² for white n (1 + 9 + 9 + 1); a force smooth at the sample rate (a 5 Hz
    cycloid-like sine of 3 N at 8 kHz) adds (2π·5/8000)⁶·3² ≈ 4e-16 N² to it: the estimate is the noise."""
    assert D3_GAIN == 1 + 9 + 9 + 1
    rng = np.random.default_rng(0)
    n = 40_000
    t = np.arange(n) / 8000.0
    f = 3.0 * np.sin(2 * np.pi * 5.0 * t) + rng.normal(0.0, 0.02, n)
    w = np.ones(n)
    nf = force_noise_floor(f, w, "zoh")
    assert nf["noise_std_N"] == pytest.approx(0.02, rel=0.02)
    assert nf["floor_N2"] == pytest.approx(0.5 * 0.02**2, rel=0.04)  # the zoh residual sees (n_k-1 + n_k)/2
    assert force_noise_floor(f, w, "sampled")["floor_N2"] == pytest.approx(102 / 144 * 0.02**2, rel=0.04)
    assert NOISE_GAIN["sampled"] == pytest.approx((1 + 100 + 1) / 144)
    # unused samples (weight 0) are left out: a jump there does not raise the floor
    f2, w2 = f.copy(), w.copy()
    f2[1000:1010] += 50.0
    w2[995:1015] = 0.0
    assert force_noise_floor(f2, w2, "zoh")["noise_std_N"] == pytest.approx(nf["noise_std_N"], rel=0.01)


def test_noise_band_closed_forms_and_filtered_noise():
    """Without a low-pass, the spectrum's moments give the closed forms (zoh: gain 1/2, Σρ = 2,
    Σρ² = 3/2); with the derivative filter, the in-band gain is the variance of white noise averaged
    and low-passed by identification.inverse_dynamics (simulated, 400,000 samples)."""
    for timing in ("zoh", "sampled"):
        g, k1, k2 = noise_band(timing, 8000.0, None)
        assert g == pytest.approx(NOISE_GAIN[timing], rel=1e-3)
        assert (k1, k2) == pytest.approx(NOISE_KAPPA[timing], rel=1e-3)
    rng = np.random.default_rng(2)
    n = rng.normal(0.0, 1.0, 400_001)
    z = 0.5 * (n[1:] + n[:-1])
    for fs, fc in ((8000.0, 1200.0), (1000.0, 150.0)):
        g, k1, k2 = noise_band("zoh", fs, fc)
        y = lowpass(z, fs, fc)[1000:-1000]
        assert np.mean(y * y) == pytest.approx(g, rel=0.02), (fs, fc)
        yc = y - y.mean()
        rho = np.array([yc[l:] @ yc[:-l] for l in range(1, 400)]) / (yc @ yc)
        assert 1.0 + 2.0 * np.sum(rho) == pytest.approx(k1, rel=0.05)  # Parseval, against the sample autocorrelation
        assert 1.0 + 2.0 * np.sum(rho**2) == pytest.approx(k2, rel=0.05)


def test_fit_check_on_synthetic_residuals():
    """A residual that is the floor's noise passes; one with a structured force of 5 % of F_C on top
    is refused, and the statistic recovers that 5 %; the reason is one line."""
    rng = np.random.default_rng(1)
    n, s, fc = 20_000, 0.01, 0.62
    noise = rng.normal(0.0, s, n + 1)
    raw = 2.0 * np.sin(np.linspace(0, 20, n)) + noise[1:]  # the logged force
    r = 0.5 * (noise[1:] + noise[:-1])  # its zoh average, the model exact
    w = np.ones(n)
    ok = fit_check(r, w, raw, "zoh", fc, 5, force=raw)
    assert ok["passed"] and ok["lower_bound"] < FIT_CHECK_REL_F_C and ok["value"] < 0.01
    structured = 0.05 * fc * math.sqrt(2.0) * np.sin(np.linspace(0, 40, n))  # rms 5 % of F_C
    bad = fit_check(r + structured, w, raw, "zoh", fc, 5, force=raw, follows={"velocity": 0.8, "prerolling": 0.1})
    assert not bad["passed"] and bad["value"] == pytest.approx(0.05, rel=0.05)
    assert bad["follows"] == "velocity"
    why = fit_check_reason(bad)
    assert why.startswith("model does not explain the log") and "\n" not in why and "Stribeck" in why
    # a 27 % force error (issue 21's real log) is refused whatever F_C: here F_C is 50x the force
    # scale, so only the force's std (10 %) can refuse it
    miss = 0.27 * np.std(raw) * math.sqrt(2.0) * np.sin(np.linspace(0, 40, n))
    c27 = fit_check(r + miss, w, raw, "zoh", 100.0, 5, force=raw)
    assert c27["lower_bound"] < FIT_CHECK_REL_F_C and c27["lower_bound_rel_force_std"] == pytest.approx(0.27, rel=0.05)
    assert not c27["passed"]
    # the noise alone, ten times larger: still no refusal (the floor moves with it)
    big = rng.normal(0.0, 10 * s, n + 1)
    assert fit_check(0.5 * (big[1:] + big[:-1]), w, 2.0 * np.sin(np.linspace(0, 20, n)) + big[1:], "zoh", fc, 5)["passed"]


def _log(tmp_path, name, truth, seed=3, moves=8):
    res = S.simulate(truth, S.settle_and_dwell(np.random.default_rng(seed), n_moves=moves, dwell_s=0.1), seed)
    path = tmp_path / f"{name}.mcap"
    write_log(str(path), res["t"], res["position"], res["force"], res["command"], metadata=res["metadata"])
    return str(path)


def test_wrong_model_on_few_moves_is_refused_and_a_correct_one_passes(tmp_path):
    """8 moves: a strong Stribeck level (F_S/F_C 1.5) — the held-out model check has little power on
    so few moves — is refused by the fit check with a one-line reason that says what the residual
    follows, and the nominal is not usable; the same moves with a Dahl truth pass and stay usable."""
    base = dict(substeps=32, sigma=8e6, f_c=0.62, mass=1.8, force_noise_std=0.01)
    wrong = identification.identify(_log(tmp_path, "stribeck", S.Truth(stribeck_ratio=1.5, **base)), starts=1)
    fc = wrong.document["diagnostics"]["fit_check"]
    assert not fc["passed"] and fc["lower_bound"] > FIT_CHECK_REL_F_C
    for name in ("sigma", "f_c"):
        p = wrong.parameters[name]
        assert not p["identified"] and "fit_check" in p["failed_checks"]
        assert p["reason"].count("model does not explain the log") == 1
    assert not wrong.nominal["usable"] and "\n" not in wrong.nominal["reason"]
    assert "sigma.fit_check" in wrong.nominal["failed_checks"] and "f_c.fit_check" in wrong.nominal["failed_checks"]
    assert fc["follows"] == "velocity", fc["follows_explained_fraction"]
    right = identification.identify(_log(tmp_path, "dahl", S.Truth(**base)), starts=1)
    fr = right.document["diagnostics"]["fit_check"]
    assert fr["passed"] and fr["value"] < 0.5 * FIT_CHECK_REL_F_C, fr
    assert fr["force_noise_std_N"] == pytest.approx(0.01, rel=0.1)  # the truth's 0.01 N of noise
    assert fr["full_band_noise_floor_rms_N"] == pytest.approx(0.01 * math.sqrt(0.5), rel=0.1)  # zoh-averaged
    assert right.nominal["usable"], right.nominal
