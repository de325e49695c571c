"""The engine with a structured plant (issue 23) against a closed loop written here.

One PID move with Dahl friction on a stage with a flexible mode and a current loop, simulated by
``niasa_jax.engine.simulate`` with ``SimConfig.structure``, against a plain Python loop: the plant
matrices written from the equations of motion (:func:`test_structure.reference_matrices`),
discretised by ``scipy.signal.cont2discrete`` (ZOH), stepped in NumPy with the friction force held
over each substep and the Dahl law of ``reference_servo`` advanced along the friction contact's
increment, the PID of ``reference_servo.pid_loop``.  Also: the ``[structure]`` section of a study
reaches the trial's parameters (fixed numbers exactly, distributions within their bounds, one
stream per entry), and with no structure the engine's static study has none.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.signal import cont2discrete

from helpers import trial_params
from reference_servo import DahlShapeLaw, cycloid_target_coords
from test_structure import reference_matrices
from niasa_jax.config.study import Study
from niasa_jax.engine.batch import build_study, make_trial
from niasa_jax.engine.simulate import SimConfig, simulate
from niasa_jax.errors import NiasaError
from niasa_jax.models import structure as S
from niasa_jax.models.control import PID
from niasa_jax.models.friction import Dahl

RATE, SUB, N = 8000.0, 4, 2400  # 0.3 s: the 154 ms move and 146 ms of settling
M, SIGMA, F_C, F0 = 1.8, 8e6, 0.62, -0.3
KP, KD, KI, FF = 8e5, 850.0, 6e7, 1.8 * 1.15
MODE = (700.0, 0.01, -0.4, 0.5)  # f [Hz], zeta, phi_e, phi_m: non-collocated
LOOP_HZ = 2500.0


def reference_loop(a, bmat, cmat, s0):
    """The closed loop in plain Python/NumPy: encoder positions and commands per servo sample."""
    ts = 1.0 / RATE
    h = ts / SUB
    ad, bd, *_ = cont2discrete((a, bmat, cmat, np.zeros((2, 2))), h, method="zoh")
    law = DahlShapeLaw(SIGMA, F_C, 1.0)
    fr = law.init(F0)
    s = np.array(s0, dtype=float)
    integral, prev_e = F0, 0.0
    xs, us = [], []
    for k in range(N):
        r, a_ref = cycloid_target_coords(k * ts, 5e-3, 0.154)
        x = float(cmat[0] @ s)
        e = r - x
        integral += ts * KI * e
        u = KP * e + KD * (e - prev_e) / ts + integral
        prev_e = e
        u = min(max(u + FF * a_ref, -20.0), 20.0)
        xs.append(x)
        us.append(u)
        for _ in range(SUB):
            s_new = ad @ s + bd @ np.array([u, fr])
            fr = law.step(float(cmat[1] @ (s_new - s)), h)
            s = s_new
    return np.array(xs), np.array(us)


def test_structured_trial_matches_an_independent_loop():
    config = S.StructureConfig(modes=1, current_loop=1)
    sp = S.structure_params(M, 0.0, mode_frequency=[MODE[0]], mode_damping=[MODE[1]], mode_encoder=[MODE[2]],
                            mode_motor=[MODE[3]], current_bandwidth=LOOP_HZ)
    p = trial_params("pid", q=0.0, phase=0.0, kp=KP, kd=KD, ki=KI, ff_mass=FF, friction0=F0,
                     friction=Dahl.params(SIGMA, F_C))._replace(structure=sp)
    cfg = SimConfig(friction=Dahl(), controller=PID(), n_steps=N, substeps=SUB, structure=config)
    res, tr = jax.jit(lambda p: simulate(cfg, p, jnp.asarray([5e-9, 100e-9]), trace=True))(p)
    a, bmat, cmat = reference_matrices("modal", m=M, modes=[(MODE[0], MODE[1], MODE[2], MODE[3])], loop=1, f_c=LOOP_HZ)
    s0 = np.zeros(a.shape[0])
    s0[0], s0[-1] = -5e-3, F0  # at rest at the start, the current loop holding the friction force
    xs, us = reference_loop(a, bmat, cmat, s0)
    meas = np.asarray(tr.measurement)
    # Measured 7e-17 m and 1.2e-10 N (the engine's balanced expm vs scipy's, over 9600 substeps).
    assert np.max(np.abs(meas - xs)) < 1e-14  # [m]
    assert np.max(np.abs(np.asarray(tr.force) - us)) < 1e-8  # [N]
    a0, b0, c0 = reference_matrices("modal", m=M)
    xs_rigid, _ = reference_loop(a0, b0, c0, s0[:2])
    assert np.max(np.abs(xs_rigid - xs)) > 1e-8  # [m] the mode and the current loop matter (measured 2.9e-8)
    # Settling to ±100 nm from the reference's samples: after the last one outside the band (the
    # profile ends on sample 1232); ±5 nm is not reached within 0.3 s by the PID.
    r = np.array([cycloid_target_coords(k / RATE, 5e-3, 0.154)[0] for k in range(N)])
    outside = np.nonzero(np.abs(r - xs)[1232:] > 100e-9)[0]
    assert bool(res.settled[1]) and not bool(res.settled[0])
    assert float(res.settle_time[1]) == pytest.approx((outside[-1] + 1) / RATE, abs=1e-12)


def test_study_structure_reaches_the_trial():
    base = {"sim": {"record_s": 0.2}}
    st = {"mode_frequency_hz": [900.0, {"dist": "uniform", "low": 1500.0, "high": 2500.0}],
          "mode_damping": [0.02, 0.01], "mode_motor_participation": [0.5, 0.2], "mode_encoder_participation": [-0.4, 0.2],
          "current_loop_order": 2, "current_bandwidth_hz": {"dist": "loguniform", "low": 1e3, "high": 4e3}}
    static, dyn = build_study(Study.from_dict({**base, "structure": st}), "pid")
    assert static.structure == S.StructureConfig(modes=2, current_loop=2)
    draw = jax.jit(jax.vmap(lambda i: make_trial(static, jnp.asarray(7, jnp.uint32), i, dyn)[0]))
    sp = draw(jnp.arange(64, dtype=jnp.uint32)).structure
    f = np.asarray(sp.mode_frequency)
    assert f.shape == (64, 2) and np.all(f[:, 0] == 900.0) and np.all((f[:, 1] >= 1500) & (f[:, 1] <= 2500))
    assert np.unique(f[:, 1]).size == 64 and abs(np.mean(f[:, 1]) - 2000.0) < 120.0  # uniform: sd 289/sqrt(64) = 36
    bw = np.asarray(sp.current_bandwidth)
    assert np.all((bw >= 1e3) & (bw <= 4e3)) and np.corrcoef(bw, f[:, 1])[0, 1] ** 2 < 0.1  # own streams
    assert np.all(np.asarray(sp.mode_encoder) == np.array([-0.4, 0.2])) and np.all(np.asarray(sp.current_damping) == 2 ** -0.5)
    assert np.all(np.asarray(sp.mass) == np.asarray(draw(jnp.arange(64, dtype=jnp.uint32)).stage.mass))
    rigid, rdyn = build_study(Study.from_dict(base), "pid")
    assert rigid.structure is None and rdyn.structure is None and "structure" not in Study.from_dict(base).to_json_config()


@pytest.mark.parametrize("bad, field", [
    ({"mode_frequency_hz": [800.0], "mode_damping": [0.01], "mode_motor_participation": [0.5]}, "structure.mode_encoder_participation"),
    ({"mode_frequency_hz": [0.0], "mode_damping": [0.01], "mode_motor_participation": [0.5], "mode_encoder_participation": [0.5]},
     r"structure.mode_frequency_hz\[0\]"),
    ({"two_mass": True, "load_mass_kg": {"dist": "uniform", "low": 0.5, "high": 1.9}}, "structure.load_mass_kg"),
    ({"current_loop_order": 3}, "structure.current_loop_order"),
    ({"current_loop_order": 1, "current_bandwidth_hz": -5.0}, "structure.current_bandwidth_hz"),
    ({"mode_frequency_hz": [800.0], "mode_damping": [0.0], "mode_motor_participation": [0.5],
      "mode_encoder_participation": [0.5], "two_mass": True}, "structure.two_mass"),
    ({"modes": 2}, "structure.modes"),
])
def test_bad_structure_is_one_line_naming_the_field(bad, field):
    with pytest.raises(NiasaError, match=field) as exc:
        Study.from_dict({"structure": bad})
    assert "\n" not in str(exc.value)
