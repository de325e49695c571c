"""The structure check's shift verdict (identification.structure.shift_tests, issue 21): the shift
of σ that a missing effect's columns imply, its leave-one-move-out jackknife standard error and
t-test, against references written here from the equations (least squares with numpy, Student's
t from scipy); and on logs of tests/independent_sim.py, a LuGre law without a Stribeck fall
(σ₁'s pre-sliding damping its only difference from Dahl's) refused at 8 kHz, a Dahl log not."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

import identification
import independent_sim as S
from identification.mcap import write_log
from identification.structure import (SHIFT_ALPHA, SHIFT_GROUPS, SIGMA_SHIFT_REL, approximation_half_width, feature_count,
                                      shift_columns, shift_verdict, structure_check, verdict)

DAMPING = SHIFT_GROUPS["damping"][0][0]  # the column of the bristle damping x'*y in shift_columns()


def _reference(X, y, z, blocks):
    """The joint least-squares fit's coordinates minus the model's (columns X) when the nuisance
    columns z are added; its jackknife over the blocks with the model's own fit and the
    partialling kept at all blocks' (the linearisation the check makes: z̃ = z − X(XᵀX)⁻¹Xᵀz on all
    rows, the coefficient on z̃ refitted without each block); se and the two-sided t p-value."""
    theta = np.linalg.lstsq(X, y, rcond=None)[0]
    joint = np.linalg.lstsq(np.column_stack([X, z]), y, rcond=None)[0][: X.shape[1]]
    r = y - X @ theta
    P = np.linalg.lstsq(X, z, rcond=None)[0]  # z = X P + z̃
    zt = z - X @ P
    beta = np.linalg.lstsq(zt, r, rcond=None)[0]
    shift = -P @ beta  # θ_joint − θ̂ = −P β (Frisch–Waugh–Lovell)
    G = int(blocks.max()) + 1
    dj = []
    for g in range(G):
        keep = blocks != g
        dj.append(-P @ np.linalg.lstsq(zt[keep], r[keep], rcond=None)[0])
    dj = np.array(dj)
    se = np.sqrt((G - 1) / G * np.sum((dj - dj.mean(axis=0)) ** 2, axis=0))
    t = abs(shift[0]) / se[0]
    return joint - theta, shift, se, t, 2.0 * stats.t.sf(t, G - 1)


def _problem(rng, G=10, per=200, gamma=0.0, cols=(DAMPING,)):
    """A linear model y = Xθ + Σ γ z_j + e (θ = log σ, log F_C, a third coordinate), moves of
    ``per`` rows, the nuisance columns z placed in the check's column layout."""
    n = G * per
    blocks = np.repeat(np.arange(G), per)
    X = np.column_stack([1.0 + 0.3 * rng.normal(size=n), rng.normal(size=n), np.ones(n)])
    zs = np.column_stack([0.6 * X[:, 0] + rng.normal(size=n) for _ in cols])
    y = X @ np.array([1.0, 2.0, 0.5]) + zs @ np.full(len(cols), gamma) + 0.05 * rng.normal(size=n)
    return X, y, zs, blocks


def _layout(zs, cols, n):
    """Z (features) and the inertia column, zero but for ``cols`` (indices of shift_columns())."""
    Xc = np.zeros((n, shift_columns()))
    for j, c in enumerate(cols):
        Xc[:, c] = zs[:, j]
    return Xc[:, :feature_count()], Xc[:, feature_count()]


