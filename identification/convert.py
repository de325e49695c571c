"""Tables of samples (CSV, NumPy ``.npy``/``.npz``, MATLAB ``.mat``) -> an MCAP stage log.

A user's drive-scope or data-logger export reaches ``niasa inspect``/``identify`` through this
module (``niasa convert``): named columns or variables are picked as position, force and
(optionally) command, scaled to SI units, put on a time base (a sample rate, a time column, or both:
the time column snapped to the nominal grid), and written with :func:`identification.write_log`
together with a ``stage`` metadata record (``docs/mcap.md``: ``name``, ``joint``,
``moving_mass_kg``, ``encoder_resolution_m``, ``servo_rate_hz``, ``force_timing`` and any other
key), so that the log follows the project's convention.

Three steps, usable one by one (``tools/convert_emps.py`` does): :func:`read_table` (the file's
columns, read lazily), :func:`to_signals` (scaled, checked arrays and the time base),
:func:`stage_record` (the metadata); :func:`convert` does all of them and writes the log.

Every problem with the input is a :class:`~niasa_jax.errors.NiasaError` of one line naming the
file, the column or variable, the row where it matters, and what was expected.

Host-side code only: nothing here is traced by JAX.
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from niasa_jax.errors import NiasaError
from niasa_jax.io_utils import file_sha256

from .mcap import FORCE_TIMINGS, write_log

#: File kinds by suffix.
KINDS = {".csv": "csv", ".txt": "csv", ".tsv": "csv", ".dat": "csv", ".npy": "npy", ".npz": "npz", ".mat": "mat"}

#: Largest deviation of a time column from the nominal grid accepted when both a rate and a time
#: column are given, in sample periods (a quarter: each sample's grid point is then unambiguous).
GRID_TOLERANCE_PERIODS = 0.25


#: Longest log [s]: a ROS 2 ``builtin_interfaces/Time`` stamp has int32 seconds.
MAX_SPAN_S = float(2**31 - 1)


def _list(names: Sequence[str], limit: int = 20) -> str:
    shown = ", ".join(repr(n) for n in list(names)[:limit])
    return shown + (f", ... ({len(names)} in all)" if len(names) > limit else "") if names else "none"


@dataclasses.dataclass
class Table:
    """The columns of one input file, read on demand.

    Fields:
        path: the file.
        kind: ``"csv"``, ``"npy"``, ``"npz"`` or ``"mat"``.
        names: the column/variable names in file order (including ones that are not numeric).
        word: what a name is called in messages (``"column"`` or ``"variable"``).
        sha256: hex digest of the file's bytes (provenance in the metadata).
        units: a CSV's units row by column name (``--units-row``), else empty.
    """

    path: str
    kind: str
    names: list[str]
    word: str
    sha256: str
    _get: Callable[[str], np.ndarray] = dataclasses.field(repr=False)
    _row: Callable[[int], str] = dataclasses.field(repr=False)
    _load: Callable[[Sequence[str]], None] | None = dataclasses.field(default=None, repr=False)
    _relative: Callable[[str], np.ndarray | None] | None = dataclasses.field(default=None, repr=False)
    units: dict[str, str] = dataclasses.field(default_factory=dict)

    def relative(self, name: str) -> np.ndarray:
        """Column ``name`` minus its first value, float64; exact for integer stamps (ns since the epoch
        lose 256 ns as float64 before the subtraction, not after it)."""
        exact = self._relative(name) if self._relative is not None else None
        a = self.column(name)
        return a - a[0] if exact is None else exact

    def columns(self, names: Sequence[str]) -> dict[str, np.ndarray]:
        """Several columns by name, read in one pass where the format allows (CSV); KeyError names a missing one."""
        if self._load is not None:
            self._load(names)
        return {n: self._get(n) for n in names}

    def column(self, name: str) -> np.ndarray:
        """The column ``name`` as float64, shape (n,); ``NAME[k]`` selects column k of a 2-D variable."""
        return self._get(name)

    def row(self, i: int) -> str:
        """Where sample ``i`` is in the file, for messages (``"line 58"``, ``"index 57"``)."""
        return self._row(i)

    def missing(self, name: str, role: str) -> NiasaError:
        return NiasaError(f"{self.path}: no {self.word} {name!r} for the {role}; the file has {_list(self.names)}")




# ----------------------------------------------------------------------------------------------
# CSV


def _split(line: str, delim: str | None) -> list[str]:
    cells = line.split(delim) if delim is not None else line.split()
    return [c.strip().strip('"').strip("'").strip() for c in cells]


def _is_number(cell: str) -> bool:
    try:
        float(cell)
        return True
    except ValueError:
        return False


def _csv_table(path: str, columns: Sequence[str] | None, delimiter: str | None, skip_rows: int, units_row: bool = False) -> Table:
    """A delimited text file; the first line (after ``skip_rows`` and ``#`` comments) is the header
    unless all of its cells are numbers; ``columns`` names (or renames) the columns; ``units_row``:
    the line after the header gives units (kept for the metadata, not read as data)."""
    try:
        with open(path, encoding="utf-8-sig", errors="replace") as fh:
            lines = fh.read().splitlines()
    except UnicodeError as exc:  # pragma: no cover - errors="replace" decodes anything
        raise NiasaError(f"{path}: not a text file ({exc})") from None
    first = skip_rows
    while first < len(lines) and (not lines[first].strip() or lines[first].lstrip().startswith("#")):
        first += 1
    if first >= len(lines):
        raise NiasaError(f"{path}: no rows (after {skip_rows} skipped line(s) and comments); expected a header and numeric rows")
    head = lines[first]
    if delimiter is None:
        counts = {d: head.count(d) for d in (",", ";", "\t")}
        d = max(counts, key=counts.get)
        delimiter = d if counts[d] else None
    elif delimiter in ("\\t", "tab"):
        delimiter = "\t"
    elif delimiter in ("space", "whitespace", " "):
        delimiter = None
    cells = _split(head, delimiter)
    has_header = not all(_is_number(c) for c in cells)
    ncol = len(cells)
    if columns is not None:
        if len(columns) != ncol:
            raise NiasaError(f"{path}: --columns names {len(columns)} column(s), the file's line {first + 1} has {ncol}")
        names = list(columns)
    elif has_header:
        names = cells
    else:
        raise NiasaError(f"{path}: line {first + 1} is numbers, not a header; name the {ncol} columns with --columns a,b,...")
    data_start = first + 1 if has_header else first
    units: dict[str, str] = {}
    if units_row:
        if not has_header:
            raise NiasaError(f"{path}: --units-row, but line {first + 1} is numbers, not a header")
        while data_start < len(lines) and (not lines[data_start].strip() or lines[data_start].lstrip().startswith("#")):
            data_start += 1
        if data_start >= len(lines):
            raise NiasaError(f"{path}: --units-row, but nothing follows the header")
        units = {n: u for n, u in zip(names, _split(lines[data_start], delimiter)) if u}
        data_start += 1
    # data lines and their line numbers (1-based), blank lines and comments left out
    body = [(i + 1, ln) for i, ln in enumerate(lines[data_start:], start=data_start) if ln.strip() and not ln.lstrip().startswith("#")]
    if not body:
        raise NiasaError(f"{path}: a header and no data rows")
    cache: dict[str, np.ndarray] = {}

    def get(name: str) -> np.ndarray:
        if name not in cache:
            load([name])
        return cache[name]

    def load(wanted: Sequence[str]) -> None:
        """Parse the columns ``wanted`` in one pass (NumPy's C parser); cell by cell only to name a bad cell."""
        todo = [n for n in dict.fromkeys(wanted) if n not in cache]
        missing = [n for n in todo if n not in names]
        if missing:
            raise KeyError(missing[0])
        for n in todo:  # only a name that is used must be unique (exports repeat unused ones, e.g. empty)
            if names.count(n) > 1:
                raise NiasaError(f"{path}: column name {n!r} appears {names.count(n)} times in the header; name the columns with --columns")
        if not todo:
            return
        ks = tuple(names.index(n) for n in todo)
        try:
            a = np.loadtxt([ln for _, ln in body], delimiter=delimiter, usecols=ks, ndmin=2, dtype=np.float64, comments=None, quotechar='"')
            if a.shape != (len(body), len(ks)):
                raise ValueError("shape")
        except (ValueError, IndexError):
            for n, k in zip(todo, ks):
                cache[n] = _slow_column(path, body, delimiter, k, n, ncol)
            return
        for j, n in enumerate(todo):
            cache[n] = np.ascontiguousarray(a[:, j])

    def relative(name: str) -> np.ndarray | None:
        k = names.index(name)
        first = _split(body[0][1], delimiter)
        if len(first) <= k or not re.fullmatch(r"[+-]?\d{16,}", first[k]):  # small integers are exact as float64 anyway
            return None
        try:
            a = np.loadtxt([ln for _, ln in body], delimiter=delimiter, usecols=(k,), ndmin=1, dtype=np.int64, comments=None, quotechar='"')
        except (ValueError, OverflowError, IndexError):
            return None
        return (a - a[0]).astype(np.float64)

    table = Table(path, "csv", names, "column", file_sha256(path), get, lambda i: f"line {body[i][0]}", load, relative)
    table.units = units
    return table


def _slow_column(path: str, body: list[tuple[int, str]], delim: str | None, k: int, name: str, ncol: int) -> np.ndarray:
    """Column ``k`` cell by cell, to name the line of the first bad cell."""
    out = np.empty(len(body))
    for j, (lineno, ln) in enumerate(body):
        cells = _split(ln, delim)
        if len(cells) != ncol:
            raise NiasaError(f"{path}: line {lineno} has {len(cells)} cell(s), expected {ncol} like the header")
        cell = cells[k]
        try:
            out[j] = float(cell)
        except ValueError:
            what = "is empty" if not cell else f"is {cell[:40]!r}, not a number"
            if re.fullmatch(r"[+-]?\d*,\d+(?:[eE][+-]?\d+)?", cell):
                what += " (a decimal comma: export with a decimal point)"
            elif j == 0 and not any(_is_number(c) for c in cells):
                what += " (a units row after the header? give --units-row)"
            raise NiasaError(f"{path}: column {name!r}, line {lineno} {what}") from None
    return out


# ----------------------------------------------------------------------------------------------
# arrays (.npy, .npz, .mat)

_INDEXED = re.compile(r"^(.*)\[(\d+)\]$")


def _vector(path: str, word: str, name: str, a: Any) -> np.ndarray:
    """A 1-D float64 view of one variable (n,), (n, 1) or (1, n); else a one-line error."""
    if not isinstance(a, np.ndarray) or a.dtype.kind not in "biuf":
        kind = a.dtype if isinstance(a, np.ndarray) else type(a).__name__
        raise NiasaError(f"{path}: {word} {name!r} is not a real numeric array (it is {kind}); expected numbers")
    if a.ndim == 2 and 1 in a.shape:
        a = a.reshape(-1)
    if a.ndim != 1:
        raise NiasaError(f"{path}: {word} {name!r} has shape {a.shape}; expected a vector (n,), (n, 1) or (1, n), "
                         f"or select a column as '{name}[k]'")
    return np.asarray(a, np.float64)


def _array_table(path: str, kind: str, arrays: dict[str, Any], why: dict[str, str]) -> Table:
    """Variables by name (``why``: names that are present but not numeric, and what they are)."""
    names = list(arrays) + [n for n in why if n not in arrays]

    def get(name: str) -> np.ndarray:
        if name in why:
            raise NiasaError(f"{path}: variable {name!r} holds {why[name]} data, not real numbers; expected a numeric array")
        if name in arrays:
            return _vector(path, "variable", name, arrays[name])
        m = _INDEXED.match(name)
        if m and m.group(1) in arrays:
            base, k = m.group(1), int(m.group(2))
            a = arrays[base]
            if not isinstance(a, np.ndarray) or a.ndim != 2:
                raise NiasaError(f"{path}: {name!r} selects column {k} of {base!r}, which has shape {np.shape(a)}; expected a 2-D (n, k) array")
            if k >= a.shape[1]:
                raise NiasaError(f"{path}: {name!r}: {base!r} has {a.shape[1]} column(s) (shape {a.shape}); expected an index below {a.shape[1]}")
            return _vector(path, "variable", name, a[:, k])
        raise KeyError(name)

    def relative(name: str) -> np.ndarray | None:
        a = arrays.get(name)
        if not isinstance(a, np.ndarray) or a.dtype.kind not in "iu" or a.size == 0:
            return None
        a = a.reshape(-1).astype(np.int64)
        return (a - a[0]).astype(np.float64)

    return Table(path, kind, names, "variable", file_sha256(path), get, lambda i: f"index {i}", None, relative)


def _why(exc: BaseException) -> str:
    text = str(exc).splitlines()[0][:200] if str(exc).strip() else ""
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _npy_table(path: str, columns: Sequence[str] | None) -> Table:
    try:
        with open(path, "rb") as fh:  # our handle: np.load leaves its own open when the parse fails
            a = np.load(fh, allow_pickle=False)
            if not isinstance(a, np.ndarray):
                a.close()
    except Exception as exc:  # noqa: BLE001 - any failure of NumPy's parser on this file means it is damaged
        raise NiasaError(f"{path}: not a readable .npy file ({_why(exc)})") from None
    if not isinstance(a, np.ndarray):
        raise NiasaError(f"{path}: a .npz archive, not a .npy array; rename it to .npz or give --format npz")
    if a.dtype.names:  # structured array: the fields are the columns
        if a.ndim != 1:
            raise NiasaError(f"{path}: a structured array of shape {a.shape}; expected 1-D (one record per sample)")
        arrays = {n: a[n] for n in a.dtype.names}
        if columns is not None:
            raise NiasaError(f"{path}: a structured array names its columns ({_list(list(arrays))}); leave out --columns")
        return _array_table(path, "npy", arrays, {})
    if a.ndim == 1:
        if columns is None or len(columns) != 1:
            raise NiasaError(f"{path}: a single 1-D array; name it with --columns NAME (one name)")
        return _array_table(path, "npy", {columns[0]: a}, {})
    if a.ndim != 2:
        raise NiasaError(f"{path}: an array of shape {a.shape}; expected 2-D (samples x columns) with --columns names")
    if columns is None:
        raise NiasaError(f"{path}: a 2-D array of shape {a.shape} has no column names; give them with --columns a,b,... ({a.shape[1]} names)")
    if len(columns) != a.shape[1]:
        extra = " (the columns are along axis 1: save the transpose)" if len(columns) == a.shape[0] else ""
        raise NiasaError(f"{path}: --columns names {len(columns)} column(s), the array of shape {a.shape} has {a.shape[1]}{extra}")
    return _array_table(path, "npy", {c: a[:, k] for k, c in enumerate(columns)}, {})


def _npz_table(path: str) -> Table:
    try:
        with open(path, "rb") as fh:  # our handle: np.load leaves its own open when the parse fails
            z = np.load(fh, allow_pickle=False)
            if isinstance(z, np.ndarray):
                raise NiasaError(f"{path}: a .npy array, not a .npz archive; rename it to .npy or give --format npy")
            with z:
                arrays = {k: z[k] for k in z.files}
    except NiasaError:
        raise
    except Exception as exc:  # noqa: BLE001 - as in _npy_table; also a damaged member (CRC, zlib, header)
        raise NiasaError(f"{path}: not a readable .npz file ({_why(exc)})") from None
    return _array_table(path, "npz", arrays, {})


def _mat_table(path: str) -> Table:
    from ._mat5 import read_mat

    variables = read_mat(path)
    arrays = {k: v.array for k, v in variables.items() if v.array is not None}
    return _array_table(path, "mat", arrays, {k: v.why for k, v in variables.items() if v.array is None})


def read_table(path: str | os.PathLike[str], *, kind: str | None = None, columns: Sequence[str] | None = None,
               delimiter: str | None = None, skip_rows: int = 0, units_row: bool = False) -> Table:
    """Open a table of samples.

    Args:
        path: ``.csv`` (also ``.txt``, ``.tsv``, ``.dat``: delimited text), ``.npy``, ``.npz`` or ``.mat``.
        kind: ``"csv"``, ``"npy"``, ``"npz"`` or ``"mat"`` to override the suffix.
        columns: names of the columns: required for a headerless CSV and a plain 2-D ``.npy``
            (samples × columns); for a CSV with a header they replace its names.
        delimiter: CSV only; default: the most frequent of ``,`` ``;`` tab in the first line, else
            whitespace.
        skip_rows: CSV only: lines to skip before the header (a scope's preamble).
        units_row: CSV only: the line after the header gives units (not data).

    Raises:
        NiasaError: the file is missing, unreadable or of an unknown kind.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise NiasaError(f"{path}: no such file")
    kind = kind or KINDS.get(os.path.splitext(path)[1].lower())
    if kind not in ("csv", "npy", "npz", "mat"):
        raise NiasaError(f"{path}: unknown file kind (suffix {os.path.splitext(path)[1] or 'none'!r}); expected "
                         f"{', '.join(sorted(KINDS))} or --format csv|npy|npz|mat")
    if columns is not None and kind in ("npz", "mat"):
        raise NiasaError(f"{path}: --columns names the columns of a CSV or a 2-D .npy; a .{kind} file names its variables itself")
    try:
        if kind == "csv":
            return _csv_table(path, columns, delimiter, skip_rows, units_row)
        if kind == "npy":
            return _npy_table(path, columns)
        if kind == "npz":
            return _npz_table(path)
        return _mat_table(path)
    except OSError as exc:  # unreadable (permissions, a device error)
        raise NiasaError(f"{path}: cannot read it ({exc.strerror or exc})") from None


# ----------------------------------------------------------------------------------------------
# signals


@dataclasses.dataclass(frozen=True)
class Signals:
    """Scaled, checked samples ready for :func:`write_log`.

    Fields:
        t: sample times [s] from 0 at the first sample, strictly increasing after rounding to ns.
        position [m], force [N], command [m] or None: float64, shape (n,).
        rate_hz: the nominal sample rate given (``--rate-hz``), or None.
        time: how ``t`` was made: ``"rate"`` (i / rate), ``"column"`` (the time column, scaled) or
            ``"grid"`` (the time column snapped to the nominal grid of ``rate_hz``).
        grid_deviation_s: for ``"grid"``: the time column's largest distance from its grid point [s].
        gaps: number of steps longer than 1.5 nominal periods (the loader's default gap rule).
        period_s: the nominal period [s]: 1 / ``rate_hz``, else the median time step.
    """

    t: np.ndarray
    position: np.ndarray
    force: np.ndarray
    command: np.ndarray | None
    rate_hz: float | None
    time: str
    grid_deviation_s: float | None
    gaps: int
    period_s: float


def _finite(table: Table, name: str, a: np.ndarray, role: str) -> None:
    bad = ~np.isfinite(a)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        what = "NaN" if np.isnan(a[i]) else "infinite"
        raise NiasaError(f"{table.path}: {table.word} {name!r} ({role}) has {int(bad.sum())} NaN or infinite value(s), the first "
                         f"({what}) at {table.row(i)}; expected numbers in every row (drop or fill those rows first)")


def _scale(where: str, value: float) -> float:
    value = float(value)
    if not (np.isfinite(value) and value != 0.0):
        raise NiasaError(f"{where} must be a finite non-zero number (got {value!r})")
    return value


def to_signals(table: Table, *, position: str = "position", force: str = "force", command: str | None = None,
               time_column: str | None = None, rate_hz: float | None = None, position_scale: float = 1.0,
               force_scale: float = 1.0, command_scale: float | None = None, time_scale: float = 1.0) -> Signals:
    """Pick, scale and check the columns; build the time base.

    Args:
        table: from :func:`read_table`.
        position, force, command: column/variable names (``NAME[k]``: column k of a 2-D variable);
            ``command`` None: none.
        time_column: the time column's name; None: ``rate_hz`` alone gives ``t = i / rate_hz``.
        rate_hz: nominal sample rate [Hz]. With ``time_column`` too, each time stamp is snapped to
            the nearest point of the grid ``t_0 + k / rate_hz`` (refused if one is farther than
            :data:`GRID_TOLERANCE_PERIODS` periods from it); missing grid points stay gaps.
        position_scale: metres per logged position unit (1e-3 for mm); ``command_scale`` the same
            for the command (default: ``position_scale``); ``force_scale`` newtons per logged force
            unit (e.g. a force constant in N/V or N/A); ``time_scale`` seconds per time unit.

    A gap in the time column (a step longer than the others) is kept as it is: the log's loader
    finds it (a step over 1.5 nominal periods) and splits the log into segments; nothing is
    interpolated.

    Raises:
        NiasaError: a missing column (the message lists those present), a non-numeric or NaN
            value (naming the row), columns of different lengths, time stamps that repeat or go
            backwards, fewer than 2 samples, neither a rate nor a time column.
    """
    if rate_hz is None and time_column is None:
        raise NiasaError(f"{table.path}: no time base; give the sample rate (--rate-hz) or a time column (--time-column)")
    if rate_hz is not None and not (np.isfinite(rate_hz) and rate_hz > 0):
        raise NiasaError(f"--rate-hz must be a positive number of samples per second (got {rate_hz!r})")
    roles = {"position": position, "force": force}
    if command is not None:
        roles["command"] = command
    if time_column is not None:
        roles["time"] = time_column
    for role, name in roles.items():
        if name not in table.names and not _INDEXED.match(name):
            raise table.missing(name, role)
    try:
        by_name = table.columns(list(roles.values()))
    except KeyError as exc:
        name = exc.args[0]
        raise table.missing(name, next(r for r, n in roles.items() if n == name)) from None
    cols = {role: by_name[name] for role, name in roles.items()}
    n = len(cols["position"])
    for role, a in cols.items():
        if len(a) != n:
            raise NiasaError(f"{table.path}: {table.word} {roles[role]!r} ({role}) has {len(a)} samples, {roles['position']!r} "
                             f"(position) has {n}; expected the same length")
    if n < 2:
        raise NiasaError(f"{table.path}: {n} sample(s); expected at least 2")
    for role, a in cols.items():
        _finite(table, roles[role], a, role)
    ps = _scale("--position-scale", position_scale)
    cs = ps if command_scale is None else _scale("--command-scale", command_scale)
    fs = _scale("--force-scale", force_scale)
    with np.errstate(over="ignore"):
        pos = cols["position"] * ps
        frc = cols["force"] * fs
        cmd = cols["command"] * cs if "command" in cols else None
    for role, a, sc in (("position", pos, ps), ("force", frc, fs), ("command", cmd, cs)):
        if a is not None and not np.all(np.isfinite(a)):
            i = int(np.flatnonzero(~np.isfinite(a))[0])
            raise NiasaError(f"{table.path}: {table.word} {roles[role]!r} ({role}) x {sc:g} overflows at {table.row(i)} "
                             f"({cols[role][i]:g}); expected values a float64 holds after scaling")
    deviation = None
    if time_column is None:
        t = np.arange(n) / float(rate_hz)
        if not t[-1] < MAX_SPAN_S:
            raise NiasaError(f"{table.path}: {n} samples at --rate-hz {rate_hz:g} span {t[-1]:.4g} s; a log's stamps (ROS 2 int32 seconds) "
                             f"hold at most {MAX_SPAN_S:.4g} s")
        how = "rate"
    else:
        ts = _scale("--time-scale", time_scale)
        with np.errstate(over="ignore", invalid="ignore"):
            raw = cols["time"] * ts
            t = table.relative(time_column) * ts  # origin first: an epoch-sized stamp keeps its resolution
        if not (np.all(np.isfinite(t)) and np.max(np.abs(t)) < MAX_SPAN_S):
            i = int(np.argmax(~np.isfinite(t) | (np.abs(t) >= MAX_SPAN_S)))
            raise NiasaError(f"{table.path}: time {table.word} {time_column!r} at {table.row(i)} is {t[i]:.4g} s after {table.row(0)}; "
                             f"a log's stamps (ROS 2 int32 seconds) span at most {MAX_SPAN_S:.4g} s (check --time-scale {ts:g} s per unit)")
        step = np.diff(np.rint(t * 1e9))
        bad = np.flatnonzero(step <= 0)
        if bad.size:
            i = int(bad[0])
            kind = "repeats" if step[i] == 0 else "goes backwards"
            raise NiasaError(f"{table.path}: time {table.word} {time_column!r} {kind} at {table.row(i + 1)} (t = {raw[i + 1]:.9g} s after "
                             f"{raw[i]:.9g} s at {table.row(i)}; {bad.size} such step(s)); expected strictly increasing time stamps "
                             f"(check --time-scale {ts:g} s per unit)")
        how = "column"
        if rate_hz is not None:
            k = np.rint(t * rate_hz)
            dev = np.abs(t - k / rate_hz)
            i = int(np.argmax(dev))
            deviation = float(dev[i])
            if deviation > GRID_TOLERANCE_PERIODS / rate_hz:
                raise NiasaError(f"{table.path}: time {table.word} {time_column!r} at {table.row(i)} is {deviation * rate_hz:.3g} periods off "
                                 f"the {rate_hz:g} Hz grid; expected at most {GRID_TOLERANCE_PERIODS} (leave out --rate-hz to keep "
                                 f"the column's own times)")
            if np.any(np.diff(k) <= 0):
                j = int(np.flatnonzero(np.diff(k) <= 0)[0])
                raise NiasaError(f"{table.path}: time {table.word} {time_column!r}: {table.row(j)} and {table.row(j + 1)} fall on the same "
                                 f"point of the {rate_hz:g} Hz grid; expected one sample per period (leave out --rate-hz)")
            t = k / float(rate_hz)
            how = "grid"
    dt = np.diff(t)
    period = float(np.median(dt)) if rate_hz is None else 1.0 / float(rate_hz)
    gaps = int(np.count_nonzero(dt > 1.5 * period))
    return Signals(t=t, position=pos, force=frc, command=cmd, rate_hz=None if rate_hz is None else float(rate_hz), time=how,
                   grid_deviation_s=deviation, gaps=gaps, period_s=period)


def encoder_step(position: np.ndarray, digits: int = 3) -> float:
    """The smallest step between distinct positions [m] to ``digits`` significant figures (0 if none).

    Positions scaled from another unit (mm -> m) carry float noise in their last bits; rounding to
    3 figures gives the encoder count the data show (50 nm for EMPS).
    """
    steps = np.diff(np.unique(np.asarray(position, np.float64)))
    steps = steps[steps > 0]
    return float(f"{steps.min():.{digits}g}") if steps.size else 0.0


# ----------------------------------------------------------------------------------------------
# metadata


def _fmt(x: float) -> str:
    return repr(float(x))


def stage_record(base: Mapping[str, Any] | None = None, *, name: str | None = None, joint: str | None = None,
                 mass_kg: float | None = None, encoder_resolution_m: float | None = None, force_timing: str | None = None,
                 servo_rate_hz: float | None = None, provenance: Mapping[str, str] | None = None) -> dict[str, str]:
    """The ``stage`` metadata record: ``base``'s keys in order, then the options given, then the
    ``provenance`` keys that ``base`` does not have. All values become strings (numbers as ``repr``).

    Raises:
        NiasaError: an option that contradicts the same key in ``base``, a bad force timing, or a
            mass / encoder resolution / rate that is not positive.
    """
    rec = {str(k): str(v) for k, v in (base or {}).items()}
    opts: dict[str, tuple[str, str]] = {}
    if name is not None:
        opts["name"] = ("--name", str(name))
    if joint is not None:
        if not str(joint):
            raise NiasaError("--joint must be a non-empty name")
        opts["joint"] = ("--joint", str(joint))
    if force_timing is not None:
        ft = str(force_timing).strip().lower()
        if ft not in FORCE_TIMINGS:
            raise NiasaError(f"--force-timing: unknown force timing {force_timing!r}; expected one of {', '.join(FORCE_TIMINGS)}")
        opts["force_timing"] = ("--force-timing", ft)
    for key, flag, val in (("moving_mass_kg", "--mass", mass_kg), ("encoder_resolution_m", "--encoder-resolution", encoder_resolution_m),
                           ("servo_rate_hz", "--rate-hz", servo_rate_hz)):
        if val is None:
            continue
        if not (np.isfinite(val) and val > 0):
            raise NiasaError(f"{flag} must be a positive number (got {val!r})")
        opts[key] = (flag, _fmt(val))
    for key, (flag, val) in opts.items():
        if key in rec and rec[key] != val:
            try:
                same = float(rec[key]) == float(val)
            except ValueError:
                same = False
            if not same:
                raise NiasaError(f"{flag} {val} contradicts the metadata's stage.{key} = {rec[key]!r}; give one of them")
            continue
        rec.setdefault(key, val)
    for key, val in (provenance or {}).items():
        rec.setdefault(str(key), str(val))
    # keys the readers parse must parse (whether they came from an option or from --meta)
    if "force_timing" in rec and rec["force_timing"].strip().lower() not in FORCE_TIMINGS:
        raise NiasaError(f"stage.force_timing {rec['force_timing']!r}: expected one of {', '.join(FORCE_TIMINGS)}")
    for key in ("moving_mass_kg", "encoder_resolution_m", "servo_rate_hz"):
        if key in rec:
            try:
                ok = float(rec[key]) > 0 and np.isfinite(float(rec[key]))
            except ValueError:
                ok = False
            if not ok:
                raise NiasaError(f"stage.{key} {rec[key]!r}: expected a positive number")
    return rec


def _describe(table: Table, name: str, scale: float, unit: str) -> str:
    own = f" (unit {table.units[name]!r})" if name in table.units else ""
    return f"{table.word} {name!r} of {os.path.basename(table.path)}{own}" + ("" if scale == 1.0 else f" x {scale!r}") + f" [{unit}]"


def parse_meta(items: Sequence[str]) -> dict[str, str]:
    """``["key=value", ...]`` (``--meta``) -> a dict, refusing an item without ``=`` or an empty key."""
    out: dict[str, str] = {}
    for item in items:
        key, eq, value = item.partition("=")
        if not eq or not key.strip():
            raise NiasaError(f"--meta {item!r}: expected KEY=VALUE (e.g. --meta source=drive-scope)")
        out[key.strip()] = value
    return out


def convert(path: str | os.PathLike[str], out: str | os.PathLike[str], *, position: str = "position", force: str = "force",
            command: str | None = None, time_column: str | None = None, rate_hz: float | None = None,
            position_scale: float = 1.0, force_scale: float = 1.0, command_scale: float | None = None, time_scale: float = 1.0,
            kind: str | None = None, columns: Sequence[str] | None = None, delimiter: str | None = None, skip_rows: int = 0,
            units_row: bool = False,
            name: str | None = None, joint: str | None = None, mass_kg: float | None = None,
            encoder_resolution_m: float | str | None = None, force_timing: str | None = None,
            metadata: Mapping[str, Any] | None = None, encoding: str = "ros2", use_command_column: bool = True) -> dict[str, Any]:
    """Convert one table file into an MCAP stage log at ``out`` (written atomically).

    Column options as in :func:`to_signals`, file options as in :func:`read_table`; ``command``
    None takes a column named ``command`` when the file has one (unless ``use_command_column`` is
    False). Stage metadata: ``name``,
    ``joint``, ``mass_kg`` (``moving_mass_kg``), ``encoder_resolution_m`` (a number [m], or
    ``"auto"``: :func:`encoder_step` of the scaled positions; None: left out, readers then take the
    smallest logged step), ``force_timing`` (``"zoh"``/``"sampled"``; None: left out, which the
    identifier reads as ``zoh``), ``metadata`` (any other ``stage`` keys, e.g. from ``--meta``);
    ``servo_rate_hz`` is ``rate_hz`` when given. Provenance keys (``source``, ``source_sha256``,
    ``units``, ``position``, ``force``, ``command``, ``time_note``) are added unless ``metadata``
    has them.

    Returns:
        A summary: ``out``, ``samples``, ``duration_s``, ``rate_hz`` (nominal), ``time``, ``grid_deviation_s``, ``gaps``,
        ``stage`` (the record written).
    """
    table = read_table(path, kind=kind, columns=columns, delimiter=delimiter, skip_rows=skip_rows, units_row=units_row)
    if command is None and use_command_column and "command" in table.names and "command" not in (position, force, time_column):
        command = "command"
    sig = to_signals(table, position=position, force=force, command=command, time_column=time_column, rate_hz=rate_hz,
                     position_scale=position_scale, force_scale=force_scale, command_scale=command_scale, time_scale=time_scale)
    if isinstance(encoder_resolution_m, str):
        if encoder_resolution_m.strip().lower() != "auto":
            raise NiasaError(f"--encoder-resolution {encoder_resolution_m!r}: expected a length [m] or 'auto'")
        encoder_resolution_m = encoder_step(sig.position)
        if not encoder_resolution_m > 0:
            raise NiasaError(f"{table.path}: --encoder-resolution auto: the position {table.word} {position!r} never changes; give the resolution [m]")
    ps = float(position_scale)
    cs = ps if command_scale is None else float(command_scale)
    if sig.time == "rate":
        note = f"time is i / {sig.rate_hz!r} Hz from 0 (the file has no time {table.word})"
    elif sig.time == "grid":
        note = (f"time is the nominal i / {sig.rate_hz!r} Hz grid; the time {table.word} {time_column!r} deviates from it by at most "
                f"{sig.grid_deviation_s:.3g} s")
    else:
        note = f"time is {_describe(table, time_column, float(time_scale), 's')}, from 0 at the first sample"
    prov = {
        "source": os.path.basename(table.path),
        "source_sha256": table.sha256,
        "units": "position [m], force [N]" + (", command [m]" if sig.command is not None else "") + ", time [s]",
        "position": _describe(table, position, ps, "m"),
        "force": _describe(table, force, float(force_scale), "N"),
    }
    if sig.command is not None:
        prov["command"] = _describe(table, command, cs, "m")
    prov["time_note"] = note
    stage = stage_record(metadata, name=name, joint=joint, mass_kg=mass_kg, encoder_resolution_m=encoder_resolution_m,
                         force_timing=force_timing, servo_rate_hz=sig.rate_hz, provenance=prov)
    try:
        write_log(out, sig.t, sig.position, sig.force, sig.command, metadata={"stage": stage}, encoding=encoding)
    except OSError as exc:  # a full disk, a directory that went away: the atomic write left nothing behind
        raise NiasaError(f"{os.fspath(out)}: cannot write the log ({exc.strerror or exc})") from None
    return {"out": os.fspath(out), "samples": int(len(sig.t)), "duration_s": float(sig.t[-1]), "rate_hz": 1.0 / sig.period_s, "time": sig.time,
            "grid_deviation_s": sig.grid_deviation_s, "gaps": sig.gaps, "command": sig.command is not None, "stage": stage}
