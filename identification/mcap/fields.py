"""Field paths (``position[0]``, ``data.effort[1]``, a joint by name) and following them through a
decoded message (dicts and lists from JSON, attributes and sequences from ROS 2 and protobuf)."""

from __future__ import annotations

import re
from typing import Any, NamedTuple

from niasa_jax.errors import NiasaError

from . import cdr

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


class Joint(NamedTuple):
    """Field-path token: ``(Joint(name), "position")`` is the ``position`` of the joint ``name``."""

    name: str


class JointNotFound(LookupError):
    """Internal: the message names other joints (``names``), or none."""

    def __init__(self, names: list[str]):
        super().__init__(names)
        self.names = names


def joint_path(tokens: tuple, joint: str | None, text: str) -> tuple:
    """With ``joint``, read the JointState array fields by joint name instead of by index.

    ``position[0]`` (the default paths' index) and ``position`` become ``(Joint(joint),
    "position")``; another index is refused (it contradicts the name); other paths are unchanged.
    """
    if joint is None or tokens[0] not in cdr.ARRAY_FIELDS or len(tokens) > 2:
        return tokens
    if len(tokens) == 2 and tokens[1] != 0:
        raise NiasaError(
            f"field path {text!r} selects element {tokens[1]} while --joint {joint!r} selects the element by name; "
            f"write {tokens[0]!r} (or drop --joint)"
        )
    return (Joint(joint), tokens[0])


def _get(obj: Any, key: str) -> Any:
    """``obj[key]`` (dict) or ``obj.key`` (decoded object), None if absent."""
    return obj.get(key) if isinstance(obj, dict) else getattr(obj, key, None)


def resolve(obj: Any, tokens: tuple) -> Any:
    """Follow a parsed field path through dicts/lists (JSON) or attributes/sequences (decoded objects).

    A protobuf field with presence (proto3 ``optional``) that is not set counts as missing.
    """
    if isinstance(tokens[0], Joint):
        name = tokens[0].name
        joints = _get(obj, "joints")  # foxglove.JointStates: one message per joint
        if joints is not None:
            names = [_get(j, "name") for j in joints]
            if name in names:
                return resolve(joints[names.index(name)], tokens[1:])
        else:  # ROS JointState: parallel arrays, name[i] names position[i] ...
            names = _get(obj, "name")
            if names is not None and name in list(names):
                return resolve(obj, (tokens[1], list(names).index(name)))
        raise JointNotFound([] if names is None else [str(n) for n in names])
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