@pytest.mark.parametrize("group", ["damping", "prerolling_inertia"])
def test_shift_and_its_jackknife_against_least_squares(group):
    rng = np.random.default_rng(11)
    cols = (DAMPING,) if group == "damping" else (0, shift_columns() - 1)  # a state column and the inertia column
    X, y, zs, blocks = _problem(rng, gamma=0.02, cols=cols)
    exact, shift, se, t, p = _reference(X, y, zs, blocks)
    np.testing.assert_allclose(shift, exact, rtol=1e-9, atol=1e-12)  # the linearisation is exact for a linear model
    theta = np.linalg.lstsq(X, y, rcond=None)[0]
    r = y - X @ theta  # data − model: J = ∂r/∂θ = −X
    Z, inertia = _layout(zs, cols, y.size)
    got = structure_check(-X, r, blocks, Z, float(y.size), inertia=inertia)["shift_tests"]
    st = got[group]
    assert st["moves"] == 10
    assert st["sigma_shift_rel"] == pytest.approx(math.expm1(shift[0]), rel=1e-8)
    assert st["f_c_shift_rel"] == pytest.approx(math.expm1(shift[1]), rel=1e-8)
    assert st["sigma_shift_se"] == pytest.approx(se[0], rel=1e-8)
    assert st["f_c_shift_se"] == pytest.approx(se[1], rel=1e-8)
    assert st["t"] == pytest.approx(t, rel=1e-8)
    assert st["p_value"] == pytest.approx(p, rel=1e-6)
    # the group without columns in this layout is not tested
    other = "prerolling_inertia" if group == "damping" else "damping"
    assert other not in got


def _statistical_half_width(X, y, blocks):
    """σ's statistical 95 % half-width (coordinate 0): the leave-one-block-out least-squares refits'
    jackknife, (G − 1)/G Σ (θ₋g − mean)², times Student's 97.5 % quantile on G − 1 dof (scipy)."""
    G = int(blocks.max()) + 1
    th = np.array([np.linalg.lstsq(X[blocks != g], y[blocks != g], rcond=None)[0][0] for g in range(G)])
    return stats.t.ppf(0.975, G - 1) * math.sqrt((G - 1) / G * np.sum((th - th.mean()) ** 2))


def test_the_verdict_needs_a_clear_shift_beyond_the_target_and_the_filter_part():
    rng = np.random.default_rng(12)
    X, y, zs, blocks = _problem(rng, gamma=0.05)
    theta = np.linalg.lstsq(X, y, rcond=None)[0]
    Z, inertia = _layout(zs, (DAMPING,), y.size)
    check = structure_check(-X, y - X @ theta, blocks, Z, float(y.size), inertia=inertia)
    h_s = check["sigma_statistical_half_width"]
    assert h_s == pytest.approx(_statistical_half_width(X, y, blocks), rel=1e-8)  # exact for a linear model
    st = check["shift_tests"]["damping"]
    assert abs(st["sigma_shift_rel"]) > SIGMA_SHIFT_REL and st["p_value"] < SHIFT_ALPHA, st
    u = abs(math.log1p(st["sigma_shift_rel"]))
    why = verdict(check, 1e3, h_s)  # F_C large: only the shift verdict can speak; the stated half-width all statistical
    assert why and "along the bristle damping" in why and f"{st['sigma_shift_rel']:+.1%}" in why
    assert st["refuses"] and st["approximation_half_width"] == 0.0 and st["sigma_half_width"] == h_s
    # the same shift, not clear: no verdict
    assert shift_verdict({"shift_tests": {"damping": {**st, "p_value": 2 * SHIFT_ALPHA}}}) is None
    # clear, but within the accuracy target: no verdict
    assert shift_verdict({"shift_tests": {"damping": {**st, "sigma_shift_rel": 0.9 * SIGMA_SHIFT_REL}}}) is None
    # clear and beyond the target: decided by the derivative filter's part of σ's stated half-width (log σ),
    # h_a = sqrt(h² − h_s²): just above the shift, no verdict; just below it, the verdict
    assert approximation_half_width(check, math.hypot(h_s, 1.001 * u)) == pytest.approx(1.001 * u, rel=1e-12)
    assert shift_verdict(check, math.hypot(h_s, 1.001 * u)) is None and verdict(check, 1e3, math.hypot(h_s, 1.001 * u)) is None
    assert not st["refuses"] and st["approximation_half_width"] == pytest.approx(1.001 * u, rel=1e-12)
    assert shift_verdict(check, math.hypot(h_s, 0.999 * u)) is not None
    # a stated half-width wider than the shift only by its statistical part does not hold the verdict back
    # (the t-test has counted the noise): the compliant drive seen from the motor of docs/identification.md
    wide = {**check, "sigma_statistical_half_width": 3.0 * u}
    assert math.hypot(3.0 * u, 0.5 * u) > u and shift_verdict(wide, math.hypot(3.0 * u, 0.5 * u)) is not None
    # a check without its statistical part (built by hand): the whole stated half-width is compared
    bare = {"shift_tests": {"damping": dict(st)}}
    assert shift_verdict(bare, 1.001 * u) is None and shift_verdict(bare, 0.999 * u) is not None


