"""Inputs a user can write, drawn at random: study TOMLs, command-line options, API arguments.

Shared by the default suite's short profile (``tests/test_fuzz_surface.py``) and the long run
(``benchmarks/fuzz_surface.py``).  The property is the same everywhere: an input ends in a result
(exit 0, a complete output file) or in one line ``niasa...: error: ...`` with exit 2 (a
``NiasaError`` through the API) — never a traceback, never a half-written output.

The generator knows the study's keys only through the public ``Study().to_dict()`` (the TOML
layout), so it follows the configuration as it grows; every mutation is one a user could type in
a TOML file or on the command line.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import sys
import traceback
from dataclasses import dataclass
from typing import Any

from hypothesis import strategies as st

# Small studies: a valid draw must simulate in about a second (a short record at the paper's rate).
FAST_SIM = {"record_s": 0.2, "chunk_size": 64}
FAST_MOVE = {"duration_s": 0.05}

WRONG_TYPES = ["abc", True, [1, 2], {"x": 1}, "", [], {}]
EXTREMES = [0, -1, -1e-300, 1e-300, 1e-12, 1e12, 1e300, 10**12, 2**63 - 1, float("nan"), float("inf"), -float("inf")]
DIST_SPECS = [
    {"dist": "uniform", "low": 1.0, "high": 2.0},
    {"dist": "uniform", "low": 2.0, "high": 1.0},
    {"dist": "loguniform", "low": 0.0, "high": 1.0},
    {"dist": "normal", "mean": 1.0, "std": -1.0},
    {"dist": "normal", "mean": 1.0, "std": 0.1, "low": 0.5, "high": 1.5},
    {"dist": "lognormal", "median": 1.0, "sigma_log": 0.1},
    {"dist": "lognormal", "median": -1.0, "sigma_log": 0.1},
    {"dist": "beta", "a": 1.0},
    {"dist": "uniform", "low": 1.0},
    {"dist": "uniform", "low": 1.0, "high": 2.0, "mean": 3.0},
    {"low": 1.0, "high": 2.0},
]


def default_layout() -> dict[str, dict[str, Any]]:
    """The study's sections and keys with their default values (the public TOML layout)."""
    import niasa_jax as nj

    return nj.Study().to_dict()


def _scaled(value: Any, factor: float) -> Any:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return value
    if isinstance(value, int):
        return max(int(value * factor), 0)
    return value * factor


@st.composite
def mutation(draw: Any, layout: dict[str, dict[str, Any]]) -> tuple[str, str, Any]:
    """One (section, key, value) a user might write."""
    section = draw(st.sampled_from(sorted(layout)))
    key = draw(st.sampled_from(sorted(layout[section])))
    default = layout[section][key]
    kind = draw(st.sampled_from(["scale", "extreme", "wrong_type", "dist", "typo"]))
    if kind == "scale":
        value = _scaled(default, draw(st.sampled_from([0.0, 0.1, 0.5, 2.0, 10.0, 1e3, 1e6, -1.0])))
        if isinstance(default, list):
            value = draw(st.sampled_from([[], [0], [-3], [3, 3], [1e-9], [1e9], ["3"], default[:1]]))
        if isinstance(default, str):
            value = draw(st.sampled_from([default.upper(), default + "x", "", "none", "dahl", "poly7", "float32", "auto"]))
    elif kind == "extreme":
        value = draw(st.sampled_from(EXTREMES))
    elif kind == "wrong_type":
        value = draw(st.sampled_from(WRONG_TYPES))
    elif kind == "dist":
        value = draw(st.sampled_from(DIST_SPECS))
    else:
        key = key + draw(st.sampled_from(["_", "s", "X"]))
        value = default
    return section, key, value


