"""Friction identification from MCAP stage logs.

``identify(logs, ...)`` fits the nominal model (σ [N/m], F_C [N], m [kg], b [N·s/m], force offset
[N]) with 95 % intervals, identifiability and model-error checks and returns an
:class:`Identification` (``.parameters``, ``.fit``, ``.nominal``, ``.save(path)``); ``load_log``
reads an MCAP stage log into a :class:`StageLog`, ``write_log`` writes one.

``identify`` and ``Identification`` are imported on first use: they need JAX, while reading and
writing logs (and ``niasa --help``) do not.
"""

from .mcap import StageLog as StageLog
from .mcap import load_log as load_log
from .mcap import write_log as write_log

__all__ = ["Identification", "StageLog", "identify", "load_log", "write_log"]


def __getattr__(name: str):
    if name in ("identify", "Identification"):
        from . import api

        return getattr(api, name)
    raise AttributeError(f"module 'identification' has no attribute {name!r}")
