"""Golden outputs: the JSON that ``niasa`` writes for fixed seeds and small sizes, stored so that a
restructuring of the code can be checked to change no result, bit for bit (tests/test_golden.py).

    PYTHONPATH=$PWD .venv/bin/python tests/golden/make_golden.py            # every case
    PYTHONPATH=$PWD .venv/bin/python tests/golden/make_golden.py identify   # one case (e.g. after a
                                                                            # change to identification)

Each case runs the command in-process (``niasa_jax.cli.main``), in the test suite's set-up (CPU,
two XLA host devices, float64: tests/conftest.py), reads the JSON files it wrote and drops what is
not a result: wall-clock fields (``seconds``, ``compile_seconds``, ...), the host and device
description, and the temporary directory in paths.  What is left is compared exactly (every float
equal) by tests/test_golden.py.  The identify case has a file of its own so that a deliberate change
to the identifier regenerates it alone.

Bit for bit holds on one machine type: XLA compiles for the host CPU's vector instructions, and a
program built for AVX-512 may round a sum differently (by an ulp) from one built for AVX2.  So
``machine.json`` records, per case, the fingerprint of the CPU it was written on
(:func:`machine_fingerprint`); tests/test_golden.py compares exactly on such a machine and, on
another, to within a few ulp, saying so.
"""

from __future__ import annotations

import json
import os
import platform
import re
import sys
import tempfile
from pathlib import Path
from typing import Any, Callable

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent

# Not results: wall-clock times and rates, the machine, the software versions.
VOLATILE = frozenset({"seconds", "compile_seconds", "run_seconds", "trial_steps_per_s", "wall_s", "wall_seconds",
                      "devices", "host", "platform", "python", "jax", "jax_version", "numpy", "versions",
                      "elapsed_s", "fit_seconds", "load_seconds", "total_seconds"})


def _argv_cases(tmp: Path) -> dict[str, tuple[list[str], list[str]]]:
    """case -> (niasa argv, JSON files it writes, relative to ``tmp``)."""
    study = str(HERE / "study_dahl_shape_servo.toml")
    return {
        "montecarlo_default": (["montecarlo", "--trials", "64", "--seed", "3", "--out", str(tmp / "mc.json"), "--quiet"],
                               ["mc.json"]),
        "montecarlo_study": (["montecarlo", "--trials", "48", "--seed", "5", "--controller", "niasa", "--config", study,
                              "--out", str(tmp / "mc_study.json"), "--quiet"], ["mc_study.json"]),
        "paper_fast": (["paper", "--fast", "--moves", "6", "--deltas=0,1", "--tolerances-nm", "3,10", "--out", str(tmp / "paper")],
                       ["paper/error_dynamics.json", "paper/robust_stability.json", "paper/experiment.json"]),
        "robustness": (["robustness", "--out", str(tmp / "rob"), "--truths", "lugre", "--trials", "8",
                        "--pid-trials", "8", "--seed", "2", "--deltas=-0.5,0", "--f-c-errors=0", "--tau-ms", "10",
                        "--tolerances-nm", "5,20", "--quiet"], ["rob/robustness.json"]),
        "tune": (["tune", "--out", str(tmp / "tune"), "--trials", "8", "--iterations", "2", "--holdout-trials", "64",
                  "--seed", "2", "--holdout-seed", "3", "--quiet"], ["tune/tune.json"]),
        "identify": (["identify", str(ROOT / "data" / "example.mcap"), "--out", str(tmp / "nominal.json"), "--no-plot",
                      "--starts", "1", "--quiet"], ["nominal.json"]),
    }


CASES = ("montecarlo_default", "montecarlo_study", "paper_fast", "robustness", "tune", "identify")


def clean(value: Any, tmp: Path) -> Any:
    """``value`` without the volatile fields, with the temporary directory and the checkout as
    ``<tmp>`` and ``<repo>`` in strings, and as JSON would read it back (lists, not tuples)."""
    if isinstance(value, dict):
        return {k: clean(v, tmp) for k, v in value.items() if k not in VOLATILE}
    if isinstance(value, (list, tuple)):
        return [clean(v, tmp) for v in value]
    if isinstance(value, str):
        return value.replace(str(tmp), "<tmp>").replace(str(ROOT), "<repo>")
    return value


def run_case(name: str, tmp: Path, main: Callable[[list[str]], int] | None = None) -> dict[str, Any]:
    """Run case ``name`` in ``tmp``; its cleaned JSON outputs, by file name."""
    if main is None:
        from niasa_jax.cli import main
    argv, files = _argv_cases(tmp)[name]
    rc = main(argv)
    if rc != 0:
        raise RuntimeError(f"niasa {' '.join(argv)} exited {rc}")
    return {f: clean(json.loads((tmp / f).read_text()), tmp) for f in files}


def golden_path(name: str) -> Path:
    return HERE / f"{name}.json"


MACHINES = HERE / "machine.json"
_ISA = re.compile(r"^(avx|fma|sse4|amx|f16c)")


def machine_fingerprint() -> dict[str, Any]:
    """What XLA's CPU code generation depends on: the architecture and its vector-instruction flags
    (from /proc/cpuinfo where there is one)."""
    flags: list[str] = []
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                flags = sorted({f for f in line.split(":", 1)[1].split() if _ISA.match(f)})
                break
    except OSError:
        pass
    return {"machine": platform.machine(), "isa": flags}


def golden_machine(name: str) -> dict[str, Any] | None:
    """The fingerprint of the machine case ``name``'s golden was written on (None: not recorded)."""
    try:
        return json.loads(MACHINES.read_text()).get(name)
    except (OSError, ValueError):
        return None


def _setup_like_the_tests() -> None:
    """The test suite's process set-up (tests/conftest.py): CPU, two host devices, float64."""
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    os.environ.setdefault("NIASA_COMPILE_CACHE", "0")  # no files outside the temporary directories
    if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip()
    import jax

    jax.config.update("jax_enable_x64", True)


def main(names: list[str]) -> int:
    _setup_like_the_tests()
    for name in names or CASES:
        with tempfile.TemporaryDirectory(prefix=f"niasa-golden-{name}-") as d:
            doc = run_case(name, Path(d))
        golden_path(name).write_text(json.dumps(doc, indent=1, sort_keys=True, allow_nan=False) + "\n")
        print(f"wrote {golden_path(name).relative_to(ROOT)}")
        try:
            machines = json.loads(MACHINES.read_text())
        except (OSError, ValueError):
            machines = {}
        machines[name] = machine_fingerprint()
        MACHINES.write_text(json.dumps(machines, indent=1, sort_keys=True) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
