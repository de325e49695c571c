"""The single-trial simulator against independent references."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from helpers import trial_params
from niasa_jax.models.control import NIASA, PID
from niasa_jax.models.friction import Dahl, NoFriction
from niasa_jax.models.profiles import Cycloidal, Poly7
from niasa_jax.engine.simulate import SimConfig, simulate

TOL = jnp.asarray([3e-9, 10e-9, 100e-9])


def run(cfg, p, trace=True):
    return jax.jit(lambda p: simulate(cfg, p, TOL, trace=trace))(p)


@pytest.mark.parametrize("viscous", [0.0, 40.0])
def test_friction_free_pid_matches_scipy_closed_loop(viscous):
    """No friction, no quantisation: the discrete PID + ZOH plant against solve_ivp between samples."""
    n, rate, D, T = 400, 8000.0, 1e-3, 0.03
    p = trial_params("pid", friction=NoFriction.params(), q=0.0, viscous=viscous, distance=D, duration=T,
                     ff_mass=1.7, friction0=0.0)
    cfg = SimConfig(friction=NoFriction(), controller=PID(), n_steps=n, substeps=4)
    _, tr = run(cfg, p)
    m, kp, ki, kd, dt = 1.8, 8e5, 6e7, 850.0, 1 / rate
    x, v, integ = -D, 0.0, 0.0
    prev_e = (-D) - x
    xs = []
    for k in range(n):
        t = k * dt
        tau = min(t / T, 1.0)
        r = -D * (1 - (tau - np.sin(2 * np.pi * tau) / (2 * np.pi)))
        a_ref = 2 * np.pi * D / T**2 * np.sin(2 * np.pi * tau) if t < T else 0.0
        e = r - x
        integ += dt * ki * e
        u = kp * e + kd * (e - prev_e) / dt + integ + 1.7 * a_ref
        u = min(max(u, -20.0), 20.0)
        prev_e = e
        xs.append(x)
        sol = solve_ivp(lambda _t, s: [s[1], (u - viscous * s[1]) / m], (0, dt), [x, v], rtol=1e-12, atol=1e-16,
                        method="DOP853")
        x, v = sol.y[0, -1], sol.y[1, -1]
    err = np.max(np.abs(np.asarray(tr.position) - np.array(xs)))
    # Verlet is exact for piecewise-constant force with b = 0; with b > 0 it is second order.
    assert err < (1e-13 if viscous == 0 else 2e-10), err


def test_dahl_plant_converges_to_continuous_solution():
    """Open loop: a force pulse on a mass with Dahl friction against solve_ivp of the Dahl ODE in time."""
    sigma, fc, m = 8e6, 0.62, 1.8
    # A force that reverses sign drives the stage through reversals in the pre-rolling regime.
    f_of = lambda t: 1.2 * np.sin(2 * np.pi * 30 * t)  # noqa: E731
    rate, n = 8000.0, 400
    dt = 1 / rate

    def integrate(u, t0, t1, state):
        """One ZOH interval of the continuous model, sgn(v) evaluated as it comes (tight tolerances)."""
        def rhs(t, s):
            x, v, F = s
            return [v, (u - F) / m, sigma * (v - abs(v) * F / fc)]  # = σ(1 − sgn(v)F/F_C)v, continuous in v

        return solve_ivp(rhs, (t0, t1), state, rtol=1e-12, atol=1e-16, method="DOP853").y[:, -1]

    ts = np.arange(n + 1) * dt
    xs = [0.0]
    state = np.array([0.0, 0.0, 0.0])
    for k in range(n):
        state = integrate(f_of(ts[k]), ts[k], ts[k + 1], state)
        xs.append(state[0])
    ref = np.array(xs[:-1])

    from niasa_jax.engine.simulate import PlantState, StageParams, plant_substep

    def sim(substeps):
        stage = StageParams(*map(jnp.asarray, (m, 0.0, 20.0, 0.0, 0.0, 0.0)))
        fm, fp = Dahl(), Dahl.params(sigma, fc)

        def body(s, k):
            u = jnp.asarray(1.2) * jnp.sin(2 * jnp.pi * 30 * k * dt)
            out = s.position
            for _ in range(substeps):
                s = plant_substep(fm, fp, stage, s, u, dt / substeps)
            return s, out

        s0 = PlantState(jnp.asarray(0.0), jnp.asarray(0.0), fm.init(fp, jnp.asarray(0.0)))
        return np.asarray(jax.lax.scan(body, s0, jnp.arange(n))[1])

    errs = {s: np.max(np.abs(sim(s) - ref)) for s in (2, 4, 16)}
    # Measured: 6.5e-9, 6.0e-10 and 2.2e-11 m on a 24 µm motion with ~25 reversals.  Between
    # reversals Verlet is second order; a reversal inside a substep adds an error that depends on
    # where in the substep it falls, so the decrease is not a clean power law.  The default four
    # substeps are good to ~1e-9 m here, and the error falls at least like h^2.
    assert errs[4] < 1e-9, errs
    assert errs[2] / errs[16] > 64, errs


def test_niasa_with_zero_sigma_hat_is_pi_with_kp_over_tau():
    tau = 0.01
    pn = trial_params("niasa", sigma_hat=0.0, tau_d=tau)
    pp = trial_params("pid", ki=8e5 / tau)
    rn, tn = run(SimConfig(controller=NIASA(), n_steps=3000), pn)
    rp, tp = run(SimConfig(controller=PID(), n_steps=3000), pp)
    np.testing.assert_array_equal(np.asarray(rn.settle_index), np.asarray(rp.settle_index))
    np.testing.assert_allclose(np.asarray(tn.position), np.asarray(tp.position), rtol=0, atol=1e-15)


def test_settling_metric_equals_numpy_on_trace():
    for ctrl, C in (("pid", PID()), ("niasa", NIASA())):
        for ff in (1.8 * 1.15, 1.8 * 0.85):
            p = trial_params(ctrl, ff_mass=ff)
            cfg = SimConfig(controller=C, n_steps=5000)
            res, tr = run(cfg, p)
            e = np.asarray(tr.reference) - np.asarray(tr.measurement)
            k_end = int(np.ceil(0.154 * 8000 - 1e-9))
            for j, tol in enumerate(np.asarray(TOL)):
                out = np.nonzero(np.abs(e[k_end:]) > tol)[0]
                last = k_end + out[-1] if out.size else -1
                expect = 5000 if last == 4999 else max(last + 1, k_end)
                assert int(res.settle_index[j]) == expect
                if expect < 5000:
                    assert float(res.settle_time[j]) == pytest.approx(expect / 8000 - 0.154, abs=1e-12)
                else:
                    assert not bool(res.settled[j]) and np.isinf(float(res.settle_time[j]))


def test_unsettled_trial_is_reported_not_dropped():
    # Record ends 10 ms after the profile: PID cannot be inside 3 nm for good.
    p = trial_params("pid", ff_mass=1.8 * 1.2)
    res, _ = run(SimConfig(controller=PID(), n_steps=int(0.164 * 8000)), p)
    assert not bool(res.settled[0]) and np.isinf(float(res.settle_time[0]))


@pytest.mark.parametrize("profile", [Cycloidal(), Poly7()])
def test_profiles_are_consistent(profile):
    D, T = 5e-3, 0.154
    t = jnp.linspace(-0.01, 0.17, 20001)
    pt = profile(t, D, T)
    pos, vel, acc = map(np.asarray, pt)
    tt = np.asarray(t)
    assert pos[0] == -D and abs(pos[-1]) == 0.0
    mid = (tt > 0.001) & (tt < T - 0.001)
    np.testing.assert_allclose(np.gradient(pos, tt)[mid], vel[mid], rtol=0, atol=2e-6 * D / T * 10)
    np.testing.assert_allclose(np.gradient(vel, tt)[mid], acc[mid], rtol=0, atol=1e-3 * D / T**2 * 10)
    # point symmetry: remaining distance at τ equals distance covered at 1 − τ
    u = jnp.linspace(0, 1, 101)
    np.testing.assert_allclose(np.asarray(profile.shape(1 - u)), 1 - np.asarray(profile.shape(u)), atol=1e-14)


def test_cycloidal_peak_values_match_fig4_scale():
    D, T = 5e-3, 0.154
    t = jnp.linspace(0, T, 100001)
    pt = Cycloidal()(t, D, T)
    assert float(jnp.max(pt.acceleration)) == pytest.approx(2 * np.pi * D / T**2, rel=1e-6)  # 1.32 m/s²
    assert float(jnp.max(pt.velocity)) == pytest.approx(2 * D / T, rel=1e-6)  # 64.9 mm/s


def test_float32_run_close_to_float64_in_target_coordinates():
    p64 = trial_params("niasa")
    p32 = jax.tree_util.tree_map(lambda a: a.astype(jnp.float32) if a.dtype == jnp.float64 else a, p64)
    cfg = SimConfig(controller=NIASA(), n_steps=4000)
    r64, t64 = jax.jit(lambda p: simulate(cfg, p, TOL, True))(p64)
    r32, t32 = jax.jit(lambda p: simulate(cfg, p, TOL.astype(jnp.float32), True))(p32)
    assert t32.position.dtype == jnp.float32
    # after the move (t > 0.2 s) positions relative to target agree to well under a nanometre
    late = np.asarray(t64.t) > 0.2
    assert np.max(np.abs(np.asarray(t32.position)[late] - np.asarray(t64.position)[late])) < 0.2e-9


def _integer_play_directions(counts, w_counts, s0):
    """Exact reference: the play operator on integer encoder counts (no rounding anywhere)."""
    n_f, s, out = counts[0], s0, []
    for n in counts:
        new = min(max(n_f, n - w_counts), n + w_counts)
        s = 1 if new > n_f else (-1 if new < n_f else s)
        n_f = new
        out.append(s)
    return np.array(out)


def _float_play_directions(counts, q, phase, w, min_step, dtype):
    from niasa_jax.models.control.play import play

    x_m = jnp.asarray(q * (np.asarray(counts, dtype=np.float64) - phase), dtype)  # quantised readings [m]

    def body(carry, x):
        x_f, s = carry
        x_f, dx = play(x_f, x, jnp.asarray(w, dtype), jnp.asarray(min_step, dtype))
        s = jnp.where(dx > 0, 1.0, jnp.where(dx < 0, -1.0, s)).astype(dtype)
        return (x_f, s), s

    return np.asarray(jax.lax.scan(body, (x_m[0], jnp.asarray(1.0, dtype)), x_m)[1])


def test_play_operator_decides_exact_ties_like_integer_arithmetic():
    """Quantised readings: a reversal of exactly 2w (w = 2 counts) is a tie that exact arithmetic
    resolves as "no motion"; floating point used to resolve it by rounding noise, flipping the NIASA
    branch direction.  With the 1e-2-count snap the operator equals the integer-count reference, in
    float64 and float32 alike, on a random walk of 4000 readings near the target (|n| < 5000 counts)."""
    from niasa_jax.models.control.play import MIN_STEP_COUNTS

    q = 61e-12
    rng = np.random.default_rng(4)
    steps = rng.choice([-4, -1, 0, 1, 4], size=4000, p=[0.2, 0.2, 0.2, 0.2, 0.2])
    counts = np.clip(np.cumsum(steps), -5000, 5000).tolist()
    ref = _integer_play_directions(counts, 2, 1)
    ties = 0
    for phase in rng.uniform(0, 1, 8):
        for dtype in (np.float64, np.float32):
            got = _float_play_directions(counts, q, phase, 2 * q, MIN_STEP_COUNTS * q, dtype)
            np.testing.assert_array_equal(got, ref, err_msg=f"phase {phase}, {dtype.__name__}")
        # without the snap, rounding decides some ties: the test can tell the difference
        ties += int((_float_play_directions(counts, q, phase, 2 * q, 0.0, np.float64) != ref).sum())
    assert ties > 0
