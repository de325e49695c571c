"""The long fuzz profile of the input surface: random study TOMLs × `niasa montecarlo` options.

    .venv/bin/python benchmarks/fuzz_surface.py [--cases 300] [--seed 0] [--out benchmarks/results/fuzz_surface.json]

Each case is a drawn study (one to three keys mutated: scaled, extreme, wrong type, a distribution
spec, a typo; sometimes an unknown section) and a drawn set of options, run in this process through
``niasa_jax.cli.main``.  Passing: exit 0 with whole JSON written, or exit 2 with one error line and
no output left.  Prints a table of outcomes and every finding (the input that produced it), writes
JSON.  Same property as the default suite's short profile (``tests/test_fuzz_surface.py``).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import platform
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))
sys.path.insert(0, os.path.join(HERE, ".."))

os.environ.setdefault("JAX_PLATFORMS", "cpu")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=300, help="drawn studies x montecarlo options (in-process)")
    ap.add_argument("--option-cases", type=int, default=200, help="drawn command lines of every command (a process each)")
    ap.add_argument("--verbose", action="store_true", help="print each drawn case on stderr before it runs")
    ap.add_argument("--timeout-s", type=float, default=120.0, help="a command line without a result by then is a finding")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=os.path.join(HERE, "results", "fuzz_surface.json"))
    args = ap.parse_args()

    from hypothesis import HealthCheck, given, seed, settings
    from hypothesis import strategies as st

    import fuzz_surface as fz

    layout = fz.default_layout()
    counts: collections.Counter[str] = collections.Counter()
    findings: list[dict[str, str]] = []
    slowest = [0.0, ""]
    tmp = tempfile.mkdtemp(prefix="niasa-fuzz-")

    @seed(args.seed)
    @settings(max_examples=args.cases, deadline=None, database=None, derandomize=False,
              suppress_health_check=list(HealthCheck))
    @given(fz.study_toml(layout), fz.montecarlo_argv())
    def case(doc, argv):
        if args.verbose:
            print("case:", json.dumps(doc, default=str), argv, file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        outcome, problem = fz.montecarlo_case(tmp, doc, argv)
        dt = time.perf_counter() - t0
        if dt > slowest[0]:
            slowest[:] = [dt, fz.describe(doc, argv)]
        if problem:
            counts["finding"] += 1
            findings.append({"input": fz.describe(doc, argv), "problem": problem[-2000:]})
        elif outcome.code == 0:
            counts["result"] += 1
        else:
            counts["one_line_error"] += 1

    t0 = time.perf_counter()
    case()
    total = time.perf_counter() - t0
    tried = counts["result"] + counts["one_line_error"] + counts["finding"]

    commands = ["montecarlo", "paper", "log", "convert", "inspect", "identify", "robustness", "tune", "validate", "demo"]
    options = {c: fz.command_options(c) for c in commands}
    log = os.path.join(HERE, "..", "data", "example.mcap")
    per_command: dict[str, collections.Counter[str]] = {c: collections.Counter() for c in commands}

    @seed(args.seed)
    @settings(max_examples=args.option_cases, deadline=None, database=None, suppress_health_check=list(HealthCheck))
    @given(st.data())
    def option_case(data):
        command = data.draw(st.sampled_from(commands))
        cwd = tempfile.mkdtemp(dir=tmp)
        files = fz.fixture_files(cwd, os.path.abspath(log))
        argv = data.draw(fz.command_argv(command, options[command], files))
        o = fz.run_cli_subprocess(argv, args.timeout_s, cwd=cwd)
        problem = o.problem
        if problem:
            per_command[command]["finding"] += 1
            findings.append({"input": "niasa " + " ".join(argv), "problem": problem[-2000:]})
        else:
            per_command[command]["result" if o.code == 0 else "one_line_error"] += 1

    t1 = time.perf_counter()
    if args.option_cases:
        option_case()
    total_options = time.perf_counter() - t1
    print(f"command lines tried {sum(sum(c.values()) for c in per_command.values())} ({total_options:.0f} s):")
    for c, k in per_command.items():
        print(f"  {c:11s} results {k['result']:3d}  one-line errors {k['one_line_error']:3d}  findings {k['finding']:3d}")
    print(f"studies tried {tried}: results {counts['result']}, one-line errors {counts['one_line_error']}, "
          f"findings {counts['finding']} ({total:.0f} s; slowest case {slowest[0]:.1f} s)")
    for f in findings[:20]:
        print("---\n" + f["input"] + "\n" + f["problem"][-600:])
    doc = {"benchmark": "fuzz_surface", "date": time.strftime("%Y-%m-%d"), "machine": f"{platform.machine()}, {os.cpu_count()} cores",
           "command": f"python benchmarks/fuzz_surface.py --cases {args.cases} --option-cases {args.option_cases} --seed {args.seed}",
           "cases": tried, "results": counts["result"], "one_line_errors": counts["one_line_error"],
           "command_lines": {c: dict(k) for c, k in per_command.items()}, "command_lines_seconds": total_options,
           "findings": len(findings), "finding_inputs": findings, "seconds": total,
           "slowest_case_s": slowest[0], "slowest_case": slowest[1]}
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    tmp_out = args.out + ".tmp"
    with open(tmp_out, "w") as fh:
        json.dump(doc, fh, indent=1)
    os.replace(tmp_out, args.out)
    return 0 if not findings else 1


if __name__ == "__main__":
    sys.exit(main())
