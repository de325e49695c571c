"""A long log's checks, window by window (identification.moments, the blocked low-pass and
autocorrelation): equal to the whole-array path on logs short enough for both, to a stated
relative tolerance (the sums are taken in another order).

References: the whole-array functions themselves, which the golden identify case pins bit for bit
(tests/test_golden.py), and for the low-pass scipy's filtfilt through them
(tests/test_identify.py::test_numpy_zero_phase_lowpass_equals_scipy_filtfilt)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from identification.intervals import autocorrelation_factor, autocorrelation_factor_blocked
from identification.inverse_dynamics import lowpass

ROOT = Path(__file__).resolve().parents[1]
#: relative tolerance of the windowed checks against the whole-array ones (measured on the example
#: log: 4e-13 at most, the structure check's linearised shift of b)
REL = 1e-9


@pytest.mark.parametrize("fc", [100.0, 1200.0, 3500.0])
def test_blocked_lowpass_equals_the_one_transform(fc):
    rng = np.random.default_rng(3)
    x = 0.1 + np.cumsum(rng.normal(size=20_001)) * 1e-6
    whole = lowpass(x, 8000.0, fc, offset=x[0])
    blocked = lowpass(x, 8000.0, fc, offset=x[0], block=1024)
    assert np.max(np.abs(blocked - whole)) <= 1e-14 * np.ptp(x)
    # and the offset is what is subtracted (the one transform of x − x[0] itself)
    assert np.array_equal(whole, lowpass(x - x[0], 8000.0, fc))


@pytest.mark.parametrize("ar", [0.0, 0.5, 0.995])
def test_blocked_autocorrelation_factor_equals_the_one_transform(ar):
    rng = np.random.default_rng(4)
    e = rng.normal(size=60_000)
    x = np.empty_like(e)
    x[0] = e[0]
    for i in range(1, e.size):  # AR(1): κ = (1 + a)/(1 − a) for a long series
        x[i] = ar * x[i - 1] + e[i]
    k_whole, k_blocked = autocorrelation_factor(x + 2.0), autocorrelation_factor_blocked(x + 2.0, block=4096, max_lag=16)
    assert k_blocked == pytest.approx(k_whole, rel=1e-12)
    assert k_whole == pytest.approx((1 + ar) / (1 - ar), rel=0.25)


def _compare(a, b, path=""):
    """Paths where a and b differ beyond ``REL`` (floats), or at all (the rest)."""
    if isinstance(a, dict):
        out = [f"{path}: keys {sorted(set(a) ^ set(b))}"] if set(a) != set(b) else []
        return out + [d for k in a if k in b for d in _compare(a[k], b[k], f"{path}.{k}")]
    if isinstance(a, (list, tuple)):
        if len(a) != len(b):
            return [f"{path}: length {len(a)} != {len(b)}"]
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in _compare(x, y, f"{path}[{i}]")]
    if isinstance(a, float) and isinstance(b, float):
        ok = a == b or abs(a - b) <= REL * max(abs(a), abs(b))
        return [] if ok else [f"{path}: {a!r} != {b!r}"]
    return [] if a == b else [f"{path}: {a!r} != {b!r}"]


@pytest.mark.slow  # ~25 s: the example log's fit and both linearisations' compilation
def test_windowed_checks_equal_the_whole_array_checks_on_the_example_log():
    from identification.api import prepare_log
    from identification.fit import FitOptions, fit_logs
    from identification.mcap.read import load_log
    from identification.report import analyse, linearise
    from identification.structure import residual_follows, residual_follows_moments, windowed_cross, windowed_tilde

    prep = prepare_log(load_log(ROOT / "data" / "example.mcap"))
    opts = FitOptions(starts=1)
    res = fit_logs([prep], opts)[0]
    p = np.asarray(res.params)
    probes = [p * 1.001, p * 0.999]
    whole = linearise(prep, p, opts.fit_mask())
    windowed = linearise(prep, p, opts.fit_mask(), window=4096)  # 10 windows, the last partial
    assert whole["J"] is not None and windowed["J"] is None
    np.testing.assert_allclose(windowed["r"], whole["r"], rtol=0, atol=1e-12 * np.max(np.abs(whole["r"])))
    a = analyse(prep, res, opts, p_alt=probes, lin=whole)
    b = analyse(prep, res, opts, p_alt=probes, lin=windowed)
    assert "model_check" in b["diagnostics"] and "statistic" in b["diagnostics"]["model_check"]
    diffs = _compare(a, b)
    assert not diffs, diffs[:8]
    for interval in ("sandwich", "gauss_newton"):
        diffs = _compare(analyse(prep, res, opts, interval=interval, lin=whole, model_check=False),
                         analyse(prep, res, opts, interval=interval, lin=windowed, model_check=False))
        assert not diffs, (interval, diffs[:8])
    # what the residual follows (named only when the fit check fails; computed here either way)
    mom, blind = windowed["moments"], np.zeros(len(windowed["idx"]), bool)
    JtC, finite = windowed_cross(windowed["pass"], blind, float(p[0]), float(p[1]), 0)
    M = np.linalg.pinv(mom.H, rcond=1e-12, hermitian=True) @ JtC
    tilde = windowed_tilde(windowed["pass"], blind, M, float(p[0]), float(p[1]), 0, mom.uniq)
    follows = residual_follows(whole["J"], whole["r"], prep, float(p[0]), float(p[1]), None, 0)
    got = residual_follows_moments(tilde)
    assert finite and set(got) == set(follows)
    for key in follows:
        assert got[key] == pytest.approx(follows[key], rel=1e-8, abs=1e-12), key


@pytest.mark.slow  # ~15 s: two fits of the example log
def test_streamed_lm_fit_equals_the_device_copy_fit(monkeypatch):
    """identification.fit.run_lm_streamed (the log on the host, a window at a time on the device)
    against the one-device-copy fit of the same log (whole-array normal equations)."""
    from identification import fit as F
    from identification.api import prepare_log
    from identification.mcap.read import load_log

    prep = prepare_log(load_log(ROOT / "data" / "example.mcap"))
    opts = F.FitOptions(starts=3)
    whole = F.fit_logs([prep], opts)[0]
    monkeypatch.setattr(F, "STREAM_SAMPLES", 1000)
    monkeypatch.setattr(F, "WINDOW", 4096)  # 10 windows, the last partial
    streamed = F.fit_logs([prep], opts)[0]
    np.testing.assert_allclose(streamed.params, whole.params, rtol=1e-12, atol=1e-12 * abs(whole.params[1]))
    assert streamed.objective == pytest.approx(whole.objective, rel=1e-12)
    assert (streamed.start, streamed.iterations, streamed.converged) == (whole.start, whole.iterations, whole.converged)


def test_blocked_fit_check_equals_the_whole_array_one(monkeypatch):
    """identification.structure.fit_check (its noise floor, band-limited residual and force spread)
    a block at a time against the whole-array expressions on the same 20,000 samples."""
    from identification import inverse_dynamics as M
    from identification import structure as S

    rng = np.random.default_rng(5)
    n = 20_000
    t = np.arange(n) / 8000.0
    force = 0.6 * np.sin(2 * np.pi * 3.0 * t) + rng.normal(0, 0.01, n)
    r = 0.002 * np.sin(2 * np.pi * 40.0 * t) + rng.normal(0, 0.004, n)
    w = np.ones(n)
    w[:20] = w[-20:] = 0.0
    w[7000:7400] = 0.0  # a gap
    kw = dict(force=force, sample_rate_hz=8000.0, cutoff_hz=1200.0)
    whole = S.fit_check(r, w, force, "zoh", 0.6, 5, **kw)
    monkeypatch.setattr(S, "CHECK_BLOCK", 1000)
    monkeypatch.setattr(M, "LOWPASS_BLOCK", 1000)
    blocked = S.fit_check(r, w, force, "zoh", 0.6, 5, **kw)
    assert set(blocked) == set(whole)
    for key, value in whole.items():
        if isinstance(value, float):
            assert blocked[key] == pytest.approx(value, rel=1e-12, abs=1e-300), key
        else:
            assert blocked[key] == value, key
    assert whole["force_noise_std_N"] == pytest.approx(0.01, rel=0.05)  # the white noise put on the force


def test_blocked_play_operator_equals_the_one_scan(monkeypatch):
    from identification import inverse_dynamics as M

    rng = np.random.default_rng(6)
    x = 0.1 + np.cumsum(rng.normal(size=30_001)) * 1e-9
    whole = M.play_operator(x, 3e-9)
    monkeypatch.setattr(M, "PLAY_BLOCK", 4096)  # 8 blocks, the last one padded
    assert np.array_equal(M.play_operator(x, 3e-9), whole)
    # against the recursion itself, y_k = clip(y_{k-1}, x_k − h, x_k + h)
    y, ref = x[0], np.empty_like(x)
    for k, xk in enumerate(x):
        y = min(max(y, xk - 3e-9), xk + 3e-9)
        ref[k] = y
    np.testing.assert_allclose(whole, ref, rtol=0, atol=1e-15)


@pytest.mark.slow  # ~10 s: EMPS's fit and both linearisations
def test_windowed_checks_equal_the_whole_array_checks_on_the_real_emps_log():
    """The same comparison on a log no code of the project made: EMPS (data/emps.mcap, a real 1 kHz
    stage, 24,841 samples) linearised in windows of 4096 (7 windows) against the whole array."""
    from identification.api import prepare_log
    from identification.fit import FitOptions, fit_logs
    from identification.mcap.read import load_log
    from identification.report import analyse, linearise

    prep = prepare_log(load_log(ROOT / "data" / "emps.mcap"))
    opts = FitOptions(starts=1)
    res = fit_logs([prep], opts)[0]
    p = np.asarray(res.params)
    whole = linearise(prep, p, opts.fit_mask())
    windowed = linearise(prep, p, opts.fit_mask(), window=4096)
    assert windowed["J"] is None
    np.testing.assert_allclose(windowed["r"], whole["r"], rtol=0, atol=1e-12 * np.max(np.abs(whole["r"])))
    probes = [p * 1.001, p * 0.999]
    diffs = _compare(analyse(prep, res, opts, p_alt=probes, lin=whole), analyse(prep, res, opts, p_alt=probes, lin=windowed))
    assert not diffs, diffs[:8]
