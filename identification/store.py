"""Disk-backed columns for logs longer than :data:`STORE_SAMPLES` (host side, NumPy).

A long log and its prepared copy (``identification.inverse_dynamics.Prepared``) are held in
temporary files mapped into memory (shared mappings of files unlinked as soon as they are mapped:
the disk space goes when the array does, whatever ends the process), not on the heap.  Every pass
over such a log reads it a window at a time and calls :func:`release` between windows: the file's
pages are then handed back (``madvise(MADV_DONTNEED)``, data kept in the file and the page cache),
so what stays resident is a window, not the log.  The page cache is the kernel's, not the
process's: it is not in the resident set and is reclaimed under memory pressure.

A log of at most :data:`STORE_SAMPLES` samples keeps ordinary arrays (:func:`empty` is
``np.empty`` then, and so on): the same arrays, bit for bit.  The arithmetic on a mapped array is
NumPy's on the same numbers, so the results of a pass are the same bits either way.

The files go to ``$NIASA_STORE_DIR``, else the system's temporary directory.
"""

from __future__ import annotations

import errno
import mmap
import os
import tempfile
import weakref

import numpy as np

from niasa_jax.errors import NiasaError

#: samples beyond which a log is long: its columns disk-backed, the options that would hold it
#: whole refused (:func:`refuse_whole`), the command's malloc setting (:data:`LONG_LOG_FILE_BYTES`);
#: the streamed LM fit's ``identification.fit.STREAM_SAMPLES`` is the same number
STORE_SAMPLES = 1 << 21
#: bytes of an MCAP stage log per sample (a JointState and a command message each; 59.2 B measured on
#: the benchmarks' logs): what the command line reads a long log by, before it is opened
FILE_BYTES_PER_SAMPLE = 59
#: files (together) beyond this size hold a long log (the command's malloc setting, niasa identify)
LONG_LOG_FILE_BYTES = STORE_SAMPLES * FILE_BYTES_PER_SAMPLE

_MAPS: "weakref.WeakSet[mmap.mmap]" = weakref.WeakSet()


def on_disk(n: int) -> bool:
    """Whether columns of ``n`` samples are disk-backed."""
    return int(n) > STORE_SAMPLES


def refuse_whole(option: str, n: int, what: str, instead: str) -> None:
    """One line (NiasaError) for an option whose path holds the log's whole arrays, asked of a long
    log (:func:`on_disk`: ``n`` samples), instead of a process that outgrows the memory."""
    if on_disk(n):
        raise NiasaError(f"{option}: {what} {n:,} samples, more than the {STORE_SAMPLES:,} that {option} holds in memory "
                         f"(it runs on the whole arrays, not a window at a time); {instead}")


def _mapped(shape: tuple[int, ...], dtype) -> np.ndarray:
    dt = np.dtype(dtype)
    count = int(np.prod(shape))
    nbytes = max(count * dt.itemsize, 1)
    where = os.environ.get("NIASA_STORE_DIR") or None
    try:
        fd, path = tempfile.mkstemp(prefix="niasa-column-", dir=where)
    except OSError as e:
        raise NiasaError(f"NIASA_STORE_DIR / the temporary directory {where or tempfile.gettempdir()}: cannot create a "
                         f"disk-backed column of a long log there ({e.strerror}); expected a writable directory") from e
    try:
        os.unlink(path)  # the file lives while it is mapped, and not after
        try:  # the blocks reserved now: a full disk is this error, not a SIGBUS at a later write to the mapping
            os.posix_fallocate(fd, 0, nbytes)
        except OSError as e:
            if e.errno == errno.ENOSPC:
                raise NiasaError(f"{where or tempfile.gettempdir()}: no space for a disk-backed column of a long log "
                                 f"({nbytes / 2**20:.0f} MB); expected free space there, or NIASA_STORE_DIR naming a "
                                 "directory with it") from e
            os.ftruncate(fd, nbytes)  # no fallocate on this file system: a sparse file (reads as zeros)
        mm = mmap.mmap(fd, nbytes)  # shared, read-write
    finally:
        os.close(fd)
    _MAPS.add(mm)
    return np.frombuffer(mm, dt, count=count).reshape(shape)


def empty(n: int, dtype=np.float64) -> np.ndarray:
    """``np.empty(n, dtype)``, disk-backed for a long log (:func:`on_disk`)."""
    return _mapped((int(n),), dtype) if on_disk(n) else np.empty(int(n), dtype)


def zeros(n: int, dtype=np.float64) -> np.ndarray:
    """``np.zeros(n, dtype)``, disk-backed for a long log (a new file reads as zeros)."""
    return _mapped((int(n),), dtype) if on_disk(n) else np.zeros(int(n), dtype)


