"""The batch engine: vmapped = per trial, chunk/device independence, NumPy reference, seeds."""

import json

import jax
import numpy as np
import pytest

import figcheck
from niasa_jax.plots import settling as mc_plots
from niasa_jax.config import load_config
from niasa_jax.errors import NiasaError
from niasa_jax.engine.batch import build_study, make_trial, reduction_pct, run_trials, sample_params, summarize, summarize_tolerance
from niasa_jax.engine.fleet import ALL_FIELDS, run_study
from niasa_jax.engine.reference_numpy import simulate_numpy
from niasa_jax.engine.simulate import simulate

FAST = {"sim": {"record_s": 0.4}}  # 3200 servo periods: enough for the 100 nm … 10 nm bands


def small_cfg(**extra):
    over = {"sim": dict(FAST["sim"])}
    for k, v in extra.items():
        over.setdefault(k, {}).update(v)
    return load_config(overrides=over)


TOL = np.array([3, 10, 100]) * 1e-9


@pytest.mark.parametrize("controller", ["pid", "niasa"])
def test_vmapped_batch_equals_per_trial_loop(controller):
    """Trial by trial through the same engine: identical bits; a trial ignores its neighbours."""
    cfg = small_cfg()
    study, dyn = build_study(cfg, controller)
    idx = np.arange(6)
    batch = run_trials(study, dyn, TOL, 7, idx)
    for i in idx:
        one = run_trials(study, dyn, TOL, 7, np.array([i]))
        for k in ("settle_index", "final_position", "peak_overshoot"):
            np.testing.assert_array_equal(one[k][0], batch[k][i])


@pytest.mark.parametrize("controller", ["pid", "niasa"])
def test_vmapped_batch_equals_unbatched_simulate_without_quantisation(controller):
    """Against the plain single-trial ``simulate`` (a scalar XLA program).

    With an ideal encoder the dynamics are contracting, so the last-bit rounding differences between
    a scalar and a vectorised program stay at rounding level.  (With a quantising encoder one such bit
    can flip one count, and the trajectories then differ by a fraction of a count; that case is
    covered bit for bit by the per-trial test above.)
    """
    cfg = small_cfg(stage={"encoder_resolution_m": 0.0})
    study, dyn = build_study(cfg, controller)
    idx = np.arange(6)
    batch = run_trials(study, dyn, TOL, 7, idx)
    config = study.sim_config()
    one = jax.jit(lambda i: simulate(config, make_trial(study, np.uint32(7), i, dyn)[0], TOL)[0])
    for i in idx:
        r = one(np.uint32(i))
        np.testing.assert_array_equal(np.asarray(r.settle_index), batch["settle_index"][i])
        assert abs(float(r.final_position) - batch["final_position"][i]) < 1e-15


