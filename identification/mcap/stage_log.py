"""The stage-log convention (``docs/mcap.md``): the default topics, and the arrays a log is read into.

Topic ``/stage/joint_states`` carries one ROS 2 ``sensor_msgs/msg/JointState`` per servo sample
(``position[0]`` encoder position [m], ``effort[0]`` motor force [N], ``name[0]`` the joint); topic
``/stage/joint_commands`` the commanded position (``position[0]``, [m]); ``log_time`` =
``publish_time`` = ``header.stamp`` = sample time.
"""

from __future__ import annotations

import dataclasses

import numpy as np

DEFAULT_POSITION_TOPIC = "/stage/joint_states"
DEFAULT_FORCE_TOPIC = "/stage/joint_states"
DEFAULT_COMMAND_TOPIC = "/stage/joint_commands"


@dataclasses.dataclass(frozen=True)
class StageLog:
    """One stage log as arrays.

    Fields:
        path: the file read.
        t: sample times [s] since the first sample, float64, shape (n,).
        t0_ns: absolute log time of the first sample [ns] (the log's clock, e.g. Unix epoch).
        position: encoder position [m], float64, shape (n,).
        force: motor force [N] (already multiplied by ``force_per_unit``), float64, shape (n,).
        command: commanded position [m], float64, shape (n,), or None when the log has none.
        metadata: MCAP Metadata records by name (e.g. ``"stage"``, ``"truth"``).
        segments: contiguous ``[start, stop)`` index ranges; a gap (dropped samples) splits the log.
        gaps: one dict per gap: ``index`` (first sample after it), ``time_s``, ``missing_samples``.
        sample_rate_hz: nominal servo rate [Hz] (1 / median time step).
        recovered: for a truncated file read with ``allow_truncated=True``: ``samples``,
            ``t_start_s``, ``t_end_s``, ``complete_chunks``, ``truncated_at_byte``, ``file_size``;
            None for a complete file.
        unfinished: None for a finished file; else what is missing: ``missing`` (parts among
            ``"data section end"``, ``"DataEnd"``, ``"summary section"``, ``"footer"``,
            ``"closing magic"``), ``file_size`` and, when the data section is complete,
            ``summary_start`` and ``summary_records``.
        warnings: one-line notes for the user, e.g. ``"unfinished log: ..."`` (the data section is
            whole but the file was never finished) or ``"damaged log end: ..."`` (summary, footer
            or closing magic inconsistent); empty for a sound file. ``niasa inspect`` and
            ``niasa identify`` print them.
    """

    path: str
    t: np.ndarray
    t0_ns: int
    position: np.ndarray
    force: np.ndarray
    command: np.ndarray | None
    metadata: dict[str, dict[str, str]]
    segments: tuple[tuple[int, int], ...]
    gaps: tuple[dict, ...]
    sample_rate_hz: float
    recovered: dict | None
    unfinished: dict | None = None
    warnings: tuple[str, ...] = ()
