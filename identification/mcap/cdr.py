"""A small, exact CDR codec for ``sensor_msgs/msg/JointState`` (ROS 2, XCDR1 plain CDR).

Layout rules (OMG CDR as used by ROS 2 / Fast-DDS): a 4-byte encapsulation header
(``00 01 00 00`` little endian, ``00 00 00 00`` big endian), then fields in declaration order; each
primitive is aligned to its own size *relative to the end of the encapsulation header*; a string is
a ``uint32`` length that counts the terminating NUL, then the bytes and the NUL; a sequence is a
``uint32`` count then its elements (each element aligned, so an empty ``float64[]`` adds no padding).

``JointState`` = ``Header header`` (``int32 sec``, ``uint32 nanosec``, ``string frame_id``),
``string[] name``, ``float64[] position``, ``float64[] velocity``, ``float64[] effort``.

Host-side NumPy/struct only; the decoder also returns where each float64 sits so that the loader can
gather the same field from thousands of identically laid out messages at once.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

JOINT_STATE = "sensor_msgs/msg/JointState"

#: The ``ros2msg`` schema text written into logs (dependencies appended as ROS 2 tooling does).
JOINT_STATE_MSGDEF = """\
# Joint states of a positioning stage: position [m], velocity [m/s], effort [N].
std_msgs/Header header
string[] name
float64[] position
float64[] velocity
float64[] effort
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""

ARRAY_FIELDS = ("position", "velocity", "effort")


class CdrError(ValueError):
    """The bytes are not a well-formed CDR ``JointState``."""


class DecodedJointState(NamedTuple):
    """One decoded message plus the byte offsets (from the start of the message) of its numbers.

    ``offsets[field]`` lists the offset of every float64 of ``position``/``velocity``/``effort``;
    ``stamp_offset`` is where ``sec`` (int32) and ``nanosec`` (uint32) start.
    """

    sec: int
    nanosec: int
    frame_id: str
    name: tuple[str, ...]
    position: tuple[float, ...]
    velocity: tuple[float, ...]
    effort: tuple[float, ...]
    little_endian: bool
    stamp_offset: int
    offsets: dict[str, tuple[int, ...]]
    size: int

    def as_dict(self) -> dict:
        """The message as nested dicts/lists, the same shape as ROS 2's JSON rendering."""
        return {
            "header": {"stamp": {"sec": self.sec, "nanosec": self.nanosec}, "frame_id": self.frame_id},
            "name": list(self.name),
            "position": list(self.position),
            "velocity": list(self.velocity),
            "effort": list(self.effort),
        }


def _pad(pos: int, align: int) -> int:
    """Offset ``pos`` (absolute, header included) rounded up to ``align`` relative to byte 4."""
    rel = pos - 4
    return pos + (-rel) % align


def decode_joint_state(data: bytes | memoryview) -> DecodedJointState:
    """Decode one CDR ``JointState`` exactly; raise :class:`CdrError` on malformed bytes."""
    buf = bytes(data)
    n = len(buf)
    if n < 4:
        raise CdrError(f"message is {n} bytes, shorter than the 4-byte CDR encapsulation header")
    kind = buf[1]
    if buf[0] != 0 or kind not in (0, 1):
        raise CdrError(f"unsupported CDR encapsulation {buf[:2].hex()} (expected 0000 or 0001: plain CDR)")
    le = kind == 1
    e = "<" if le else ">"
    pos = 4

    def take(fmt: str, align: int) -> tuple[int, object]:
        nonlocal pos
        pos = _pad(pos, align)
        size = struct.calcsize(fmt)
        if pos + size > n:
            raise CdrError(f"message ends at byte {n} while reading {fmt} at byte {pos}")
        at = pos
        (value,) = struct.unpack_from(e + fmt, buf, pos)
        pos += size
        return at, value

    def string() -> str:
        nonlocal pos
        _, length = take("I", 4)
        if pos + length > n:
            raise CdrError(f"string of {length} bytes at byte {pos} runs past the end ({n} bytes)")
        raw = buf[pos : pos + length]
        pos += length
        if length and raw[-1] != 0:
            raise CdrError(f"string at byte {pos - length} is not NUL-terminated")
        return raw[:-1].decode("utf-8", errors="replace") if length else ""

    stamp_offset, sec = take("i", 4)
    _, nanosec = take("I", 4)
    frame_id = string()
    _, count = take("I", 4)
    if count > n:
        raise CdrError(f"name[] claims {count} strings in a {n}-byte message")
    names = tuple(string() for _ in range(count))
    values: dict[str, tuple[float, ...]] = {}
    offsets: dict[str, tuple[int, ...]] = {}
    for field in ARRAY_FIELDS:
        _, count = take("I", 4)
        if count * 8 > n:
            raise CdrError(f"{field}[] claims {count} float64 values in a {n}-byte message")
        vals, offs = [], []
        for _ in range(count):
            at, v = take("d", 8)
            vals.append(v)
            offs.append(at)
        values[field] = tuple(vals)
        offsets[field] = tuple(offs)
    return DecodedJointState(
        sec=sec, nanosec=nanosec, frame_id=frame_id, name=names,
        position=values["position"], velocity=values["velocity"], effort=values["effort"],
        little_endian=le, stamp_offset=stamp_offset, offsets=offsets, size=pos,
    )


