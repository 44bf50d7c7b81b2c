"""LogWriter -> open_log round trips, and the log seen by rosbags' AnyReader directly."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from pipeodo.core import types as pt
from pipeodo.core.config import QUAT_B_OPTICAL_WXYZ, RobotDescription, apply_overrides
from pipeodo.services.io import LogWriter, open_log
from pipeodo.services.io.ros_types import TOPIC_TYPES, typestore


def _key(m):
    return (m.t_ns, type(m).__name__, getattr(m, "kind", ""))


def _same(a, b) -> None:
    assert type(a) is type(b)
    for name in type(a).__slots__:
        va, vb = getattr(a, name), getattr(b, name)
        if isinstance(va, np.ndarray):
            np.testing.assert_array_equal(np.asarray(vb, dtype=va.dtype), va, err_msg=name)
        else:
            assert va == vb, name


def test_every_measurement_round_trips(small_log):
    path, written = small_log
    with open_log(path) as log:
        read = list(log.messages(types=[pt.ImuSample, pt.PointCloud, pt.CanFrame, pt.ImageFrame, pt.Pose, pt.GpsFix]))
    assert len(read) == len(written)
    for a, b in zip(sorted(written, key=_key), sorted(read, key=_key), strict=True):
        _same(a, b)


def test_messages_are_time_ordered_and_stamped(small_log):
    path, written = small_log
    with open_log(path) as log:
        ts = [m.t_ns for m in log.messages()]
        assert ts == sorted(ts)
        assert log.start_ns == min(m.t_ns for m in written)
        assert log.end_ns == max(m.t_ns for m in written)
        # bag log time equals the header stamp on every topic that has a header
        for topic, (log_ns, hdr_ns) in log.stamps().items():
            np.testing.assert_array_equal(log_ns, hdr_ns, err_msg=topic)


def test_robot_extrinsics_and_intrinsics_are_embedded(tmp_path):
    robot = apply_overrides(
        RobotDescription(), ["name=crawler-7", "camera.fx=201.5", "lidar.T_BL.translation_m=[0.2, 0.01, 0.06]"]
    )
    path = tmp_path / "run"
    with LogWriter(path, robot) as w:
        w.write(pt.ImuSample(5_000_000_000, np.zeros(3), np.zeros(3)))
    with open_log(path) as log:
        assert log.robot == robot
        info = list(log.messages(types=[pt.CameraIntrinsics]))
        tfs = {m.child: m for m in log.messages(types=[pt.StaticTransform])}
        first = [type(m) for m in log.messages()][:3]
    assert first[0] is pt.RobotDescriptionMessage  # robot first, then /tf_static and camera_info
    assert info[0].fx == 201.5 and info[0].model == "equidistant" and info[0].t_ns == 5_000_000_000
    # the IMU's mounting (identity here) and the wheel-odometry frame (the writer's default name) too
    assert set(tfs) == {"camera", "lidar", "imu_link", "wheel_odom"}
    assert all(m.parent == "base_link" for m in tfs.values())
    np.testing.assert_allclose(tfs["imu_link"].quat_wxyz, [1.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(tfs["lidar"].translation, [0.2, 0.01, 0.06])
    np.testing.assert_allclose(tfs["camera"].quat_wxyz, QUAT_B_OPTICAL_WXYZ)


def test_filters_by_type_and_time(small_log):
    path, written = small_log
    t0 = written[0].t_ns
    with open_log(path) as log:
        imu = list(log.messages(types=[pt.ImuSample], start_ns=t0 + 500_000_000, end_ns=t0 + 1_000_000_000))
        profile = [m for m in log.messages(types=[pt.ImageFrame]) if m.kind == "profile"]
    assert len(imu) == 101  # 0.5 s at 200 Hz, both ends inclusive
    assert all(isinstance(m, pt.ImuSample) for m in imu)
    assert len(profile) == 20 and all(m.format == "png" for m in profile)


def test_topics_counts_and_text(small_log):
    path, written = small_log
    with open_log(path) as log:
        assert log.topics["/imu/data"].count == sum(isinstance(m, pt.ImuSample) for m in written)
        assert log.topics["/imu/data"].msgtype == "sensor_msgs/msg/Imu"
        assert log.topics["/lidar/points"].first_ns == written[0].t_ns
        assert log.text("/sim/scenario") == "[mission]\ndistance_m = 10.0\n"
        assert log.text("/not/there") is None
        assert log.duration_s == pytest.approx((log.end_ns - log.start_ns) * 1e-9)


def test_anyreader_lists_design_types(small_log, tmp_path):
    """A log written by pipeodo opens with rosbags' AnyReader and carries DESIGN.md's types."""
    from rosbags.highlevel import AnyReader

    path, _ = small_log
    with AnyReader([Path(path)], default_typestore=typestore()) as r:
        types = {c.topic: c.msgtype for c in r.connections}
        robot = RobotDescription()
        for key, topic in robot.topics.topic_names().items():
            if topic in types:
                assert types[topic] == TOPIC_TYPES[key], topic
        assert types["/can/rx"] == "can_msgs/msg/Frame"
        assert {"/imu/data", "/tf_static", "/camera/camera_info", "/pipeodo/robot", "/lidar/points"} <= set(types)
        # and the messages deserialise with the bag's own definitions
        conn = next(c for c in r.connections if c.topic == "/can/rx")
        _, _, raw = next(r.messages(connections=[conn]))
        frame = r.deserialize(raw, conn.msgtype)
        assert frame.id == 0x185 and frame.dlc == 4


def test_odometry_and_twist_round_trip(tmp_path, robot):
    from pipeodo.core.lie import R_to_quat_wxyz, so3_exp

    rng = np.random.default_rng(3)
    q = R_to_quat_wxyz(so3_exp(np.array([0.3, -0.2, 1.1])))
    A = rng.normal(size=(6, 6))
    cov = A @ A.T
    B = rng.normal(size=(3, 3))
    odo = pt.Odometry(10, q, np.array([1.0, 2.0, 3.0]), cov, np.array([0.5, -0.1, 0.02]), B @ B.T)
    tw = pt.TwistMeasurement(20, np.array([0.3, 0.0, 0.0]), np.array([0.0, 0.0, 0.1]), cov)
    with LogWriter(tmp_path / "run", robot) as w:
        w.write(odo)
        w.write(tw)
    with open_log(tmp_path / "run") as log:
        o2, t2 = list(log.messages(types=[pt.Odometry])), list(log.messages(types=[pt.TwistMeasurement]))
    np.testing.assert_allclose(o2[0].covariance, cov, atol=1e-12)
    np.testing.assert_allclose(o2[0].v_W, odo.v_W, atol=1e-12)
    np.testing.assert_allclose(o2[0].v_covariance, odo.v_covariance, atol=1e-12)
    np.testing.assert_allclose(o2[0].quat_wxyz, q)
    _same(tw, t2[0])


def test_writer_refuses_unloggable_and_existing(tmp_path, robot):
    from pipeodo.core.errors import LogError

    path = tmp_path / "run"
    with LogWriter(path, robot) as w:
        with pytest.raises(LogError, match="no run-log topic for EncoderReading"):
            w.write(pt.EncoderReading(0, 5))
    with pytest.raises(LogError, match="exists already"):
        LogWriter(path, robot)


def test_sqlite3_rosbag2_is_read(tmp_path):
    """A rosbag2 with sqlite3 storage (e.g. from an older ros2 bag record) reads the same way."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from pipeodo.services.io import convert

    store = typestore()
    path = tmp_path / "sq"
    with Writer(path, version=8, storage_plugin=StoragePlugin.SQLITE3) as w:
        c = w.add_connection("/imu/data", "sensor_msgs/msg/Imu", typestore=store)
        for i in range(10):
            m = pt.ImuSample(1000 + i * 5_000_000, np.full(3, float(i)), np.zeros(3))
            w.write(c, m.t_ns, store.serialize_cdr(convert.imu_to_ros(m), "sensor_msgs/msg/Imu"))
    with open_log(path) as log:
        assert log.kind == "rosbag2"
        assert log.topics["/imu/data"].count == 10
        assert log.topics["/imu/data"].last_ns == 1000 + 9 * 5_000_000
        imu = list(log.messages())
    assert Counter(type(m) for m in imu) == {pt.ImuSample: 10}
    assert imu[9].gyro_B[0] == 9.0
