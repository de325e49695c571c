"""Rewrite imports of niasa_jax's old flat module paths to the sub-packages (niasa_jax/_aliases.py).

    python tools/rewrite_imports.py FILE_OR_DIR ...     # rewrites in place, prints what changed
    python tools/rewrite_imports.py --imports-only ...  # only import lines and quoted module paths

For code written against the flat layout (another branch, a notebook): absolute imports and dotted
strings (``"niasa_jax.montecarlo.run_trials"`` in a monkeypatch) are mapped by the longest moved
prefix; relative imports inside ``niasa_jax/`` are resolved against the file's *old* module name
(``--old-name`` when the file has already moved) and written relative to its new place.  The old
paths of everything but ``niasa_jax.montecarlo`` (now the API function only), ``niasa_jax.api``,
``niasa_jax.config`` (now a package re-exporting the schema) and ``niasa_jax.plots`` also keep
importing through niasa_jax/_aliases.py, so a missed line still runs.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from niasa_jax._aliases import MOVED  # noqa: E402

# Old paths that are not aliases (a package or the API function holds the name now) but move too.
EXTRA = {
    "niasa_jax.montecarlo": "niasa_jax.engine.batch",
    "niasa_jax.api": "niasa_jax.engine.runner",
    "niasa_jax.config": "niasa_jax.config.schema",
    "niasa_jax.plots": "niasa_jax.plots.settling",
}
TABLE = {**MOVED, **EXTRA}
# Names under an old path that are not the moved module's own (``niasa_jax.config.study`` is new).
NEW_PREFIXES = ("niasa_jax.config.schema", "niasa_jax.config.study", "niasa_jax.config.toml_io", "niasa_jax.config.plant",
                "niasa_jax.plots.settling", "niasa_jax.plots.experiment", "niasa_jax.plots.error_dynamics",
                "niasa_jax.plots.robustness", "niasa_jax.cli.")


def new_name(old: str) -> str:
    if old.startswith(NEW_PREFIXES) or old in ("niasa_jax.cli", "niasa_jax.config", "niasa_jax.plots"):
        return old
    best = max((o for o in TABLE if old == o or old.startswith(o + ".")), key=len, default=None)
    return old if best is None else TABLE[best] + old[len(best):]


def module_of(path: Path) -> str | None:
    try:
        rel = path.resolve().relative_to(ROOT).with_suffix("")
    except ValueError:
        return None
    parts = list(rel.parts)
    if parts[0] != "niasa_jax":
        return None
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _absolute(level: int, name: str, importer: str, is_pkg: bool) -> str:
    base = importer.split(".") if is_pkg else importer.split(".")[:-1]
    if level > 1:
        base = base[: len(base) - (level - 1)]
    return ".".join(base + ([name] if name else []))


def _relative(target: str, importer: str, is_pkg: bool) -> tuple[int, str]:
    here = importer.split(".") if is_pkg else importer.split(".")[:-1]
    t = target.split(".")
    common = 0
    while common < min(len(here), len(t)) and here[common] == t[common]:
        common += 1
    level = len(here) - common + 1
    return level, ".".join(t[common:])


def _is_module(name: str) -> bool:
    p = ROOT / Path(*name.split("."))
    return p.with_suffix(".py").exists() or (p / "__init__.py").exists()


FROM_ABS = re.compile(r"^(\s*)from (niasa_jax[\w.]*) import ([^()#]+?)(\s*#.*)?$")
IMPORT_AS = re.compile(r"^(\s*)import (niasa_jax[\w.]*) as (\w+)(.*)$")
FROM_REL = re.compile(r"^(\s*)from (\.+)([\w.]*) import (.+)$")
DOTTED = re.compile(r"\bniasa_jax(?:\.\w+)+")
SLASHED = re.compile(r"\bniasa_jax((?:/\w+)+)(\.py|/)")


def _new_path(m: re.Match[str]) -> str:
    """``niasa_jax/montecarlo.py`` -> ``niasa_jax/engine/batch.py`` (a path in a comment or docstring)."""
    old = "niasa_jax" + m.group(1).replace("/", ".")
    new = new_name(old)
    return new.replace(".", "/") + m.group(2)


IMPORT_LINE = re.compile(r"^\s*(from|import) ")


def rewrite(text: str, old_module: str | None, new_module: str | None, is_pkg: bool, new_is_pkg: bool | None = None,
            imports_only: bool = False) -> str:
    """``text`` with its imports rewritten; relative ones resolved against ``old_module`` (a package's
    ``__init__`` when ``is_pkg``) and written relative to ``new_module`` (``new_is_pkg``, default ``is_pkg``).
    ``imports_only``: only import statements and string literals that are a dotted path (prose stays)."""
    new_is_pkg = is_pkg if new_is_pkg is None else new_is_pkg
    out = []
    for line in text.split("\n"):
        m = FROM_ABS.match(line)
        if m:
            out.append(_rewrite_from_abs(*m.groups()))
            continue
        m = IMPORT_AS.match(line)
        if m:
            indent, name, alias, rest = m.groups()
            out.append(f"{indent}import {TABLE.get(name, new_name(name))} as {alias}{rest}")
            continue
        m = FROM_REL.match(line)
        if m and old_module and new_module:
            indent, dots, name, names = m.groups()
            old_abs = _absolute(len(dots), name, old_module, is_pkg)
            if names.strip().startswith("(") and not names.rstrip().endswith(")"):
                print(f"multi-line relative import, rewrite by hand: {line}", file=sys.stderr)
                out.append(line)
                continue
            items = [x.strip() for x in names.split("#")[0].strip().strip("()").split(",") if x.strip()]
            comment = "  #" + names.split("#", 1)[1] if "#" in names else ""
            submods = [it for it in items if new_name(f"{old_abs}.{it.split(' as ')[0]}") != f"{old_abs}.{it.split(' as ')[0]}"
                       or (old_abs == "niasa_jax" and it.split(" as ")[0] in {"config", "plots"})]
            if submods and old_abs in ("niasa_jax", "niasa_jax.commands") and len(items) > 1:
                # ``from . import a, b`` with moved modules: one line each
                lines = []
                for it in items:
                    nm, _, alias = it.partition(" as ")
                    target = new_name(f"{old_abs}.{nm}")
                    pkg, _, leaf = target.rpartition(".")
                    lvl, rest = _relative(pkg, new_module, new_is_pkg)
                    lines.append(f"{indent}from {'.' * lvl}{rest} import {leaf}{' as ' + alias if alias else (' as ' + nm if leaf != nm else '')}")
                out.append("\n".join(lines) + comment)
                continue
            if len(items) == 1 and (submods or _is_module(old_abs + "." + items[0].split(" as ")[0])):
                nm, _, alias = items[0].partition(" as ")
                target = new_name(f"{old_abs}.{nm}")
                pkg, _, leaf = target.rpartition(".")
                lvl, rest = _relative(pkg, new_module, new_is_pkg)
                alias = alias or (nm if leaf != nm else "")
                out.append(f"{indent}from {'.' * lvl}{rest} import {leaf}{' as ' + alias if alias else ''}{comment}")
                continue
            target = new_name(old_abs)
            lvl, rest = _relative(target, new_module, new_is_pkg)
            out.append(f"{indent}from {'.' * lvl}{rest} import {names}")
            continue
        if imports_only and not IMPORT_LINE.match(line):
            out.append(DOTTED.sub(lambda mm: new_name(mm.group(0)) if _in_quotes(mm, line) else mm.group(0), line))
            continue
        line = SLASHED.sub(_new_path, line)
        out.append(DOTTED.sub(lambda mm: new_name(mm.group(0)) if not _keep_dotted(mm, line) else mm.group(0), line))
    return "\n".join(out)


def _rewrite_from_abs(indent: str, base: str, names: str, comment: str | None) -> str:
    """``from niasa_jax import paper as P`` -> ``from niasa_jax.studies import error_dynamics as P``;
    names that are not moved modules stay in one import from the base's new place."""
    plain, lines = [], []
    for it in (x.strip() for x in names.split(",") if x.strip()):
        nm, _, alias = it.partition(" as ")
        full = f"{base}.{nm}"
        target = TABLE.get(full) if full in TABLE else new_name(full)
        if target != full and (full in TABLE or any(full.startswith(o + ".") for o in TABLE)):
            pkg, _, leaf = target.rpartition(".")
            alias = alias or (nm if leaf != nm else "")
            lines.append(f"{indent}from {pkg} import {leaf}{' as ' + alias if alias else ''}")
        else:
            plain.append(it)
    if plain:
        lines.insert(0, f"{indent}from {new_name(base)} import {', '.join(plain)}")
    lines[-1] += comment or ""
    return "\n".join(lines)


def _in_quotes(m: re.Match[str], line: str) -> bool:
    return m.start() > 0 and line[m.start() - 1] in "\"'"


def _keep_dotted(m: re.Match[str], line: str) -> bool:
    # A bare ``niasa_jax.montecarlo`` in prose or a call is the API function, not the engine module;
    # with an attribute (``niasa_jax.montecarlo.run_trials``) or as a quoted module name it is the engine.
    return m.group(0) == "niasa_jax.montecarlo" and not _in_quotes(m, line)


def main(argv: list[str]) -> int:
    old_name, imports_only = None, False
    if argv[:1] == ["--imports-only"]:
        imports_only, argv = True, argv[1:]
    if argv[:1] == ["--old-name"]:
        old_name, argv = argv[1], argv[2:]
    files = [f for a in argv for f in ([Path(a)] if Path(a).is_file() else sorted(Path(a).rglob("*.py")))]
    for f in files:
        text = f.read_text()
        new_module = module_of(f)
        new = rewrite(text, old_name or new_module, new_module, f.name == "__init__.py", imports_only=imports_only)
        if new != text:
            f.write_text(new)
            print(f"rewrote {f}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
