r"""A grid of controller settings batched with the Monte Carlo trials (robustness maps, tuning).

Point $j$ of a grid runs the same trials $0 \dots N-1$ as every other point (the fleet drawn from
``fold_in(key(seed), i)``), with its own controller numbers.  The batch engine sees one flat index
$g = jN + i$ (:attr:`niasa_jax.engine.batch.StaticStudy.grid`), so all points of a map go through one
compiled program, chunked and sharded like any Monte Carlo; a result depends only on
(seed, point, trial), not on the chunking.

The nominal model may follow each trial's truth or be fixed for the fleet:
$\hat\sigma = a_j\,\sigma_i + b_j$ and $\hat F_C = c_j\,F_{C,i} + d_j$ — the robustness map's
per-trial mismatch $\delta$ is $a = 1 + \delta$, $b = 0$; a deployed controller (the tuner's
candidates) is $a = 0$, $b = \hat\sigma$.  The gains $k_P$, $k_D$, $k_I$ and $\tau_d$ are per point.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import program_cache
from ..models.control import NIASAParams, PIDParams



@program_cache.serializable
class GridNumbers(NamedTuple):
    """The per-point controller numbers of a grid, each ``[points]`` (``StudyNumbers.grid``)."""
    # Fields in alphabetical order: the leaves (the compiled programs' parameters) keep the order
    # they had when these numbers were a dict (a pytree sorts a dict's keys).

    f_c_offset: jax.Array  # d [N]
    f_c_scale: jax.Array  # c in F_C_hat = c F_C + d [-]
    kd: jax.Array  # [N s/m]
    ki: jax.Array  # [N/(m s)]
    kp: jax.Array  # [N/m]
    sigma_offset: jax.Array  # b [N/m]
    sigma_scale: jax.Array  # a in sigma_hat = a sigma + b [-]
    tau_d: jax.Array  # [s]


GRID_FIELDS = ("kp", "kd", "ki", "tau_d", "sigma_scale", "sigma_offset", "f_c_scale", "f_c_offset")
assert set(GRID_FIELDS) == set(GridNumbers._fields)


@dataclass(frozen=True)
class ControllerGrid:
    """Static: ``points`` settings × ``trials`` trials; the numbers are the study numbers' ``grid``."""

    points: int
    trials: int

    def trial(self, study: Any, seed: jax.Array, g: jax.Array, dyn: Any):
        """(TrialParams, TrialInfo) of flat index ``g``: trial ``g % trials`` with setting ``g // trials``."""
        from .batch import make_trial

        point, i = g // self.trials, g % self.trials
        p, info = make_trial(study, seed, i, dyn)
        v = GridNumbers(*(a[point] for a in dyn.grid))
        dt = study.dtype
        if study.controller == "niasa":
            sigma_hat = v.sigma_scale * info.sigma + v.sigma_offset
            f_c_hat = v.f_c_scale * info.f_c + v.f_c_offset
            c = p.controller
            ctrl: Any = NIASAParams(v.kp, v.kd, v.tau_d, sigma_hat, f_c_hat, c.play_half_width, c.play_min_step)
            # The model starts at the same fraction of its own F̂_C as make_trial's (f0_frac · F̂_C).
            p = p._replace(model_force0=(p.model_force0 * (f_c_hat / c.f_c_hat)).astype(dt))
        elif study.controller == "pi_tau":
            ctrl = PIDParams(v.kp, v.kp / v.tau_d, v.kd)
        else:
            ctrl = PIDParams(v.kp, v.ki, v.kd)
        ctrl = jax.tree_util.tree_map(lambda a: jnp.asarray(a).astype(dt), ctrl)
        return p._replace(controller=ctrl), info


def grid_numbers(points: list[dict[str, float]], base: Any) -> GridNumbers:
    """The grid's numbers for a list of settings; a key missing from a point takes the study's value
    (``base`` is build_study's :class:`~niasa_jax.engine.batch.StudyNumbers`: fixed σ̂ and F̂_C, i.e.
    scale 0 and offset σ̂)."""
    default = {"kp": base.kp, "kd": base.kd, "ki": base.ki, "tau_d": base.tau_d, "sigma_scale": 0.0,
               "sigma_offset": base.sigma_hat, "f_c_scale": 0.0, "f_c_offset": base.f_c_hat}
    f64 = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32  # type: ignore[attr-defined]  # (a dynamic attribute of jax.config)
    out = GridNumbers(**{k: jnp.asarray(np.array([float(pt.get(k, default[k])) for pt in points]), dtype=f64)
                         for k in GRID_FIELDS})
    unknown = {k for pt in points for k in pt} - set(GRID_FIELDS)
    if unknown:
        raise ValueError(f"unknown grid fields {sorted(unknown)}; expected {GRID_FIELDS}")
    return out


def with_grid(study: Any, dyn: Any, points: list[dict[str, float]], trials: int) -> tuple[Any, Any]:
    """The static study and numbers that run ``trials`` trials at each of ``points`` (flat indices
    ``0 .. len(points)·trials − 1``; see :func:`split`)."""
    return replace(study, grid=ControllerGrid(len(points), trials)), dyn._replace(grid=grid_numbers(points, dyn))


def split(results: dict[str, np.ndarray], points: int, trials: int) -> dict[str, np.ndarray]:
    """Per-flat-index results reshaped to [point, trial, ...]."""
    return {k: v.reshape((points, trials) + v.shape[1:]) for k, v in results.items()}
