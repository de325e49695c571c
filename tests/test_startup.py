"""Short runs start fast (issue 13, item 3): no JAX for help and usage errors (import tracing, not
timing), the persistent compilation cache (on by default, movable, off by switch or environment)
and the bit-identity of a cached run.  Times: ``python benchmarks/startup.py``."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from niasa_jax import runtime

ROOT = Path(__file__).resolve().parents[1]
TIMING = {"seconds", "compile_seconds", "run_seconds", "trial_steps_per_s"}


def traced(args, env=None):
    code = ("import sys\nfrom niasa_jax.cli import main\n"
            "try:\n    rc = main(sys.argv[1:])\nexcept SystemExit as e:\n    rc = e.code\n"
            "heavy = sorted(m for m in ('jax', 'jaxlib', 'numpy', 'matplotlib') if m in sys.modules)\n"
            "print('IMPORTED', ','.join(heavy))\nsys.exit(rc)\n")
    r = subprocess.run([sys.executable, "-c", code, *args], cwd=ROOT, capture_output=True, text=True, timeout=120,
                       env=env)
    imported = [line for line in r.stdout.splitlines() if line.startswith("IMPORTED")][-1].split(" ", 1)[1]
    return r.returncode, r.stderr, set(filter(None, imported.split(",")))


def test_help_and_usage_errors_do_not_import_jax(tmp_path):
    rc, _, mods = traced(["--help"])
    assert rc == 0 and mods == set()  # not even numpy
    for args in (["montecarlo", "--help"], ["demo", "--help"], ["paper", "--help"], ["identify", "--help"],
                 ["montecarlo", "--trials", "0"], ["montecarlo", "--controller", "nope"],
                 ["montecarlo", "--until-ci", "-1"], ["montecarlo", "--config", str(tmp_path / "missing.toml")],
                 ["montecarlo", "--tolerances-nm", "3,x"], ["nosuchcommand"]):
        rc, err, mods = traced(args)
        assert rc in (0, 2), (args, err)
        assert "jax" not in mods and "jaxlib" not in mods, (args, mods)
        if rc == 2:
            assert len(err.strip().splitlines()) == 1 and "error" in err, (args, err)


def test_cache_directory_follows_xdg_and_the_environment(monkeypatch, tmp_path):
    monkeypatch.delenv(runtime.ENV_CACHE, raising=False)
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert runtime.compile_cache_dir() == tmp_path / "xdg" / "niasa-jax" / "jax-compile"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert runtime.compile_cache_dir() == tmp_path / "home" / ".cache" / "niasa-jax" / "jax-compile"
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "jaxdir"))
    assert runtime.compile_cache_dir() == tmp_path / "jaxdir"  # a cache the user gave JAX is used as it is
    monkeypatch.setenv(runtime.ENV_CACHE, str(tmp_path / "mine"))
    assert runtime.compile_cache_dir() == tmp_path / "mine"
    for off in ("0", "off", "OFF", "none"):
        monkeypatch.setenv(runtime.ENV_CACHE, off)
        assert runtime.compile_cache_dir() is None
    monkeypatch.setenv(runtime.ENV_CACHE, str(tmp_path / "mine"))
    assert runtime.compile_cache_dir(enabled=False) is None  # --no-compile-cache wins


def test_cached_second_run_gives_bit_identical_json(tmp_path):
    """Two processes on one fresh cache directory: the first compiles and fills it, the second loads
    every chunk program from it.  The JSON is identical apart from the timing fields (JSON floats
    round-trip exactly: bit-identical numbers)."""
    cfg = tmp_path / "s.toml"
    cfg.write_text("[sim]\nrecord_s = 0.25\n")
    cache = tmp_path / "cache"
    env = dict(os.environ, NIASA_COMPILE_CACHE=str(cache))
    docs = []
    for i in range(2):
        out = tmp_path / f"r{i}.json"
        r = subprocess.run([sys.executable, "-m", "niasa_jax.cli", "montecarlo", "--trials", "300", "--seed", "3",
                            "--controller", "niasa", "--config", str(cfg), "--quiet", "--out", str(out)],
                           cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        docs.append(json.loads(out.read_text()))
        if i == 0:
            entries = sorted(p.name for p in cache.iterdir() if p.name.endswith("-cache"))
            assert sum("chunk_impl" in e for e in entries) == 1, entries  # the controller's chunk program
            programs = {p.name: p.stat().st_mtime_ns for p in (cache / "niasa-programs").iterdir()}
            assert len(programs) == 1, programs  # and its traced program (niasa_jax.program_cache)
    assert sorted(p.name for p in cache.iterdir() if p.name.endswith("-cache")) == entries  # the second added none
    assert {p.name: p.stat().st_mtime_ns for p in (cache / "niasa-programs").iterdir()} == programs  # loaded, not rewritten
    strip = [{k: v for k, v in d.items() if k not in TIMING} for d in docs]
    assert strip[0] == strip[1]
    assert all(d["compile_seconds"] > 0 and d["run_seconds"] > 0 and d["seconds"] >= d["run_seconds"] for d in docs)


def test_compile_cache_can_be_turned_off_by_environment(tmp_path):
    env = dict(os.environ, NIASA_COMPILE_CACHE="0", XDG_CACHE_HOME=str(tmp_path / "xdg"))
    code = ("from niasa_jax.runtime import configure; import os; print(configure()); "
            "print(os.environ.get('JAX_ENABLE_COMPILATION_CACHE'))")
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert r.stdout.split() == ["None", "0"] and not (tmp_path / "xdg").exists()


@pytest.mark.parametrize("bad", ["/proc/nope/cache"])
def test_an_unusable_cache_directory_is_a_warning_not_a_failure(bad):
    msgs = []
    assert runtime.configure(bad, warn=msgs.append) is None
    assert len(msgs) == 1 and bad in msgs[0] and runtime.ENV_CACHE in msgs[0]
    runtime.configure(os.environ[runtime.ENV_CACHE])  # back to the session's cache (conftest)


def _engine_run(cfg_overrides=None, seed=5, trials=64):
    from niasa_jax.config import load_config
    from niasa_jax.engine.batch import _EXECUTABLES, _compiled_chunk, build_study, run_trials

    _EXECUTABLES.clear()  # every call below lowers (traces or loads) and compiles again
    _compiled_chunk.cache_clear()
    cfg = load_config(None, {"sim": {"record_s": 0.2, "tolerances_nm": [10]}, **(cfg_overrides or {})})
    return run_trials(*build_study(cfg, "niasa"), np.array([10e-9]), seed, np.arange(trials), chunk_size=64)


def test_stored_programs_give_the_traced_bits_and_survive_corruption(tmp_path, monkeypatch):
    """The exported program (niasa_jax.program_cache) against a fresh trace of the same study, bit for
    bit; a corrupt file is traced again and rewritten; another study gets another program."""
    from niasa_jax.engine import program_cache

    folder = tmp_path / "programs"
    monkeypatch.setattr(program_cache, "directory", lambda: None)
    reference = _engine_run()  # traced, nothing stored
    monkeypatch.setattr(program_cache, "directory", lambda: folder)
    stored = _engine_run()  # exported, stored, run from what was stored
    (path,) = folder.glob("*.exported")
    loaded = _engine_run()  # loaded from the file
    path.write_bytes(b"not a program")
    repaired = _engine_run()
    assert path.read_bytes() != b"not a program"  # traced again and stored again
    for run in (stored, loaded, repaired):
        for k in reference:
            np.testing.assert_array_equal(run[k], reference[k], err_msg=k)
    _engine_run({"move": {"distance_m": 2e-3}})  # a number: dynamic, the same program
    assert len(list(folder.glob("*.exported"))) == 1
    _engine_run({"move": {"profile": "poly7"}})  # structure: another program
    assert len(list(folder.glob("*.exported"))) == 2


def test_a_function_patched_from_outside_is_traced_not_loaded(monkeypatch):
    """``montecarlo.make_trial = wrapper`` (what benchmarks/fleet.py does): the stored program would not
    be what runs, so the engine traces."""
    import importlib

    from niasa_jax.engine import program_cache

    # The engine module itself: ``from niasa_jax import montecarlo`` is the API function, and pytest's
    # undo through it (oldval read from its own __dict__: none) would delete make_trial from the module.
    montecarlo = importlib.import_module("niasa_jax.engine.batch")

    assert not program_cache.patched_from_outside()
    orig = montecarlo.make_trial
    calls = []

    def wrapper(*a):
        calls.append(1)
        return orig(*a)

    monkeypatch.setattr(montecarlo, "make_trial", wrapper)
    assert program_cache.patched_from_outside()
    _engine_run()
    assert calls  # traced through the wrapper
