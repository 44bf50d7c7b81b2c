"""Extrinsics from /tf_static (pipeodo.app.extrinsics): chains through the tf tree, the TOML-wins
rule, the error for a named frame the bag lacks; wheel odometry as TwistWithCovarianceStamped."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from pipeodo.app.extrinsics import TfTree, fill_extrinsics, robot_for_log
from pipeodo.core import types as pt
from pipeodo.core.config import RobotDescription, robot_from_toml
from pipeodo.core.errors import ConfigError, LogError
from pipeodo.core.lie import R_to_quat_wxyz, quat_wxyz_to_R, se3_from_Rp, se3_inverse, so3_exp
from pipeodo.services.io import LogWriter, open_log


def _tf(parent, child, T):
    return pt.StaticTransform(0, parent, child, T[:3, 3].copy(), R_to_quat_wxyz(T[:3, :3]))


def _T(rotvec, t):
    return se3_from_Rp(so3_exp(np.asarray(rotvec, dtype=float)), np.asarray(t, dtype=float))


T_BM = _T([0.0, 0.0, 0.4], [0.1, 0.0, 0.3])  # base_link -> mast
T_MI = _T([1.2, -0.3, 0.2], [0.0, 0.2, 0.22])  # mast -> imu_link
T_OB = _T([0.0, 0.0, -0.2], [0.5, 0.0, 0.0])  # wheel_odom given as the parent of base_link
TRANSFORMS = [_tf("base_link", "mast", T_BM), _tf("mast", "imu_link", T_MI), _tf("wheel_odom", "base_link", T_OB)]


def _matrix(ext):
    return se3_from_Rp(quat_wxyz_to_R(np.array(ext.quat_wxyz)), np.array(ext.translation_m))


def test_chain_composition_up_and_down_the_tree():
    tree = TfTree(TRANSFORMS)
    np.testing.assert_allclose(tree.lookup("base_link", "imu_link"), T_BM @ T_MI, atol=1e-12)
    np.testing.assert_allclose(tree.lookup("imu_link", "base_link"), se3_inverse(T_BM @ T_MI), atol=1e-12)
    np.testing.assert_allclose(tree.lookup("base_link", "wheel_odom"), se3_inverse(T_OB), atol=1e-12)
    np.testing.assert_allclose(tree.lookup("wheel_odom", "imu_link"), T_OB @ T_BM @ T_MI, atol=1e-12)
    assert tree.lookup("base_link", "camera") is None
    assert tree.frames == ["base_link", "imu_link", "mast", "wheel_odom"]


def test_fill_from_tf_where_the_toml_gives_none(caplog):
    robot = robot_from_toml('[topics.frames]\nwheel_odometry = "wheel_odom"\n')
    with caplog.at_level(logging.INFO, logger="pipeodo.app.extrinsics"):
        filled_robot, filled = fill_extrinsics(robot, TRANSFORMS, "bag.bag")
    assert [f.key for f in filled] == ["imu.T_BI", "wheel_odometry.T_BO"]
    np.testing.assert_allclose(_matrix(filled_robot.imu.T_BI), T_BM @ T_MI, atol=1e-9)
    np.testing.assert_allclose(_matrix(filled_robot.wheel_odometry.T_BO), se3_inverse(T_OB), atol=1e-9)
    assert filled_robot.camera.T_BC == RobotDescription().camera.T_BC  # 'camera' not in the bag: default kept
    assert "bag.bag: extrinsics from /tf_static: imu.T_BI (base_link -> imu_link" in caplog.text
    assert "wheel_odometry.T_BO (base_link -> wheel_odom" in caplog.text


def test_toml_value_wins_over_tf():
    robot = robot_from_toml('[imu.T_BI]\ntranslation_m = [0.0, 0.0, 0.1]\n'
                            '[topics.frames]\nwheel_odometry = "wheel_odom"\n')
    out, filled = fill_extrinsics(robot, TRANSFORMS)
    assert out.imu.T_BI.translation_m == (0.0, 0.0, 0.1)
    assert [f.key for f in filled] == ["wheel_odometry.T_BO"]
    # a robot written out in full (as pipeodo's own logs carry it) takes nothing from /tf_static
    full = robot_from_toml(_full_toml())
    assert fill_extrinsics(full, TRANSFORMS) == (full, [])


def _full_toml():
    from pipeodo.core.config import robot_to_toml

    return robot_to_toml(RobotDescription())


def test_a_named_frame_missing_from_tf_is_an_error():
    robot = robot_from_toml('[topics.frames]\nimu = "imu_optical"\n')
    with pytest.raises(ConfigError) as e:
        fill_extrinsics(robot, TRANSFORMS, "run.bag")
    msg = str(e.value)
    assert "run.bag: no transform chain from 'base_link' (topics.frames.body) to 'imu_optical'" in msg
    assert "(topics.frames.imu) for imu.T_BI" in msg
    assert "frames in /tf_static: base_link, imu_link, mast, wheel_odom" in msg and "[imu.T_BI]" in msg
    robot = robot_from_toml('[topics.frames]\nbody = "base_footprint"\nimu = "imu_link"\n')
    with pytest.raises(ConfigError, match="from 'base_footprint'"):
        fill_extrinsics(robot, TRANSFORMS)
    with pytest.raises(ConfigError, match=r"frames in /tf_static: none \(no /tf_static\)"):
        fill_extrinsics(robot_from_toml('[topics.frames]\nimu = "imu_link"\n'), [])
    # a default name that is absent keeps the default, silently
    assert fill_extrinsics(RobotDescription(), [])[1] == []


def test_writer_puts_T_BI_and_T_BO_on_tf_static_and_reader_fills_them_back(tmp_path):
    """A log written with a mounted IMU carries T_BI in /tf_static; a robot given without it takes it."""
    text = ('[imu.T_BI]\ntranslation_m = [0.0, 0.3, 0.52]\nquat_wxyz = [0.5, 0.5, -0.5, -0.5]\n'
            '[wheel_odometry.T_BO]\ntranslation_m = [-0.2, 0.0, 0.0]\n')
    robot = robot_from_toml(text)
    with LogWriter(tmp_path / "run", robot) as w:
        w.write(pt.ImuSample(5_000_000_000, np.zeros(3), np.zeros(3)))
    bare = robot_from_toml('[topics.frames]\nwheel_odometry = "wheel_odom"\n')
    with open_log(tmp_path / "run", bare) as lg:
        got = robot_for_log(lg)
        keys = [f.key for f in lg.extrinsics_from_tf]
    assert lg.robot is got and keys == ["imu.T_BI", "wheel_odometry.T_BO", "camera.T_BC", "lidar.T_BL"]
    np.testing.assert_allclose(_matrix(got.imu.T_BI), robot.imu.T_BI.matrix(), atol=1e-9)
    np.testing.assert_allclose(got.wheel_odometry.T_BO.translation_m, (-0.2, 0.0, 0.0), atol=1e-12)
    with open_log(tmp_path / "run") as lg:  # the log's own robot: everything written, nothing from tf
        assert robot_for_log(lg) == robot and lg.extrinsics_from_tf == []


def _twist_bag(tmp_path, msgtype):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    path = tmp_path / "twist"
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/base/twist", msgtype, typestore=ts)
        for i in range(3):
            t_ns = 1_000_000_000 + i * 100_000_000
            hdr = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=t_ns // 10**9,
                                                                                  nanosec=t_ns % 10**9),
                                           frame_id="odom")
            cov = np.diag([0.01, 0.02, 0.03, 0.1, 0.1, 0.1]).ravel()
            twist = T["geometry_msgs/msg/TwistWithCovariance"](
                twist=T["geometry_msgs/msg/Twist"](linear=T["geometry_msgs/msg/Vector3"](x=0.5 + i, y=0.0, z=0.1),
                                                   angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.2)),
                covariance=cov)
            msg = T["geometry_msgs/msg/TwistWithCovarianceStamped"](header=hdr, twist=twist)
            w.write(c, t_ns, ts.serialize_cdr(msg, msgtype))
    return path


def test_twist_with_covariance_stamped_is_read_as_wheel_odometry(tmp_path):
    path = _twist_bag(tmp_path, "geometry_msgs/msg/TwistWithCovarianceStamped")
    robot = robot_from_toml('[topics]\nwheel_odometry = "/base/twist"\n')
    with open_log(path, robot) as lg:
        got = list(lg.messages({pt.TwistMeasurement}))
    assert [m.t_ns for m in got] == [1_000_000_000, 1_100_000_000, 1_200_000_000]
    np.testing.assert_allclose(got[2].v_B, [2.5, 0.0, 0.1])
    np.testing.assert_allclose(got[0].w_B, [0.0, 0.0, 0.2])
    np.testing.assert_allclose(np.diag(got[0].covariance), [0.01, 0.02, 0.03, 0.1, 0.1, 0.1])


def test_a_wrong_wheel_odometry_type_names_both_accepted_types(tmp_path):
    path = _twist_bag(tmp_path, "geometry_msgs/msg/TwistWithCovarianceStamped")
    robot = robot_from_toml('[topics]\nimu = "/base/twist"\n')
    with pytest.raises(LogError, match="topic /base/twist .*'imu'.* expected sensor_msgs/msg/Imu$"):
        open_log(path, robot)
    from pipeodo.services.io.ros_types import accepted_types

    assert accepted_types("wheel_odometry") == ("nav_msgs/msg/Odometry", "geometry_msgs/msg/TwistWithCovarianceStamped")


def test_info_prints_the_extrinsics_from_tf(tmp_path):
    from typer.testing import CliRunner

    from pipeodo.app.cli import app

    robot = robot_from_toml('[imu.T_BI]\ntranslation_m = [0.0, 0.3, 0.52]\n')
    with LogWriter(tmp_path / "run", robot) as w:
        w.write(pt.ImuSample(5_000_000_000, np.zeros(3), np.zeros(3)))
    toml = tmp_path / "bare.toml"
    toml.write_text('name = "bare"\n')
    res = CliRunner().invoke(app, ["info", str(tmp_path / "run"), "-c", str(toml)])
    assert res.exit_code == 0, res.output
    assert "extrinsic from /tf_static: imu.T_BI (base_link -> imu_link: t = (0.000, 0.300, 0.520) m" in res.output
    toml.write_text('[topics.frames]\nimu = "imu"\n')
    res = CliRunner().invoke(app, ["info", str(tmp_path / "run"), "-c", str(toml)])
    assert res.exit_code != 0 and "no transform chain from 'base_link'" in str(res.exception)
