"""Fleet-scale Monte Carlo on this host: throughput float64 vs float32, their agreement, memory, wall time.

Measured in one run, all on the host's CPU cores (one XLA device per core, as ``niasa`` sets up):

1. trial-steps/s of the bounded-memory engine (:func:`niasa_jax.engine.fleet.run_study`, PID and PID +
   NIASA) at 10,000 and 100,000 trials, float64 and float32 (compiled once beforehand), the best of
   ``--repeats`` (3) interleaved runs of each, and the float32/float64 ratios of the best;
2. trial-by-trial agreement of float32 and float64 settling times on the 10,000 trials (the
   criterion: within one servo period for >= 99.9 % of trials at every band >= 3 nm), next to two
   floors set by the model itself: float64 against float64 with the mass changed by one ulp, and
   against a float64 simulation of the same trials with every parameter rounded to float32 (what
   ``--precision float32`` feeds the simulator), plus the float32 - float64 difference of the mean
   settling time in units of its standard error (the statistical agreement);
3. peak resident memory (``ru_maxrss``) of ``niasa montecarlo --trials N --controller both --quiet``
   for a large N, and the whole-process wall time (and memory) of ``niasa montecarlo --trials 100000``;
4. where JAX sees a GPU: the same throughput measurement on it (float64 and float32, 100,000 and
   1,000,000 trials, chunks of ``--gpu-chunk`` trials), printed beside the CPU numbers of this run.
   Everything else (1-3) runs on the CPU devices whatever else the host has.

    .venv/bin/python benchmarks/fleet.py [--quick] [--large 200000] [--out benchmarks/results/fleet.json]

The default run takes about 8 minutes on 2 cores; ``--quick`` about one.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from niasa_jax.cli import configure_jax_host  # noqa: E402

configure_jax_host()

import jax  # noqa: E402
import numpy as np  # noqa: E402

from niasa_jax.config import load_config  # noqa: E402
import niasa_jax.engine.batch as montecarlo  # noqa: E402
from niasa_jax.engine.fleet import compare_settling, run_study, summarize_compact  # noqa: E402
from niasa_jax.engine.batch import padded_chunk_size  # noqa: E402
from niasa_jax.io_utils import write_json_atomic  # noqa: E402

CONTROLLERS = ["pid", "niasa"]
GPU_SIZES = [100_000, 1_000_000]
RSS_WRAPPER = ("import resource, subprocess, sys, time; t = time.perf_counter(); rc = subprocess.call(sys.argv[1:]); "
               "print(rc, time.perf_counter() - t, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)")


CPU = jax.local_devices(backend="cpu")


def gpu_devices() -> list:
    """The local GPUs, or [] where JAX has no GPU backend."""
    try:
        return jax.local_devices(backend="gpu")
    except RuntimeError:
        return []


def timed_run(cfg, n, seed=0, devices=CPU):
    res = run_study(cfg, CONTROLLERS, n, seed, devices=devices, keep_trials=True)
    return res, {"trials": n, "controllers": len(CONTROLLERS), "n_steps": res["n_steps"], "seconds": res["seconds"],
                 "trial_steps_per_s": res["trial_steps_per_s"], "platform": devices[0].platform, "devices": len(devices)}


def throughput(cfgs, sizes, repeats, devices=CPU, label="cpu"):
    """Best-of-``repeats`` trial-steps/s per (precision, size) on ``devices``, float64 and float32
    interleaved, every chunk shape compiled beforehand.  Returns (rows, best run per key)."""
    for c in cfgs.values():
        for n in sizes:
            run_study(c, CONTROLLERS, padded_chunk_size(c["sim"]["chunk_size"], n, len(devices)), 0, devices=devices, keep_trials=True)
    # Interleaved repeats, best of each: on a shared VM the speed of the same run jumps by up to 2x
    # from one minute to the next, and a single float64-then-float32 pair can land on either side.
    rows, runs = [], {}
    for n in sizes:
        for rep in range(repeats):
            for prec, cfg in cfgs.items():
                res, row = timed_run(cfg, n, devices=devices)
                row.update(precision=prec, repeat=rep)
                rows.append(row)
                best = runs.get((prec, n))
                if best is None or res["trial_steps_per_s"] > best["trial_steps_per_s"]:
                    runs[(prec, n)] = res
                print(f"  {label} {prec} {n:>7} trials, repeat {rep + 1}/{repeats}: {row['seconds']:7.1f} s  "
                      f"{row['trial_steps_per_s'] / 1e6:6.1f} M trial-steps/s", flush=True)
    return rows, runs


def run_with_float32_parameters(cfg, n, seed=0, fields=None, controllers=CONTROLLERS):
    """float64 simulation of the trials with float parameters rounded to float32 and back: all of
    them, or only the :class:`~niasa_jax.simulate.TrialParams` fields named in ``fields``.

    Diagnostic only: wraps :func:`niasa_jax.montecarlo.make_trial` for the duration of the call.
    """
    import jax.numpy as jnp

    orig = montecarlo.make_trial

    def rounded(study, seed_, index, dyn):
        p, info = orig(study, seed_, index, dyn)
        r = lambda t: jax.tree_util.tree_map(  # noqa: E731
            lambda a: a.astype(jnp.float32).astype(a.dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, t)
        if fields is None:
            return r(p), info
        return p._replace(**{f: r(getattr(p, f)) for f in fields}), info

    montecarlo.make_trial = rounded
    montecarlo._compiled_chunk.cache_clear()
    try:
        return run_study(cfg, controllers, n, seed, devices=CPU, keep_trials=True)
    finally:
        montecarlo.make_trial = orig
        montecarlo._compiled_chunk.cache_clear()


def mean_shift_sigmas(a, b, tol):
    """(mean_b − mean_a) / standard error of mean_a, per band, over trials settled in both."""
    out = {}
    for j, t in enumerate(tol):
        x, y = a["settle_time"][:, j].astype(float), b["settle_time"][:, j].astype(float)
        ok = np.isfinite(x) & np.isfinite(y)
        se = x[ok].std(ddof=1) / np.sqrt(ok.sum()) if ok.sum() > 1 else float("nan")
        out[f"{t:g}"] = float((y[ok].mean() - x[ok].mean()) / se) if se > 0 else None
    return out


def cli_process(args: list[str]) -> dict[str, float]:
    """Run ``niasa montecarlo ARGS`` in a fresh process: exit code, wall time [s], peak RSS [MB]."""
    niasa = [sys.executable, "-m", "niasa_jax.cli", "montecarlo", *args]
    out = subprocess.run([sys.executable, "-c", RSS_WRAPPER, *niasa], capture_output=True, text=True, check=True)
    rc, wall, kb = out.stdout.split()[-3:]
    if int(rc) != 0:
        raise RuntimeError(f"niasa montecarlo {' '.join(args)} failed with exit code {rc}")
    return {"wall_s": float(wall), "peak_rss_mb": int(kb) / 1024.0}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="2,000 / 10,000 trials, large run 20,000, whole process 10,000")
    ap.add_argument("--large", type=int, default=None, help="trials of the peak-memory run (default 200,000)")
    ap.add_argument("--out", default=os.path.join("benchmarks", "results", "fleet.json"))
    ap.add_argument("--repeats", type=int, default=3, help="interleaved timed repeats per size and precision (best counts)")
    ap.add_argument("--gpu-chunk", type=int, default=262144, help="trials per chunk on a GPU (default 262,144)")
    args = ap.parse_args(argv)
    sizes = [2000, 10000] if args.quick else [10000, 100000]
    large = args.large or (20000 if args.quick else 200000)
    whole = 10000 if args.quick else 100000

    load_start = os.getloadavg()[0]
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    print(f"{platform.node()}: {cores} cores, {len(CPU)} XLA CPU devices, {len(gpu_devices())} GPUs, jax {jax.__version__}")
    cfgs = {p: load_config(overrides={"sim": {"precision": p}}) for p in ("float64", "float32")}
    rows, runs = throughput(cfgs, sizes, args.repeats)
    ratio = {str(n): runs[("float32", n)]["trial_steps_per_s"] / runs[("float64", n)]["trial_steps_per_s"] for n in sizes}
    gpus = gpu_devices()
    gpu = None
    if gpus:
        gpu_cfgs = {p: load_config(overrides={"sim": {"precision": p, "chunk_size": args.gpu_chunk}}) for p in cfgs}
        gpu_rows, gpu_runs = throughput(gpu_cfgs, GPU_SIZES, args.repeats, devices=gpus, label="gpu")
        gpu = {"devices": [str(d) for d in gpus], "chunk_size": args.gpu_chunk, "rows": gpu_rows,
               "best": {f"{p}/{n}": r["trial_steps_per_s"] for (p, n), r in gpu_runs.items()}}

    # agreement on the smaller size's trials, and the model's own floor (float64, mass + 1 ulp)
    n_agree = sizes[0]
    tol = runs[("float64", n_agree)]["tolerances_nm"]
    ts = 1.0 / cfgs["float64"]["sim"]["servo_rate_hz"]
    agree = {c: compare_settling(runs[("float64", n_agree)]["per_trial"][c], runs[("float32", n_agree)]["per_trial"][c], tol, ts)
             for c in CONTROLLERS}
    m = cfgs["float64"]["stage"]["mass_kg"]
    bumped = load_config(overrides={"stage": {"mass_kg": float(np.nextafter(m, 2 * m))}})
    floor_run = run_study(bumped, CONTROLLERS, n_agree, 0, devices=CPU, keep_trials=True)
    floor = {c: compare_settling(runs[("float64", n_agree)]["per_trial"][c], floor_run["per_trial"][c], tol, ts)
             for c in CONTROLLERS}
    p32 = run_with_float32_parameters(cfgs["float64"], n_agree)
    p32_floor = {c: compare_settling(runs[("float64", n_agree)]["per_trial"][c], p32["per_trial"][c], tol, ts)
                 for c in CONTROLLERS}
    shift = {c: mean_shift_sigmas(runs[("float64", n_agree)]["per_trial"][c], runs[("float32", n_agree)]["per_trial"][c], tol)
             for c in CONTROLLERS}
    p32_shift = {c: mean_shift_sigmas(runs[("float64", n_agree)]["per_trial"][c], p32["per_trial"][c], tol) for c in CONTROLLERS}
    summaries = {prec: {c: summarize_compact(runs[(prec, n_agree)]["per_trial"][c], tol) for c in CONTROLLERS}
                 for prec in cfgs}
    passes = all(a["fraction"] >= 0.999 for per in agree.values() for a in per.values())

    print(f"\nthroughput (M trial-steps/s, best of {args.repeats}, {len(CONTROLLERS)} controllers, "
          f"{runs[('float64', sizes[0])]['n_steps']} servo periods per trial)")
    print(f"{'trials':>8} | {'float64':>8} | {'float32':>8} | {'f32/f64':>7}")
    for n in sizes:
        a, b = runs[("float64", n)]["trial_steps_per_s"] / 1e6, runs[("float32", n)]["trial_steps_per_s"] / 1e6
        print(f"{n:>8} | {a:8.1f} | {b:8.1f} | {ratio[str(n)]:7.2f}")
    if gpu is None:
        print("no GPU: no GPU column (a GPU host prints float64/float32 at 100,000 and 1,000,000 trials here)")
    else:
        print(f"\nGPU ({gpu['devices'][0]} x {len(gpu['devices'])}, chunks of {args.gpu_chunk}) beside this run's CPU, "
              f"M trial-steps/s, best of {args.repeats}")
        print(f"{'trials':>8} | {'GPU f64':>8} | {'GPU f32':>8} | {'CPU f64':>8} | {'CPU f32':>8}")
        for n in GPU_SIZES:
            cpu_n = runs.get(("float64", n)), runs.get(("float32", n))
            print(f"{n:>8} | {gpu['best'][f'float64/{n}'] / 1e6:8.1f} | {gpu['best'][f'float32/{n}'] / 1e6:8.1f} | " + " | ".join(
                f"{r['trial_steps_per_s'] / 1e6:8.1f}" if r else f"{'-':>8}" for r in cpu_n))
    print(f"\nsettling time within one servo period of float64 ({n_agree} trials): float32 run | float64 with "
          "mass + 1 ulp | float64 with float32-rounded parameters; mean shift from float64 [standard errors] of the\n"
          "float32 run | of the float64 run with float32-rounded parameters")
    print(f"{'tol [nm]':>8} | " + " | ".join(f"{c + ' f32':>10} | {'1 ulp':>7} | {'f32 prm':>7} | {'shift':>6} | {'prm sh':>6}"
                                           for c in CONTROLLERS))
    for t in agree[CONTROLLERS[0]]:
        print(f"{t:>8} | " + " | ".join(
            f"{100 * agree[c][t]['fraction']:9.2f}% | {100 * floor[c][t]['fraction']:6.2f}% | "
            f"{100 * p32_floor[c][t]['fraction']:6.2f}% | {shift[c][t]:6.2f} | {p32_shift[c][t]:6.2f}" for c in CONTROLLERS))
    print(f"criterion (>= 99.9 % at every band): {'PASS' if passes else 'FAIL'}")

    print(f"\nwhole process: niasa montecarlo --trials {whole} ...", flush=True)
    whole_run = cli_process(["--trials", str(whole), "--quiet"])
    print(f"  {whole_run['wall_s']:.1f} s, peak RSS {whole_run['peak_rss_mb']:.0f} MB")
    print(f"peak memory: niasa montecarlo --trials {large} --controller both --quiet ...", flush=True)
    large_run = cli_process(["--trials", str(large), "--controller", "both", "--quiet"])
    print(f"  {large_run['wall_s']:.1f} s, peak RSS {large_run['peak_rss_mb']:.0f} MB")

    write_json_atomic(args.out, {
        "host": platform.node(), "cores": cores, "devices": len(CPU), "jax": jax.__version__,
        "command": "python benchmarks/fleet.py " + " ".join(sys.argv[1:]),
        "machine": {"loadavg_start": [load_start], "loadavg_end": [os.getloadavg()[0]]},
        "throughput": rows, "throughput_best_of": args.repeats, "ratio_float32_over_float64": ratio, "gpu": gpu,
        "agreement_trials": n_agree, "agreement_float32_vs_float64": agree, "agreement_floor_float64_mass_1ulp": floor,
        "agreement_float64_with_float32_parameters": p32_floor, "mean_shift_float32_in_standard_errors": shift,
        "mean_shift_float64_with_float32_parameters_in_standard_errors": p32_shift,
        "summaries_agreement_trials": summaries,
        "criterion": {"window_servo_periods": 1, "min_fraction": 0.999, "pass": passes},
        "whole_process": {"trials": whole, **whole_run}, "peak_memory": {"trials": large, **large_run},
    })
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
