"""Traced chunk programs kept on disk, so that a repeated run skips tracing and lowering too.

JAX's persistent compilation cache (:mod:`niasa_jax.runtime`) keeps the *compiled* chunk program,
but every process still traces the Python simulator into a jaxpr and lowers it to StableHLO before
it can look the program up: about 0.75 CPU-s per controller for the default study, a quarter of a
warm ``niasa montecarlo --trials 2000`` (``benchmarks/startup.py``).  This module stores the lowered
program itself, as a serialised :mod:`jax.export` artefact, under ``<cache>/niasa-programs/``
(JAX's cache ignores the sub-directory), keyed by everything that determines it:

* the static study (its full ``repr``), the chunk shape, the dynamic arguments' tree, shapes and
  dtypes, the device count and platform;
* the JAX and jaxlib versions and the JAX options that change what is traced (x64, the PRNG);
* the source of every module of :mod:`niasa_jax` and of ``identification`` beside it (a SHA-256
  over the files), so an edited simulator or fit never runs an old program.

``identification.fit`` stores its Levenberg–Marquardt programs the same way (single-device:
``mesh`` None), which took 0.9 s of tracing and lowering in every ``niasa identify`` process.

Every run with the cache on executes the exported program, the first one included (it exports,
stores, and runs what it stored), so a first and a repeated run compile the same module: results
are bit-identical (tests/test_startup.py), and bit-identical to ``--no-compile-cache`` runs,
which trace as before (tested).  A missing, unreadable or stale file is traced again and
rewritten (atomically); a directory that cannot be written only costs the saving.
Multi-process studies trace as before (their mesh spans processes), and so does a process in
which a script has replaced one of the package's functions (``montecarlo.make_trial = wrapper``,
as ``benchmarks/fleet.py`` does): the sources would not say what is traced.
"""

from __future__ import annotations

import functools
import hashlib
import os
import sys
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np

SUBDIR = "niasa-programs"
MAX_FILES = 256  # oldest (by modification time) removed beyond this; one program is ~40 kB


def _roots() -> tuple[Path, ...]:
    """The source trees whose programs are stored: ``niasa_jax/`` and, beside it, ``identification/``."""
    own = Path(__file__).resolve().parents[1]  # niasa_jax/
    ident = own.parent / "identification"
    return (own, ident) if (ident / "__init__.py").is_file() else (own,)


@functools.lru_cache(maxsize=1)
def source_digest() -> str:
    """SHA-256 over the packages' Python sources (relative path and bytes of every ``*.py`` of
    :func:`_roots`)."""
    h = hashlib.sha256()
    for root in _roots():
        for p in sorted(root.rglob("*.py")):
            h.update(str(p.relative_to(root.parent)).encode())
            h.update(b"\0")
            h.update(p.read_bytes())
            h.update(b"\0")
    return h.hexdigest()


def patched_from_outside() -> bool:
    """Whether a module of the package holds a function written outside the package and outside
    the installed libraries (e.g. a script's ``montecarlo.make_trial = wrapper``): what would be
    traced is then not what the sources say."""
    import sysconfig

    roots = _roots()
    own = tuple(str(r) for r in roots)
    names = tuple(r.name for r in roots)  # niasa_jax, identification
    libs = tuple({os.path.realpath(sysconfig.get_paths()[k]) for k in ("stdlib", "platstdlib", "purelib", "platlib")})
    for name, mod in list(sys.modules.items()):
        if mod is None or getattr(mod, "__name__", name) == __name__ or name.split(".", 1)[0] not in names:
            continue  # (this module is not traced; under an old flat name, niasa_jax._aliases, it is still this one)
        for value in list(vars(mod).values()):
            file = getattr(getattr(value, "__code__", None), "co_filename", None)
            if file is None or file.startswith("<"):
                continue
            file = os.path.realpath(file)
            if not file.startswith(own) and not file.startswith(libs):
                return True
    return False


def directory() -> Path | None:
    """``<compilation cache>/niasa-programs``, or None when the compilation cache is off."""
    if not jax.config.jax_enable_compilation_cache:  # type: ignore[attr-defined]  # (a dynamic attribute of jax.config)
        return None
    base = jax.config.jax_compilation_cache_dir  # type: ignore[attr-defined]  # (a dynamic attribute of jax.config)
    return Path(base) / SUBDIR if base else None


def program_key(name: str, static: Any, args: tuple[Any, ...], mesh: jax.sharding.Mesh | None) -> str:
    """The file name (hex digest) of the program ``name`` of ``static`` on ``args`` and ``mesh``
    (None: a program of one device, the default one)."""
    import jaxlib

    with np.printoptions(threshold=sys.maxsize):  # no '...' in the repr of an array inside ``static``
        static_repr = repr(static)
    leaves, tree = jax.tree_util.tree_flatten(args)
    # (a weak type changes how the program is traced: a weakly typed scalar promotes to its partner's dtype)
    where = (f"{mesh.devices.size}:{mesh.devices.flat[0].platform}:{mesh.axis_names}" if mesh is not None
             else f"1:{jax.devices()[0].platform}:local")
    parts = [
        name, static_repr, str(tree), repr([(tuple(np.shape(a)), str(a.dtype), bool(getattr(a, "weak_type", False))) for a in leaves]),
        where,
        jax.__version__, jaxlib.__version__, str(jax.config.jax_enable_x64),  # type: ignore[attr-defined]  # (a dynamic attribute of jax.config)
        str(jax.config.jax_default_prng_impl), str(jax.config.jax_threefry_partitionable), source_digest(),  # type: ignore[attr-defined]  # (a dynamic attribute of jax.config)
    ]
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()


