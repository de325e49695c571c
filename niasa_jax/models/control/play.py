r"""The play (backlash) operator that detects reversals of a quantised measured position.

$x_f \leftarrow \operatorname{clip}(x_f,\ x_m - w,\ x_m + w)$: the output follows the input only
when pushed beyond ±w, so a toggle narrower than $2w$ does not move it, and it is monotone between
reversals.  Used by the NIASA controller (its nominal Dahl model is driven by $\Delta x_f$ and its
branch direction is the sign of the last non-zero $\Delta x_f$) and by the reversal count of the
settling metrics.

**Ties.**  An encoder reading moves in whole counts, so with $w$ a whole number of counts (the
default, 2) a reversal of exactly $2w$ brings $x_m + w$ onto $x_f$: in exact arithmetic the output
does not move; in floating point the two sides are rounded differently and the output moves by
±1e-27 m (float64) or ±1e-14 m (float32), a sign decided by rounding noise.  That sign set the
branch direction, so the controller's integral gain jumped between 0 and $2\hat\sigma/\tau_d$ on a
coin toss of the last bit (this made NIASA's settling statistics move by 1–2 % under 1e-8 changes of
the encoder pitch or of $w$, and float32 disagree with float64 in mean).  So output steps of at most
``min_step`` count as zero: the operator then follows exact arithmetic whenever rounding noise is
below ``min_step``.  :data:`MIN_STEP_COUNTS` (1e-2 encoder counts, 0.6 pm for 61 pm) is far above
float64 noise anywhere on a stroke and above float32 noise within ~5 µm of the target, where
settling happens; it is far below any real step (a quantised input moves by whole counts, the
output by whole counts or, for a fractional $w$, by the fractional part of $2w$).  With an ideal
encoder (q = 0) ``min_step`` is 0: the plain operator.
"""

from __future__ import annotations

import jax.numpy as jnp

from ..friction.base import Array

MIN_STEP_COUNTS = 1e-2  # play-output steps up to this many encoder counts are rounding noise


def play(x_f: Array, x_m: Array, half_width: Array, min_step: Array) -> tuple[Array, Array]:
    """One sample of the play operator: ``(new x_f, its step)``; steps <= ``min_step`` [m] are dropped."""
    pushed = jnp.clip(x_f, x_m - half_width, x_m + half_width)
    new = jnp.where(jnp.abs(pushed - x_f) > min_step, pushed, x_f)
    return new, new - x_f
