"""The simulation-error fit check (identification.simfit.misfit_moments, fit_check): its floor is
the expectation of the windows' residual under the model (quantisation plus force noise through the
plant, less what each window's 3 local states absorb), checked here by Monte Carlo in plain NumPy
(residual maker by least squares, not the SVD the package uses)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from identification.simfit import FIT_CHECK_REL_F_C, fit_check, misfit_moments


def _problem(rng, J=150, n=9):
    B = rng.normal(size=(J, n, 3))
    G = np.tril(rng.normal(size=(J, n, n))) * 4.0  # causal: a sample sees the forces before it
    return B, G


def _residual_maker(B):
    n = B.shape[1]
    return np.stack([np.eye(n) - b @ np.linalg.lstsq(b, np.eye(n), rcond=None)[0] for b in B])


def test_floor_is_the_residual_expectation_and_variance_under_the_model():
    rng = np.random.default_rng(5)
    B, G = _problem(rng)
    J, n, _ = B.shape
    s = 0.3  # force noise [N]
    M = _residual_maker(B)
    K = 2000
    e = rng.normal(scale=math.sqrt(1.0 / 12.0), size=(K, J, n))
    nu = rng.normal(scale=s, size=(K, J, n))
    r = np.einsum("jab,kjb->kja", M, e + np.einsum("jab,kjb->kja", G, nu))
    T = np.sum(r * r, axis=(1, 2))
    mom = misfit_moments(r[0], B, [(0, G[:70]), (70, G[70:])], rng.normal(size=(J, n)))
    assert mom["A0"] == J * (n - 3) and mom["N"] == J * n
    E = mom["A0"] / 12.0 + s * s * mom["A1"]
    var = 2.0 * (mom["A0"] / 144.0 + s * s * mom["A1"] / 6.0 + s**4 * mom["A2"])
    assert abs(T.mean() - E) < 4.0 * math.sqrt(var / K), (T.mean(), E)
    assert abs(T.var() / var - 1.0) < 0.15, (T.var(), var)
    # the noise the residual implies (simfit.residual_noise): s^2 estimated without bias, draw by draw
    # (its scatter is T's through A1), and the shape test's noise the smaller of it and the force's
    from identification.simfit import residual_noise, shape_test_noise

    s2 = np.array([residual_noise({**mom, "T": t}) ** 2 for t in T])
    assert abs(s2.mean() / (s * s) - 1.0) < 4.0 * math.sqrt(var / K) / (s * s * mom["A1"]), s2.mean()
    assert residual_noise({**mom, "T": mom["A0"] / 12.0 * 0.5}) == 0.0  # below the quantisation floor: no force noise
    assert shape_test_noise({**mom, "T": float(T[0])}, 10.0) == pytest.approx(math.sqrt(s2[0]), rel=1e-12)
    assert shape_test_noise({**mom, "T": float(T[0])}, 0.01) == 0.01


def test_verdict_passes_noise_and_measures_a_misfit():
    rng = np.random.default_rng(6)
    B, G = _problem(rng)
    J, n, _ = B.shape
    s = 0.3
    M = _residual_maker(B)
    r0 = np.einsum("jab,jb->ja", M, rng.uniform(-0.5, 0.5, (J, n)) + np.einsum("jab,jb->ja", G, rng.normal(scale=s, size=(J, n))))
    noise = {"noise_std_N": s, "floor_N2": 1.0, "floor_se_N2": 0.02}
    sigma, f_c, q = 8e6, 0.62, 61e-12  # 1 count of misfit = sigma q / F_C = 0.079 % of F_C
    x = rng.normal(size=(J, n))
    ok = fit_check(misfit_moments(r0, B, [(0, G)], x), noise, sigma, f_c, q)
    assert ok["passed"] and ok["lower_bound"] == 0.0, ok
    # a deterministic misfit of 40 counts rms beyond the local states: 3.1 % of F_C as a force
    d = np.einsum("jab,jb->ja", M, np.sin(np.arange(n))[None, :] * np.linspace(1, 2, J)[:, None])
    d *= 40.0 / math.sqrt(np.mean(d * d))
    bad = fit_check(misfit_moments(r0 + d, B, [(0, G)], x), noise, sigma, f_c, q)
    assert not bad["passed"] and "does not explain" in bad["verdict"], bad
    assert abs(bad["unexplained_rms_counts"] / 40.0 - 1.0) < 0.05, bad
    assert bad["value"] == pytest.approx(bad["unexplained_rms_counts"] * sigma * q / f_c, rel=1e-12)
    assert bad["lower_bound"] > FIT_CHECK_REL_F_C
    # the same 40-count misfit at a fit whose sigma ran to 0 (or F_C to 0): no stiffness turns it into a force, and the
    # check refuses it (it used to report 0 % of F_C, a pass), saying why
    from identification.simfit import fit_check_reason

    for sg, fc_ in ((0.0, f_c), (sigma, 0.0), (math.nan, f_c)):
        deg = fit_check(misfit_moments(r0 + d, B, [(0, G)], x), noise, sg, fc_, q)
        assert not deg["passed"] and deg["physical"] is False, deg
        assert "not both finite and positive" in fit_check_reason(deg)


def test_force_noise_is_robust_to_the_controllers_fast_force():
    """The model-free noise estimate (identification.simfit.force_noise): white noise of 0.01 N on a
    smooth force plus steps (a move's start at 1 kHz) on a fraction p of the samples.  A step
    touches 4 third differences; with a fraction e = 1 - (1 - p)^4 of them far out, the median
    absolute deviation moves to the normal quantile of (1 + 1/(2(1 - e)))/2: the estimate is high
    by that closed form (2.3 % at p = 0.5 %, 10 % at 2 %), never low; the mean square
    (structure.force_noise_floor) counts the steps as noise (at 2 %: 1.8 times the truth)."""
    from scipy.stats import norm

    from identification.simfit import force_noise
    from identification.structure import force_noise_floor

    rng = np.random.default_rng(8)
    n = 20000
    t = np.arange(n) / 1000.0
    smooth = 0.5 * np.sin(2 * np.pi * 3.0 * t)
    w = np.ones(n)
    for p in (0.005, 0.02):
        steps = np.cumsum(np.where(rng.random(n) < p, rng.choice([-1.0, 1.0], n) * 0.2, 0.0))
        f = smooth + steps + rng.normal(0.0, 0.01, n)
        est = force_noise(f, w)
        e = 1.0 - (1.0 - p) ** 4
        bias = norm.ppf(0.5 * (1.0 + 0.5 / (1.0 - e))) / norm.ppf(0.75)
        assert abs(est["noise_std_N"] / (0.01 * bias) - 1.0) < 0.02, (p, est, bias)
        if p == 0.02:
            assert force_noise_floor(f, w)["noise_std_N"] > 1.5 * 0.01
    clean = force_noise(smooth + rng.normal(0.0, 0.01, n), w)
    se = 0.5 * clean["floor_se_N2"] / clean["noise_std_N"]  # the se of s from that of s²
    assert abs(clean["noise_std_N"] - 0.01) < 4 * se, (clean, se)


def _exact_shape_branch(f0, dx, sigma, f_c, i):
    """Dahl's branch for shape exponent i from the separable ODE dy/da = -y^i (y = 1 - sF/F_C,
    a = sigma |dx| / F_C): y' = (y^(1-i) + (i - 1) a)^(1/(1-i)), written here from the equation."""
    s = 1.0 if dx > 0 else -1.0
    y = 1.0 - s * f0 / f_c
    a = sigma * abs(dx) / f_c
    return s * f_c * (1.0 - (y ** (1.0 - i) + (i - 1.0) * a) ** (1.0 / (1.0 - i)))


