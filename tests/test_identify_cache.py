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
    from niasa_jax.engine import program_cache

    fit._EXECUTABLES.clear()
    fit._compiled_lm.cache_clear()
    program_cache._COMPILED.clear()  # (the result's parameter map, fit.natural_params)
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
    assert len(files) == 2  # the chunk and the result's parameter map (fit.natural_params); the first state is made on the host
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


@pytest.mark.slow  # ~7 s: seven programs at 4096-sample windows, each compiled three times (traced, stored, loaded)
def test_stored_windowed_check_programs_give_the_traced_bits(tmp_path, monkeypatch):
    """The checks' windowed programs (identification.moments) and the play operator's block program
    through program_cache.call: exported and stored, then loaded from the files, each equal to a fresh
    trace (nothing stored) bit for bit; and JᵀC summed in the linearisation's pass (CrossSums) equals
    the pass of its own (windowed_cross) bit for bit."""
    from identification import inverse_dynamics
    from identification.api import prepare_log
    from identification.fit import initial_guess
    from identification.mcap.read import load_log
    from identification.moments import windowed_sum_of_squares
    from identification.report import linearise
    from identification.structure import windowed_cross
    from niasa_jax.engine import program_cache

    prep = prepare_log(load_log(EXAMPLE))
    opts = FitOptions()
    p = np.asarray(initial_guess(prep, opts)[0], np.float64)  # a physical point (no fit needed: the same bits either way)
    mask = opts.fit_mask()
    rng = np.random.default_rng(3)
    x = 0.1 + np.cumsum(rng.normal(size=9000)) * 1e-9
    monkeypatch.setattr(inverse_dynamics, "PLAY_BLOCK", 4096)  # 3 blocks, the last one padded
    folder = tmp_path / "programs"

    def run(where):
        monkeypatch.setattr(program_cache, "directory", lambda: where)
        program_cache._COMPILED.clear()  # every program lowered (traced or loaded) and compiled again
        lin = linearise(prep, p, mask, window=4096, cross=(float(p[0]), float(p[1]), 0))  # 10 windows, the last partial
        return lin, windowed_sum_of_squares(prep, p, 4096), inverse_dynamics.play_operator(x, 3e-9)

    traced = run(None)
    stored = run(folder)
    files = sorted(folder.glob("*.exported"))
    assert len(files) == 5  # the branch starts and their derivative, the window, the start forces, Σ r² of a window, the play block
    stamps = [f.stat().st_mtime_ns for f in files]
    loaded = run(folder)
    assert [f.stat().st_mtime_ns for f in files] == stamps  # read, not written again
    for lin, ss, play in (stored, loaded):
        np.testing.assert_array_equal(lin["r"][:], traced[0]["r"][:])
        for field in ("Hg", "S", "col_sq"):
            np.testing.assert_array_equal(getattr(lin["moments"], field), getattr(traced[0]["moments"], field), err_msg=field)
        np.testing.assert_array_equal(lin["cross"].JtC, traced[0]["cross"].JtC)
        assert ss == traced[1]
        np.testing.assert_array_equal(play, traced[2])
    # the loss rises of m, b and the offset share the windows' friction force at the fitted σ, F_C: the same sums
    memo: dict = {}
    for i, f in ((2, 2.0), (2, 0.5), (3, 1.7), (4, -0.3)):
        q = p.copy()
        q[i] = q[i] * f
        assert windowed_sum_of_squares(prep, q, 4096, friction=memo) == windowed_sum_of_squares(prep, q, 4096), (i, f)
    assert len(memo) == 1
    lin = traced[0]
    JtC, finite = windowed_cross(lin["pass"], np.zeros(len(lin["idx"]), bool), float(p[0]), float(p[1]), 0)
    np.testing.assert_array_equal(lin["cross"].JtC, JtC)
    assert finite == lin["cross"].finite and np.all(np.isfinite(JtC)) and np.any(JtC != 0)
    # the play operator against the recursion itself, y_k = clip(y_{k-1}, x_k − h, x_k + h)
    y, ref = x[0], np.empty_like(x)
    for k, xk in enumerate(x):
        y = min(max(y, xk - 3e-9), xk + 3e-9)
        ref[k] = y
    np.testing.assert_allclose(traced[2], ref, rtol=0, atol=1e-15)
