"""One pass over a file's top-level records: chunks handed to :mod:`.decode` with their message
indexes, unchunked messages, metadata; stop at the data end or where the file is cut; then the
data-section CRC (DataEnd's, computed in a thread while the chunks decode) and what follows DataEnd
(summary, footer, closing magic), which tells a finished file from an unfinished or damaged one."""

from __future__ import annotations

import mmap
import os
import struct
import zlib

import numpy as np

from niasa_jax.errors import NiasaError

from .decode import CHUNK_FLOOR_BYTES, CHUNK_MAX_RATIO, decode_top_level, process_chunk
from .records import (CHANNEL, CHUNK, DATA_END, FOOTER, FOOTER_LEN, MAGIC, MESSAGE, METADATA, MSG_INDEX, SCHEMA, SUMMARY_OPS,
                      Corrupt, Scan, Want, footer_offset, parse_channel, parse_schema, read_map, read_str)

STATISTICS = 0x0B
#: the smallest Message record [bytes]: opcode, length, channel id, sequence, log and publish times
MESSAGE_MIN_BYTES = 1 + 8 + 2 + 4 + 8 + 8
#: bytes of the file read before their pages are handed back (:class:`_Release`)
RELEASE_BYTES = 8 << 20


class _Release:
    """Hands the file's pages back once read (``madvise(MADV_DONTNEED)`` on the read-only map, up to
    a byte offset): a mapped file's pages count in the process's resident memory while mapped (a
    10,000,000-sample log is ~560 MB), and the chunks are read once, in order.  The pages stay in
    the kernel's page cache: a later read of them (the CRC thread, the summary) faults them back in."""

    def __init__(self, mm: mmap.mmap):
        self.mm, self.done = mm, 0
        self.ok = hasattr(mm, "madvise") and hasattr(mmap, "MADV_DONTNEED")

    def upto(self, offset: int) -> None:
        end = offset - offset % mmap.PAGESIZE
        if self.ok and end - self.done >= RELEASE_BYTES:
            try:
                self.mm.madvise(mmap.MADV_DONTNEED, self.done, end - self.done)
            except (OSError, ValueError):  # pragma: no cover - memory only: the read is the same without it
                self.ok = False
                return
            self.done = end


