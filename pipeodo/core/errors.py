"""The one error hierarchy of pipeodo.

A :class:`PipeodoError` is a *user* error: its message names the file, topic or field and
what was expected. The CLI prints it without a traceback and exits with status 2.
"""


class PipeodoError(Exception):
    """Base class of every error pipeodo raises on purpose."""


class ConfigError(PipeodoError):
    """A robot description or scenario value is missing, misspelt or out of range."""


class LogError(PipeodoError):
    """A run log (rosbag) is missing, corrupt, foreign or lacks a required topic."""


class TrajectoryError(PipeodoError):
    """A trajectory file cannot be parsed or two trajectories cannot be associated."""


class DeviceError(PipeodoError):
    """A hardware device answered wrongly (identity, NACK storm, bus-off)."""
