"""MCAP stage logs -> NumPy arrays, and back.

The log convention (``docs/mcap.md``): topic ``/stage/joint_states`` carries one ROS 2
``sensor_msgs/msg/JointState`` per servo sample (``position[0]`` encoder position [m], ``effort[0]``
motor force [N], ``name[0]`` the joint); topic ``/stage/joint_commands`` the commanded position
(``position[0]``, [m]); ``log_time`` = ``publish_time`` = ``header.stamp`` = sample time. Protobuf
``foxglove.JointStates`` (Foxglove's published schema) and JSON messages with the same fields are
read too; other logs are mapped with topic/field options, and joints found by name (``joint=``).

Reading is vectorised: the top-level records are scanned with ``struct``, each chunk is
decompressed once (its size bounded before anything is allocated, its CRC checked), the chunk's
message index gives every message's offset, and when all messages of a topic in a chunk have the
same length and identical non-numeric bytes, the float64 fields are gathered with NumPy from a
fixed layout. Otherwise every message is decoded exactly, one by one. Memory is proportional to the
signals, not to message objects. DataEnd's data-section CRC is checked, and what follows it
(summary, footer, closing magic) tells a finished file from an unfinished one.

Host-side code only: nothing here is traced by JAX.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import mmap
import os
import re
import struct
import zlib
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from niasa_jax.errors import NiasaError
from niasa_jax.io_utils import atomic_path

from . import _cdr, _validate

MAGIC = b"\x89MCAP0\r\n"

DEFAULT_POSITION_TOPIC = "/stage/joint_states"
DEFAULT_FORCE_TOPIC = "/stage/joint_states"
DEFAULT_COMMAND_TOPIC = "/stage/joint_commands"

# opcodes (MCAP spec)
_HEADER, _FOOTER, _SCHEMA, _CHANNEL, _MESSAGE, _CHUNK, _MSG_INDEX = 1, 2, 3, 4, 5, 6, 7
_METADATA, _DATA_END = 0x0C, 0x0F
_MSG_HEAD = 31  # opcode 1 + length 8 + channel 2 + sequence 4 + log_time 8 + publish_time 8
_FOOTER_LEN = 9 + 20  # opcode, length, summary_start u64, summary_offset_start u64, summary_crc u32
_SUMMARY_OPS = frozenset((_SCHEMA, _CHANNEL, 0x08, 0x0A, 0x0B, 0x0D, 0x0E))  # + private ops >= 0x80

#: Bound on a chunk's uncompressed size (see :func:`chunk_bound`), checked before decompressing.
CHUNK_FLOOR_BYTES = 64 << 20
CHUNK_MAX_RATIO = 100


@dataclasses.dataclass(frozen=True)
class StageLog:
    """One stage log as arrays.

    Fields:
        path: the file read.
        t: sample times [s] since the first sample, float64, shape (n,).
        t0_ns: absolute log time of the first sample [ns] (the log's clock, e.g. Unix epoch).
        position: encoder position [m], float64, shape (n,).
        force: motor force [N] (already multiplied by ``force_per_unit``), float64, shape (n,).
        command: commanded position [m], float64, shape (n,), or None when the log has none.
        metadata: MCAP Metadata records by name (e.g. ``"stage"``, ``"truth"``).
        segments: contiguous ``[start, stop)`` index ranges; a gap (dropped samples) splits the log.
        gaps: one dict per gap: ``index`` (first sample after it), ``time_s``, ``missing_samples``.
        sample_rate_hz: nominal servo rate [Hz] (1 / median time step).
        recovered: for a truncated file read with ``allow_truncated=True``: ``samples``,
            ``t_start_s``, ``t_end_s``, ``complete_chunks``, ``truncated_at_byte``, ``file_size``;
            None for a complete file.
        unfinished: None for a finished file; else what is missing: ``missing`` (parts among
            ``"data section end"``, ``"DataEnd"``, ``"summary section"``, ``"footer"``,
            ``"closing magic"``), ``file_size`` and, when the data section is complete,
            ``summary_start`` and ``summary_records``.
        warnings: one-line notes for the user, e.g. ``"unfinished log: ..."`` (the data section is
            whole but the file was never finished) or ``"damaged log end: ..."`` (summary, footer
            or closing magic inconsistent); empty for a sound file. ``niasa inspect`` and
            ``niasa identify`` print them.
    """

    path: str
    t: np.ndarray
    t0_ns: int
    position: np.ndarray
    force: np.ndarray
    command: np.ndarray | None
    metadata: dict[str, dict[str, str]]
    segments: tuple[tuple[int, int], ...]
    gaps: tuple[dict, ...]
    sample_rate_hz: float
    recovered: dict | None
    unfinished: dict | None = None
    warnings: tuple[str, ...] = ()


# ----------------------------------------------------------------------------------------------
# field paths


_TOKEN = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)|\[(\d+)\]|(\.)")


def parse_field_path(path: str) -> tuple[str | int, ...]:
    """``"position[0]"`` -> ``("position", 0)``; ``"header.stamp.sec"`` -> three keys."""
    tokens: list[str | int] = []
    pos = 0
    for m in _TOKEN.finditer(path):
        if m.start() != pos:
            break
        pos = m.end()
        if m.group(1):
            tokens.append(m.group(1))
        elif m.group(2):
            tokens.append(int(m.group(2)))
    if pos != len(path) or not tokens or not isinstance(tokens[0], str):
        raise NiasaError(f"field path {path!r} is malformed; expected e.g. 'position[0]' or 'data.effort[1]'")
    return tuple(tokens)


class _Joint(NamedTuple):
    """Field-path token: ``(_Joint(name), "position")`` is the ``position`` of the joint ``name``."""

    name: str


class _JointNotFound(LookupError):
    """Internal: the message names other joints (``names``), or none."""

    def __init__(self, names: list[str]):
        super().__init__(names)
        self.names = names


def joint_path(tokens: tuple, joint: str | None, text: str) -> tuple:
    """With ``joint``, read the JointState array fields by joint name instead of by index.

    ``position[0]`` (the default paths' index) and ``position`` become ``(_Joint(joint),
    "position")``; another index is refused (it contradicts the name); other paths are unchanged.
    """
    if joint is None or tokens[0] not in _cdr.ARRAY_FIELDS or len(tokens) > 2:
        return tokens
    if len(tokens) == 2 and tokens[1] != 0:
        raise NiasaError(
            f"field path {text!r} selects element {tokens[1]} while --joint {joint!r} selects the element by name; "
            f"write {tokens[0]!r} (or drop --joint)"
        )
    return (_Joint(joint), tokens[0])


def _get(obj: Any, key: str) -> Any:
    """``obj[key]`` (dict) or ``obj.key`` (decoded object), None if absent."""
    return obj.get(key) if isinstance(obj, dict) else getattr(obj, key, None)


def _resolve(obj: Any, tokens: tuple) -> Any:
    """Follow a parsed field path through dicts/lists (JSON) or attributes/sequences (decoded objects).

    A protobuf field with presence (proto3 ``optional``) that is not set counts as missing.
    """
    if isinstance(tokens[0], _Joint):
        name = tokens[0].name
        joints = _get(obj, "joints")  # foxglove.JointStates: one message per joint
        if joints is not None:
            names = [_get(j, "name") for j in joints]
            if name in names:
                return _resolve(joints[names.index(name)], tokens[1:])
        else:  # ROS JointState: parallel arrays, name[i] names position[i] ...
            names = _get(obj, "name")
            if names is not None and name in list(names):
                return _resolve(obj, (tokens[1], list(names).index(name)))
        raise _JointNotFound([] if names is None else [str(n) for n in names])
    for tok in tokens:
        if isinstance(tok, int):
            obj = obj[tok]
        elif isinstance(obj, dict):
            obj = obj[tok]
        else:
            if hasattr(obj, "HasField"):
                try:
                    present = obj.HasField(tok)
                except ValueError:  # a field without presence (repeated, plain proto3 scalar)
                    present = True
                if not present:
                    raise KeyError(f"{tok} is not set")
            obj = getattr(obj, tok)
    return obj


# ----------------------------------------------------------------------------------------------
# low-level record parsing


class _Corrupt(Exception):
    """Internal: a structural error inside a record (message says where)."""


def _str(buf, pos: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", buf, pos)
    pos += 4
    if pos + n > len(buf):
        raise _Corrupt(f"string of {n} bytes runs past the record")
    return bytes(buf[pos : pos + n]).decode("utf-8", errors="replace"), pos + n


def _map(buf, pos: int) -> tuple[dict[str, str], int]:
    (n,) = struct.unpack_from("<I", buf, pos)
    pos += 4
    end = pos + n
    out: dict[str, str] = {}
    while pos < end:
        k, pos = _str(buf, pos)
        v, pos = _str(buf, pos)
        out[k] = v
    return out, end


@dataclasses.dataclass
class _Channel:
    id: int
    topic: str
    message_encoding: str
    schema_id: int
    schema_name: str = ""
    schema_encoding: str = ""
    schema_data: bytes = b""


@dataclasses.dataclass
class _Want:
    """What to extract from one topic: field name -> parsed path."""

    topic: str
    fields: dict[str, tuple[str | int, ...]]
    texts: dict[str, str] = dataclasses.field(default_factory=dict)
    times: list[np.ndarray] = dataclasses.field(default_factory=list)
    values: dict[str, list[np.ndarray]] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class _Scan:
    path: str
    size: int
    channels: dict[int, _Channel]
    schemas: dict[int, tuple[str, str, bytes]]
    metadata: dict[str, dict[str, str]]
    counts: dict[str, int]
    wants: dict[str, _Want]
    complete: bool = False
    truncated_at: int | None = None
    chunks: int = 0
    fast_messages: int = 0
    exact_messages: int = 0
    max_chunk_bytes: int | None = None  # None: chunk_bound(compressed size), and chunk_bound(file size) in all
    inflated: int = 0  # uncompressed bytes declared by the compressed chunks so far
    warnings: list[str] = dataclasses.field(default_factory=list)
    unfinished: dict | None = None  # a complete data section whose summary/footer/magic are missing


def _parse_schema(body, scan: _Scan) -> None:
    (sid,) = struct.unpack_from("<H", body, 0)
    name, p = _str(body, 2)
    enc, p = _str(body, p)
    (n,) = struct.unpack_from("<I", body, p)
    scan.schemas[sid] = (name, enc, bytes(body[p + 4 : p + 4 + n]))


def _parse_channel(body, scan: _Scan) -> None:
    cid, sid = struct.unpack_from("<HH", body, 0)
    topic, p = _str(body, 4)
    enc, p = _str(body, p)
    name, senc, sdata = scan.schemas.get(sid, ("", "", b""))
    scan.channels[cid] = _Channel(cid, topic, enc, sid, name, senc, sdata)
    scan.counts.setdefault(topic, 0)


def _decompress(compression: str, data, size: int) -> bytes:
    """Decompress one chunk's records into exactly ``size`` bytes, never producing more.

    Both decoders stream with a maximum output size: zstd's one-shot ``decompress`` would allocate
    whatever the frame header claims (4 GiB from a 131 KB file), whatever ``max_output_size`` says.
    Concatenated frames are read as one stream. Raises :class:`_Corrupt` when the data decompress
    to fewer or more bytes than ``size``; only ``size + 1`` bytes are ever produced.
    """
    if compression == "":
        out, extra = bytes(data[: size + 1]), b""
    elif compression == "zstd":
        try:
            import zstandard
        except ImportError as exc:  # pragma: no cover - zstandard ships with mcap's extras
            raise NiasaError("reading zstd-compressed MCAP chunks needs the 'zstandard' package (pip install zstandard)") from exc
        with zstandard.ZstdDecompressor().stream_reader(data, read_across_frames=True) as r:
            out, extra = r.read(size), r.read(1)
    elif compression == "lz4":
        try:
            import lz4.frame
        except ImportError as exc:  # pragma: no cover
            raise NiasaError("reading lz4-compressed MCAP chunks needs the 'lz4' package (pip install lz4)") from exc
        parts, left, rest = [], size + 1, data
        while left > 0 and len(rest):
            d = lz4.frame.LZ4FrameDecompressor()
            part = d.decompress(rest, max_length=left)
            parts.append(part)
            left -= len(part)
            if not d.eof:
                break  # output bound reached, or the frame is cut (too few bytes: caught below)
            rest = d.unused_data or b""
        out = b"".join(parts)
        out, extra = out[:size], out[size:]
    else:
        raise NiasaError(f"unsupported MCAP chunk compression {compression!r}; expected zstd, lz4 or none")
    if extra:
        raise _Corrupt(f"decompresses to more than the {size} bytes it declares")
    if len(out) != size:
        raise _Corrupt(f"decompresses to {len(out)} bytes, expected {size}")
    return out


def chunk_bound(compressed_bytes: int) -> int:
    """Largest uncompressed chunk [bytes] accepted without ``max_chunk_bytes``.

    ``max(CHUNK_FLOOR_BYTES, CHUNK_MAX_RATIO * compressed_bytes)``: any chunk up to 64 MiB (16x the
    4 MiB that writers of large messages use, 64x this writer's 1 MiB), larger ones only at a ratio
    a real log reaches (``benchmarks/chunk_ratio.py``: stage logs 5:1 to 12:1 with zstd, a stage at
    rest being the most compressible; lz4 at most 6:1). Crafted zstd reaches ~32,000:1 (131 KB ->
    4 GiB).
    """
    return max(CHUNK_FLOOR_BYTES, CHUNK_MAX_RATIO * int(compressed_bytes))


# ----------------------------------------------------------------------------------------------
# message decoding


def _message_decoder(ch: _Channel, path: str) -> Callable[[bytes], Any]:
    """An exact per-message decoder for ``ch``: bytes -> object addressable by field paths."""
    enc, senc = ch.message_encoding, ch.schema_encoding
    if enc == "cdr" and ch.schema_name in (_cdr.JOINT_STATE, "sensor_msgs/JointState"):
        return lambda data: _cdr.decode_joint_state(data).as_dict()
    if enc == "cdr" and senc == "ros2msg":
        from mcap.records import Schema
        from mcap_ros2.decoder import DecoderFactory

        schema = Schema(id=ch.schema_id, name=ch.schema_name, encoding=senc, data=ch.schema_data)
        try:
            dec = DecoderFactory().decoder_for(enc, schema)
        except Exception as exc:
            raise NiasaError(f"{path}: topic {ch.topic}: ros2msg schema {ch.schema_name!r} is unreadable: {exc}") from exc
        if dec is None:  # pragma: no cover
            raise NiasaError(f"{path}: topic {ch.topic}: cannot decode schema {ch.schema_name!r} ({senc})")
        return dec
    if enc == "protobuf":
        try:
            import google.protobuf  # noqa: F401
            from mcap.records import Schema
            from mcap_protobuf.decoder import DecoderFactory as PbFactory
        except ImportError as exc:
            raise NiasaError(
                f"{path}: topic {ch.topic} is protobuf-encoded; reading it needs the 'protobuf' and "
                "'mcap-protobuf-support' packages (pip install protobuf mcap-protobuf-support)"
            ) from exc
        schema = Schema(id=ch.schema_id, name=ch.schema_name, encoding=senc, data=ch.schema_data)
        try:
            dec = PbFactory().decoder_for(enc, schema)
        except Exception as exc:
            raise NiasaError(f"{path}: topic {ch.topic}: protobuf schema {ch.schema_name!r} is unreadable: {exc}") from exc
        if dec is None:
            raise NiasaError(f"{path}: topic {ch.topic}: protobuf message without a protobuf schema ({senc!r})")
        return dec
    if enc == "json":
        return lambda data: json.loads(bytes(data))
    raise NiasaError(
        f"{path}: topic {ch.topic}: cannot decode message encoding {enc!r} with schema "
        f"{ch.schema_name!r} ({senc or 'no schema'}); expected cdr (ros2msg), protobuf or json"
    )


def _translate(ch: _Channel, tokens: tuple[str | int, ...]) -> tuple[str | int, ...]:
    """``foxglove.JointStates`` stores joints as ``joints[i].position``: map ``position[i]`` there."""
    if ch.schema_name == "foxglove.JointStates" and len(tokens) == 2 and tokens[0] in _cdr.ARRAY_FIELDS and isinstance(tokens[1], int):
        return ("joints", tokens[1], tokens[0])
    return tokens


def _gather(buf_np: np.ndarray, offsets: np.ndarray, width: int) -> np.ndarray:
    """Rows ``buf[offsets[i] : offsets[i] + width]`` as an (n, width) uint8 array (a view if regular)."""
    n = len(offsets)
    if n > 1:
        step = offsets[1] - offsets[0]
        if step >= width and np.all(np.diff(offsets) == step):
            return np.lib.stride_tricks.as_strided(
                buf_np[int(offsets[0]) :], shape=(n, width), strides=(int(step), 1), writeable=False
            )
    return buf_np[offsets[:, None] + np.arange(width)]


class _Decoded(NamedTuple):
    times: np.ndarray  # log_time [ns], int64
    values: dict[str, np.ndarray]  # field name -> float64
    ends: np.ndarray  # end offset of each message record in the chunk
    fast: bool


def _message_ends(buf_np: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """End offset of each message record (offset + 9 + record length)."""
    if not offsets.size:
        return offsets
    lens = np.ascontiguousarray(buf_np[offsets[:, None] + np.arange(1, 9)]).view("<u8")[:, 0].astype(np.int64)
    return offsets + 9 + lens


def _decode_channel(scan: _Scan, ch: _Channel, want: _Want, buf: bytes, buf_np: np.ndarray, offsets: np.ndarray, where: str) -> _Decoded:
    """Decode the messages of ``ch`` at ``offsets`` (sorted, non-empty) of one decompressed chunk."""
    n = len(offsets)
    if int(offsets[-1]) + _MSG_HEAD > len(buf):
        raise _Corrupt(f"message index points past the end of {where}")
    head = _gather(buf_np, offsets, _MSG_HEAD)
    lengths = np.ascontiguousarray(head[:, 1:9]).view("<u8")[:, 0]
    chans = np.ascontiguousarray(head[:, 9:11]).view("<u2")[:, 0]
    if np.any(head[:, 0] != _MESSAGE) or np.any(chans != ch.id):
        raise _Corrupt(f"message index of {where} does not point at messages of channel {ch.id}")
    if np.any(offsets + 9 + lengths.astype(np.int64) > len(buf)) or np.any(lengths < 22):
        raise _Corrupt(f"a message in {where} runs past the end of the chunk")
    times = np.ascontiguousarray(head[:, 15:23]).view("<u8")[:, 0].astype(np.int64)
    ends = offsets + 9 + lengths.astype(np.int64)

    fast = None
    if ch.message_encoding == "cdr" and ch.schema_name in (_cdr.JOINT_STATE, "sensor_msgs/JointState"):
        fast = _fast_joint_state(buf, buf_np, offsets, lengths, want)
    if fast is not None:
        return _Decoded(times, fast, ends, True)

    # exact per-message fallback
    decode = _message_decoder(ch, scan.path)
    out = {name: np.empty(n, np.float64) for name in want.fields}
    paths = {name: _translate(ch, tok) for name, tok in want.fields.items()}
    for i in range(n):
        o = int(offsets[i]) + _MSG_HEAD
        data = buf[o : int(offsets[i]) + 9 + int(lengths[i])]
        try:
            msg = decode(data)
        except NiasaError:
            raise
        except Exception as exc:
            raise NiasaError(
                f"{scan.path}: topic {ch.topic}: message at log time {times[i]} ns in {where} cannot be "
                f"decoded as {ch.schema_name or ch.message_encoding} ({exc})"
            ) from exc
        for name, tok in paths.items():
            try:
                out[name][i] = float(_resolve(msg, tok))
            except _JointNotFound as exc:
                have = ", ".join(repr(n) for n in exc.names) if exc.names else "no joints (empty or no name list)"
                raise NiasaError(
                    f"{scan.path}: topic {ch.topic}: joint {tok[0].name!r} not found in the message at log time "
                    f"{times[i]} ns, which names {have}; pass one of them with --joint, or drop --joint to read by index"
                ) from exc
            except (KeyError, IndexError, AttributeError, TypeError, ValueError) as exc:
                field = want.texts.get(name, name)
                raise NiasaError(
                    f"{scan.path}: topic {ch.topic}: field {field!r} is missing or not a number in the "
                    f"message at log time {times[i]} ns ({type(exc).__name__}: {exc}); check --*-field"
                ) from exc
    return _Decoded(times, out, ends, False)


def _fast_joint_state(buf: bytes, buf_np: np.ndarray, offsets: np.ndarray, lengths: np.ndarray, want: _Want) -> dict[str, np.ndarray] | None:
    """Gather float64 fields from identically laid out CDR JointStates; None if not applicable."""
    length = int(lengths[0])
    if np.any(lengths != length):
        return None
    o0 = int(offsets[0]) + _MSG_HEAD
    try:
        tpl = _cdr.decode_joint_state(buf[o0 : int(offsets[0]) + 9 + length])
    except _cdr.CdrError:
        return None
    cols: dict[str, int] = {}
    for name, tok in want.fields.items():
        if isinstance(tok[0], _Joint):  # every message has the template's name list (checked below)
            if tok[0].name not in tpl.name:
                return None  # the exact path raises a precise error
            field, k = tok[1], tpl.name.index(tok[0].name)
        elif len(tok) == 2 and tok[0] in _cdr.ARRAY_FIELDS and isinstance(tok[1], int):
            field, k = tok
        else:
            return None
        offs = tpl.offsets[field]
        if k >= len(offs):
            return None  # the exact path raises a precise error
        cols[name] = _MSG_HEAD + offs[k]
    data = _gather(buf_np, offsets, 9 + length)[:, _MSG_HEAD:]  # (n, length - 22): a view if evenly spaced
    if data.shape[1] % 4:
        return None  # not a CDR JointState layout (every field ends on 4 bytes)
    dtype = "<f8" if tpl.little_endian else ">f8"
    out = {name: np.ascontiguousarray(data[:, c - _MSG_HEAD : c - _MSG_HEAD + 8]).view(dtype)[:, 0].astype(np.float64) for name, c in cols.items()}
    # every byte except the numbers (stamp, float64 values) must equal the template's: then all
    # messages share its layout (sequence lengths, strings, padding). Opcode, length and channel
    # were checked by the caller; sequence and times are numeric. Compared as 4-byte words: the
    # numbers are 4-byte aligned in CDR, and the words that hold none are the ones compared.
    other = np.ones(data.shape[1] // 4, bool)
    for o in [tpl.stamp_offset] + [o for f in _cdr.ARRAY_FIELDS for o in tpl.offsets[f]]:
        if o % 4:
            return None
        other[o // 4 : o // 4 + 2] = False
    words = data.view(np.uint32)[:, other]
    if not np.array_equal(words, np.broadcast_to(words[0], words.shape)):
        return None
    return out


# ----------------------------------------------------------------------------------------------
# the scan


def _walk_chunk(buf: bytes, scan: _Scan, where: str) -> dict[int, list[int]]:
    """Walk every record of a decompressed chunk; parse schemas/channels; message offsets by channel."""
    pos, n = 0, len(buf)
    out: dict[int, list[int]] = {}
    while pos < n:
        if pos + 9 > n:
            raise _Corrupt(f"record header cut at byte {pos} of {where}")
        op, length = struct.unpack_from("<BQ", buf, pos)
        if op not in (_SCHEMA, _CHANNEL, _MESSAGE) and op < 0x80:
            raise _Corrupt(f"record at byte {pos} of {where} has opcode {op:#04x}; a chunk holds schemas, channels and messages only")
        end = pos + 9 + length
        if end > n:
            raise _Corrupt(f"record at byte {pos} of {where} claims {length} bytes, past the chunk end")
        body = memoryview(buf)[pos + 9 : end]
        if op == _MESSAGE:
            (cid,) = struct.unpack_from("<H", body, 0)
            out.setdefault(cid, []).append(pos)
        elif op == _SCHEMA:
            _parse_schema(body, scan)
        elif op == _CHANNEL:
            _parse_channel(body, scan)
        pos = end
    return out


def _process_chunk(scan: _Scan, chunk_off: int, body: memoryview, index: dict[int, np.ndarray] | None, validate_crc: bool) -> None:
    start_t, end_t, usize, crc = struct.unpack_from("<QQQI", body, 0)
    compression, p = _str(body, 28)
    (rlen,) = struct.unpack_from("<Q", body, p)
    p += 8
    where = f"the chunk at byte offset {chunk_off} (log time {start_t / 1e9:.6f}..{end_t / 1e9:.6f} s)"
    if p + rlen > len(body):
        raise _Corrupt(f"{where} declares {rlen} bytes of records, more than the record holds")
    bound = chunk_bound(rlen) if scan.max_chunk_bytes is None else scan.max_chunk_bytes
    if usize > bound and compression != "":  # uncompressed records are in the file: nothing to allocate
        how = (f"the larger of {CHUNK_FLOOR_BYTES >> 20} MiB and {CHUNK_MAX_RATIO} x its compressed size"
               if scan.max_chunk_bytes is None else "max_chunk_bytes")
        raise NiasaError(
            f"{scan.path}: refused {where}: it declares {usize} bytes uncompressed from {rlen} compressed "
            f"({usize / max(rlen, 1):.0f}:1), more than the bound of {bound} bytes ({how}); the file is damaged "
            f"or hostile; if it is a genuine log, raise the bound with --max-chunk-mb {-(-usize // (1 << 20))} (max_chunk_bytes=)"
        )
    scan.inflated += usize if compression != "" else 0
    total = chunk_bound(scan.size)
    if scan.max_chunk_bytes is None and scan.inflated > total:  # many chunks, each under the floor
        raise NiasaError(
            f"{scan.path}: refused {where}: the chunks up to it declare {scan.inflated} bytes uncompressed in a "
            f"{scan.size}-byte file, more than the bound of {total} bytes (the larger of {CHUNK_FLOOR_BYTES >> 20} MiB "
            f"and {CHUNK_MAX_RATIO} x the file size); the file is damaged or hostile; if it is a genuine log, pass "
            f"--max-chunk-mb (max_chunk_bytes=) to bound each chunk instead"
        )
    try:
        buf = _decompress(compression, body[p : p + rlen], usize)
    except NiasaError:
        raise
    except _Corrupt as exc:
        raise _Corrupt(f"{where} {exc}") from exc
    except Exception as exc:
        raise _Corrupt(f"{where} does not decompress ({compression}: {exc})") from exc
    if validate_crc and crc != 0 and zlib.crc32(buf) != crc:
        raise _Corrupt(f"{where} fails its CRC check (stored {crc:#010x}, computed {zlib.crc32(buf):#010x})")
    buf_np = np.frombuffer(buf, dtype=np.uint8)

    results = None
    if index is not None:
        results = _decode_indexed(scan, buf, buf_np, index, where)
    if results is None:  # no (trustworthy) message index: walk every record
        offsets = {cid: np.asarray(v, dtype=np.int64) for cid, v in _walk_chunk(buf, scan, where).items()}
        results = []
        for cid, offs in offsets.items():
            ch = scan.channels.get(cid)
            if ch is None:
                raise _Corrupt(f"{where} has messages on channel {cid}, which no Channel record defines")
            want = scan.wants.get(ch.topic)
            results.append((ch, len(offs), None if want is None else _decode_channel(scan, ch, want, buf, buf_np, offs, where)))
    for ch, count, dec in results:
        scan.counts[ch.topic] = scan.counts.get(ch.topic, 0) + count
        if dec is not None:
            want = scan.wants[ch.topic]
            want.times.append(dec.times)
            for name, vals in dec.values.items():
                want.values.setdefault(name, []).append(vals)
            if dec.fast:
                scan.fast_messages += count
            else:
                scan.exact_messages += count
    scan.chunks += 1


def _decode_indexed(scan: _Scan, buf: bytes, buf_np: np.ndarray, index: dict[int, np.ndarray], where: str):
    """Decode a chunk using its message index; None when the index cannot be trusted.

    The index is trusted only if, once every indexed message is accounted for, the bytes left over
    hold no message record (they hold the chunk's schema and channel records).
    """
    offsets = {cid: np.sort(arr[:, 1].astype(np.int64)) for cid, arr in index.items() if arr.size}
    if not offsets:
        return None
    first = min(int(o[0]) for o in offsets.values())
    last = max(int(o[-1]) for o in offsets.values())
    if first < 0 or last + _MSG_HEAD > len(buf):
        raise _Corrupt(f"message index of {where} points past the chunk end")
    if _walk_chunk(buf[:first], scan, where):  # schemas and channels usually open the chunk
        return None
    if any(cid not in scan.channels for cid in offsets):
        return None  # a channel defined later in the chunk: the walk handles the order
    results, ends, starts = [], [], []
    for cid, offs in offsets.items():
        ch = scan.channels[cid]
        want = scan.wants.get(ch.topic)
        if want is not None:
            dec = _decode_channel(scan, ch, want, buf, buf_np, offs, where)
            ends.append(dec.ends)
        else:
            dec = None
            ends.append(_message_ends(buf_np, offs))
        starts.append(offs)
        results.append((ch, len(offs), dec))
    # byte ranges not covered by indexed messages: other records, or messages the index misses
    allo = np.concatenate(starts)
    order = np.argsort(allo, kind="stable")
    allo, alle = allo[order], np.concatenate(ends)[order]
    gap_starts = alle
    gap_stops = np.concatenate([allo[1:], [len(buf)]])
    if np.any(gap_stops < gap_starts):
        raise _Corrupt(f"overlapping messages in {where}")
    for a in np.flatnonzero(gap_stops > gap_starts):
        if _walk_chunk(buf[int(gap_starts[a]) : int(gap_stops[a])], scan, where):
            return None  # a message the index does not list: do not trust the index
    return results


def _footer_offset(view: memoryview, size: int) -> int | None:
    """Where the Footer record starts if the file ends ``Footer`` + closing magic (finished), else None."""
    foot = size - len(MAGIC) - _FOOTER_LEN
    if foot >= 8 and bytes(view[size - len(MAGIC) :]) == MAGIC and struct.unpack_from("<BQ", view, foot) == (_FOOTER, 20):
        return foot
    return None


class _DataCrc:
    """The data section's CRC (DataEnd's ``data_section_crc``: bytes 0 up to the DataEnd record).

    For a finished file the footer says where the summary starts, hence where DataEnd is: the CRC
    is then computed in a thread while the chunks are decoded (``zlib.crc32`` releases the GIL),
    so checking it costs no wall time when a second core is free. Otherwise it is computed when
    DataEnd is reached.
    """

    def __init__(self, view: memoryview, size: int):
        self.view, self.at, self.value, self.thread = view, None, None, None
        foot = _footer_offset(view, size)
        if foot is None:
            return
        (summary_start,) = struct.unpack_from("<Q", view, foot + 9)
        de = summary_start - 13
        if 8 <= de and summary_start <= foot and struct.unpack_from("<BQI", view, de)[:2] == (_DATA_END, 4):
            if struct.unpack_from("<I", view, de + 9)[0]:
                import threading

                self.at = de
                self.thread = threading.Thread(target=self._run, daemon=True)
                self.thread.start()

    def _run(self) -> None:
        self.value = zlib.crc32(self.view[: self.at])

    def join(self) -> None:
        if self.thread is not None:
            self.thread.join()
            self.thread = None

    def result(self, data_end: int) -> int:
        """CRC32 of bytes ``0..data_end``."""
        self.join()
        if self.at == data_end and self.value is not None:
            return self.value
        return zlib.crc32(self.view[:data_end])


def _scan(path: str, wants: dict[str, _Want], validate_crcs: bool = True, max_chunk_bytes: int | None = None) -> _Scan:
    """Read the file's records in order, stop at the data end or where the file is cut; then check
    the data-section CRC and what follows DataEnd (summary, footer, closing magic)."""
    try:
        size = os.path.getsize(path)
    except OSError as exc:
        raise NiasaError(f"{path}: cannot read the log ({exc.strerror or exc})") from exc
    if os.path.isdir(path):
        raise NiasaError(f"{path}: is a folder; expected an MCAP stage log file")
    if size == 0:
        raise NiasaError(f"{path}: file is empty (0 bytes); expected an MCAP stage log")
    with open(path, "rb") as f:
        head = f.read(8)
        if head != MAGIC[: len(head)]:
            raise NiasaError(f"{path}: not an MCAP file (starts with {head[:8]!r}, expected the MCAP magic {MAGIC!r})")
        if len(head) < 8:
            raise NiasaError(f"{path}: truncated log: only {size} bytes, no complete record; 0 samples recovered")
        mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    scan = _Scan(path=path, size=size, channels={}, schemas={}, metadata={}, counts={}, wants=wants, max_chunk_bytes=max_chunk_bytes)
    end_at: tuple[int, bool] | None = None  # (byte where the summary section starts, DataEnd seen)
    top_messages: dict[int, list[tuple[int, bytes]]] = {}
    pending: tuple[int, memoryview] | None = None
    pending_index: dict[int, np.ndarray] = {}
    view = memoryview(mm)
    data_crc = _DataCrc(view, size) if validate_crcs else None

    def flush() -> None:
        nonlocal pending, pending_index
        if pending is not None:
            off, body = pending
            try:
                _process_chunk(scan, off, body, pending_index if pending_index else None, validate_crcs)
            except _Corrupt as exc:
                raise NiasaError(f"{path}: corrupted log: {exc}; the file is damaged, re-copy or re-record it") from exc
            except (struct.error, ValueError, IndexError) as exc:
                if isinstance(exc, NiasaError):
                    raise
                raise NiasaError(f"{path}: corrupted log: the chunk at byte offset {off} is malformed ({exc})") from exc
        pending, pending_index = None, {}

    try:
        pos = 8
        while True:
            if pos + 9 > size:
                scan.truncated_at = pos
                break
            op, length = struct.unpack_from("<BQ", view, pos)
            end = pos + 9 + length
            if end > size:
                scan.truncated_at = pos
                break
            if op == 0 or (0x10 <= op < 0x80):
                flush()
                raise NiasaError(
                    f"{path}: corrupted log: invalid record opcode {op:#04x} at byte offset {pos}; the file is damaged"
                )
            body = view[pos + 9 : end]
            try:
                if op == _MSG_INDEX and pending is not None:
                    (cid,) = struct.unpack_from("<H", body, 0)
                    (n,) = struct.unpack_from("<I", body, 2)
                    if 6 + n > len(body) or n % 16:
                        raise struct.error("bad message index length")
                    pending_index[cid] = np.frombuffer(body, dtype="<u8", count=n // 8, offset=6).reshape(-1, 2)
                else:
                    flush()
                    if op == _CHUNK:
                        pending = (pos, body)
                    elif op == _SCHEMA:
                        _parse_schema(body, scan)
                    elif op == _CHANNEL:
                        _parse_channel(body, scan)
                    elif op == _METADATA:
                        name, p = _str(body, 0)
                        scan.metadata[name], _ = _map(body, p)
                    elif op == _MESSAGE:
                        cid, _seq, lt = struct.unpack_from("<HIQ", body, 0)
                        top_messages.setdefault(cid, []).append((lt, bytes(body[22:])))
                    elif op == _DATA_END:
                        scan.complete = True
                        (stored,) = struct.unpack_from("<I", body, 0)
                        computed = data_crc.result(pos) if data_crc is not None and stored else stored
                        if computed != stored:
                            raise NiasaError(
                                f"{path}: corrupted log: the data section (bytes 0..{pos}) fails the CRC stored in "
                                f"its DataEnd record (stored {stored:#010x}, computed {computed:#010x}); "
                                "the file is damaged, re-copy or re-record it"
                            )
                        end_at = (end, True)
                        break
                    elif op == _FOOTER:
                        scan.complete = True
                        end_at = (pos, False)
                        break
            except (struct.error, _Corrupt) as exc:
                raise NiasaError(f"{path}: corrupted log: record {op:#04x} at byte offset {pos} is malformed ({exc})") from exc
            pos = end
        if scan.truncated_at is not None and pending is not None:
            # the chunk is complete but its message index may be cut: walk it instead
            pending_index = {}
        flush()
        for cid, msgs in top_messages.items():
            _decode_top_level(scan, cid, msgs)
        if end_at is not None:
            _check_end(scan, view, *end_at)
    finally:
        if data_crc is not None:
            data_crc.join()
        del view, data_crc
        try:
            mm.close()
        except BufferError:  # arrays viewing the map still alive: the GC closes it
            pass
    return scan


def _and(items: list[str]) -> str:
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def _check_end(scan: _Scan, view: memoryview, start: int, data_end: bool) -> None:
    """Check what follows the data section (it starts at byte ``start``): summary, footer, magic.

    The data section is complete (DataEnd was read), so nothing here stops the log from loading: a
    missing part sets ``scan.unfinished`` and a warning ``"unfinished log: ..."``; a part that is
    there but inconsistent (summary CRC, footer offsets, closing magic) a warning ``"damaged log
    end: ..."``. A finished file ends ``Footer`` + magic, with the summary records (if any) tiling
    the bytes between DataEnd and the footer.
    """
    size = scan.size
    warn = scan.warnings
    if not data_end:
        warn.append(f"damaged log end: no DataEnd record before the footer at byte {start}")
    foot = _footer_offset(view, size)
    finished = foot is not None and foot >= start

    # walk the summary records: to the footer of a finished file, else to where the file stops
    stop = foot if finished else size
    pos, records, problem, cut = start, 0, None, False
    while pos < stop:
        if pos + 9 > stop:
            if view[pos] == _FOOTER and not finished:
                break  # the footer's own header is cut
            problem, cut = f"a record header is cut at byte {pos}", True
            break
        op, length = struct.unpack_from("<BQ", view, pos)
        if op == _FOOTER and not finished:
            break
        if op not in _SUMMARY_OPS and op < 0x80:
            problem = f"record {op:#04x} at byte {pos} does not belong in a summary section"
            break
        if pos + 9 + length > stop:
            problem, cut = f"the record {op:#04x} at byte {pos} claims {length} bytes, past byte {stop}", True
            break
        pos += 9 + length
        records += 1

    def unfinished(missing: list[str], what: str) -> None:
        scan.unfinished = {"missing": missing, "file_size": size, "summary_start": start, "summary_records": records}
        warn.append(f"unfinished log: {what} ({_and(missing)} missing); the data section is complete and was read")

    if finished and (problem is not None or pos != foot):
        warn.append(f"damaged log end: the summary section (bytes {start}..{foot}) is malformed: {problem or 'its records do not end at the footer'}")
        return
    if not finished:
        if problem is not None and not cut:
            warn.append(f"damaged log end: {problem}")
            return
        if cut:  # a summary record runs past the end of the file
            return unfinished(["summary section", "footer", "closing magic"], f"the file is cut inside the summary section, at byte {size}")
        if pos >= size:
            if records == 0:
                return unfinished(["summary section", "footer", "closing magic"], f"the file ends right after DataEnd, at byte {size}")
            return unfinished(["footer", "closing magic"], f"the file ends after {records} summary records, at byte {size}")
        # a footer record at pos, but the file does not end footer + magic
        after = pos + _FOOTER_LEN
        if after > size:
            return unfinished(["footer", "closing magic"], f"the file is cut inside the footer (which starts at byte {pos}), at byte {size}")
        tail = bytes(view[after : after + len(MAGIC)])
        if len(tail) < len(MAGIC) and MAGIC.startswith(tail):
            return unfinished(["closing magic"], f"the file is cut {'inside' if tail else 'before'} the closing magic, at byte {size}")
        if tail != MAGIC:
            warn.append(f"damaged log end: the closing magic after the footer at byte {pos} is {tail!r}, expected {MAGIC!r}")
        else:
            warn.append(f"damaged log end: {size - after - len(MAGIC)} bytes after the closing magic (byte {after + len(MAGIC)})")
        foot = pos

    summary_start, offsets_start, crc = struct.unpack_from("<QQI", view, foot + 9)
    if summary_start and foot == start:
        return unfinished(["summary section"], f"the footer points at a summary section at byte {summary_start}, but there is none")
    if summary_start and summary_start != start:
        warn.append(f"damaged log end: the footer points at a summary section at byte {summary_start}, but it starts at byte {start}")
    elif offsets_start and not start <= offsets_start <= foot:
        warn.append(f"damaged log end: the footer points at summary offsets at byte {offsets_start}, outside the summary section ({start}..{foot})")
    elif summary_start and crc and zlib.crc32(view[summary_start : foot + 9 + 16]) != crc:
        warn.append(f"damaged log end: the summary section (bytes {start}..{foot}) fails its CRC (stored {crc:#010x})")


def _decode_top_level(scan: _Scan, cid: int, msgs: list[tuple[int, bytes]]) -> None:
    """Unchunked messages: pack them as a pseudo-chunk and decode them the same way."""
    ch = scan.channels.get(cid)
    if ch is None:
        raise NiasaError(f"{scan.path}: corrupted log: messages on channel {cid}, which no Channel record defines")
    scan.counts[ch.topic] = scan.counts.get(ch.topic, 0) + len(msgs)
    want = scan.wants.get(ch.topic)
    if want is None:
        return
    parts, offs, pos = [], [], 0
    for lt, data in msgs:
        rec = struct.pack("<BQHIQQ", _MESSAGE, 22 + len(data), cid, 0, lt, lt) + data
        parts.append(rec)
        offs.append(pos)
        pos += len(rec)
    buf = b"".join(parts)
    dec = _decode_channel(scan, ch, want, buf, np.frombuffer(buf, np.uint8), np.asarray(offs, np.int64), "the unchunked messages")
    want.times.append(dec.times)
    for name, vals in dec.values.items():
        want.values.setdefault(name, []).append(vals)


# ----------------------------------------------------------------------------------------------
# public API: reading


def add_mapping_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options that map a log's topics and fields onto position, force and command.

    Shared by ``niasa inspect`` and ``niasa identify``; read them back with :func:`mapping_from_args`.
    """
    def finite(text: str, positive: bool) -> float:
        try:
            v = float(text)
        except ValueError:
            v = math.nan
        if not math.isfinite(v) or (v <= 0 if positive else v == 0):
            raise argparse.ArgumentTypeError(f"expected a {'positive' if positive else 'finite non-zero'} number, got {text!r}")
        return v

    def positive(text: str) -> float:
        return finite(text, True)

    def nonzero(text: str) -> float:
        return finite(text, False)

    g = parser.add_argument_group("log mapping (for logs that do not follow the stage convention)")
    g.add_argument("--position-topic", default=DEFAULT_POSITION_TOPIC, help="topic with the encoder position (default %(default)s)")
    g.add_argument("--position-field", default="position[0]", help="field path of the position [m] (default %(default)s)")
    g.add_argument("--force-topic", default=DEFAULT_FORCE_TOPIC, help="topic with the motor force (default %(default)s)")
    g.add_argument("--force-field", default="effort[0]", help="field path of the force (default %(default)s)")
    g.add_argument("--command-topic", default=DEFAULT_COMMAND_TOPIC, help="topic with the commanded position; 'none' to ignore (default %(default)s)")
    g.add_argument("--command-field", default="position[0]", help="field path of the commanded position [m] (default %(default)s)")
    g.add_argument("--force-per-unit", type=nonzero, default=1.0, help="newtons per logged force unit, e.g. N/A for a log of motor current (default 1)")
    g.add_argument("--joint", default=None, metavar="NAME",
                   help="read the joint named NAME (JointState name list) instead of element [0] of the position/effort arrays")
    g.add_argument("--allow-truncated", action="store_true", help="accept the complete chunks of a truncated (unfinished) log")
    g.add_argument("--max-chunk-mb", type=positive, default=None, metavar="MB",
                   help=f"largest uncompressed chunk to accept [MiB] (default: the larger of {CHUNK_FLOOR_BYTES >> 20} MiB and {CHUNK_MAX_RATIO}x the chunk's compressed size)")
    g.add_argument("--max-gap-factor", type=positive, default=1.5, help="a time step longer than this many sample periods is a gap (default %(default)s)")


def mapping_from_args(args: argparse.Namespace) -> dict:
    """The keyword arguments of :func:`load_log` given by :func:`add_mapping_arguments`'s options."""
    cmd = args.command_topic
    return {
        "position_topic": args.position_topic,
        "position_field": args.position_field,
        "force_topic": args.force_topic,
        "force_field": args.force_field,
        "command_topic": None if cmd is None or cmd.lower() in ("", "none") else cmd,
        "command_field": args.command_field,
        "force_per_unit": args.force_per_unit,
        "allow_truncated": args.allow_truncated,
        "max_gap_factor": args.max_gap_factor,
        "joint": args.joint,
        "max_chunk_bytes": None if args.max_chunk_mb is None else int(args.max_chunk_mb * (1 << 20)),
    }


def topic_counts(path: str | os.PathLike[str], *, max_chunk_bytes: int | None = None) -> dict[str, dict]:
    """Topics of a log with their message counts, encodings and schema names (no decoding)."""
    scan = _scan(os.fspath(path), {}, max_chunk_bytes=max_chunk_bytes)
    return {
        ch.topic: {"messages": scan.counts.get(ch.topic, 0), "message_encoding": ch.message_encoding, "schema": ch.schema_name, "schema_encoding": ch.schema_encoding}
        for ch in sorted(scan.channels.values(), key=lambda c: c.topic)
    }


def load_log(
    path: str | os.PathLike[str],
    *,
    position_topic: str = DEFAULT_POSITION_TOPIC,
    position_field: str = "position[0]",
    force_topic: str = DEFAULT_FORCE_TOPIC,
    force_field: str = "effort[0]",
    command_topic: str | None = DEFAULT_COMMAND_TOPIC,
    command_field: str = "position[0]",
    force_per_unit: float = 1.0,
    allow_truncated: bool = False,
    max_gap_factor: float = 1.5,
    joint: str | None = None,
    max_chunk_bytes: int | None = None,
) -> StageLog:
    """Read an MCAP stage log into arrays, validating it.

    Args:
        path: the ``.mcap`` file.
        position_topic, position_field: where the encoder position [m] is (field path such as
            ``position[0]`` or ``data.x``).
        force_topic, force_field: where the motor force is; multiplied by ``force_per_unit``
            [N per logged unit] (e.g. the force constant for a log of current).
        command_topic, command_field: where the commanded position [m] is. None skips commands; the
            default topic may be absent (``command`` is then None), an explicitly named one may not.
            Commands are matched to state samples by timestamp and held between commands.
        allow_truncated: accept a truncated file's complete chunks (``recovered`` set). A file whose
            data section is complete but whose summary/footer is missing loads without it, with
            ``unfinished`` and ``warnings`` set.
        max_gap_factor: a time step longer than this many nominal periods is a gap.
        joint: read the element of ``position``/``velocity``/``effort`` whose ``name`` entry is
            ``joint`` (ROS JointState, foxglove.JointStates, JSON) instead of the field paths'
            index; the paths are then written ``position`` or ``position[0]``.
        max_chunk_bytes: largest uncompressed chunk [bytes] to decompress; None: the larger of
            ``CHUNK_FLOOR_BYTES`` and ``CHUNK_MAX_RATIO`` x the chunk's compressed size, and all
            chunks together at most the larger of ``CHUNK_FLOOR_BYTES`` and ``CHUNK_MAX_RATIO`` x
            the file size. A chunk over the bound is refused before anything is allocated.

    Returns:
        a :class:`StageLog`.

    Raises:
        NiasaError: not an MCAP file, empty, truncated (unless ``allow_truncated``), corrupted
            (CRC), missing topic or field, undecodable schema, NaN/inf values, timestamps repeating
            or going backwards, or topics on different clocks. Gaps are not errors.
    """
    path = os.fspath(path)
    if not (max_gap_factor > 1.0):
        raise NiasaError(f"max_gap_factor must be > 1 (got {max_gap_factor})")
    wants: dict[str, _Want] = {}
    spec = [("position", position_topic, position_field), ("force", force_topic, force_field)]
    if command_topic:
        spec.append(("command", command_topic, command_field))
    field_text = {}
    for name, topic, field in spec:
        w = wants.setdefault(topic, _Want(topic, {}))
        w.fields[name] = joint_path(parse_field_path(field), joint, field)
        w.texts[name] = field
        field_text[name] = (topic, field)
    if max_chunk_bytes is not None and not max_chunk_bytes > 0:
        raise NiasaError(f"max_chunk_bytes (--max-chunk-mb) must be > 0 (got {max_chunk_bytes})")
    scan = _scan(path, wants, max_chunk_bytes=max_chunk_bytes)

    def missing(topic: str) -> NiasaError:
        have = ", ".join(f"{t} ({c} messages)" for t, c in sorted(scan.counts.items())) or "none"
        if not scan.complete:
            return NiasaError(
                f"{path}: truncated or unfinished log (cut at byte {scan.truncated_at} of {scan.size}): "
                f"0 samples of topic {topic} recovered from {scan.chunks} complete chunk(s); topics seen: {have}"
            )
        return NiasaError(f"{path}: topic {topic} not found; topics in the file: {have}; choose one with --position-topic/--force-topic/--command-topic")

    arrays: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for name, topic, field in spec:
        want = wants[topic]
        if topic not in scan.counts or not want.times:
            if name == "command" and command_topic == DEFAULT_COMMAND_TOPIC and topic not in scan.counts:
                continue
            raise missing(topic)
        t_ns = np.concatenate(want.times)
        arrays[name] = (t_ns, np.concatenate(want.values[name]))

    t_ns, position = arrays["position"]
    if not scan.complete and len(t_ns) > 1:
        # the lost part may hold the other topics' last messages: keep only the samples that every
        # topic covers, so that no command is held past its end and no force is missing
        tol_end = 0.1 * float(np.median(np.diff(t_ns)))
        t_end = min(int(a[0][-1]) for a in arrays.values() if a[0].size) + tol_end
        keep = t_ns <= t_end
        for name, topic, _ in spec:
            if topic == position_topic and name in arrays:
                arrays[name] = (arrays[name][0][keep], arrays[name][1][keep])
        t_ns, position = arrays["position"]
        if not t_ns.size:
            raise missing(position_topic)
    t0_ns = int(t_ns[0])
    if not scan.complete and not allow_truncated:
        raise NiasaError(
            f"{path}: truncated or unfinished log (cut at byte {scan.truncated_at} of {scan.size}): "
            f"{len(t_ns)} samples recovered from {scan.chunks} complete chunk(s), "
            f"t = 0..{(int(t_ns[-1]) - t0_ns) / 1e9:.6f} s; pass --allow-truncated (allow_truncated=True) to use them"
        )
    _validate.check_increasing(path, position_topic, t_ns)
    if len(t_ns) < 2:
        raise NiasaError(f"{path}: topic {position_topic} has {len(t_ns)} sample(s); at least 2 are needed")
    period = _validate.sample_period_ns(t_ns)
    tol = max(int(0.1 * period), 0)

    ft_ns, force = arrays["force"]
    if force_topic != position_topic:
        _validate.check_increasing(path, force_topic, ft_ns)
        ri, fi = _validate.match_times(path, position_topic, t_ns, force_topic, ft_ns, tol, max_gap_factor * period)
        keep = np.zeros(len(t_ns), bool)
        keep[ri] = True
        f_full = np.empty(len(t_ns))
        f_full[ri] = force[fi]
        # samples without a force become gaps (nothing is interpolated)
        t_ns, position, force = t_ns[keep], position[keep], f_full[keep]
        if "command" in arrays and command_topic == position_topic:
            arrays["command"] = (arrays["command"][0][keep], arrays["command"][1][keep])
        t0_ns = int(t_ns[0])
    force = force * float(force_per_unit)

    command = None
    if "command" in arrays:
        ct_ns, cvals = arrays["command"]
        if command_topic != position_topic:
            _validate.check_increasing(path, command_topic, ct_ns)
            ri, ci = _validate.match_times(path, position_topic, t_ns, command_topic, ct_ns, tol, max_gap_factor * period)
            if ri.size == 0 or ri[0] != 0:
                first = (int(ct_ns[0]) - t0_ns) / 1e9 if ct_ns.size else float("nan")
                raise NiasaError(
                    f"{path}: topic {command_topic} starts at t = {first:.6f} s, after the first state sample; "
                    "the command before it is unknown: trim the log or pass --command-topic none"
                )
            # zero-order hold: each state sample takes the latest command at or before it
            hold = np.zeros(len(t_ns), np.int64)
            hold[ri] = ci
            np.maximum.accumulate(hold, out=hold)
            command = cvals[hold]
        else:
            command = cvals

    for name, vals in (("position", position), ("force", force), ("command", command)):
        if vals is not None:
            topic, field = field_text[name]
            _validate.check_finite(path, topic, field, vals, t_ns, t0_ns)

    gaps, segments = _validate.find_gaps(t_ns, period, max_gap_factor, t0_ns)
    t = (t_ns - t0_ns) / 1e9
    recovered, unfinished, notes = None, scan.unfinished, list(scan.warnings)
    if not scan.complete:
        recovered = {
            "samples": int(len(t_ns)), "t_start_s": 0.0, "t_end_s": float(t[-1]),
            "complete_chunks": scan.chunks, "truncated_at_byte": scan.truncated_at, "file_size": scan.size,
        }
        missing = ["data section end", "DataEnd", "summary section", "footer", "closing magic"]
        unfinished = {"missing": missing, "file_size": scan.size}
        notes.append(
            f"unfinished log: the file ends inside the data section, at byte {scan.size} (complete records up to byte "
            f"{scan.truncated_at}; {_and(missing)} missing); {len(t_ns)} samples recovered from {scan.chunks} complete "
            f"chunk(s), t = 0..{float(t[-1]):.6f} s"
        )
    return StageLog(
        path=path, t=t, t0_ns=t0_ns, position=np.ascontiguousarray(position, np.float64),
        force=np.ascontiguousarray(force, np.float64),
        command=None if command is None else np.ascontiguousarray(command, np.float64),
        metadata=scan.metadata, segments=segments, gaps=gaps, sample_rate_hz=1e9 / period, recovered=recovered,
        unfinished=unfinished, warnings=tuple(notes),
    )


# ----------------------------------------------------------------------------------------------
# public API: writing


def _ns(t: np.ndarray, t0_ns: int) -> np.ndarray:
    return int(t0_ns) + np.rint(np.asarray(t, np.float64) * 1e9).astype(np.int64)


def _protobuf_schema() -> bytes:
    """The FileDescriptorSet of Foxglove's published ``foxglove.JointStates`` (built with descriptor_pb2).

    Field for field Foxglove's ``schemas/proto/foxglove/JointState.proto`` and ``JointStates.proto``
    (foxglove-sdk, added in #939, 2026-03; package ``foxglove-schemas-protobuf`` 0.4.0): ``JointState``
    {``string name = 1``, ``optional double position = 2``, ``velocity = 3``, ``acceleration = 4``,
    ``effort = 5``}, ``JointStates`` {``google.protobuf.Timestamp timestamp = 1``, ``repeated
    JointState joints = 2``}, in two files as Foxglove lays them out. ``docs/mcap.md`` says more.
    """
    try:
        from google.protobuf import descriptor_pb2, timestamp_pb2
    except ImportError as exc:
        raise NiasaError("writing protobuf logs needs the 'protobuf' package (pip install protobuf)") from exc
    F = descriptor_pb2.FieldDescriptorProto
    js_file = descriptor_pb2.FileDescriptorProto(name="foxglove/JointState.proto", package="foxglove", syntax="proto3")
    js = js_file.message_type.add(name="JointState")
    js.field.add(name="name", number=1, type=F.TYPE_STRING, label=F.LABEL_OPTIONAL)
    for i, fname in enumerate(("position", "velocity", "acceleration", "effort")):
        js.field.add(name=fname, number=i + 2, type=F.TYPE_DOUBLE, label=F.LABEL_OPTIONAL, oneof_index=i, proto3_optional=True)
        js.oneof_decl.add(name="_" + fname)  # proto3 ``optional``: a synthetic oneof per field
    jss_file = descriptor_pb2.FileDescriptorProto(name="foxglove/JointStates.proto", package="foxglove", syntax="proto3")
    jss_file.dependency.extend(["foxglove/JointState.proto", "google/protobuf/timestamp.proto"])
    jss = jss_file.message_type.add(name="JointStates")
    jss.field.add(name="timestamp", number=1, type=F.TYPE_MESSAGE, type_name=".google.protobuf.Timestamp", label=F.LABEL_OPTIONAL)
    jss.field.add(name="joints", number=2, type=F.TYPE_MESSAGE, type_name=".foxglove.JointState", label=F.LABEL_REPEATED)
    fds = descriptor_pb2.FileDescriptorSet()
    timestamp_pb2.DESCRIPTOR.CopyToProto(fds.file.add())
    fds.file.append(js_file)
    fds.file.append(jss_file)
    return fds.SerializeToString()


def _protobuf_encoder(schema: bytes, joint: str) -> Callable[[int, int, float | None, float | None], bytes]:
    from google.protobuf import descriptor_pb2, descriptor_pool
    from google.protobuf.message_factory import GetMessageClass

    pool = descriptor_pool.DescriptorPool()
    for fd in descriptor_pb2.FileDescriptorSet.FromString(schema).file:
        pool.Add(fd)
    cls = GetMessageClass(pool.FindMessageTypeByName("foxglove.JointStates"))

    def enc(sec: int, nsec: int, position: float | None, effort: float | None) -> bytes:
        m = cls()
        m.timestamp.seconds, m.timestamp.nanos = sec, nsec
        j = m.joints.add(name=joint)
        if position is not None:
            j.position = position
        if effort is not None:
            j.effort = effort
        return m.SerializeToString()

    return enc


_JSON_SCHEMA = json.dumps(
    {
        "title": "sensor_msgs/msg/JointState",
        "type": "object",
        "properties": {
            "header": {"type": "object", "properties": {"stamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nanosec": {"type": "integer"}}}, "frame_id": {"type": "string"}}},
            "name": {"type": "array", "items": {"type": "string"}},
            "position": {"type": "array", "items": {"type": "number"}},
            "velocity": {"type": "array", "items": {"type": "number"}},
            "effort": {"type": "array", "items": {"type": "number"}},
        },
    }
).encode()


