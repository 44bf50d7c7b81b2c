"""Run-log I/O: write rosbag2/MCAP logs, read any ROS 1 / ROS 2 bag as pipeodo.core.types.

``LogWriter`` (:mod:`pipeodo.services.io.writer`), ``open_log`` (:mod:`pipeodo.services.io.reader`). Imports
are lazy so that ``import pipeodo.services.io`` stays cheap.
"""

from __future__ import annotations

__all__ = ["LogWriter", "open_log", "RunLog", "TopicInfo"]


def __getattr__(name: str):
    if name == "LogWriter":
        from pipeodo.services.io.writer import LogWriter

        return LogWriter
    if name in ("open_log", "RunLog", "TopicInfo"):
        from pipeodo.services.io import reader

        return getattr(reader, name)
    raise AttributeError(f"module 'pipeodo.services.io' has no attribute {name!r}")