# NamedTuples that appear in an exported program's arguments (the study numbers): jax.export
# serialises a pytree only of registered types.  Registered on the first export or load, so that
# importing the engine does not import jax.export.
_NAMEDTUPLES: list[type] = []
_registered: set[type] = set()


def serializable(cls: type) -> type:
    """Class decorator: a NamedTuple that may be an argument of an exported program."""
    _NAMEDTUPLES.append(cls)
    return cls


def _register() -> None:
    from jax import export

    for cls in _NAMEDTUPLES:
        if cls not in _registered:
            export.register_namedtuple_serialization(cls, serialized_name=f"{cls.__module__}.{cls.__qualname__}")
            _registered.add(cls)


def _load(path: Path):
    from jax import export

    _register()
    try:
        return export.deserialize(bytearray(path.read_bytes()))
    except FileNotFoundError:
        return None
    except Exception:  # noqa: BLE001 - a truncated, corrupt or other-version file: trace again
        return None


def _store(path: Path, data: bytes | bytearray) -> None:
    from ..io_utils import atomic_path

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            Path(tmp).write_bytes(data)
        files = sorted(path.parent.glob("*.exported"), key=lambda p: p.stat().st_mtime)
        for old in files[:-MAX_FILES]:
            old.unlink(missing_ok=True)
    except OSError:  # read-only or full: the run goes on, only without the saving
        pass


def register(*classes: type) -> None:
    """NamedTuples that may be arguments or results of an exported program (as :func:`serializable`),
    for a caller that cannot decorate them (identification's pytrees)."""
    for cls in classes:
        if cls not in _NAMEDTUPLES:
            _NAMEDTUPLES.append(cls)


def _cpu_kernels() -> None:
    """Initialise jaxlib's CPU LAPACK kernels (their BLAS/LAPACK pointers, from SciPy): JAX does it while
    it lowers a ``jnp.linalg`` call, which a stored program skips (it is lowered already), and an
    executable calling them uninitialised would fail."""
    try:
        from jax._src.lib import lapack

        lapack._lapack.initialize()
    except Exception:  # noqa: BLE001 - another jaxlib layout: its lowering rules do it (the program is traced then)
        pass


def lower(fn: Callable[..., Any], name: str, static: Any, args: tuple[Any, ...], mesh: jax.sharding.Mesh | None = None):
    """``jax.jit(fn).lower(*args)``, through the stored exported program when there is one.

    ``fn`` must return a pytree of arrays (NamedTuples in it :func:`serializable` or
    :func:`register`-ed); an already jitted ``fn`` is lowered as it is.  ``mesh`` None: a
    single-device program.  With the cache off, or in a multi-process run, this is
    ``jax.jit(fn).lower(*args)`` itself."""
    jitted: Any = fn if hasattr(fn, "lower") else jax.jit(fn)  # (a jax.jit object: what jax.export takes)
    folder = directory()
    if folder is None or jax.process_count() > 1 or patched_from_outside():
        return jitted.lower(*args)
    path = folder / (program_key(name, static, args, mesh) + ".exported")
    exported = _load(path)
    if exported is None:
        from jax import export

        _register()
        data = export.export(jitted)(*args).serialize()
        _store(path, data)
        exported = export.deserialize(bytearray(data))  # run exactly what a later run loads
    if jax.devices()[0].platform == "cpu":
        _cpu_kernels()

    def run_exported(*a):
        return exported.call(*a)

    run_exported.__name__ = name  # the compilation cache names its entry after the function
    return jax.jit(run_exported).lower(*args)


_COMPILED: dict = {}


def call(fn: Callable[..., Any], name: str, static: Any, *args: Any) -> Any:
    """``fn(*args)`` through one compiled program per argument structure (tree, shapes, dtypes, weak
    types), lowered by :func:`lower` (a stored program when there is one) the first time and kept in
    the process: for small programs a host loop calls many times (identification's windowed checks,
    the play operator's blocks), which a process with a filled cache would otherwise trace and lower
    again.  ``static``: what determines the program besides the sources and the arguments' shapes."""
    leaves, tree = jax.tree_util.tree_flatten(args)
    key = (name, static, tree, tuple((np.shape(x), str(getattr(x, "dtype", type(x))), bool(getattr(x, "weak_type", False)))
                                     for x in leaves))
    exe = _COMPILED.get(key)
    if exe is None:
        exe = lower(fn, name, static, args).compile()
        if len(_COMPILED) > 64:
            _COMPILED.clear()
        _COMPILED[key] = exe
    return exe(*args)
