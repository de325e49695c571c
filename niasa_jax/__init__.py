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
* the paper's error dynamics (Section V): :class:`TableI`, :func:`error_dynamics` (one case, eqs.
  35–38 with the erratum), :func:`error_dynamics_batch` (over δ × τ_d),
  :func:`error_dynamics_direct` (eq. 3 + eq. 17 in physical states), :func:`error_dynamics_results`,
  :func:`massless_stability`, :func:`robust_stability_results`, :func:`settling_ms`;
* :class:`NiasaError`: every user error (one line naming the key, file or option).

Submodules stay importable (``niasa_jax.paper``, ``niasa_jax.friction``, ...).  Importing the package
is cheap: the names load on first use, and JAX is imported only then.
"""

from __future__ import annotations

import importlib
import sys
import types
from typing import TYPE_CHECKING, Any

# public name -> (module, attribute)
_EXPORTS: dict[str, tuple[str, str]] = {
    "Study": ("niasa_jax.study", "Study"),
    "SimSection": ("niasa_jax.study", "SimSection"),
    "StageSection": ("niasa_jax.study", "StageSection"),
    "FrictionSection": ("niasa_jax.study", "FrictionSection"),
    "MoveSection": ("niasa_jax.study", "MoveSection"),
    "FeedforwardSection": ("niasa_jax.study", "FeedforwardSection"),
    "ControllerSection": ("niasa_jax.study", "ControllerSection"),
    "Distribution": ("niasa_jax.study", "Distribution"),
    "Uniform": ("niasa_jax.study", "Uniform"),
    "LogUniform": ("niasa_jax.study", "LogUniform"),
    "Normal": ("niasa_jax.study", "Normal"),
    "LogNormal": ("niasa_jax.study", "LogNormal"),
    "MonteCarloResult": ("niasa_jax.api", "MonteCarloResult"),
    "trace": ("niasa_jax.api", "trace"),
    "Traces": ("niasa_jax.api", "Traces"),
    "configure": ("niasa_jax.runtime", "configure"),
    "NiasaError": ("niasa_jax.errors", "NiasaError"),
    "TableI": ("niasa_jax.paper", "TableI"),
    "error_dynamics": ("niasa_jax.paper", "simulate"),
    "error_dynamics_batch": ("niasa_jax.paper", "simulate_batch"),
    "error_dynamics_direct": ("niasa_jax.paper", "simulate_direct"),
    "error_dynamics_results": ("niasa_jax.paper", "error_dynamics_results"),
    "massless_stability": ("niasa_jax.paper", "massless_stability"),
    "robust_stability_results": ("niasa_jax.paper", "robust_stability_results"),
    "settling_ms": ("niasa_jax.paper", "settling_ms"),
}

__all__ = ["montecarlo", *_EXPORTS]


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


class _Package(types.ModuleType):
    """The package's module type: ``niasa_jax.montecarlo`` is the API function, for good.

    The engine module ``niasa_jax/montecarlo.py`` has the same name, and importing it binds it as
    the package's attribute ``montecarlo``.  The attribute stays the function
    (:func:`niasa_jax.api.montecarlo`), which also forwards attribute access to that module, so
    ``import niasa_jax.montecarlo as mc; mc.build_study`` and ``from niasa_jax.montecarlo import X``
    keep working.
    """

    @property
    def montecarlo(self) -> Any:
        from .api import MODULE_FUNCTION

        return MODULE_FUNCTION

    @montecarlo.setter
    def montecarlo(self, value: Any) -> None:
        if not (isinstance(value, types.ModuleType) and value.__name__ == __name__ + ".montecarlo"):
            raise AttributeError("niasa_jax.montecarlo is the API function and cannot be replaced")


sys.modules[__name__].__class__ = _Package


if TYPE_CHECKING:  # for type checkers and IDEs: the same names, imported eagerly
    from .api import MonteCarloResult as MonteCarloResult
    from .api import Traces as Traces
    from .api import montecarlo as montecarlo
    from .api import trace as trace
    from .errors import NiasaError as NiasaError
    from .paper import TableI as TableI
    from .paper import error_dynamics_results as error_dynamics_results
    from .paper import massless_stability as massless_stability
    from .paper import robust_stability_results as robust_stability_results
    from .paper import settling_ms as settling_ms
    from .paper import simulate as error_dynamics
    from .paper import simulate_batch as error_dynamics_batch
    from .paper import simulate_direct as error_dynamics_direct
    from .runtime import configure as configure
    from .study import (ControllerSection, Distribution, FeedforwardSection, FrictionSection, LogNormal, LogUniform,
                        MoveSection, Normal, SimSection, StageSection, Study, Uniform)
