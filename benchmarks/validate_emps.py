"""`niasa validate` on EMPS: closed-loop replay of the estimation set with our fit and with the published parameters.

Runs, in fresh processes, the two commands of docs/validate.md::

    niasa identify data/emps.mcap --out DIR/emps-nominal.json --no-plot
    niasa validate data/emps.mcap --nominal DIR/emps-nominal.json --controller data/emps-controller.toml \
        --compare published --out DIR/emps-validate --no-plot

and keeps the fit's parameters (value and whether identified) and both replays' errors from
``validate.json``.  Writes benchmarks/results/validate_emps.json (temp file, then rename).

    .venv/bin/python benchmarks/validate_emps.py
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def niasa(*args: str) -> float:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "niasa_jax.cli", *args], check=True, cwd=ROOT, env=env)
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", type=Path, default=ROOT / "data" / "emps.mcap")
    ap.add_argument("--controller", type=Path, default=ROOT / "data" / "emps-controller.toml")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "validate_emps.json")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        nom, val = Path(tmp) / "emps-nominal.json", Path(tmp) / "emps-validate"
        t_identify = niasa("identify", str(args.log), "--out", str(nom), "--no-plot")
        t_validate = niasa("validate", str(args.log), "--nominal", str(nom), "--controller", str(args.controller),
                           "--compare", "published", "--out", str(val), "--no-plot")
        fit = json.loads(nom.read_text())
        v = json.loads((val / "validate.json").read_text())
    res = {"command": "python benchmarks/validate_emps.py", "date": dt.datetime.now(dt.timezone.utc).date().isoformat(),
           "host": platform.node(), "cores": os.cpu_count(), "load_average": list(os.getloadavg()),  # 1/5/15 min
           "identify_wall_s": t_identify, "validate_wall_s": t_validate,
           "fit": {k: {"value": p["value"], "identified": p.get("identified")} for k, p in fit["parameters"].items()},
           "nominal_reason": fit["nominal"].get("reason"), "validate": v}
    from niasa_jax.io_utils import replace_in_strings, write_json_atomic

    res = replace_in_strings(res, {str(ROOT): "<repo>", str(tmp): "<tmp>"})  # no machine's paths in the results
    write_json_atomic(args.out, res)
    print(json.dumps(v.get("errors"), indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
