r"""Settling metrics accumulated inside the scan carry (no stored traces needed).

Settling time to a tolerance $\pm\epsilon$: the time after the end of the commanded profile $T$ at
which the measured error $e = r - x_{meas}$ enters the band *for good*, i.e. stays inside until the
end of the record.  The carry keeps, per tolerance, the last servo sample $k$ (at or after the
profile end) with $|e_k| > \epsilon$; then $t_s = \max(0, (k+1)T_s - T)$.  A trial whose last sample
is still outside the band has **not settled**: it is reported as such (``settled = False``,
``settle_time = +inf``), never dropped and never averaged in as a number.

Also: peak overshoot past the target in the direction of the move after the profile end, the
number of direction reversals of the measured position during settling (through a play operator of
two encoder counts so that quantisation does not count), and the final errors.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from ..models.control.play import play
from ..models.friction.base import Array


class SettleMetrics(NamedTuple):
    last_outside: Array  # int32[K]: last post-profile sample index with |e| > tol, -1 if none
    peak_overshoot: Array  # max(0, s·x_meas) after the profile end [m], s = move direction
    reversals: Array  # int32: direction changes of the play-filtered measured position after T
    filtered: Array  # play-filtered measured position [m] (internal)
    direction: Array  # its last direction of motion (internal)


class SettleResult(NamedTuple):
    settle_time: Array  # float[K]: settling time after the profile end [s], +inf if not settled
    settled: Array  # bool[K]
    settle_index: Array  # int32[K]: first sample index inside the band for good (n_steps if never)
    peak_overshoot: Array  # [m]
    reversals: Array  # int32
    final_error: Array  # measured error at the last sample [m]
    final_position: Array  # true position relative to target at the end [m]


def init_metrics(tolerances: Array, x0: Array) -> SettleMetrics:
    k = tolerances.shape[0]
    # Integer carries are built from the trial's own input x0, not from constants, so that under
    # shard_map they vary over the trial axis like the rest of the carry.
    zero_i = jnp.zeros_like(x0, dtype=jnp.int32)
    return SettleMetrics(
        last_outside=zero_i - jnp.ones((k,), dtype=jnp.int32),
        peak_overshoot=jnp.zeros_like(x0),
        reversals=zero_i,
        filtered=x0,
        direction=jnp.zeros_like(x0),
    )


def update_metrics(m: SettleMetrics, k: Array, settling: Array, error: Array, signed_measurement: Array,
                   measurement: Array, reversal_width: Array, reversal_min_step: Array,
                   tolerances: Array) -> SettleMetrics:
    """Fold servo sample ``k`` into the metrics; ``settling`` is true from the profile end on."""
    outside = settling & (jnp.abs(error) > tolerances)
    last_outside = jnp.where(outside, k, m.last_outside)
    overshoot = jnp.where(settling, jnp.maximum(m.peak_overshoot, signed_measurement), m.peak_overshoot)
    filtered, step = play(m.filtered, measurement, reversal_width, reversal_min_step)
    new_dir = jnp.where(step > 0, 1.0, jnp.where(step < 0, -1.0, m.direction)).astype(m.direction.dtype)
    flipped = settling & (m.direction != 0) & (new_dir != m.direction)
    return SettleMetrics(last_outside, overshoot, m.reversals + flipped.astype(jnp.int32), filtered, new_dir)


def finish_metrics(m: SettleMetrics, final_position: Array, final_error: Array, n_steps: int, dt: Array,
                   duration: Array, k_end: Array) -> SettleResult:
    """The per-trial result from the carried metrics; ``final_error`` is e at the last sample [m]
    (the controller's ``prev_error``: the metrics do not carry a second copy of it)."""
    settled = (m.last_outside < n_steps - 1) & (k_end < n_steps)
    first_inside = jnp.maximum(m.last_outside + 1, k_end)
    # Time of the first post-profile sample after the profile end, in [0, T_s); snapped to 0 when
    # the profile ends on a sample (0.154 s at 8 kHz) so rounding does not report 5e-18 s.
    lead = k_end.astype(dt.dtype) * dt - duration
    lead = jnp.where(jnp.abs(lead) < 1e-6 * dt, 0.0, jnp.maximum(lead, 0.0))
    t = (first_inside - k_end).astype(dt.dtype) * dt + lead
    return SettleResult(
        settle_time=jnp.where(settled, t, jnp.inf),
        settled=settled,
        settle_index=jnp.where(settled, first_inside, n_steps).astype(jnp.int32),
        peak_overshoot=m.peak_overshoot,
        reversals=m.reversals,
        final_error=final_error,
        final_position=final_position,
    )
