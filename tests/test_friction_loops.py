"""The engine's plant with each friction law against a plain loop written from the laws' equations
(tests/reference_servo.py, tests/reference_maxwell.py; nothing from the package): one PID move on an
ideal encoder, the sampled positions to rounding level and the applied forces to the derivative
gain's rounding (k_D/T = 6.8e6 N/m turns 1e-17 m into 1e-10 N)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import reference_maxwell as RM
import reference_servo as RS
from helpers import trial_params
from niasa_jax.models.control import PID
from niasa_jax.models.friction import MODELS
from niasa_jax.models.friction import friction_params
from niasa_jax.engine.simulate import SimConfig
from niasa_jax.engine.simulate import simulate

N_STEPS = 2400  # 0.3 s: the 154 ms move and 146 ms of settling
SIGMA, FC = 8e6, 0.62
TOL = jnp.asarray([3e-9, 10e-9])


def _params(name):
    if name == "dahl_shape":
        return friction_params(name, SIGMA, FC, shape=1.5), RS.DahlShapeLaw(SIGMA, FC, 1.5)
    if name == "maxwell_slip":
        k, f = RM.layout_like_dahl(SIGMA, FC, 8)
        return friction_params(name, SIGMA, FC, n_elements=8), RS.MaxwellSlipLaw(k, f)
    if name == "lugre":
        p = MODELS["lugre"].params(SIGMA, FC, sigma1=300.0, sigma2=0.0, stribeck_ratio=1.2)
        vals = [float(v) for v in (p.sigma0, p.sigma1, p.sigma2, p.f_c, p.f_s, p.v_s)]
        assert vals[0] == SIGMA and vals[3] == FC and vals[4] == pytest.approx(1.2 * FC, rel=1e-15)
        return p, RS.LuGreLaw(*vals)
    return friction_params(name, SIGMA, FC), RS.NoFriction()


@pytest.mark.parametrize("name", ["dahl_shape", "maxwell_slip", "lugre", "none"])
def test_engine_plant_with_each_friction_law_equals_a_plain_loop(name):
    fp, law = _params(name)
    p = trial_params("pid", friction=fp, q=0.0)
    cfg = SimConfig(friction=MODELS[name], controller=PID(), n_steps=N_STEPS)
    _, tr = jax.jit(lambda p: simulate(cfg, p, TOL, trace=True))(p)
    f = lambda a: float(np.asarray(a))  # noqa: E731
    xs, us = RS.pid_loop(law, n_steps=N_STEPS, mass=f(p.stage.mass), viscous=f(p.stage.viscous),
                         force_limit=f(p.stage.force_limit), kp=f(p.controller.kp), ki=f(p.controller.ki),
                         kd=f(p.controller.kd), distance=f(p.distance), duration=f(p.duration),
                         servo_period=f(p.servo_period), ff_mass=f(p.ff_mass), friction0=f(p.friction0),
                         integral0=f(p.integral0))
    np.testing.assert_allclose(np.asarray(tr.position), xs, rtol=0, atol=1e-13)
    np.testing.assert_allclose(np.asarray(tr.force), us, rtol=0, atol=1e-9)
    # the move ends near the target and the friction law shaped it: not the frictionless motion
    assert abs(xs[-1]) < 1e-6
    if name != "none":
        free, _ = RS.pid_loop(RS.NoFriction(), n_steps=N_STEPS, mass=1.8, viscous=0.0, force_limit=20.0, kp=8e5,
                              ki=6e7, kd=850.0, distance=5e-3, duration=0.154, servo_period=1.25e-4,
                              ff_mass=f(p.ff_mass), friction0=0.0, integral0=f(p.integral0))
        assert np.max(np.abs(np.asarray(xs) - free)) > 1e-8
