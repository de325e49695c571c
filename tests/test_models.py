"""Tests of the friction-model comparison (identification.model_choice, ``niasa identify --models``)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from identification import inverse_dynamics as M
from identification import model_choice as MM
import reference_maxwell as RM
from identification.fit import FitOptions
from niasa_jax.models.friction import friction_params

FS = 8000.0


def _prep(drive="raw", n_moves=10, seed=0):
    """A smooth synthetic trajectory with moves of every size and a dwell after each (no
    quantisation, so that the raw drive is smooth), and a force signal; the forces' values do not
    matter for the prediction tests."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(n_moves * 0.05 * FS)) / FS
    x = np.zeros_like(t)
    cmd = np.zeros_like(t)
    per = t.size // n_moves
    pos = 0.0
    for j in range(n_moves):
        d = (1 if j % 2 == 0 else -1) * 10 ** rng.uniform(-7.5, -5)  # 30 nm .. 10 um
        k = np.arange(per // 2)
        prof = pos + d * (k / k.size - np.sin(2 * np.pi * k / k.size) / (2 * np.pi))
        x[j * per: j * per + k.size] = prof
        rest = np.arange(per - k.size)
        # a ringing settle (+-40 nm, 300 Hz, decaying): reversals of every size in the dwell
        x[j * per + k.size: (j + 1) * per] = pos + d + 40e-9 * np.exp(-rest / 60.0) * np.sin(2 * np.pi * 300.0 * rest / FS)
        cmd[j * per: (j + 1) * per] = pos + d
        cmd[j * per] = pos
        pos += d
    x[n_moves * per:] = pos
    cmd[n_moves * per:] = pos
    f = rng.normal(0, 0.1, t.size)
    return M.prepare(t, x + 0.01, f, sample_rate_hz=FS, quantum_m=1e-12, drive=drive, command=cmd + 0.01)


THETA_EXTRAS = {"dahl": [], "dahl_shape": [math.log(2.3 / MM.SHAPE_START)], "maxwell_slip": [],
                "lugre": [1.7, math.log(1.3), math.log(2e-4 / 1e-3)]}


def _natural(name, prep):
    opts = FitOptions()
    cand = MM.CANDIDATES[name]
    _, sc = MM._scale(cand, prep, opts)
    theta = np.concatenate([[0.3, -0.2, 0.1, 0.4, -0.3], THETA_EXTRAS[name]])
    mp, ex = MM.natural(cand, jnp.asarray(theta), jax.tree.map(jnp.asarray, sc), jnp.asarray(opts.fit_mask()),
                        jnp.asarray(opts.fixed_values()))
    return cand, sc, theta, [float(v) for v in mp], [float(v) for v in ex], opts


def _reference_friction(name, dx, sigma, f_c, ex, dt):
    """Slow reference: the friction law of each candidate sample by sample in plain Python,
    written from the equations (module docstrings of niasa_jax.friction; Maxwell-slip from
    tests/reference_maxwell.py), nothing taken from the package."""
    out = []
    if name in ("dahl", "dahl_shape"):
        i = 1.0 if name == "dahl" else ex[0]
        f = 0.0
        for d in dx:
            if d != 0:
                s = math.copysign(1.0, d)
                y = min(max(1.0 - s * f / f_c, 0.0), 2.0)
                a = sigma * abs(d) / f_c
                if i == 1.0:
                    y = y * math.exp(-a)
                else:
                    base = y ** (1.0 - i) - (1.0 - i) * a
                    y = base ** (1.0 / (1.0 - i)) if base > 0 else 0.0
                f = s * f_c * (1.0 - y)
            out.append(f)
    elif name == "maxwell_slip":  # elements and layout from their definition (tests/reference_maxwell.py)
        k, fb = RM.layout_like_dahl(sigma, f_c, MM.MAXWELL_ELEMENTS)
        out = RM.force_sequence(dx, k, fb)
    else:  # LuGre, exact for a constant velocity over the sample
        s1, ratio, vs = ex
        fs = ratio * f_c
        z = 0.0
        for d in dx:
            v = d / dt
            g = f_c + (fs - f_c) * math.exp(-((v / vs) ** 2))
            zss = math.copysign(1.0, d) * g / sigma if d != 0 else 0.0
            zn = zss + (z - zss) * math.exp(-sigma * abs(d) / g)
            out.append(sigma * zn + s1 * (zn - z) / dt)
            z = zn
    return np.array(out)


@pytest.mark.parametrize("name", list(MM.CANDIDATES))
def test_candidate_force_prediction_equals_a_slow_loop(name):
    prep = _prep()
    cand, sc, theta, p5, ex, opts = _natural(name, prep)
    sigma, f_c, m, b, u0 = p5
    got = np.asarray(MM.predict_force(cand, jnp.asarray(theta), jax.tree.map(jnp.asarray, prep.traj), jax.tree.map(jnp.asarray, sc),
                                      jnp.asarray(opts.fit_mask()), jnp.asarray(opts.fixed_values())))
    fr = _reference_friction(name, np.asarray(prep.traj.dx), sigma, f_c, ex, 1.0 / FS)
    c = 1.0 / 12.0
    tr = prep.traj
    want = []
    for k in range(fr.size):  # m a + b v + N[F_r] + u0, N[F]_k = F_k + (F_{k+1} - 2 F_k + F_{k-1}) / 12
        nf = fr[k] if k in (0, fr.size - 1) else fr[k] + c * (fr[k + 1] - 2 * fr[k] + fr[k - 1])
        want.append(m * tr.acceleration[k] + b * tr.velocity[k] + nf + u0)
    want = np.array(want)
    assert np.max(np.abs(fr)) > 0.5 * f_c  # the trajectory saturates the friction, and
    assert np.ptp(np.asarray(prep.traj.branch)) > 15  # reverses often
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9 * max(1.0, np.max(np.abs(want))))
    if name == "dahl_shape":
        assert ex[0] == pytest.approx(2.3)
    if name == "lugre":
        assert ex == pytest.approx([1.7 * float(sc.extra_step[0]), 1.3, 2e-4])


