"""Figures of the simulated experiment (Section VI): Figs. 5, 6, 10 and 11 (host only, atomic saves)."""

from __future__ import annotations

import os
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..studies import experiment  # noqa: E402
from ..io_utils import savefig_atomic  # noqa: E402

PathLike = str | os.PathLike
LABELS = {"pid": "PID (factory-like k_I)", "pi_tau": "same-τ baseline: PID with k_I = k_P/τ_d", "niasa": "PID + NIASA"}
COLORS = {"pid": "tab:red", "pi_tau": "tab:orange", "niasa": "tab:blue"}


def fig10_settling(path: PathLike, summary: dict[str, dict[str, dict[str, Any]]], title: str) -> None:
    """Fig. 10: mean settling time (solid) ± 1 std (dashed) vs tolerance, PID and PID + NIASA;
    the same-τ PI baseline as a lighter dotted mean.  Open circles: not every move settled."""
    fig, ax = plt.subplots(figsize=(6.4, 4.3))
    for c in ("pid", "niasa", "pi_tau"):
        if c not in summary:
            continue
        per = summary[c]
        tols = np.array([float(k) for k in per])
        mean = np.array([np.nan if v["mean_ms"] is None else v["mean_ms"] for v in per.values()])
        std = np.array([np.nan if v["std_ms"] is None else v["std_ms"] for v in per.values()])
        frac = np.array([v["settled_fraction"] or 0.0 for v in per.values()])
        if c == "pi_tau":
            ax.plot(tols, mean, ":s", color=COLORS[c], alpha=0.6, ms=3, label=LABELS[c] + " (mean)")
        else:
            ax.plot(tols, mean, "-o", color=COLORS[c], ms=4, label=LABELS[c])
            ax.plot(tols, mean + std, "--", color=COLORS[c], lw=0.9)
            ax.plot(tols, np.maximum(mean - std, 0.0), "--", color=COLORS[c], lw=0.9)
        for t, m, f in zip(tols, mean, frac):
            if f < 1.0 and np.isfinite(m):
                ax.plot([t], [m], "o", mfc="white", color=COLORS[c], ms=7)
                ax.annotate(f"{100 * f:.0f}% settled", (t, m), textcoords="offset points", xytext=(4, 6),
                            fontsize=7, color=COLORS[c])
    ax.set_xscale("log")
    ticks = [float(k) for k in next(iter(summary.values()))]
    ax.set_xticks(ticks, [f"{t:g}" for t in ticks])
    ax.set_xlabel("settling tolerance ± [nm]")
    ax.set_ylabel("settling time after the profile ends [ms]")
    ax.set_title(title, fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    savefig_atomic(fig, path, dpi=140)
    plt.close(fig)


def _window_ms(traces: dict[str, dict[str, Any]], tol_index: int, margin: float = 1.3, floor_ms: float = 60.0) -> float:
    st = [experiment.settle_instant_s(tr, tol_index) for tr in traces.values()]
    ends = [s - float(tr["duration"]) for s, tr in zip(st, traces.values()) if s is not None]
    return max(floor_ms, margin * 1e3 * max(ends)) if ends else 300.0


def fig11_settling_error(path: PathLike, traces: dict[str, dict[str, Any]], tau_d: float, tol_nm: float,
                         tol_index: int = 0, title: str = "") -> None:
    """Fig. 11: error [nm] vs time after the profile end [ms] for each controller, with the ideal
    first-order response from NIASA's error at the profile end (eq. 14) and the ±tol band."""
    t_max = _window_ms(traces, tol_index)
    fig, ax = plt.subplots(figsize=(6.6, 4.2))
    e_end = None
    for c, tr in traces.items():
        t, e = experiment.settling_error(tr)
        keep = t * 1e3 <= t_max
        ax.plot(1e3 * t[keep], 1e9 * e[keep], color=COLORS.get(c), lw=1.2, label=LABELS.get(c, c))
        if c == "niasa" or e_end is None:
            e_end, t_ideal = e[0], t[keep]
    assert e_end is not None  # set by the first controller of the loop
    ax.plot(1e3 * t_ideal, 1e9 * experiment.ideal_response(t_ideal, e_end, tau_d), "k--", lw=1.1,
            label=f"ideal e(T)·exp(−(t−T)/τ_d), τ_d = {1e3 * tau_d:g} ms")
    ax.axhspan(-tol_nm, tol_nm, color="0.85", zorder=0, label=f"±{tol_nm:g} nm")
    ax.axhline(0.0, color="0.5", lw=0.7)
    ax.set_xlim(0.0, t_max)
    ax.set_xlabel("time after the profile end t − T [ms]")
    ax.set_ylabel("position error e = r − x [nm]")
    ax.set_title(title or "Typical settling after a 5 mm move (Fig. 11)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    savefig_atomic(fig, path, dpi=140)
    plt.close(fig)


def fig5_force_decomposition(path: PathLike, traces: dict[str, dict[str, Any]], tol_nm: float, tol_index: int = 0,
                             title: str = "") -> None:
    """Fig. 5: motor force u, inertial part m·ẍ and frictional part u − m·ẍ during one move, one panel
    per controller; vertical lines at the profile end and at the ±tol settling instant."""
    t_end_ms = max(1e3 * float(tr["duration"]) for tr in traces.values()) + _window_ms(traces, tol_index, 1.15, 40.0)
    fig, axes = plt.subplots(len(traces), 1, figsize=(7.0, 2.9 * len(traces)), sharex=True, squeeze=False)
    for ax, (c, tr) in zip(axes[:, 0], traces.items()):
        d = experiment.force_decomposition(tr)
        t_ms = 1e3 * d["t"]
        keep = t_ms <= t_end_ms
        ax.plot(t_ms[keep], d["u"][keep], color="k", lw=1.0, label="input force u")
        ax.plot(t_ms[keep], d["inertial"][keep], color="tab:green", lw=1.0, label="inertial m·ẍ")
        ax.plot(t_ms[keep], d["frictional"][keep], color="tab:purple", lw=1.0, label="frictional u − m·ẍ")
        ax.plot(t_ms[keep], d["friction_true"][keep], color="tab:purple", lw=0.8, ls=":", alpha=0.8,
                label="simulated F_r")
        t_T = 1e3 * float(tr["duration"])
        ax.axvline(t_T, color="0.3", ls="--", lw=0.9)
        ax.annotate(f"profile end {t_T:.0f} ms", (t_T, 1.0), xycoords=("data", "axes fraction"),
                    xytext=(-3, -12), textcoords="offset points", fontsize=7, ha="right")
        ts = experiment.settle_instant_s(tr, tol_index)
        if ts is not None:
            ax.axvline(1e3 * ts, color="0.3", ls="-.", lw=0.9)
            ax.annotate(f"±{tol_nm:g} nm at {1e3 * ts:.0f} ms", (1e3 * ts, 1.0), xycoords=("data", "axes fraction"),
                        xytext=(-3, -24), textcoords="offset points", fontsize=7, ha="right")
        ax.set_ylabel("force [N]")
        ax.set_title(LABELS.get(c, c), fontsize=9)
        ax.grid(alpha=0.3)
    axes[-1, 0].legend(fontsize=7, loc="lower right", ncol=2)
    axes[-1, 0].set_xlabel("time from the start of the move [ms]")
    fig.suptitle(title or "Force decomposition of one 5 mm move, eq. 3 (Fig. 5)", fontsize=10)
    fig.tight_layout()
    savefig_atomic(fig, path, dpi=140)
    plt.close(fig)


def fig6_force_displacement(path: PathLike, traces: dict[str, dict[str, Any]], tol_index: int = 0,
                            title: str = "") -> None:
    """Fig. 6: input force u and frictional force u − m·ẍ against the position error during settling
    (from the profile end until settled, plus a little): the partial hysteresis loops."""
    fig, axes = plt.subplots(1, len(traces), figsize=(5.0 * len(traces), 4.0), squeeze=False)
    for ax, (c, tr) in zip(axes[0], traces.items()):
        d = experiment.force_decomposition(tr)
        k0 = experiment.profile_end_index(tr)
        ts = experiment.settle_instant_s(tr, tol_index)
        t_stop = (ts if ts is not None else float(d["t"][-1])) + 0.02
        sel = slice(k0, int(np.searchsorted(d["t"], t_stop)))
        e_nm = 1e9 * (np.asarray(tr["reference"], float) - np.asarray(tr["measurement"], float))[:-1][sel]
        ax.plot(e_nm, d["u"][sel], color="k", lw=0.9, label="input force u")
        ax.plot(e_nm, d["frictional"][sel], color="tab:purple", lw=0.9, alpha=0.8, label="frictional u − m·ẍ")
        ax.plot(e_nm[:1], d["u"][sel][:1], "o", color="tab:green", ms=5, label="profile end")
        ax.axvline(0.0, color="0.6", lw=0.7)
        ax.set_xlabel("position error e = r − x [nm]")
        ax.set_ylabel("force [N]")
        ax.set_title(LABELS.get(c, c), fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(title or "Force vs position error during settling (Fig. 6)", fontsize=10)
    fig.tight_layout()
    savefig_atomic(fig, path, dpi=140)
    plt.close(fig)
