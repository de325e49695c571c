"""The packages' import graph and a few design counts, from the source alone (nothing is imported).

    python tools/import_graph.py            # table
    python tools/import_graph.py --json     # the same as JSON

Prints, for niasa_jax/ and identification/:

- modules per folder;
- floors: the length of the longest chain of imports (a module on floor 0 imports no other module of
  the packages; floor n imports one on floor n-1), every import counted, the late ones inside
  functions too, over the graph with each circle contracted to one node;
- circles: the strongly connected groups of modules (two or more modules that import each other,
  directly or through others), listed;
- library -> CLI imports: imports of a command-line module (``niasa_jax.cli*``, ``*.commands*``)
  from a module that is not one;
- configuration-key string subscripts: ``x["key"]`` / ``x.get("key")`` with ``key`` a section or a
  key of the study configuration (``niasa_jax`` config defaults), outside the TOML/JSON edge (the
  modules that read and write those files, :data:`EDGE_SUFFIXES`).  Not counted, because the dict
  is not the study configuration though a key shares a name with one of its keys: a subscript of a
  log's metadata (``metadata[...]``, ``log.metadata.get(...)``, ``(metadata or {}).get(...)``: the
  MCAP metadata records ``stage`` and ``controller`` describe the logged machine, strings by name,
  not the study's sections) and the lines of the functions in :data:`NOT_CONFIG` (each with its reason).
"""

from __future__ import annotations

import ast
import json
import re
import sys
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("niasa_jax", "identification")
# Where configuration dicts are read from and written to TOML/JSON (string keys belong there).
EDGE_SUFFIXES = ("config.schema", "config.toml_io", "config.study", "config.plant",  # after the restructure
                 "niasa_jax.config", "niasa_jax.toml_io", "niasa_jax.study", "niasa_jax.plant")  # before

# Functions (module.function) whose string subscripts are not the study configuration, and why.
NOT_CONFIG = {
    "identification.validate.read_controller": "reads a controller TOML file: its [controller] table is the logged "
                                               "machine's controller (pid | niasa | position_velocity gains), not the study's",
    "identification.fleet.drift_series": "a fleet window row's duration_s is the window's length (fleet.json), not move.duration_s",
    "niasa_jax.engine.stats.from_bytes": "a statistics file's own meta record (tolerances_nm of the bins it holds), "
                                         "read back from the checkpoint's .npz, not the study",
    "niasa_jax.plots.settling.traces_figure": "a trace's per-trial draw mass_error (an array over trials), not the "
                                               "configuration key of the same name",
    "niasa_jax.studies.experiment.describe_move": "a trace's per-trial draw mass_error (one move's value), not the "
                                                  "configuration key of the same name",
}
_METADATA = re.compile(r"metadata(\s+or\s+\{\}\))?$")  # the receiver of a subscript of a log's metadata


def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for p in sorted((ROOT / pkg).rglob("*.py")):
            rel = p.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = p
    return out


def _resolve(name: str, mods: dict[str, Path], importer: str, level: int, is_pkg: bool) -> str | None:
    if level:
        base = importer.split(".") if is_pkg else importer.split(".")[:-1]
        base = base[: len(base) - (level - 1)] if level > 1 else base
        name = ".".join(base + ([name] if name else []))
    while name and name not in mods:
        name = name.rpartition(".")[0]
    return name or None


def _module_level(tree: ast.AST) -> list[ast.AST]:
    """The nodes run when the module is imported: not inside functions or ``if TYPE_CHECKING:``."""
    out: list[ast.AST] = []
    todo = list(ast.iter_child_nodes(tree))
    while todo:
        n = todo.pop()
        if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            continue
        if isinstance(n, ast.If) and "TYPE_CHECKING" in ast.unparse(n.test):
            todo.extend(n.orelse)
            continue
        out.append(n)
        todo.extend(ast.iter_child_nodes(n))
    return out


def graph(mods: dict[str, Path], late: bool = True) -> dict[str, set[str]]:
    """module -> the package modules it imports (``late``: also inside functions)."""
    edges: dict[str, set[str]] = defaultdict(set)
    for mod, path in mods.items():
        is_pkg = path.name == "__init__.py"
        tree = ast.parse(path.read_text(), str(path))
        for node in (ast.walk(tree) if late else _module_level(tree)):
            targets: list[str | None] = []
            if isinstance(node, ast.Import):
                targets = [_resolve(a.name, mods, mod, 0, is_pkg) for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = _resolve(node.module or "", mods, mod, node.level, is_pkg)
                # ``from pkg import submodule``: the submodule is the target when it is one
                for a in node.names:
                    prefix = base or ""
                    cand = f"{prefix}.{a.name}" if prefix else a.name
                    targets.append(cand if cand in mods else base)
            for t in targets:
                if t and t != mod and t.split(".")[0] in PACKAGES:
                    edges[mod].add(t)
    return edges


def sccs(nodes: list[str], edges: dict[str, set[str]]) -> list[list[str]]:
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]
    sys.setrecursionlimit(10000)

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            out.append(sorted(comp))

    for v in nodes:
        if v not in index:
            visit(v)
    return out