def test_the_t_test_has_its_size_on_noise():
    """No nuisance effect: over 400 seeded problems of 8 moves the p-value is uniform enough that
    P(p < 0.05) is 5 % within its binomial scatter (the jackknife's t on G − 1 degrees of freedom)."""
    rng = np.random.default_rng(13)
    ps = []
    for _ in range(400):
        X, y, zs, blocks = _problem(rng, G=8, per=25)
        theta = np.linalg.lstsq(X, y, rcond=None)[0]
        Z, inertia = _layout(zs, (DAMPING,), y.size)
        ps.append(structure_check(-X, y - X @ theta, blocks, Z, float(y.size), inertia=inertia)["shift_tests"]["damping"]["p_value"])
    rate = np.mean(np.asarray(ps) < 0.05)
    assert abs(rate - 0.05) < 3 * math.sqrt(0.05 * 0.95 / 400), rate


def _log(tmp_path, name, truth, seed=1, moves=8):
    res = S.simulate(truth, S.settle_and_dwell(np.random.default_rng([seed, 7]), n_moves=moves), seed)  # the benchmark's schedule
    path = tmp_path / f"{name}.mcap"
    write_log(str(path), res["t"], res["position"], res["force"], res["command"], metadata=res["metadata"])
    return str(path)


@pytest.mark.slow  # ~30 s: two 8-move logs simulated at 8 kHz and identified
def test_lugre_without_a_stribeck_fall_is_refused_and_dahl_is_not(tmp_path):
    """The benchmark's LuGre truth without a Stribeck fall (F_S = F_C, σ₁ 300 N·s/m): the fit check
    passes it (its damping force is below 1 % of F_C) and σ comes out ~2 % high; the shift verdict
    refuses it, naming the bristle damping.  The same moves with a Dahl truth stay usable."""
    base = dict(substeps=32, sigma=8e6, f_c=0.62, mass=1.8, force_noise_std=0.01)
    wrong = identification.identify(_log(tmp_path, "lugre", S.Truth(friction="lugre", lugre_stribeck_ratio=1.0, **base)))
    assert wrong.document["diagnostics"]["fit_check"]["passed"]
    sig = wrong.parameters["sigma"]
    assert not sig["identified"] and "model_error" in sig["failed_checks"], sig
    assert "along the bristle damping" in sig["reason"] and "\n" not in sig["reason"]
    assert not wrong.nominal["usable"]
    st = sig["model_error"]["shift_tests"]["damping"]
    assert st["p_value"] < SHIFT_ALPHA and abs(st["sigma_shift_rel"]) > SIGMA_SHIFT_REL
    right = identification.identify(_log(tmp_path, "dahl", S.Truth(**base)))
    assert right.nominal["usable"], right.nominal["reason"]
    for st in right.parameters["sigma"]["model_error"]["shift_tests"].values():
        assert abs(st["sigma_shift_rel"]) < SIGMA_SHIFT_REL or st["p_value"] >= SHIFT_ALPHA, st


