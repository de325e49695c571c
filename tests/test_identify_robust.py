"""``niasa identify`` on logs the identifier does not expect (issue 21 items 2 and 5): every
intermediate outside the physical range ends in a stated note, a parameter marked not identified
with its reason, or one line on stderr (exit 2) — never a traceback; and a 1 kHz log whose
pre-rolling resonance lies above the derivative cutoff is said to be rate-limited and fitted by
simulation error.  Logs from the independent simulator (tests/independent_sim.py)."""

from __future__ import annotations

import math
import os
import sys

import numpy as np
import pytest

import identification
import independent_sim as S
from identification.mcap import write_log

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
import identify_fuzz as F  # noqa: E402


def _write(path, res, command=True):
    write_log(path, res["t"], res["position"], res["force"], res["command"] if command else None, metadata=res["metadata"])
    return str(path)


@pytest.fixture(scope="module")
def small_log(tmp_path_factory):
    """8 settle-and-dwell moves, σ 6.3 N/µm, F_C 0.71 N, m 1.8 kg (8 kHz)."""
    truth = S.Truth(sigma=6.3e6, f_c=0.71, mass=1.8, substeps=32)
    res = S.simulate(truth, S.settle_and_dwell(np.random.default_rng(3), n_moves=8), 3)
    return _write(tmp_path_factory.mktemp("robust") / "small.mcap", res), truth


@pytest.fixture(scope="module")
def khz_log(tmp_path_factory):
    """Issue 21 item 5: the same truth at a 1 kHz servo, 24 moves (pre-rolling resonance
    √(2σ/m)/2π = 421 Hz, derivative cutoff 150 Hz)."""
    truth = S.Truth(sigma=6.3e6, f_c=0.71, mass=1.8, servo_rate=1000.0, substeps=32)
    res = S.simulate(truth, S.settle_and_dwell(np.random.default_rng([1, 7]), n_moves=24), 1)
    return _write(tmp_path_factory.mktemp("khz") / "khz.mcap", res), truth


def test_warm_start_from_a_fit_with_zero_mass_starts_from_the_guess_with_a_note(small_log):
    """Issue 21 (a): the drive search warm-starts from a neighbouring fit; one whose mass is not
    positive (a displacement-driven rig) raised 'math domain error' in from_params."""
    from identification.api import prepare_log
    from identification.fit import FitOptions, fit_logs
    from identification.mcap import load_log

    path, truth = small_log
    prep = prepare_log(load_log(path))
    bad = np.array([6.3e6, 0.71, 0.0, 0.0, 0.0])  # m = 0: log(0) in the old map
    (res,) = fit_logs([prep], FitOptions(starts=1), start_from=[bad])
    assert "warm_start" in res.notes and "mass = 0" in res.notes["warm_start"], res.notes
    # it started from the guess instead, and that fit is the log's: the truth within 1 %
    assert abs(res.params[0] / truth.sigma - 1) < 0.01 and abs(res.params[2] / truth.mass - 1) < 0.01, res.params
    (neg,) = fit_logs([prep], FitOptions(starts=1), start_from=[np.array([6.3e6, -0.71, 1.8, 0.0, 0.0])])
    assert "f_c = -0.71" in neg.notes["warm_start"]


def test_probe_outside_the_physical_range_marks_the_parameter_not_identified(small_log):
    """Issue 21 (b): a derivative-filter probe whose σ underflowed to 0 raised 'math domain error'
    in interval_u (math.log of the probe's ratio); now σ has no interval and says why."""
    from identification.api import prepare_log
    from identification.fit import FitOptions, fit_logs
    from identification.mcap import load_log
    from identification.report import analyse

    path, _ = small_log
    prep = prepare_log(load_log(path))
    opts = FitOptions(starts=1)
    (res,) = fit_logs([prep], opts)
    probe = res.params.copy()
    probe[0] = 0.0
    a = analyse(prep, res, opts, p_alt=[probe, res.params * 1.001])
    s = a["parameters"]["sigma"]
    assert s["identified"] is False and "approximation_probe" in s["failed_checks"], s
    assert "outside the physical range" in s["reason"] and s["ci95"] is None
    assert a["diagnostics"]["approximation_failed"] == {"sigma": [0.0, pytest.approx(res.params[0] * 1.001)]}
    assert a["parameters"]["f_c"]["identified"] is True  # the others keep their intervals