@pytest.mark.parametrize("n", [1, 3, 8, 16])
def test_maxwell_slip_layout_is_the_documented_one(n):
    """The package's element layout (friction_params, the one identify and the plant use) against
    the layout written from its docstring (tests/reference_maxwell.py); then its virgin curve has the
    headline numbers: slope σ at rest, sliding level F_C, and a Dahl-like curve in between."""
    sigma, f_c = 7.3e6, 0.58
    p = friction_params("maxwell_slip", sigma, f_c, n_elements=n)
    k_ref, f_ref = RM.layout_like_dahl(sigma, f_c, n)
    np.testing.assert_allclose(np.asarray(p.stiffness), k_ref, rtol=1e-13, atol=0)
    np.testing.assert_allclose(np.asarray(p.break_force), f_ref, rtol=1e-13, atol=0)
    assert sum(k_ref) == pytest.approx(sigma, rel=1e-14) and sum(f_ref) == pytest.approx(f_c, rel=1e-14)
    step = 1e-3 * f_c / sigma / n  # well inside the first element's break displacement
    assert RM.force_sequence([step], k_ref, f_ref)[0] == pytest.approx(sigma * step, rel=1e-12)
    assert RM.force_sequence([10 * f_c / sigma], k_ref, f_ref)[0] == pytest.approx(f_c, rel=1e-14)
    if n >= 8:  # the virgin curve approaches Dahl's as elements are added: measured max deviation
        # 9.0 % of F_C at 8 elements, 2.8 % at 16; bounds with a 10 % / 25 % margin
        x = np.linspace(0, 5 * f_c / sigma, 200)
        virgin = np.array([sum(min(kj * xi, fj) for kj, fj in zip(k_ref, f_ref)) for xi in x])
        assert np.max(np.abs(virgin - f_c * (1 - np.exp(-sigma * x / f_c)))) < {8: 0.10, 16: 0.035}[n] * f_c


