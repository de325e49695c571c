"""Stage logs of the independent simulator (``tests/independent_sim.py``) as MCAP files, cached.

The identification benchmarks (``identify_accuracy.py``, ``identify_coverage.py``) fit logs that
this project's own simulator did not write.  A log is described by a :class:`LogSpec` (its truth,
move schedule and seed); :func:`make_logs` simulates the missing ones in batches (vectorised over
trials) and writes each with ``identification.write_log`` (the writer the tests validate
against the official MCAP decoders), the truth in its metadata, into a cache directory keyed by
the spec, so that a rerun only fits.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))

import independent_sim as S  # noqa: E402

CACHE = os.path.join(HERE, ".cache", "independent_logs")
#: Batches at least this large are simulated vectorised; smaller ones one trial at a time (measured:
#: 0.4 ms per servo period for one trial on Python floats, 13-16 ms for a NumPy batch of 10-160).
BATCH_MIN = 48


@dataclasses.dataclass(frozen=True)
class LogSpec:
    truth: S.Truth
    schedule: str = "settle"  # "settle" (settle_and_dwell) or "micro" (micro_moves)
    seed: int = 0
    moves: int = 24

    def key(self) -> str:
        blob = json.dumps({"truth": dataclasses.asdict(self.truth), "schedule": self.schedule, "seed": self.seed, "moves": self.moves},
                          sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    def path(self, cache: str = CACHE) -> str:
        return os.path.join(cache, f"{self.truth.friction}-{self.schedule}-{self.seed}-{self.key()}.mcap")

    def make_schedule(self) -> S.Schedule:
        rng = np.random.default_rng([self.seed, 7])
        if self.schedule == "settle":
            return S.settle_and_dwell(rng, n_moves=self.moves)
        if self.schedule == "micro":
            return S.micro_moves(rng, n_moves=self.moves, servo_rate=self.truth.servo_rate)
        raise ValueError(self.schedule)


def make_logs(specs: list[LogSpec], cache: str = CACHE, verbose: bool = True) -> list[str]:
    """Paths of the specs' MCAP logs, simulating (batched by friction law and timing) the missing."""
    from identification.mcap import write_log

    os.makedirs(cache, exist_ok=True)
    missing = list({s.path(cache): s for s in specs if not os.path.exists(s.path(cache))}.values())  # each log once
    groups: dict[tuple, list[LogSpec]] = {}
    for s in missing:
        t = s.truth
        groups.setdefault((t.friction, t.force_timing, t.servo_rate, t.substeps, t.actuator_tau_s, t.n_elements, t.encoder_side,
                           t.load_cell, t.transmission_stiffness > 0), []).append(s)  # what a batch must share
    for key, group in groups.items():
        t0 = time.perf_counter()
        if len(group) >= BATCH_MIN:
            res = S.simulate([g.truth for g in group], [g.make_schedule() for g in group], [g.seed for g in group])
            trials = [S.trial(res, i) for i in range(len(group))]
        else:  # the one-trial path runs on Python floats: ~30x faster per trial than a small NumPy batch
            trials = (S.simulate(g.truth, g.make_schedule(), g.seed) for g in group)
        for g, tr in zip(group, trials):
            meta = dict(tr["metadata"])
            meta["truth"] = {**meta["truth"], "schedule": g.schedule}
            write_log(g.path(cache), tr["t"], tr["position"], tr["force"], tr["command"], metadata=meta)
        if verbose:
            print(f"simulated {len(group)} log(s) {key[:2]} in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return [s.path(cache) for s in specs]
