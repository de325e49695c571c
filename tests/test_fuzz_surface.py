"""The input surface: every study, option and API call a user can write ends in a result or one line.

The short, seeded profile of ``benchmarks/fuzz_surface.py`` (the generator is ``tests/fuzz_surface.py``),
plus the findings of the long run, each as a test of its own: a study too large for memory refused
before anything is allocated, a clamped chunk size said, trials beyond the key's 32-bit counter
refused, an undefined interval written as ``null`` (not ``Infinity``), and the API's two halves
taking each other's results.
"""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st

import fuzz_surface as fz
import niasa_jax as nj
from niasa_jax.errors import NiasaError

LAYOUT = fz.default_layout()


@seed(20261220)
@settings(max_examples=25, deadline=None, database=None, suppress_health_check=list(HealthCheck))
@given(doc=fz.study_toml(LAYOUT), argv=fz.montecarlo_argv())
def test_random_studies_and_options_end_in_a_result_or_one_line(tmp_path_factory, doc, argv):
    tmp = str(tmp_path_factory.mktemp("fuzz"))
    outcome, problem = fz.montecarlo_case(tmp, doc, argv)
    assert problem is None, fz.describe(doc, argv) + "\n" + problem


def _write(tmp_path, text):
    p = tmp_path / "study.toml"
    p.write_text(text)
    return str(p)


@pytest.mark.parametrize("toml, keys", [
    ("[sim]\nrecord_s = 1e9\n", ["sim.record_s", "sim.servo_rate_hz"]),
    ("[sim]\nservo_rate_hz = 1e12\n", ["sim.record_s", "sim.servo_rate_hz"]),
])
def test_a_study_that_cannot_fit_in_memory_is_refused_before_allocating(tmp_path, toml, keys):
    out = tmp_path / "r.json"
    o = fz.run_cli(["montecarlo", "--config", _write(tmp_path, toml), "--trials", "4", "--quiet", "--out", str(out)])
    assert o.code == 2 and o.error is None, o.error
    line = o.stderr.strip()
    assert "\n" not in line and "of memory, more than this machine's" in line
    assert all(k in line for k in keys)
    assert not out.exists()


def test_the_memory_estimate_counts_the_statistics_bins():
    from niasa_jax.engine.budget import estimate

    b = estimate(nj.Study(), trials=10, controllers=2, chunk=1024, keep_trials=False)
    n_steps = 8000  # 1 s at 8 kHz
    stats = 2 * 6 * (n_steps + 1) * 16
    assert stats <= b.memory_bytes <= stats + 10 * 8 + 1024 * 2 * (6 * 24 + 256)
    assert b.trial_steps == 10 * n_steps * 2


def test_a_clamped_chunk_size_is_reported(tmp_path):
    o = fz.run_cli(["montecarlo", "--config", _write(tmp_path, "[sim]\nchunk_size = 1000000000000\nrecord_s = 0.2\n"
                                                     "[move]\nduration_s = 0.05\n"), "--trials", "4", "--quiet"])
    assert o.code == 0, o.stderr
    notes = [ln for ln in o.stderr.splitlines() if "note:" in ln]
    assert len(notes) == 1 and "sim.chunk_size = 1000000000000" in notes[0] and "chunks of" in notes[0]


def test_the_default_chunk_size_is_clamped_quietly(tmp_path):
    o = fz.run_cli(["montecarlo", "--config", _write(tmp_path, "[sim]\nrecord_s = 0.2\n[move]\nduration_s = 0.05\n"),
                    "--trials", "4", "--quiet"])
    assert o.code == 0 and "note:" not in o.stderr, o.stderr


@pytest.mark.parametrize("trials", ["4294967297", "99999999999999999999"])
def test_trials_beyond_the_keys_counter_are_refused(trials):
    o = fz.run_cli(["montecarlo", "--trials", trials, "--quiet"])
    assert o.code == 2 and o.error is None, o.error
    assert "2**32" in o.stderr and "\n" not in o.stderr.strip()


