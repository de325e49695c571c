"""niasa robustness: grid points batched with the trials are the trials they claim to be; the report
says holds/breaks from the numbers; the command writes what it promises."""

import json
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

import figcheck
import reference_maxwell as RM

from niasa_jax.config import load_config
from niasa_jax.engine.grid import split, with_grid
from niasa_jax.engine.batch import build_study, make_trial, run_trials
from niasa_jax.cli.commands.robustness import DEFAULT_TRUTHS, TRUTH_NAMES
from niasa_jax.errors import NiasaError
from niasa_jax.studies.robustness import TRUTHS, grid_points, maps, report_markdown, truth_study
from niasa_jax.config.study import Study
from niasa_jax.config.toml_io import dumps

SHORT = {"sim": {"record_s": 0.3, "tolerances_nm": [3, 10]}}
TOL = np.array([3e-9, 10e-9])


def test_grid_points_are_the_trials_with_their_own_controller():
    cfg = load_config(overrides=SHORT)
    base = build_study(cfg, "niasa")
    points, index = grid_points((-0.5, 0.0, 1.0), (-0.3, 0.0), (4.0, 10.0))
    assert len(points) == 3 * 2 + 1 * 2 + 1  # the ε = 0 row is the δ = 0 row; plus the deployed point
    study, dyn = with_grid(*base, points, 256)
    res = split(run_trials(study, dyn, TOL, 2, np.arange(len(points) * 256)), len(points), 256)
    # The deployed point is the plain study, bit for bit.
    plain = run_trials(*base, TOL, 2, np.arange(256))
    for k in ("settle_index", "final_position", "reversals"):
        np.testing.assert_array_equal(res[k][int(index["deployed"])], plain[k])
    # A point's trials do not depend on the other points batched with it.
    k = int(index["delta_tau"][0, 0])  # δ = -0.5, τ_d = 4 ms
    alone, adyn = with_grid(*base, [points[k]], 256)
    one = run_trials(alone, adyn, TOL, 2, np.arange(256))
    np.testing.assert_array_equal(res["settle_index"][k], one["settle_index"])
    # ... and that point's controller is σ̂ = (1 + δ)·σ of each trial's own truth.
    seed = jnp.asarray(2, jnp.uint32)
    for i in (0, 77):
        p, info = alone.grid.trial(alone, seed, jnp.asarray(i, jnp.uint32), adyn)
        q, _ = make_trial(base[0], seed, jnp.asarray(i, jnp.uint32), base[1])
        assert float(p.controller.sigma_hat) == pytest.approx(0.5 * float(info.sigma), rel=1e-15)
        assert float(p.controller.tau_d) == pytest.approx(4e-3, rel=1e-15)
        assert float(p.controller.f_c_hat) == pytest.approx(float(info.f_c), rel=1e-15)
        np.testing.assert_array_equal(np.asarray(p.stage.mass), np.asarray(q.stage.mass))