@st.composite
def study_toml(draw: Any, layout: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """A study TOML document (as a dict): the fast defaults plus one to three mutations."""
    doc: dict[str, dict[str, Any]] = {"sim": dict(FAST_SIM), "move": dict(FAST_MOVE)}
    for section, key, value in draw(st.lists(mutation(layout), min_size=1, max_size=3)):
        doc.setdefault(section, {})[key] = value
    if draw(st.integers(0, 20)) == 0:
        doc[draw(st.sampled_from(["simm", "Stage", "plant"]))] = {"x": 1}
    return doc


def toml_dumps(doc: dict[str, dict[str, Any]]) -> str:
    """The drawn document as TOML text (the project's writer: tables of scalars, lists, inline
    tables, NaN and inf; what a user's file holds, read back by ``tomllib`` to the same dict)."""
    from niasa_jax.config.toml_io import dumps

    return dumps(doc)


# Options of `niasa montecarlo` a user might combine (values as typed on the command line).
MONTECARLO_OPTIONS: dict[str, list[str | None]] = {
    "--trials": ["1", "2", "7", "0", "-3", "1.5", "abc", "1e3", "99999999999999999999"],
    "--seed": ["0", "1", "-1", "2**70", "x", "18446744073709551616"],
    "--controller": ["pid", "niasa", "pi_tau", "both", "all", "PID", ""],
    "--tolerances-nm": ["3", "3,10", "", ",", "a", "0", "-3", "nan", "3,,5", "1e-300", "1e300"],
    "--chunk-size": ["1", "3", "0", "-1", "1000000000000", "x"],
    "--precision": ["float64", "float32", "float16"],
    "--until-ci": ["5", "0", "-1", "nan", "inf", "x"],
    "--traces": ["1", "0", "-1", "x"],
}


@st.composite
def montecarlo_argv(draw: Any) -> list[str]:
    """Options for ``niasa montecarlo`` (the study itself from ``--config``)."""
    names = draw(st.lists(st.sampled_from(sorted(MONTECARLO_OPTIONS)), min_size=0, max_size=4, unique=True))
    argv: list[str] = []
    for name in names:
        value = draw(st.sampled_from(MONTECARLO_OPTIONS[name]))
        argv += [name, value] if value is not None else [name]
    return argv


@dataclass
class Outcome:
    code: int
    stdout: str
    stderr: str
    error: str | None  # the traceback of an exception that escaped, if any

    @property
    def problem(self) -> str | None:
        """What is wrong with this outcome, or None: exit 0, or exit 2 with one line on stderr."""
        if self.error is not None:
            return "traceback:\n" + self.error
        if self.code == 0:
            return None
        if self.code != 2:
            return f"exit {self.code}: {self.stderr[-500:]!r}"
        lines = [ln for ln in self.stderr.splitlines() if ln.strip() and not ln.startswith("warning:") and ": note: " not in ln]
        if len(lines) != 1:
            return f"exit 2 with {len(lines)} lines on stderr: {self.stderr[-800:]!r}"
        if ": error: " not in lines[0]:
            return f"exit 2 without an 'error:' line: {lines[0]!r}"
        return None


def run_cli(argv: list[str]) -> Outcome:
    """``niasa ARGV`` in this process: its exit code, output, and any exception that escaped."""
    from niasa_jax.cli import main

    out, err = io.StringIO(), io.StringIO()
    code, error = 0, None
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(argv)
        except SystemExit as exc:  # argparse's usage errors
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
        except BaseException:  # noqa: BLE001 - anything else is the finding
            error = traceback.format_exc()
            code = -1
    return Outcome(int(code or 0), out.getvalue(), err.getvalue(), error)


def check_output_file(path: str, code: int) -> str | None:
    """A written output must be whole JSON; a failed run must not leave one (nor a temp file)."""
    exists = os.path.exists(path)
    leftovers = [f for f in os.listdir(os.path.dirname(path) or ".") if f.startswith(os.path.basename(path) + ".") or f.endswith(".tmp")]
    if leftovers:
        return f"temporary files left beside the output: {leftovers}"
    if code == 0 and exists:
        try:
            with open(path) as fh:
                json.load(fh)
        except ValueError as exc:
            return f"output {path} is not whole JSON: {exc}"
    if code != 0 and exists:
        return f"a failed run (exit {code}) left an output file {path}"
    return None


def montecarlo_case(tmpdir: str, doc: dict[str, dict[str, Any]], argv: list[str]) -> tuple[Outcome, str | None]:
    """Run one drawn study + options; the outcome and a problem with it (None: fine)."""
    cfg = os.path.join(tmpdir, "study.toml")
    with open(cfg, "w") as fh:
        fh.write(toml_dumps(doc))
    out = os.path.join(tmpdir, "r.json")
    if os.path.exists(out):
        os.remove(out)
    if "--trials" not in argv:
        argv = argv + ["--trials", "2"]
    outcome = run_cli(["montecarlo", "--config", cfg, "--quiet", "--out", out] + argv)
    problem = outcome.problem or check_output_file(out, outcome.code)
    return outcome, problem


def describe(doc: dict[str, dict[str, Any]], argv: list[str]) -> str:
    return f"study:\n{toml_dumps(doc)}options: {' '.join(argv)}"


if __name__ == "__main__":  # pragma: no cover - a quick manual look
    print(toml_dumps(study_toml(default_layout()).example()), file=sys.stdout)


# ---------------------------------------------------------------------------------------------
# Every command's options: drawn from its own parser, with values a user might type by mistake.

#: values that no option of any command accepts as they are (numbers out of every range, not a
#: number, empty, a path whose folder does not exist); at least one of them is in every drawn case
ALWAYS_BAD = ["abc", "nan", "", "-inf", "1e999", "/nonexistent-niasa-dir/x.json", "3,,x"]
#: values that may or may not be valid for an option
MAYBE = ["0", "-1", "1", "2", "0.5", "1e300", "-0", "3,10", ",", "dahl", "both", "zoh", "sampled", "1e-300"]


def command_options(command: str) -> list[tuple[str, bool]]:
    """``command``'s options as (name, takes a value), from the CLI's own parser (no JAX import)."""
    import argparse

    from niasa_jax.cli import build_parser

    parser = build_parser(command)
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    out = []
    for a in sub.choices[command]._actions:
        if not a.option_strings or "--help" in a.option_strings or a.dest in ("no_compile_cache",):
            continue
        if a.dest in ("coordinator", "num_processes", "process_id", "collectives_interface"):
            continue  # multi-host: a valid address would wait for peers (tested in tests/test_distributed.py)
        out.append((a.option_strings[-1], a.nargs != 0))
    return out


@st.composite
def command_argv(draw: Any, command: str, options: list[tuple[str, bool]], files: dict[str, str]) -> list[str]:
    """``niasa COMMAND ...`` with one to three options, at least one value from :data:`ALWAYS_BAD`."""
    if command in ("paper", "robustness", "tune", "log"):  # their --out is always given (a fresh folder)
        options = [o for o in options if o[0] != "--out"]
    chosen = draw(st.lists(st.sampled_from(options), min_size=1, max_size=3, unique=True))
    with_value = [i for i, (_, takes) in enumerate(chosen) if takes]
    bad = draw(st.sampled_from(with_value)) if with_value else None
    argv = [command]
    if command in ("inspect", "identify", "validate", "convert"):
        argv.append(draw(st.sampled_from([files["log"], files["missing"], files["text"], files["dir"]])))
    if command in ("paper", "robustness", "tune") or (command == "log"):
        argv += ["--out", files["out"]]
    if command == "validate":
        argv += ["--nominal", files["missing"]]
    for i, (name, takes) in enumerate(chosen):
        argv.append(name)
        if takes:
            argv.append(draw(st.sampled_from(ALWAYS_BAD if i == bad else ALWAYS_BAD + MAYBE)))
    if bad is None:  # only flags drawn: make the case a mistake through the input file
        argv.insert(2 if len(argv) > 1 else 1, "--nominal" if command == "montecarlo" else "--config")
        argv.insert(3, files["missing"])
    return argv


def fixture_files(tmpdir: str, log: str) -> dict[str, str]:
    """The files a drawn command line refers to."""
    text = os.path.join(tmpdir, "not-a-log.mcap")
    with open(text, "w") as fh:
        fh.write("time,position\n0,1\n")
    d = os.path.join(tmpdir, "a-folder")
    os.makedirs(d, exist_ok=True)
    return {"log": log, "missing": os.path.join(tmpdir, "missing.mcap"), "text": text, "dir": d,
            "out": os.path.join(tmpdir, "out")}


def run_cli_subprocess(argv: list[str], timeout_s: float, cwd: str | None = None) -> Outcome:
    """``niasa ARGV`` in a fresh process (a hang is bounded): a traceback on stderr is the finding."""
    import subprocess

    try:
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
        p = subprocess.run([sys.executable, "-m", "niasa_jax.cli", *argv], capture_output=True, text=True,
                           timeout=timeout_s, stdin=subprocess.DEVNULL, cwd=cwd, env=env)
    except subprocess.TimeoutExpired:
        return Outcome(-9, "", "", f"no result within {timeout_s:g} s")
    err = p.stderr
    return Outcome(p.returncode, p.stdout, err, err if "Traceback (most recent call last)" in err else None)