def test_results_identical_for_any_chunk_size_and_device_count():
    cfg = small_cfg()
    study, dyn = build_study(cfg, "niasa")
    idx = np.arange(10)
    ref = run_trials(study, dyn, TOL, 3, idx, chunk_size=10)
    for chunk in (1, 3, 4):
        for devices in (None, jax.local_devices()[:1]):
            got = run_trials(study, dyn, TOL, 3, idx, chunk_size=chunk, devices=devices)
            for k in ("settle_index", "final_position", "final_error", "peak_overshoot", "reversals", "sigma"):
                np.testing.assert_array_equal(got[k], ref[k], err_msg=f"{k} chunk={chunk}")
    # a trial depends only on (seed, index): computing a subset gives the same numbers
    sub = run_trials(study, dyn, TOL, 3, np.array([7, 2]), chunk_size=2)
    np.testing.assert_array_equal(sub["final_position"], ref["final_position"][[7, 2]])


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_results_identical_for_any_block_width_and_unroll(precision):
    """The chunk size picks the vectorised block width (256 … 2048 trials, 4096 in float32,
    montecarlo.block_size); the width and the scan unroll must not change a bit of any trial.
    4096 trials of the 61 pm encoder study (where one flipped bit would show as a different count),
    0.2 s records; the float32 width 4096 needs 8192 trials on a device (compared on the first 4096:
    a trial depends only on its seed and index)."""
    from niasa_jax.engine.batch import block_size, max_block_for, padded_chunk_size

    runs = {}
    cases = ((1024, 2, 2), (4096, 2, 2), (4096, 4, 1)) + (((8192, 2, 1),) if precision == "float32" else ())
    for chunk, unroll, n_dev in cases:
        idx = np.arange(max(chunk, 4096))
        cfg = small_cfg(sim={"record_s": 0.2, "precision": precision, "unroll": unroll})
        study, dyn = build_study(cfg, "niasa")
        devices = jax.local_devices()[:n_dev]
        width = block_size(padded_chunk_size(chunk, len(idx), len(devices)) // len(devices), max_block_for(precision))
        got = run_trials(study, dyn, TOL, 11, idx, chunk_size=chunk, devices=devices)
        runs[(width, unroll)] = {k: v[:4096] for k, v in got.items()}
    widths = [256, 1024, 2048] + ([4096] if precision == "float32" else [])
    assert sorted(w for w, _ in runs) == widths, list(runs)  # (needs the 2 host devices of conftest)
    (ref_key, ref), *others = runs.items()
    for key, got in others:
        for k in ("settle_index", "final_position", "final_error", "peak_overshoot", "reversals"):
            np.testing.assert_array_equal(got[k], ref[k], err_msg=f"{k}: block/unroll {key} vs {ref_key}")


@pytest.mark.parametrize("controller", ["pid", "niasa"])
def test_computing_the_reading_and_force_once_changes_no_bit(controller):
    """``simulate.computed_once`` (``SimConfig.materialise``, on in the batch engine) only moves where
    XLA computes the encoder reading and the force: 512 trials of the 61 pm encoder study vectorised
    as in a chunk give the same bits with it and without it, and the two programs do differ."""
    import dataclasses

    import jax.numpy as jnp

    study, dyn = build_study(small_cfg(sim={"record_s": 0.2}), controller)
    idx = jnp.arange(512, dtype=jnp.uint32)
    tol = jnp.asarray(TOL)
    res, conditionals = {}, {}
    for on in (True, False):
        config = dataclasses.replace(study.sim_config(), materialise=on)
        # as in a chunk: the trial drawn inside the vmapped function from the study's numbers passed
        # as an argument, so the servo period (the conditional's predicate) is neither batched (a
        # select) nor a constant (folded away)
        fn = jax.jit(jax.vmap(lambda i, d: simulate(config, make_trial(study, np.uint32(5), i, d)[0], tol)[0],
                              in_axes=(0, None)))
        res[on] = fn(idx, dyn)
        conditionals[on] = fn.lower(idx, dyn).compile().as_text().count(" conditional(")
    assert conditionals[True] > 0 and conditionals[False] == 0, conditionals
    for k in res[True]._fields:
        np.testing.assert_array_equal(getattr(res[True], k), getattr(res[False], k), err_msg=k)
    assert np.asarray(res[True].settled).mean() > 0.5  # the bands were reached: the comparison covers settling


@pytest.mark.parametrize("controller", ["pid", "niasa"])
def test_jax_engine_matches_independent_numpy_implementation(controller):
    """Ideal encoder: the two implementations agree to rounding level, settling samples identical."""
    cfg = small_cfg(stage={"encoder_resolution_m": 0.0})
    study, dyn = build_study(cfg, controller)
    idx = np.arange(8)
    jx = run_trials(study, dyn, TOL, 11, idx)
    p, _ = sample_params(study, dyn, 11, idx)
    ref = simulate_numpy(p, TOL, study.n_steps, study.substeps, controller)
    np.testing.assert_allclose(jx["final_position"], ref["final_position"], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(jx["settle_index"], ref["settle_index"])


@pytest.mark.parametrize("controller", ["pid", "niasa"])
def test_jax_engine_matches_numpy_with_quantising_encoder(controller):
    """61 pm encoder: NumPy's and XLA's exp/sin differ in the last bit, which can flip one count, so the
    comparison is statistical: final positions within two counts, settling samples equal in at least
    95 % of the 48 (trial, band) pairs (measured 100 % for seeds 11-18 and both controllers; 99.0-100 %
    over 256 trials, tests/test_roofline_kernel.py) and a mean difference below 0.05 ms (measured 0)."""
    cfg = small_cfg()
    study, dyn = build_study(cfg, controller)
    idx = np.arange(16)
    jx = run_trials(study, dyn, TOL, 11, idx)
    p, _ = sample_params(study, dyn, 11, idx)
    ref = simulate_numpy(p, TOL, study.n_steps, study.substeps, controller)
    assert np.max(np.abs(jx["final_position"] - ref["final_position"])) < 2 * 61e-12
    same = np.mean(jx["settle_index"] == ref["settle_index"])
    assert same >= 0.95, same
    diff_ms = np.abs(jx["settle_index"] - ref["settle_index"]) / 8.0
    assert np.mean(diff_ms) < 0.05, np.mean(diff_ms)
    assert np.mean(jx["settle_index"] < study.n_steps) > 0.7  # most bands reached (measured 73-100 %)


def test_same_seed_same_numbers_other_seed_other_numbers():
    cfg = small_cfg()
    study, dyn = build_study(cfg, "pid")
    a = run_trials(study, dyn, TOL, 5, np.arange(4))
    b = run_trials(study, dyn, TOL, 5, np.arange(4))
    c = run_trials(study, dyn, TOL, 6, np.arange(4))
    np.testing.assert_array_equal(a["final_position"], b["final_position"])
    assert not np.array_equal(a["sigma"], c["sigma"])


def test_default_distribution_matches_the_paper_experiment():
    cfg = load_config()
    study, dyn = build_study(cfg, "niasa")
    _, info = sample_params(study, dyn, 0, np.arange(20000))
    s = info.sigma
    assert s.min() >= 4e6 and s.max() <= 16e6
    assert np.median(s) == pytest.approx(8e6, rel=0.02)  # log-uniform on [4, 16] N/µm: median 8
    assert np.mean(info.f_c) == pytest.approx(0.62, abs=0.002)
    assert set(np.unique(info.direction)) == {-1.0, 1.0}
    assert np.all((info.start >= 0) & (info.start <= 0.1))
    end = info.start + info.direction * 5e-3
    assert np.all((end >= -1e-12) & (end <= 0.1 + 1e-12))  # moves stay within the travel


def test_niasa_cuts_settling_time_against_pid_on_the_same_trials():
    cfg = load_config(overrides={"sim": {"record_s": 1.0}})
    res = run_study(cfg, ["pid", "niasa"], 64, 1, keep_trials=ALL_FIELDS)
    s = {c: summarize(res["per_trial"][c], res["tolerances_nm"]) for c in ("pid", "niasa")}
    red = reduction_pct(s["pid"], s["niasa"])
    for k, v in red.items():
        assert s["niasa"][k]["settled_fraction"] == 1.0
        assert v > 50.0, (k, v)  # measured 80-90 % with 2000 trials (README)


def test_summary_counts_unsettled_trials_without_averaging_them():
    st = np.array([0.010, 0.020, np.inf, 0.030])
    s = summarize_tolerance(st)
    assert s["mean_ms"] == pytest.approx(20.0)
    assert s["settled_fraction"] == 0.75 and s["unsettled"] == 1
    assert s["median_ms"] == pytest.approx(25.0)
    assert s["p95_ms"] is None  # the 95th percentile is an unsettled trial
    assert summarize_tolerance(np.array([np.inf, np.inf]))["mean_ms"] is None


@pytest.mark.parametrize("override, key", [
    ({"stage": {"mass_kg": -1.0}}, "stage.mass_kg"),
    ({"stage": {"mass_kg": {"dist": "uniform", "low": 0.0, "high": 2.0}}}, "stage.mass_kg"),
    ({"friction": {"sigma_N_per_m": 0.0}}, "friction.sigma_N_per_m"),
    ({"friction": {"f_c_N": -0.5}}, "friction.f_c_N"),
    ({"controller": {"tau_d_s": 0.0}}, "controller.tau_d_s"),
    ({"sim": {"servo_rate_hz": -8000.0}}, "sim.servo_rate_hz"),
    ({"sim": {"substeps": 1}}, "sim.substeps"),
    ({"friction": {"model": "coulomb"}}, "friction.model"),
    ({"friction": {"sigma_N_per_m": {"dist": "gamma", "k": 2}}}, "friction.sigma_N_per_m"),
    ({"stage": {"mas_kg": 1.8}}, "stage.mas_kg"),
])
def test_bad_config_names_the_parameter(override, key):
    with pytest.raises(NiasaError) as exc:
        load_config(overrides=override)
    assert key in str(exc.value)
    assert "\n" not in str(exc.value)


def test_substep_check_uses_the_pre_rolling_resonance():
    # σ up to 16 N/µm on 1.8 kg: sqrt(2σ/m) = 4216 rad/s; at 8 kHz one substep gives ωh = 0.53 > 0.5
    with pytest.raises(NiasaError, match="substeps >= 2"):
        load_config(overrides={"sim": {"substeps": 1}})
    load_config(overrides={"sim": {"substeps": 2}})


def test_toml_config_file(tmp_path):
    f = tmp_path / "study.toml"
    f.write_text('[friction]\nmodel = "maxwell_slip"\nsigma_N_per_m = {dist = "uniform", low = 5e6, high = 6e6}\n'
                 '[sim]\nrecord_s = 0.3\n')
    cfg = load_config(f)
    assert cfg["friction"]["model"] == "maxwell_slip" and cfg["sim"]["record_s"] == 0.3
    bad = tmp_path / "bad.toml"
    bad.write_text("[friction\n")
    with pytest.raises(NiasaError, match="bad.toml"):
        load_config(bad)
    json.dumps(cfg)


@pytest.mark.slow  # four engine compilations (cold: ~10 s each); tests/test_friction_loops.py checks the same plants against the laws
@pytest.mark.parametrize("model", ["dahl_shape", "maxwell_slip", "lugre", "none"])
def test_other_friction_models_run(model):
    """Each friction law through the study path with NIASA (the plant itself is held to a plain loop
    per law in tests/test_friction_loops.py).  With pre-rolling friction every trial settles into
    every band after the profile end (sample 1232) and ends within 1 nm (measured: samples 1232-1648,
    at most 0.33 nm).  Without friction NIASA's integral gain, sized for a pre-rolling stiffness that
    is not there, makes the loop ring: no trial settles even to ±100 nm in the record (measured)."""
    cfg = small_cfg(friction={"model": model, "shape": 1.5})
    study, dyn = build_study(cfg, "niasa")
    r = run_trials(study, dyn, TOL, 0, np.arange(4))
    k_end = int(np.ceil(0.154 * 8000 - 1e-9))
    if model == "none":
        assert np.all(r["settle_index"] == study.n_steps), r["settle_index"]
        assert np.all(np.isfinite(r["final_position"]))
    else:
        assert np.all((r["settle_index"] >= k_end) & (r["settle_index"] < study.n_steps)), r["settle_index"]
        assert np.all(np.diff(r["settle_index"], axis=1) <= 0)  # a wider band is reached no later
        assert np.all(np.abs(r["final_position"]) < 1e-9), r["final_position"]


def test_cli_json_schema_plots_and_clean_errors(tmp_path, capsys, monkeypatch):
    from niasa_jax.cli import main

    figs = figcheck.capture(monkeypatch, mc_plots)

    cfg = tmp_path / "short.toml"
    cfg.write_text("[sim]\nrecord_s = 0.4\n")
    out, plot, tr = tmp_path / "r.json", tmp_path / "fig10.png", tmp_path / "traces.png"
    rc = main(["montecarlo", "--trials", "16", "--seed", "3", "--config", str(cfg), "--tolerances-nm", "10,100",
               "--out", str(out), "--plot", str(plot), "--trace-plot", str(tr), "--traces", "2", "--quiet"])
    assert rc == 0
    r = json.loads(out.read_text())
    assert r["trials"] == 16 and r["seed"] == 3 and set(r["controllers"]) == {"pid", "niasa"}
    for c in ("pid", "niasa"):
        assert set(r["controllers"][c]) == {"10", "100"}
        assert {"mean_ms", "std_ms", "median_ms", "p95_ms", "settled_fraction"} <= set(r["controllers"][c]["10"])
    assert set(r["reduction_pct"]) == {"10", "100"}
    assert r["seconds"] > 0 and r["trial_steps_per_s"] > 0 and r["config"]["sim"]["record_s"] == 0.4
    # Fig. 10 plots the JSON's means (solid) and mean ± std (dashed) per controller and tolerance
    fig10 = figcheck.lines(figs["fig10.png"])
    for c in ("pid", "niasa"):
        x, mean = fig10[mc_plots.LABELS[c]]
        want = [r["controllers"][c][k]["mean_ms"] for k in ("10", "100")]
        np.testing.assert_array_equal(x, [10.0, 100.0])
        np.testing.assert_allclose(mean, want, rtol=1e-12)
        std = np.array([r["controllers"][c][k]["std_ms"] for k in ("10", "100")])
        dashed = [y for lab, (_, y) in fig10.items() if lab.startswith("_") and np.allclose(y, mean + std, rtol=1e-12)]
        assert dashed, c
    assert figcheck.png_check(plot) == (round(130 * 4.2), round(130 * 6.4))
    # the trace plot: one panel per traced trial, one error line per controller, ±10 nm band shown
    traces = figs["traces.png"]
    assert len(traces.axes) == 2 and all(len(ax.get_lines()) == 2 for ax in traces.axes)
    assert all(ax.get_ylim() == (-80.0, 80.0) for ax in traces.axes)
    assert figcheck.png_check(tr) == (round(120 * (1.9 * 2 + 0.6)), round(120 * 7.0))
    capsys.readouterr()

    before = out.read_bytes()
    bad = tmp_path / "bad.toml"
    bad.write_text("[stage]\nmass_kg = -1.8\n")
    rc = main(["montecarlo", "--trials", "16", "--config", str(bad), "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "stage.mass_kg" in err[0] and "Traceback" not in err[0]
    assert out.read_bytes() == before  # nothing already written is lost or half-written
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_measurement_noise_is_seeded_per_trial_and_changes_the_result():
    quiet = small_cfg()
    noisy = small_cfg(stage={"noise_std_m": 0.5e-9})
    s0, d0 = build_study(quiet, "niasa")
    s1, d1 = build_study(noisy, "niasa")
    assert s1.noise and not s0.noise
    idx = np.arange(6)
    a = run_trials(s1, d1, TOL, 4, idx)
    b = run_trials(s1, d1, TOL, 4, idx[::-1])  # same trials in another order: same noise per trial
    np.testing.assert_array_equal(a["final_error"], b["final_error"][::-1])
    q = run_trials(s0, d0, TOL, 4, idx)
    assert not np.array_equal(a["final_error"], q["final_error"])
    # 0.5 nm noise on the measurement: the final measured error is noise-sized, not the quiet one
    assert np.std(a["final_error"]) > 0.1e-9