def test_every_truth_builds_the_plant_it_names():
    """Each truth replaces the friction law only: a trial draws the same σ, F_C as the Dahl study,
    and its friction parameters are the named model's from those draws and the config's numbers
    (Maxwell-slip/GMS elements against the documented layout, tests/reference_maxwell.py)."""
    assert TRUTH_NAMES == tuple(TRUTHS) and set(DEFAULT_TRUTHS) <= set(TRUTHS)
    seed, i = jnp.asarray(3, jnp.uint32), jnp.asarray(5, jnp.uint32)
    base, bdyn = build_study(Study().to_dict(), "niasa")
    _, binfo = make_trial(base, seed, i, bdyn)
    sigma, f_c = float(binfo.sigma), float(binfo.f_c)
    fr = Study().to_dict()["friction"]
    for truth in TRUTHS:
        tstudy = truth_study(Study(), truth)
        study, dyn = build_study(tstudy.to_dict(), "niasa")
        assert study.friction == tstudy.friction.model
        p, info = make_trial(study, seed, i, dyn)
        assert (float(info.sigma), float(info.f_c)) == (sigma, f_c), truth
        q = {k: np.asarray(v) for k, v in p.friction._asdict().items()}
        if truth in ("dahl", "dahl_i2", "dahl_position"):
            assert (float(q["sigma"]), float(q["f_c"])) == (sigma, f_c), truth
        if truth == "dahl_i2":
            assert float(q["shape"]) == 2.0
        if truth == "dahl_position":
            assert float(q["sigma_amplitude"]) == fr["position_sigma_amplitude"] and q["wavenumber"].shape == (3,)
            lam = 2 * np.pi / q["wavenumber"]
            assert np.all((lam >= fr["position_wavelength_min_m"] * (1 - 1e-12)) & (lam <= fr["position_wavelength_max_m"] * (1 + 1e-12)))
        if truth == "lugre":
            assert float(q["sigma0"]) == sigma and float(q["sigma1"]) == fr["lugre_sigma1_Ns_per_m"]
            assert float(q["f_s"]) == pytest.approx(fr["lugre_stribeck_ratio"] * f_c, rel=1e-15)
        if truth in ("maxwell_slip", "gms"):
            k, f = RM.layout_like_dahl(sigma, f_c, fr["elements"])
            np.testing.assert_allclose(q["stiffness"], k, rtol=1e-13)
            if truth == "maxwell_slip":
                np.testing.assert_allclose(q["break_force"], f, rtol=1e-13)
            else:  # GMS: α_j = f_j / F_C (niasa_jax/friction/gms.py), sliding levels F_C and F_S
                np.testing.assert_allclose(q["alpha"], np.array(f) / f_c, rtol=1e-13)
                assert float(q["f_s"]) == pytest.approx(fr["gms_stribeck_ratio"] * f_c, rel=1e-15)
                assert float(q["attraction"]) == fr["gms_attraction_N_per_s"]


def test_maps_refuses_bad_arguments_before_running():
    tiny = {"trials": 1, "pid_trials": 1, "deltas": [0.0], "f_c_errors": [0.0], "taus_ms": [10.0]}  # (if it ran)
    for kw, msg in (({"truths": ["dahl", "coulomb"]}, "coulomb"), ({"truths": ["gms", "gms"]}, "repeated"),
                    ({"deltas": [-1.0, 0.0]}, "deltas"), ({"taus_ms": [0.0]}, "tau_ms"), ({"trials": 0}, "trials")):
        with pytest.raises(NiasaError, match=msg):
            maps(Study.from_dict(SHORT), **{**tiny, **kw})
    # The study resolves Dahl's pre-rolling resonance (omega h = 0.47) but not dahl_position's stiffer one (0.53).
    coarse = Study.from_dict({"sim": {**SHORT["sim"], "substeps": 1, "servo_rate_hz": 9000.0}})
    with pytest.raises(NiasaError, match="sim.substeps"):
        maps(coarse, ["dahl", "dahl_position"], **tiny)


@pytest.mark.slow
def test_maps_baseline_and_deployed_point_are_the_montecarlo_of_the_truth():
    """The PID baseline is niasa_jax.montecarlo of the truth's study; the deployed cell (the study's own
    controller) and the δ = 0, ε = 0 cell at the study's τ_d agree with montecarlo's NIASA statistics."""
    import niasa_jax as nj

    study = Study.from_dict(SHORT)
    res = maps(study, ["lugre"], trials=96, pid_trials=128, seed=4, deltas=(0.0,), f_c_errors=(0.0,), taus_ms=(10.0,))
    truth = study.replace(friction={"model": "lugre"})
    pid = nj.montecarlo(truth, trials=128, seed=4, controllers="pid").summary["pid"]
    niasa = nj.montecarlo(truth, trials=96, seed=4, controllers="niasa").summary["niasa"]
    for tol in ("3", "10"):
        got = res["truths"]["lugre"]
        assert got["pid"][tol]["mean_ms"] == pid[tol]["mean_ms"] and got["pid"][tol]["p95_ms"] == pid[tol]["p95_ms"]
        dep = got["niasa"][tol]["deployed"]
        assert dep["mean_ms"] == pytest.approx(niasa[tol]["mean_ms"], rel=1e-12)
        assert dep["p95_ms"] == pytest.approx(niasa[tol]["p95_ms"], rel=1e-12)
        assert dep["unsettled_fraction"] == 1.0 - niasa[tol]["settled_fraction"]
        assert dep["reduction_pct"] == pytest.approx(100 * (1 - niasa[tol]["mean_ms"] / pid[tol]["mean_ms"]), rel=1e-12)
    assert res["trial_steps"] == (128 + res["settings"] * 96) * study.n_steps


