"""Loop shaping and feedforward ([shaping], niasa_jax.models.shaping) and `niasa tune --shaping`: the
filters against scipy (bilinear transform of the analog notch, lfilter with rest initial conditions),
the engine's command against the shaped PID and the feedforward written from their equations here,
and a shaped tune run whose accepted settings keep the margins, a refused one never simulated."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.signal import bilinear, lfilter, lfiltic

from niasa_jax.config.study import Study
from niasa_jax.errors import NiasaError
from niasa_jax.models import shaping as SH

TS = 1.0 / 8000.0
LP_HZ, NOTCH = 3000.0, (2500.0, 0.1, 0.7)


def scipy_filters():
    """(b, a) of the low-pass and the notch, from their definitions with scipy's bilinear transform."""
    al = 1.0 - math.exp(-2.0 * math.pi * LP_HZ * TS)
    f, zz, zp = NOTCH
    w = 2.0 * math.pi * f
    fs = w / math.tan(w * TS / 2.0) / 2.0  # prewarped: s = 2 fs (1 - z^-1)/(1 + z^-1), exact at w
    bn, an = bilinear([1.0, 2.0 * zz * w, w * w], [1.0, 2.0 * zp * w, w * w], fs=fs)
    return (np.array([al]), np.array([1.0, al - 1.0])), (bn, an)


@pytest.mark.slow
def test_output_filters_against_scipy():
    (bl, al), (bn, an) = scipy_filters()
    config = SH.ShapingConfig(lowpass=True, notch=True)
    params = SH.shaping_params(TS, lowpass_hz=LP_HZ, notch_hz=NOTCH[0], notch_zeta_zero=NOTCH[1], notch_zeta_pole=NOTCH[2],
                               mass_scale=1.0, velocity_gain=0.0, jerk_gain=0.0)
    u0 = 0.37
    u = u0 + np.random.default_rng(3).normal(size=400)

    def body(state, x):
        y, state = SH.shape(config, params, state, x)
        return state, y

    _, got = jax.lax.scan(body, SH.init(config, params, jnp.asarray(u0)), jnp.asarray(u))
    y_lp = lfilter(bl, al, u, zi=lfiltic(bl, al, [u0], [u0]))[0]
    want = lfilter(bn, an, y_lp, zi=lfiltic(bn, an, [u0, u0], [u0, u0]))[0]
    np.testing.assert_allclose(np.asarray(got), want, rtol=0, atol=1e-12)
    # the margins' filter: the same cascade as polynomials in z^-1
    b, a = SH.transfer(config, servo_period=TS, lowpass_hz=LP_HZ, notch_hz=NOTCH[0], notch_zeta_zero=NOTCH[1],
                       notch_zeta_pole=NOTCH[2])
    np.testing.assert_allclose(b, np.convolve(bl, bn), rtol=1e-12)
    np.testing.assert_allclose(a, np.convolve(al, an), rtol=1e-12)
    assert SH.transfer(SH.ShapingConfig(velocity=True), servo_period=TS, lowpass_hz=0.0, notch_hz=0.0,
                       notch_zeta_zero=0.1, notch_zeta_pole=0.7) is None


