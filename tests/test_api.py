"""The public Python API (issue 14, item 1): the typed Study, montecarlo(), trace(), and the CLI as a
thin layer over them (identical JSON for the same study and seed)."""

import dataclasses
import json
import pydoc

import numpy as np
import pytest

import niasa_jax as nj
from niasa_jax.cli import main as cli_main
from niasa_jax.config import DEFAULTS
from niasa_jax.config import load_config
from niasa_jax.errors import NiasaError
from niasa_jax.engine.fleet import ALL_FIELDS, run_study

TIMING = {"seconds", "compile_seconds", "run_seconds", "trial_steps_per_s"}
BAD = [  # the config errors of tests/test_montecarlo.py
    {"stage": {"mass_kg": -1.0}}, {"stage": {"mass_kg": {"dist": "uniform", "low": 0.0, "high": 2.0}}},
    {"friction": {"sigma_N_per_m": 0.0}}, {"controller": {"tau_d_s": 0.0}}, {"sim": {"substeps": 1}},
    {"friction": {"model": "coulomb"}}, {"friction": {"sigma_N_per_m": {"dist": "gamma", "k": 2}}},
    {"stage": {"mas_kg": 1.8}}, {"sim": {"tolerances_nm": []}}, {"move": {"duration_s": 2.0}},
    {"feedforward": {"enabled": 1}}, {"simulation": {}},
]


def short(**sim):
    return nj.Study(sim={"record_s": 0.2, **sim})


def test_study_is_the_config_typed_frozen_and_validated_with_the_same_messages(tmp_path):
    s = nj.Study()
    assert s.to_dict() == load_config() and nj.Study.from_dict({}) == s and hash(s) == hash(nj.Study())
    f = tmp_path / "s.toml"
    f.write_text('[friction]\nmodel = "maxwell_slip"\nsigma_N_per_m = {dist = "uniform", low = 5e6, high = 6e6}\n'
                 "[sim]\nrecord_s = 0.3\ntolerances_nm = [3, 10]\n")
    t = nj.Study.from_toml(f)
    assert t.to_dict() == load_config(f) and t.friction.sigma_N_per_m == nj.Uniform(5e6, 6e6)
    assert t.sim.tolerances_nm == (3, 10) and t.tolerances_nm == [3.0, 10.0]
    with pytest.raises(dataclasses.FrozenInstanceError):
        t.sim = None
    with pytest.raises(dataclasses.FrozenInstanceError):
        t.sim.record_s = 1.0
    for bad in BAD:
        with pytest.raises(NiasaError) as want:
            load_config(overrides=bad)
        with pytest.raises(NiasaError) as got:
            nj.Study.from_dict(bad)
        assert str(got.value) == str(want.value), bad
    for text in ("[stage]\nmass_kg = -1.8\n", "[stage]\nmas_kg = 1.8\n", "[stage\n"):
        bad_file = tmp_path / "bad.toml"
        bad_file.write_text(text)
        with pytest.raises(NiasaError) as want:
            load_config(bad_file)
        with pytest.raises(NiasaError) as got:
            nj.Study.from_toml(bad_file)
        assert str(got.value) == str(want.value)
    # keyword arguments, section objects, replace (validated too)
    u = nj.Study(controller={"tau_d_s": 0.004}, friction=nj.FrictionSection(model="lugre"))
    assert u.controller.tau_d_s == 0.004 and u.controller.kp_N_per_m == DEFAULTS["controller"]["kp_N_per_m"]
    assert u.friction.model == "lugre" and u.replace(friction={"model": "dahl"}).friction.model == "dahl"
    assert s.replace(stage=s.stage.replace(mass_kg=nj.Normal(1.8, 0.05))).to_dict()["stage"]["mass_kg"] == \
        {"dist": "normal", "mean": 1.8, "std": 0.05}
    with pytest.raises(NiasaError, match="controller.tau_d_s"):
        s.replace(controller={"tau_d_s": -1.0})
    with pytest.raises(NiasaError, match="sim.substeps"):
        nj.Study(sim=nj.SimSection(substeps=1))


def test_every_config_key_is_a_typed_field_of_the_study():
    """One place to add a key: the sections are generated from config.DEFAULTS."""
    s = nj.Study()
    for section, keys in DEFAULTS.items():
        sec = getattr(s, section)
        assert [f.name for f in dataclasses.fields(sec)] == list(keys)
        for key in keys:
            assert key in (type(sec).__doc__ or "")


