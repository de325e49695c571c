r"""The paper's experiment (Section VI, Figs. 5, 6, 10, 11), simulated.

Section VI runs 250 moves of 5 mm up and down the travel of an ALS-130-H stage (m = 1.8 kg, 8 kHz
servo, crossed-roller bearings), first with the factory PID, then with the same PID + NIASA
($\hat\sigma$ = 4 N/µm, $\hat F_C$ = 0.6 N, $\tau_d$ = 10 ms), and reports the settling time after the
profile end to ±3 … ±100 nm (Fig. 10: mean ± 1 std; 80.5–87.4 % shorter with NIASA).  The default
configuration of :mod:`niasa_jax.config` is exactly that experiment, with every move drawing its own
σ (log-uniform 4–16 N/µm), F_C (≈ 0.62 N), initial friction state, start position, direction and
feedforward mass error (uniform ±20 %), so one Monte Carlo trial is one move.  Every controller sees
the same moves (:func:`niasa_jax.engine.fleet.run_study`).

This module is host-side NumPy around that engine: the Fig. 10 statistics with their sampling
errors, the choice of a "typical" move, and the per-move quantities of Figs. 5, 6 and 11 computed
from a trace (:func:`niasa_jax.engine.batch.trace_trials`):

- the settling error $e = r - x_{meas}$ against time after the profile end $T$, with the ideal
  first-order response $e(T)\,e^{-(t-T)/\tau_d}$ (eq. 14);
- the force decomposition of eq. 3, $u = m\ddot x + F_r$: the inertial part from the traced velocity,
  the frictional part as the remainder $u - m\ddot x$ (what the paper computes from measured data,
  Fig. 5), beside the simulator's true $F_r$.

Units: SI inside; the result dictionaries report ms and nm.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Sequence

import numpy as np

from ..config import load_config
from ..config.study import Study
from ..engine.batch import reduction_pct, summarize, tolerance_key, trace_trials

FIG10_TOLERANCES_NM = (3, 5, 10, 20, 50, 100)
CONTROLLERS = ("pid", "pi_tau", "niasa")

# The paper's Section VI numbers (NOTES.md).
PAPER = {
    "reduction_pct_min": 80.5,
    "reduction_pct_max": 87.4,
    "fig5_pid_settle_3nm_ms": 188.0,
    "fig5_profile_end_ms": 154.0,
    "fig5_settled_at_ms": 342.0,
    "moves": 250,
}


def experiment_config(tolerances_nm: Sequence[float] = FIG10_TOLERANCES_NM, overrides: dict | None = None) -> Study:
    """The Section VI study (the package defaults) with the Fig. 10 tolerances [nm]."""
    ov: dict[str, Any] = {"sim": {"tolerances_nm": [float(t) for t in tolerances_nm]}}
    for section, vals in (overrides or {}).items():
        ov.setdefault(section, {}).update(vals)
    return Study.from_dict(load_config(None, ov))


def reduction_se_pct(base_s: np.ndarray, new_s: np.ndarray) -> float | None:
    r"""Standard error [percentage points] of the reduction $100(1 - \bar N/\bar P)$ over paired moves.

    Delta method for a ratio of means on the same moves: with $r = \bar N/\bar P$,
    $\mathrm{se}(r) \approx \mathrm{sd}(N_i - rP_i)/(\sqrt n\,\bar P)$.  Only moves settled under both
    controllers enter; ``None`` with fewer than two.
    """
    p, n = np.asarray(base_s, float), np.asarray(new_s, float)
    ok = np.isfinite(p) & np.isfinite(n)
    if ok.sum() < 2 or p[ok].mean() <= 0:
        return None
    p, n = p[ok], n[ok]
    r = n.mean() / p.mean()
    return float(100.0 * np.std(n - r * p, ddof=1) / (math.sqrt(p.size) * p.mean()))


def run_experiment(study: Study, moves: int, seed: int, *,
                   progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Simulate ``moves`` moves with PID, the same-τ PI baseline and PID + NIASA; Fig. 10 statistics.

    Returns ``{"summary": {ctrl: {tol: stats}}, "reduction_pct", "reduction_pct_vs_pi_tau",
    "reduction_se_pct", "per_trial", "tolerances_nm", "seconds"}``; ``stats`` are those of
    :func:`niasa_jax.engine.batch.summarize_tolerance` plus ``sem_ms`` (std/√settled, the sampling
    error of the mean) and ``inside_at_profile_end_fraction`` (moves already settled at T: time 0).
    """
    from ..engine.fleet import ALL_FIELDS, run_study

    res = run_study(study, CONTROLLERS, moves, seed, keep_trials=ALL_FIELDS, progress=progress)
    tols = study.tolerances_nm
    summary = {c: summarize(res["per_trial"][c], tols) for c in CONTROLLERS}
    for c in CONTROLLERS:
        for j, t in enumerate(tols):
            s = summary[c][tolerance_key(t)]
            n_ok = int(np.isfinite(res["per_trial"][c]["settle_time"][:, j]).sum())
            # "already inside at T": settle time (k+1)Ts − T rounds to ~1e-18 s rather than exactly 0.
            s["sem_ms"] = None if s["std_ms"] is None or n_ok < 2 else s["std_ms"] / math.sqrt(n_ok)
            s["inside_at_profile_end_fraction"] = float(np.mean(res["per_trial"][c]["settle_time"][:, j] < 1e-9))
    se = {tolerance_key(t): reduction_se_pct(res["per_trial"]["pid"]["settle_time"][:, j],
                                             res["per_trial"]["niasa"]["settle_time"][:, j])
          for j, t in enumerate(tols)}
    return {
        "summary": summary,
        "reduction_pct": reduction_pct(summary["pid"], summary["niasa"]),
        "reduction_pct_vs_pi_tau": reduction_pct(summary["pi_tau"], summary["niasa"]),
        "reduction_se_pct": se,
        "per_trial": res["per_trial"],
        "tolerances_nm": tols,
        "seconds": res["seconds"],
    }


