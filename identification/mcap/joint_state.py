"""The fast path for CDR ``sensor_msgs/msg/JointState``: when all messages of a topic in a chunk have the
same length and identical non-numeric bytes, the float64 fields are gathered with NumPy from the
first message's layout (no per-message decoding)."""

from __future__ import annotations

import numpy as np

from . import cdr
from .fields import Joint
from .records import MSG_HEAD, Want, gather_rows


def fast_joint_state(buf: bytes, buf_np: np.ndarray, offsets: np.ndarray, lengths: np.ndarray, want: Want) -> dict[str, np.ndarray] | None:
    """Gather float64 fields from identically laid out CDR JointStates; None if not applicable."""
    length = int(lengths[0])
    if np.any(lengths != length):
        return None
    o0 = int(offsets[0]) + MSG_HEAD
    try:
        tpl = cdr.decode_joint_state(buf[o0 : int(offsets[0]) + 9 + length])
    except cdr.CdrError:
        return None
    cols: dict[str, int] = {}
    for name, tok in want.fields.items():
        if isinstance(tok[0], Joint):  # every message has the template's name list (checked below)
            if tok[0].name not in tpl.name:
                return None  # the exact path raises a precise error
            field, k = tok[1], tpl.name.index(tok[0].name)
        elif len(tok) == 2 and tok[0] in cdr.ARRAY_FIELDS and isinstance(tok[1], int):
            field, k = tok
        else:
            return None
        offs = tpl.offsets[field]
        if k >= len(offs):
            return None  # the exact path raises a precise error
        cols[name] = MSG_HEAD + offs[k]
    data = gather_rows(buf_np, offsets, 9 + length)[:, MSG_HEAD:]  # (n, length - 22): a view if evenly spaced
    if data.shape[1] % 4:
        return None  # not a CDR JointState layout (every field ends on 4 bytes)
    dtype = "<f8" if tpl.little_endian else ">f8"
    out = {name: np.ascontiguousarray(data[:, c - MSG_HEAD : c - MSG_HEAD + 8]).view(dtype)[:, 0].astype(np.float64) for name, c in cols.items()}
    # every byte except the numbers (stamp, float64 values) must equal the template's: then all
    # messages share its layout (sequence lengths, strings, padding). Opcode, length and channel
    # were checked by the caller; sequence and times are numeric. Compared as 4-byte words: the
    # numbers are 4-byte aligned in CDR, and the words that hold none are the ones compared.
    other = np.ones(data.shape[1] // 4, bool)
    for o in [tpl.stamp_offset] + [o for f in cdr.ARRAY_FIELDS for o in tpl.offsets[f]]:
        if o % 4:
            return None
        other[o // 4 : o // 4 + 2] = False
    words = data.view(np.uint32)[:, other]
    if not np.array_equal(words, np.broadcast_to(words[0], words.shape)):
        return None
    return out
