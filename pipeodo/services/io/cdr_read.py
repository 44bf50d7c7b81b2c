"""Fast CDR decoding of the high-rate ROS 2 messages straight into :mod:`pipeodo.core.types`.

The reader counterpart of :class:`pipeodo.services.io.convert.CdrTemplates`: ``sensor_msgs/Imu``,
``can_msgs/Frame``, ``geometry_msgs/PoseStamped`` and ``sensor_msgs/CompressedImage`` (about
95 % of a log's messages) are parsed with ``struct`` offsets instead of rosbags' generic
deserialiser, which builds a message object per field (~15 us per IMU sample here; this path
~3 us). Each decoder takes the raw CDR bytes and returns ``(measurement, nonfinite)`` or
``None`` when the bytes are not what it handles, and the caller then uses the generic path,
so a foreign bag never decodes differently.

CDR rules followed (OMG XCDR1 as ROS 2 serialises it, checked against rosbags in
tests/pipeodo/test_log_cdr_read.py): a 4-byte encapsulation header (``00 01`` little endian,
``00 00`` big endian: the big-endian case is left to the generic path); every primitive aligned
to its own size *relative to the end of that header*; strings as uint32 length (NUL included)
+ bytes; sequences as uint32 count + elements; fixed arrays without count; no trailing padding
is assumed (a longer buffer is fine, a shorter one is refused).
"""

from __future__ import annotations

import math
import struct

import numpy as np

from pipeodo.core import types as pt

__all__ = ["decoder_for", "imu_from_cdr", "can_from_cdr", "pose_from_cdr", "image_from_cdr"]

_NS = 1_000_000_000
_HDR = struct.Struct("<iII")  # stamp.sec, stamp.nanosec, frame_id length
_U32 = struct.Struct("<I")
_IMU = struct.Struct("<3d72x3d")  # angular_velocity, (its covariance), linear_acceleration
_POSE = struct.Struct("<7d")  # position xyz, orientation xyzw
_CAN = struct.Struct("<I4B8s")  # id, is_rtr, is_extended, is_error, dlc, data[8]
_IMU_TAIL = 4 * 8 + 9 * 8  # orientation and its covariance precede angular_velocity


def _header(data) -> tuple[int, int] | None:
    """(stamp ns, offset after header.frame_id relative to byte 0) of a little-endian CDR
    message starting with std_msgs/Header, or None."""
    if len(data) < 16 or data[0] != 0 or data[1] != 1:
        return None
    sec, nsec, n = _HDR.unpack_from(data, 4)
    end = 16 + n
    if n == 0 or end > len(data) or nsec >= _NS:
        return None
    return sec * _NS + nsec, end


def _align(off: int, a: int) -> int:
    """Offset ``off`` (from byte 0) aligned to ``a`` relative to the end of the 4-byte header."""
    r = (off - 4) % a
    return off if r == 0 else off + a - r


def _finite(vals) -> bool:
    if math.isfinite(sum(vals)):
        return True
    return all(math.isfinite(v) for v in vals)  # a huge finite sum overflowing to inf


def _body(data, align: int, skip: int, need: int) -> tuple[int, int] | None:
    """(stamp ns, offset of the fields after the header, aligned, plus ``skip``), or None when fewer
    than ``need`` bytes follow there (a truncated message: the caller falls back)."""
    h = _header(data)
    if h is None:
        return None
    t, off = h
    off = _align(off, align) + skip
    return None if off + need > len(data) else (t, off)


def imu_from_cdr(data) -> tuple[pt.ImuSample, bool] | None:
    b = _body(data, 8, _IMU_TAIL, _IMU.size + 72)
    if b is None:
        return None
    t, off = b
    v = _IMU.unpack_from(data, off)
    return pt.ImuSample(t, np.array(v[:3]), np.array(v[3:])), not _finite(v)


def pose_from_cdr(data) -> tuple[pt.Pose, bool] | None:
    b = _body(data, 8, 0, _POSE.size)
    if b is None:
        return None
    t, off = b
    v = _POSE.unpack_from(data, off)
    return pt.Pose(t, np.array((v[6], v[3], v[4], v[5])), np.array(v[:3])), not _finite(v)


def can_from_cdr(data) -> tuple[pt.CanFrame, bool] | None:
    b = _body(data, 4, 0, _CAN.size)
    if b is None:
        return None
    t, off = b
    ident, rtr, ext, err, dlc, payload = _CAN.unpack_from(data, off)
    return pt.CanFrame(t, ident, payload[: min(dlc, 8)], bool(ext), bool(err), bool(rtr)), False


def image_format(fmt: str) -> str:
    """pipeodo's image format name for a sensor_msgs/CompressedImage ``format`` string."""
    f = fmt.lower()
    if "png" in f:
        return "png"
    if "jpeg" in f or "jpg" in f:
        return "jpeg"
    return fmt


def image_from_cdr(data, kind: pt.ImageKind) -> tuple[pt.ImageFrame, bool] | None:
    b = _body(data, 4, 0, 4)
    if b is None:
        return None
    t, off = b
    (n,) = _U32.unpack_from(data, off)
    off += 4
    if n == 0 or off + n > len(data):
        return None
    fmt = bytes(data[off : off + n - 1]).decode("utf-8", errors="replace")
    off = _align(off + n, 4)
    if off + 4 > len(data):
        return None
    (size,) = _U32.unpack_from(data, off)
    off += 4
    if off + size > len(data):
        return None
    return pt.ImageFrame(t, kind, bytes(data[off : off + size]), image_format(fmt)), False


def decoder_for(key: str):
    """Topic-map key -> fast decoder ``data -> (measurement, nonfinite) | None``, or None."""
    if key == "imu":
        return imu_from_cdr
    if key == "can":
        return can_from_cdr
    if key == "ground_truth":
        return pose_from_cdr
    if key == "camera_visual":
        return lambda d: image_from_cdr(d, "visual")
    if key == "camera_profile":
        return lambda d: image_from_cdr(d, "profile")
    return None
