"""A small closed loop with up to 30 tunable parameters, for the tuning benchmarks (issue 23, items 3–4).

Shared by ``benchmarks/tune_gradient_cost.py`` (what a gradient costs) and
``benchmarks/tune_structured_vs_blackbox.py`` (gradient vs CMA-ES on a ≥ 10-parameter problem).
Written from the engine's pieces so that it can take parameters the engine's controllers do not
have: the plant is either the rigid mass with the engine's velocity-Verlet substep and exact Dahl
update (:func:`niasa_jax.engine.simulate.plant_substep`), or a structured plant from
:mod:`niasa_jax.models.structure` (zero-order-hold at the substep, friction held over the substep
and updated exactly along the contact's increment); the cycloidal profile; an ideal encoder.  The
parameters (log-scales or additive terms, all 0 at the start) are the first P of:

    k_P, k_D, k_I                                  PID gains (× e^θ of the factory 0.8 N/µm, 850 N s/m, auto k_I)
    f_lp                                           first-order low-pass on the controller output (2 kHz × e^θ)
    notch 1: f, ζ_zero, ζ_pole                     biquad notch on the output (bilinear, prewarped; 1.5 kHz, 0.1, 0.7)
    feedforward: mass, velocity, jerk              m̂ e^θ a_ref, 10 θ v_ref [N s/m], 1e-4 θ j_ref
    notch 2: f, ζ_zero, ζ_pole                     (2.5 kHz, 0.1, 0.7)
    FIR feedforward taps w_j, j = 1 … 17           0.01 m̂ θ_j a_ref(t − j T_s)

A filter or term is in the loop (static structure) exactly when one of its parameters is.  Trials
(σ, F_C, the mass estimate's error, the initial friction force) are drawn per trial from a key.

**Metrics in the carry.**  The tuner's surrogate, the soft last-exit time
$\\tilde t = T_s\\sum_{k\\ge k_{end}}(1 - \\prod_{j\\ge k}(1 - o_j))$ (:func:`niasa_jax.studies.tune.soft_settle_time`),
is accumulated forward in time in one scalar, $A_n = (1 - o_n)(A_{n-1} + 1)$ for $n \\ge k_{end}$
($A_n = \\sum_{k \\le n}\\prod_{j=k}^{n}(1 - o_j)$), $\\tilde t = T_s(N - k_{end} - A_N)$: no error trace is
stored and no cumulative product is differentiated.  ``metric="trace"`` keeps the tuner's form
(the error trace out of the scan, then ``soft_settle_time``) for comparison.  The exact last exit
from the band is carried too (``last_out``), for the exact check.
"""

from __future__ import annotations

import math
from typing import Any, Callable, NamedTuple

NAMES = (["kp", "kd", "ki", "lp_f", "n1_f", "n1_zz", "n1_zp", "ff_mass", "ff_vel", "ff_jerk", "n2_f", "n2_zz", "n2_zp"]
         + [f"fir_{j}" for j in range(1, 18)])
NOTCH_DEFAULTS = {"n1": (1500.0, 0.1, 0.7), "n2": (2500.0, 0.1, 0.7)}
LOWPASS_HZ = 2000.0

TS = 1.0 / 8000.0
SUBSTEPS = 4
MASS = 1.8
KP, KD = 8e5, 850.0
DISTANCE, DURATION = 5e-3, 0.154
FORCE_LIMIT = 20.0


class Layout(NamedTuple):
    """Static structure from the parameter names: which filters and terms are in the loop."""

    names: tuple[str, ...]
    lowpass: bool
    notches: tuple[str, ...]
    ff_mass: bool
    ff_vel: bool
    ff_jerk: bool
    fir: int


def layout(n_params: int) -> Layout:
    names = tuple(NAMES[:n_params])
    return Layout(names, "lp_f" in names, tuple(n for n in ("n1", "n2") if any(x.startswith(n + "_") for x in names)),
                  "ff_mass" in names, "ff_vel" in names, "ff_jerk" in names, sum(x.startswith("fir_") for x in names))


class Mode(NamedTuple):
    """One structural mode on the rigid mass (:mod:`niasa_jax.models.structure`, modal form)."""

    frequency_hz: float
    damping: float
    encoder: float = 1.0  # participation at the encoder
    motor: float = 1.0  # participation at the motor (force and friction)


def ki0() -> float:
    from niasa_jax.config.schema import auto_ki

    return auto_ki(KP, KD, MASS)


def controller_values(names: tuple[str, ...], theta: Any) -> dict[str, float]:
    """The loop's numbers at ``theta`` (host side): gains [SI], low-pass [Hz], notches (f [Hz], ζ_z, ζ_p)."""
    import numpy as np

    t = dict(zip(names, np.asarray(theta, dtype=float).tolist()))
    out = {"kp": KP * math.exp(t.get("kp", 0.0)), "kd": KD * math.exp(t.get("kd", 0.0)),
           "ki": ki0() * math.exp(t.get("ki", 0.0))}
    if "lp_f" in t:
        out["lp_hz"] = LOWPASS_HZ * math.exp(t["lp_f"])
    for n, (f0, zz0, zp0) in NOTCH_DEFAULTS.items():
        if n + "_f" in t:
            out[n] = (f0 * math.exp(t[n + "_f"]), zz0 * math.exp(t.get(n + "_zz", 0.0)), zp0 * math.exp(t.get(n + "_zp", 0.0)))
    return out