def test_cli_and_api_give_identical_json(tmp_path):
    cfg = tmp_path / "short.toml"
    cfg.write_text("[sim]\nrecord_s = 0.2\n")
    out = tmp_path / "cli.json"
    assert cli_main(["montecarlo", "--trials", "64", "--seed", "3", "--controller", "all", "--config", str(cfg),
                     "--quiet", "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    api = nj.montecarlo(nj.Study.from_toml(cfg), trials=64, seed=3, controllers="all")
    mine = json.loads(json.dumps(api.to_json()))
    assert {k: v for k, v in doc.items() if k not in TIMING} == {k: v for k, v in mine.items() if k not in TIMING}
    assert set(doc) >= {"reduction_pct", "reduction_ci95_pct", "reduction_pct_vs_pi_tau", "reduction_ci95_pct_vs_pi_tau",
                        "ci_method", "compile_seconds", "run_seconds"}
    assert api.summary == doc["controllers"] and api.reduction_pct == doc["reduction_pct"]
    assert all(set(b) == {"mean_ms", "std_ms", "mean_se_ms", "median_ms", "p95_ms", "settled_fraction", "unsettled"}
               for per in doc["controllers"].values() for b in per.values())
    # the per-trial arrays are those of the in-memory engine path
    ref = run_study(load_config(cfg), ["pid", "pi_tau", "niasa"], 64, 3, keep_trials=ALL_FIELDS)["per_trial"]
    for c in ("pid", "pi_tau", "niasa"):
        np.testing.assert_array_equal(api.settle_time_s[c], ref[c]["settle_time"])
        np.testing.assert_array_equal(api.settle_index[c], ref[c]["settle_index"])
    assert nj.montecarlo(nj.Study.from_toml(cfg), 64, 3, keep_trials=False).settle_time_s is None


def test_until_ci_stops_at_the_first_chunk_below_the_target_and_equals_the_fixed_study():
    s = nj.Study(sim={"chunk_size": 512})  # the paper's study in chunks of 1024 trials (the programs of docs/api.md)
    widths = []
    for n in (1024, 2048):
        r = nj.montecarlo(s, n, 5, keep_trials=False)
        widths.append(max((v[1] - v[0]) / 2 for v in r.reduction_ci95_pct.values()))
    assert widths[0] > widths[1]  # so a target between them must stop the run after exactly two chunks
    target = (widths[0] + widths[1]) / 2
    u = nj.montecarlo(s, 8192, 5, until_ci=target, keep_trials=False)
    assert u.trials == 2048 and u.info["until_ci"]["reached"]
    assert u.info["until_ci"]["max_half_width_pct"] == pytest.approx(widths[1], rel=1e-12)
    assert u.summary == r.summary and u.reductions == r.reductions
    assert u.to_json()["trials"] == 2048
    capped = nj.montecarlo(s, 1500, 5, until_ci=1e-6, keep_trials=False)
    assert capped.trials == 1500 and not capped.info["until_ci"]["reached"]
    with pytest.raises(NiasaError, match="reduction"):
        nj.montecarlo(s, 100, 5, controllers="pid", until_ci=1.0)


def test_api_argument_errors_are_one_line_niasa_errors():
    for kwargs, what in ((dict(trials=0), "trials"), (dict(trials=2.5), "trials"), (dict(seed="1"), "seed"),
                         (dict(controllers="bogus"), "controllers"), (dict(controllers=("pid", "pid")), "controllers"),
                         (dict(until_ci=-1.0), "until_ci"), (dict(study={"sim": {}}), "Study")):
        with pytest.raises(NiasaError, match=what) as exc:
            nj.montecarlo(**{"study": short(), **kwargs})
        assert "\n" not in str(exc.value)


def test_trace_gives_full_traces_of_the_montecarlo_trials():
    s = nj.Study()
    tr = nj.trace(s, [0, 3], seed=1, controllers="niasa")  # the traced program of docs/api.md (seed 1, two trials)
    n = s.n_steps
    for c in ("niasa",):
        d = tr.data[c]
        assert d["t"].shape == (2, n) and d["measurement"].shape == (2, n) and d["sigma"].shape == (2,)
        t_ms, e_nm = tr.settling_error_nm(c)
        assert t_ms.shape == e_nm.shape == (2, n)
        np.testing.assert_allclose(e_nm[:, -1], d["result_final_error"] * 1e9, rtol=1e-12, atol=1e-9)  # the scan's own
        assert np.all(t_ms[:, 0] < 0) and np.all(t_ms[:, -1] > 0)  # from the move's start to after the profile end
    draws = run_study(short().to_dict(), ["niasa"], 4, 1, keep_trials=ALL_FIELDS)["per_trial"]["niasa"]  # the same trials' draws
    for k in ("sigma", "f_c", "mass_error", "start"):
        np.testing.assert_array_equal(tr.data["niasa"][k], draws[k][[0, 3]])
    fig = tr.plot()
    assert fig is not None and len(fig.axes) == 2
    plt = __import__("matplotlib.pyplot").pyplot
    plt.close(fig)


def test_public_names_resolve_and_read_well_in_help():
    for name in nj.__all__:
        obj = getattr(nj, name)
        assert (obj.__doc__ or "").strip(), name
    text = pydoc.render_doc(nj, renderer=pydoc.plaintext)
    for name in ("Study", "montecarlo", "trace", "error_dynamics", "configure"):
        assert name in text
    mc = pydoc.render_doc(nj.montecarlo, renderer=pydoc.plaintext)
    assert "montecarlo(study" in mc and "until_ci" in mc and "Returns" in mc
    import niasa_jax.engine.batch as engine  # the engine module, under a name of its own

    assert callable(nj.montecarlo) and engine.build_study is not None
    assert "tau_d_s" in pydoc.render_doc(nj.ControllerSection, renderer=pydoc.plaintext)
