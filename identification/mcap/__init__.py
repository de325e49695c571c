"""MCAP stage logs -> NumPy arrays, and back.

The log convention (``docs/mcap.md``, :mod:`.stage_log`): topic ``/stage/joint_states`` carries one
ROS 2 ``sensor_msgs/msg/JointState`` per servo sample (``position[0]`` encoder position [m],
``effort[0]`` motor force [N], ``name[0]`` the joint); topic ``/stage/joint_commands`` the commanded
position (``position[0]``, [m]); ``log_time`` = ``publish_time`` = ``header.stamp`` = sample time.
Protobuf ``foxglove.JointStates`` (Foxglove's published schema) and JSON messages with the same
fields are read too; other logs are mapped with topic/field options (:mod:`.fields`), and joints
found by name (``joint=``).

Reading is vectorised: the top-level records are scanned with ``struct`` (:mod:`.scan`,
:mod:`.records`), each chunk is decompressed once (its size bounded before anything is allocated,
its CRC checked), the chunk's message index gives every message's offset, and when all messages of a
topic in a chunk have the same length and identical non-numeric bytes, the float64 fields are
gathered with NumPy from a fixed layout (:mod:`.joint_state`). Otherwise every message is decoded
exactly, one by one (:mod:`.decode`, :mod:`.cdr`). Memory is proportional to the signals, not to
message objects. DataEnd's data-section CRC is checked, and what follows it (summary, footer,
closing magic) tells a finished file from an unfinished one. The decoded signals are checked
(:mod:`.checks`: finite, time order, clocks, gaps) by :func:`load_log` (:mod:`.read`);
:func:`write_log` (:mod:`.write`) writes the convention; :mod:`.summary` summarises a log.

Host-side code only: nothing here is traced by JAX.
"""

from .decode import CHUNK_FLOOR_BYTES as CHUNK_FLOOR_BYTES
from .decode import CHUNK_MAX_RATIO as CHUNK_MAX_RATIO
from .decode import chunk_bound as chunk_bound
from .fields import parse_field_path as parse_field_path
from .read import load_log as load_log
from .read import topic_counts as topic_counts
from .records import MAGIC as MAGIC
from .stage_log import DEFAULT_COMMAND_TOPIC as DEFAULT_COMMAND_TOPIC
from .stage_log import DEFAULT_FORCE_TOPIC as DEFAULT_FORCE_TOPIC
from .stage_log import DEFAULT_POSITION_TOPIC as DEFAULT_POSITION_TOPIC
from .stage_log import StageLog as StageLog
from .summary import FORCE_TIMINGS as FORCE_TIMINGS
from .summary import count_reversals as count_reversals
from .summary import encoder_quantum as encoder_quantum
from .summary import force_timing_of as force_timing_of
from .summary import summarize as summarize
from .write import write_log as write_log

__all__ = ["CHUNK_FLOOR_BYTES", "CHUNK_MAX_RATIO", "DEFAULT_COMMAND_TOPIC", "DEFAULT_FORCE_TOPIC", "DEFAULT_POSITION_TOPIC",
           "FORCE_TIMINGS", "MAGIC", "StageLog", "chunk_bound", "count_reversals", "encoder_quantum", "force_timing_of",
           "load_log", "parse_field_path", "summarize", "topic_counts", "write_log"]