def test_an_undefined_interval_is_null_in_the_json(tmp_path):
    """Nothing settles with a vanishing k_P: the --until-ci target cannot be measured, and says so."""
    out = tmp_path / "r.json"
    cfg = _write(tmp_path, "[sim]\nrecord_s = 0.2\n[move]\nduration_s = 0.05\n[controller]\nkp_N_per_m = 1e-12\n")
    o = fz.run_cli(["montecarlo", "--config", cfg, "--until-ci", "5", "--trials", "2", "--quiet", "--out", str(out)])
    assert o.code == 0, o.error or o.stderr
    u = json.loads(out.read_text())["until_ci"]
    assert u["reached"] is False and u["max_half_width_pct"] is None and "no trial" in u["reason"]


class _FakeIdentification:
    """What ``identification.identify`` returns, as far as the study needs it: ``.document``."""

    def __init__(self, usable=True):
        self.document = {
            "parameters": {"sigma": {"value": 9e6, "ci95": [8.5e6, 9.5e6]}, "f_c": {"value": 0.61, "ci95": [0.6, 0.62]},
                           "mass": {"value": 1.7, "ci95": [1.69, 1.71]}, "viscous": {"value": 0.0, "ci95": [-0.1, 0.1]}},
            "nominal": {"usable": usable, "reason": "converged" if usable else "model does not explain the log",
                        "sigma_hat_N_per_m": 9e6, "f_c_hat_N": 0.61}}


def test_the_study_takes_an_identification():
    ident = _FakeIdentification()
    s = nj.Study().with_nominal(ident)
    assert (s.controller.sigma_hat_N_per_m, s.controller.f_c_hat_N) == (9e6, 0.61)
    p = nj.Study().with_plant(ident, spread="none")
    assert p.stage.mass_kg == 1.7 and p.friction.sigma_N_per_m == 9e6 and p.friction.f_c_N == 0.61


@pytest.mark.parametrize("call", ["with_nominal", "with_plant"])
def test_an_unusable_identification_is_refused_with_its_reason(call):
    with pytest.raises(NiasaError, match="model does not explain the log"):
        getattr(nj.Study(), call)(_FakeIdentification(usable=False))


def test_an_unusable_plant_can_still_be_simulated_on_request():
    s = nj.Study().with_plant(_FakeIdentification(usable=False), spread="none", allow_unusable=True)
    assert s.friction.sigma_N_per_m == 9e6


# API calls with arguments of any kind: a result or a NiasaError with one line.
ANY = st.one_of(st.none(), st.booleans(), st.integers(-10, 10**12), st.floats(allow_nan=True, allow_infinity=True),
                st.text(max_size=5), st.lists(st.integers(0, 3), max_size=3), st.dictionaries(st.text(max_size=3), st.integers(), max_size=2))


@seed(7)
@settings(max_examples=60, deadline=None, database=None, suppress_health_check=list(HealthCheck))
@given(section=st.sampled_from(sorted(LAYOUT) + ["nope"]), value=ANY, how=st.sampled_from(["from_dict", "replace", "with_nominal", "with_plant"]))
def test_api_calls_with_any_argument_end_in_a_result_or_one_line(section, value, how):
    try:
        if how == "from_dict":
            nj.Study.from_dict({section: value})
        elif how == "replace":
            nj.Study().replace(**{section: value})
        else:
            getattr(nj.Study(), how)(value)
    except NiasaError as exc:
        msg = str(exc)
        assert msg and "\n" not in msg, msg


@seed(11)
@settings(max_examples=12, deadline=None, database=None, suppress_health_check=list(HealthCheck))
@given(trials=st.one_of(st.integers(-3, 3), st.floats(allow_nan=True), st.text(max_size=3), st.just(2**40)),
       seed_=st.one_of(st.integers(-2, 2**70), st.floats(allow_nan=True), st.none()),
       controllers=st.one_of(st.sampled_from(["pid", "niasa", "both", "all", "PID", ""]), st.lists(st.sampled_from(["pid", "niasa", "x"]), max_size=3)))
