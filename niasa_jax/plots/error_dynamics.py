"""Figures of the paper's Sections II and V (host side: matplotlib with the Agg backend).

- :func:`fig3_dahl` — Dahl force vs displacement for a back-and-forth displacement (Fig. 3);
- :func:`fig7_massless` — massless e(t) for each δ with the ideal $e_0e^{-t/\\tau_d}$ (Fig. 7);
- :func:`fig8_with_mass` — the same with mass (corrected eq. 37/38, Fig. 8);
- :func:`fig_robust_map` — with-mass behaviour over δ × τ_d (from :func:`paper.ringing_map`).

Axes are in nm and ms.  Every figure is written with :func:`io_utils.savefig_atomic`.
"""

from __future__ import annotations

import os
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..studies import error_dynamics as paper  # noqa: E402
from ..models.friction.dahl import dahl_step  # noqa: E402
from ..io_utils import savefig_atomic  # noqa: E402

PathLike = str | os.PathLike


def dahl_loop(x: np.ndarray, sigma: float = 8e6, f_c: float = 1.0, f0: float = 0.0) -> np.ndarray:
    """Dahl force [N] along the displacement samples ``x`` [m], exact branch updates (dahl_step)."""
    x = jnp.asarray(x, float)  # type: ignore[assignment]  # from here a jax array

    def body(f, dx):
        f1 = dahl_step(f, dx, sigma, f_c)
        return f1, f1

    _, fs = jax.lax.scan(body, jnp.asarray(f0, float), jnp.diff(x))
    return np.concatenate([[f0], np.asarray(fs)])