def write_log(
    path: str | os.PathLike[str],
    t: np.ndarray,
    position: np.ndarray,
    force: np.ndarray,
    command: np.ndarray | None = None,
    *,
    metadata: dict[str, dict[str, str]] | None = None,
    chunk_size: int = 1 << 20,
    t0_ns: int = 0,
    encoding: str = "ros2",
    compression: str = "zstd",
    position_topic: str = DEFAULT_POSITION_TOPIC,
    command_topic: str = DEFAULT_COMMAND_TOPIC,
    joint: str | None = None,
) -> None:
    """Write a stage log in the convention: one message per sample on each topic.

    Args:
        path: output ``.mcap``; written to a temporary file beside it and renamed at the end.
        t: sample times [s] (any origin), float64, strictly increasing; log time = ``t0_ns`` +
            round(t * 1e9) ns, also used as publish_time and header stamp.
        position: encoder position [m]; force: motor force [N]; command: commanded position [m] or None.
        metadata: MCAP Metadata records, e.g. ``{"stage": {...}, "truth": {...}}`` (string values).
        chunk_size: uncompressed chunk size [bytes].
        t0_ns: absolute time of ``t = 0`` [ns].
        encoding: ``"ros2"`` (CDR ``sensor_msgs/msg/JointState``), ``"protobuf"``
            (``foxglove.JointStates``) or ``"json"`` (JointState fields as JSON).
        compression: ``"zstd"``, ``"lz4"`` or ``"none"``.
        joint: the joint's name in every message (``name`` of the JointState); None: the metadata's
            ``stage.joint``, else ``"x"``.

    The DataEnd record carries the data section's CRC, and every chunk its own.
    """
    from mcap.writer import CompressionType, Writer

    t = np.asarray(t, np.float64)
    n = len(t)
    position = np.asarray(position, np.float64)
    force = np.asarray(force, np.float64)
    if position.shape != (n,) or force.shape != (n,) or (command is not None and np.shape(command) != (n,)):
        raise NiasaError(f"write_log: t, position, force (and command) must be 1-D of the same length (t has {n})")
    if command is not None:
        command = np.asarray(command, np.float64)
    comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}.get(compression)
    if comp is None:
        raise NiasaError(f"write_log: compression {compression!r}; expected zstd, lz4 or none")
    t_ns = _ns(t, t0_ns)
    if n > 1 and np.any(np.diff(t_ns) <= 0):
        raise NiasaError("write_log: sample times must strictly increase (after rounding to nanoseconds)")
    sec, nsec = _cdr.stamps_from_ns(t_ns)
    meta_joint = (metadata or {}).get("stage", {}).get("joint")
    if joint is not None and meta_joint is not None and str(meta_joint) != joint:
        raise NiasaError(f"write_log: joint {joint!r} contradicts the metadata's stage.joint {meta_joint!r}; give one of them")
    joint = joint if joint is not None else str(meta_joint) if meta_joint is not None else "x"

    if encoding == "ros2":
        s_blob, s_size = _cdr.encode_joint_states_batch(t_ns, position, force, name=(joint,))
        c_blob, c_size = _cdr.encode_joint_states_batch(t_ns, command, None, name=(joint,)) if command is not None else (b"", 0)
        schema = ("sensor_msgs/msg/JointState", "ros2msg", _cdr.JOINT_STATE_MSGDEF.encode(), "cdr", "ros2")
        state_msg = lambda i: s_blob[i * s_size : (i + 1) * s_size]  # noqa: E731
        cmd_msg = lambda i: c_blob[i * c_size : (i + 1) * c_size]  # noqa: E731
    elif encoding == "protobuf":
        data = _protobuf_schema()
        enc = _protobuf_encoder(data, joint)
        schema = ("foxglove.JointStates", "protobuf", data, "protobuf", "")
        pl, fl, sl, nl = position.tolist(), force.tolist(), sec.tolist(), nsec.tolist()
        cl = command.tolist() if command is not None else None
        state_msg = lambda i: enc(sl[i], nl[i], pl[i], fl[i])  # noqa: E731
        cmd_msg = lambda i: enc(sl[i], nl[i], cl[i], None)  # noqa: E731
    elif encoding == "json":
        schema = ("sensor_msgs/msg/JointState", "jsonschema", _JSON_SCHEMA, "json", "")
        pl, fl, sl, nl = position.tolist(), force.tolist(), sec.tolist(), nsec.tolist()
        cl = command.tolist() if command is not None else None

        def js(i: int, p: float, e: list) -> bytes:
            return json.dumps({"header": {"stamp": {"sec": sl[i], "nanosec": nl[i]}, "frame_id": ""}, "name": [joint], "position": [p], "velocity": [], "effort": e}).encode()

        state_msg = lambda i: js(i, pl[i], [fl[i]])  # noqa: E731
        cmd_msg = lambda i: js(i, cl[i], [])  # noqa: E731
    else:
        raise NiasaError(f"write_log: encoding {encoding!r}; expected ros2, protobuf or json")

    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        w = Writer(f, chunk_size=chunk_size, compression=comp, enable_data_crcs=True)
        w.start(profile=schema[4], library="niasa-jax")
        sid = w.register_schema(schema[0], schema[1], schema[2])
        s_ch = w.register_channel(position_topic, schema[3], sid)
        c_ch = w.register_channel(command_topic, schema[3], sid) if command is not None else None
        tl = t_ns.tolist()
        add = w.add_message
        for i in range(n):
            add(s_ch, tl[i], state_msg(i), tl[i], i)
            if c_ch is not None:
                add(c_ch, tl[i], cmd_msg(i), tl[i], i)
        for name, rec in (metadata or {}).items():
            w.add_metadata(name, {str(k): str(v) for k, v in rec.items()})
        w.finish()