def _fake(red, uns):
    """A robustness.json with one truth, one tolerance, a 2 x 2 δ map and ε map."""
    cell = lambda v: [[v[0], v[1]], [v[2], v[3]]]  # noqa: E731
    maps = {m: {"mean_ms": cell([20, 21, 22, 23]), "p95_ms": cell([30] * 4), "unsettled_fraction": cell(uns),
                "reduction_pct": cell(red), "mean_ci95_rel": cell([0.04] * 4)} for m in ("delta_tau", "f_c_error_tau")}
    return {"axes": {"delta": [-0.5, 0.0], "f_c_error": [0.0, 0.3], "tau_d_ms": [2.0, 10.0]}, "trials": 100,
            "pid_trials": 200, "seed": 0, "seconds": 1.0,
            "truths": {"dahl": {"label": "Dahl", "pid": {"3": {"mean_ms": 200.0}},
                                "niasa": {"3": {**maps, "deployed": {"reduction_pct": 80.0}}}}}}


def test_report_says_holds_and_breaks_from_the_numbers():
    ok = report_markdown(_fake([60, 85, 70, 86], [0, 0, 0, 0]))
    assert "| Dahl | ±3 nm | 21.0 … 23.0 | 85.0 … 86.0 % | 0.0 % | holds |" in ok
    assert "±3 nm: holds everywhere" in ok
    bad = report_markdown(_fake([60, 85, 70, 40], [0.5, 0, 0, 0]))
    assert "| 40.0 … 85.0 % | 0.0 % | breaks |" in bad  # δ = 0 at τ_d = 10 ms: reduction 40 % < 50 %
    assert "τ_d = 2 ms, δ = -0.5 (50.0 % unsettled)" in bad and "τ_d = 10 ms, δ = +0 (reduction 40 %)" in bad


@pytest.mark.slow
def test_robustness_cli_writes_json_report_and_maps(tmp_path):
    study = tmp_path / "study.toml"
    study.write_text(dumps(SHORT))
    out = tmp_path / "r"
    subprocess.run([sys.executable, "-m", "niasa_jax.cli", "robustness", "--out", str(out), "--config", str(study),
                    "--truths", "dahl,gms", "--trials", "32", "--pid-trials", "64", "--deltas=-0.5,0", "--f-c-errors=0,0.3",
                    "--tau-ms", "4,10", "--quiet"], check=True)
    res = json.loads((out / "robustness.json").read_text())
    assert res["axes"] == {"delta": [-0.5, 0.0], "f_c_error": [0.0, 0.3], "tau_d_ms": [4.0, 10.0], "tolerances_nm": [3.0, 10.0]}
    for truth in ("dahl", "gms"):
        for tol in ("3", "10"):
            for name in ("delta_tau", "f_c_error_tau"):
                entry = res["truths"][truth]["niasa"][tol][name]
                assert set(entry) >= {"mean_ms", "p95_ms", "unsettled_fraction", "reduction_pct"}
                assert np.asarray(entry["mean_ms"], dtype=float).shape == (2, 2)
            # 2 x 4 panels, 15 x 6.4 in at 110 dpi, with ink (written by a subprocess: pixels only)
            assert figcheck.png_check(out / "maps" / f"{truth}_{tol}nm.png", min_ink=0.1) == (704, 1650)
    assert "## Over the paper's mismatch range" in (out / "report.md").read_text()
    h, w = figcheck.png_check(out / "robustness.png")
    assert w == round(110 * 9.5) and h == round(110 * (2.3 * 2 + 0.8)), (h, w)  # one row per truth
    bad = subprocess.run([sys.executable, "-m", "niasa_jax.cli", "robustness", "--out", str(out), "--truths", "coulomb"],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "--truths" in bad.stderr and bad.stderr.count("\n") == 1
