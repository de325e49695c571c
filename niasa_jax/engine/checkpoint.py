"""Checkpoint directories of a Monte Carlo run: a lock, a manifest, and verified chunk files.

``--checkpoint DIR`` holds

* ``.lock``: an exclusive ``flock`` held by the one run using the directory (its pid, host and start
  time inside, for the message a second run gets).  The kernel drops the lock when the process
  exits, however it exits (also SIGKILL), so a lock is never left behind; a lock file whose holder
  is gone is simply taken over (and said so).  On a filesystem without ``flock`` the file itself is
  the lock (created exclusively) and a holder that no longer runs on this host is taken over.
* ``manifest.json``: the run's identity (config hash, seed, trials, controllers, precision) and
  chunk layout; a directory of another run is refused.
* ``{controller}-{chunk:06d}.npz``: one finished chunk's compact arrays, written to a temporary file
  and renamed, with a ``meta`` record naming the run, the controller, the chunk and its trials
  and the SHA-256 of the arrays.  A resumed run *verifies every chunk it reuses* against all of that
  (and the values against each other) whatever the lock says, and recomputes a chunk that fails.

Why both: two runs on one directory used to give a silently wrong result.  The cause was the resume
path itself, not a torn file (every file was already written atomically): the missing chunks were
recomputed as one list through :func:`niasa_jax.engine.batch.iter_chunks`, which picks its chunk size
for the length of the list it is given (:func:`~niasa_jax.engine.batch.padded_chunk_size`: 11,264 for
the 44,640 trials left of a 60,000-trial run whose chunks are 15,360), while the caller placed each
result at ``missing[offset // 15360] * 15360``: trials landed at the wrong positions, some positions
were never written (uninitialised memory entered the statistics), and the wrong arrays were saved as
chunk files under the wrong numbers.  A second run started while the first had finished a few
chunks hit it every time; so did any single resumed run whose missing trials padded differently.
Now every chunk is computed at the run's own chunk size and position, and the lock keeps a second
run out.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import io
import json
import os
import socket
import time
import zipfile
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..errors import NiasaError
from ..io_utils import atomic_path, write_json_atomic

COMPACT_FIELDS = ("settle_time", "settle_index")
MANIFEST = "manifest.json"
LOCKFILE = ".lock"
FORMAT = "niasa-checkpoint-2"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class DirectoryLock:
    """An exclusive lock of one directory by this process (``DIR/.lock``); see the module doc.

    ``with DirectoryLock(path, "checkpoint directory"):`` or :meth:`acquire` / :meth:`release`.
    A directory in use raises :class:`NiasaError` naming the holder.
    """

    def __init__(self, directory: str | os.PathLike[str], what: str = "directory",
                 note: Callable[[str], None] | None = None):
        self.dir = Path(directory)
        self.what = what
        self.note = note
        self.path = self.dir / LOCKFILE
        self._fd: int | None = None
        self._owns_file = False

    def _holder(self, text: str) -> dict[str, Any]:
        try:
            h = json.loads(text)
            return h if isinstance(h, dict) else {}
        except ValueError:
            return {}

    def _busy(self, h: dict[str, Any]) -> NiasaError:
        who = f"process {h.get('pid', '?')} on {h.get('host', '?')}, started {h.get('started', '?')}"
        return NiasaError(f"{self.what} '{self.dir}' is in use by another run ({who}); wait for it to finish "
                          "or give this run another directory")

    def _stamp(self) -> bytes:
        return json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                           "started": time.strftime("%Y-%m-%d %H:%M:%S")}).encode()

    def acquire(self) -> "DirectoryLock":
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            h = self._holder(os.pread(fd, 4096, 0).decode(errors="replace"))
            os.close(fd)
            raise self._busy(h) from None
        except OSError as exc:
            os.close(fd)
            if exc.errno in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EINVAL):
                return self._acquire_file()
            raise
        old = self._holder(os.pread(fd, 4096, 0).decode(errors="replace"))
        if old and self.note is not None:  # a clean release empties the file: its holder died holding it
            self.note(f"{self.what} '{self.dir}' was left locked by process {old.get('pid', '?')} on "
                      f"{old.get('host', '?')}, which is gone; taking it over")
        os.ftruncate(fd, 0)
        os.pwrite(fd, self._stamp(), 0)
        self._fd = fd
        return self

    def _acquire_file(self) -> "DirectoryLock":
        """Fallback without flock: the lock is a file created exclusively; a dead holder on this host is taken over."""
        excl = self.dir / (LOCKFILE + ".pid")
        for _ in range(2):
            try:
                fd = os.open(excl, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            except FileExistsError:
                h = self._holder(excl.read_text(errors="replace"))
                if h.get("host") == socket.gethostname() and isinstance(h.get("pid"), int) and not _alive(h["pid"]):
                    if self.note is not None:
                        self.note(f"{self.what} '{self.dir}' was left locked by process {h['pid']}, which is gone; "
                                  "taking it over")
                    excl.unlink(missing_ok=True)
                    continue
                raise self._busy(h) from None
            os.write(fd, self._stamp())
            os.close(fd)
            self._owns_file = True
            return self
        raise self._busy({})

    def release(self) -> None:
        if self._fd is not None:
            try:
                os.ftruncate(self._fd, 0)  # an empty lock file: released cleanly
            finally:
                os.close(self._fd)  # closing drops the flock
                self._fd = None
        if self._owns_file:
            (self.dir / (LOCKFILE + ".pid")).unlink(missing_ok=True)
            self._owns_file = False

    def __enter__(self) -> "DirectoryLock":
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


def _digest(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for k in COMPACT_FIELDS:
        a = np.ascontiguousarray(arrays[k])
        h.update(f"{k}:{a.dtype.str}:{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


class Checkpoint:
    """A locked directory of finished, verifiable chunks (see the module doc).

    Args:
        directory: the ``--checkpoint`` directory (created).
        identity: what makes two runs the same run (:func:`niasa_jax.engine.fleet.run_identity`).
        layout: the chunk layout (padded chunk size, this process's slice, ...).
        n_steps: servo periods per trial (a settle index lies in 0..n_steps).
        note: called with one-line notes (a stale lock taken over, a chunk that failed verification).

    Opening a directory written by another run (or another layout) raises :class:`NiasaError`, and
    so does one that another live process holds.  Use as a context manager, or call :meth:`close`.
    """

    def __init__(self, directory: str | Path, identity: dict[str, Any], layout: dict[str, Any], *,
                 n_steps: int | None = None, note: Callable[[str], None] | None = None):
        self.dir = Path(directory)
        if self.dir.exists() and not self.dir.is_dir():
            raise NiasaError(f"checkpoint path '{self.dir}' exists and is not a directory")
        self.dir.mkdir(parents=True, exist_ok=True)
        self.note = note
        self.n_steps = n_steps
        self.lock = DirectoryLock(self.dir, "checkpoint directory", note).acquire()
        try:
            self._open_manifest(identity, layout)
        except BaseException:
            self.lock.release()
            raise
        self.run_key = hashlib.sha256(json.dumps({"identity": identity, "layout": layout}, sort_keys=True)
                                      .encode()).hexdigest()

    def _open_manifest(self, identity: dict[str, Any], layout: dict[str, Any]) -> None:
        want = {"format": FORMAT, "identity": identity, "layout": layout}
        mpath = self.dir / MANIFEST
        if not mpath.exists():
            write_json_atomic(mpath, want)
            return
        try:
            have = json.loads(mpath.read_text())
        except json.JSONDecodeError as exc:
            raise NiasaError(f"checkpoint manifest '{mpath}' is not valid JSON ({exc}); delete the directory") from None
        if not isinstance(have, dict) or have.get("format") != FORMAT:
            fmt = have.get("format") if isinstance(have, dict) else None
            raise NiasaError(f"checkpoint directory '{self.dir}' has format {fmt!r}, this version writes {FORMAT!r} "
                             "(chunks it cannot verify); use a new --checkpoint directory or delete this one")
        if have.get("identity") != identity:
            diff = sorted(k for k in set(identity) | set(have.get("identity", {}))
                          if have.get("identity", {}).get(k) != identity.get(k))
            raise NiasaError(f"checkpoint directory '{self.dir}' holds a different run (differs in: {', '.join(diff)}); "
                             "rerun with the arguments it was started with, or use a new --checkpoint directory")
        if have.get("layout") != layout:
            raise NiasaError(f"checkpoint directory '{self.dir}' was written with another chunk layout "
                             f"({have.get('layout')} vs {layout}); rerun with the same --chunk-size, device count and "
                             "process split, or use a new --checkpoint directory")

    def close(self) -> None:
        self.lock.release()

    def __enter__(self) -> "Checkpoint":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def path(self, controller: str, chunk: int) -> Path:
        return self.dir / f"{controller}-{chunk:06d}.npz"

    def _meta(self, controller: str, chunk: int, indices: np.ndarray) -> dict[str, Any]:
        return {"format": FORMAT, "run": self.run_key, "controller": controller, "chunk": int(chunk),
                "first": int(indices[0]), "count": int(len(indices))}

    def verify(self, controller: str, chunk: int, indices: np.ndarray) -> tuple[dict[str, np.ndarray] | None, str | None]:
        """``(arrays, None)`` for a finished chunk that is this run's chunk of ``indices``, whole;
        ``(None, None)`` if there is none; ``(None, reason)`` if the file is there but fails."""
        p = self.path(controller, chunk)
        if not p.exists():
            return None, None
        try:
            with np.load(p) as z:
                meta = json.loads(z["meta"].tobytes().decode())
                arrays = {k: z[k] for k in COMPACT_FIELDS}
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
            return None, f"unreadable ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})"
        want = self._meta(controller, chunk, indices)
        bad = [k for k in want if meta.get(k) != want[k]]
        if bad:
            return None, "written for another " + "/".join(bad).replace("run", "run identity")
        n = len(indices)
        st, si = arrays["settle_time"], arrays["settle_index"]
        if st.ndim != 2 or st.shape[0] != n or si.shape != st.shape:
            return None, f"incomplete ({st.shape[0] if st.ndim else 0} of {n} trials)"
        if meta.get("sha256") != _digest(arrays):
            return None, "corrupt (its checksum does not match its contents)"
        settled = np.isfinite(st)
        top = self.n_steps if self.n_steps is not None else np.iinfo(np.int32).max
        if (si < 0).any() or (si > top).any() or (settled != (si < top)).any() or np.isnan(st).any():
            return None, "inconsistent (settle times and settle indices disagree)"
        return arrays, None

    def load(self, controller: str, chunk: int, indices: np.ndarray) -> dict[str, np.ndarray] | None:
        """The verified compact arrays of a finished chunk, or None (a failing file is noted and ignored)."""
        arrays, reason = self.verify(controller, chunk, indices)
        if reason is not None and self.note is not None:
            self.note(f"checkpoint chunk '{self.path(controller, chunk)}' is {reason}; recomputing it")
        return arrays

    def save(self, controller: str, chunk: int, indices: np.ndarray, arrays: dict[str, np.ndarray]) -> None:
        compact = {k: np.asarray(arrays[k]) for k in COMPACT_FIELDS}
        meta = {**self._meta(controller, chunk, indices), "sha256": _digest(compact)}
        buf = io.BytesIO()
        np.savez(buf, meta=np.frombuffer(json.dumps(meta).encode(), np.uint8), **compact)  # type: ignore[arg-type]  # (numpy's stub types **kwds as allow_pickle)
        with atomic_path(self.path(controller, chunk)) as tmp:
            with open(tmp, "wb") as f:
                f.write(buf.getvalue())