def test_heldout_split_never_scores_a_fitted_sample():
    prep = _prep(drive="smooth")
    fit_w, score_w, split = MM.heldout_masks(prep)
    w = prep.traj.weight > 0
    assert split["folds"] == 2 and split["moves"] == 10
    for f in range(2):
        assert not np.any((fit_w[f] > 0) & (score_w[f] > 0))
        assert np.all((fit_w[f] + score_w[f]) <= w)
    scored = score_w[0] + score_w[1]
    assert scored.max() == 1.0  # every sample scored at most once, and most are scored
    assert scored.sum() > 0.8 * w.sum()
    # whole moves: a move's scored samples all sit in one fold
    for b in np.unique(prep.blocks[scored > 0]):
        sel = prep.blocks == b
        assert (score_w[0][sel].sum() == 0) != (score_w[1][sel].sum() == 0)
    # the fold's objective (what the optimiser sees) does not depend on the forces it scores:
    # change them and its value and gradient stay bit-identical; change a fitted sample and they move
    opts = FitOptions()
    cand = MM.CANDIDATES["dahl"]
    _, sc = MM._scale(cand, prep, opts)
    sc = jax.tree.map(jnp.asarray, sc)
    args = (sc, jnp.asarray(opts.fit_mask()), jnp.asarray(opts.fixed_values()))
    vg = jax.jit(jax.value_and_grad(lambda th, tr: MM.objective(cand, th, tr, *args)))
    theta = jnp.asarray([0.1, -0.1, 0.05, 0.2, 0.1])
    for f in range(2):
        tr = prep.traj._replace(weight=prep.traj.weight * fit_w[f])
        v0, g0 = vg(theta, jax.tree.map(jnp.asarray, tr))
        kicked = tr._replace(force=tr.force + 5.0 * (1.0 - fit_w[f]))  # every sample the fold does not fit
        v1, g1 = vg(theta, jax.tree.map(jnp.asarray, kicked))
        assert float(v1) == float(v0) and np.array_equal(np.asarray(g1), np.asarray(g0))
        touched = tr._replace(force=tr.force + 5.0 * fit_w[f])
        assert float(vg(theta, jax.tree.map(jnp.asarray, touched))[0]) != float(v0)
    # and the score of a fold reads only its own scored samples
    thetas = np.zeros((2, 5))
    sse, ssf = MM._heldout_sse(cand, thetas, prep, sc, opts, score_w)
    noisy = prep._replace(traj=prep.traj._replace(force=prep.traj.force + 5.0 * (scored == 0)))
    sse2, ssf2 = MM._heldout_sse(cand, thetas, noisy, sc, opts, score_w)
    np.testing.assert_array_equal(sse, sse2)
    np.testing.assert_array_equal(ssf, ssf2)


def _fake(sse, ssf=None):
    sse = np.asarray(sse, float)
    return {"sse": sse, "ssf": np.ones_like(sse) if ssf is None else np.asarray(ssf, float)}


def test_choice_rule():
    rng = np.random.default_rng(0)
    base = 1e-4 * (1 + 0.1 * rng.normal(size=12))
    # clearly better: preferred
    pref, reason, comps, tied = MM.choose({"dahl": _fake(2 * base), "maxwell_slip": _fake(base)})
    assert pref == "maxwell_slip" and tied == ["maxwell_slip"] and comps["dahl"]["worse"]
    # a nested model, no significant gain from the bigger one: the nested one
    pref, reason, comps, tied = MM.choose({"dahl": _fake(base * (1 + 1e-4 * rng.normal(size=12))), "lugre": _fake(base),
                                           "dahl_shape": _fake(base * (1 + 1e-4 * rng.normal(size=12)))})
    assert pref == "dahl" and set(tied) == {"dahl", "lugre", "dahl_shape"} and "special case" in reason
    # two non-nested models within noise: null, with the margin stated
    noise = 1e-5 * rng.normal(size=12)
    noise -= noise.mean() - 1e-7  # a mean excess far inside its standard error
    pref, reason, comps, tied = MM.choose({"lugre": _fake(base + noise), "maxwell_slip": _fake(base)})
    assert pref is None and "cannot separate" in reason and "SE" in reason
    # one candidate: itself
    assert MM.choose({"dahl": _fake(base)})[0] == "dahl"
    # worse on every move, but one move carries the spread (z near 1): the sign test says worse, so the
    # nesting rule is not blocked (a Dahl log had Maxwell-slip 12x worse at z = 2.0, preferred = null)
    excess = np.full(12, 2e-4)
    excess[3] = 0.05
    worse = {"dahl": _fake(base), "dahl_shape": _fake(base * (1 + 1e-4 * rng.normal(size=12))), "maxwell_slip": _fake(base + excess)}
    pref, reason, comps, tied = MM.choose(worse)
    assert comps["maxwell_slip"]["z"] < 2 and comps["maxwell_slip"]["moves_worse"] == 12
    assert comps["maxwell_slip"]["worse"] and pref == "dahl" and set(tied) == {"dahl", "dahl_shape"}


def test_nominal_friction_blocks_use_config_keys():
    from niasa_jax.config import DEFAULTS

    ps = {n: {"value": v, "ci95": [0.9 * v, 1.1 * v]} for n, v in
          (("sigma", 8e6), ("f_c", 0.6), ("mass", 1.8), ("viscous", 1.0), ("force_offset", 0.0), ("lugre_sigma1", 300.0),
           ("lugre_stribeck_ratio", 1.2), ("lugre_stribeck_velocity", 1e-3), ("shape", 2.0))}
    for name in MM.CANDIDATES:
        blk = MM.friction_block(name, ps)
        assert blk["model"] == name and set(blk["params"]) <= set(DEFAULTS["friction"]), blk
        assert {"sigma_N_per_m", "f_c_N"} <= set(blk["params"])
    assert MM.friction_block("lugre", ps)["params"]["lugre_stribeck_velocity_m_s"] == 1e-3
    assert MM.friction_block("maxwell_slip", ps)["params"]["elements"] == DEFAULTS["friction"]["elements"]
    st = MM.stage_block(ps)
    assert st["mass_kg"] == 1.8 and st["viscous_Ns_per_m"] == 1.0
    assert st["ci95"]["mass_kg"] == pytest.approx([1.62, 1.98]) and st["ci95"]["viscous_Ns_per_m"] == pytest.approx([0.9, 1.1])


