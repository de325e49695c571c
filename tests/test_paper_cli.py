"""``niasa paper``: one fast end-to-end run (every file, JSON schemas, report numbers) and option errors."""

import json
import math

import numpy as np
import pytest

from niasa_jax.studies import experiment
from niasa_jax.cli import main
from niasa_jax.cli.commands import paper as paper_cmd

FILES = ["error_dynamics.json", "robust_stability.json", "experiment.json", "report.md",
         *paper_cmd.FIGURES.values()]


@pytest.fixture(scope="module")
def fast_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper") / "out"
    rc = main(["paper", "--fast", "--out", str(out), "--deltas", "-0.5,0,0.50,1", "--tolerances-nm", "1,3,10"])
    return rc, out


def test_fast_run_writes_every_file(fast_run):
    rc, out = fast_run
    assert rc == 0
    for name in FILES:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert not [p.name for p in out.iterdir() if p.name.startswith(".")]  # no temporary files left


def test_error_dynamics_schema_keeps_typed_keys(fast_run):
    _, out = fast_run
    ed = json.loads((out / "error_dynamics.json").read_text())
    assert set(ed) == {"tau_ms", "massless", "with_mass"}
    assert ed["tau_ms"] == 4
    for name in ("massless", "with_mass"):
        assert list(ed[name]) == ["-0.5", "0", "0.50", "1"]
        for per_tol in ed[name].values():
            assert list(per_tol) == ["1", "3", "10"]
            assert all(v is None or (isinstance(v, float) and v > 0) for v in per_tol.values())
    # Massless, δ = 0 is the ideal response: τ_d ln(e0/tol).
    for tol in ("1", "3", "10"):
        assert ed["massless"]["0"][tol] == pytest.approx(4.0 * math.log(62.5 / float(tol)), rel=1e-6)


def test_experiment_json(fast_run):
    _, out = fast_run
    ex = json.loads((out / "experiment.json").read_text())
    assert ex["moves"] == paper_cmd.FAST_MOVES and ex["seed"] == 0
    tols = [experiment.tolerance_key(t) for t in experiment.FIG10_TOLERANCES_NM]
    assert list(ex["reduction_pct"]) == tols and list(ex["reduction_pct_vs_pi_tau"]) == tols
    for c in experiment.CONTROLLERS:
        for t in tols:
            s = ex["controllers"][c][t]
            assert {"mean_ms", "std_ms", "median_ms", "p95_ms", "settled_fraction"} <= set(s)
    for t in tols:
        assert ex["reduction_pct"][t] > 0  # NIASA settles faster than the factory PID
        assert ex["reduction_pct_vs_pi_tau"][t] > 0
    assert ex["config"]["controller"]["tau_d_s"] == 0.01
    assert ex["config"]["sim"]["tolerances_nm"] == [float(t) for t in experiment.FIG10_TOLERANCES_NM]


def test_report_mentions_paper_numbers_and_figures(fast_run):
    _, out = fast_run
    text = (out / "report.md").read_text()
    for s in ("80.5", "87.4", "188"):
        assert s in text
    for name in paper_cmd.FIGURES.values():
        assert f"](./{name})" in text


@pytest.mark.parametrize("argv, option", [
    (["--deltas", "a,b"], "--deltas"),
    (["--deltas", "-0.5,,1"], "--deltas"),
    (["--deltas", "-1"], "--deltas"),
    (["--deltas", "-1.5,0"], "--deltas"),
    (["--tau-ms", "0"], "--tau-ms"),
    (["--tau-ms", "x"], "--tau-ms"),
    (["--tolerances-nm", "1,-3"], "--tolerances-nm"),
    (["--horizon-ms", "-5"], "--horizon-ms"),
    (["--moves", "0"], "--moves"),
    (["--moves", "2.5"], "--moves"),
    (["--seed", "-1"], "--seed"),
])
def test_bad_options_exit_2_with_one_line(tmp_path, capsys, argv, option):
    rc = main(["paper", "--fast", "--out", str(tmp_path / "o"), *argv])
    err = capsys.readouterr().err
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("niasa: error: ") and option in lines[0]
    assert "Traceback" not in err
    assert not (tmp_path / "o").exists()  # nothing written before the options are checked


def test_out_is_an_existing_file(tmp_path, capsys):
    f = tmp_path / "file.txt"
    f.write_text("x")
    assert main(["paper", "--fast", "--out", str(f)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--out" in err[0] and "not a directory" in err[0]


def test_typical_move_and_force_decomposition():
    pid = np.array([0.05, 0.06, 0.12, 0.5, np.inf])
    niasa = np.array([0.01, 0.04, 0.035, 0.02, 0.03])
    assert experiment.typical_move(pid) == 2  # the median of the five (inf counts as longest)
    assert experiment.typical_move(pid, niasa) == 2
    # Constant acceleration a under u = m a + F: the decomposition recovers both parts exactly.
    dt, m, a, fr = 1.25e-4, 1.8, 0.7, -0.6
    t = np.arange(10) * dt
    tr = {"t": t, "velocity": a * t, "force": np.full(10, m * a + fr), "mass": m, "friction_force": np.full(10, fr)}
    d = experiment.force_decomposition(tr)
    assert np.allclose(d["inertial"], m * a) and np.allclose(d["frictional"], fr)


def test_reduction_se_matches_bootstrap():
    rng = np.random.default_rng(1)
    p = rng.lognormal(np.log(0.1), 0.8, 400)
    n = 0.2 * p * rng.lognormal(0, 0.3, 400)
    se = experiment.reduction_se_pct(p, n)
    boot = []
    for _ in range(400):
        i = rng.integers(0, 400, 400)
        boot.append(100 * (1 - n[i].mean() / p[i].mean()))
    assert se == pytest.approx(np.std(boot), rel=0.2)
