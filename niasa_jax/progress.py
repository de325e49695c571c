"""A minimal progress bar on stderr (host only; silent when stderr is not a terminal unless forced)."""

from __future__ import annotations

import sys
import time


class Progress:
    """``with Progress(total, "trials") as p: p.update(n)`` draws ``[####    ] 40% 4000/10000 trials 3.1s``."""

    def __init__(self, total: int, unit: str = "", enabled: bool | None = None, width: int = 30):
        self.total = max(int(total), 1)
        self.unit = unit
        self.width = width
        self.done = 0
        self.enabled = sys.stderr.isatty() if enabled is None else enabled
        self.t0 = time.perf_counter()

    def update(self, n: int) -> None:
        self.done += int(n)
        if self.enabled:
            frac = min(self.done / self.total, 1.0)
            bar = "#" * int(frac * self.width)
            elapsed = time.perf_counter() - self.t0
            sys.stderr.write(
                f"\r[{bar:<{self.width}}] {100 * frac:3.0f}% {self.done}/{self.total} {self.unit} {elapsed:.1f}s"
            )
            sys.stderr.flush()

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc: object) -> None:
        if self.enabled:
            sys.stderr.write("\n")
            sys.stderr.flush()