def typical_move(settle_time_s: np.ndarray, *others: np.ndarray) -> int:
    r"""Index of the "typical" move: settling times closest to the medians, in log distance.

    With one array (PID): the move closest to its median.  With more (PID, NIASA, …): the move that
    minimises $\sum_c |\ln(t_c/\mathrm{median}_c)|$, typical under every controller at once (the PID
    distribution can be bimodal, with its median in the gap, so the PID median alone may pick an
    unrepresentative move).  Unsettled moves (+inf) count as longer than any settled one.
    """
    score = np.zeros(np.shape(settle_time_s)[0])
    for st in (settle_time_s, *others):
        st = np.asarray(st, float)
        big = 10.0 * np.max(st[np.isfinite(st)], initial=1.0)
        v = np.maximum(np.where(np.isfinite(st), st, big), 1e-6)
        score += np.abs(np.log(v / np.quantile(v, 0.5)))
    return int(np.argmin(score))


def move_traces(study: Study, seed: int, index: int, controllers: Sequence[str] = ("pid", "niasa")) -> dict[str, dict[str, Any]]:
    """Per-sample traces of move ``index`` under each controller: ``{ctrl: {name: 1-D array or scalar}}``."""
    out = {}
    for c in controllers:
        tr = trace_trials(study, c, seed, [index])
        out[c] = {k: (v[0] if np.ndim(v) and np.shape(v)[0] == 1 else v) for k, v in tr.items()}
    return out


def profile_end_index(tr: dict[str, Any]) -> int:
    """First servo sample at or after the profile end (as in :func:`niasa_jax.engine.simulate.simulate`)."""
    dt = float(tr["t"][1] - tr["t"][0])
    return int(math.ceil(float(tr["duration"]) / dt - 1e-9))


def settling_error(tr: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """``(t − T [s], e [m])`` from the profile end on; ``e = r − x_meas``, the error the controller sees."""
    k = profile_end_index(tr)
    t = np.asarray(tr["t"], float)[k:] - float(tr["duration"])
    e = (np.asarray(tr["reference"], float) - np.asarray(tr["measurement"], float))[k:]
    return t, e


def ideal_response(t_after_s: np.ndarray, e_end: float, tau_d: float) -> np.ndarray:
    r"""Ideal NIASA settling (eq. 14) from the error at the profile end: $e(T)\,e^{-(t-T)/\tau_d}$."""
    return float(e_end) * np.exp(-np.asarray(t_after_s, float) / float(tau_d))


def force_decomposition(tr: dict[str, Any]) -> dict[str, np.ndarray]:
    r"""Eq. 3 split of the motor force, per servo sample: ``t, u, inertial, frictional, friction_true``.

    The drive holds $u_k$ over $[t_k, t_{k+1})$, so the inertial part over that period is
    $m(v_{k+1} - v_k)/\Delta t$ (forward difference of the traced velocity) and the frictional part is
    the remainder $u_k - m\ddot x_k$: the period's mean friction force, which the paper reads off
    measured data.  ``friction_true`` is the simulator's $F_r$ at $t_k$ for comparison.  The last
    sample has no forward difference and is dropped.
    """
    t = np.asarray(tr["t"], float)
    v = np.asarray(tr["velocity"], float)
    u = np.asarray(tr["force"], float)
    dt = t[1] - t[0]
    acc = np.diff(v) / dt
    inertial = float(tr["mass"]) * acc
    return {"t": t[:-1], "u": u[:-1], "inertial": inertial, "frictional": u[:-1] - inertial,
            "friction_true": np.asarray(tr["friction_force"], float)[:-1]}


def settle_instant_s(tr: dict[str, Any], tol_index: int = 0) -> float | None:
    """Absolute time [s] at which the move settled to tolerance ``tol_index`` (``None`` if not)."""
    st = float(np.asarray(tr["result_settle_time"])[tol_index])
    return None if not math.isfinite(st) else float(tr["duration"]) + st


def describe_move(tr: dict[str, Any], tol_index: int = 0) -> dict[str, Any]:
    """JSON-ready per-move facts of a trace: drawn parameters, settling, reversals, error at T."""
    _, e = settling_error(tr)
    st = float(np.asarray(tr["result_settle_time"])[tol_index])
    return {
        "sigma_N_per_um": float(tr["sigma"]) * 1e-6,
        "f_c_N": float(tr["f_c"]),
        "mass_error": float(tr["mass_error"]),
        "direction": int(tr["direction"]),
        "start_mm": float(tr["start"]) * 1e3,
        "error_at_profile_end_nm": float(e[0]) * 1e9,
        "settle_ms": None if not math.isfinite(st) else st * 1e3,
        "reversals": int(tr["result_reversals"]),
    }


def config_for_json(study: Study) -> dict[str, Any]:
    """The study as plain JSON, with the factory PID's resolved integral gain added (:meth:`Study.to_json_config`)."""
    return study.to_json_config()
