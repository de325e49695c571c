"""The identified plant as a Monte Carlo truth (niasa_jax/plant.py, ``Study.with_plant``,
``niasa montecarlo --plant``)."""

from __future__ import annotations

import json

import numpy as np
import pytest

import niasa_jax as nj
from niasa_jax.cli import main as cli_main
from niasa_jax.config.plant import Z95, fleet_overrides, read_plant, read_plants


def _fit_doc(sigma=8e6, f_c=0.62, mass=1.8, viscous=0.1, offset=0.0, hw=0.01):
    """The parameters block ``niasa identify`` writes today (relative half-width ``hw``)."""
    e = lambda v, h: {"value": v, "ci95": [v - h, v + h], "identified": True}  # noqa: E731
    return {"parameters": {"sigma": e(sigma, hw * sigma), "f_c": e(f_c, hw * f_c), "mass": e(mass, hw * mass),
                           "viscous": e(viscous, 0.05), "force_offset": e(offset, 0.001)},
            "nominal": {"usable": True, "reason": "converged", "sigma_hat_N_per_m": sigma, "f_c_hat_N": f_c}}


def test_dahl_plant_from_the_fit_and_its_interval_distributions():
    p = read_plant(_fit_doc())
    assert p.model == "dahl" and p.friction == {"sigma_N_per_m": 8e6, "f_c_N": 0.62} and p.mass_kg == 1.8
    assert p.ci95["sigma_N_per_m"] == (8e6 * 0.99, 8e6 * 1.01)
    study = nj.Study().with_plant(_fit_doc())
    s = study.friction.sigma_N_per_m
    assert isinstance(s, nj.Normal) and s.mean == 8e6 and s.std == pytest.approx(0.01 * 8e6 / Z95)
    assert study.stage.viscous_Ns_per_m.mean == 0.1 and study.stage.viscous_Ns_per_m.low == 0.0
    pts = nj.Study().with_plant(_fit_doc(viscous=-0.2), spread="none")
    assert pts.friction.sigma_N_per_m == 8e6 and pts.stage.mass_kg == 1.8
    assert pts.stage.viscous_Ns_per_m == 0.0  # a negative viscous estimate is clipped for the study


def test_the_models_block_is_used_when_present():
    doc = _fit_doc()
    doc["nominal"]["friction"] = {"model": "maxwell_slip", "params": {"sigma_N_per_m": 5e6, "f_c_N": 0.5, "elements": 6.0},
                                  "ci95": {"sigma_N_per_m": [4.9e6, 5.1e6]}}
    doc["nominal"]["stage"] = {"mass_kg": 1.7, "viscous_Ns_per_m": 0.0, "ci95": {"mass_kg": [1.69, 1.71]}}
    study = nj.Study().with_plant(doc)
    assert study.friction.model == "maxwell_slip" and study.friction.elements == 6
    assert study.friction.f_c_N == 0.5  # no interval: the point value
    assert study.stage.mass_kg.mean == 1.7 and study.stage.mass_kg.std == pytest.approx(0.01 / Z95)
    assert read_plant(_fit_doc(offset=-3.2) | {"nominal": doc["nominal"]}).offset_N == -3.2  # the fit's offset
    doc["nominal"]["stage"]["ci95"]["viscous_Ns_per_m"] = None  # identify --models writes None for no interval
    assert "viscous_Ns_per_m" not in read_plant(doc).ci95


def test_the_study_draws_put_95_percent_of_the_trials_inside_the_interval():
    """End to end through the engine's own sampler (montecarlo.make_trial)."""
    import jax

    from niasa_jax.engine.batch import build_study, make_trial

    study = nj.Study().with_plant(_fit_doc(hw=0.02))
    static, dyn = build_study(study.to_dict(), "pid")
    draws = jax.jit(jax.vmap(lambda i: make_trial(static, 7, i, dyn)[1]))(np.arange(20000))
    sigma, mass = np.asarray(draws.sigma), np.asarray(draws.mass)
    inside = np.mean((sigma >= 0.98 * 8e6) & (sigma <= 1.02 * 8e6))
    assert abs(inside - 0.95) < 0.006 and abs(np.mean((mass >= 0.98 * 1.8) & (mass <= 1.02 * 1.8)) - 0.95) < 0.006