def test_montecarlo_arguments_end_in_a_result_or_one_line(trials, seed_, controllers):
    study = nj.Study.from_dict({"sim": {"record_s": 0.2}, "move": {"duration_s": 0.05}})
    try:
        r = nj.montecarlo(study, trials=trials, seed=seed_, controllers=controllers)
    except NiasaError as exc:
        assert str(exc) and "\n" not in str(exc), str(exc)
    else:
        assert r.trials == trials and all(math.isfinite(v) for v in r.reduction_pct.values()) if r.reduction_pct else True


def test_full_traces_that_cannot_fit_are_refused_before_allocating():
    study = nj.Study.from_dict({"sim": {"record_s": 1e6}})
    with pytest.raises(NiasaError, match="full traces of 10 trial"):
        nj.trace(study, indices=range(10))


COMMANDS = ["montecarlo", "paper", "log", "convert", "inspect", "identify", "robustness", "tune", "validate", "demo"]
OPTIONS = {c: fz.command_options(c) for c in COMMANDS}
LOG = str(__import__("pathlib").Path(__file__).resolve().parents[1] / "data" / "example.mcap")


@seed(5)
@settings(max_examples=10, deadline=None, database=None, suppress_health_check=list(HealthCheck))
@given(data=st.data())
def test_every_commands_options_end_in_a_result_or_one_line(tmp_path_factory, data):
    """A fresh process per case (a hang is bounded); at least one drawn value is one no option accepts."""
    command = data.draw(st.sampled_from(COMMANDS))
    cwd = str(tmp_path_factory.mktemp("opts"))
    files = fz.fixture_files(cwd, LOG)
    argv = data.draw(fz.command_argv(command, OPTIONS[command], files))
    o = fz.run_cli_subprocess(argv, timeout_s=120, cwd=cwd)  # relative outputs land in the case's folder
    assert o.problem is None, f"niasa {' '.join(argv)}\n{o.problem}"


@pytest.mark.parametrize("argv", [
    ["montecarlo", "--config", "{dir}"], ["montecarlo", "--nominal", "{dir}"], ["robustness", "--out", "{tmp}/o", "--config", "{dir}"],
    ["identify", LOG, "--out", "{dir}"], ["inspect", "{dir}"], ["inspect", LOG, "--max-chunk-mb", "nan"],
    ["inspect", LOG, "--force-per-unit", "0"], ["montecarlo", "--seed", "-1"], ["montecarlo", "--seed", "4294967296"],
])
def test_findings_of_the_long_fuzz_run_are_one_line(tmp_path, argv):
    """Each was a traceback in benchmarks/fuzz_surface.py's long run: a folder given for a file, a
    NaN chunk bound, a seed outside the engine's uint32."""
    d = tmp_path / "a-folder"
    d.mkdir()
    argv = [a.format(dir=d, tmp=tmp_path) for a in argv]
    o = fz.run_cli(argv)
    assert o.code == 2 and o.error is None, o.error
    assert len(o.stderr.strip().splitlines()) == 1 and "error" in o.stderr, o.stderr


@pytest.mark.parametrize("toml, key", [("[sim]\nunroll = 2000\n", "sim.unroll"),
                                       ("[sim]\nsubsteps = 300\nunroll = 2\n", "sim.substeps")])
def test_a_program_too_large_to_compile_is_refused(tmp_path, toml, key):
    """The long fuzz run's unroll = 2000 ran the compiler out of memory (killed); now one line."""
    o = fz.run_cli(["montecarlo", "--config", _write(tmp_path, toml), "--trials", "2", "--quiet"])
    assert o.code == 2 and o.error is None and key in o.stderr and len(o.stderr.strip().splitlines()) == 1, o.stderr