@pytest.mark.slow  # ~1 s of JIT compile; the default suite has no time to spare
def test_nested_shape_direction_is_the_shape_exponents_derivative():
    """The score test's shape direction (simfit._DahlNested, kappa = i - 1) is Dahl's law at kappa = 0
    and, to first order, the exact branch of shape exponent i: its derivative in kappa equals a
    central difference of the closed form in i at i = 1 (reversal from saturation, mid-branch,
    both directions)."""
    import jax

    from identification.simfit import _DahlNested, _NestedParams
    from niasa_jax.models.friction.dahl import dahl_step

    jax.config.update("jax_enable_x64", True)
    model = _DahlNested()
    sigma, f_c, h = 8e6, 0.62, 1e-4
    cases = ((-0.62, 3e-8), (0.2, 5e-8), (0.5, -2e-8), (-0.3, -1e-7))
    f0s, dxs = (jax.numpy.asarray(v) for v in zip(*cases))

    def nested(k, f0, dx):
        p = _NestedParams(sigma, f_c, k, 0.0, 0.0)
        return model.update(p, model.init(p, f0), dx, 1e-6).force

    value, slope = jax.jit(jax.vmap(jax.value_and_grad(nested), in_axes=(None, 0, 0)))(0.0, f0s, dxs)
    for (f0, dx), v, d in zip(cases, np.asarray(value), np.asarray(slope)):
        assert v == pytest.approx(float(dahl_step(f0, dx, sigma, f_c)), abs=1e-15)
        fd = (_exact_shape_branch(f0, dx, sigma, f_c, 1.0 + h) - _exact_shape_branch(f0, dx, sigma, f_c, 1.0 - h)) / (2 * h)
        assert d == pytest.approx(fd, rel=1e-6, abs=1e-12), (f0, dx)


