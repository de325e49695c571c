"""``niasa validate`` (identification/validate.py): replays against the simulator's own trace, an
independent integration (tests/independent_sim.py, RK4 with 32 substeps and its own Dahl law), the
independent simulator's closed loop, and EMPS (slow)."""

from __future__ import annotations

import json

import numpy as np
import pytest

import figcheck
import independent_sim as S
import niasa_jax as nj
from niasa_jax import io_utils
from identification.mcap import StageLog, load_log, write_log
from identification.validate import ControllerSpec, Start, moves, published_plant, replay, settle_index, settling_times, validate
from niasa_jax.cli import main as cli_main
from niasa_jax.config.plant import Plant

TRUTH = S.Truth(sigma=6.3e6, f_c=0.71, mass=1.8, substeps=32)
PID_GAINS = {"kp_N_per_m": TRUTH.kp, "kd_Ns_per_m": TRUTH.kd, "ki_N_per_m_s": TRUTH.ki}


def _truth_plant(tr=TRUTH):
    return Plant(source="truth", model="dahl", friction={"sigma_N_per_m": tr.sigma, "f_c_N": tr.f_c}, mass_kg=tr.mass,
                 viscous_Ns_per_m=tr.viscous)


@pytest.fixture(scope="module")
def independent_log(tmp_path_factory):
    """Three settle-and-dwell moves of the independent simulator (Dahl truth, ZOH force, 61 pm encoder)."""
    res = S.simulate(TRUTH, S.settle_and_dwell(np.random.default_rng(5), n_moves=3), 5)
    path = tmp_path_factory.mktemp("ind") / "ind.mcap"
    write_log(path, res["t"], res["position"], res["force"], res["command"], metadata=res["metadata"])
    return str(path), res


@pytest.mark.parametrize("controller", ["pid", "niasa"])
def test_closed_loop_replay_with_the_true_model_equals_the_simulators_trace(controller):
    """The project's own trial (niasa_jax.trace, no feedforward) replayed from its command through
    the same plant and controller, from the trial's start."""
    study = nj.Study(feedforward={"enabled": False}, sim={"record_s": 0.4}, friction={"initial_force_fraction": 0.3})
    tr = nj.trace(study, indices=[2], seed=4, controllers=controller).data[controller]
    q = study.stage.encoder_resolution_m
    log = StageLog(path="trace", t=tr["t"][0], t0_ns=0, position=tr["measurement"][0], force=tr["force"][0],
                   command=tr["reference"][0], metadata={"stage": {"encoder_resolution_m": str(q)}},
                   segments=((0, tr["t"].shape[1]),), gaps=(), sample_rate_hz=study.sim.servo_rate_hz, recovered=None)
    plant = Plant(source="trace", model="dahl", friction={"sigma_N_per_m": float(tr["sigma"][0]), "f_c_N": float(tr["f_c"][0])},
                  mass_kg=float(tr["mass"][0]), viscous_Ns_per_m=0.0)
    c = study.controller
    gains = ({"kp_N_per_m": c.kp_N_per_m, "kd_Ns_per_m": c.kd_Ns_per_m, "ki_N_per_m_s": study.resolved_ki_N_per_m_s}
             if controller == "pid" else
             {"kp_N_per_m": c.kp_N_per_m, "kd_Ns_per_m": c.kd_Ns_per_m, "tau_d_s": c.tau_d_s,
              "sigma_hat_N_per_m": c.sigma_hat_N_per_m, "f_c_hat_N": c.f_c_hat_N})
    ctrl = ControllerSpec(controller, gains, force_limit_N=study.stage.force_limit_N, play_half_width_m=c.play_half_width_m)
    # the trial's start (make_trial: friction and integral at F0, the model at 0.3 F_C_hat, branch -direction)
    f0 = float(tr["friction_force"][0, 0])
    start = Start(offset_m=float(tr["position"][0, 0] - log.position[0]), friction_N=f0, integral_N=f0,
                  model_force_N=0.3 * c.f_c_hat_N, direction=-float(tr["direction"][0]))
    rep = replay(log, plant, ctrl, substeps=study.sim.substeps, start=start)
    # Not bit for bit: two XLA programs round differently (fused multiply-adds), and in the dwell the
    # loop turns a 1e-9 m/s difference into an encoder count flipping a few samples earlier or later.
    d = (rep.position - log.position) / q
    assert np.max(np.abs(d)) <= 1 and np.mean(d != 0) < 0.05 and np.sqrt(np.mean(d**2)) < 0.3
    assert np.linalg.norm(rep.force - log.force) / np.linalg.norm(log.force) < 1e-4
    v_true = tr["velocity"][0]
    assert np.max(np.abs(rep.velocity - v_true)) < 1e-5 * np.max(np.abs(v_true))
    if controller == "pid":
        # from the default start (at rest on the first reading, friction from the first force) only
        # the sub-count start offset separates them.  (NIASA's gain depends on its nominal model's
        # unlogged initial force and branch: with the default start this trial is ~8 counts RMS off.)
        rep = replay(log, plant, ctrl, substeps=study.sim.substeps)
        d = (rep.position - log.position) / q
        assert np.sqrt(np.mean(d**2)) < 2 and np.max(np.abs(d)) <= 3


