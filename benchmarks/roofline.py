"""The batch engine against an honest roof: a hand-vectorised kernel of the same model, and the machine's peak.

In one process, on the default study (Dahl plant, 61 pm encoder with its play operator, cycloidal
profile, acceleration feedforward with per-trial mass error, all six bands, 4 Verlet substeps, PID
and PID + NIASA), float64 and float32:

1. agreement of the hand kernel (``benchmarks/roofline_kernel.py``, Numba) with the engine, by the
   bounds the NumPy reference is held to (ideal encoder: final positions to 1e-15 m and identical
   settling samples; 61 pm encoder: statistical);
2. the floating-point operations and ``exp`` calls of one trial-step, counted by running the
   kernel's own scalar code on counting numbers, and the machine's measured multiply-add peak;
3. steady-state trial-steps per second (trials × servo periods / wall time) of the engine
   (``niasa_jax.montecarlo.run_trials``, compiled beforehand: compilation is excluded) and of the
   kernel on the same trials, interleaved, best of ``--repeats``; CPU seconds are recorded too (on a
   shared machine they are steadier than the wall clock);
4. the ratios: engine / kernel, each as a fraction of the peak (counted flops × rate / peak), and
   float32 / float64;
5. with ``--no-fma``, also the kernel compiled without FMA contraction (as XLA:CPU emits the
   engine: every ``a·b + c`` a multiply and a rounded add), interleaved with the other two.

    pip install -e '.[bench]'                      # Numba
    python benchmarks/roofline.py                  # 100,000 trials, 1 s records (~10 min on 2 cores)
    python benchmarks/roofline.py --quick          # 16,384 trials, 0.5 s records
    python benchmarks/roofline.py --no-fma         # + the kernel without FMA contraction

Prints a table and writes ``benchmarks/results/roofline.json``.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

import roofline_kernel as rk  # noqa: E402  (sets Numba's CPU features before Numba starts)
from niasa_jax.cli import configure_jax_host  # noqa: E402

configure_jax_host()

import jax  # noqa: E402
import numpy as np  # noqa: E402

from niasa_jax.config import load_config  # noqa: E402
from niasa_jax.io_utils import write_json_atomic  # noqa: E402
from niasa_jax.engine.batch import build_study, padded_chunk_size, run_trials, sample_params  # noqa: E402

CONTROLLERS = ("pid", "niasa")
PRECISIONS = ("float64", "float32")
Q = 61e-12


def agreement(record_s: float, n: int) -> dict[str, dict[str, float]]:
    """Kernel against engine on ``n`` trials (float64), ideal and 61 pm encoder, both controllers."""
    out = {}
    for q in (0.0, Q):
        cfg = load_config(overrides={"sim": {"record_s": record_s}, "stage": {"encoder_resolution_m": q}})
        tol = np.asarray(cfg["sim"]["tolerances_nm"], dtype=float) * 1e-9
        for c in CONTROLLERS:
            study, dyn = build_study(cfg, c)
            idx = np.arange(n)
            eng = run_trials(study, dyn, tol, 0, idx)
            p, _ = sample_params(study, dyn, 0, idx)
            ker = rk.simulate_kernel(p, tol, study.n_steps, study.substeps, c)
            d = np.abs(ker["final_position"] - eng["final_position"])
            same = ker["settle_index"] == eng["settle_index"]
            out[f"{c} q={q * 1e12:g}pm"] = {
                "max_abs_final_position_diff_m": float(d.max()), "settle_index_identical_fraction": float(same.mean()),
                "median_settle_diff_ms": float(np.median(np.abs(ker["settle_index"] - eng["settle_index"])) / 8.0),
                "reversals_identical_fraction": float(np.mean(ker["reversals"] == eng["reversals"]))}
    return out


def timed(fn) -> tuple[float, float]:
    c0, t0 = time.process_time(), time.perf_counter()
    fn()
    return time.perf_counter() - t0, time.process_time() - c0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=100_000)
    ap.add_argument("--record-s", type=float, default=None, help="record length [s] (default: the study's 1 s)")
    ap.add_argument("--repeats", type=int, default=3, help="interleaved timed repeats (best counts)")
    ap.add_argument("--quick", action="store_true", help="16,384 trials, 0.5 s records, 2 repeats")
    ap.add_argument("--precisions", default=",".join(PRECISIONS))
    ap.add_argument("--controllers", default=",".join(CONTROLLERS))
    ap.add_argument("--agreement-trials", type=int, default=512)
    ap.add_argument("--no-fma", action="store_true", help="also time the kernel compiled without FMA contraction")
    ap.add_argument("--out", default=os.path.join("benchmarks", "results", "roofline.json"))
    args = ap.parse_args(argv)
    if args.quick:
        args.trials, args.record_s, args.repeats = 16_384, args.record_s or 0.5, min(args.repeats, 2)
    precisions = args.precisions.split(",")
    controllers = args.controllers.split(",")
    cores = len(os.sched_getaffinity(0))
    load0 = os.getloadavg()
    print(f"{platform.node()}: {cores} cores, {jax.local_device_count()} XLA devices, jax {jax.__version__}, "
          f"numba {rk.numba_version()}, load average {load0[0]:.1f}")

    agree = agreement(0.4, args.agreement_trials)
    print(f"\nkernel vs engine, {args.agreement_trials} trials (float64, 0.4 s records):")
    for k, a in agree.items():
        print(f"  {k:>16}: max |dx| {a['max_abs_final_position_diff_m']:.1e} m, settling samples identical "
              f"{100 * a['settle_index_identical_fraction']:.1f} %, median difference {a['median_settle_diff_ms']:.2f} ms")

    ops = {c: rk.count_ops(c) for c in controllers}
    core_peak = {p: rk.peak_flops(np.dtype(p)) for p in precisions}
    peak = {p: cores * core_peak[p] for p in precisions}
    print("\nper trial-step (counted on the kernel's code): " + "; ".join(
        f"{c}: {o['flops']} flops ({o['exp']} exp x {o['flops_per_exp']}), {o['compare']} compares, {o['select']} selects"
        for c, o in ops.items()))
    print("measured multiply-add peak (one core's best x cores): " + ", ".join(
        f"{p} {peak[p] / 1e9:.0f} Gflop/s" for p in precisions))

    over = {"sim": {"record_s": args.record_s}} if args.record_s else {}
    rows = {}
    setups = {}
    for prec in precisions:
        cfg = load_config(overrides={"sim": {**over.get("sim", {}), "precision": prec}})
        tol = np.asarray(cfg["sim"]["tolerances_nm"], dtype=float) * 1e-9
        for c in controllers:
            study, dyn = build_study(cfg, c)
            idx = np.arange(args.trials)
            chunk = padded_chunk_size(cfg["sim"]["chunk_size"], args.trials, jax.local_device_count())
            run_trials(study, dyn, tol, 1, idx[:chunk], chunk_size=cfg["sim"]["chunk_size"])  # compile the timed shape
            p, _ = sample_params(study, dyn, 1, idx)
            dtype = np.dtype(prec)
            _, lanes = rk.kernel_for(dtype, c)
            rk.simulate_kernel(p, tol, 8, study.substeps, c, dtype=dtype)  # compile
            if args.no_fma:
                rk.simulate_kernel(p, tol, 8, study.substeps, c, dtype=dtype, contract=False)
            prepared = rk.prepare(p, tol, study.n_steps, c, dtype, lanes)
            setups[(prec, c)] = (study, dyn, tol, idx, p, prepared, cfg["sim"]["chunk_size"], dtype)
    for rep in range(args.repeats):
        for (prec, c), (study, dyn, tol, idx, p, prepared, chunk_size, dtype) in setups.items():
            steps = len(idx) * study.n_steps
            te, ce = timed(lambda: run_trials(study, dyn, tol, 1, idx, chunk_size=chunk_size))
            tk, ck = timed(lambda: rk.simulate_kernel(p, tol, study.n_steps, study.substeps, c, dtype=dtype, prepared=prepared))
            r = rows.setdefault((prec, c), {"precision": prec, "controller": c, "trials": len(idx), "n_steps": study.n_steps,
                                            "engine": [], "kernel": []})
            if args.no_fma:
                tn, cn = timed(lambda: rk.simulate_kernel(p, tol, study.n_steps, study.substeps, c, dtype=dtype,
                                                          prepared=prepared, contract=False))
                r.setdefault("kernel_no_fma", []).append({"seconds": tn, "cpu_seconds": cn, "trial_steps_per_s": steps / tn,
                                                          "trial_steps_per_cpu_s": steps / cn})
            r["engine"].append({"seconds": te, "cpu_seconds": ce, "trial_steps_per_s": steps / te,
                                "trial_steps_per_cpu_s": steps / ce})
            r["kernel"].append({"seconds": tk, "cpu_seconds": ck, "trial_steps_per_s": steps / tk,
                                "trial_steps_per_cpu_s": steps / ck})
            print(f"  repeat {rep + 1}/{args.repeats} {prec} {c:>5}: engine {steps / te / 1e6:6.1f} M/s, "
                  f"kernel {steps / tk / 1e6:6.1f} M/s (CPU: {steps / ce / 1e6:6.1f} / {steps / ck / 1e6:6.1f} M/cpu-s)",
                  flush=True)
    load1 = os.getloadavg()

    for (prec, c), r in rows.items():
        for k in ("engine", "kernel", "kernel_no_fma")[:3 if args.no_fma else 2]:
            r[f"{k}_best"] = max(x["trial_steps_per_s"] for x in r[k])
            r[f"{k}_best_cpu"] = max(x["trial_steps_per_cpu_s"] for x in r[k])
        o = ops[c]
        r["flops_per_trial_step"] = o["flops"]
        r["exp_per_trial_step"] = o["exp"]
        r["peak_flops"] = peak[prec]
        r["roof_trial_steps_per_s"] = peak[prec] / o["flops"]
        r["engine_over_kernel"] = r["engine_best"] / r["kernel_best"]
        r["engine_over_kernel_cpu"] = r["engine_best_cpu"] / r["kernel_best_cpu"]
        if args.no_fma:
            r["engine_over_kernel_no_fma"] = r["engine_best"] / r["kernel_no_fma_best"]
            r["engine_over_kernel_no_fma_cpu"] = r["engine_best_cpu"] / r["kernel_no_fma_best_cpu"]
            r["kernel_no_fma_over_kernel"] = r["kernel_no_fma_best"] / r["kernel_best"]
        r["engine_fraction_of_peak"] = r["engine_best"] / r["roof_trial_steps_per_s"]
        r["kernel_fraction_of_peak"] = r["kernel_best"] / r["roof_trial_steps_per_s"]
        # per CPU-second against one core's peak: steadier where other work shares the cores
        r["engine_fraction_of_core_peak_per_cpu_s"] = r["engine_best_cpu"] * o["flops"] / core_peak[prec]
        r["kernel_fraction_of_core_peak_per_cpu_s"] = r["kernel_best_cpu"] * o["flops"] / core_peak[prec]

    print(f"\n{args.trials} trials, {next(iter(rows.values()))['n_steps']} servo periods; M trial-steps/s, best of "
          f"{args.repeats} (per CPU-second in brackets); peak = measured multiply-add peak / counted flops; "
          "%peak per CPU-second against one core's peak in brackets")
    head = (f"{'precision':>9} | {'ctrl':>5} | {'engine':>15} | {'kernel':>15} | {'engine/kernel':>15} | "
            f"{'flops':>5} | {'peak':>6} | {'engine':>11} | {'kernel':>11}")
    print(head + "\n" + f"{'':>9} | {'':>5} | {'':>15} | {'':>15} | {'':>15} | {'/step':>5} | {'M/s':>6} | {'%peak':>11} | {'%peak':>11}")
    print("-" * len(head))
    for r in rows.values():
        print(f"{r['precision']:>9} | {r['controller']:>5} | {r['engine_best'] / 1e6:6.1f} ({r['engine_best_cpu'] / 1e6:6.1f}) | "
              f"{r['kernel_best'] / 1e6:6.1f} ({r['kernel_best_cpu'] / 1e6:6.1f}) | {r['engine_over_kernel']:6.2f} "
              f"({r['engine_over_kernel_cpu']:6.2f}) | {r['flops_per_trial_step']:>5} | {r['roof_trial_steps_per_s'] / 1e6:6.0f} | "
              f"{100 * r['engine_fraction_of_peak']:4.0f}% ({100 * r['engine_fraction_of_core_peak_per_cpu_s']:3.0f}%) | "
              f"{100 * r['kernel_fraction_of_peak']:4.0f}% ({100 * r['kernel_fraction_of_core_peak_per_cpu_s']:3.0f}%)")
    if args.no_fma:
        for r in rows.values():
            print(f"{r['precision']:>9} | {r['controller']:>5} | kernel without FMA contraction "
                  f"{r['kernel_no_fma_best'] / 1e6:6.1f} ({r['kernel_no_fma_best_cpu'] / 1e6:6.1f}) M/s = "
                  f"{r['kernel_no_fma_over_kernel']:.2f} of the kernel; engine / it {r['engine_over_kernel_no_fma']:.2f} "
                  f"({r['engine_over_kernel_no_fma_cpu']:.2f})")
    f32_over_f64 = {}
    if set(PRECISIONS) <= set(precisions):
        for c in controllers:
            a, b = rows[("float64", c)], rows[("float32", c)]
            f32_over_f64[c] = {k: b[f"{k}_best"] / a[f"{k}_best"] for k in ("engine", "kernel")}
            print(f"float32 / float64, {c}: engine {f32_over_f64[c]['engine']:.2f}x, kernel {f32_over_f64[c]['kernel']:.2f}x")
    print(f"load average {load0[0]:.1f} before, {load1[0]:.1f} after (the machine is shared)")
    write_json_atomic(args.out, {
        "benchmark": "roofline", "host": platform.node(), "cores": cores, "devices": jax.local_device_count(),
        "jax": jax.__version__, "numba": rk.numba_version(), "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "load_average": {"before": load0, "after": load1}, "trials": args.trials, "repeats": args.repeats,
        "agreement_trials": args.agreement_trials, "agreement": agree, "ops_per_trial_step": ops,
        "peak_flops": peak, "peak_flops_one_core": core_peak, "rows": list(rows.values()), "float32_over_float64": f32_over_f64,
    })
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