# ----------------------------------------------------------------------------------------------
# summaries (used by ``niasa inspect``)


def encoder_quantum(position: np.ndarray, metadata: dict[str, dict[str, str]] | None = None) -> float:
    """Encoder resolution [m]: metadata ``stage.encoder_resolution_m`` if given, else the smallest
    step between distinct logged positions (0.0 if the position never changes)."""
    meta = (metadata or {}).get("stage", {})
    for key in ("encoder_resolution_m", "encoder_resolution"):
        try:
            q = float(meta[key])
        except (KeyError, ValueError):
            continue
        if q > 0:
            return q
    steps = np.diff(np.unique(position))
    steps = steps[steps > 0]
    return float(steps.min()) if steps.size else 0.0


FORCE_TIMINGS = ("zoh", "sampled")


def force_timing_of(metadata: dict[str, dict[str, str]] | None, override: str | None = None) -> str:
    """How the logged force relates to what the plant got: ``override`` if given, else metadata
    ``stage.force_timing``, else ``"zoh"`` (held from its stamp to the next sample, what a digital
    servo does; ``"sampled"``: an instantaneous measurement, e.g. a force sensor).

    Raises:
        NiasaError: an unknown value (naming where it came from).
    """
    if override is not None:
        value, where = override, "--force-timing"
    else:
        value, where = (metadata or {}).get("stage", {}).get("force_timing", "zoh"), "metadata stage.force_timing"
    value = str(value).strip().lower()
    if value not in FORCE_TIMINGS:
        raise NiasaError(f"{where}: unknown force timing {value!r}; expected one of {', '.join(FORCE_TIMINGS)}")
    return value


