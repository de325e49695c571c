"""A reader of the numeric variables of MATLAB MAT-files, version 5 (level 5; MATLAB ``-v6``/``-v7``).

Written from MathWorks' "MAT-File Format" (document matfile_format.pdf, the Level 5 chapter) so that
``niasa convert`` reads ``.mat`` without SciPy at run time; ``tests/test_convert.py`` checks it
against files written by ``scipy.io.savemat`` and against the published EMPS file.

What it reads: real numeric arrays (double, single, int8..uint64, logical) of any shape, also
inside structs (``s.field``; a struct array's elements as ``s(1).field``, ``s(2).field``, as
MATLAB indexes them: Simulink's "structure with time" ``ScopeData.signals(1).values``), compressed
(``miCOMPRESSED``, zlib) or not, either byte order. What it lists but does not read: char, cell,
sparse, complex and objects (MATLAB ``table``, ``timeseries``, ``string``: ``mxOPAQUE``). A v7.3 file is HDF5 and a v4 file has no
text header; both are refused by :func:`read_mat` with what to do.

Host-side code only.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

from niasa_jax.errors import NiasaError

# data types (MAT-File Format, table "MAT-File Data Types")
_MI_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 9: "f8", 12: "i8", 13: "u8"}
_MI_MATRIX, _MI_COMPRESSED = 14, 15
# array classes (table "MATLAB Array Types and Classes")
_MX_NAMES = {1: "cell", 2: "struct", 3: "object", 4: "char", 5: "sparse", 6: "double", 7: "single", 8: "int8",
             9: "uint8", 10: "int16", 11: "uint16", 12: "int32", 13: "uint32", 14: "int64", 15: "uint64",
             16: "function handle", 17: "object (opaque: table, timeseries, string, ...)"}
_MX_NUMERIC = frozenset(range(6, 16))
_MX_STRUCT, _MX_OPAQUE = 2, 17
_COMPLEX, _LOGICAL = 0x08, 0x02


class _Bad(Exception):
    """Internal: the file's structure is broken at some byte (message says what)."""


class MatVariable:
    """One variable: ``array`` (float64, MATLAB's shape) when numeric, else ``why`` (what it is)."""

    __slots__ = ("array", "why")

    def __init__(self, array: np.ndarray | None, why: str = ""):
        self.array, self.why = array, why


def _tag(buf: bytes, pos: int, end: int, order: str) -> tuple[int, int, int, int]:
    """(type, nbytes, data start, next element) of the data element at ``pos``."""
    if pos + 8 > end:
        raise _Bad(f"element tag at byte {pos} runs past the end")
    (word,) = struct.unpack_from(order + "I", buf, pos)
    if word >> 16:  # small data element: type and size in one word, data in the next 4 bytes
        return word & 0xFFFF, word >> 16, pos + 4, pos + 8
    typ, n = struct.unpack_from(order + "II", buf, pos)
    start = pos + 8
    if start + n > end:
        raise _Bad(f"element at byte {pos} declares {n} bytes, past the end at {end}")
    # elements are padded to 8 bytes, compressed ones are not
    nxt = start + n if typ == _MI_COMPRESSED else start + ((n + 7) & ~7)
    return typ, n, start, min(nxt, end)


def _text(raw, at: int, what: str) -> str:
    """A name from the file: printable ASCII (MATLAB names are identifiers of at most 63 characters)."""
    text = bytes(raw).rstrip(b"\0").decode("latin-1")
    if len(text) > 4096 or not (text.isascii() and text.isprintable()):
        raise _Bad(f"{what} at byte {at} is not a name ({bytes(raw)[:16]!r}...)")
    return text