def test_the_renderers_state_the_rule_the_code_applies():
    """benchmarks/render.py states the verdict's rule without importing the package: the same numbers."""
    import importlib.util
    import sys
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("render_rule", Path(__file__).resolve().parents[1] / "benchmarks" / "render.py")
    render = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = render  # (its dataclasses look their module up)
    try:
        spec.loader.exec_module(render)
    finally:
        del sys.modules[spec.name]
    assert render.SHIFT_RULE == (SIGMA_SHIFT_REL, SHIFT_ALPHA)


def test_the_net_shift_is_the_shift_less_the_null_against_least_squares():
    """The filter null (identification.structure.null_residual) enters shift_tests as a second residual e = r − r⁰
    (r⁰ the null's residual: the derivative filter's own error on a correct-model copy): the net shift is the
    least-squares shift that e implies, the null the one r⁰ implies, and the net t is the net shift over the log's
    own jackknife se (numpy and scipy references, _reference)."""
    rng = np.random.default_rng(14)
    X, y, zs, blocks = _problem(rng, gamma=0.04)
    theta = np.linalg.lstsq(X, y, rcond=None)[0]
    r = y - X @ theta
    r0 = 0.03 * zs[:, 0] + 0.01 * X[:, 0] ** 2  # a deterministic "filter error" that follows the column
    e = r - r0
    Z, inertia = _layout(zs, (DAMPING,), y.size)
    st = structure_check(-X, r, blocks, Z, float(y.size), inertia=inertia, null=e)["shift_tests"]["damping"]
    _, shift, se, _, _ = _reference(X, y, zs, blocks)
    _, net, _, _, _ = _reference(X, e, zs, blocks)  # (the shift is that of e's part beyond X: any e serves)
    _, null, _, _, _ = _reference(X, r0, zs, blocks)
    assert null[0] == pytest.approx(shift[0] - net[0], rel=1e-9)  # linear in the residual
    assert st["sigma_shift_rel"] == pytest.approx(math.expm1(shift[0]), rel=1e-8)
    assert st["net_sigma_shift_rel"] == pytest.approx(math.expm1(net[0]), rel=1e-8)
    assert st["null_sigma_shift_rel"] == pytest.approx(math.expm1(null[0]), rel=1e-8)
    t = abs(net[0]) / se[0]
    assert st["net_t"] == pytest.approx(t, rel=1e-8)
    assert st["net_p_value"] == pytest.approx(2.0 * stats.t.sf(t, 9), rel=1e-6)
    # the rule reads the net shift: the raw one is clear and beyond the target, most of it is the null's
    assert abs(st["sigma_shift_rel"]) > SIGMA_SHIFT_REL and st["p_value"] < SHIFT_ALPHA
    assert abs(st["null_sigma_shift_rel"]) > abs(st["net_sigma_shift_rel"])
    assert shift_verdict({"shift_tests": {"damping": {k: v for k, v in st.items() if not k.startswith(("net_", "null_"))}}}, 0.0, 0.0)
    held = st["net_p_value"] >= SHIFT_ALPHA or abs(st["net_sigma_shift_rel"]) <= SIGMA_SHIFT_REL
    assert (shift_verdict({"shift_tests": {"damping": dict(st)}}, 0.0, 0.0) is None) == held


def _dahl_loop(x, sigma, f_c):
    """Dahl's force along the samples x (eq. 20, exact for each monotone increment), from 0 N: a NumPy loop."""
    f = np.zeros(x.size)
    for k in range(1, x.size):
        d = x[k] - x[k - 1]
        if d:
            s = math.copysign(1.0, d)
            f[k] = s * f_c - (s * f_c - f[k - 1]) * math.exp(-sigma * abs(d) / f_c)
        else:
            f[k] = f[k - 1]
    return f


