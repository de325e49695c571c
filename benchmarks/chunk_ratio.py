"""Compression ratios of real stage-log chunks: the evidence for the reader's hostile-chunk bound.

``identification.load_log`` refuses a chunk that declares more than max(64 MiB, CHUNK_MAX_RATIO x its
compressed size) uncompressed. This writes stage logs of three kinds (noisy random walk, quantised
moves, a stage at rest: constant position and force, only the timestamps change) with zstd and lz4
at 1 MiB and 16 MiB chunks, and prints each file's largest chunk ratio (uncompressed / compressed).

    .venv/bin/python benchmarks/chunk_ratio.py [--samples 300000] [--out benchmarks/results/chunk_ratio.json]
"""

from __future__ import annotations

import argparse
import os
import struct
import sys
import tempfile

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from identification.mcap import CHUNK_MAX_RATIO, write_log  # noqa: E402
from niasa_jax.io_utils import write_json_atomic  # noqa: E402


def chunk_ratios(path: str) -> list[float]:
    """Uncompressed / compressed size of every Chunk record (top-level walk, MCAP spec layout)."""
    data = open(path, "rb").read()
    out, pos = [], 8
    while pos + 9 <= len(data) - 8:
        op, length = struct.unpack_from("<BQ", data, pos)
        if op == 6:
            usize = struct.unpack_from("<Q", data, pos + 9 + 16)[0]
            (clen,) = struct.unpack_from("<I", data, pos + 9 + 28)
            (rlen,) = struct.unpack_from("<Q", data, pos + 9 + 32 + clen)
            out.append(usize / rlen)
        pos += 9 + length
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=300_000)
    ap.add_argument("--out", default=os.path.join("benchmarks", "results", "chunk_ratio.json"))
    args = ap.parse_args(argv)
    n = args.samples
    rng = np.random.default_rng(0)
    t = np.arange(n) / 1000.0
    walk = np.cumsum(rng.normal(scale=1e-6, size=n))
    kinds = {
        "noisy": (walk, rng.normal(scale=10.0, size=n)),
        "quantised": (np.round(walk / 5e-9) * 5e-9, np.round(rng.normal(size=n), 2)),
        "at rest": (np.zeros(n), np.zeros(n)),
    }
    rows = []
    with tempfile.TemporaryDirectory() as d:
        p = os.path.join(d, "r.mcap")
        for kind, (x, f) in kinds.items():
            for comp in ("zstd", "lz4"):
                for cs in (1 << 20, 16 << 20):
                    write_log(p, t, x, f, x, chunk_size=cs, compression=comp)
                    r = chunk_ratios(p)
                    rows.append({"signals": kind, "compression": comp, "chunk_mib": cs >> 20, "max_ratio": max(r), "chunks": len(r)})
    print(f"{'signals':<10}{'codec':<6}{'chunk':>7}{'max ratio':>11}")
    for r in rows:
        print(f"{r['signals']:<10}{r['compression']:<6}{r['chunk_mib']:>5}MiB{r['max_ratio']:>10.1f}:1")
    worst = max(r["max_ratio"] for r in rows)
    print(f"largest {worst:.1f}:1; the bound {CHUNK_MAX_RATIO}:1 leaves a {CHUNK_MAX_RATIO / worst:.1f}x margin")
    write_json_atomic(args.out, {"samples": n, "rows": rows, "bound_ratio": CHUNK_MAX_RATIO, "margin": CHUNK_MAX_RATIO / worst})
    return 0


if __name__ == "__main__":
    sys.exit(main())
