"""Friction identification from MCAP stage logs."""

from .logs import StageLog as StageLog, load_log as load_log, write_log as write_log

__all__ = ["StageLog", "load_log", "write_log"]
