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
    ap.add_argument("--cases", type=int, default=300)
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
    print(f"cases tried {tried}: results {counts['result']}, one-line errors {counts['one_line_error']}, "
          f"findings {counts['finding']} ({total:.0f} s; slowest case {slowest[0]:.1f} s)")
    for f in findings[:20]:
        print("---\n" + f["input"] + "\n" + f["problem"][-600:])
    doc = {"benchmark": "fuzz_surface", "date": time.strftime("%Y-%m-%d"), "machine": f"{platform.machine()}, {os.cpu_count()} cores",
           "command": f"python benchmarks/fuzz_surface.py --cases {args.cases} --seed {args.seed}",
           "cases": tried, "results": counts["result"], "one_line_errors": counts["one_line_error"],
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
