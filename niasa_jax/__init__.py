"""niasa-jax: nanometre settling of precision stages with friction, in JAX.

A fleet Monte Carlo of move-and-settle trials (Dahl and other friction models, a stage plant at the
servo rate, PID and PID + NIASA, whose integral gain follows a Dahl friction model), and the
paper's error dynamics.  SI units everywhere; results in ms and nm say so in their names.

    import niasa_jax as nj
    nj.configure()                        # optional, first: one XLA device per core, compile cache
    study = nj.Study()                    # the paper's experiment; Study.from_toml("study.toml")
    r = nj.montecarlo(study, trials=2000, seed=1)
    r.summary["niasa"]["3"]["mean_ms"]    # mean settling time to ±3 nm [ms]
    r.reduction_pct["3"], r.reduction_ci95_pct["3"]
    r.plot("fig10.png"); r.to_json()

Names (``__all__``):

* :class:`Study` and its sections and distributions (:class:`Uniform`, :class:`LogUniform`,
  :class:`Normal`, :class:`LogNormal`): the typed, frozen study configuration;
* :func:`montecarlo` → :class:`MonteCarloResult`; :func:`trace` → :class:`Traces`;
* :func:`configure`: the process set-up the ``niasa`` command uses;
* :func:`robustness_maps`: NIASA over the fleet when friction is not Dahl and the nominal model is
  off (``niasa robustness``'s ``robustness.json``);
* the paper's error dynamics (Section V): :class:`TableI`, :func:`error_dynamics` (one case, eqs.
  35–38 with the erratum), :func:`error_dynamics_batch` (over δ × τ_d),
  :func:`error_dynamics_direct` (eq. 3 + eq. 17 in physical states), :func:`error_dynamics_results`,
  :func:`massless_stability`, :func:`robust_stability_results`, :func:`settling_ms`;
* :class:`NiasaError`: every user error (one line naming the key, file or option).

The package is laid out by concept (one line each; the public names above come from them):

* ``config/``: the typed study (:mod:`.config.study`), its schema, defaults and validation
  (:mod:`.config.schema`), TOML writing, identified plant files as study settings (:mod:`.config.plant`);
* ``models/``: one trial's physics: ``friction/`` (one model per file), ``control/`` (PID, NIASA),
  move profiles, servo-loop effects;
* ``engine/``: the jitted time loop of one trial (:mod:`.engine.simulate`), settling metrics, the
  batched chunks (:mod:`.engine.batch`), the study runner (:mod:`.engine.runner`), fleet chunking,
  checkpoints, processes, statistics and the compiled-program cache;
* ``studies/``: what is built on the engine: the paper's error dynamics (Section V) and experiment
  (Section VI), robustness maps, tuning, simulated stage logs;
* ``plots/``: the figures (host-side matplotlib);
* ``cli/``: the ``niasa`` command (``cli/commands/``: one module per subcommand); no library module
  imports it.

Submodules are importable (``niasa_jax.studies.robustness``, ``niasa_jax.models.friction``, ...), and
so are the flat paths of an earlier layout (``niasa_jax.robustness``: :mod:`niasa_jax._aliases`).
Importing the package is cheap: the names load on first use, and JAX is imported only then.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from . import _aliases

_aliases.install()

# public name -> (module, attribute)
_EXPORTS: dict[str, tuple[str, str]] = {
    "montecarlo": ("niasa_jax.engine.runner", "montecarlo"),
    "Study": ("niasa_jax.config.study", "Study"),
    "SimSection": ("niasa_jax.config.study", "SimSection"),
    "StageSection": ("niasa_jax.config.study", "StageSection"),
    "FrictionSection": ("niasa_jax.config.study", "FrictionSection"),
    "MoveSection": ("niasa_jax.config.study", "MoveSection"),
    "FeedforwardSection": ("niasa_jax.config.study", "FeedforwardSection"),
    "ControllerSection": ("niasa_jax.config.study", "ControllerSection"),
    "ServoSection": ("niasa_jax.config.study", "ServoSection"),
    "Distribution": ("niasa_jax.config.study", "Distribution"),
    "Uniform": ("niasa_jax.config.study", "Uniform"),
    "LogUniform": ("niasa_jax.config.study", "LogUniform"),
    "Normal": ("niasa_jax.config.study", "Normal"),
    "LogNormal": ("niasa_jax.config.study", "LogNormal"),
    "MonteCarloResult": ("niasa_jax.engine.runner", "MonteCarloResult"),
    "trace": ("niasa_jax.engine.runner", "trace"),
    "Traces": ("niasa_jax.engine.runner", "Traces"),
    "configure": ("niasa_jax.runtime", "configure"),
    "robustness_maps": ("niasa_jax.studies.robustness", "maps"),
    "NiasaError": ("niasa_jax.errors", "NiasaError"),
    "TableI": ("niasa_jax.studies.error_dynamics", "TableI"),
    "error_dynamics": ("niasa_jax.studies.error_dynamics", "simulate"),
    "error_dynamics_batch": ("niasa_jax.studies.error_dynamics", "simulate_batch"),
    "error_dynamics_direct": ("niasa_jax.studies.error_dynamics", "simulate_direct"),
    "error_dynamics_results": ("niasa_jax.studies.error_dynamics", "error_dynamics_results"),
    "massless_stability": ("niasa_jax.studies.error_dynamics", "massless_stability"),
    "robust_stability_results": ("niasa_jax.studies.error_dynamics", "robust_stability_results"),
    "settling_ms": ("niasa_jax.studies.error_dynamics", "settling_ms"),
}

__all__ = list(_EXPORTS)


def __getattr__(name: str) -> Any:
    try:
        module, attr = _EXPORTS[name]
    except KeyError:
        raise AttributeError(f"module 'niasa_jax' has no attribute {name!r}") from None
    value = getattr(importlib.import_module(module), attr)
    globals()[name] = value  # load once
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


if TYPE_CHECKING:  # for type checkers and IDEs: the same names, imported eagerly
    from .engine.runner import MonteCarloResult as MonteCarloResult
    from .engine.runner import Traces as Traces
    from .engine.runner import montecarlo as montecarlo
    from .engine.runner import trace as trace
    from .errors import NiasaError as NiasaError
    from .studies.error_dynamics import TableI as TableI
    from .studies.error_dynamics import error_dynamics_results as error_dynamics_results
    from .studies.error_dynamics import massless_stability as massless_stability
    from .studies.error_dynamics import robust_stability_results as robust_stability_results
    from .studies.error_dynamics import settling_ms as settling_ms
    from .studies.error_dynamics import simulate as error_dynamics
    from .studies.error_dynamics import simulate_batch as error_dynamics_batch
    from .studies.error_dynamics import simulate_direct as error_dynamics_direct
    from .studies.robustness import maps as robustness_maps
    from .runtime import configure as configure
    from .config.study import (ControllerSection, Distribution, FeedforwardSection, FrictionSection, LogNormal,
                               LogUniform, MoveSection, Normal, ServoSection, SimSection, StageSection, Study, Uniform)
