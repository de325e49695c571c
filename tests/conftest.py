"""Tests run in float64 (the simulator's reference precision) on the CPU, split into two XLA host
devices so that the sharded batch path is what the tests exercise.

The persistent compilation cache of the ``niasa`` command (:mod:`niasa_jax.runtime`) goes to a
directory of this test session, never to the user's cache: the tests leave no file outside their
temporary directories, and the test process and the many ``niasa`` subprocesses of the suite share
compiled programs (a cached program is the same binary: results are bit-identical, tested in
tests/test_startup.py).
"""

import os
import shutil
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip()
# With pytest-xdist (pyproject's addopts: ``-n auto``) this module is imported by the controller first,
# then by each worker process, which inherits the controller's environment: the workers share the
# controller's cache directory, and only the process that made it removes it.
_WORKER = "PYTEST_XDIST_WORKER" in os.environ and bool(os.environ.get("NIASA_TEST_COMPILE_CACHE"))
_CACHE = os.environ["NIASA_TEST_COMPILE_CACHE"] if _WORKER else tempfile.mkdtemp(prefix="niasa-test-compile-cache-")
os.environ["NIASA_TEST_COMPILE_CACHE"] = os.environ["NIASA_COMPILE_CACHE"] = _CACHE

import jax  # noqa: E402

from niasa_jax.runtime import configure  # noqa: E402

jax.config.update("jax_enable_x64", True)
configure(_CACHE)  # the pytest process shares the session's cache too (before its first compilation)


def pytest_sessionfinish(session, exitstatus):
    if not _WORKER:
        shutil.rmtree(_CACHE, ignore_errors=True)


def pytest_xdist_auto_num_workers(config):
    """``-n auto``: one worker per core, at most four (each worker is a JAX process with two XLA host
    devices and up to ~3 GB of memory; the suite's long files bound what more workers could gain)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(4, cores))