def test_fit_without_sigma_and_no_value_is_one_line(small_log, capsys):
    from niasa_jax.cli import main

    path, _ = small_log
    assert main(["identify", path, "--fit", "f_c,mass", "--out", os.devnull, "--no-plot", "--quiet"]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert err == ["niasa: error: --fit leaves sigma out without a value: fit it or fix it with --sigma"], err


def test_simulation_error_windows_are_sized_in_time_and_moves(khz_log, small_log):
    """Issue 21 (c): 64-sample windows on a 1 kHz log; now 8 ms (8 samples at 1 kHz, 64 at 8 kHz),
    halved while the moves hold fewer than 2 each; too few windows is a NiasaError naming why."""
    from identification.api import prepare_log
    from identification.mcap import load_log
    from identification.simfit import SimFitOptions, window_length
    from niasa_jax.errors import NiasaError

    prep = prepare_log(load_log(khz_log[0]))
    W, starts = window_length(prep, SimFitOptions())
    assert W == 8 and starts.size >= 2 * 24, (W, starts.size)
    prep8 = prepare_log(load_log(small_log[0]))
    assert window_length(prep8, SimFitOptions())[0] == 64
    short = prep._replace(traj=prep.traj._replace(weight=np.where(np.arange(prep.traj.weight.size) < 12, prep.traj.weight, 0.0)))
    with pytest.raises(NiasaError, match="too few windows for a simulation-error fit"):
        window_length(short, SimFitOptions())


def test_1khz_log_is_said_to_be_rate_limited(khz_log):
    """Issue 21 item 5: the inverse-dynamics fit of a 1 kHz log is biased (the pre-rolling
    resonance lies above the 150 Hz derivative cutoff); the reason says the rate limits it, not a
    friction other than Dahl's."""
    path, truth = khz_log
    res = identification.identify(path, method="inverse_dynamics", starts=1, approximation=False)
    rate = res.document["diagnostics"]["prerolling_resonance"]
    assert rate["above_cutoff"] and rate["derivative_cutoff_hz"] == pytest.approx(150.0)
    f_fit = math.sqrt(2 * res.parameters["sigma"]["value"] / res.parameters["mass"]["value"]) / (2 * math.pi)
    assert rate["prerolling_resonance_hz"] == pytest.approx(f_fit)
    s = res.parameters["sigma"]
    assert s["identified"] is False and "model_error" in s["failed_checks"], s
    assert "limits the inverse-dynamics fit" in s["reason"] and "a friction other than Dahl's" not in s["reason"], s["reason"]
    assert s["value"] < 0.5 * truth.sigma  # what the rate does to it (-78 %: benchmarks/identify_1khz.py)


@pytest.mark.slow  # ~1-4 min: the simulation-error fit of 400 windows
def test_1khz_log_fitted_by_simulation_error_meets_the_targets(khz_log):
    """Issue 21 target: a closed-loop Dahl log at a 1 kHz servo with >= 20 moves: σ within 3 %,
    F_C within 1 % (the default method, auto): the simulation-error fit converges (it stopped at
    its 30-iteration cap on every 1 kHz log while its windows' ridge was 1e-6 of the largest
    diagonal: identification.simfit._local_damping), passes the consistency checks against the
    inverse dynamics and its own fit check (its windows' misfit within the floor of quantisation
    and force noise) and its shape test.  The nominal is usable only where api.CERTIFY_SIMULATION_ERROR
    (False: a LuGre law on settle-and-dwell moves at 1 kHz passes both, F_C +18 %)."""
    from identification import api

    path, truth = khz_log
    res = identification.identify(path)
    assert res.entry["method"] == "simulation_error" and "auto" in res.entry["method_reason"]
    ps = res.parameters
    assert abs(ps["sigma"]["value"] / truth.sigma - 1) < 0.03, ps["sigma"]
    assert abs(ps["f_c"]["value"] / truth.f_c - 1) < 0.01, ps["f_c"]
    sim = res.entry["simulation_error"]
    assert sim["fit"]["converged"] and sim["fit"]["iterations"] < 30, sim["fit"]
    assert sim["fit"]["rms_counts"] < 1.0, sim["fit"]  # the encoder's own quantisation is 0.29 counts rms
    check = sim["fit_check"]
    # a noise-free log, but the stiff 1 kHz loop's force (k_D 850 N s/m on the 421 Hz pre-rolling
    # ringing) has fast content on most samples, which the model-free noise estimate takes for noise
    # (0.065 N: benchmarks/results/identify_1khz.json): the floor is ~250 counts, a pass without power
    assert check["passed"] and check["lower_bound"] < 0.1 * check["threshold"], check
    # the shape test: no material lean (the integrator's own lean is ~0.005 in i and lambda)
    assert sim["shape_test"]["passed"] and max(sim["shape_test"]["lean_over_material"]) < 0.5, sim["shape_test"]
    assert sim["gates"] == {"consistency": True, "converged": True, "fit_check": True, "shape_test": True, "sliding_level": True,
                            "certified": api.CERTIFY_SIMULATION_ERROR}, sim
    if api.CERTIFY_SIMULATION_ERROR:
        assert ps["sigma"]["identified"] and ps["f_c"]["identified"], (ps["sigma"], ps["f_c"])
        assert res.nominal["usable"], res.nominal
    else:
        assert not res.nominal["usable"] and "not certified" in res.nominal["reason"], res.nominal


@pytest.mark.slow  # ~1-4 min
def test_1khz_wrong_friction_law_is_refused_by_the_simulation_error_fit_check(tmp_path):
    """Issue 21: a Dahl shape i = 2 truth (not the model's i = 1) at a 1 kHz servo, 20 moves, 0.01 N
    force noise — its simulation-error fit converged and passed every other check at σ −16 % —
    is refused by the fit check: the windows' misfit exceeds the floor that quantisation and the
    force noise (estimated from the force alone) allow, σ and F_C not identified, nominal not usable."""
    kp = 1.8 * (2 * math.pi * 20.0) ** 2  # the fit-check benchmark's 1 kHz loop (20 Hz, zeta 0.6, Ti 0.1 s)
    truth = S.Truth(sigma=8e6, f_c=0.62, mass=1.8, servo_rate=1000.0, substeps=32, force_noise_std=0.01, shape=2.0,
                    kp=kp, kd=2 * 0.6 * math.sqrt(kp * 1.8), ki=kp / 0.1)
    res = S.simulate(truth, S.settle_and_dwell(np.random.default_rng([1, 7]), n_moves=20), 1)
    doc = identification.identify(_write(tmp_path / "shape2.mcap", res)).document
    check = doc["simulation_error"]["fit_check"]
    assert abs(check["force_noise_std_N"] / 0.01 - 1) < 0.2, check  # the model-free noise estimate
    assert not check["passed"] and check["lower_bound"] > check["threshold"], check
    for name in ("sigma", "f_c"):
        p = doc["parameters"][name]
        assert not p["identified"] and "model does not explain the log" in p["reason"], p
        assert "simulation_error.fit_check" in p["failed_checks"], p
    assert not doc["nominal"]["usable"]


@pytest.mark.slow  # ~1-4 min
def test_1khz_maxwell_slip_is_refused_by_the_shape_test(tmp_path):
    """Issue 21: a Maxwell-slip truth (8 elements, Masing's rule: every reversal starts at its full
    stiffness) at a 1 kHz servo, 20 settle-and-dwell moves, 0.01 N force noise — on reversals from
    sliding it is Dahl's law at half its sigma, which passes the simulation-error fit check — is
    refused by the shape test, whose reversal-stiffness direction leans to Masing's rule (lambda
    near 1; measured 1.08 +- 0.11 on the fit-check benchmark's log)."""
    kp = 1.8 * (2 * math.pi * 20.0) ** 2
    truth = S.Truth(sigma=8e6, f_c=0.62, mass=1.8, servo_rate=1000.0, substeps=32, force_noise_std=0.01, friction="maxwell_slip",
                    kp=kp, kd=2 * 0.6 * math.sqrt(kp * 1.8), ki=kp / 0.1)
    res = S.simulate(truth, S.settle_and_dwell(np.random.default_rng([1, 7]), n_moves=20), 1)
    doc = identification.identify(_write(tmp_path / "maxwell.mcap", res)).document
    st = doc["simulation_error"]["shape_test"]
    assert not st["passed"] and st["p_value"] < st["alpha"], st
    k = st["directions"].index("reversal_stiffness")
    assert 0.5 < st["estimate"][k] < 1.5 and int(np.argmax(st["lean_over_material"])) == k, st
    for name in ("sigma", "f_c"):
        p = doc["parameters"][name]
        assert not p["identified"] and "shape test" in p["reason"] and "Maxwell-slip" in p["reason"], p
    assert not doc["nominal"]["usable"]


# the fuzz benchmark's extremes (benchmarks/identify_fuzz.py): each must exit 0, or 2 with one line
EXTREMES = [
    # 20 kHz, 1 pm encoder, 1 mN friction, 2 moves, no command
    dict(rate_hz=20000.0, encoder_m=1e-12, force_scale=1.6e-3, mass_factor=1.0, sigma_factor=1.0, schedule="few", moves=2,
         force_timing="zoh", noise_rel=0.01, command=False, seed=11, samples=2048),
    # 500 Hz, 10 um encoder, 60 kN friction on a light (displacement-driven) stage, back-to-back small moves, sampled force
    dict(rate_hz=500.0, encoder_m=1e-5, force_scale=1e5, mass_factor=2e-3, sigma_factor=0.3, schedule="random", moves=20,
         force_timing="sampled", noise_rel=0.05, command=False, seed=12, samples=2048),
    # 8 kHz, long sliding moves in one direction only (no reversal)
    dict(rate_hz=8000.0, encoder_m=61e-12, force_scale=1.0, mass_factor=1.0, sigma_factor=1.0, schedule="sliding_only", moves=8,
         force_timing="zoh", noise_rel=0.0, command=True, seed=13, samples=2048),
]


# the first in the default suite; the others (~30-60 s each on an idle 2-core machine) slow
@pytest.mark.parametrize("case", [pytest.param(c, id=i, marks=() if k == 0 else pytest.mark.slow)
                                  for k, (c, i) in enumerate(zip(EXTREMES, ["20kHz-1pm-1mN-few", "500Hz-10um-1e5N-light", "sliding-only"]))])
def test_extreme_logs_exit_0_or_one_line(case, tmp_path):
    r = F.run_case({"index": 0, **case}, str(tmp_path))
    assert r["traceback"] is None, r["traceback"]
    assert r["rc"] in (0, 2), r
    if r["rc"] == 2:
        assert len(r["error_lines"]) == 1, r["error_lines"]


def test_fuzz_rerun_selection_and_merge():
    """``--only``: the selection's two forms, and ``--merge`` keeping a case's later-run row (the
    first run's rows have no ``run_at``) with the seconds and rerun entries of both files."""
    rows = [{"index": 0, "nominal_reason": "sigma not identified (simulation error: the fit stopped …)"},
            {"index": 1, "nominal_reason": "converged, sigma and f_c identified"},
            {"index": 2, "method": "simulation_error", "nominal_reason": "converged, sigma and f_c identified"},
            {"index": 3, "method": "inverse_dynamics", "nominal_reason": "sigma not identified (simulation error: x)"}]
    assert F.select("simulation-error", rows) == [0, 2]
    assert F.select("5,1-3", rows) == [5, 1, 2, 3]
    with pytest.raises(SystemExit, match="--only 'a-b'"):
        F.select("a-b", rows)
    base = {"rows": [{"index": i, "rc": 0, "traceback": None, "error_lines": [], "error": None, "tag": "old"} for i in range(3)],
            "seconds": 100.0}
    new = {"rows": [{"index": 1, "rc": 2, "traceback": None, "error_lines": ["niasa: error: x"], "error": "niasa: error: x",
                     "tag": "new", "run_at": "2026-12-23T23:00:00Z", "code_commit": "abc"}],
           "seconds": 0.0, "reruns": [{"commit": "abc", "file": "r.json", "indices": [1], "seconds": 7.0}]}
    for order in ([("b", base), ("n", new)], [("n", new), ("b", base)]):
        m = F.merge_docs(order)
        assert [r["tag"] for r in m["rows"]] == ["old", "new", "old"]
        assert m["seconds"] == 100.0 and m["reruns"] == new["reruns"]
        assert (m["summary"]["exit_0"], m["summary"]["exit_2"], m["summary"]["exit_2_not_one_line"]) == (2, 1, 0)
    # a rerun row (here a traceback) that a run on a later commit replaced stays on record
    tb = {"rows": [{**new["rows"][0], "rc": None, "traceback": "Traceback ...\nValueError: x\n", "run_at": "2026-12-23T22:00:00Z",
                    "code_commit": "old"}], "seconds": 0.0}
    for order in ([("t", tb), ("n", new)], [("n", new), ("t", tb)]):
        m = F.merge_docs(order)
        assert m["rows"][0]["code_commit"] == "abc"
        assert m["replaced"] == [{"index": 1, "code_commit": "old", "rc": None, "usable": None, "sigma_rel_error": None,
                                  "f_c_rel_error": None, "mass_rel_error": None, "traceback": "ValueError: x"}]
    assert F.merge_docs([("m", m)])["replaced"] == m["replaced"]


# seed-0 cases of the fuzz benchmark that its rerun on the certifying simulation-error code found wrong
# (benchmarks/identify_fuzz.py --only simulation-error): 85, 13.6 kHz, a 0.4 g stage, 3 moves, sampled
# force: the simulation-error fit ran sigma to inf, the shape test's directions NaN, a traceback
# (LinAlgError: Eigenvalues did not converge in simfit.shape_test); 197, 1.2 kHz, sliding moves only:
# the fit drove sigma to 0, its interval [0, 0] passed as narrow and the nominal was usable with
# sigma -100 %, F_C -35 % of the truth
@pytest.mark.slow  # ~30-200 s each: the simulation-error fit
@pytest.mark.parametrize("index", [85, 197])
def test_fuzz_cases_the_simulation_error_rerun_found(index, tmp_path):
    """No traceback, and a usable nominal only within σ ±3 %, F_C ±1 % of the simulator's truth."""
    rng = np.random.default_rng(0)
    case = [F.draw(rng, i) for i in range(index + 1)][index]
    r = F.run_case(case, str(tmp_path))
    assert r["traceback"] is None, r["traceback"]
    assert r["rc"] == 0, r
    assert not r["usable"] or (abs(r["sigma_rel_error"]) <= 0.03 and abs(r["f_c_rel_error"]) <= 0.01), r


@pytest.mark.slow
def test_fuzz_handful_never_tracebacks(tmp_path):
    """Eight seeded draws of the fuzz benchmark (the full run: benchmarks/identify_fuzz.py)."""
    rng = np.random.default_rng(2021)
    for i in range(8):
        case = F.draw(rng, i)
        case["samples"] = 2048
        r = F.run_case(case, str(tmp_path))
        assert r["traceback"] is None, (case, r["traceback"])
        assert r["rc"] == 0 or (r["rc"] == 2 and len(r["error_lines"]) == 1), (case, r)


@pytest.mark.slow  # ~20-60 s: every start of the fit runs to its iteration limit on the flat directions
def test_a_stage_that_never_moves_is_a_result_not_a_traceback(tmp_path, capsys):
    """Zero-variance regressors: the encoder never changes (velocity and acceleration all zero),
    the force is noise.  A result (exit 0) in which σ and F_C are not identified, with reasons."""
    import json

    from niasa_jax.cli import main

    n = 4096
    t = np.arange(n) / 8000.0
    path = str(tmp_path / "still.mcap")
    write_log(path, t, np.full(n, 0.05), np.random.default_rng(0).normal(0.0, 0.01, n), None,
              metadata={"stage": {"encoder_resolution_m": "1e-9"}})
    out = tmp_path / "still.json"
    assert main(["identify", path, "--out", str(out), "--no-plot", "--quiet"]) == 0
    doc = json.loads(out.read_text())
    assert doc["nominal"]["usable"] is False
    for name in ("sigma", "f_c"):
        assert doc["parameters"][name]["identified"] is False and doc["parameters"][name]["reason"], doc["parameters"][name]


def test_a_simulation_error_fit_that_contradicts_the_resolved_mass_is_not_a_nominal():
    """The consistency gate of method auto (identification.api._simulation_inconsistency), on the
    numbers of the 2 kHz false minimum (m 3.83 kg, b < 0, sigma +140 %) and of a good 1 kHz fit."""
    from identification.api import _simulation_inconsistency

    inv = {"mass": {"value": 1.8003, "ci95": [1.7983, 1.8022], "identified": True}}
    false_min = {"mass": {"value": 3.8274, "ci95": [2.797, 5.238]}, "viscous": {"value": -1208.5, "ci95": [-2224.0, -193.6]}}
    why = _simulation_inconsistency(inv, false_min)
    assert why is not None and "3.827 kg" in why and "1.8 kg" in why
    good = {"mass": {"value": 1.8058, "ci95": [1.790, 1.822]}, "viscous": {"value": 0.4, "ci95": [-3.0, 3.8]}}
    assert _simulation_inconsistency(inv, good) is None
    # a damper that feeds energy in, beyond its interval, is refused even with the right mass
    pumping = {"mass": {"value": 1.801, "ci95": [1.79, 1.81]}, "viscous": {"value": -50.0, "ci95": [-80.0, -20.0]}}
    assert "negative beyond its interval" in _simulation_inconsistency(inv, pumping)
    # a fixed or unidentified inverse-dynamics mass is no reference
    assert _simulation_inconsistency({"mass": dict(inv["mass"], identified=False)}, {"mass": false_min["mass"]}) is None
