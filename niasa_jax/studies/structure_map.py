r"""The first structural mode's frequency × damping map for PID and PID + NIASA (issue 23,
``niasa robustness --structure``).

The paper's plant is one rigid mass.  Here the study's stage gets a flexible mode in modal form
(:mod:`niasa_jax.models.structure`: frequency f_1, damping ζ_1, participations φ_m at the motor and φ_e
at the encoder; :data:`DEFAULT_MODE` when the study's ``[structure]`` has none) and the map asks,
cell by cell over (f_1, ζ_1), how the factory PID and PID + NIASA at the paper's setting (the
study's controller: σ̂ = 4 N/µm, F̂_C = 0.6 N, τ_d = 10 ms) settle on the same fleet: mean and
p95 settling time, the unsettled fraction per tolerance, and the *unstable* fraction — trials that
end the record outside the widest band (rung up or diverged) — with the median number of
reversals during settling (a ringing loop reverses at the mode's frequency).  NIASA's integral gain
near a reversal, $(\hat\sigma + k_P)/\tau_d$ (eq. 13), is about six times the factory PID's: where a
mode costs phase near crossover, that is where it would ring first.  Per cell also the gain and
phase margins of both loops linearised at the nominal plant (:mod:`niasa_jax.studies.margins`).

All cells of a controller go through one compiled program (a grid batched with the trials, like
:mod:`niasa_jax.engine.grid`'s controller grid): flat index g = cell · trials + trial.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..config.study import Study
from ..engine import program_cache
from ..engine.batch import build_study, make_trial, run_trials, summarize_tolerance, tolerance_key
from ..engine.grid import split
from ..errors import NiasaError
from ..progress import Progress

MODE_FREQUENCIES_HZ = (200.0, 350.0, 600.0, 1000.0, 1700.0, 3000.0)
MODE_DAMPINGS = (0.005, 0.01, 0.02, 0.05)
STRUCTURE_TRIALS = 200  # per cell and controller
# The mode of the map when the study configures none: non-collocated, φ_e φ_m = −0.25 (the mode
# moves the encoder against the motor; the force-to-encoder response loses 180° of phase across
# the resonance, the case a larger loop gain can destabilise).
DEFAULT_MODE = {"mode_motor_participation": [0.5], "mode_encoder_participation": [-0.5]}
STRUCTURE_STATS = ("mean_ms", "p95_ms", "unsettled_fraction", "unstable_fraction", "reversals_median")
STRUCTURE_CONTROLLERS = ("pid", "niasa")
MAX_CHUNK_PER_DEVICE = 512  # see structure_map: a larger chunk of this grid hung on XLA:CPU host devices


def mode_study(study: Any) -> Any:
    """The study the mode map runs: ``study`` itself when its ``[structure]`` has modes (the map sets
    the first one's frequency and damping per cell), else with one mode of :data:`DEFAULT_MODE`'s
    participations added; a motor/load pair is refused (its first mode is not a free parameter)."""
    st = study.structure
    if st.two_mass:
        raise NiasaError("robustness --structure maps the first mode of [structure]'s modal form; "
                         "structure.two_mass = true has no free mode frequency: use mode_frequency_hz instead")
    if st.modes:
        return study
    return study.replace(structure={"mode_frequency_hz": [1000.0], "mode_damping": [0.02], **DEFAULT_MODE})


@program_cache.serializable
class ModeGridNumbers(NamedTuple):
    """The first mode's numbers per cell, each ``[cells]`` (``StudyNumbers.grid``)."""

    mode_damping: jax.Array  # ζ_1 [-]
    mode_frequency: jax.Array  # f_1 [Hz]


@dataclass(frozen=True)
class ModeGrid:
    """Static: ``points`` cells × ``trials`` trials; flat index g = cell · trials + trial, every cell
    the same trials (the fleet of ``make_trial``) with its own first mode (the
    :class:`niasa_jax.engine.batch.StaticStudy` ``grid`` protocol of :mod:`niasa_jax.engine.grid`)."""

    points: int
    trials: int

    def trial(self, study: Any, seed: jax.Array, g: jax.Array, dyn: Any):
        cell, i = g // self.trials, g % self.trials
        p, info = make_trial(study, seed, i, dyn)
        sp = p.structure
        dt = sp.mode_frequency.dtype
        first = jnp.arange(sp.mode_frequency.shape[0]) == 0
        sp = sp._replace(mode_frequency=jnp.where(first, dyn.grid.mode_frequency[cell].astype(dt), sp.mode_frequency),
                         mode_damping=jnp.where(first, dyn.grid.mode_damping[cell].astype(dt), sp.mode_damping))
        return p._replace(structure=sp), info


def _cell_margins(study: Any, frequency_hz: float, damping: float) -> dict[str, Any]:
    """Gain and phase margins of both loops linearised at the nominal plant with the cell's first
    mode — tune's check, one code (:func:`niasa_jax.studies.tune.nominal_plant` with ``first_mode``,
    :func:`niasa_jax.studies.tune.margin_check`: the study's nominal mass, the other modes, the
    current loop at their distributions' middles): the PID on the sliding plant (friction stiffness
    0), PID + NIASA with eq. 13's gain near a reversal, (σ̂ + k_P)/τ_d, on the pre-sliding plant it
    is designed for (friction a spring σ̂ to ground at the contact)."""
    from .tune import margin_check, nominal_plant

    plant = nominal_plant(study, first_mode=(frequency_hz, damping))[:2]
    out = {}
    for c in STRUCTURE_CONTROLLERS:
        m = margin_check(study, c, {}, plant=plant, sliding=False)["margins"]
        out[c] = {k: m[k] for k in ("gain_margin_db", "phase_margin_deg", "stable")}
    return out


def structure_cell_stats(settle_time_s: np.ndarray, widest_settled: np.ndarray, final_error: np.ndarray,
                         reversals: np.ndarray) -> dict[str, float | None]:
    """One cell's statistics at one tolerance: settling as :func:`point_stats` (mean over settled
    trials, p95 counting unsettled ones as longer than the record), ``unstable_fraction``: trials
    that end the record outside the widest band (or with a non-finite error: rung or diverged),
    ``reversals_median``: the median count of direction reversals during settling (ringing)."""
    s = summarize_tolerance(settle_time_s)
    unstable = ~np.asarray(widest_settled, bool) | ~np.isfinite(final_error)
    return {"mean_ms": s["mean_ms"], "p95_ms": s["p95_ms"], "unsettled_fraction": 1.0 - s["settled_fraction"],
            "unstable_fraction": float(np.mean(unstable)), "reversals_median": float(np.median(reversals))}


def structure_map(study: Any = None, *, trials: int = STRUCTURE_TRIALS, seed: int = 0,
                  frequencies_hz: Sequence[float] = MODE_FREQUENCIES_HZ, dampings: Sequence[float] = MODE_DAMPINGS,
                  with_margins: bool = True, progress: bool | Callable[[int], None] = False) -> dict[str, Any]:
    """The first mode's frequency × damping map for PID and PID + NIASA at the study's controller
    (the paper's: σ̂ = 4 N/µm, F̂_C = 0.6 N, τ_d = 10 ms): the ``structure`` block of ``robustness.json``.

    Every cell runs the same ``trials`` trials of the study's fleet (its friction, masses,
    feedforward errors, ...; :func:`mode_study` adds the mode when the study has none) with the
    first mode at the cell's frequency f_1 [Hz] and damping ratio ζ_1; all cells of a controller go
    through one compiled program.  Per cell and tolerance: :func:`structure_cell_stats`; per cell
    (``with_margins``) the margins of both loops linearised at the nominal plant.  Runs in float64.
    """
    study = mode_study(Study() if study is None else study)
    freqs, damps = tuple(float(v) for v in frequencies_hz), tuple(float(v) for v in dampings)
    for name, axis, low in (("mode-hz", freqs, 0.0), ("mode-damping", damps, 0.0)):
        if not axis or not all(math.isfinite(v) and v > low for v in axis):
            raise NiasaError(f"--{name} / {name.replace('-', '_')}: expected finite numbers > {low:g}, got {list(axis)}")
    if isinstance(trials, bool) or not isinstance(trials, int) or trials < 1:
        raise NiasaError(f"trials must be a positive integer, got {trials!r}")
    cells = [(f, z) for f in freqs for z in damps]
    tol_nm = study.tolerances_nm
    tol_m = np.asarray(tol_nm, dtype=float) * 1e-9
    widest = int(np.argmax(tol_m))
    t0 = time.perf_counter()
    bar = Progress(len(STRUCTURE_CONTROLLERS) * len(cells) * trials, "trials", enabled=None if progress is True else False)
    out: dict[str, Any] = {}
    with jax.enable_x64(True), bar:
        for c in STRUCTURE_CONTROLLERS:
            static, dyn = build_study(study, c)
            static = dataclasses.replace(static, grid=ModeGrid(len(cells), trials))
            dyn = dyn._replace(grid=ModeGridNumbers(mode_damping=jnp.asarray([z for _, z in cells], jnp.float64),
                                                    mode_frequency=jnp.asarray([f for f, _ in cells], jnp.float64)))
            # Chunks of at most MAX_CHUNK_PER_DEVICE trials per device: with 2560 per device (blocks of
            # 1280) this grid's chunk program waited forever on two XLA:CPU host devices, every thread
            # idle (24 cells x 200 trials; 512 per device ran, so did one device, and a plain Monte
            # Carlo of 5120 structured trials); the cap changes no result (a trial's numbers depend
            # on (seed, index) only).
            chunk = min(study.sim.chunk_size, MAX_CHUNK_PER_DEVICE * jax.local_device_count())
            res = run_trials(static, dyn, tol_m, seed, np.arange(len(cells) * trials), chunk_size=chunk,
                             on_chunk=progress if callable(progress) else bar.update)
            r = split(res, len(cells), trials)
            per_tol: dict[str, Any] = {}
            for j, t in enumerate(tol_nm):
                stats = [structure_cell_stats(r["settle_time"][k, :, j], r["settled"][k, :, widest], r["final_error"][k],
                                              r["reversals"][k]) for k in range(len(cells))]
                per_tol[tolerance_key(t)] = {s: [[stats[i * len(damps) + jj][s] for jj in range(len(damps))]
                                                 for i in range(len(freqs))] for s in STRUCTURE_STATS}
            out[c] = per_tol
    doc: dict[str, Any] = {
        "axes": {"frequency_hz": list(freqs), "damping": list(damps), "tolerances_nm": tol_nm},
        "trials": trials, "seed": seed, "seconds": time.perf_counter() - t0,
        "trial_steps": len(STRUCTURE_CONTROLLERS) * len(cells) * trials * study.n_steps,
        "mode": {"motor_participation": _first(study.structure.mode_motor_participation),
                 "encoder_participation": _first(study.structure.mode_encoder_participation),
                 "current_loop": int(study.structure.current_loop_order)},
        "structure_section": study.structure.to_dict(),  # the study's [structure] (its first mode replaced per cell)
        "gains": {"k_p_N_per_m": study.controller.kp_N_per_m, "k_d_Ns_per_m": study.controller.kd_Ns_per_m,
                  "design_tau_s": study.controller.tau_d_s, "nominal_sigma_N_per_m": study.controller.sigma_hat_N_per_m,
                  "nominal_f_c_N": study.controller.f_c_hat_N},
        "pid": out["pid"], "niasa": out["niasa"],
    }
    if with_margins:
        m = [_cell_margins(study, f, z) for f, z in cells]
        doc["margins"] = {c: {k: [[m[i * len(damps) + jj][c][k] for jj in range(len(damps))] for i in range(len(freqs))]
                              for k in ("gain_margin_db", "phase_margin_deg", "stable")} for c in STRUCTURE_CONTROLLERS}
    return doc


def _first(values: Any) -> Any:
    """The first mode's entry of a [structure] list as JSON (a number or a distribution's dict)."""
    v = values[0]
    return v.to_dict() if hasattr(v, "to_dict") else float(v)


def _cell(v: Any, fmt: str) -> str:
    return "–" if v is None else fmt.format(v)


def _cells_of(doc: dict[str, Any], c: str, tol: str, stat: str) -> np.ndarray:
    return np.array([[np.nan if v is None else v for v in row] for row in doc[c][tol][stat]], dtype=float)


def findings(doc: dict[str, Any]) -> list[str]:
    """Where NIASA rings or destabilises and the PID does not (and the reverse), in sentences with
    the numbers: cells whose unstable fraction or unsettled fraction at the tightest band differs."""
    ax = doc["axes"]
    freqs, damps = ax["frequency_hz"], ax["damping"]
    tols = list(doc["pid"])
    tight = tols[int(np.argmin([float(t) for t in tols]))]
    up, un = _cells_of(doc, "pid", tight, "unstable_fraction"), _cells_of(doc, "niasa", tight, "unstable_fraction")
    sp, sn = _cells_of(doc, "pid", tight, "unsettled_fraction"), _cells_of(doc, "niasa", tight, "unsettled_fraction")
    rp, rn = _cells_of(doc, "pid", tight, "reversals_median"), _cells_of(doc, "niasa", tight, "reversals_median")

    def where(mask: np.ndarray) -> str:
        return ", ".join(f"{freqs[i]:g} Hz/{100 * damps[j]:g} %" for i, j in zip(*np.nonzero(mask)))

    out = []
    both = (up > 0) & (un > 0)
    if both.any():
        out.append(f"Both loops are unstable (trials ending outside the widest band) at {where(both)}: "
                   f"PID {_span_pct(up[both])}, NIASA {_span_pct(un[both])} of the trials; the mode destabilises the "
                   "PID's proportional-derivative part, which NIASA shares.")
    worse = un > up + 0.05
    if worse.any():
        out.append(f"NIASA is unstable where the PID is less so at {where(worse)} (NIASA {_span_pct(un[worse])} vs "
                   f"PID {_span_pct(up[worse])}).")
    better = up > un + 0.05
    if better.any():
        out.append(f"The PID is unstable where NIASA is less so at {where(better)} (PID {_span_pct(up[better])} vs "
                   f"NIASA {_span_pct(un[better])}).")
    ring = (rn > 2 * rp + 10) & (un <= up)
    if ring.any():
        out.append(f"NIASA rings more (median reversals during settling) at {where(ring)}.")
    if not (worse.any() or ring.any()):
        out.append(f"In this range NIASA's larger gain near reversal destabilises no cell the PID survives: its "
                   f"unstable fraction never exceeds the PID's by more than 5 points (largest difference "
                   f"{100 * float(np.nanmax(un - up)):+.1f} points), and its median reversal count never exceeds "
                   f"twice the PID's plus 10.")
    stable = (up == 0) & (un == 0)
    if stable.any():
        out.append(f"Where neither is unstable ({int(stable.sum())} of {stable.size} cells), NIASA leaves "
                   f"{_span_pct(sn[stable])} of the trials unsettled at ±{tight} nm, the PID {_span_pct(sp[stable])}.")
    return out


def _span_pct(v: np.ndarray) -> str:
    lo, hi = 100 * float(np.nanmin(v)), 100 * float(np.nanmax(v))
    return f"{lo:.1f} %" if f"{lo:.1f}" == f"{hi:.1f}" else f"{lo:.1f} … {hi:.1f} %"


def structure_table(doc: dict[str, Any], tol: str) -> str:
    """One row per cell (f_1, ζ_1): both controllers' mean/p95 [ms], unsettled and unstable
    fractions at ±``tol`` nm, and the linearised margins when the map has them."""
    ax = doc["axes"]
    freqs, damps = ax["frequency_hz"], ax["damping"]
    mg = doc.get("margins")
    head = ["f_1 [Hz]", "ζ_1 [%]"]
    for c in STRUCTURE_CONTROLLERS:
        name = "PID" if c == "pid" else "NIASA"
        head += [f"{name} mean / p95 [ms]", f"{name} unsettled", f"{name} unstable"]
    if mg:
        head += ["GM / PM PID", "GM / PM NIASA"]
    rows = []
    for i, f in enumerate(freqs):
        for j, z in enumerate(damps):
            row = [f"{f:g}", f"{100 * z:g}"]
            for c in STRUCTURE_CONTROLLERS:
                e = doc[c][tol]
                row += [f"{_cell(e['mean_ms'][i][j], '{:.1f}')} / {_cell(e['p95_ms'][i][j], '{:.0f}')}",
                        f"{100 * e['unsettled_fraction'][i][j]:.1f} %", f"{100 * e['unstable_fraction'][i][j]:.1f} %"]
            if mg:
                for c in STRUCTURE_CONTROLLERS:
                    m = mg[c]
                    gm, pm = m["gain_margin_db"][i][j], m["phase_margin_deg"][i][j]
                    row.append(("" if m["stable"][i][j] else "unstable: ") +
                               f"{_cell(gm, '{:.1f}')} dB / {_cell(pm, '{:.0f}')}°")
            rows.append(row)
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def report_markdown(doc: dict[str, Any]) -> str:
    """The report's section on the first mode: the setting, what the map shows, the table at the
    tightest band (every band is in the JSON and the figure)."""
    mode = doc["mode"]
    ax = doc["axes"]
    tols = list(doc["pid"])
    tight = tols[int(np.argmin([float(t) for t in tols]))]
    g = doc["gains"]
    L = ["## Structure: the first mode's frequency × damping (PID vs PID + NIASA)\n",
         f"{doc['trials']} trials per cell and controller (the same fleet in every cell), seed {doc['seed']}; "
         f"{doc['seconds']:.0f} s. The first mode: f_1 ∈ {ax['frequency_hz']} Hz, ζ_1 ∈ "
         f"{[100 * z for z in ax['damping']]} %, participations φ_m = {mode['motor_participation']} "
         f"(motor) and φ_e = {mode['encoder_participation']} (encoder); "
         f"current loop of order {mode['current_loop']}. The controller: k_P = {g['k_p_N_per_m']:g} N/m, "
         f"k_D = {g['k_d_Ns_per_m']:g} N s/m, σ̂ = {g['nominal_sigma_N_per_m']:g} N/m, F̂_C = {g['nominal_f_c_N']:g} N, "
         f"τ_d = {1e3 * g['design_tau_s']:g} ms. *Unstable*: the trial ends the record outside the widest band "
         f"(±{max(float(t) for t in tols):g} nm) — it rang up or diverged; *unsettled*: not inside ±{tight} nm for good "
         "by the end of the record. Means over settled trials; p95 counts unsettled trials as longer than the record "
         "(– when the quantile falls on one).\n"]
    if doc.get("margins"):
        L.append("Margins (GM / PM) of the loops linearised at the nominal plant: the PID on the sliding plant, "
                 "PID + NIASA with eq. 13's integral gain near a reversal, (σ̂ + k_P)/τ_d, on the pre-sliding "
                 "plant it is designed for (friction a spring σ̂ to ground); \"unstable:\" where the closed loop's "
                 "eigenvalues leave the unit circle.\n")
    L += [f"- {s}" for s in findings(doc)]
    L.append("")
    L.append(f"At ±{tight} nm:\n")
    L.append(structure_table(doc, tight))
    L.append("\nHeat maps: `structure.png` (rows: PID, PID + NIASA; columns: mean, p95, unsettled and unstable "
             "fraction).\n")
    return "\n".join(L) + "\n"