def _numeric(buf: bytes, typ: int, start: int, n: int, order: str, count: int, where: str) -> np.ndarray:
    dt = _MI_DTYPES.get(typ)
    if dt is None:
        raise _Bad(f"{where}: data of type {typ}, expected a numeric type")
    a = np.frombuffer(buf, dtype=np.dtype(order + dt), count=n // np.dtype(dt).itemsize, offset=start)
    if a.size != count:
        raise _Bad(f"{where}: {a.size} values for {count} elements")
    return a.astype(np.float64)


def _matrix(buf: bytes, start: int, end: int, order: str, name: str | None, out: dict[str, MatVariable], prefix: str) -> None:
    """Parse one miMATRIX element's body ``buf[start:end]``; add its variable(s) to ``out``."""
    if start == end:  # an empty array
        if name is not None:
            out[prefix + name] = MatVariable(np.zeros((0, 0)))
        return
    typ, n, s, pos = _tag(buf, start, end, order)
    if typ != 6 or n < 8:
        raise _Bad(f"array flags at byte {start}: type {typ}, expected uint32")
    (flags,) = struct.unpack_from(order + "I", buf, s)
    cls, bits = flags & 0xFF, (flags >> 8) & 0xFF
    if cls == _MX_OPAQUE:  # name, type system ('MCOS'), class name, then the object's data: no dimensions
        typ, n, s, pos = _tag(buf, pos, end, order)
        own = _text(buf[s : s + n], s, "object name")
        try:
            for _ in range(2):
                typ, n, s, pos = _tag(buf, pos, end, order)
            cname = _text(buf[s : s + n], s, "class name")
        except _Bad:
            cname = "?"
        if own or name is not None:
            out[prefix + (own if name is None else name)] = MatVariable(None, f"MATLAB object of class {cname!r}")
        return
    typ, n, s, pos = _tag(buf, pos, end, order)
    if typ != 5:
        raise _Bad(f"dimensions at byte {s}: type {typ}, expected int32")
    dims = tuple(int(d) for d in np.frombuffer(buf, np.dtype(order + "i4"), n // 4, s))
    typ, n, s, pos = _tag(buf, pos, end, order)
    if typ not in (1, 2):
        raise _Bad(f"array name at byte {s}: type {typ}, expected int8")
    own = _text(buf[s : s + n], s, "array name")
    key = prefix + (own if name is None else name)
    kind = _MX_NAMES.get(cls, f"class {cls}")
    if not key:  # the subsystem's nameless data (function workspace, object properties)
        return
    if cls in _MX_NUMERIC:
        if bits & _COMPLEX:
            out[key] = MatVariable(None, f"complex {kind}")
            return
        count = int(np.prod(dims))
        typ, n, s, pos = _tag(buf, pos, end, order)
        a = _numeric(buf, typ, s, n, order, count, key)
        out[key] = MatVariable(a.reshape(dims, order="F"))  # MATLAB stores column-major
        return
    if cls == _MX_STRUCT and int(np.prod(dims)) > 0:
        typ, n, s, pos = _tag(buf, pos, end, order)
        (flen,) = struct.unpack_from(order + "i", buf, s)
        typ, n, s, pos = _tag(buf, pos, end, order)
        raw = bytes(buf[s : s + n])
        fields = [_text(raw[i : i + flen].split(b"\0", 1)[0], s + i, "field name") for i in range(0, n, flen)] if flen > 0 else []
        numel = int(np.prod(dims))
        # a struct array stores element by element (column-major), each element's fields in turn;
        # its elements are named as MATLAB indexes them: key(1).field, key(2).field, ...
        for j in range(numel):
            sub = key + "." if numel == 1 else f"{key}({j + 1})."
            for f in fields:
                typ, n, s, pos = _tag(buf, pos, end, order)
                if typ != _MI_MATRIX:
                    raise _Bad(f"{sub}{f}: field of type {typ}, expected a matrix")
                _matrix(buf, s, s + n, order, f, out, sub)
        return
    if cls == _MX_STRUCT:
        kind = "empty struct"
    elif bits & _LOGICAL:
        kind = "logical " + kind
    out[key] = MatVariable(None, kind)


def read_mat(path: str) -> dict[str, MatVariable]:
    """Every variable of the MAT v5 file ``path`` by name (fields of 1×1 structs as ``name.field``).

    Raises:
        NiasaError: not a MAT v5 file (v7.3/HDF5, v4, anything else) or a damaged one; the message
            names the file and says what to do.
    """
    with open(path, "rb") as fh:
        buf = fh.read()
    if buf[:8] == b"\x89HDF\r\n\x1a\n" or (len(buf) >= 128 and buf[:19] == b"MATLAB 7.3 MAT-file") or buf[512:520] == b"\x89HDF\r\n\x1a\n":
        raise NiasaError(f"{path}: a MATLAB v7.3 MAT-file (HDF5), which niasa convert does not read; in MATLAB save it again "
                         f"with save('{path.rsplit('/', 1)[-1]}', '-v7') (or '-v6'), or write the columns to CSV")
    if len(buf) < 128 or not buf[:6] == b"MATLAB" or buf[126:128] not in (b"IM", b"MI"):
        raise NiasaError(f"{path}: not a MATLAB v5/v7 MAT-file (no 'MATLAB 5.0 MAT-file' header with an endian mark); "
                         f"a v4 file: save it again in MATLAB with '-v7', or write the columns to CSV")
    order = "<" if buf[126:128] == b"IM" else ">"
    out: dict[str, MatVariable] = {}
    pos, end = 128, len(buf)
    try:
        while pos + 8 <= end:
            typ, n, s, nxt = _tag(buf, pos, end, order)
            if typ == _MI_COMPRESSED:
                try:
                    body = zlib.decompress(bytes(buf[s : s + n]))
                except zlib.error as exc:
                    raise _Bad(f"compressed element at byte {pos} does not decompress ({exc})") from None
                ityp, inn, istart, _ = _tag(body, 0, len(body), order)
                if ityp == _MI_MATRIX:
                    _matrix(body, istart, istart + inn, order, None, out, "")
            elif typ == _MI_MATRIX:
                _matrix(buf, s, s + n, order, None, out, "")
            pos = nxt
    except _Bad as exc:
        raise NiasaError(f"{path}: damaged MAT-file: {exc}") from None
    except (struct.error, ValueError) as exc:
        raise NiasaError(f"{path}: damaged MAT-file near byte {pos}: {exc}") from None
    return out
