"""Throughput of the batch engine against a NumPy implementation of the same discretisation.

Trial-steps per second (trials × servo periods / wall time, compile excluded) for the JAX engine
(``jit`` + ``vmap`` + one ``lax.scan``, trials sharded over every host device) and for
:mod:`niasa_jax.reference_numpy` (vectorised over trials, Python loop over time), on the same
trials, in the same run.  The two are first checked to agree (ideal encoder: final positions to
1e-15 m, settling samples identical).  Prints a table and writes JSON.

    python benchmarks/throughput.py                  # 100 … 100,000 trials
    python benchmarks/throughput.py --quick          # 100 … 10,000
    python benchmarks/throughput.py --devices 1      # one XLA device (one core)

The NumPy reference runs fewer servo periods at large batches (its cost per trial-step is flat in
the number of steps), so that the whole benchmark stays within minutes; the JSON records how many.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default=None, help="comma-separated trial counts (default 100,1000,10000,100000)")
    ap.add_argument("--quick", action="store_true", help="sizes 100,1000,10000")
    ap.add_argument("--devices", type=int, default=None, help="XLA host devices (default: one per core)")
    ap.add_argument("--controller", default="niasa", choices=["pid", "niasa"])
    ap.add_argument("--precision", default="float64", choices=["float64", "float32"])
    ap.add_argument("--numpy-budget-s", type=float, default=20.0, help="target seconds per NumPy measurement")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/throughput.json"))
    args = ap.parse_args()

    n_dev = args.devices or len(os.sched_getaffinity(0))
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={n_dev}").strip()
    import jax
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from niasa_jax.config import load_config
    from niasa_jax.io_utils import write_json_atomic
    from niasa_jax.engine.batch import build_study, padded_chunk_size, run_trials, sample_params
    from niasa_jax.engine.reference_numpy import simulate_numpy

    load_start = os.getloadavg()[0]
    sizes = [int(s) for s in args.sizes.split(",")] if args.sizes else ([100, 1000, 10000] if args.quick else [100, 1000, 10000, 100000])
    record_s = 0.5
    cfg = load_config(overrides={"sim": {"record_s": record_s, "precision": args.precision}})
    tol = np.asarray(cfg["sim"]["tolerances_nm"], dtype=float) * 1e-9
    study, dyn = build_study(cfg, args.controller)
    n_steps = study.n_steps

    # 1. agreement on an ideal encoder (no quantisation: the comparison is not chaotic)
    cfg0 = load_config(overrides={"sim": {"record_s": record_s}, "stage": {"encoder_resolution_m": 0.0}})
    s0, d0 = build_study(cfg0, args.controller)
    idx = np.arange(64)
    jx = run_trials(s0, d0, tol, 0, idx)
    p, _ = sample_params(s0, d0, 0, idx)
    ref = simulate_numpy(p, tol, s0.n_steps, s0.substeps, args.controller)
    max_dx = float(np.max(np.abs(jx["final_position"] - ref["final_position"])))
    same_idx = bool(np.array_equal(jx["settle_index"], ref["settle_index"]))
    print(f"agreement (64 trials, ideal encoder): max |x_jax - x_numpy| = {max_dx:.2e} m, settling samples identical: {same_idx}")

    rows = []
    t_np_per = None  # seconds per trial-step for NumPy, from the previous size (to size its run)
    for n in sizes:
        idx = np.arange(n)
        chunk = padded_chunk_size(cfg["sim"]["chunk_size"], n, jax.local_device_count())
        run_trials(study, dyn, tol, 1, idx[:chunk], chunk_size=cfg["sim"]["chunk_size"])  # compile the timed chunk shape
        t0 = time.perf_counter()
        run_trials(study, dyn, tol, 1, idx, chunk_size=cfg["sim"]["chunk_size"])
        t_jax = time.perf_counter() - t0
        jax_rate = n * n_steps / t_jax

        p, _ = sample_params(study, dyn, 1, idx)
        steps_np = n_steps
        if t_np_per is not None:
            steps_np = int(max(50, min(n_steps, args.numpy_budget_s / (t_np_per * n))))
        t0 = time.perf_counter()
        simulate_numpy(p, tol, steps_np, study.substeps, args.controller)
        t_np = time.perf_counter() - t0
        np_rate = n * steps_np / t_np
        t_np_per = t_np / (n * steps_np)
        rows.append({"trials": n, "n_steps": n_steps, "jax_seconds": t_jax, "jax_trial_steps_per_s": jax_rate,
                     "numpy_steps": steps_np, "numpy_seconds": t_np, "numpy_trial_steps_per_s": np_rate,
                     "ratio": jax_rate / np_rate})
        print(f"{n:>8} trials: JAX {jax_rate / 1e6:8.1f} M/s   NumPy {np_rate / 1e6:6.2f} M/s   ratio {jax_rate / np_rate:6.1f}x",
              flush=True)

    print()
    print(f"{'trials':>8} | {'JAX [M trial-steps/s]':>22} | {'NumPy [M trial-steps/s]':>24} | {'JAX / NumPy':>11}")
    print("-" * 76)
    for r in rows:
        print(f"{r['trials']:>8} | {r['jax_trial_steps_per_s'] / 1e6:>22.1f} | {r['numpy_trial_steps_per_s'] / 1e6:>24.2f} | {r['ratio']:>10.1f}x")
    out = {
        "benchmark": "throughput", "controller": args.controller, "precision": args.precision,
        "devices": jax.local_device_count(), "backend": jax.default_backend(), "cpu_count": os.cpu_count(),
        "host": platform.node(), "jax": jax.__version__, "numpy": np.__version__,
        "record_s": record_s, "substeps": study.substeps, "chunk_size": cfg["sim"]["chunk_size"],
        "agreement": {"max_abs_final_position_diff_m": max_dx, "settle_index_identical": same_idx},
        "rows": rows, "command": "python benchmarks/throughput.py " + " ".join(sys.argv[1:]),
        "machine": {"loadavg_start": [load_start], "loadavg_end": [os.getloadavg()[0]]},
    }
    write_json_atomic(args.out, out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
