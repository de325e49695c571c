"""The package layout: no import circles, no library module importing the CLI, the API function
``niasa_jax.montecarlo`` with no module of that name, and the flat module paths of the earlier layout
loading the moved modules themselves (tools/import_graph.py measures the graph from the source)."""

import importlib
import importlib.util
import pkgutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _graph():
    spec = importlib.util.spec_from_file_location("import_graph", ROOT / "tools" / "import_graph.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_no_circles_and_no_library_module_imports_the_cli():
    g = _graph()
    r = g.report()
    assert r["circles"] == [] and r["library_to_cli_imports"] == []
    # the graph sees a circle and a library -> CLI edge where there is one (the check can fail)
    mods = {"niasa_jax.a": None, "niasa_jax.b": None, "niasa_jax.cli.x": None}
    edges = {"niasa_jax.a": {"niasa_jax.b"}, "niasa_jax.b": {"niasa_jax.a", "niasa_jax.cli.x"}}
    assert [c for c in g.sccs(sorted(mods), edges) if len(c) > 1] == [["niasa_jax.a", "niasa_jax.b"]]
    assert g.is_cli("niasa_jax.cli.x") and g.is_cli("identification.commands.log") and not g.is_cli("niasa_jax.engine.batch")


def test_config_key_count_skips_log_metadata_and_the_named_functions_only(tmp_path):
    """A log's metadata record named ``stage`` and the functions of NOT_CONFIG are not the study
    configuration; a study dict subscripted by the same key is counted (the count can fail)."""
    import ast

    g = _graph()
    src = tmp_path / "m.py"
    src.write_text("def f(cfg, log, metadata):\n"
                   "    a = metadata.get('stage', {})\n"
                   "    b = (log.metadata or {}).get('stage', {})\n"
                   "    return cfg['stage'], cfg.get('friction'), a, b\n")
    assert g.key_subscripts({"identification.m": src}, {"stage", "friction"}) == {"identification.m": 2}
    mods = g.modules()
    for name in g.NOT_CONFIG:  # each names a function that exists
        mod, _, fn = name.rpartition(".")
        tree = ast.parse(mods[mod].read_text())
        assert any(isinstance(n, ast.FunctionDef) and n.name == fn for n in ast.walk(tree)), name


def test_montecarlo_is_the_function_and_no_module():
    import niasa_jax as nj
    from niasa_jax.engine.runner import montecarlo

    assert nj.montecarlo is montecarlo and callable(nj.montecarlo)
    assert "montecarlo" not in {m.name for m in pkgutil.iter_modules(nj.__path__)}
    assert type(nj).__name__ == "module"  # a plain module: no module-class swap


def test_old_flat_paths_are_the_moved_modules():
    import niasa_jax  # noqa: F401  (installs the aliases)
    from niasa_jax._aliases import MOVED

    for old, new in MOVED.items():
        assert importlib.import_module(old) is importlib.import_module(new), old
    from niasa_jax.models.friction.dahl import dahl_step
    from niasa_jax.models.friction.dahl import dahl_step as dahl_step_new

    assert dahl_step is dahl_step_new
    assert sys.modules["niasa_jax.models.friction.dahl"] is sys.modules["niasa_jax.models.friction.dahl"]


def test_old_paths_in_a_fresh_process_load_each_file_once():
    code = ("import sys, niasa_jax.plant, niasa_jax.config.plant as b, niasa_jax.friction.gms as g\n"
            "import niasa_jax.models.friction.gms as g2\n"
            "files = [m.__file__ for n, m in sys.modules.items() if n.startswith('niasa_jax') and getattr(m, '__file__', None)]\n"
            "assert niasa_jax.plant is b and g is g2\n"
            "mods = {id(m) for n, m in sys.modules.items() if n.startswith('niasa_jax') and getattr(m, '__file__', None)}\n"
            "assert len(mods) == len(set(files)) < len(files), (len(mods), len(set(files)), len(files))\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr


def test_the_typed_study_and_the_toml_defaults_agree():
    """The sections' fields, written out in niasa_jax/config/study.py, are the TOML edge's keys and
    defaults (niasa_jax.config.DEFAULTS: deep_merge and the unknown-key check), in the same order."""
    import dataclasses

    from niasa_jax.config import DEFAULTS
    from niasa_jax.config.study import SECTIONS, Study

    assert list(SECTIONS) == list(DEFAULTS) == [f.name for f in dataclasses.fields(Study)]
    for name, cls in SECTIONS.items():
        assert [f.name for f in dataclasses.fields(cls)] == list(DEFAULTS[name]), name
    assert Study().to_dict() == DEFAULTS
    assert repr(Study().to_dict()) == repr(DEFAULTS)  # also int vs float (3 vs 3.0) and key order