def back_and_forth(n: int = 2000, amplitudes_um: Sequence[float] = (1.0, -0.6, 0.5, -0.2, 0.3)) -> np.ndarray:
    """Piecewise-linear displacement [m] through the turning points ``amplitudes_um`` [µm] from 0."""
    pts = np.concatenate([[0.0], np.asarray(amplitudes_um, float) * 1e-6])
    seg = max(2, n // (len(pts) - 1))
    return np.concatenate([np.linspace(a, b, seg, endpoint=False) for a, b in zip(pts[:-1], pts[1:])] + [pts[-1:]])


def fig3_dahl(path: PathLike, sigma: float = 8e6, f_c: float = 1.0, n: int = 2000) -> None:
    """Fig. 3: hysteresis loop of the Dahl model (i = 1) for a back-and-forth displacement."""
    x = back_and_forth(n)
    f = dahl_loop(x, sigma, f_c)
    fig, ax = plt.subplots(figsize=(5.5, 4))
    ax.plot(1e9 * x, f, lw=1.5, label=f"Dahl, σ = {sigma * 1e-6:g} N/µm, $F_C$ = {f_c:g} N")
    ax.axhline(f_c, color="0.6", ls=":", lw=1)
    ax.axhline(-f_c, color="0.6", ls=":", lw=1)
    ax.set_xlabel("displacement x [nm]")
    ax.set_ylabel("friction force $F_r$ [N]")
    ax.set_title("Dahl friction: force vs displacement (Fig. 3)")
    ax.legend(loc="lower right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    savefig_atomic(fig, path, dpi=150)
    plt.close(fig)


def plot_error_traces(path: PathLike, t: np.ndarray, traces: dict, tau_ms: float, e0: float, title: str) -> None:
    """Host-only plot of e(t) traces [m] against t [s], labelled by ``traces``' keys, with the ideal
    response $e_0e^{-t/\tau_d}$ (eq. 14); axes in ms and nm."""
    t_ms = 1e3 * np.asarray(t, float)
    fig, ax = plt.subplots(figsize=(6, 4))
    for label, e in traces.items():
        ax.plot(t_ms, 1e9 * np.asarray(e, float), lw=1.3, label=label)
    ax.plot(t_ms, 1e9 * e0 * np.exp(-t_ms / float(tau_ms)), "k--", lw=1.2, label=r"ideal $e_0 e^{-t/\tau_d}$")
    ax.axhline(0.0, color="0.6", lw=0.8)
    ax.set_xlabel("time t [ms]")
    ax.set_ylabel("position error e [nm]")
    ax.set_title(title + f", τ_d = {float(tau_ms):g} ms")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    savefig_atomic(fig, path, dpi=150)
    plt.close(fig)


def _fig_error(path, deltas, tau_ms, horizon_ms, mass, dt, p, title):
    p = p._replace(tau_d=float(tau_ms) * 1e-3)
    n = int(np.ceil(horizon_ms * 1e-3 / dt))
    tr, _ = paper.simulate_batch(p, jnp.asarray([float(d) for d in deltas]), jnp.asarray([p.tau_d]), n, dt, mass=mass)
    e = np.asarray(tr.e)[:, 0]
    plot_error_traces(path, np.asarray(tr.t)[0, 0], {f"δ = {d}": e[i] for i, d in enumerate(deltas)}, tau_ms, p.e0, title)


def fig7_massless(
    path: PathLike,
    deltas: Sequence[str | float] = ("-0.5", "0", "0.5", "1"),
    tau_ms: float = 4.0,
    horizon_ms: float = 40.0,
    dt: float = 1e-5,
    p: paper.TableI = paper.TableI(),
) -> None:
    """Fig. 7: massless error dynamics (eqs. 35/36) for each δ, with the ideal response (eq. 14)."""
    _fig_error(path, deltas, tau_ms, horizon_ms, False, dt, p, "Massless NIASA loop (Fig. 7)")


def fig8_with_mass(
    path: PathLike,
    deltas: Sequence[str | float] = ("-0.5", "0", "0.5", "1"),
    tau_ms: float = 4.0,
    horizon_ms: float = 60.0,
    dt: float = 1e-5,
    p: paper.TableI = paper.TableI(),
) -> None:
    """Fig. 8: error dynamics with mass (corrected eqs. 37/38) for each δ, with the ideal response."""
    _fig_error(path, deltas, tau_ms, horizon_ms, True, dt, p, "NIASA loop with mass (Fig. 8)")


def fig_robust_map(path: PathLike, rmap: dict) -> None:
    """Robust-stability map: status per (δ, τ_d) cell, annotated with settling time to tol [ms].

    ``rmap`` is the output of :func:`paper.ringing_map` (NumPy arrays).
    """
    status = np.asarray(rmap["status"])
    deltas, taus = np.asarray(rmap["delta"]), np.asarray(rmap["tau_ms"])
    cmap = matplotlib.colors.ListedColormap(["#4caf50", "#ffc107", "#ff7043", "#b71c1c"])
    fig, ax = plt.subplots(figsize=(1.2 + 0.75 * len(taus), 1.2 + 0.42 * len(deltas)))
    ax.imshow(status, cmap=cmap, vmin=-0.5, vmax=3.5, aspect="auto", origin="lower")
    settle = np.asarray(rmap["settling_ms"])
    for i in range(len(deltas)):
        for j in range(len(taus)):
            txt = "—" if not np.isfinite(settle[i, j]) else f"{settle[i, j]:.0f}"
            ax.text(j, i, txt, ha="center", va="center", fontsize=7)
    ax.set_xticks(range(len(taus)), [f"{t:g}" for t in taus])
    ax.set_yticks(range(len(deltas)), [f"{d:g}" for d in deltas])
    ax.set_xlabel("design time constant τ_d [ms]")
    ax.set_ylabel("stiffness uncertainty δ")
    ax.set_title(f"With mass: settling to ±{rmap['tol_nm']:g} nm [ms] (horizon {rmap['horizon_ms']:g} ms)", fontsize=9)
    handles = [matplotlib.patches.Patch(color=cmap(k), label=lab) for k, lab in
               enumerate(["no crossing", "rings (crosses 0)", "not settled", "diverged"])]
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    fig.tight_layout()
    savefig_atomic(fig, path, dpi=150)
    plt.close(fig)


def paper_figures(
    out_dir: PathLike,
    deltas: Sequence[str | float] = ("-0.5", "0", "0.5", "1"),
    tau_ms: float = 4.0,
    map_deltas: Sequence[float] | None = None,
    map_taus_ms: Sequence[float] | None = None,
    map_horizon_ms: float = 400.0,
    horizon_ms: tuple[float, float] = (40.0, 60.0),
    dt: float = 1e-5,
) -> list[str]:
    """Write fig3_dahl.png, fig7_massless.png, fig8_with_mass.png, fig_robust_map.png; return paths."""
    os.makedirs(out_dir, exist_ok=True)
    paths = [os.path.join(out_dir, f) for f in ("fig3_dahl.png", "fig7_massless.png", "fig8_with_mass.png", "fig_robust_map.png")]
    fig3_dahl(paths[0])
    fig7_massless(paths[1], deltas, tau_ms, horizon_ms[0], dt)
    fig8_with_mass(paths[2], deltas, tau_ms, horizon_ms[1], dt)
    md = np.asarray(map_deltas if map_deltas is not None else [-0.95, -0.9, -0.75, -0.5, -0.25, 0, 0.25, 0.5, 1, 1.5, 2, 3, 4, 6, 8, 10])
    mt = np.asarray(map_taus_ms if map_taus_ms is not None else [1, 2, 3, 4, 6, 8, 12, 20], float)
    rmap = paper.ringing_map(md, mt * 1e-3, horizon=map_horizon_ms * 1e-3, dt=dt)
    fig_robust_map(paths[3], rmap)
    return paths
