r"""A time loop's ``lax.scan`` with the memory/recompute trade of reverse-mode AD chosen (``SimConfig.remat``).

Reverse mode through a scan of $N$ steps stores what the backward sweep needs.  Three choices:

- ``remat = 0``: the plain scan, every residual of every step stored (memory $\propto N$ × residuals);
- ``remat = 1``: the body under ``jax.checkpoint``: one carry stored per step, the step recomputed
  in the backward sweep;
- ``remat = S > 1``: **segment checkpointing** — the scan split into $\lfloor N/S\rfloor$ segments of
  $S$ steps (the rest, $N \bmod S$ steps, one more), each segment's inner scan under
  ``jax.checkpoint``: one carry stored per segment in the forward sweep; in the backward sweep each
  segment is rerun, storing its residuals for $S$ steps only, and transposed.  Memory
  $\propto N/S + S$ carries/residual rows (least at $S \approx \sqrt N$), one extra forward run.

Without AD all three compute the same values in the same order (``jax.checkpoint`` is the identity
then), so a forward run is bit for bit the plain scan's.  Measured cost per trial-step in
``benchmarks/tune_gradient_cost.py`` (docs/tune.md).
"""

from __future__ import annotations

import math
from typing import Any, Callable

import jax


def segment_length(n_steps: int) -> int:
    """√N rounded (at least 2): the segment that minimises the stored carries plus one segment's residuals."""
    return max(2, round(math.sqrt(n_steps)))


def scan(body: Callable[[Any, Any], tuple[Any, Any]], carry: Any, xs: Any, remat: int = 0, unroll: int = 1) -> tuple[Any, Any]:
    """``jax.lax.scan(body, carry, xs)`` with the checkpointing ``remat`` (module docstring); ``xs`` has a leading time axis."""
    if remat <= 0:
        return jax.lax.scan(body, carry, xs, unroll=unroll)
    if remat == 1:
        return jax.lax.scan(jax.checkpoint(body), carry, xs, unroll=unroll)
    n = jax.tree.leaves(xs)[0].shape[0]
    s = int(remat)
    full = (n // s) * s
    segment = jax.checkpoint(lambda c, x: jax.lax.scan(body, c, x, unroll=unroll))
    head = jax.tree.map(lambda v: v[:full].reshape((n // s, s) + v.shape[1:]), xs)
    carry, ys = jax.lax.scan(segment, carry, head)
    ys = jax.tree.map(lambda v: v.reshape((full,) + v.shape[2:]), ys)
    if full < n:
        carry, tail = segment(carry, jax.tree.map(lambda v: v[full:], xs))
        ys = jax.tree.map(lambda a, b: jax.numpy.concatenate([a, b]), ys, tail)
    return carry, ys