def test_open_loop_replay_agrees_with_an_independent_integration(independent_log):
    """The logged force of the independent simulator (RK4, 32 substeps, its own Dahl law) into our
    plant (Verlet + the exact Dahl update) from the same start: the whole 1.4 s log, three moves and
    dwells, in open loop, within one encoder count (Verlet's error is second order: 8 substeps give
    ~10 counts here, 32 give 1)."""
    path, res = independent_log
    log = load_log(path)
    rep = replay(log, _truth_plant(), open_loop=True, substeps=32,
                 start=Start(offset_m=res["true_position"][0] - log.position[0], friction_N=0.0))
    err = (rep.position - res["position"]) / TRUTH.encoder
    assert np.max(np.abs(err)) <= 1.0 + 1e-6 and np.sqrt(np.mean(err**2)) < 0.8
    v = res["velocity"]
    assert np.max(np.abs(rep.velocity - v)) < 1e-6 * np.max(np.abs(v))


def test_closed_loop_true_parameters_within_two_counts(independent_log):
    """Issue 11 target on the independent simulator: its truth and its PID reproduce its log within
    2 encoder counts RMS, settling times per move agree."""
    path, _ = independent_log
    doc, _ = validate(load_log(path), _truth_plant(), ControllerSpec("pid", PID_GAINS))
    assert doc["mode"] == "closed_loop"
    assert doc["errors"]["position_rms_counts"] < 2.0
    assert doc["errors"]["force_rel"] < 0.01
    s = doc["settling"]["summary"]["20"]
    assert s["moves"] == 3 and s["settled_both"] >= 2
    assert abs(s["mean_rel_diff"]) < 0.02


def test_moves_and_settling_against_a_hand_made_record():
    cmd = np.array([0, 0, 1, 2, 3, 3, 3, 3, 3, 3, 2, 1, 1, 1, 1], float) * 1e-6
    assert moves(cmd) == [(1, 4, 9), (9, 11, 15)]  # (last rest sample, first at the final value, next move)
    err = np.array([5, 3, 1, 0.5, 2, 0.2, 0.1])
    assert settle_index(err, 1.0) == 5 and settle_index(err, 10.0) == 0 and settle_index(np.r_[err, 3.0], 1.0) is None
    logged = cmd.copy()
    logged[5:7] += 50e-9  # out of a 20 nm band for two samples after the first move's end
    st = settling_times(cmd, logged, cmd, 1e-3, tolerances_nm=(20, 100), min_dwell_samples=2)
    m = st["moves"][0]
    assert m["20"] == {"logged_ms": 3.0, "simulated_ms": 0.0} and m["100"]["logged_ms"] == 0.0
    assert st["summary"]["20"]["mean_logged_ms"] == 1.5 and st["summary"]["20"]["mean_simulated_ms"] == 0.0


def test_published_plant_from_metadata_and_its_errors():
    meta = {"stage": {"published_M_kg": "95.1", "published_Fv_Ns_per_m": "203.5", "published_Fc_N": "20.39",
                      "published_offset_N": "-3.16"}}
    p = published_plant(meta, "x.mcap", 5e-8)
    assert p.mass_kg == 95.1 and p.viscous_Ns_per_m == 203.5 and p.offset_N == -3.16
    assert p.friction["sigma_N_per_m"] == pytest.approx(20.39 / 5e-8)
    with pytest.raises(nj.NiasaError, match="stage.published_Fc_N"):
        published_plant({"stage": {k: v for k, v in meta["stage"].items() if k != "published_Fc_N"}}, "x.mcap", 5e-8)


def _one_line_error(capsys, argv, *needles):
    assert cli_main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    for n in needles:
        assert n in err, err
    return err