def encode_joint_state(
    sec: int,
    nanosec: int,
    position: Sequence[float] = (),
    velocity: Sequence[float] = (),
    effort: Sequence[float] = (),
    *,
    name: Sequence[str] = (),
    frame_id: str = "",
) -> bytes:
    """Encode one ``JointState`` as little-endian CDR, byte-identical to ``mcap_ros2``'s encoder."""
    out = bytearray(b"\x00\x01\x00\x00")

    def pad(align: int) -> None:
        out.extend(b"\x00" * ((-(len(out) - 4)) % align))

    def string(s: str) -> None:
        raw = s.encode("utf-8") + b"\x00"
        pad(4)
        out.extend(struct.pack("<I", len(raw)))
        out.extend(raw)

    pad(4)
    out.extend(struct.pack("<iI", sec, nanosec))
    string(frame_id)
    pad(4)
    out.extend(struct.pack("<I", len(name)))
    for s in name:
        string(s)
    for arr in (position, velocity, effort):
        pad(4)
        out.extend(struct.pack("<I", len(arr)))
        for v in arr:
            pad(8)
            out.extend(struct.pack("<d", float(v)))
    return bytes(out)


def stamps_from_ns(t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split integer nanosecond times into ROS ``(sec int32, nanosec uint32)`` arrays."""
    t_ns = np.asarray(t_ns, dtype=np.int64)
    sec = np.floor_divide(t_ns, 1_000_000_000)
    if sec.size and (sec.min() < -(2**31) or sec.max() >= 2**31):
        raise ValueError("timestamps do not fit a ROS 2 builtin_interfaces/Time (int32 seconds)")
    return sec.astype(np.int32), (t_ns - sec * 1_000_000_000).astype(np.uint32)


def encode_joint_states_batch(
    t_ns: np.ndarray, position: np.ndarray | None, effort: np.ndarray | None, *, name: Sequence[str] = ()
) -> tuple[bytes, int]:
    """Encode many single-joint ``JointState`` messages at once with NumPy.

    Every message has ``frame_id=""``, ``name[]`` = ``name`` (the joint, e.g. ``("x",)``),
    ``position`` = ``[position[i]]`` (or empty when ``position`` is None), empty ``velocity`` and
    ``effort = [effort[i]]`` (or empty).
    Returns ``(blob, size)``: message ``i`` is ``blob[i*size:(i+1)*size]``, byte-identical to
    :func:`encode_joint_state` (the layout is fixed, so the numbers are patched into a template).
    """
    n = len(t_ns)
    pos_list = [0.0] if position is not None else []
    eff_list = [0.0] if effort is not None else []
    template = encode_joint_state(0, 0, pos_list, (), eff_list, name=name)
    layout = decode_joint_state(template)
    size = len(template)
    rows = np.empty((n, size), dtype=np.uint8)
    rows[:] = np.frombuffer(template, dtype=np.uint8)
    sec, nsec = stamps_from_ns(t_ns)
    so = layout.stamp_offset
    rows[:, so : so + 4] = sec.astype("<i4").view(np.uint8).reshape(n, 4)
    rows[:, so + 4 : so + 8] = nsec.astype("<u4").view(np.uint8).reshape(n, 4)
    for field, values in (("position", position), ("effort", effort)):
        if values is None:
            continue
        off = layout.offsets[field][0]
        rows[:, off : off + 8] = np.ascontiguousarray(values, dtype="<f8").view(np.uint8).reshape(n, 8)
    return rows.tobytes(), size