def test_chi2_tail_matches_scipy():
    """simfit.chi2_tail (a closed-form recurrence) against scipy.stats.chi2.sf."""
    from scipy import stats

    from identification.simfit import chi2_tail

    for m in (1, 2, 3, 4, 5):
        for x in (0.01, 0.5, 3.0, 11.3, 40.0, 90.0):
            assert chi2_tail(x, m) == pytest.approx(stats.chi2.sf(x, m), rel=1e-10, abs=1e-300), (x, m)


def test_shape_test_has_its_size_under_the_model_and_sees_a_lean():
    """simfit.shape_test's score statistic against its chi2(3) under the model: residuals drawn as
    the fit check's floor says (quantisation plus force noise through each window's force Jacobian,
    less the window's 3 local states), directions orthogonal to them; over 400 draws the p-values
    are uniform (the fraction below 0.05 and 0.2 within 3 binomial standard errors); a residual that
    leans along one direction by a material amount is refused, by an immaterial one not."""
    from identification.simfit import shape_test

    rng = np.random.default_rng(22)
    B, G = _problem(rng, J=60, n=9)
    J, n, _ = B.shape
    s = 0.3
    M = _residual_maker(B)
    Cp = np.einsum("jab,jbk->jak", M, rng.normal(size=(J, n, 3)))
    V1 = sum((Cp[j].T @ G[j]) @ (Cp[j].T @ G[j]).T for j in range(J))
    K = 400
    p = []
    for _ in range(K):
        r = np.einsum("jab,jb->ja", M, rng.uniform(-0.5, 0.5, (J, n)) + np.einsum("jab,jb->ja", G, rng.normal(scale=s, size=(J, n))))
        p.append(shape_test(r, Cp, V1, s, sigma=8e6, mass=1.8)["p_value"])
    p = np.asarray(p)
    for level in (0.05, 0.2):
        assert abs(np.mean(p < level) - level) < 3.0 * math.sqrt(level * (1 - level) / K), (level, np.mean(p < level))
    # a lean of c along the first direction moves its one-step estimate by -c exactly: refused where it
    # is material (0.2 beyond 3 standard errors), passed where significant but immaterial (Cp 100x:
    # its standard error 100x smaller, the lean 0.1)
    Hi = np.linalg.inv(np.einsum("jak,jal->kl", Cp, Cp))
    V = np.einsum("jak,jal->kl", Cp, Cp) / 12.0 + s * s * V1
    se0 = math.sqrt((Hi @ V @ Hi)[0, 0])
    c = 0.2 + 8.0 * se0
    out = shape_test(r + c * Cp[:, :, 0], Cp, V1, s, sigma=8e6, mass=1.8)
    assert not out["passed"] and out["p_value"] < 1e-3 and int(np.argmax(np.abs(out["z"]))) == 0, out
    assert out["estimate"][0] == pytest.approx(shape_test(r, Cp, V1, s, sigma=8e6, mass=1.8)["estimate"][0] - c, rel=1e-9)
    big = 100.0 * Cp
    out = shape_test(r + 0.1 * big[:, :, 0], big, V1 * 1e4, s, sigma=8e6, mass=1.8)
    assert out["p_value"] < 1e-10 and out["passed"], out


