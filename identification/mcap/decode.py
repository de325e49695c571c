"""Chunk decoding: the bound on a chunk's uncompressed size, decompression (zstd, lz4, none) that
never produces more than it declares, the records of a decompressed chunk (through its message index
when it can be trusted), and its messages decoded per channel: the JointState fast path
(:mod:`.joint_state`) or exactly, message by message (CDR, ros2msg, protobuf, JSON)."""

from __future__ import annotations

import json
import struct
import zlib
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from niasa_jax.errors import NiasaError

from . import cdr
from .fields import JointNotFound, resolve
from .joint_state import fast_joint_state
from .records import (CHANNEL, MESSAGE, MSG_HEAD, SCHEMA, Channel, Corrupt, Scan, Want, gather_rows, message_ends,
                      parse_channel, parse_schema, read_str)

#: Bound on a chunk's uncompressed size (see :func:`chunk_bound`), checked before decompressing.
CHUNK_FLOOR_BYTES = 64 << 20
CHUNK_MAX_RATIO = 100


def _decompress(compression: str, data, size: int) -> bytes:
    """Decompress one chunk's records into exactly ``size`` bytes, never producing more.

    Both decoders stream with a maximum output size: zstd's one-shot ``decompress`` would allocate
    whatever the frame header claims (4 GiB from a 131 KB file), whatever ``max_output_size`` says.
    Concatenated frames are read as one stream. Raises :class:`Corrupt` when the data decompress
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
        raise Corrupt(f"decompresses to more than the {size} bytes it declares")
    if len(out) != size:
        raise Corrupt(f"decompresses to {len(out)} bytes, expected {size}")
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


def _message_decoder(ch: Channel, path: str) -> Callable[[bytes], Any]:
    """An exact per-message decoder for ``ch``: bytes -> object addressable by field paths."""
    enc, senc = ch.message_encoding, ch.schema_encoding
    if enc == "cdr" and ch.schema_name in (cdr.JOINT_STATE, "sensor_msgs/JointState"):
        return lambda data: cdr.decode_joint_state(data).as_dict()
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


def _translate(ch: Channel, tokens: tuple[str | int, ...]) -> tuple[str | int, ...]:
    """``foxglove.JointStates`` stores joints as ``joints[i].position``: map ``position[i]`` there."""
    if ch.schema_name == "foxglove.JointStates" and len(tokens) == 2 and tokens[0] in cdr.ARRAY_FIELDS and isinstance(tokens[1], int):
        return ("joints", tokens[1], tokens[0])
    return tokens


class _Decoded(NamedTuple):
    times: np.ndarray  # log_time [ns], int64
    values: dict[str, np.ndarray]  # field name -> float64
    ends: np.ndarray  # end offset of each message record in the chunk
    fast: bool


def decode_channel(scan: Scan, ch: Channel, want: Want, buf: bytes, buf_np: np.ndarray, offsets: np.ndarray, where: str) -> _Decoded:
    """Decode the messages of ``ch`` at ``offsets`` (sorted, non-empty) of one decompressed chunk."""
    n = len(offsets)
    if int(offsets[-1]) + MSG_HEAD > len(buf):
        raise Corrupt(f"message index points past the end of {where}")
    head = gather_rows(buf_np, offsets, MSG_HEAD)
    lengths = np.ascontiguousarray(head[:, 1:9]).view("<u8")[:, 0]
    chans = np.ascontiguousarray(head[:, 9:11]).view("<u2")[:, 0]
    if np.any(head[:, 0] != MESSAGE) or np.any(chans != ch.id):
        raise Corrupt(f"message index of {where} does not point at messages of channel {ch.id}")
    if np.any(offsets + 9 + lengths.astype(np.int64) > len(buf)) or np.any(lengths < 22):
        raise Corrupt(f"a message in {where} runs past the end of the chunk")
    times = np.ascontiguousarray(head[:, 15:23]).view("<u8")[:, 0].astype(np.int64)
    ends = offsets + 9 + lengths.astype(np.int64)

    fast = None
    if ch.message_encoding == "cdr" and ch.schema_name in (cdr.JOINT_STATE, "sensor_msgs/JointState"):
        fast = fast_joint_state(buf, buf_np, offsets, lengths, want)
    if fast is not None:
        return _Decoded(times, fast, ends, True)

    # exact per-message fallback
    decode = _message_decoder(ch, scan.path)
    out = {name: np.empty(n, np.float64) for name in want.fields}
    paths = {name: _translate(ch, tok) for name, tok in want.fields.items()}
    for i in range(n):
        o = int(offsets[i]) + MSG_HEAD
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
                out[name][i] = float(resolve(msg, tok))
            except JointNotFound as exc:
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


def _walk_chunk(buf: bytes, scan: Scan, where: str) -> dict[int, list[int]]:
    """Walk every record of a decompressed chunk; parse schemas/channels; message offsets by channel."""
    pos, n = 0, len(buf)
    out: dict[int, list[int]] = {}
    while pos < n:
        if pos + 9 > n:
            raise Corrupt(f"record header cut at byte {pos} of {where}")
        op, length = struct.unpack_from("<BQ", buf, pos)
        if op not in (SCHEMA, CHANNEL, MESSAGE) and op < 0x80:
            raise Corrupt(f"record at byte {pos} of {where} has opcode {op:#04x}; a chunk holds schemas, channels and messages only")
        end = pos + 9 + length
        if end > n:
            raise Corrupt(f"record at byte {pos} of {where} claims {length} bytes, past the chunk end")
        body = memoryview(buf)[pos + 9 : end]
        if op == MESSAGE:
            (cid,) = struct.unpack_from("<H", body, 0)
            out.setdefault(cid, []).append(pos)
        elif op == SCHEMA:
            parse_schema(body, scan)
        elif op == CHANNEL:
            parse_channel(body, scan)
        pos = end
    return out


def process_chunk(scan: Scan, chunk_off: int, body: memoryview, index: dict[int, np.ndarray] | None, validate_crc: bool) -> None:
    start_t, end_t, usize, crc = struct.unpack_from("<QQQI", body, 0)
    compression, p = read_str(body, 28)
    (rlen,) = struct.unpack_from("<Q", body, p)
    p += 8
    where = f"the chunk at byte offset {chunk_off} (log time {start_t / 1e9:.6f}..{end_t / 1e9:.6f} s)"
    if p + rlen > len(body):
        raise Corrupt(f"{where} declares {rlen} bytes of records, more than the record holds")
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
    except Corrupt as exc:
        raise Corrupt(f"{where} {exc}") from exc
    except Exception as exc:
        raise Corrupt(f"{where} does not decompress ({compression}: {exc})") from exc
    if validate_crc and crc != 0 and zlib.crc32(buf) != crc:
        raise Corrupt(f"{where} fails its CRC check (stored {crc:#010x}, computed {zlib.crc32(buf):#010x})")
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
                raise Corrupt(f"{where} has messages on channel {cid}, which no Channel record defines")
            want = scan.wants.get(ch.topic)
            results.append((ch, len(offs), None if want is None else decode_channel(scan, ch, want, buf, buf_np, offs, where)))
    for ch, count, dec in results:
        scan.counts[ch.topic] = scan.counts.get(ch.topic, 0) + count
        if dec is not None:
            scan.wants[ch.topic].put(dec.times, dec.values)
            if dec.fast:
                scan.fast_messages += count
            else:
                scan.exact_messages += count
    scan.chunks += 1


def _decode_indexed(scan: Scan, buf: bytes, buf_np: np.ndarray, index: dict[int, np.ndarray], where: str):
    """Decode a chunk using its message index; None when the index cannot be trusted.

    The index is trusted only if, once every indexed message is accounted for, the bytes left over
    hold no message record (they hold the chunk's schema and channel records).
    """
    offsets = {cid: np.sort(arr[:, 1].astype(np.int64)) for cid, arr in index.items() if arr.size}
    if not offsets:
        return None
    first = min(int(o[0]) for o in offsets.values())
    last = max(int(o[-1]) for o in offsets.values())
    if first < 0 or last + MSG_HEAD > len(buf):
        raise Corrupt(f"message index of {where} points past the chunk end")
    if _walk_chunk(buf[:first], scan, where):  # schemas and channels usually open the chunk
        return None
    if any(cid not in scan.channels for cid in offsets):
        return None  # a channel defined later in the chunk: the walk handles the order
    results, ends, starts = [], [], []
    for cid, offs in offsets.items():
        ch = scan.channels[cid]
        want = scan.wants.get(ch.topic)
        if want is not None:
            dec = decode_channel(scan, ch, want, buf, buf_np, offs, where)
            ends.append(dec.ends)
        else:
            dec = None
            ends.append(message_ends(buf_np, offs))
        starts.append(offs)
        results.append((ch, len(offs), dec))
    # byte ranges not covered by indexed messages: other records, or messages the index misses
    allo = np.concatenate(starts)
    order = np.argsort(allo, kind="stable")
    allo, alle = allo[order], np.concatenate(ends)[order]
    gap_starts = alle
    gap_stops = np.concatenate([allo[1:], [len(buf)]])
    if np.any(gap_stops < gap_starts):
        raise Corrupt(f"overlapping messages in {where}")
    for a in np.flatnonzero(gap_stops > gap_starts):
        if _walk_chunk(buf[int(gap_starts[a]) : int(gap_stops[a])], scan, where):
            return None  # a message the index does not list: do not trust the index
    return results


def decode_top_level(scan: Scan, cid: int, msgs: list[tuple[int, bytes]]) -> None:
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
        rec = struct.pack("<BQHIQQ", MESSAGE, 22 + len(data), cid, 0, lt, lt) + data
        parts.append(rec)
        offs.append(pos)
        pos += len(rec)
    buf = b"".join(parts)
    dec = decode_channel(scan, ch, want, buf, np.frombuffer(buf, np.uint8), np.asarray(offs, np.int64), "the unchunked messages")
    want.put(dec.times, dec.values)
