"""What a second ``niasa identify`` process reuses from the first: the Levenberg–Marquardt programs
stored as exported StableHLO (niasa_jax.engine.program_cache) and compiled ones in JAX's persistent
cache; results equal to a fresh trace bit for bit.  Also which runs map large blocks (glibc)."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from identification.fit import FitOptions, fit_logs
from identification.inverse_dynamics import prepare
from niasa_jax.studies.logsim import simulate_log

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXAMPLE = os.path.join(ROOT, "data", "example.mcap")
TIMINGS = ("seconds", "compile_seconds", "run_seconds", "total_seconds")


def _fresh_fit(prep):
    """fit_logs with every in-process program cache emptied: it lowers (traces or loads) and compiles again."""
    from identification import fit

    fit._EXECUTABLES.clear()
    fit._compiled_lm.cache_clear()
    return fit_logs([prep], FitOptions(starts=2))[0]


def test_the_lm_programs_key_is_the_same_in_every_process_and_changes_with_what_is_traced():
    """The stored programs' file name: no address in it (a second process would never find the first's
    file), the same for equal arguments, another one for another shape, dtype, weak type or option."""
    import jax
    import jax.numpy as jnp

    from identification.fit import DAHL, lm_program_static
    from niasa_jax.engine.program_cache import program_key

    static = lm_program_static(DAHL, FitOptions())
    assert "0x" not in repr(static) and "identification.fit.normal_equations" in repr(static)
    assert lm_program_static(DAHL, FitOptions(starts=1, fit=("sigma", "f_c"))) == static  # data, not program
    assert lm_program_static(DAHL, FitOptions(max_iter=50)) != static
    # a Problem whose normal equations are a functools.partial (another window): named by its function and arguments
    import functools

    from identification.fit import Problem, normal_equations, objective, residual_jacobian

    def windowed(w):
        return lm_program_static(Problem(objective, residual_jacobian, functools.partial(normal_equations, window=w)), FitOptions())
    assert windowed(4096) == windowed(4096) and windowed(4096) != windowed(8192) and windowed(4096) != static
    assert "0x" not in repr(windowed(4096)) and "window" in repr(windowed(4096))

    def key(*args, st=static):
        return program_key("lm_chunk", st, args, None)

    a = (jnp.zeros(5), np.ones(16), jnp.asarray(2.0, jnp.float64))  # (a strong type: dtype given)
    assert key(*a) == key(jnp.ones(5), np.zeros(16), jnp.asarray(3.0, jnp.float64))
    assert key(*a) != key(jnp.zeros(5), np.ones(32), jnp.asarray(2.0))  # another length
    assert key(*a) != key(jnp.zeros(5), np.ones(16, np.float32), jnp.asarray(2.0))  # dtype
    assert key(*a) != key(jnp.zeros(5), np.ones(16), jax.ShapeDtypeStruct((), jnp.float64, weak_type=True))  # weak type
    assert key(*a) != key(*a, st=lm_program_static(DAHL, FitOptions(max_iter=50)))


@pytest.mark.slow
def test_stored_lm_programs_give_the_traced_bits_and_survive_corruption(tmp_path, monkeypatch):
    """Exported and stored, then loaded from the file, then a corrupt file traced again: each fit
    equals the fit of a fresh trace (nothing stored) bit for bit, and it is a fit (σ within 5 % of
    the simulated log's truth)."""
    from niasa_jax.engine import program_cache

    d = simulate_log(3, 3, sigma=8e6, f_c=0.62, mass=1.8, force_noise_std=0.01)
    prep = prepare(d["t"], d["position"], d["force"], quantum_m=61e-12, sample_rate_hz=8000.0)
    folder = tmp_path / "programs"
    monkeypatch.setattr(program_cache, "directory", lambda: None)
    reference = _fresh_fit(prep)  # traced, nothing stored
    assert abs(reference.params[0] / 8e6 - 1) < 0.05, reference.params
    monkeypatch.setattr(program_cache, "directory", lambda: folder)
    stored = _fresh_fit(prep)  # exported, stored, run from what was stored
    files = sorted(folder.glob("*.exported"))
    assert len(files) == 2  # the start pass and the chunk
    stamps = [p.stat().st_mtime_ns for p in files]
    loaded = _fresh_fit(prep)  # loaded from the files
    assert [p.stat().st_mtime_ns for p in files] == stamps  # read, not written again
    files[1].write_bytes(b"not a program")
    repaired = _fresh_fit(prep)
    assert files[1].read_bytes() != b"not a program"  # traced again and stored again
    for run in (stored, loaded, repaired):
        for field in ("params", "theta", "start_objectives"):
            np.testing.assert_array_equal(getattr(run, field), getattr(reference, field), err_msg=field)
        assert (run.iterations, run.converged, run.start) == (reference.iterations, reference.converged, reference.start)


def test_only_fleet_runs_and_large_logs_map_large_blocks(tmp_path):
    """glibc's fixed mmap threshold: for a fleet or window run and logs over LARGE_LOGS_BYTES, not for
    one log of ordinary length (measured: +2.7 CPU-s on a 1,000,000-sample identify)."""
    from niasa_jax.cli.commands.identify import LARGE_LOGS_BYTES, maps_large_arrays

    def args(logs, **kw):
        return argparse.Namespace(logs=[str(p) for p in logs], fleet=kw.get("fleet", False), window=kw.get("window"),
                                  num_processes=kw.get("num_processes", 1))

    big = tmp_path / "big.mcap"
    with open(big, "wb") as f:  # sparse: only its size is read
        f.truncate(LARGE_LOGS_BYTES + 1)
    half = tmp_path / "half.mcap"
    with open(half, "wb") as f:
        f.truncate(LARGE_LOGS_BYTES // 2 + 1)
    assert not maps_large_arrays(args([EXAMPLE]))
    assert not maps_large_arrays(args([tmp_path / "missing.mcap"]))
    assert not maps_large_arrays(args([half]))
    assert maps_large_arrays(args([half, half]))  # the logs together
    assert maps_large_arrays(args([big]))
    assert maps_large_arrays(args([EXAMPLE], fleet=True))
    assert maps_large_arrays(args([EXAMPLE], window=10.0))
    assert maps_large_arrays(args([EXAMPLE], num_processes=2))
    assert maps_large_arrays(args([tmp_path]))  # a folder: a fleet


def _stripped(doc):
    if isinstance(doc, dict):
        return {k: _stripped(v) for k, v in doc.items() if k not in TIMINGS}
    if isinstance(doc, list):
        return [_stripped(v) for v in doc]
    return doc


@pytest.mark.slow
def test_a_second_process_loads_the_programs_and_writes_the_same_json(tmp_path):
    """Two ``niasa identify`` processes on one cache directory: the second loads the stored programs
    and writes the first's JSON bit for bit (timings aside), and so does a run without the cache
    (traced and compiled afresh)."""
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""), NIASA_COMPILE_CACHE=str(tmp_path / "cache"))

    def run(name, *extra):
        out = tmp_path / f"{name}.json"
        p = subprocess.run([sys.executable, "-m", "niasa_jax.cli", "identify", EXAMPLE, "--out", str(out), "--no-plot", "--quiet", *extra],
                           env=env, check=True, capture_output=True, text=True)
        # the process ends without Python's finalization (niasa_jax.cli.entry): everything printed is there
        assert "nominal: usable" in p.stdout and p.stdout.rstrip().endswith(f"wrote {out}"), p.stdout
        return json.loads(out.read_text())

    first = run("first")
    programs = sorted((tmp_path / "cache" / "niasa-programs").glob("*.exported"))
    assert len(programs) >= 2
    stamps = [p.stat().st_mtime_ns for p in programs]
    second = run("second")
    assert [p.stat().st_mtime_ns for p in programs] == stamps  # loaded, not stored again
    assert second["compile_seconds"] < first["compile_seconds"]
    uncached = run("uncached", "--no-compile-cache")
    assert _stripped(second) == _stripped(first)
    assert _stripped(uncached) == _stripped(first)


def test_the_command_process_exits_with_the_commands_status_and_its_message(tmp_path):
    """``python -m niasa_jax.cli identify`` ends through os._exit (niasa_jax.cli.entry): a bad log is
    still status 2 with its one-line message, flushed."""
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""), NIASA_COMPILE_CACHE="0")
    missing = tmp_path / "missing.mcap"
    p = subprocess.run([sys.executable, "-m", "niasa_jax.cli", "identify", str(missing), "--out", str(tmp_path / "n.json"), "--no-plot"],
                       env=env, capture_output=True, text=True)
    assert p.returncode == 2, (p.returncode, p.stderr)
    assert p.stderr.strip() == f"niasa: error: {missing}: no such file", p.stderr
