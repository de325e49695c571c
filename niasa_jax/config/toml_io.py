"""Write a configuration dict as TOML (the stdlib reads TOML but does not write it).

Enough TOML for :mod:`niasa_jax.config` files: tables of scalars (floats, ints, bools, strings),
lists of scalars, and inline tables (the distribution specs); ``tomllib`` reads it back to the same
dict (tested).
"""

from __future__ import annotations

import json
import math
from typing import Any


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)  # shortest text that reads back to the same float
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {type(v).__name__} {v!r} as TOML")


def dumps(cfg: dict[str, Any], header: str = "") -> str:
    """TOML text of a two-level config (top-level tables of values); ``header`` lines become comments."""
    lines = [f"# {h}" if h else "#" for h in header.splitlines()]
    for section, table in cfg.items():
        if not isinstance(table, dict):
            raise TypeError(f"top-level key {section!r} must be a table")
        lines += ["", f"[{section}]"]
        lines += [f"{k} = {_value(v)}" for k, v in table.items()]
    return "\n".join(lines).lstrip("\n") + "\n"
