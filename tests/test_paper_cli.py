"""``niasa paper``: one fast end-to-end run (every file, JSON schemas, report numbers) and option errors.

References: the paper's own numbers (typed below from its Section VI and Fig. 5), the default run's
experiment.json (benchmarks/results/paper_experiment.json: 250 moves, seed 0, of which the fast
run's 24 moves are the first), and the fast run's own JSON for the numbers report.md prints."""

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from niasa_jax.studies import experiment
from niasa_jax.cli import main
from niasa_jax.cli.commands import paper as paper_cmd

ROOT = Path(__file__).resolve().parents[1]
# The paper (Section VI): "settling time reduced by 80.5 % to 87.4 %" over ±3 … ±100 nm; Fig. 5: the
# factory PID settles to ±3 nm 188 ms after the profile end (154 ms → 342 ms); 250 moves.
PAPER_TEXT = {"reduction_pct_min": 80.5, "reduction_pct_max": 87.4, "fig5_pid_settle_3nm_ms": 188.0,
              "fig5_profile_end_ms": 154.0, "fig5_settled_at_ms": 342.0, "moves": 250}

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
    # The reductions are those of the means in the same file, and each lies within its Monte Carlo
    # interval (3 paired standard errors of the 24 moves) of the 250-move benchmark run (same seed:
    # the 24 are its first moves; measured |difference| up to 1.4 SE, means up to 0.9 SE).
    bench = json.loads((ROOT / "benchmarks" / "results" / "paper_experiment.json").read_text())["experiment"]
    assert bench["seed"] == ex["seed"] and bench["moves"] == 250 and bench["config"] == ex["config"]
    for t in tols:
        c = ex["controllers"]
        assert ex["reduction_pct"][t] == pytest.approx(100 * (1 - c["niasa"][t]["mean_ms"] / c["pid"][t]["mean_ms"]), abs=1e-3)
        assert ex["reduction_pct_vs_pi_tau"][t] == pytest.approx(
            100 * (1 - c["niasa"][t]["mean_ms"] / c["pi_tau"][t]["mean_ms"]), abs=1e-3)
        se = ex["reduction_se_pct"][t]
        assert 0 < se < 5, (t, se)
        assert abs(ex["reduction_pct"][t] - bench["reduction_pct"][t]) <= 3 * se, (t, ex["reduction_pct"][t], se)
        assert abs(ex["reduction_pct_vs_pi_tau"][t] - bench["reduction_pct_vs_pi_tau"][t]) <= 3 * se, t
        for ctrl in experiment.CONTROLLERS:  # the means too, within 3 standard errors of the 24 moves
            m, b = ex["controllers"][ctrl][t], bench["controllers"][ctrl][t]
            assert abs(m["mean_ms"] - b["mean_ms"]) <= 3 * m["sem_ms"], (ctrl, t, m["mean_ms"], b["mean_ms"], m["sem_ms"])
    assert ex["config"]["controller"]["tau_d_s"] == 0.01
    assert ex["config"]["sim"]["tolerances_nm"] == [float(t) for t in experiment.FIG10_TOLERANCES_NM]


def test_report_numbers_are_the_json_and_the_papers(fast_run):
    """report.md's Fig. 10 table and its comparison lines print the run's JSON numbers, the paper's
    numbers as the paper gives them, and the inside/above verdict that those numbers imply."""
    _, out = fast_run
    text = (out / "report.md").read_text()
    ex = json.loads((out / "experiment.json").read_text())
    assert ex["paper"] == PAPER_TEXT == experiment.PAPER
    c, red = ex["controllers"], ex["reduction_pct"]
    fig10 = text[text.index("## Section VI"):text.index("**Against the paper.**")]
    rows = {m.group(1): m.group(0) for m in re.finditer(r"^\| (\d+) \| .*$", fig10, flags=re.M)}
    assert list(rows) == list(red)
    for t, row in rows.items():
        cells = [x.strip() for x in row.strip("|").split("|")]
        p, q, n = c["pid"][t], c["pi_tau"][t], c["niasa"][t]
        assert cells[1] == f"{p['mean_ms']:.1f} (±{p['sem_ms']:.1f}) ± {p['std_ms']:.1f}"
        assert cells[2] == f"{q['mean_ms']:.1f}"
        assert cells[3] == f"{n['mean_ms']:.1f} (±{n['sem_ms']:.1f}) ± {n['std_ms']:.1f}"
        assert cells[5] == f"**{red[t]:.1f} %** ± {ex['reduction_se_pct'][t]:.1f}"
        assert cells[6] == f"{ex['reduction_pct_vs_pi_tau'][t]:.1f} %"
    lo, hi = min(red.values()), max(red.values())
    verdict = lambda v: "inside" if 80.5 <= v <= 87.4 else ("above" if v > 87.4 else "below")  # noqa: E731
    assert (f"**{lo:.1f}–{hi:.1f} %** here, against **80.5–87.4 %** in the paper (lower end {verdict(lo)}, "
            f"upper end {verdict(hi)} the paper's range)") in text
    p3 = c["pid"]["3"]
    assert (f"mean **{p3['mean_ms']:.1f} ms** (standard error {p3['sem_ms']:.1f} ms, std {p3['std_ms']:.1f} ms, "
            f"median {p3['median_ms']:.1f} ms) against the **188 ms** of the paper's Fig. 5 example (154 ms → 342 ms)") in text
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
    """The delta-method SE against a paired bootstrap (400 resamples, whose own sampling error on a
    standard deviation is 1/sqrt(2 * 400) = 3.5 %): measured 0.8 % apart (seed 1; up to 5.9 % over
    seeds 1-8), bound 10 %, three bootstrap errors."""
    rng = np.random.default_rng(1)
    p = rng.lognormal(np.log(0.1), 0.8, 400)
    n = 0.2 * p * rng.lognormal(0, 0.3, 400)
    se = experiment.reduction_se_pct(p, n)
    boot = []
    for _ in range(400):
        i = rng.integers(0, 400, 400)
        boot.append(100 * (1 - n[i].mean() / p[i].mean()))
    assert se == pytest.approx(np.std(boot), rel=0.1)
