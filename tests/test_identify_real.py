"""`niasa identify` on real logs of a friction device that is not Dahl's (data/brfd-*.mcap, issue 21).

The banded rotary friction device (data/README.md) is a band-brake damper with backlash, driven in
displacement, its force from a load cell at 1024 Hz: kN forces, a 1.49 µm step, no known mass, no
command topic. A nominal model is what a controller runs on, so the verdict must be honest: exit 0,
the nominal NOT usable, and the reason the fit check's (the model leaves far more force unexplained
than the log's noise allows). The independent reference for the fit itself is a NumPy least-squares
fit of a model that Dahl's law contains in its limit σ → ∞ (Coulomb + viscous + offset + mass on a
smoothed central-difference velocity and acceleration): the identifier's fit may not be worse.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BRFD_2HZ = os.path.join(ROOT, "data", "brfd-2hz.mcap")
BRFD_KOCAELI = os.path.join(ROOT, "data", "brfd-kocaeli.mcap")


def _identify_with(log: str, where, *options: str) -> tuple[int, dict | None, str]:
    import contextlib
    import io

    from niasa_jax.cli import main

    where.mkdir(parents=True, exist_ok=True)
    out = where / "nominal.json"
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        rc = main(["identify", log, "--out", str(out), "--no-plot", "--quiet", *options])
    return rc, (json.loads(out.read_text()) if out.exists() else None), err.getvalue()


def _coulomb_lstsq_rel_error(log: str) -> float:
    """rms(F - A c) / rms(F) of F ~ F_C sgn(v) + b v + offset + m a (NumPy, 5-sample moving average, central differences)."""
    from identification.mcap import load_log

    L = load_log(log)
    t, x, f = np.asarray(L.t), np.asarray(L.position), np.asarray(L.force)
    dt = float(t[1] - t[0])
    xs = np.convolve(x, np.ones(5) / 5, mode="same")
    v = np.gradient(xs, dt)
    a = np.gradient(v, dt)
    keep = slice(10, -10)
    A = np.c_[np.sign(v), v, np.ones_like(v), a][keep]
    c, *_ = np.linalg.lstsq(A, f[keep], rcond=None)
    r = f[keep] - A @ c
    return float(np.sqrt(np.mean(r**2)) / np.sqrt(np.mean(f[keep] ** 2)))


def test_real_friction_damper_harmonic_log_is_refused_by_the_fit_check(tmp_path):
    """3.5 s at 2 Hz, 21 reversals: the Dahl fit leaves ~40 % of the force (a third of F_C) unexplained
    against a noise floor of tens of newtons — never a usable nominal, whatever the number of moves."""
    rc, doc, err = _identify_with(BRFD_2HZ, tmp_path)
    assert rc == 0, err
    assert doc["log"]["force_timing"] == "sampled" and doc["log"]["samples"] == 3585
    fc = doc["diagnostics"]["fit_check"]
    assert not fc["passed"] and fc["lower_bound"] > 10 * fc["threshold"], fc
    assert fc["unexplained_rms_N"] > 50 * fc["noise_floor_rms_N"], fc
    nominal = doc["nominal"]
    assert nominal["usable"] is False
    assert {"sigma.fit_check", "f_c.fit_check"} <= set(nominal["failed_checks"]), nominal["failed_checks"]
    assert not doc["parameters"]["sigma"]["identified"] and not doc["parameters"]["f_c"]["identified"]
    # the fit is no worse than a least-squares fit of a model that Dahl's law contains
    ref = _coulomb_lstsq_rel_error(BRFD_2HZ)
    assert 0.2 < doc["fit"]["relative_error"] <= ref, (doc["fit"]["relative_error"], ref)
    # the Kalman fit cannot start from a fit whose mass went to 0: one line that names what to do instead
    rc, _, err = _identify_with(BRFD_2HZ, tmp_path / "pem", "--method", "prediction_error")
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1 and "--method inverse_dynamics" in lines[0] and "Traceback" not in err, err


@pytest.mark.slow
def test_real_friction_damper_earthquake_log_ends_in_a_verdict(tmp_path):
    """26.7 s of the Kocaeli record (1,411 reversals, many small): once a traceback (a negative mass from
    the first regression); now exit 0 and NOT usable by the fit check."""
    rc, doc, err = _identify_with(BRFD_KOCAELI, tmp_path)
    assert rc == 0, err
    assert "Traceback" not in err
    assert doc["nominal"]["usable"] is False
    fc = doc["diagnostics"]["fit_check"]
    assert not fc["passed"] and fc["lower_bound"] > 3 * fc["threshold"], fc
    assert doc["fit"]["relative_error"] <= _coulomb_lstsq_rel_error(BRFD_KOCAELI)
