"""Hand-built single-trial parameters for simulator tests."""

import jax.numpy as jnp
import numpy as np

from niasa_jax.models.control import NIASAParams, PIDParams
from niasa_jax.models.friction import Dahl
from niasa_jax.engine.simulate import StageParams, TrialParams


def trial_params(controller="pid", *, friction=None, mass=1.8, viscous=0.0, q=61e-12, phase=0.37, distance=5e-3,
                 duration=0.154, ff_mass=None, friction0=-0.3, kp=8e5, kd=850.0, ki=6e7, tau_d=0.01,
                 sigma_hat=4e6, f_c_hat=0.6, play=122e-12, force_limit=20.0, rate=8000.0, noise_std=0.0):
    stage = StageParams(*map(jnp.asarray, (mass, viscous, force_limit, q, phase, noise_std)))
    if controller == "niasa":
        cp = NIASAParams(*map(jnp.asarray, (kp, kd, tau_d, sigma_hat, f_c_hat, play, 1e-2 * q)))
    else:
        cp = PIDParams(*map(jnp.asarray, (kp, ki, kd)))
    fp = Dahl.params(8e6, 0.62) if friction is None else friction
    ff = 1.8 * 1.15 if ff_mass is None else ff_mass
    return TrialParams(stage, fp, cp, jnp.asarray(distance), jnp.asarray(duration), jnp.asarray(ff),
                       jnp.asarray(friction0), jnp.asarray(friction0), jnp.asarray(friction0 * f_c_hat / 0.62),
                       jnp.asarray(-np.sign(distance)), jnp.asarray(1.0 / rate), jnp.zeros(2, jnp.uint32))