@pytest.mark.slow
def test_engine_command_is_the_shaped_pid_plus_feedforward():
    """One PID trial with every [shaping] part on: the engine's force trace against the PID (eqs. 7-12)
    on the traced error, filtered by scipy, plus s_m m_hat a_ref + k_v v_ref + k_j (a_ref(t+T) - a_ref(t))/T
    of the cycloidal profile in closed form."""
    from niasa_jax.engine.batch import build_study, make_trial
    from niasa_jax.engine.simulate import simulate

    kv, kj, sm = 4.0, 2e-4, 1.07
    study = Study().replace(sim={"record_s": 0.16, "tolerances_nm": [10]},
                            shaping={"output_lowpass_hz": LP_HZ, "output_notch_hz": NOTCH[0], "output_notch_zeta_zero": NOTCH[1],
                                     "output_notch_zeta_pole": NOTCH[2], "feedforward_mass_scale": sm,
                                     "feedforward_velocity_Ns_per_m": kv, "feedforward_jerk_kg_s": kj})
    with jax.enable_x64(True):
        static, dyn = build_study(study, "pid")
        p, info = make_trial(static, jnp.asarray(5, jnp.uint32), jnp.asarray(2, jnp.uint32), dyn)
        _, tr = jax.jit(lambda p: simulate(static.sim_config(), p, jnp.asarray([10e-9]), trace=True))(p)
    e = np.asarray(tr.reference) - np.asarray(tr.measurement)
    kp, kd, ki = study.controller.kp_N_per_m, study.controller.kd_Ns_per_m, study.resolved_ki_N_per_m_s
    i0 = float(p.integral0)
    integral = i0 + TS * ki * np.cumsum(e)
    u_fb = kp * e + (kd / TS) * np.diff(e, prepend=e[0]) + integral  # (the PID starts with e_{-1} = e_0)
    (bl, al), (bn, an) = scipy_filters()
    y = lfilter(bl, al, u_fb, zi=lfiltic(bl, al, [i0], [i0]))[0]
    y = lfilter(bn, an, y, zi=lfiltic(bn, an, [i0, i0], [i0, i0]))[0]
    D, T = float(p.distance), study.move.duration_s

    def acc(t):
        tau = np.clip(t / T, 0.0, 1.0)
        return 2 * np.pi * D / T**2 * np.sin(2 * np.pi * tau)

    t = np.arange(len(e)) * TS
    vel = D / T * (1 - np.cos(2 * np.pi * np.clip(t / T, 0.0, 1.0)))
    m_hat = float(info.mass) * (1 + float(info.mass_error))
    want = np.clip(y + sm * m_hat * acc(t) + kv * vel + kj * (acc(t + TS) - acc(t)) / TS, -20.0, 20.0)
    np.testing.assert_allclose(np.asarray(tr.force), want, rtol=1e-9, atol=1e-12)
    assert np.ptp(np.asarray(tr.force)) > 1.0  # a real move, not a trivially equal trace


def test_shaping_options_fail_in_one_line():
    from niasa_jax.studies import tune as T

    with pytest.raises(NiasaError, match="shaping.output_notch_hz"):
        Study(shaping={"output_notch_hz": 5000.0})
    with pytest.raises(NiasaError, match="--shaping needs --gains"):
        T.tune(Study(), tolerance_nm=10, shaping=("feedforward",))
    with pytest.raises(NiasaError, match="--shaping lowpass: the study's shaping.output_lowpass_hz is 0"):
        T.tune(Study(), tolerance_nm=10, gains=True, shaping=("lowpass",))
    with pytest.raises(NiasaError, match="unknown part 'fir'"):
        T.tune(Study(), tolerance_nm=10, gains=True, shaping=("fir",))


