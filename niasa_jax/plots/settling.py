"""Matplotlib figures for Monte Carlo results (host only, atomic saves).

The ``niasa`` command selects the Agg backend (``MPLBACKEND``); in a notebook or a script the figures
use whatever backend is active there, and a figure asked for without a path is returned to show.
"""

from __future__ import annotations

from typing import Any

import matplotlib.pyplot as plt
import numpy as np

from ..io_utils import savefig_atomic


def _finish(fig: Any, path: str | None, dpi: int) -> Any:
    """Save ``fig`` atomically to ``path`` and close it; without a path, return it."""
    if path is None:
        return fig
    savefig_atomic(fig, path, dpi=dpi)
    plt.close(fig)
    return None

LABELS = {"pid": "PID (factory-like)", "pi_tau": "PI(D), k_I = k_P/τ_d", "niasa": "PID + NIASA"}
COLORS = {"pid": "tab:red", "pi_tau": "tab:orange", "niasa": "tab:blue"}


def settling_figure(summary: dict[str, dict[str, dict[str, Any]]], path: str | None = None, title: str | None = None) -> Any:
    """The paper's Fig. 10: mean settling time (solid) ± one standard deviation (dashed) vs tolerance.

    ``summary[controller][tol_key]`` holds ``mean_ms``, ``std_ms``, ``settled_fraction``.  Points
    where not every trial settled are marked with an open circle and the settled percentage.
    Saved to ``path`` (atomically), or returned as a matplotlib figure when ``path`` is None.
    """
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for c, per_tol in summary.items():
        tols = np.array([float(k) for k in per_tol])
        mean = np.array([np.nan if v["mean_ms"] is None else v["mean_ms"] for v in per_tol.values()])
        std = np.array([np.nan if v["std_ms"] is None else v["std_ms"] for v in per_tol.values()])
        frac = np.array([v["settled_fraction"] or 0.0 for v in per_tol.values()])
        color = COLORS.get(c)
        ax.plot(tols, mean, "-o", color=color, label=LABELS.get(c, c), ms=4)
        ax.plot(tols, mean + std, "--", color=color, lw=0.9)
        ax.plot(tols, np.maximum(mean - std, 0), "--", color=color, lw=0.9)
        for t, m, f in zip(tols, mean, frac):
            if f < 1.0 and np.isfinite(m):
                ax.plot([t], [m], "o", mfc="white", color=color, ms=7)
                ax.annotate(f"{100 * f:.0f}% settled", (t, m), textcoords="offset points", xytext=(4, 6), fontsize=7, color=color)
    ax.set_xscale("log")
    ax.set_xlabel("settling tolerance ± [nm]")
    ax.set_ylabel("settling time after the profile ends [ms]")
    ax.set_title(title or "Settling time: mean (solid) ± 1 std (dashed)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    return _finish(fig, path, 130)


def traces_figure(traces: dict[str, dict[str, np.ndarray]], indices: list[int], tol_nm: float, path: str | None = None) -> Any:
    """Settling error e = r − x_meas [nm] after the profile end for a few traced trials, one panel each.

    ``traces[controller]`` is the output of :func:`niasa_jax.engine.batch.trace_trials` for ``indices``.
    """
    n = len(indices)
    fig, axes = plt.subplots(n, 1, figsize=(7.0, 1.9 * n + 0.6), sharex=True, squeeze=False)
    for row, i in enumerate(indices):
        ax = axes[row, 0]
        for c, tr in traces.items():
            t_end = float(tr["duration"][row])
            t = (tr["t"][row] - t_end) * 1e3
            e = (tr["reference"][row] - tr["measurement"][row]) * 1e9
            keep = t >= -5.0
            ax.plot(t[keep], e[keep], color=COLORS.get(c), lw=1.0, label=LABELS.get(c, c))
        tr0 = next(iter(traces.values()))
        ax.axhspan(-tol_nm, tol_nm, color="0.85", zorder=0)
        ax.set_ylim(-8 * tol_nm, 8 * tol_nm)
        ax.set_ylabel("e [nm]")
        ax.set_title(f"trial {i}: σ = {tr0['sigma'][row] / 1e6:.1f} N/µm, feedforward mass error "
                     f"{100 * tr0['mass_error'][row]:+.0f} %", fontsize=8)
        ax.grid(True, alpha=0.3)
    axes[0, 0].legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("time after the profile end [ms]")
    fig.tight_layout()
    return _finish(fig, path, 120)