def test_a_fleet_of_per_log_fits_has_the_mixtures_mean_and_variance():
    """Against sampling the mixture itself: pick a log, then draw from its interval's normal."""
    docs = [_fit_doc(sigma=s, hw=h) for s, h in ((5e6, 0.02), (8e6, 0.01), (12e6, 0.05))]
    spec = fleet_overrides([read_plant(d) for d in docs])["friction"]["sigma_N_per_m"]
    rng = np.random.default_rng(0)
    which = rng.integers(0, 3, 400_000)
    mu = np.array([5e6, 8e6, 12e6])[which]
    sd = np.array([0.02 * 5e6, 0.01 * 8e6, 0.05 * 12e6])[which] / Z95
    x = rng.normal(mu, sd)
    assert spec["mean"] == pytest.approx(x.mean(), rel=2e-3) and spec["std"] == pytest.approx(x.std(), rel=3e-3)
    multi = {"logs": docs, "nominal": {"usable": False, "reason": "fitted separately"}}
    assert len(read_plants(multi)) == 3
    with pytest.raises(nj.NiasaError, match="no 'pooled' fit"):
        read_plants(multi, pooled=True)


@pytest.mark.parametrize("doc, needle", [
    ("not json", "not valid JSON"),
    ({"parameters": {"f_c": {"value": 0.6}, "mass": {"value": 1.8}}}, "parameters.sigma' is missing"),
    ({"parameters": {"sigma": {"value": "big"}, "f_c": {"value": 0.6}, "mass": {"value": 1.8}}}, "parameters.sigma.value"),
    ({"parameters": {"sigma": {"value": 8e6, "ci95": [1]}, "f_c": {"value": 0.6}, "mass": {"value": 1.8}}}, "parameters.sigma.ci95"),
    ({"nominal": {"friction": {"model": "coulomb", "params": {}}}}, "nominal.friction.model"),
    ({"nominal": {"friction": {"model": "dahl", "params": {"sigma_N_per_m": 8e6, "f_c_N": 0.6, "stiffness": 1}}}},
     "nominal.friction.params.stiffness"),
    ({"nominal": {"friction": {"model": "dahl", "params": {"sigma_N_per_m": 8e6, "f_c_N": 0.6}}}}, "nominal.stage"),
])
def test_bad_plant_files_give_one_line_errors(tmp_path, capsys, doc, needle):
    path = tmp_path / "nominal.json"
    path.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    assert cli_main(["montecarlo", "--plant", str(path), "--trials", "8"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(path) in err and needle in err, err


@pytest.mark.slow
def test_plant_round_trip_identify_then_montecarlo_matches_the_true_plant(tmp_path, capsys):
    """Identify an independent-simulator log, run the Monte Carlo on the identified plant (its
    intervals as spread), and on the true plant: the same seeded trials settle alike."""
    import independent_sim as S

    import identification
    from identification.mcap import write_log

    tr = S.Truth(sigma=6.3e6, f_c=0.71, mass=1.8, substeps=32)
    res = S.simulate(tr, S.settle_and_dwell(np.random.default_rng(3), n_moves=8), 3)
    log = tmp_path / "ind.mcap"
    write_log(log, res["t"], res["position"], res["force"], res["command"], metadata=res["metadata"])
    nominal = tmp_path / "nominal.json"
    identification.identify([str(log)]).save(nominal)
    out = tmp_path / "mc.json"
    assert cli_main(["montecarlo", "--plant", str(nominal), "--trials", "512", "--seed", "2", "--out", str(out),
                     "--quiet"]) == 0
    doc = json.loads(out.read_text())
    assert doc["plant"]["spread"] == "ci" and doc["config"]["friction"]["sigma_N_per_m"]["dist"] == "normal"
    true = nj.montecarlo(nj.Study(friction={"model": "dahl", "sigma_N_per_m": tr.sigma, "f_c_N": tr.f_c},
                                  stage={"mass_kg": tr.mass, "viscous_Ns_per_m": 0.0}), trials=512, seed=2)
    for c in ("pid", "niasa"):
        for band in ("10", "100"):
            a, b = doc["controllers"][c][band]["mean_ms"], true.summary[c][band]["mean_ms"]
            assert abs(a / b - 1) < 0.03, (c, band, a, b)


def test_tune_takes_the_plant_like_montecarlo(tmp_path, capsys):
    """`niasa tune --plant` reads the plant through the same reader (one-line error, exit 2, before any work)."""
    assert cli_main(["tune", "--plant", str(tmp_path / "missing.json"), "--out", str(tmp_path / "t")]) == 2
    err = capsys.readouterr().err
    assert "missing.json" in err and "not found" in err and len(err.strip().splitlines()) == 1
    assert cli_main(["tune", "--pooled", "--out", str(tmp_path / "t")]) == 2
    assert "--pooled needs --plant" in capsys.readouterr().err
