"""The flat module paths of niasa_jax before its sub-packages, kept importable.

``import niasa_jax.robustness`` and ``from niasa_jax.friction import Dahl`` (docs, notebooks, code
written against the flat layout) load the module at its new place (``niasa_jax.studies.robustness``)
under both names: one module object, so a monkeypatch through either name is seen by both.  New
code imports the new paths (tools/rewrite_imports.py rewrites old ones).

Not aliased: ``niasa_jax.montecarlo`` is the API function only (the engine is
``niasa_jax.engine.batch``), ``niasa_jax.config`` and ``niasa_jax.plots`` are packages now
(``niasa_jax.config`` re-exports its schema's names), and ``niasa_jax.api`` is the runner
(``niasa_jax.engine.runner``, whose public names are niasa_jax's).  In ``identification``, the module
``identification.logs`` is the package ``identification.mcap`` (its public names; the private ones
moved into its modules), ``identification.model`` (the force prediction) is
``identification.inverse_dynamics`` and ``identification.models`` (the candidate friction forms
scored on held-out moves) ``identification.model_choice``.
"""

from __future__ import annotations

import importlib
import importlib.machinery
import sys
import types

# old module (or package: its submodules follow) -> new
MOVED: dict[str, str] = {
    "niasa_jax.study": "niasa_jax.config.study",
    "niasa_jax.toml_io": "niasa_jax.config.toml_io",
    "niasa_jax.plant": "niasa_jax.config.plant",
    "niasa_jax.friction": "niasa_jax.models.friction",
    "niasa_jax.control": "niasa_jax.models.control",
    "niasa_jax.profiles": "niasa_jax.models.profiles",
    "niasa_jax.servo": "niasa_jax.models.servo",
    "niasa_jax.simulate": "niasa_jax.engine.simulate",
    "niasa_jax.metrics": "niasa_jax.engine.metrics",
    "niasa_jax.fleet": "niasa_jax.engine.fleet",
    "niasa_jax.checkpoint": "niasa_jax.engine.checkpoint",
    "niasa_jax.distributed": "niasa_jax.engine.distributed",
    "niasa_jax.program_cache": "niasa_jax.engine.program_cache",
    "niasa_jax.stats": "niasa_jax.engine.stats",
    "niasa_jax.grid": "niasa_jax.engine.grid",
    "niasa_jax.reference_numpy": "niasa_jax.engine.reference_numpy",
    "niasa_jax.paper": "niasa_jax.studies.error_dynamics",
    "niasa_jax.experiment": "niasa_jax.studies.experiment",
    "niasa_jax.robustness": "niasa_jax.studies.robustness",
    "niasa_jax.tune": "niasa_jax.studies.tune",
    "niasa_jax.logsim": "niasa_jax.studies.logsim",
    "niasa_jax.plots_experiment": "niasa_jax.plots.experiment",
    "niasa_jax.plots_paper": "niasa_jax.plots.error_dynamics",
    "niasa_jax.plots_robust": "niasa_jax.plots.robustness",
    "niasa_jax.outputs": "niasa_jax.cli.outputs",
    "niasa_jax.commands": "niasa_jax.cli.commands",
    "niasa_jax.commands.argtypes": "niasa_jax.cli.argtypes",
    "identification.logs": "identification.mcap",
    "identification.model": "identification.inverse_dynamics",
    "identification.models": "identification.model_choice",
}


def new_name(old: str) -> str | None:
    """The module's new dotted name, or None if ``old`` did not move."""
    best = max((o for o in MOVED if old == o or old.startswith(o + ".")), key=len, default=None)
    return None if best is None else MOVED[best] + old[len(best):]


class _AliasFinder:
    """Finds an old name first (before the path finder could load a second copy of the file); a
    meta path finder and its loader by their methods (importlib.abc costs import time for nothing)."""

    def find_spec(self, fullname: str, path: object = None, target: object = None) -> importlib.machinery.ModuleSpec | None:
        if not fullname.startswith(("niasa_jax.", "identification.")) or new_name(fullname) is None:
            return None
        return importlib.machinery.ModuleSpec(fullname, self)  # type: ignore[arg-type]

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> types.ModuleType:
        new = new_name(spec.name)
        assert new is not None
        return importlib.import_module(new)  # the module itself: its __name__ and __spec__ stay the new ones

    def exec_module(self, module: types.ModuleType) -> None:
        pass  # already executed under its new name


def install() -> None:
    if not any(isinstance(f, _AliasFinder) for f in sys.meta_path):
        sys.meta_path.insert(0, _AliasFinder())
