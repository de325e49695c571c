"""Output locations: checked before a run spends its compute, and a fallback when a write still fails.

Every command that writes files checks each output location first (:func:`check_file`,
:func:`check_dir`): the directory exists or can be created, a file can be created in it, and the
path is not something else (a directory where a file goes, a file where a directory goes, a plot
format matplotlib cannot write).  A problem is one line naming the option and the path
(:class:`~niasa_jax.errors.NiasaError`, exit 2) before any simulation starts.

A write can still fail at the end (the disk filled up, the directory went away): :func:`write_or_fallback`
then writes the same content to a fallback file (the system's temporary directory, else the current
directory) and returns a one-line message naming the option, the reason and where the result is, so
nothing computed is lost.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import Callable

from ..errors import NiasaError

# What matplotlib's Agg canvas writes (FigureCanvasBase.get_supported_filetypes), without importing it.
PLOT_FORMATS = ("eps", "jpeg", "jpg", "pdf", "pgf", "png", "ps", "raw", "rgba", "svg", "svgz", "tif", "tiff", "webp")


def _why(exc: OSError) -> str:
    return exc.strerror or str(exc)


def _probe(option: str, directory: Path, path: Path) -> None:
    """Create and delete a file in ``directory``; NiasaError naming ``option`` and ``path`` if that fails."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=".niasa-write-check-", dir=directory)
    except OSError as exc:
        raise NiasaError(f"{option} '{path}': cannot write in '{directory}' ({_why(exc)})") from None
    os.close(fd)
    os.unlink(tmp)


def _make_dir(option: str, directory: Path, path: Path) -> None:
    for parent in [directory, *directory.parents]:
        if parent.exists() and not parent.is_dir():
            raise NiasaError(f"{option} '{path}': '{parent}' is not a directory")
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise NiasaError(f"{option} '{path}': cannot create directory '{directory}' ({_why(exc)})") from None


def check_file(option: str, path: str | os.PathLike[str] | None, *, plot: bool = False) -> None:
    """Check that the file ``path`` (given as ``option``) can be written; None passes.

    Creates missing parent directories (the write would create them too).  ``plot=True`` also
    checks that the suffix is a format matplotlib writes.
    """
    if path is None:
        return
    p = Path(path)
    if p.is_dir():
        raise NiasaError(f"{option} '{p}' is a directory; give a file name")
    if plot and p.suffix.lstrip(".").lower() not in PLOT_FORMATS:
        raise NiasaError(f"{option} '{p}': cannot write a plot with suffix '{p.suffix}'; "
                         f"use one of {', '.join('.' + f for f in ('png', 'pdf', 'svg'))} (or {', '.join(PLOT_FORMATS[3:])})")
    parent = p.parent if str(p.parent) else Path(".")
    _make_dir(option, parent, p)
    if p.exists() and not os.access(p, os.W_OK):
        # the write replaces the file by renaming, which needs the directory, but an unwritable
        # file is a sign the user did not mean it to be replaced
        raise NiasaError(f"{option} '{p}' exists and is not writable")
    _probe(option, parent, p)


def check_dir(option: str, path: str | os.PathLike[str] | None) -> None:
    """Check that the directory ``path`` (given as ``option``) exists or can be created, and is writable."""
    if path is None:
        return
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise NiasaError(f"{option} '{p}' exists and is not a directory")
    _make_dir(option, p, p)
    _probe(option, p, p)


def fallback_path(name: str, suffix: str) -> Path | None:
    """A new file name in the first writable of the temporary directory and the current directory."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    for d in (Path(tempfile.gettempdir()), Path.cwd()):
        try:
            fd, tmp = tempfile.mkstemp(prefix=f"niasa-{name}-{stamp}-", suffix=suffix, dir=d)
        except OSError:
            continue
        os.close(fd)
        return Path(tmp)
    return None


def write_or_fallback(option: str, path: str | os.PathLike[str], write: Callable[[Path], None],
                      name: str) -> tuple[str | None, Path | None]:
    """``write(path)``; on an OSError, ``write(fallback)``.

    Returns ``(None, None)`` when ``path`` was written, else ``(one-line message, fallback path or
    None when no fallback could be written either)``.
    """
    p = Path(path)
    try:
        write(p)
        return None, None
    except OSError as first:
        fb = fallback_path(name, p.suffix)
        if fb is not None:
            try:
                write(fb)
                return f"could not write {option} '{p}' ({_why(first)}); the result is in '{fb}' instead", fb
            except OSError:
                fb.unlink(missing_ok=True)
        return (f"could not write {option} '{p}' ({_why(first)}), nor a fallback file in the temporary or "
                "current directory"), None
