"""Section V settling times (Table I): massless and with mass, τ_d = 4 and 10 ms, the ideal τ_d ln(e0/tol).

What docs/paper.md's "Numbers" table shows: ``niasa_jax.studies.error_dynamics.error_dynamics_results``
(RK4, h = 10 µs, the automatic horizon) for δ ∈ {−0.5, 0, 0.5, 1} at τ_d = 4 ms and δ ∈ {−0.5, 0} at
τ_d = 10 ms, tolerances 1, 3, 10 nm, and the ideal response's settling times.  Deterministic (no
seed).  Writes benchmarks/results/paper_section5.json (temp file, then rename).

    .venv/bin/python benchmarks/paper_section5.py
"""

from __future__ import annotations

import datetime as dt
import math
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

from niasa_jax.studies.error_dynamics import TableI, error_dynamics_results  # noqa: E402

GRID = {"4": ["-0.5", "0", "0.5", "1"], "10": ["-0.5", "0"]}
TOLS = ["1", "3", "10"]


def main() -> int:
    t0 = time.perf_counter()
    p = TableI()
    cases = []
    for tau, deltas in GRID.items():
        r = error_dynamics_results(deltas, float(tau), TOLS)
        ideal = {t: float(tau) * math.log(abs(p.e0) / (float(t) * 1e-9)) for t in TOLS}
        cases.append({"tau_ms": float(tau), "deltas": deltas, "massless": r["massless"], "with_mass": r["with_mass"],
                      "ideal_ms": ideal})
        print(f"tau_d {tau} ms: {r}")
    res = {"command": "python benchmarks/paper_section5.py", "date": dt.datetime.now(dt.timezone.utc).date().isoformat(),
           "host": platform.node(), "cores": os.cpu_count(), "e0_nm": p.e0 * 1e9, "dt_s": 1e-5, "tolerances_nm": TOLS,
           "cases": cases, "wall_s": time.perf_counter() - t0}
    out = ROOT / "benchmarks" / "results" / "paper_section5.json"
    from niasa_jax.io_utils import write_json_atomic

    write_json_atomic(out, res)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