def test_validate_cli_errors_are_one_line(tmp_path, capsys, independent_log):
    path, _ = independent_log
    nom = tmp_path / "nominal.json"
    nom.write_text(json.dumps({"parameters": {"sigma": {"value": 6e6}, "f_c": {"value": 0.7}, "mass": {"value": "heavy"}}}))
    _one_line_error(capsys, ["validate", path, "--nominal", str(nom), "--open-loop", "--out", str(tmp_path / "o")],
                    str(nom), "parameters.mass.value")
    nom.write_text(json.dumps({"parameters": {"sigma": {"value": 6.3e6}, "f_c": {"value": 0.71}, "mass": {"value": 1.8}}}))
    _one_line_error(capsys, ["validate", path, "--nominal", str(nom), "--out", str(tmp_path / "o")], "--controller")
    bad = tmp_path / "c.toml"
    bad.write_text('[controller]\nkind = "pid"\nkp_N_per_m = 1e5\nkd_Ns_per_m = 10\n')
    _one_line_error(capsys, ["validate", path, "--nominal", str(nom), "--controller", str(bad), "--out", str(tmp_path / "o")],
                    str(bad), "controller.ki_N_per_m_s")
    bad.write_text('[controller]\nkind = "pdq"\n')
    _one_line_error(capsys, ["validate", path, "--nominal", str(nom), "--controller", str(bad)], "controller.kind")
    _one_line_error(capsys, ["validate", path, "--nominal", str(nom), "--open-loop", "--compare", "published",
                             "--out", str(tmp_path / "o")], "published_M_kg")


def test_validate_cli_open_loop_writes_json_and_figure(tmp_path, capsys, independent_log, monkeypatch):
    path, res = independent_log
    figs = figcheck.capture(monkeypatch, io_utils)
    nom = tmp_path / "truth.json"  # the identify --models layout (nominal.friction / nominal.stage)
    nom.write_text(json.dumps({"nominal": {"usable": True, "friction": {"model": "dahl", "params": {"sigma_N_per_m": 6.3e6, "f_c_N": 0.71}},
                                           "stage": {"mass_kg": 1.8, "viscous_Ns_per_m": 0.0}}}))
    assert cli_main(["validate", path, "--nominal", str(nom), "--open-loop", "--out", str(tmp_path / "o")]) == 0
    doc = json.loads((tmp_path / "o" / "validate.json").read_text())
    assert doc["mode"] == "open_loop" and doc["errors"]["force_rel"] is None
    assert set(doc["errors"]) >= {"position_rel", "velocity_rel", "force_rel", "position_rms_counts"}
    # the figure plots the logged position (the independent simulator's encoder samples) and the
    # replay, labelled with the JSON's errors; 9 x 9.5 in at 72 dpi
    pos = figcheck.lines(figs["validate.png"], 0)
    t_log, x_mm = pos["logged"]
    np.testing.assert_allclose(t_log, res["t"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(x_mm, 1e3 * res["position"], rtol=1e-15, atol=0)
    e = doc["errors"]
    (label,) = [k for k in pos if k != "logged" and not k.startswith("_")]
    assert f"position {100 * e['position_rel']:.3g} %, RMS {e['position_rms_counts']:.3g} counts" in label, label
    assert len(figs["validate.png"].axes) == 5
    assert figcheck.png_check(tmp_path / "o" / "validate.png") == (round(72 * 9.5), round(72 * 9))


@pytest.mark.slow
def test_emps_our_fit_no_worse_than_the_published_parameters(tmp_path, capsys):
    """Issue 11 target on real data: closed-loop replay of data/emps.mcap with the EMPS position loop;
    our identified plant against the published least-squares parameters, both in one command."""
    import identification

    nom = tmp_path / "emps.json"
    identification.identify(["data/emps.mcap"]).save(nom)
    assert cli_main(["validate", "data/emps.mcap", "--nominal", str(nom), "--controller", "data/emps-controller.toml",
                     "--compare", "published", "--out", str(tmp_path / "v"), "--no-plot"]) == 0
    doc = json.loads((tmp_path / "v" / "validate.json").read_text())
    ours, pub = doc["errors"], doc["compare"]["errors"]
    assert ours["force_rel"] <= pub["force_rel"] and ours["position_rel"] <= pub["position_rel"]
    assert ours["force_rel"] < 0.08  # the published inverse-model force error on this set is 4.08 %
