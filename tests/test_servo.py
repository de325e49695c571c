"""Servo effects (niasa_jax.servo): each does what it should (against an independent NumPy loop
written from the documented equations, with the Dahl update and the cycloidal reference of
tests/reference_servo.py, which imports nothing from the package) and nothing when off (bit for bit)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import trial_params
from reference_servo import cycloid_target_coords, dahl_step
from niasa_jax.models.control import PID
from niasa_jax.config import DEFAULTS, load_config
from niasa_jax.engine.batch import build_study, make_trial, run_trials
from niasa_jax.models.servo import ServoEffects, ServoParams, servo_params
from niasa_jax.engine.simulate import SimConfig, simulate

N_STEPS = 2400
TOL = jnp.asarray([3e-9, 10e-9])
TARGET = 0.04321
EFFECTS = {"delay": ServoEffects(delay=True), "quantise": ServoEffects(quantise=True),
           "ripple": ServoEffects(ripple=True), "vibration": ServoEffects(vibration=True),
           "all": ServoEffects(True, True, True, True)}


def _servo_numbers(seed=4):
    return servo_params(jax.random.key(seed), force_lsb=1e-3, ripple_amplitude=0.05, ripple_period=3e-3, target=TARGET,
                        vibration_rms=0.02, band_low_hz=20.0, band_high_hz=200.0)


def _numpy_pid(p, sp: ServoParams, effects: ServoEffects, substeps=4):
    """One PID trial on the Dahl plant, ideal encoder, with the servo effects: a plain loop."""
    f = lambda a: float(np.asarray(a))  # noqa: E731
    m, b, flim = f(p.stage.mass), f(p.stage.viscous), f(p.stage.force_limit)
    kp, ki, kd = f(p.controller.kp), f(p.controller.ki), f(p.controller.kd)
    D, T, dt = f(p.distance), f(p.duration), f(p.servo_period)
    sig, fc = f(p.friction.sigma), f(p.friction.f_c)
    lsb, A, kr = f(sp.force_lsb), f(sp.ripple_amplitude), f(sp.ripple_wavenumber)
    amps, om, ph = (np.asarray(a) for a in (sp.vibration_amplitude, sp.vibration_omega, sp.vibration_phase))
    h = dt / substeps

    def dac(u):
        return lsb * np.round(u / lsb) if effects.quantise else u

    def ext(x, t):  # ripple periodic in the ABSOLUTE position, vibration in time
        out = A * np.sin(kr * (x + TARGET)) if effects.ripple else 0.0
        return out + (np.sum(amps * np.sin(om * t + ph)) if effects.vibration else 0.0)

    x, v, F = -D, 0.0, float(np.clip(f(p.friction0), -fc, fc))
    integral = f(p.integral0)
    prev_e = -D - x
    pending = dac(integral)
    xs, us = [], []
    for k in range(N_STEPS):
        t = k * dt
        r, a_ref = cycloid_target_coords(t, D, T)
        e = r - x
        integral += dt * ki * e
        u = kp * e + kd * (e - prev_e) / dt + integral
        prev_e = e
        u = dac(min(max(u + f(p.ff_mass) * a_ref, -flim), flim))
        if effects.delay:
            u, pending = pending, u
        xs.append(x)
        us.append(u)
        for j in range(substeps):
            t0 = t + j * h
            vh = v + 0.5 * h * (u + ext(x, t0) - F - b * v) / m
            xn = x + h * vh
            F = dahl_step(F, xn - x, sig, fc)
            v = (vh + 0.5 * h * (u + ext(xn, t0 + h) - F) / m) / (1 + 0.5 * h * b / m)
            x = xn
    return np.array(xs), np.array(us)


def _jax_trace(effects, p):
    cfg = SimConfig(servo=effects, n_steps=N_STEPS, controller=PID())
    return jax.jit(lambda p: simulate(cfg, p, TOL, trace=True))(p)


@pytest.mark.parametrize("name", list(EFFECTS))
def test_servo_effect_matches_independent_loop_and_changes_the_motion(name):
    effects = EFFECTS[name]
    p = trial_params("pid", q=0.0)._replace(servo=_servo_numbers())
    _, tr = _jax_trace(effects, p)
    xs, us = _numpy_pid(p, _servo_numbers(), effects)
    np.testing.assert_allclose(np.asarray(tr.position), xs, rtol=0, atol=1e-13)
    # (the derivative gain k_D/T_s = 6.8e6 N/m turns 1e-17 m of rounding into 1e-10 N)
    np.testing.assert_allclose(np.asarray(tr.force), us, rtol=0, atol=1e-9)
    # ... and it is not a no-op: the motion differs from the loop without it (by 0.3 nm for a 1 mN
    # DAC quantum, by nanometres to micrometres for the others).
    _, off = _jax_trace(ServoEffects(), p)
    assert np.max(np.abs(np.asarray(tr.position) - np.asarray(off.position))) > 1e-10
    if effects.quantise:  # the applied force is on the DAC grid
        k = np.asarray(tr.force) / 1e-3
        np.testing.assert_allclose(k, np.round(k), rtol=0, atol=1e-9)
    if effects.delay:  # before the first computed force arrives, the amplifier holds the initial integral
        assert np.asarray(tr.force)[0] == pytest.approx(float(p.integral0), abs=1e-3 if effects.quantise else 0)


def test_vibration_is_band_limited_with_the_asked_rms():
    sp = _servo_numbers(9)
    f = np.asarray(sp.vibration_omega) / (2 * np.pi)
    assert np.all((f >= 20.0) & (f <= 200.0)) and len(np.unique(f)) == len(f)
    t = np.arange(0, 20.0, 1 / 8000.0)
    d = np.sum(np.asarray(sp.vibration_amplitude)[:, None] * np.sin(np.asarray(sp.vibration_omega)[:, None] * t
                                                                   + np.asarray(sp.vibration_phase)[:, None]), axis=0)
    assert np.sqrt(np.mean(d**2)) == pytest.approx(0.02, rel=0.02)
    spec = np.abs(np.fft.rfft(d * np.hanning(len(d)))) ** 2
    freq = np.fft.rfftfreq(len(d), 1 / 8000.0)
    assert spec[(freq > 19.5) & (freq < 200.5)].sum() / spec.sum() > 0.9999


def test_servo_off_changes_nothing():
    cfg = load_config()
    study, dyn = build_study(cfg, "niasa")
    assert study.servo == ServoEffects() and not study.servo.any
    p, _ = make_trial(study, jnp.asarray(3, jnp.uint32), jnp.asarray(7, jnp.uint32), dyn)
    assert p.servo is None
    # Numbers present but every effect off: the same bits as without them.
    q = trial_params("niasa")
    a = jax.jit(lambda p: simulate(SimConfig(n_steps=N_STEPS), p, TOL, trace=True))(q)
    b = jax.jit(lambda p: simulate(SimConfig(n_steps=N_STEPS, servo=ServoEffects()), p, TOL, trace=True))(
        q._replace(servo=_servo_numbers()))
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_servo_and_truth_keys_are_study_fields_validated_on_replace():
    from niasa_jax.errors import NiasaError
    from niasa_jax.config.study import KEY_DOCS, ServoSection, Study

    study = Study(servo={"force_lsb_N": 6.1e-4})
    assert isinstance(study.servo, ServoSection) and study.servo.force_lsb_N == 6.1e-4
    assert study.servo.vibration_band_hz == (1.0, 100.0) and study.to_dict()["servo"]["vibration_band_hz"] == [1.0, 100.0]
    for section, change, key in (("servo", {"force_lsb_N": -1e-3}, "servo.force_lsb_N"),
                                 ("servo", {"computational_delay": 1}, "servo.computational_delay"),
                                 ("servo", {"vibration_band_hz": [100.0, 10.0]}, "servo.vibration_band_hz"),
                                 ("friction", {"gms_stribeck_ratio": 0.5}, "friction.gms_stribeck_ratio"),
                                 ("friction", {"position_sigma_amplitude": 1.0}, "friction.position_sigma_amplitude"),
                                 ("servo", {"ripple_hz": 3.0}, "servo.ripple_hz")):
        with pytest.raises(NiasaError, match=key.replace(".", r"\.")):
            study.replace(**{section: change})
    # every key has its description in help()
    assert [f"{s}.{k}" for s, d in DEFAULTS.items() for k in d if f"{s}.{k}" not in KEY_DOCS] == []


@pytest.mark.slow
def test_servo_config_switches_effects_without_moving_other_draws():
    tol = np.array([3e-9, 10e-9])
    short = {"sim": {"record_s": 0.3}}
    off_study, off_dyn = build_study(load_config(overrides=short), "niasa")
    ref = run_trials(off_study, off_dyn, tol, 5, np.arange(512))
    on = {"computational_delay": True, "force_lsb_N": 6.1e-4, "ripple_amplitude_N": 0.02, "vibration_rms_N": 0.01}
    seed, i = jnp.asarray(5, jnp.uint32), jnp.asarray(11, jnp.uint32)
    p_off, _ = make_trial(off_study, seed, i, off_dyn)
    for key, value in on.items():  # each key turns its own effect on and moves no other draw
        study, dyn = build_study(load_config(overrides={**short, "servo": {key: value}}), "niasa")
        assert study.servo.any and sum(study.servo.__dict__.values()) == 1, key
        p_on, _ = make_trial(study, seed, i, dyn)
        for x, y in zip(jax.tree_util.tree_leaves(p_on._replace(servo=None)), jax.tree_util.tree_leaves(p_off)):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    study, dyn = build_study(load_config(overrides={**short, "servo": on}), "niasa")
    assert study.servo == ServoEffects(True, True, True, True)
    res = run_trials(study, dyn, tol, 5, np.arange(512))
    assert np.mean(res["settle_index"] != ref["settle_index"]) > 0.5
    # Every key at its off value: bit-identical to the default study.
    off = load_config(overrides={**short, "servo": dict(DEFAULTS["servo"])})
    res = run_trials(*build_study(off, "niasa"), tol, 5, np.arange(512))
    for k in ref:
        np.testing.assert_array_equal(res[k], ref[k])
