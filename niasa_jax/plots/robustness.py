"""Heat maps of ``niasa robustness`` results (host only, Agg backend, atomic saves)."""

from __future__ import annotations

from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import LogNorm  # noqa: E402

from ..io_utils import savefig_atomic  # noqa: E402

PANELS = (("mean_ms", "mean settling [ms]", "viridis"), ("p95_ms", "95th percentile [ms]", "viridis"),
          ("reduction_pct", "reduction vs PID [%]", "RdYlGn"), ("unsettled_fraction", "unsettled fraction", "Reds"))
ROWS = (("delta_tau", "delta", "δ = σ̂/σ − 1"), ("f_c_error_tau", "f_c_error", "ε = F̂_C/F_C − 1"))


def _array(cells: list[list[Any]]) -> np.ndarray:
    return np.array([[np.nan if v is None else v for v in row] for row in cells], dtype=float)


MASK_UNSETTLED = 0.05  # cells with more unsettled trials show "✗ NN %" instead of a statistic of the rest


def _heat(ax, values: np.ndarray, rows: list[float], taus: list[float], cmap: str, fmt: str, vmin=None, vmax=None,
          unsettled: np.ndarray | None = None, log: bool = False) -> Any:
    masked = np.zeros(values.shape, bool) if unsettled is None else unsettled >= MASK_UNSETTLED
    values = np.where(masked, np.nan, values)
    finite = values[np.isfinite(values) & (values > 0)]
    norm = LogNorm(vmin=finite.min(), vmax=max(finite.max(), finite.min() * 1.01)) if log and finite.size else None
    im = ax.imshow(values, origin="lower", aspect="auto", cmap=cmap, norm=norm,
                   **({} if norm is not None else {"vmin": vmin, "vmax": vmax}))
    ax.set_xticks(range(len(taus)), [f"{t:g}" for t in taus], fontsize=7)
    ax.set_yticks(range(len(rows)), [f"{r:+g}" for r in rows], fontsize=7)
    for i in range(values.shape[0]):
        for j in range(values.shape[1]):
            v = values[i, j]
            txt = "–" if not np.isfinite(v) else fmt.format(v)
            if masked[i, j]:  # only where unsettled was given
                txt = f"✗{100 * unsettled[i, j]:.0f}%"  # type: ignore[index]
            elif unsettled is not None and unsettled[i, j] > 0:
                txt += "*"
            ax.text(j, i, txt, ha="center", va="center", fontsize=6, color="k")
    return im


def truth_maps(res: dict[str, Any], truth: str, tol: str, path: str) -> None:
    """Both maps of one truth at one tolerance: mean, p95, reduction, unsettled fraction."""
    ax_ = res["axes"]
    entry = res["truths"][truth]["niasa"][tol]
    fig, axes = plt.subplots(2, 4, figsize=(15, 6.4))
    for r, (name, axis, label) in enumerate(ROWS):
        uns = _array(entry[name]["unsettled_fraction"])
        for c, (stat, title, cmap) in enumerate(PANELS):
            v = _array(entry[name][stat])
            kw = {"vmin": -100, "vmax": 100} if stat == "reduction_pct" else ({"vmin": 0, "vmax": 1} if stat == "unsettled_fraction" else {})
            fmt = "{:.0f}" if stat != "unsettled_fraction" else "{:.2f}"
            im = _heat(axes[r, c], v, ax_[axis], ax_["tau_d_ms"], cmap, fmt,
                       unsettled=None if stat == "unsettled_fraction" else uns, log=stat.endswith("_ms"), **kw)
            fig.colorbar(im, ax=axes[r, c], fraction=0.046)
            axes[r, c].set_title(title, fontsize=9)
            axes[r, c].set_xlabel("τ_d [ms]", fontsize=8)
            axes[r, c].set_ylabel(label, fontsize=8)
    pid = res["truths"][truth]["pid"][tol]
    fig.suptitle(f"{res['truths'][truth]['label']}, ±{tol} nm: PID + NIASA over the fleet "
                 f"({res['trials']} trials per cell; PID mean {pid['mean_ms']:.1f} ms). * = some trials unsettled, "
                 f"✗ = {100 * MASK_UNSETTLED:.0f} % or more unsettled",
                 fontsize=10)
    fig.tight_layout()
    savefig_atomic(fig, path, dpi=110)
    plt.close(fig)


def overview(res: dict[str, Any], tol: str, path: str) -> None:
    """Reduction vs PID at one tolerance: one row per truth, the δ map and the ε map."""
    ax_ = res["axes"]
    truths = list(res["truths"])
    fig, axes = plt.subplots(len(truths), 2, figsize=(9.5, 2.3 * len(truths) + 0.8), squeeze=False)
    for r, truth in enumerate(truths):
        entry = res["truths"][truth]["niasa"][tol]
        for c, (name, axis, label) in enumerate(ROWS):
            im = _heat(axes[r, c], _array(entry[name]["reduction_pct"]), ax_[axis], ax_["tau_d_ms"], "RdYlGn", "{:.0f}",
                       vmin=-100, vmax=100, unsettled=_array(entry[name]["unsettled_fraction"]))
            axes[r, c].set_ylabel(label, fontsize=8)
            axes[r, c].set_title(res["truths"][truth]["label"], fontsize=8)
        axes[r, 1].figure.colorbar(im, ax=axes[r, 1], fraction=0.046)
    for c in range(2):
        axes[-1, c].set_xlabel("τ_d [ms]", fontsize=8)
    fig.suptitle(f"Reduction of the mean settling time to ±{tol} nm vs the factory PID [%] "
                 f"({res['trials']} trials per cell;\n* = some trials unsettled, ✗ = {100 * MASK_UNSETTLED:.0f} % or more unsettled)", fontsize=10)
    fig.tight_layout()
    savefig_atomic(fig, path, dpi=110)
    plt.close(fig)
