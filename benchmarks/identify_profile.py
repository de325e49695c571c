"""Where a warm ``identification.identify`` of a 1,000,000-sample log spends its CPU: per stage, the
share that is Python, NumPy, JAX/XLA and decompression.

    nice -n 10 .venv/bin/python benchmarks/identify_profile.py [--samples 1000000] [--out benchmarks/results/identify_profile.json]

simulates the first log of ``benchmarks/identify_speed.py`` (8 kHz, σ 8 N/µm), identifies it once
(every program compiles), then twice more with its defaults, split into the stages of that
benchmark (:class:`identify_speed.StageClock`, nested calls counting for the innermost stage):

* an identify with no profiler: wall and CPU seconds (``time.process_time``, all threads) per stage;
* an identify under ``cProfile``, one profiler per stage (switched at each stage's entry and exit),
  whose own time per function (``tottime``) is summed by where the function lives: JAX and jaxlib
  (dispatch, transfers, and the time a host call waits for an XLA program: the XLA share), NumPy
  (its Python wrappers and C functions), zstandard / zlib (the MCAP chunks' decompression and
  CRC), and the rest (Python: this package's own code, the standard library).  cProfile's own
  overhead lands on the Python share (it costs per Python call), so the shares are of the profiled
  run and the Python one an upper bound.
"""

from __future__ import annotations

import argparse
import contextlib
import cProfile
import os
import pstats
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import identify_speed as speed  # noqa: E402  (sets up JAX as that benchmark does)

from niasa_jax.io_utils import write_json_atomic  # noqa: E402

CATEGORIES = ("Python", "NumPy", "JAX/XLA", "decompression")


def category(key: tuple) -> str:
    """Where a cProfile entry ``(file, line, name)`` lives."""
    file, _, name = key
    if "/jax/" in file or "/jaxlib/" in file or "jaxlib" in name or "'jax" in name:
        return "JAX/XLA"
    if "/numpy/" in file or "numpy" in name:
        return "NumPy"
    if "zstandard" in name or "zlib" in name or "/zstandard/" in file:
        return "decompression"
    return "Python"


class ProfiledClock(speed.StageClock):
    """:class:`identify_speed.StageClock` with CPU seconds per stage and, when ``profile`` is on, one
    ``cProfile.Profile`` per stage (the running stage's profiler enabled, its parent's paused)."""

    def __init__(self):
        super().__init__()
        self.profile = False
        self.cpu_stage: dict[str, float] = {}
        self.profilers: dict[str, cProfile.Profile] = {}

    def reset(self) -> None:
        super().reset()
        self.cpu_stage, self.profilers = {}, {}

    @contextlib.contextmanager
    def stage(self, name: str):
        frame = [name, time.perf_counter(), 0.0]
        cframe = [time.process_time(), 0.0]
        parent = self.stack[-1][0] if self.stack else None
        if self.profile:
            if parent is not None:
                self.profilers[parent].disable()
            self.profilers.setdefault(name, cProfile.Profile()).enable()
        self.stack.append(frame)
        self._cstack = getattr(self, "_cstack", [])
        self._cstack.append(cframe)
        try:
            yield
        finally:
            if self.profile:
                self.profilers[name].disable()
                if parent is not None:
                    self.profilers[parent].enable()
            self.stack.pop()
            self._cstack.pop()
            total, ctotal = time.perf_counter() - frame[1], time.process_time() - cframe[0]
            self.wall[name] = self.wall.get(name, 0.0) + total - frame[2]
            self.cpu_stage[name] = self.cpu_stage.get(name, 0.0) + ctotal - cframe[1]
            if self.stack:
                self.stack[-1][2] += total
                self._cstack[-1][1] += ctotal

    def shares(self) -> dict[str, dict[str, float]]:
        """Per stage: the profiled own seconds by :data:`CATEGORIES`."""
        out = {}
        for name, prof in self.profilers.items():
            st = pstats.Stats(prof)
            cat = dict.fromkeys(CATEGORIES, 0.0)
            for key, (_, _, tt, _, _) in st.stats.items():  # type: ignore[attr-defined]  # (pstats' raw table)
                cat[category(key)] += tt
            out[name] = cat
        return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=1_000_000)
    ap.add_argument("--out", default=os.path.join(speed.ROOT, "benchmarks", "results", "identify_profile.json"))
    args = ap.parse_args(argv)
    load_start = list(os.getloadavg())
    tmp = tempfile.mkdtemp()
    path = os.path.join(tmp, "profile.mcap")
    speed.sim_log(path, args.samples, sigma=speed.TRUTH["sigma"], f_c=speed.TRUTH["f_c"], mass=speed.TRUTH["mass"], force_noise_std=0.01)
    clock = ProfiledClock()
    clock.install()
    clock.identify(path)  # compiles every program
    _, total, rows = clock.identify(path)
    cpu_total, wall, cpu = clock.cpu, dict(clock.wall), dict(clock.cpu_stage)
    clock.profile = True
    _, total_prof, _ = clock.identify(path)
    shares = clock.shares()
    stages = []
    for name in speed.STAGES:
        if name not in wall:
            continue
        sh = shares.get(name, {})
        own = sum(sh.values()) or 1.0
        stages.append({"stage": name, "seconds": wall[name], "cpu_seconds": cpu[name],
                       "profiled_seconds": sh, "shares": {k: v / own for k, v in sh.items()}})
        print(f"{name:<42}{wall[name]:7.2f} s {cpu[name]:7.2f} CPU-s  " + "  ".join(f"{k} {v / own:5.1%}" for k, v in sh.items()))
    print(f"identify: {total:.2f} s, {cpu_total:.2f} CPU-s (profiled: {total_prof:.2f} s)")
    out = {"samples": args.samples, "seconds": total, "cpu_seconds": cpu_total, "profiled_seconds": total_prof, "stages": stages,
           "categories": list(CATEGORIES), "cpu_count": os.cpu_count(), "load_average_start": load_start, "load_average": os.getloadavg()}
    write_json_atomic(args.out, out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
