"""A ROS 1 bag written with rosbags reads through open_log and `pipeodo info`."""

from __future__ import annotations

import numpy as np
import pytest

from pipeodo.core import types as pt
from pipeodo.core.config import RobotDescription, robot_to_toml
from pipeodo.services.io import open_log

T0 = 1_700_000_000_000_000_000


@pytest.fixture
def ros1_bag(tmp_path):
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    Imu, Hdr, Time = (
        ts.types["sensor_msgs/msg/Imu"],
        ts.types["std_msgs/msg/Header"],
        ts.types["builtin_interfaces/msg/Time"],
    )
    V3, Q = ts.types["geometry_msgs/msg/Vector3"], ts.types["geometry_msgs/msg/Quaternion"]
    PC2, PF = ts.types["sensor_msgs/msg/PointCloud2"], ts.types["sensor_msgs/msg/PointField"]
    String = ts.types["std_msgs/msg/String"]

    def hdr(t, frame):
        return Hdr(seq=0, stamp=Time(sec=t // 10**9, nanosec=t % 10**9), frame_id=frame)

    path = tmp_path / "old.bag"
    with Writer(path) as w:
        ci = w.add_connection("/imu/data", "sensor_msgs/msg/Imu", typestore=ts)
        cp = w.add_connection("/lidar/points", "sensor_msgs/msg/PointCloud2", typestore=ts)
        cr = w.add_connection("/pipeodo/robot", "std_msgs/msg/String", typestore=ts)
        cc = w.add_connection("/camera/camera_info", "sensor_msgs/msg/CameraInfo", typestore=ts)
        cj = w.add_connection("/camera/visual/compressed", "sensor_msgs/msg/CompressedImage", typestore=ts)
        CI, CJ, ROI = (
            ts.types["sensor_msgs/msg/CameraInfo"],
            ts.types["sensor_msgs/msg/CompressedImage"],
            ts.types["sensor_msgs/msg/RegionOfInterest"],
        )
        K = np.array([190.0, 0, 320, 0, 191.0, 240, 0, 0, 1])
        info = CI(
            hdr(T0, "camera"),
            480,
            640,
            "equidistant",
            np.array([0.1, 0.0, 0.0, 0.0]),
            K,
            np.eye(3).ravel(),
            np.zeros(12),
            0,
            0,
            ROI(0, 0, 0, 0, False),
        )
        w.write(cc, T0, ts.serialize_ros1(info, "sensor_msgs/msg/CameraInfo"))
        w.write(
            cj,
            T0 + 1,
            ts.serialize_ros1(
                CJ(hdr(T0 + 1, "camera"), "bgr8; jpeg compressed bgr8", np.frombuffer(b"\xff\xd8jpeg", np.uint8)),
                "sensor_msgs/msg/CompressedImage",
            ),
        )
        w.write(
            cr,
            T0,
            ts.serialize_ros1(String(data=robot_to_toml(RobotDescription(name="ros1-crawler"))), "std_msgs/msg/String"),
        )
        for i in range(100):
            t = T0 + i * 10_000_000
            m = Imu(
                hdr(t, "imu"), Q(0, 0, 0, 1), np.zeros(9), V3(i * 0.01, 0, 0), np.zeros(9), V3(0, 0, 9.81), np.zeros(9)
            )
            w.write(ci, t, ts.serialize_ros1(m, "sensor_msgs/msg/Imu"))
            if i % 10 == 0:
                # 16-byte points: x y z intensity, big-endian, as some drivers send
                pts = np.array([[i, 1.0, 2.0, 7.0], [3.0, 4.0, 5.0, 8.0]], dtype=">f4")
                fields = [
                    PF(name=n, offset=4 * k, datatype=7, count=1) for k, n in enumerate(["x", "y", "z", "intensity"])
                ]
                pc = PC2(hdr(t, "lidar"), 1, 2, fields, True, 16, 32, pts.view(np.uint8).ravel(), True)
                w.write(cp, t, ts.serialize_ros1(pc, "sensor_msgs/msg/PointCloud2"))
    return path


def test_ros1_bag_reads(ros1_bag):
    with open_log(ros1_bag) as log:
        assert log.kind == "ROS 1 bag"
        assert log.robot.name == "ros1-crawler"
        assert log.topics["/imu/data"].count == 100
        assert log.topics["/imu/data"].msgtype == "sensor_msgs/msg/Imu"
        assert log.topics["/imu/data"].first_ns == T0 and log.topics["/imu/data"].last_ns == T0 + 99 * 10_000_000
        msgs = list(log.messages(types=[pt.ImuSample, pt.PointCloud]))
        stamps = log.stamps(["/imu/data"])["/imu/data"]
    imu = [m for m in msgs if isinstance(m, pt.ImuSample)]
    with open_log(ros1_bag) as log:
        (info,) = log.messages(types=[pt.CameraIntrinsics])
        (img,) = log.messages(types=[pt.ImageFrame])
    assert (info.fx, info.fy, info.cx, info.cy, info.width, info.height) == (190.0, 191.0, 320.0, 240.0, 640, 480)
    assert info.distortion == (0.1, 0.0, 0.0, 0.0) and info.model == "equidistant"
    assert img == pt.ImageFrame(T0 + 1, "visual", b"\xff\xd8jpeg", "jpeg")
    clouds = [m for m in msgs if isinstance(m, pt.PointCloud)]
    assert [m.t_ns for m in imu] == [T0 + i * 10_000_000 for i in range(100)]
    assert imu[42].gyro_B[0] == pytest.approx(0.42)
    assert len(clouds) == 10
    np.testing.assert_array_equal(clouds[3].points_L, [[30.0, 1.0, 2.0], [3.0, 4.0, 5.0]])
    np.testing.assert_array_equal(stamps[0], stamps[1])  # header stamps parsed from ROS 1 bytes


def test_ros1_bag_info(ros1_bag):
    from typer.testing import CliRunner

    from pipeodo.app.cli import app, main

    res = CliRunner().invoke(app, ["info", str(ros1_bag)])
    assert res.exit_code == 0, res.output
    out = res.output
    assert "ROS 1 bag" in out and "ros1-crawler" in out
    assert "/imu/data" in out and "sensor_msgs/msg/Imu" in out and "100.00" in out
    assert main(["info", str(ros1_bag)]) == 0