def expected_counts(view: memoryview, size: int) -> dict[str, int]:
    """Messages per topic that a finished file's summary states (its Statistics record, the topics
    from its Channel records); empty where there is none or it cannot be read.  Only a size hint
    for the arrays a log is read into: the counts are not trusted (the chunks are what is read)."""
    foot = footer_offset(view, size)
    if foot is None:
        return {}
    try:
        (start,) = struct.unpack_from("<Q", view, foot + 9)
        if not 8 <= start <= foot:
            return {}
        topics: dict[int, str] = {}
        by_channel: dict[int, int] = {}
        pos = start
        while pos + 9 <= foot:
            op, length = struct.unpack_from("<BQ", view, pos)
            body = view[pos + 9 : pos + 9 + length]
            if pos + 9 + length > foot:
                return {}
            if op == CHANNEL:
                (cid,) = struct.unpack_from("<H", body, 0)
                topics[cid] = read_str(body, 4)[0]
            elif op == STATISTICS:
                (m,) = struct.unpack_from("<I", body, 42)
                for k in range(m // 10):
                    cid, count = struct.unpack_from("<HQ", body, 46 + 10 * k)
                    by_channel[cid] = count
            pos += 9 + length
    except (struct.error, Corrupt):
        return {}
    out: dict[str, int] = {}
    for cid, count in by_channel.items():
        if cid in topics:
            out[topics[cid]] = out.get(topics[cid], 0) + int(count)
    return out


class _DataCrc:
    """The data section's CRC (DataEnd's ``data_section_crc``: bytes 0 up to the DataEnd record).

    For a finished file the footer says where the summary starts, hence where DataEnd is: the CRC
    is then computed in a thread while the chunks are decoded (``zlib.crc32`` releases the GIL),
    so checking it costs no wall time when a second core is free. Otherwise it is computed when
    DataEnd is reached.
    """

    def __init__(self, view: memoryview, size: int, mm: mmap.mmap | None = None):
        self.view, self.at, self.value, self.thread, self.mm = view, None, None, None, mm
        foot = footer_offset(view, size)
        if foot is None:
            return
        (summary_start,) = struct.unpack_from("<Q", view, foot + 9)
        de = summary_start - 13
        if 8 <= de and summary_start <= foot and struct.unpack_from("<BQI", view, de)[:2] == (DATA_END, 4):
            if struct.unpack_from("<I", view, de + 9)[0]:
                import threading

                self.at = de
                self.thread = threading.Thread(target=self._run, daemon=True)
                self.thread.start()

    def _run(self) -> None:
        # block by block, each block's pages handed back after it (memory: the whole file would be
        # resident at once otherwise); the same CRC
        crc, mm = 0, self.mm
        release = mm is not None and hasattr(mmap, "MADV_DONTNEED")
        for a in range(0, self.at, RELEASE_BYTES):
            b = min(a + RELEASE_BYTES, self.at)
            crc = zlib.crc32(self.view[a:b], crc)
            if release and b - b % mmap.PAGESIZE > a:
                try:
                    mm.madvise(mmap.MADV_DONTNEED, a, b - b % mmap.PAGESIZE - a)
                except (OSError, ValueError):  # pragma: no cover
                    release = False
        self.value = crc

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


def scan_file(path: str, wants: dict[str, Want], validate_crcs: bool = True, max_chunk_bytes: int | None = None) -> Scan:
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
    scan = Scan(path=path, size=size, channels={}, schemas={}, metadata={}, counts={}, wants=wants, max_chunk_bytes=max_chunk_bytes)
    end_at: tuple[int, bool] | None = None  # (byte where the summary section starts, DataEnd seen)
    top_messages: dict[int, list[tuple[int, bytes]]] = {}
    pending: tuple[int, memoryview] | None = None
    pending_index: dict[int, np.ndarray] = {}
    view = memoryview(mm)
    expected = expected_counts(view, size)
    # a size hint only, and the summary is not trusted: at most the messages the decompressed bytes the
    # reader allows at all could hold (a Message record is at least MESSAGE_MIN_BYTES), so a corrupted
    # count cannot ask for an allocation beyond what the chunks could fill
    most = max(CHUNK_FLOOR_BYTES, CHUNK_MAX_RATIO * size) // MESSAGE_MIN_BYTES
    for topic, want in wants.items():
        want.expected = min(expected.get(topic, 0), most)
    data_crc = _DataCrc(view, size, mm) if validate_crcs else None
    release = _Release(mm)

    def flush() -> None:
        nonlocal pending, pending_index
        if pending is not None:
            off, body = pending
            try:
                process_chunk(scan, off, body, pending_index if pending_index else None, validate_crcs)
            except Corrupt as exc:
                raise NiasaError(f"{path}: corrupted log: {exc}; the file is damaged, re-copy or re-record it") from exc
            except (struct.error, ValueError, IndexError) as exc:
                if isinstance(exc, NiasaError):
                    raise
                raise NiasaError(f"{path}: corrupted log: the chunk at byte offset {off} is malformed ({exc})") from exc
            release.upto(pos)  # the chunk and its message indexes are behind the record now read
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
                if op == MSG_INDEX and pending is not None:
                    (cid,) = struct.unpack_from("<H", body, 0)
                    (n,) = struct.unpack_from("<I", body, 2)
                    if 6 + n > len(body) or n % 16:
                        raise struct.error("bad message index length")
                    pending_index[cid] = np.frombuffer(body, dtype="<u8", count=n // 8, offset=6).reshape(-1, 2)
                else:
                    flush()
                    if op == CHUNK:
                        pending = (pos, body)
                    elif op == SCHEMA:
                        parse_schema(body, scan)
                    elif op == CHANNEL:
                        parse_channel(body, scan)
                    elif op == METADATA:
                        name, p = read_str(body, 0)
                        scan.metadata[name], _ = read_map(body, p)
                    elif op == MESSAGE:
                        cid, _seq, lt = struct.unpack_from("<HIQ", body, 0)
                        top_messages.setdefault(cid, []).append((lt, bytes(body[22:])))
                    elif op == DATA_END:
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
                    elif op == FOOTER:
                        scan.complete = True
                        end_at = (pos, False)
                        break
            except (struct.error, Corrupt) as exc:
                raise NiasaError(f"{path}: corrupted log: record {op:#04x} at byte offset {pos} is malformed ({exc})") from exc
            pos = end
        if scan.truncated_at is not None and pending is not None:
            # the chunk is complete but its message index may be cut: walk it instead
            pending_index = {}
        flush()
        for cid, msgs in top_messages.items():
            decode_top_level(scan, cid, msgs)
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


def join_and(items: list[str]) -> str:
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def _check_end(scan: Scan, view: memoryview, start: int, data_end: bool) -> None:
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
    foot = footer_offset(view, size)
    finished = foot is not None and foot >= start

    # walk the summary records: to the footer of a finished file, else to where the file stops
    stop = foot if finished else size
    pos, records, problem, cut = start, 0, None, False
    while pos < stop:
        if pos + 9 > stop:
            if view[pos] == FOOTER and not finished:
                break  # the footer's own header is cut
            problem, cut = f"a record header is cut at byte {pos}", True
            break
        op, length = struct.unpack_from("<BQ", view, pos)
        if op == FOOTER and not finished:
            break
        if op not in SUMMARY_OPS and op < 0x80:
            problem = f"record {op:#04x} at byte {pos} does not belong in a summary section"
            break
        if pos + 9 + length > stop:
            problem, cut = f"the record {op:#04x} at byte {pos} claims {length} bytes, past byte {stop}", True
            break
        pos += 9 + length
        records += 1

    def unfinished(missing: list[str], what: str) -> None:
        scan.unfinished = {"missing": missing, "file_size": size, "summary_start": start, "summary_records": records}
        warn.append(f"unfinished log: {what} ({join_and(missing)} missing); the data section is complete and was read")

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
        after = pos + FOOTER_LEN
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