def lowpass_alpha(f_hz: Any, ts: float = TS) -> Any:
    """y_k = y_{k−1} + α(u_k − y_{k−1}): the engine's α (:func:`niasa_jax.models.shaping.lowpass_alpha`) at this loop's T_s."""
    from niasa_jax.models import shaping

    return shaping.lowpass_alpha(f_hz, ts)


def notch_coefficients(f: Any, zz: Any, zp: Any, ts: float = TS) -> tuple[Any, Any]:
    """(b [3], a [a1, a2]) of the engine's prewarped bilinear notch (:func:`niasa_jax.models.shaping.notch_coefficients`)."""
    from niasa_jax.models import shaping

    return shaping.notch_coefficients(f, zz, zp, ts)


def build(lay: Layout, trials: int, n_steps: int, tol: float, *, segment: int = 48, metric: str = "carry",
          seed: int = 0, mode: Mode | None = None, width: float = 0.25, encoder_q: float = 0.0,
          noise_std: float = 0.0) -> Callable[..., Any]:
    """``objective(θ, remat) -> (mean soft time [s], (per-trial exact settle time [s], unsettled))``.

    ``remat``: ``"none"`` (plain scan), ``"step"`` (scan body under ``jax.checkpoint``: what
    ``SimConfig.remat`` does), ``"segment"`` (the scan split into segments of ``segment`` steps,
    each segment's inner scan under ``jax.checkpoint``: one carry stored per segment).
    ``mode``: a structural mode (the plant from :mod:`niasa_jax.models.structure`), None: rigid.
    ``encoder_q`` [m], ``noise_std`` [m]: the encoder quantum and the measurement noise's standard
    deviation (0, 0: the ideal encoder; the trials' other draws do not depend on them).
    """
    import jax
    import jax.numpy as jnp

    from niasa_jax.engine.simulate import PlantState, StageParams, measure, plant_substep
    from niasa_jax.models import structure as S
    from niasa_jax.models.friction import Dahl
    from niasa_jax.models.profiles import Cycloidal
    from niasa_jax.studies.tune import soft_outside, soft_settle_time

    if n_steps % segment:
        raise ValueError(f"segment {segment} must divide n_steps {n_steps}")
    k_i0 = ki0()
    friction = Dahl()
    profile = Cycloidal()
    index = {n: i for i, n in enumerate(lay.names)}
    k_end = math.ceil(DURATION / TS - 1e-9)
    h = TS / SUBSTEPS

    def draw(key):
        k1, k2, k3, k4 = jax.random.split(key, 4)
        sigma = jnp.exp(jax.random.uniform(k1, minval=math.log(4e6), maxval=math.log(16e6)))
        f_c = jnp.clip(0.62 + 0.03 * jax.random.normal(k2), 0.5, 0.75)
        m_hat = MASS * (1.0 + jax.random.uniform(k3, minval=-0.2, maxval=0.2))
        f0 = f_c * jax.random.uniform(k4, minval=-1.0, maxval=1.0)
        return friction.params(sigma, f_c), m_hat, f0

    keys = jax.random.split(jax.random.key(seed), trials)
    fparams, m_hats, f0s = jax.vmap(draw)(keys)
    real_encoder = encoder_q > 0 or noise_std > 0
    # the encoder's phase (where the target sits between counts) and the noise's key, per trial,
    # from a key of their own (the draws above are those of the ideal encoder's trials)
    enc_keys = jax.vmap(lambda k: jax.random.fold_in(k, 0x5E))(keys)
    phases = jax.vmap(lambda k: jax.random.uniform(jax.random.fold_in(k, 1)))(enc_keys)
    stage = StageParams(jnp.asarray(MASS), jnp.asarray(0.0), jnp.asarray(FORCE_LIMIT), jnp.asarray(0.0),
                        jnp.asarray(0.0), jnp.asarray(0.0))
    if mode is not None:
        scfg = S.StructureConfig(modes=1)
        splant = S.discretise(scfg, S.structure_params(MASS, mode_frequency=[mode.frequency_hz], mode_damping=[mode.damping],
                                                       mode_encoder=[mode.encoder], mode_motor=[mode.motor]), h)

    # The reference does not depend on θ: computed once, a scan input.
    steps = jnp.arange(n_steps, dtype=jnp.int32)
    refs = jax.vmap(lambda k: profile(k * TS, DISTANCE, DURATION))(steps)
    acc_next = jax.vmap(lambda k: profile(k * TS + TS, DISTANCE, DURATION).acceleration)(steps)
    xs = (steps, refs.position, refs.velocity, refs.acceleration, (acc_next - refs.acceleration) / TS)

    def th(theta, name, default=0.0):
        return theta[index[name]] if name in index else jnp.asarray(default)

    def trial(theta, fp, m_hat, f0, enc_key, phase, remat):
        kp = KP * jnp.exp(th(theta, "kp"))
        kd = KD * jnp.exp(th(theta, "kd"))
        ki = k_i0 * jnp.exp(th(theta, "ki"))
        alpha = lowpass_alpha(LOWPASS_HZ * jnp.exp(th(theta, "lp_f")))
        notches = []
        for n in lay.notches:
            f, zz, zp = NOTCH_DEFAULTS[n]
            notches.append(notch_coefficients(f * jnp.exp(th(theta, n + "_f")), zz * jnp.exp(th(theta, n + "_zz")),
                                              zp * jnp.exp(th(theta, n + "_zp"))))
        fir_w = jnp.stack([0.01 * m_hat * theta[index[f"fir_{j}"]] for j in range(1, lay.fir + 1)]) if lay.fir else None
        ff_m = m_hat * jnp.exp(th(theta, "ff_mass"))
        x0 = jnp.asarray(-DISTANCE)
        plant0 = (PlantState(x0, jnp.zeros(()), friction.init(fp, f0)) if mode is None else
                  (S.init(scfg, S.structure_params(MASS), x0, f0), friction.init(fp, f0)))
        carry0 = (plant0, f0, jnp.zeros(()),  # plant, integral term, e_prev
                  f0, tuple((f0 * (1.0 - bb[0]), f0 * (bb[2] - aa[1])) for bb, aa in notches),  # LP, notch states (DF2T at rest)
                  jnp.zeros((lay.fir,)), jnp.zeros(()), jnp.asarray(-1, jnp.int32))  # past a_ref, soft accumulator, last exit

        enc = StageParams(jnp.asarray(MASS), jnp.asarray(0.0), jnp.asarray(FORCE_LIMIT), jnp.asarray(encoder_q),
                          phase, jnp.asarray(noise_std))

        def position(plant, k):
            x = plant.position if mode is None else S.encoder_position(splant, plant[0])
            if not real_encoder:
                return x
            noise = noise_std * jax.random.normal(jax.random.fold_in(enc_key, k), dtype=x.dtype) if noise_std > 0 else None
            return measure(x, enc, noise, straight_through=True)

        def body(carry, x):
            plant, integ, e_prev, y_lp, nst, abuf, acc, last_out = carry
            k, r_pos, r_vel, r_acc, r_jerk = x
            e = r_pos - position(plant, k)
            after = k >= k_end
            if metric == "carry":
                acc = jnp.where(after, (1.0 - soft_outside(e, tol, width)) * (acc + 1.0), acc)
            last_out = jnp.where(after & (jnp.abs(e) > tol), k, last_out)
            integ = integ + TS * ki * e
            u = kp * e + (kd / TS) * (e - e_prev) + integ
            if lay.lowpass:
                y_lp = y_lp + alpha * (u - y_lp)
                u = y_lp
            new_nst = []
            for (bb, aa), (s1, s2) in zip(notches, nst):
                y = bb[0] * u + s1
                new_nst.append((bb[1] * u - aa[0] * y + s2, bb[2] * u - aa[1] * y))
                u = y
            u = u + ff_m * r_acc
            if lay.ff_vel:
                u = u + 10.0 * th(theta, "ff_vel") * r_vel
            if lay.ff_jerk:
                u = u + 1e-4 * th(theta, "ff_jerk") * r_jerk
            if lay.fir:
                u = u + jnp.dot(fir_w, abuf)
                abuf = jnp.concatenate([r_acc[None], abuf[:-1]])
            u = jnp.clip(u, -FORCE_LIMIT, FORCE_LIMIT)
            for _ in range(SUBSTEPS):
                if mode is None:
                    plant = plant_substep(friction, fp, stage, plant, u, h)
                else:
                    st, fz = plant
                    st_new = S.step(splant, st, u, friction.force(fp, fz))
                    dx = S.friction_position(splant, st_new) - S.friction_position(splant, st)
                    plant = (st_new, friction.update(fp, fz, dx, h))
            return (plant, integ, e, y_lp, tuple(new_nst), abuf, acc, last_out), (e if metric == "trace" else None)

        if remat == "segment":
            seg = jax.checkpoint(lambda c, xx: jax.lax.scan(body, c, xx))
            cend, errs = jax.lax.scan(seg, carry0, jax.tree.map(lambda v: v.reshape((n_steps // segment, segment)), xs))
            errs = None if errs is None else errs.reshape(n_steps)
        else:
            cend, errs = jax.lax.scan(jax.checkpoint(body) if remat == "step" else body, carry0, xs)
        soft = (TS * ((n_steps - k_end) - cend[6]) if metric == "carry"
                else soft_settle_time(errs, k_end, tol, width, TS))
        last = cend[7]
        exact = jnp.where(last < 0, 0.0, (last + 1 - k_end) * TS)
        return soft, (exact, last == n_steps - 1)

    def objective(theta, remat="none"):
        soft, aux = jax.vmap(lambda fp, m, f, ek, ph: trial(theta, fp, m, f, ek, ph, remat))(fparams, m_hats, f0s, enc_keys,
                                                                                            phases)
        return jnp.mean(soft), aux

    return objective
