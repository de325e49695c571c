"""Friction identification from MCAP stage logs."""

from .logs import StageLog as StageLog
from .logs import load_log as load_log
from .logs import write_log as write_log

__all__ = ["StageLog", "load_log", "write_log"]
