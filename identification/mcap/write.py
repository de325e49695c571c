"""Writing a stage log in the convention (:func:`write_log`): CDR ``sensor_msgs/msg/JointState``,
protobuf ``foxglove.JointStates`` or JSON, through the ``mcap`` package's writer, to a temporary
file renamed at the end."""

from __future__ import annotations

import json
import os
from collections.abc import Callable

import numpy as np

from niasa_jax.errors import NiasaError
from niasa_jax.io_utils import atomic_path

from . import cdr
from .stage_log import DEFAULT_COMMAND_TOPIC, DEFAULT_POSITION_TOPIC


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
    sec, nsec = cdr.stamps_from_ns(t_ns)
    meta_joint = (metadata or {}).get("stage", {}).get("joint")
    if joint is not None and meta_joint is not None and str(meta_joint) != joint:
        raise NiasaError(f"write_log: joint {joint!r} contradicts the metadata's stage.joint {meta_joint!r}; give one of them")
    joint = joint if joint is not None else str(meta_joint) if meta_joint is not None else "x"

    if encoding == "ros2":
        s_blob, s_size = cdr.encode_joint_states_batch(t_ns, position, force, name=(joint,))
        c_blob, c_size = cdr.encode_joint_states_batch(t_ns, command, None, name=(joint,)) if command is not None else (b"", 0)
        schema = ("sensor_msgs/msg/JointState", "ros2msg", cdr.JOINT_STATE_MSGDEF.encode(), "cdr", "ros2")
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
