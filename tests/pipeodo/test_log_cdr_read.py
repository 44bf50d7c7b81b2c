"""pipeodo.services.io.cdr_read against rosbags' deserialiser: same measurements, alignment, refusals."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeodo.core import types as pt
from pipeodo.core.config import RobotDescription
from pipeodo.services.io import LogWriter, cdr_read, open_log
from pipeodo.services.io import convert as cv
from pipeodo.services.io.ros_types import typestore

IMU, CAN, POSE, IMG = (
    "sensor_msgs/msg/Imu",
    "can_msgs/msg/Frame",
    "geometry_msgs/msg/PoseStamped",
    "sensor_msgs/msg/CompressedImage",
)
T0 = 1_700_000_000_123_456_789


def _same(a, b) -> bool:
    if type(a) is not type(b):
        return False
    for s in type(a).__slots__:
        u, v = getattr(a, s), getattr(b, s)
        if isinstance(u, np.ndarray):
            if u.dtype != v.dtype or u.shape != v.shape or not np.array_equal(u, v, equal_nan=True):
                return False
        elif type(u) is not type(v) or u != v:
            return False
    return True


def _ser(msg, msgtype):
    return bytes(typestore().serialize_cdr(msg, msgtype))


def _generic(data, msgtype, conv):
    return conv(typestore().deserialize_cdr(data, msgtype))


def _with_frame(msg, frame_id):
    msg.header.frame_id = frame_id
    return msg


frames = st.text(alphabet="abcxyz_/0", min_size=0, max_size=11)
floats = st.floats(allow_nan=False, allow_infinity=False, width=64)


@settings(max_examples=60, deadline=None)
@given(
    frame=frames,
    t=st.integers(0, 2**31 * 10**9 - 1),
    g=st.lists(floats, min_size=3, max_size=3),
    a=st.lists(floats, min_size=3, max_size=3),
)
def test_imu_matches_rosbags_for_every_header_padding(frame, t, g, a):
    data = _ser(_with_frame(cv.imu_to_ros(pt.ImuSample(t, np.array(g), np.array(a))), frame), IMU)
    got, bad = cdr_read.imu_from_cdr(data)
    assert _same(got, _generic(data, IMU, cv.imu_from_ros))
    assert bad is False


@settings(max_examples=60, deadline=None)
@given(
    frame=frames,
    t=st.integers(0, 2**31 * 10**9 - 1),
    q=st.lists(floats, min_size=4, max_size=4),
    p=st.lists(floats, min_size=3, max_size=3),
)
def test_pose_matches_rosbags(frame, t, q, p):
    data = _ser(_with_frame(cv.pose_to_ros(pt.Pose(t, np.array(q), np.array(p))), frame), POSE)
    got, _ = cdr_read.pose_from_cdr(data)
    assert _same(got, _generic(data, POSE, cv.pose_from_ros))


@settings(max_examples=60, deadline=None)
@given(
    frame=frames,
    ident=st.integers(0, 2**29 - 1),
    payload=st.binary(max_size=8),
    ext=st.booleans(),
    err=st.booleans(),
    rtr=st.booleans(),
)
def test_can_matches_rosbags(frame, ident, payload, ext, err, rtr):
    f = pt.CanFrame(T0, ident, payload, is_extended=ext, is_error=err, is_remote=rtr)
    data = _ser(_with_frame(cv.can_to_ros(f), frame), CAN)
    got, _ = cdr_read.can_from_cdr(data)
    assert _same(got, _generic(data, CAN, cv.can_from_ros))
    assert got == f


@settings(max_examples=60, deadline=None)
@given(
    frame=frames,
    fmt=st.sampled_from(["jpeg", "png", "rgb8; jpeg compressed bgr8", "x", "bgr8; png compressed ", "theora"]),
    payload=st.binary(max_size=37),
)
def test_compressed_image_matches_rosbags(frame, fmt, payload):
    msg = cv.image_to_ros(pt.ImageFrame(T0, "visual", payload, "jpeg"))
    msg.format = fmt
    data = _ser(_with_frame(msg, frame), IMG)
    for kind in ("visual", "profile"):
        got, _ = cdr_read.image_from_cdr(data, kind)
        assert _same(got, _generic(data, IMG, lambda m, kind=kind: cv.image_from_ros(m, kind)))


def test_nonfinite_values_are_flagged_not_dropped():
    g = np.array([np.nan, 0.0, 1.0])
    got, bad = cdr_read.imu_from_cdr(_ser(cv.imu_to_ros(pt.ImuSample(T0, g, np.zeros(3))), IMU))
    assert bad is True and np.isnan(got.gyro_B[0])
    got, bad = cdr_read.imu_from_cdr(_ser(cv.imu_to_ros(pt.ImuSample(T0, np.zeros(3), np.array([np.inf, 0, 0]))), IMU))
    assert bad is True
    # finite values whose sum overflows are not flagged
    big = np.array([1.7e308, 1.7e308, 0.0])
    got, bad = cdr_read.imu_from_cdr(_ser(cv.imu_to_ros(pt.ImuSample(T0, big, np.zeros(3))), IMU))
    assert bad is False and got.gyro_B[0] == 1.7e308


def test_refuses_what_it_does_not_handle():
    data = _ser(cv.imu_to_ros(pt.ImuSample(T0, np.ones(3), np.ones(3))), IMU)
    big_endian = b"\x00\x00" + data[2:]
    assert cdr_read.imu_from_cdr(big_endian) is None
    for cut in (0, 3, 15, 20, len(data) - 1):
        assert cdr_read.imu_from_cdr(data[:cut]) is None
    img = _ser(cv.image_to_ros(pt.ImageFrame(T0, "visual", b"abcdef", "jpeg")), IMG)
    assert cdr_read.image_from_cdr(img[:-1], "visual") is None
    can = _ser(cv.can_to_ros(pt.CanFrame(T0, 5, b"\x01")), CAN)
    assert cdr_read.can_from_cdr(can[:-1]) is None
    assert cdr_read.decoder_for("lidar") is None and cdr_read.decoder_for("gps") is None


def test_reader_yields_the_same_stream_with_and_without_the_fast_path(tmp_path):
    rng = np.random.default_rng(3)
    path = tmp_path / "run"
    with LogWriter(path, RobotDescription(), t0_ns=T0) as w:
        for k in range(400):
            t = T0 + k * 5_000_000
            g = rng.standard_normal(3)
            if k == 17:
                g[1] = np.nan
            w.write(pt.ImuSample(t, g, rng.standard_normal(3)))
            w.write(pt.Pose(t, rng.standard_normal(4), rng.standard_normal(3)))
            if k % 5 == 0:
                w.write(pt.CanFrame(t + 1, 0x181, bytes(rng.integers(0, 256, k % 9).astype(np.uint8))))
            if k % 40 == 0:
                w.write(pt.ImageFrame(t + 2, "visual" if k % 80 else "profile", rng.bytes(100 + k), "jpeg"))
    streams, health = {}, {}
    for fast in (False, True):
        with open_log(path) as log:
            log.fast_decode = fast
            streams[fast] = list(log.messages())
            health[fast] = dict(log.health.nonfinite)
    assert len(streams[True]) == len(streams[False]) > 880
    assert {type(m).__name__ for m in streams[True]} >= {"ImuSample", "Pose", "CanFrame", "ImageFrame"}
    assert all(_same(a, b) for a, b in zip(streams[False], streams[True]))
    assert health[True] == health[False] == {"/imu/data": 1}


@pytest.mark.parametrize("key", ["imu", "can", "ground_truth", "camera_visual", "camera_profile"])
def test_every_fast_key_is_a_topic_map_key(key):
    assert key in RobotDescription().topics.topic_names()
    assert cdr_read.decoder_for(key) is not None
