"""Process set-up for JAX: one XLA device per core, float64, and the persistent compilation cache.

The ``niasa`` command calls :func:`configure` once, before any JAX computation; a script may call
``niasa_jax.configure()`` itself, first thing, to get the same set-up.  Nothing here imports JAX
unless JAX is already imported: before that, everything is set through the environment variables
JAX reads when it starts (``XLA_FLAGS``, ``JAX_ENABLE_X64``, ``JAX_COMPILATION_CACHE_DIR``, ...),
so ``niasa --help`` and usage errors never pay for importing JAX.

**Compilation cache.** A short run spends most of its time compiling the two controllers' chunk
programs.  JAX's persistent compilation cache keeps the compiled programs on disk, keyed by the
program, its shapes, the XLA flags and the JAX version, so a repeated run loads them instead (the
loaded program is the same binary: results are bit-identical, tested).  It is on by default in a
per-user directory, ``$XDG_CACHE_HOME/niasa-jax/jax-compile`` (``~/.cache/...`` when
``XDG_CACHE_HOME`` is not set).  ``NIASA_COMPILE_CACHE=DIR`` moves it, ``NIASA_COMPILE_CACHE=0``
(or ``off``) disables it, and so does ``niasa COMMAND --no-compile-cache``.  A cache directory
already given to JAX through ``JAX_COMPILATION_CACHE_DIR`` is used as it is.

The traced programs themselves (what JAX looks the compiled program up by) are kept in the
``niasa-programs`` sub-directory (:mod:`niasa_jax.engine.program_cache`), so a repeated run does not
trace and lower them again either.

Several processes may share the directory: the cache is JAX's bounded LRU cache
(``jax_compilation_cache_max_size``), which takes a file lock (the ``filelock`` package) around every
read and write, so no process reads an entry another is still writing.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

ENV_CACHE = "NIASA_COMPILE_CACHE"
_OFF = {"0", "off", "false", "no", "none", "disable", "disabled"}
CACHE_MAX_BYTES = 2 * 1024**3  # least recently used entries are evicted beyond this (one chunk program: ~1 MB)


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/niasa-jax/jax-compile``, or ``~/.cache/niasa-jax/jax-compile``."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "niasa-jax" / "jax-compile"


def compile_cache_dir(enabled: bool = True) -> Path | None:
    """The compilation cache directory this process should use, or None when it is disabled.

    Order: ``enabled=False`` (``--no-compile-cache``) → none; ``NIASA_COMPILE_CACHE`` (a directory,
    or ``0``/``off`` for none); ``JAX_COMPILATION_CACHE_DIR`` set by the user; the XDG default.
    """
    if not enabled:
        return None
    env = os.environ.get(ENV_CACHE, "").strip()
    if env.lower() in _OFF:
        return None
    if env:
        return Path(env).expanduser()
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return Path(os.environ["JAX_COMPILATION_CACHE_DIR"])
    return default_cache_dir()


def _cpu_count() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _cpu_has_avx512() -> bool:
    """Whether this (Linux) CPU has AVX-512F; False where /proc/cpuinfo cannot tell."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return " avx512f " in line + " "
    except OSError:
        pass
    return False


def _set(name: str, value: object) -> None:
    """Set one JAX option: through jax.config once JAX is imported, else through its environment variable."""
    if "jax" in sys.modules:
        sys.modules["jax"].config.update(name, value)
    else:
        os.environ[name.upper()] = str(int(value) if isinstance(value, bool) else value)


def configure(compile_cache: bool | str | os.PathLike[str] = True, *, num_cpu_devices: int | None = None,
              x64: bool = True, warn=None) -> Path | None:
    """Set up JAX for this process the way the ``niasa`` command does; returns the cache directory used.

    Args:
        compile_cache: True (default: :func:`compile_cache_dir`), False (no persistent cache), or a
            directory to use.
        num_cpu_devices: XLA host devices (default: one per core available to this process).  Only
            effective before JAX initialises; an ``XLA_FLAGS`` device count already set is kept.
        x64: enable float64 (the simulator's reference precision).
        warn: called with a one-line message when the cache directory cannot be created (default:
            printed to stderr); the run then goes on without the cache.

    Idempotent: calling it again with the same arguments changes nothing.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags and "jax" not in sys.modules:
        n = num_cpu_devices or _cpu_count()
        flags += f" --xla_force_host_platform_device_count={n}"
    # On an AVX-512 CPU XLA still emits 256-bit vectors unless told otherwise; 512 gives the scan
    # body +20 % (benchmarks/roofline.py) and the same bits (tests/test_engine_numerics.py).
    if "xla_cpu_prefer_vector_width" not in flags and "jax" not in sys.modules and _cpu_has_avx512():
        flags += " --xla_cpu_prefer_vector_width=512"
    os.environ["XLA_FLAGS"] = flags.strip()
    if x64:
        _set("jax_enable_x64", True)
    if compile_cache is True:
        path = compile_cache_dir(True)
    elif compile_cache is False or compile_cache is None:
        path = None
    else:
        path = Path(compile_cache)
    if path is not None:
        try:
            path.mkdir(parents=True, exist_ok=True)
            if not os.access(path, os.W_OK | os.X_OK):
                raise PermissionError(13, "not writable")
        except OSError as exc:
            msg = (f"niasa: warning: compilation cache off: cannot use '{path}' ({exc.strerror or exc}); "
                   f"set {ENV_CACHE}=DIR to move it or {ENV_CACHE}=0 to silence this")
            (warn or (lambda m: print(m, file=sys.stderr)))(msg)
            path = None
    if path is None:
        _set("jax_enable_compilation_cache", False)
        return None
    _set("jax_enable_compilation_cache", True)
    _set("jax_compilation_cache_dir", str(path))
    # Cache every program (the default skips those compiled in under 1 s: most of ours on a warm machine).
    _set("jax_persistent_cache_min_compile_time_secs", 0.0)
    try:
        import filelock  # noqa: F401  (the bounded cache locks its directory with it)

        _set("jax_compilation_cache_max_size", CACHE_MAX_BYTES)
    except ModuleNotFoundError:  # pragma: no cover - a dependency of this package
        pass
    return path