@pytest.mark.slow
def test_shaped_tune_keeps_the_margins_and_never_simulates_a_refused_setting(monkeypatch):
    """A 13-parameter run (NIASA's 5, low-pass, notch, feedforward; then the PID's k_I) with steps
    large enough to be refused: every setting the exact check simulates
    passes the margin check (spied), the refused ones never reach the simulator, and the result
    names each parameter with its unit and keeps the limits before and after."""
    from niasa_jax.studies import tune as T

    # k_D 1300 N s/m with both filters: NIASA's loop 49.2° / 22.4 dB, the PID's 44.1° / 22.7 dB; Adam's
    # first steps move each log-parameter by about --lr = 1: k_P x 2.7 alone leaves NIASA 27.7°, k_I x 7.4
    # the PID 5.9°, so some candidates are refused
    study = Study().replace(sim={"record_s": 0.3, "tolerances_nm": [50]}, controller={"kd_Ns_per_m": 1300.0},
                            shaping={"output_lowpass_hz": LP_HZ, "output_notch_hz": NOTCH[0]})
    limits = T.MarginLimits(6.0, 30.0)
    simulated, refused = [], []
    real, real_margins = T.exact_check, T.margin_check

    def spy(st, controller, settings, *a, **kw):
        for s in settings:
            simulated.append((controller, real_margins(st, controller, s, limits)))
        return real(st, controller, settings, *a, **kw)

    def spy_margins(st, controller, values, lim=T.MarginLimits(), **kw):
        out = real_margins(st, controller, values, lim, **kw)
        if not out["ok"]:
            refused.append(out["refusal"])
        return out

    monkeypatch.setattr(T, "exact_check", spy)
    monkeypatch.setattr(T, "margin_check", spy_margins)
    report, tuned = T.tune(study, tolerance_nm=50, gains=True, shaping=("lowpass", "notch", "feedforward"), trials=4,
                           iterations=3, holdout_trials=8, lr=1.0, margins=limits)
    names = report["stages"][0]["parameters"]
    assert len(names) + len(report["stages"][1]["parameters"]) == 13
    assert set(report["units"]) == set(report["parameters"]["after"]) and report["units"]["lp_hz"] == "Hz"
    assert all(m["ok"] for _, m in simulated) and simulated
    assert refused  # steps were refused by the margins, and none of them reached the simulator
    hist = [h for st in report["stages"] for h in st["history"]]
    assert all(h["exact"]["margins"]["ok"] for h in hist)  # every accepted iterate keeps the limits
    for c in ("niasa", "pid"):
        assert report["margins"]["after"][c]["ok"], c
    after = report["parameters"]["after"]
    assert tuned.shaping.output_lowpass_hz == after["lp_hz"] and tuned.shaping.feedforward_jerk_kg_s == after["ff_jerk"]


@pytest.mark.slow
def test_surrogate_gradient_through_the_shaping_parameters_matches_central_differences():
    """d(surrogate)/dθ of NIASA with every [shaping] parameter (log space, velocity and jerk linear),
    forward mode, against central differences (float64), at a point with the velocity and jerk
    feedforward off in the study (tuned from 0: in the loop anyway)."""
    from niasa_jax.engine.batch import local_mesh
    from niasa_jax.studies import tune as T

    study = Study().replace(sim={"record_s": 0.3, "tolerances_nm": [10]}, controller={"kd_Ns_per_m": 1300.0},
                            shaping={"output_lowpass_hz": LP_HZ, "output_notch_hz": NOTCH[0]})
    names = ("kp", "kd", "tau_d") + T.SHAPING_PARTS["lowpass"] + T.SHAPING_PARTS["notch"] + T.SHAPING_PARTS["feedforward"]
    with jax.enable_x64(True):
        static, dyn = T.objective_study(study, "niasa", names)
        mesh = local_mesh(None)
        fn = T.value_and_grad_fn(T.Objective(static, names, "forward"), mesh)
        idx = jax.device_put(jnp.arange(4, dtype=jnp.uint32),
                             jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("trials")))
        args = (jnp.asarray(3, jnp.uint32), dyn, jnp.asarray(10e-9), jnp.asarray(T.DEFAULT_WIDTH))
        v = {**T.controller_values(study), "ff_velocity": 2.0, "ff_jerk": -1e-4}
        theta = T.to_theta(names, v)
        loss, g, _ = fn(theta, idx, *args)
        assert T.host_values(names, theta)["ff_velocity"] == pytest.approx(2.0, rel=1e-15)
        assert float(loss) > 0 and np.all(np.asarray(g) != 0)
        h = 1e-6
        for j in range(len(names)):
            e = jnp.zeros_like(theta).at[j].set(h)
            fd = (float(fn(theta + e, idx, *args)[0]) - float(fn(theta - e, idx, *args)[0])) / (2 * h)
            assert float(g[j]) == pytest.approx(fd, rel=1e-4), names[j]
