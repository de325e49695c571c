"""What one scan step of the batch engine costs in XLA's optimised HLO: fusions, vector operations, array reads.

Compiles the chunk program of the default study (both controllers, ``--precision``) exactly as
``niasa montecarlo`` runs it and counts, in the body of the time loop (``--unroll`` servo periods
per trip, 2 by default): the loop fusions, conditionals and copies; the elementwise operations on
arrays of the vectorised block inside those fusions (by kind; broadcasts, slices and parameters not
counted); the block-sized arrays the fusions read; and how many of the operations sit in the
fusions that evaluate ``exp`` (the Dahl updates).  These are the numbers behind docs/fleet.md "Speed
scale" (what the scan body does per trial-step and what limits it).

    python benchmarks/hlo_counts.py                     # float64
    python benchmarks/hlo_counts.py --precision float32

Prints a table and writes ``benchmarks/results/hlo_counts.json``.
"""

from __future__ import annotations

import argparse
import collections
import os
import re
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from niasa_jax.cli import configure_jax_host  # noqa: E402

configure_jax_host(compile_cache=False)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from niasa_jax.config import load_config  # noqa: E402
from niasa_jax.io_utils import write_json_atomic  # noqa: E402
from niasa_jax.engine.batch import _compiled_chunk, local_mesh, block_size, build_study, max_block_for  # noqa: E402

NOT_COUNTED = {"parameter", "broadcast", "constant", "bitcast", "slice", "dynamic-slice", "reshape"}


def computations(hlo: str) -> dict[str, list[str]]:
    """Instruction lines of every computation of an HLO module's text, by name."""
    comps: dict[str, list[str]] = {}
    cur = None
    for line in hlo.splitlines():
        if line and not line.startswith(" ") and line.endswith("{"):
            cur = (line.split(" ")[1] if line.startswith("ENTRY") else line.split(" ")[0]).lstrip("%")
            comps[cur] = []
        elif cur is not None:
            comps[cur].append(line)
    return comps


def scan_body_counts(hlo: str, block: int, n_trips: int) -> dict:
    """Counts of the while body that runs ``n_trips`` times (the scan over servo periods)."""
    comps = computations(hlo)
    bodies = [b for b, n in re.findall(r'body=%([\w.\-]+)[^\n]*known_trip_count":\{"n":"(\d+)"', hlo) if int(n) == n_trips]
    if len(bodies) != 1:
        raise SystemExit(f"expected one while loop of {n_trips} trips in the optimised HLO, found {len(bodies)}")
    vec = re.compile(r"\w+\[%d[\],]" % block)
    ops: collections.Counter = collections.Counter()
    kinds: collections.Counter = collections.Counter()
    reads = exp_ops = 0
    for line in comps[bodies[0]]:
        m = re.search(r"= \S+ ([\w\-]+)\(", line)
        if not m:
            continue
        kinds[m.group(1)] += 1
        call = re.search(r" fusion\(.*calls=%([\w.\-]+)", line)
        if not call:
            continue
        own: collections.Counter = collections.Counter()
        for inner in comps[call.group(1)]:
            mm = re.search(r"= (\S+) ([\w\-]+)\(", inner)
            if not mm:
                continue
            if mm.group(2) == "parameter" and vec.match(mm.group(1)):
                reads += 1
            elif mm.group(2) not in NOT_COUNTED and vec.match(mm.group(1)):
                own[mm.group(2)] += 1
        ops += own
        if own["exponential"] or own["shift-left"]:  # jnp.exp (float32) or friction.dahl.exp_neg (float64)
            exp_ops += sum(own.values())
    return {"fusions": kinds["fusion"], "conditionals": kinds["conditional"], "copies": kinds["copy"],
            "vector_ops": sum(ops.values()), "vector_ops_in_exp_fusions": exp_ops, "array_reads": reads,
            "ops_by_kind": dict(ops.most_common())}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--precision", default="float64", choices=("float64", "float32"))
    ap.add_argument("--chunk", type=int, default=16384, help="chunk size compiled (its block width is what runs)")
    ap.add_argument("--out", default=os.path.join("benchmarks", "results", "hlo_counts.json"))
    args = ap.parse_args(argv)
    cfg = load_config(overrides={"sim": {"precision": args.precision}})
    tol = jnp.asarray(np.asarray(cfg["sim"]["tolerances_nm"], dtype=float) * 1e-9)
    mesh = local_mesh(None)
    P = jax.sharding.PartitionSpec
    sharded = jax.sharding.NamedSharding(mesh, P("trials"))
    replicated = jax.sharding.NamedSharding(mesh, P())
    per_device = args.chunk // mesh.devices.size
    block = block_size(per_device, max_block_for(args.precision))
    out = {"precision": args.precision, "block": block, "devices": int(mesh.devices.size), "jax": jax.__version__,
           "xla_flags": os.environ.get("XLA_FLAGS", ""), "controllers": {}}
    for controller in ("pid", "niasa"):
        study, dyn = build_study(cfg, controller)
        fn = _compiled_chunk(study, mesh)
        a = (jax.device_put(jnp.uint32(0), replicated), jax.device_put(jnp.arange(args.chunk, dtype=jnp.uint32), sharded),
             jax.device_put(dyn, replicated), jax.device_put(tol, replicated))
        hlo = jax.jit(fn).lower(*a).compile().as_text()
        c = scan_body_counts(hlo, block, study.n_steps // study.unroll)
        c["servo_periods_per_trip"] = study.unroll
        out["controllers"][controller] = c
        print(f"{args.precision} {controller:>5}, block {block}, per {study.unroll} servo periods: {c['fusions']} loop fusions, "
              f"{c['conditionals']} conditionals, {c['copies']} copies; {c['vector_ops']} vector operations "
              f"({c['vector_ops_in_exp_fusions']} in the exp fusions), {c['array_reads']} array reads")
    write_json_atomic(args.out, out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