def test_bad_models_option_is_one_line(tmp_path, capsys):
    import os

    from niasa_jax.cli import main

    example = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "data", "example.mcap")
    assert main(["identify", example, "--models", "dahl,coulomb", "--out", str(tmp_path / "n.json"), "--no-plot", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--models" in err[0] and "coulomb" in err[0] and "maxwell_slip" in err[0]


def test_default_identify_writes_the_friction_and_stage_blocks(tmp_path):
    """``models="dahl"``: today's fields unchanged, plus the Dahl fit scored on held-out moves and the
    nominal block's full friction model and stage (what `montecarlo --plant` reads); the default
    (no held-out fits) writes the same blocks."""
    import json
    import os

    import identification

    example = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "data", "example.mcap")
    res = identification.identify(example, starts=1, adam_steps=50, models="dahl")
    doc = res.to_json()
    ps, nom = doc["parameters"], doc["nominal"]
    assert doc["preferred_model"] == "dahl" and list(doc["models"]) == ["dahl"]
    m = doc["models"]["dahl"]
    assert m["parameters"] == ps  # the identifier's own fit, not a second one
    assert m["heldout_relative_error"] >= 0.9 * m["fit_relative_error"] and math.isfinite(m["bic"])
    split = doc["heldout_split"]
    assert split["folds"] == 2 and sum(split["scored_samples"]) > 0 and len(split["fold_moves"]) == 2
    assert not set(split["fold_moves"][0]) & set(split["fold_moves"][1])
    fr = nom["friction"]
    assert fr["model"] == "dahl" and fr["params"] == {"sigma_N_per_m": nom["sigma_hat_N_per_m"], "f_c_N": nom["f_c_hat_N"]}
    assert fr["ci95"]["sigma_N_per_m"] == ps["sigma"]["ci95"]
    assert nom["stage"]["mass_kg"] == ps["mass"]["value"] and nom["stage"]["ci95"]["viscous_Ns_per_m"] == ps["viscous"]["ci95"]
    res.save(tmp_path / "n.json")
    assert json.loads((tmp_path / "n.json").read_text())["nominal"]["friction"]["model"] == "dahl"
    # the default (models=None): no held-out fits, the contract blocks still written
    bare = identification.identify(example, starts=1, adam_steps=50).to_json()
    assert "models" not in bare and bare["nominal"]["friction"] == fr and bare["parameters"] == ps


TRUTHS = {
    "dahl": dict(),
    "dahl_shape": dict(shape=2.0),
    "lugre": dict(friction="lugre"),
    "maxwell_slip": dict(friction="maxwell_slip"),
}


@pytest.mark.slow
@pytest.mark.parametrize("truth", list(TRUTHS))
def test_model_choice_on_one_small_log_per_truth(truth, tmp_path):
    """One 8-move settle-and-dwell log of the independent simulator per truth: `--models` prefers
    the true form on held-out moves (or names it among those the data cannot separate), and the
    nominal model is not a confident wrong sigma."""
    import identification
    import independent_sim as S
    from identification.mcap import write_log

    tr = S.Truth(sigma=8e6, f_c=0.62, mass=1.8, substeps=32, force_noise_std=0.01, **TRUTHS[truth])
    res = S.simulate(tr, S.settle_and_dwell(np.random.default_rng(9), n_moves=8), 9)
    path = str(tmp_path / f"{truth}.mcap")
    write_log(path, res["t"], res["position"], res["force"], res["command"], metadata=res["metadata"])
    doc = identification.identify(path, starts=1, models="dahl,dahl_shape,lugre,maxwell_slip").to_json()
    pref, tied = doc["preferred_model"], doc["model_selection"]["not_separable_from_best"]
    assert pref == truth or (pref is None and truth in tied), (pref, doc["preferred_reason"])
    nom = doc["nominal"]
    ci = nom["friction"]["ci95"]["sigma_N_per_m"]
    if nom["usable"]:  # a usable sigma is right: within 5 % and its interval not far off the truth
        assert abs(nom["sigma_hat_N_per_m"] / tr.sigma - 1) < 0.05, nom
        assert ci[0] / 1.02 <= tr.sigma <= ci[1] * 1.02, nom
