"""MCAP records (the MCAP specification's opcodes and layouts): strings and maps inside a record,
Schema and Channel records, the rows of message records in a chunk, the footer; and the state of
one scan of a file (channels, schemas, metadata, what to extract and what was extracted)."""

from __future__ import annotations

import dataclasses
import struct

import numpy as np

from .. import store

MAGIC = b"\x89MCAP0\r\n"

# opcodes (MCAP spec)
HEADER, FOOTER, SCHEMA, CHANNEL, MESSAGE, CHUNK, MSG_INDEX = 1, 2, 3, 4, 5, 6, 7
METADATA, DATA_END = 0x0C, 0x0F
MSG_HEAD = 31  # opcode 1 + length 8 + channel 2 + sequence 4 + log_time 8 + publish_time 8
FOOTER_LEN = 9 + 20  # opcode, length, summary_start u64, summary_offset_start u64, summary_crc u32
SUMMARY_OPS = frozenset((SCHEMA, CHANNEL, 0x08, 0x0A, 0x0B, 0x0D, 0x0E))  # + private ops >= 0x80


class Corrupt(Exception):
    """Internal: a structural error inside a record (message says where)."""


def read_str(buf, pos: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", buf, pos)
    pos += 4
    if pos + n > len(buf):
        raise Corrupt(f"string of {n} bytes runs past the record")
    return bytes(buf[pos : pos + n]).decode("utf-8", errors="replace"), pos + n


def read_map(buf, pos: int) -> tuple[dict[str, str], int]:
    (n,) = struct.unpack_from("<I", buf, pos)
    pos += 4
    end = pos + n
    out: dict[str, str] = {}
    while pos < end:
        k, pos = read_str(buf, pos)
        v, pos = read_str(buf, pos)
        out[k] = v
    return out, end


@dataclasses.dataclass
class Channel:
    id: int
    topic: str
    message_encoding: str
    schema_id: int
    schema_name: str = ""
    schema_encoding: str = ""
    schema_data: bytes = b""


class Column:
    """One array filled chunk by chunk in place: allocated once for the count a file's summary
    states (:attr:`Want.expected`), grown by doubling only where the file holds more (no summary:
    an unfinished file, or a wrong count), so a log is read without per-chunk lists and the copy
    that joining them makes."""

    def __init__(self, dtype, capacity: int = 0):
        # a long log's columns in a disk-backed store (identification.store), not on the heap
        self.a = store.empty(max(int(capacity), 0), dtype)
        self.n = 0

    def put(self, x: np.ndarray) -> None:
        m = self.n + len(x)
        if m > self.a.size:
            grown = np.empty(max(m, 2 * self.a.size, 1 << 12), self.a.dtype)
            grown[: self.n] = self.a[: self.n]
            self.a = grown
        self.a[self.n : m] = x
        self.n = m
        store.release()

    def __len__(self) -> int:
        return self.n

    def array(self) -> np.ndarray:
        """The values put so far (the buffer itself, shrunk to them in place where it can be)."""
        if self.a.size != self.n:
            try:
                self.a.resize(self.n, refcheck=False)
            except ValueError:  # pragma: no cover - a view of it exists: keep the buffer, hand out a view
                return self.a[: self.n]
        return self.a


@dataclasses.dataclass
class Want:
    """What to extract from one topic: field name -> parsed path; the extracted log times [ns]
    (``times``) and values (``values``, by field name), each a :class:`Column` allocated for
    ``expected`` messages (the summary's count, 0 when unknown) at the first message."""

    topic: str
    fields: dict[str, tuple[str | int, ...]]
    texts: dict[str, str] = dataclasses.field(default_factory=dict)
    expected: int = 0
    times: Column | None = None
    values: dict[str, Column] = dataclasses.field(default_factory=dict)

    def put(self, times: np.ndarray, values: dict[str, np.ndarray]) -> None:
        """Append one chunk's decoded messages."""
        if self.times is None:
            self.times = Column(np.int64, self.expected)
        self.times.put(times)
        for name, vals in values.items():
            self.values.setdefault(name, Column(np.float64, self.expected)).put(vals)


@dataclasses.dataclass
class Scan:
    path: str
    size: int
    channels: dict[int, Channel]
    schemas: dict[int, tuple[str, str, bytes]]
    metadata: dict[str, dict[str, str]]
    counts: dict[str, int]
    wants: dict[str, Want]
    complete: bool = False
    truncated_at: int | None = None
    chunks: int = 0
    fast_messages: int = 0
    exact_messages: int = 0
    max_chunk_bytes: int | None = None  # None: chunk_bound(compressed size), and chunk_bound(file size) in all
    inflated: int = 0  # uncompressed bytes declared by the compressed chunks so far
    warnings: list[str] = dataclasses.field(default_factory=list)
    unfinished: dict | None = None  # a complete data section whose summary/footer/magic are missing


def parse_schema(body, scan: Scan) -> None:
    (sid,) = struct.unpack_from("<H", body, 0)
    name, p = read_str(body, 2)
    enc, p = read_str(body, p)
    (n,) = struct.unpack_from("<I", body, p)
    scan.schemas[sid] = (name, enc, bytes(body[p + 4 : p + 4 + n]))


def parse_channel(body, scan: Scan) -> None:
    cid, sid = struct.unpack_from("<HH", body, 0)
    topic, p = read_str(body, 4)
    enc, p = read_str(body, p)
    name, senc, sdata = scan.schemas.get(sid, ("", "", b""))
    scan.channels[cid] = Channel(cid, topic, enc, sid, name, senc, sdata)
    scan.counts.setdefault(topic, 0)


def gather_rows(buf_np: np.ndarray, offsets: np.ndarray, width: int) -> np.ndarray:
    """Rows ``buf[offsets[i] : offsets[i] + width]`` as an (n, width) uint8 array (a view if regular)."""
    n = len(offsets)
    if n > 1:
        step = offsets[1] - offsets[0]
        if step >= width and np.all(np.diff(offsets) == step):
            return np.lib.stride_tricks.as_strided(
                buf_np[int(offsets[0]) :], shape=(n, width), strides=(int(step), 1), writeable=False
            )
    return buf_np[offsets[:, None] + np.arange(width)]


def message_ends(buf_np: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """End offset of each message record (offset + 9 + record length)."""
    if not offsets.size:
        return offsets
    lens = np.ascontiguousarray(buf_np[offsets[:, None] + np.arange(1, 9)]).view("<u8")[:, 0].astype(np.int64)
    return offsets + 9 + lens


def footer_offset(view: memoryview, size: int) -> int | None:
    """Where the Footer record starts if the file ends ``Footer`` + closing magic (finished), else None."""
    foot = size - len(MAGIC) - FOOTER_LEN
    if foot >= 8 and bytes(view[size - len(MAGIC) :]) == MAGIC and struct.unpack_from("<BQ", view, foot) == (FOOTER, 20):
        return foot
    return None