def test_sliding_level_measures_the_level_where_the_stage_slides():
    """simfit.sliding_level on a synthetic prepared log: force = m a + b v + s F_slide + offset +
    noise on sliding samples (branch 8 F_C/sigma past its reversal), pre-rolling samples left out;
    the level and viscous slope are recovered within their standard errors, a simulation-error F_C
    equal to the level passes, one 18 % above it (a LuGre law's static level) is refused, and so is
    a Stribeck sliding force that falls with the velocity."""
    from types import SimpleNamespace

    from identification.simfit import sliding_level

    rng = np.random.default_rng(23)
    n = 4000
    sigma, f_c, m, b, off = 8e6, 0.62, 1.8, 2.0, 0.01
    v = np.sin(np.linspace(0, 40 * math.pi, n)) * 0.05
    a = np.gradient(v) * 1000.0
    disp = np.abs(v) * 1e-4 * rng.uniform(0, 1, n)  # about half beyond 8 F_C/sigma = 0.62 um
    slide = disp > 8 * f_c / sigma
    u = m * a + b * v + np.where(slide, np.sign(v) * f_c, np.sign(v) * 0.3) + off + rng.normal(scale=0.01, size=n)
    traj = SimpleNamespace(velocity=v, acceleration=a, force=u, weight=np.ones(n), disp=disp)
    prep = SimpleNamespace(traj=traj, blocks=np.repeat(np.arange(20), n // 20))
    ok = sliding_level(prep, np.array([sigma, f_c, m, b, off]), (0.99 * f_c, 1.01 * f_c))
    assert ok["passed"] and abs(ok["f_c_sliding_N"] / f_c - 1) < 4 * ok["f_c_sliding_se_N"] / f_c + 1e-3, ok
    assert ok["viscous_sliding_Ns_per_m"] == pytest.approx(b, abs=4 * ok["viscous_sliding_se_Ns_per_m"] + 1e-3), ok
    high = sliding_level(prep, np.array([sigma, 1.18 * f_c, m, b, off]), (0.99 * 1.18 * f_c, 1.01 * 1.18 * f_c))
    assert not high["passed"] and high["level_off"] and high["log_ratio"] == pytest.approx(math.log(1.18 * f_c / high["f_c_sliding_N"])), high
    # a Stribeck sliding force (F_S = 1.2 F_C, v_s 20 mm/s: falling over the sliding velocities) at the same mean level
    g = f_c + 0.2 * f_c * np.exp(-(v / 0.02) ** 2)
    u2 = m * a + np.where(slide, np.sign(v) * g, np.sign(v) * 0.3) + off + rng.normal(scale=0.01, size=n)
    prep2 = SimpleNamespace(traj=SimpleNamespace(velocity=v, acceleration=a, force=u2, weight=np.ones(n), disp=disp), blocks=prep.blocks)
    fall = sliding_level(prep2, np.array([sigma, f_c, m, 0.0, off]), (0.99 * f_c, 1.01 * f_c))
    assert not fall["passed"] and fall["falling"] and fall["viscous_sliding_Ns_per_m"] < 0, fall


def test_sliding_level_refuses_where_the_stage_slides_without_a_level():
    """simfit.sliding_level where the sliding samples carry no Coulomb level (their friction 0, or
    -0.05 N, a force that pushes the stage along: no law of the four): the level's least-squares
    estimate is near that value (within 4 of its standard errors), not positive by 3 of them, so
    the check refuses with a one-line reason that names the missing level; the same samples at
    +0.62 N pass (the companion test's case)."""
    from types import SimpleNamespace

    from identification.simfit import sliding_level, sliding_level_reason

    rng = np.random.default_rng(24)
    n = 4000
    sigma, f_c, m, off = 8e6, 0.62, 1.8, 0.01
    v = np.sin(np.linspace(0, 40 * math.pi, n)) * 0.05
    a = np.gradient(v) * 1000.0
    disp = np.abs(v) * 1e-4 * rng.uniform(0, 1, n)
    slide = disp > 8 * f_c / sigma
    blocks = np.repeat(np.arange(20), n // 20)
    for level, passes in ((0.0, False), (-0.05, False), (f_c, True)):
        u = m * a + np.where(slide, np.sign(v) * level, np.sign(v) * 0.3) + off + rng.normal(scale=0.01, size=n)
        prep = SimpleNamespace(traj=SimpleNamespace(velocity=v, acceleration=a, force=u, weight=np.ones(n), disp=disp), blocks=blocks)
        out = sliding_level(prep, np.array([sigma, f_c, m, 0.0, off]), (0.99 * f_c, 1.01 * f_c))
        assert out["samples"] == int(slide.sum()) and abs(out["f_c_sliding_N"] - level) < 4 * out["f_c_sliding_se_N"] + 1e-4, (level, out)
        assert out["passed"] is passes and bool(out.get("no_level")) is not passes, (level, out)
        if not passes:
            why = sliding_level_reason(out)
            assert "\n" not in why and "is not positive" in why and f"{out['f_c_sliding_N']:.3g} N" in why, why


def test_shape_test_refuses_where_it_could_not_see_a_material_lean():
    """simfit.shape_test vouches for Dahl's law only where 3 standard errors of each nested direction
    lie within its material size: the same residual under a force noise 30x larger (the directions'
    standard errors from V grow with it) is not certified, with a reason naming the direction it
    cannot resolve; the estimates and the lean rule are the same computation either way."""
    from identification.simfit import FIT_CHECK_Z, SHAPE_TEST_MATERIAL, shape_test, shape_test_reason

    rng = np.random.default_rng(5)
    B, G = _problem(rng, J=60, n=9)
    J, n, _ = B.shape
    M = _residual_maker(B)
    Cp = 100.0 * np.einsum("jab,jbk->jak", M, rng.normal(size=(J, n, 3)))
    V1 = sum((Cp[j].T @ G[j]) @ (Cp[j].T @ G[j]).T for j in range(J))
    r = np.einsum("jab,jb->ja", M, rng.uniform(-0.5, 0.5, (J, n)))
    quiet = shape_test(r, Cp, V1, 0.01, sigma=8e6, mass=1.8)
    loud = shape_test(r, Cp, V1, 30.0, sigma=8e6, mass=1.8)
    assert quiet["resolved"] and quiet["passed"], quiet
    assert loud["estimate"] == pytest.approx(quiet["estimate"], rel=1e-12)
    # the resolution is FIT_CHECK_Z standard errors over the material size, direction by direction
    omega = math.sqrt(2.0 * 8e6 / 1.8)
    se_in_material = np.array(loud["se"]) * np.array([1.0, omega / 2.0, 1.0]) / np.array(SHAPE_TEST_MATERIAL)
    assert loud["resolution_over_material"] == pytest.approx(list(FIT_CHECK_Z * se_in_material), rel=1e-9)
    assert max(loud["resolution_over_material"]) > 1.0 and not loud["resolved"] and not loud["passed"], loud
    assert loud["verdict"].startswith("cannot tell"), loud
    k = int(np.argmax(loud["resolution_over_material"]))
    why = shape_test_reason(loud)
    assert "not certified" in why and "cannot exclude" in why and "\n" not in why, why
    assert {"shape_exponent": "shape exponent", "presliding_damping": "damping", "reversal_stiffness": "after a reversal"}[loud["directions"][k]] in why


def test_shape_test_reason_names_masings_rule_only_for_a_physical_reversal_lean():
    """A lean along the reversal-stiffness direction names Masing's rule where its estimate lies
    near a reversal law (λ 0 … 1) and says what it is where it lies far outside (an EMPS log: λ −17)."""
    from identification.simfit import shape_test_reason

    base = {"verdict": "model does not explain the log", "resolved": True, "directions": ["shape_exponent", "presliding_damping",
            "reversal_stiffness"], "lean_over_material": [0.1, 0.2, 3.0], "sigma1_Ns_per_m": 1.0, "LM": 50.0, "dof": 3,
            "p_value": 1e-9, "alpha": 0.001}
    near = shape_test_reason({**base, "estimate": [0.0, 0.0, 0.9]})
    far = shape_test_reason({**base, "estimate": [0.0, 0.0, -17.0]})
    assert "Masing's rule of a Maxwell-slip law at 1" in near and "+0.9" in near, near
    assert "far outside any reversal law" in far and "-17" in far and "Masing's rule of a" not in far, far


def test_a_model_check_that_did_not_run_is_a_skipped_gate_not_a_passed_one():
    """identification.api._adopt_simulation: the shape test is not computed on a fit outside the
    physical range (simfit.fit_simulation); its gate reads "skipped", the ones that ran True/False."""
    from identification.api import _adopt_simulation

    par = {n: {"value": v, "unit": "-", "identified": True, "ci95": [0.9 * v, 1.1 * v]}
           for n, v in (("sigma", 8e6), ("f_c", 0.62), ("mass", 1.8), ("viscous", 1.0), ("force_offset", 0.01))}
    entry = {"parameters": {n: dict(e) for n, e in par.items()}}
    sim = {"parameters": {n: dict(e) for n, e in par.items()}, "fit": {"converged": True}, "fit_check": {"passed": True},
           "shape_test": None, "sliding_level": {"passed": True}}
    rate = {"prerolling_resonance_hz": 474.0, "derivative_cutoff_hz": 150.0, "sample_rate_hz": 1000.0}
    _adopt_simulation(entry, sim, rate)
    assert sim["gates"]["shape_test"] == "skipped", sim["gates"]
    assert sim["gates"]["fit_check"] is True and sim["gates"]["sliding_level"] is True and sim["gates"]["converged"] is True, sim["gates"]