def floors(nodes: list[str], edges: dict[str, set[str]], comps: list[list[str]]) -> int:
    comp_of = {m: i for i, c in enumerate(comps) for m in c}
    cedges: dict[int, set[int]] = defaultdict(set)
    for a, bs in edges.items():
        for b in bs:
            if comp_of[a] != comp_of[b]:
                cedges[comp_of[a]].add(comp_of[b])
    memo: dict[int, int] = {}

    def height(c: int) -> int:
        if c not in memo:
            memo[c] = 1 + max((height(d) for d in cedges.get(c, ())), default=-1)
        return memo[c]

    return 1 + max(height(i) for i in range(len(comps)))


def is_cli(mod: str) -> bool:
    return mod.startswith("niasa_jax.cli") or ".commands" in mod or mod == "niasa_jax.commands"


def config_keys() -> set[str]:
    """Section and key names of the study configuration, read from the defaults' source."""
    for cand in ("niasa_jax/config/schema.py", "niasa_jax/config.py"):
        p = ROOT / cand
        if p.exists():
            tree = ast.parse(p.read_text())
            for node in tree.body:
                target = node.target if isinstance(node, ast.AnnAssign) else (node.targets[0] if isinstance(node, ast.Assign) else None)
                if isinstance(target, ast.Name) and target.id == "DEFAULTS" and isinstance(node.value, ast.Dict):
                    keys = set()
                    for k, v in zip(node.value.keys, node.value.values):
                        keys.add(k.value)  # type: ignore[union-attr]
                        if isinstance(v, ast.Dict):
                            keys |= {kk.value for kk in v.keys if isinstance(kk, ast.Constant)}
                    return keys
    raise SystemExit("no DEFAULTS found")


def _not_config_lines(mod: str, text: str) -> set[int]:
    """Line numbers of the module's functions named in :data:`NOT_CONFIG`."""
    names = {f.rpartition(".")[2] for f in NOT_CONFIG if f.rpartition(".")[0] == mod}
    if not names:
        return set()
    return {i for node in ast.walk(ast.parse(text)) if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.name in names
            for i in range(node.lineno, (node.end_lineno or node.lineno) + 1)}


def key_subscripts(mods: dict[str, Path], keys: set[str]) -> dict[str, int]:
    pat = re.compile(r"""(\[\s*|\.get\(\s*|\.pop\(\s*|\.setdefault\(\s*)["']([A-Za-z_0-9]+)["']""")
    out = {}
    for mod, path in mods.items():
        if is_cli(mod) or any(mod.endswith(s) for s in EDGE_SUFFIXES):
            continue
        text = path.read_text()
        skip = _not_config_lines(mod, text)
        n = 0
        for i, line in enumerate(text.splitlines(), 1):
            if i not in skip:
                n += sum(1 for m in pat.finditer(line) if m.group(2) in keys and not _METADATA.search(line[:m.start()]))
        if n:
            out[mod] = n
    return out


def report() -> dict:
    mods = modules()
    nodes = sorted(mods)
    edges = graph(mods)
    comps = sccs(nodes, edges)
    circles = [c for c in comps if len(c) > 1]
    per_folder: dict[str, int] = defaultdict(int)
    for m, p in mods.items():
        per_folder[str(p.parent.relative_to(ROOT))] += 1
    top = graph(mods, late=False)
    top_floors = floors(nodes, top, sccs(nodes, top))
    lib_cli = sorted(f"{a} -> {b}" for a, bs in edges.items() for b in bs if not is_cli(a) and is_cli(b))
    subs = key_subscripts(mods, config_keys())
    dyn = sum(len(re.findall(r"""\bdyn\[["']""", p.read_text())) for p in mods.values())
    return {"modules": len(mods), "modules_per_folder": dict(sorted(per_folder.items())),
            "floors": floors(nodes, edges, comps), "floors_module_level": top_floors, "circles": circles, "library_to_cli_imports": lib_cli,
            "config_key_subscripts": sum(subs.values()),
            "config_key_subscripts_niasa_jax": sum(n for m, n in subs.items() if m.startswith("niasa_jax")),
            "dyn_string_subscripts": dyn, "config_key_subscripts_per_module": dict(sorted(subs.items()))}


def main(argv: list[str]) -> int:
    r = report()
    if "--json" in argv:
        print(json.dumps(r, indent=1))
        return 0
    print(f"modules: {r['modules']}")
    for folder, n in r["modules_per_folder"].items():
        print(f"  {folder + '/':<32} {n}")
    print(f"floors: {r['floors']} (every import), {r['floors_module_level']} (module-level imports only)")
    print(f"circles: {len(r['circles'])}")
    for c in r["circles"]:
        print("  " + " <-> ".join(c))
    print(f"library -> CLI imports: {len(r['library_to_cli_imports'])}")
    for e in r["library_to_cli_imports"]:
        print("  " + e)
    print(f"configuration-key string subscripts outside the TOML/JSON edge: {r['config_key_subscripts']} "
          f"({r['config_key_subscripts_niasa_jax']} in niasa_jax); dyn[\"...\"] subscripts: {r['dyn_string_subscripts']}")
    for m, n in r["config_key_subscripts_per_module"].items():
        print(f"  {m:<40} {n}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