def test_the_null_of_a_correct_model_log_is_its_derivative_filter_shift():
    """A correct-model log built here: a known band-limited path (moves of ±2 µm, the stage's friction reversing in
    pre-rolling, and a 900 Hz burst of 30 nm at each move's start, near the 1.2 kHz derivative cutoff), its force the model's with exact
    derivatives (second and central differences) and Dahl's force from the NumPy loop above, unquantised, the raw
    encoder driving the friction.  Its residual at the true parameters is the derivative filter's error alone; the
    shift it implies is clear and beyond the target, the null (identification.structure.null_residual) is that
    shift, the net shift nothing, and the verdict stays silent on the net where it refuses on the raw shift."""
    from identification.inverse_dynamics import prepare
    from identification.report import linearise
    from identification.structure import features, inertia_feature, null_residual

    fs, sigma, f_c, m, b, off = 8000.0, 8e6, 0.62, 1.8, 5.0, 0.02
    n = 12000
    t = np.arange(n) / fs
    moves = 8
    k = np.arange(n)
    phase = np.minimum(k * moves / n, moves - 1e-9)
    j, u = phase.astype(int), phase % 1.0
    levels = 2e-6 * np.where(np.arange(moves + 1) % 2 == 0, -1.0, 1.0) * (1.0 + 0.2 * np.arange(moves + 1) / moves)
    x = levels[j] + (levels[j + 1] - levels[j]) * (u - np.sin(2 * np.pi * u) / (2 * np.pi))  # cycloids: smooth, at rest between
    tm = (k % (n // moves)) / fs  # time since the move's start: a 900 Hz ring-down there, in pre-rolling
    x += 30e-9 * np.sin(2 * np.pi * 900.0 * (tm - 0.006)) * np.exp(-(((tm - 0.006) / 0.002) ** 2))  # band-limited (< 1.5 kHz)
    dt = 1.0 / fs
    acc, vel = np.zeros(n), np.zeros(n)
    acc[1:-1] = (x[2:] - 2 * x[1:-1] + x[:-2]) / dt**2
    vel[1:-1] = (x[2:] - x[:-2]) / (2 * dt)
    fr = _dahl_loop(x, sigma, f_c)
    nf = fr.copy()
    nf[1:-1] += (fr[2:] - 2 * fr[1:-1] + fr[:-2]) / 12.0
    force = m * acc + b * vel + nf + off  # the triangle average of the force the plant got: prepare's Z[u] of this log
    command = levels[j + (u > 0.0)]
    prep = prepare(t, x, force, sample_rate_hz=fs, quantum_m=1e-12, drive="raw", command=command)
    prep = prep._replace(traj=prep.traj._replace(force=force))
    p = np.array([sigma, f_c, m, b, off])
    lin = linearise(prep, p, np.ones(5, bool))
    r, J = lin["r"], lin["J"]
    e, info = null_residual(prep, p)
    assert info == {"path_cutoff_hz": 0.45 * fs}
    assert np.max(np.abs(e)) < 2e-3 * np.max(np.abs(r))  # the log is the null's copy: its force the fitted model's
    check = structure_check(J, r, prep.blocks, features(prep, sigma, f_c), float(prep.traj.weight.sum()),
                            inertia=inertia_feature(prep, sigma, f_c), null=e)
    st = check["shift_tests"]["prerolling_inertia"]
    assert st["moves"] >= 8 and st["p_value"] < SHIFT_ALPHA and abs(st["sigma_shift_rel"]) > SIGMA_SHIFT_REL, st
    assert st["null_sigma_shift_rel"] == pytest.approx(st["sigma_shift_rel"], rel=2e-3)
    assert abs(st["net_sigma_shift_rel"]) < 2e-3 * abs(st["sigma_shift_rel"])
    raw = {"shift_tests": {g: {k: v for k, v in s.items() if not k.startswith(("net_", "null_"))} for g, s in check["shift_tests"].items()}}
    assert shift_verdict(raw, 0.0, 0.0) is not None and shift_verdict(check, 0.0, 0.0) is None
