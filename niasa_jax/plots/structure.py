"""The first-mode map of ``niasa robustness --structure`` (host only, Agg backend, atomic save)."""

from __future__ import annotations

from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..io_utils import savefig_atomic  # noqa: E402
from .robustness import _array, _heat  # noqa: E402

PANELS = (("mean_ms", "mean settling [ms]", "viridis", True), ("p95_ms", "95th percentile [ms]", "viridis", True),
          ("unsettled_fraction", "unsettled fraction", "Reds", False),
          ("unstable_fraction", "unstable fraction (ends outside the widest band)", "Purples", False))
LABELS = {"pid": "factory PID", "niasa": "PID + NIASA"}


def structure_map_figure(doc: dict[str, Any], tol: str, path: str) -> None:
    """Rows PID and PID + NIASA, columns mean, p95, unsettled and unstable fraction over the first
    mode's frequency (x) and damping (y) at tolerance ``tol`` (a key of the map, e.g. ``"3"``)."""
    ax_ = doc["axes"]
    freqs = [f"{f:g}" for f in ax_["frequency_hz"]]
    damps = [100 * z for z in ax_["damping"]]
    fig, axes = plt.subplots(2, 4, figsize=(15, 6.2))
    for r, c in enumerate(("pid", "niasa")):
        entry = doc[c][tol]
        uns = _array(entry["unsettled_fraction"]).T  # [damping, frequency]
        for k, (stat, title, cmap, timed) in enumerate(PANELS):
            v = _array(entry[stat]).T
            ax = axes[r, k]
            im = _heat(ax, v, damps, [float(f) for f in ax_["frequency_hz"]], cmap, "{:.0f}" if timed else "{:.2f}",
                       unsettled=uns if timed else None, log=timed, **({} if timed else {"vmin": 0, "vmax": 1}))
            ax.set_xticks(range(len(freqs)), freqs, fontsize=7)
            ax.set_yticks(range(len(damps)), [f"{d:g}" for d in damps], fontsize=7)
            fig.colorbar(im, ax=ax, fraction=0.046)
            ax.set_title(f"{LABELS[c]}: {title}", fontsize=8)
            ax.set_xlabel("first mode f_1 [Hz]", fontsize=8)
            ax.set_ylabel("damping ζ_1 [%]", fontsize=8)
    mode = doc["mode"]
    fig.suptitle(f"±{tol} nm over the first mode (φ_m = {mode['motor_participation']}, "
                 f"φ_e = {mode['encoder_participation']}; {doc['trials']} trials per cell, the same fleet in "
                 f"every cell). * = some trials unsettled, ✗ = 5 % or more unsettled", fontsize=10)
    fig.tight_layout()
    savefig_atomic(fig, path, dpi=110)
    plt.close(fig)