def count_reversals(position: np.ndarray, hysteresis: float) -> tuple[int, np.ndarray]:
    """Direction changes of ``position`` [m] through a play operator of half-width ``hysteresis`` [m].

    A reversal is counted when the position has moved more than ``hysteresis`` back from the last
    extreme, so encoder quantisation (a count back and forth) does not chatter. Returns the count
    and the indices where each reversal was confirmed.
    """
    x = np.asarray(position, np.float64)
    if x.size < 2:
        return 0, np.zeros(0, np.int64)
    # only samples that moved more than the hysteresis from a running anchor can matter
    out: list[int] = []
    direction = 0
    extreme = x[0]
    h = float(hysteresis)
    for i, v in enumerate(x.tolist()):
        if direction >= 0 and v > extreme:
            extreme = v
            if direction == 0 and v - x[0] > h:
                direction = 1
        elif direction <= 0 and v < extreme:
            extreme = v
            if direction == 0 and x[0] - v > h:
                direction = -1
        if direction == 1 and extreme - v > h:
            out.append(i)
            direction, extreme = -1, v
        elif direction == -1 and v - extreme > h:
            out.append(i)
            direction, extreme = 1, v
    return len(out), np.asarray(out, np.int64)


def summarize(log: StageLog, *, hysteresis_counts: float = 3.0) -> dict:
    """A JSON-ready summary: samples, duration [s], rate [Hz], gaps, segments, ranges, reversals."""
    q = encoder_quantum(log.position, log.metadata)
    n_rev, _ = count_reversals(log.position, hysteresis_counts * q)

    def rng(a: np.ndarray | None) -> dict | None:
        return None if a is None else {"min": float(a.min()), "max": float(a.max()), "mean": float(a.mean())}

    return {
        "path": log.path,
        "samples": int(log.t.size),
        "duration_s": float(log.t[-1]),
        "t0_ns": log.t0_ns,
        "sample_rate_hz": log.sample_rate_hz,
        "gaps": [dict(g) for g in log.gaps],
        "missing_samples": int(sum(g["missing_samples"] for g in log.gaps)),
        "segments": [list(s) for s in log.segments],
        "position_m": rng(log.position),
        "force_N": rng(log.force),
        "command_m": rng(log.command),
        "encoder_quantum_m": q,
        "reversal_hysteresis_m": hysteresis_counts * q,
        "reversals": n_rev,
        "metadata": log.metadata,
        "force_timing": (log.metadata or {}).get("stage", {}).get("force_timing"),
        "recovered": log.recovered,
        "unfinished": log.unfinished,
        "warnings": list(log.warnings),
    }
