"""docs/api.md's cheap examples print what the page says they print.

tests/test_docs.py runs every python block of docs/api.md (that they run); this file runs the blocks
that take seconds — the set-up block and the Section V block — and compares the numbers each
``print(...)  # comment`` line prints with the numbers written in its comment, and the printed
numbers that have no comment with independent references (the PD crossover rule for the factory
k_I, solved here with scipy; the closed form τ_d ln(e0/tol) for the massless δ = 0 settling time).
"""

import contextlib
import io
import math
import re
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import brentq

ROOT = Path(__file__).resolve().parents[1]
NUMBER = re.compile(r"[-+]?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")


def _blocks():
    text = (ROOT / "docs" / "api.md").read_text()
    return re.findall(r"^```python\n(.*?)^```", text, flags=re.S | re.M)


def _block(starts_with: str) -> str:
    found = [b for b in _blocks() if b.lstrip().startswith(starts_with)]
    assert len(found) == 1, f"docs/api.md: no single python block starting with {starts_with!r}"
    return found[0]


def _run(code: str, ns: dict) -> list[str]:
    """Execute a docs block; return its printed lines."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(code, "docs/api.md", "exec"), ns)  # noqa: S102 - our own docs
    return out.getvalue().splitlines()


def _commented_prints(code: str) -> list[list[str]]:
    """The numbers written in the comment of each top-level ``print(...)  # ...`` line, in order."""
    rows = []
    for line in code.splitlines():
        m = re.match(r"\s*print\(.*\)\s+#\s*(.*)$", line)
        if m:
            rows.append(NUMBER.findall(m.group(1)))
    return rows


def _assert_numbers_printed(doc_numbers: list[str], printed: str):
    got = [float(v) for v in NUMBER.findall(printed)]
    for v in doc_numbers:
        assert any(g == pytest.approx(float(v), rel=1e-12, abs=0) for g in got), (v, printed)


def _factory_ki(kp: float, kd: float, mass: float) -> float:
    """k_I = k_P ω_c / 10 with ω_c the crossover |(k_P + j k_D ω)/(m ω²)| = 1 (README: the factory
    PID's integrator zero one decade below the PD crossover), found numerically."""
    w_c = brentq(lambda w: abs(complex(kp, kd * w)) / (mass * w * w) - 1.0, 1.0, 1e6, xtol=1e-12, rtol=1e-14)
    return kp * w_c / 10.0


def test_setup_block_prints_what_its_comments_say(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code = _block("import niasa_jax as nj")
    ns = {"__name__": "__docs__"}
    printed = _run(code, ns)
    written = _commented_prints(code)
    # three prints, one line each: sigma's distribution, tau_d and k_I, the refusal message
    assert len(printed) == len(written) == 3, printed
    for nums, line in zip(written, printed):
        _assert_numbers_printed(nums, line)
    assert printed[0].startswith("LogUniform(low=4000000.0, high=16000000.0)")
    assert printed[2] == "config key 'stage.mass_kg' must be > 0 for every trial, got values down to -1.8"
    tau_d, ki = (float(v) for v in printed[1].split())
    study = ns["study"]
    assert tau_d == 0.01
    assert ki == pytest.approx(_factory_ki(study.controller.kp_N_per_m, study.controller.kd_Ns_per_m, 1.8), rel=1e-9)
    assert ki == pytest.approx(6.04e7, rel=1e-3)  # the k_I the paper report prints (6.04e+07 N/(m s))


def test_error_dynamics_block_prints_the_closed_form():
    import niasa_jax as nj

    code = _block("p = nj.TableI()")
    (line,) = _run(code, {"nj": nj, "np": np})
    ms, closed = (float(v) for v in re.findall(r"in (\S+) ms \(tau_d ln\(e0/tol\) = (\S+) ms\)", line)[0])
    assert closed == pytest.approx(round(4 * math.log(62.5), 2), abs=0)  # 16.54 ms
    # massless, delta = 0 is the ideal response: the printed 2 decimals agree (measured 8e-7 ms apart)
    assert ms == closed, line