def full(n: int, value, dtype=np.float64) -> np.ndarray:
    """``np.full(n, value, dtype)``, disk-backed for a long log (filled a window at a time)."""
    if not on_disk(n):
        return np.full(int(n), value, dtype)
    out = _mapped((int(n),), dtype)
    for a in range(0, out.size, WINDOW):
        out[a:a + WINDOW] = value
        release()
    return out


def copy(a: np.ndarray) -> np.ndarray:
    """``a.copy()`` of a 1-d array, disk-backed for a long log (copied a window at a time)."""
    a = np.asarray(a)
    if not on_disk(a.shape[0]):
        return a.copy()
    out = _mapped(a.shape, a.dtype)
    for s in range(0, a.shape[0], WINDOW):
        out[s:s + WINDOW] = a[s:s + WINDOW]
        release()
    return out


#: samples a pass of this module copies or fills at a time
WINDOW = 1 << 16


def is_mapped(a: np.ndarray) -> bool:
    """Whether ``a`` (or the array it views) is one of this module's disk-backed columns."""
    base = a
    while isinstance(base, np.ndarray) and base.base is not None:
        base = base.base
    return isinstance(base, mmap.mmap) or isinstance(getattr(base, "obj", None), mmap.mmap)


def release() -> None:
    """Hand back the resident pages of every disk-backed column (their data stays in the files):
    a pass calls it between windows, so it holds a window's pages, not the log's."""
    for mm in list(_MAPS):
        try:
            mm.madvise(mmap.MADV_DONTNEED)
        except (ValueError, OSError):  # closed meanwhile
            pass


def spans(start: int, stop: int, step: int = WINDOW):
    """``(a, b)`` of the windows of ``step`` samples of ``[start, stop)``, the resident pages of the
    disk-backed columns handed back after each (:func:`release`)."""
    for a in range(int(start), int(stop), int(step)):
        yield a, min(a + int(step), int(stop))
        release()


def take(a: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """``a[idx]`` (``idx`` sorted, 1-d): on a disk-backed column a window of indices at a time, so
    that its pages are handed back as they are read (the same values)."""
    if not on_disk(a.shape[0]) or idx.size <= WINDOW:
        out = a[idx]
        release()
        return out
    out = np.empty(idx.shape, a.dtype)
    for s, e in spans(0, idx.size):
        out[s:e] = a[idx[s:e]]
    return out


def total(a: np.ndarray) -> float:
    """``a.sum()`` of 0/1 weights (any order of the sum gives the same count): on a disk-backed
    column a window at a time."""
    if not on_disk(a.shape[0]):
        return float(a.sum())
    return float(sum(float(a[s:e].sum()) for s, e in spans(0, a.shape[0])))


class starts:
    """``range(start, stop, step)`` (iterable again and again) whose iteration hands back the
    disk-backed columns' resident pages after each window (:func:`release`): for the passes that
    loop over window starts."""

    def __init__(self, start: int, stop: int, step: int = WINDOW):
        self.range = range(int(start), int(stop), int(step))

    def __iter__(self):
        for a in self.range:
            yield a
            release()

    def __len__(self) -> int:
        return len(self.range)


def positive(a: np.ndarray) -> np.ndarray:
    """``a > 0`` (a bool array), a window at a time on a disk-backed column."""
    if not on_disk(a.shape[0]):
        return np.asarray(a) > 0
    out = np.empty(a.shape[0], bool)
    for s, e in spans(0, a.shape[0]):
        np.greater(a[s:e], 0, out=out[s:e])
    return out


def product(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a * b`` of two 1-d arrays (elementwise: the same bits), disk-backed and formed a window at
    a time for a long log."""
    if not on_disk(a.shape[0]):
        return a * b
    out = _mapped(a.shape, np.result_type(a, b))
    for s, e in spans(0, a.shape[0]):
        np.multiply(a[s:e], b[s:e], out=out[s:e])
    return out


def compress(part, n: int) -> np.ndarray:
    """The concatenation of ``part(a, b)`` over the windows of ``[0, n)`` (each a 1-d float64 array,
    e.g. ``x[a:b][mask[a:b]]``), into a disk-backed column for a long log (two passes: the count,
    then the values)."""
    count = sum(part(a, b).size for a, b in spans(0, n))
    out, k = empty(count) if on_disk(n) else np.empty(count), 0
    for a, b in spans(0, n):
        p = part(a, b)
        out[k:k + p.size] = p
        k += p.size
    return out


def used(r: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``r[w > 0]`` (e.g. the residuals of the used samples): of a long log a window at a time into
    a disk-backed column (the same values)."""
    if not on_disk(r.shape[0]):
        return r[w > 0]
    return compress(lambda a, b: r[a:b][w[a:b] > 0], r.shape[0])
