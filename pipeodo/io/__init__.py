"""Run-log I/O: write rosbag2/MCAP logs, read any ROS 1 / ROS 2 bag as pipeodo.types.

``LogWriter`` (:mod:`pipeodo.io.writer`), ``open_log`` (:mod:`pipeodo.io.reader`). Imports
are lazy so that ``import pipeodo.io`` stays cheap.
"""

from __future__ import annotations

__all__ = ["LogWriter", "open_log", "RunLog", "TopicInfo"]


def __getattr__(name: str):
    if name == "LogWriter":
        from pipeodo.io.writer import LogWriter

        return LogWriter
    if name in ("open_log", "RunLog", "TopicInfo"):
        from pipeodo.io import reader

        return getattr(reader, name)
    raise AttributeError(f"module 'pipeodo.io' has no attribute {name!r}")
