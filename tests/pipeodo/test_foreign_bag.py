"""A ROS 1 and a ROS 2 bag of a wheeled robot, as another lab records them, run with a short TOML.

The robot of issue #13: IMU at 30 Hz mounted yaw -90 deg, roll +90 deg, 0.52 m above and 0.3 m
beside the body origin; wheel odometry (nav_msgs/Odometry) at 10 Hz reporting the velocity of its
child frame ``wheel_odom`` (the rear axle, 0.2 m behind base_link); /tf_static with base_link ->
imu_link and base_link -> wheel_odom. The motion is planar and analytic (rest, drive, a left turn,
a 5-s stop, a right turn, stop), so the IMU samples are exact rigid-body values at the IMU point
plus white noise at the TOML's densities. ``pipeodo run BAG -c ROBOT.toml -o OUT`` runs it with no
conversion code; the trajectory is compared with the truth, and with the estimate from the same
data with the IMU un-rotated at the body origin (which needs no extrinsic at all).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeodo.core.lie import R_to_quat_wxyz, so3_exp
from pipeodo.core.trajectory import read_tum

README = Path(__file__).resolve().parents[2] / "README.md"
T0_NS = 1_700_000_000_000_000_000
G = 9.80665
R_BI = so3_exp(np.array([0.0, 0.0, -np.pi / 2])) @ so3_exp(np.array([np.pi / 2, 0.0, 0.0]))
T_BI = np.array([0.0, 0.3, 0.52])
T_BO = np.array([-0.2, 0.0, 0.0])
DURATION_S = 46.0
SIGMA_G = 2.4e-4 * np.sqrt(30.0)  # white noise per sample at the TOML's densities and 30 Hz
SIGMA_A = 1.8e-3 * np.sqrt(30.0)
SIGMA_V = 0.01


def _ramp(t, a, b):
    """0 before a, 1 after b, a cosine step between (C1)."""
    x = np.clip((t - a) / (b - a), 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * x), np.where((t > a) & (t < b), 0.5 * np.pi / (b - a) * np.sin(np.pi * x), 0.0)


def _turn(t, a, b, angle):
    """Yaw rate sin^2 bump turning by ``angle`` over [a, b]: (heading, rate, rate derivative)."""
    T = b - a
    x = np.clip((t - a) / T, 0.0, 1.0) * np.pi
    inside = (t > a) & (t < b)
    r0 = 2.0 * angle / T
    return (r0 * T / np.pi * (x / 2 - np.sin(2 * x) / 4), np.where(inside, r0 * np.sin(x) ** 2, 0.0),
            np.where(inside, r0 * np.pi / T * np.sin(2 * x), 0.0))


def motion(t):
    """Speed v, its derivative, heading psi, yaw rate r and its derivative at times t (s)."""
    V = 0.8
    steps = [(2.0, 4.0, 1.0), (20.0, 22.0, -1.0), (27.0, 29.0, 1.0), (40.0, 42.0, -1.0)]
    v = np.zeros_like(t)
    dv = np.zeros_like(t)
    for a, b, s in steps:
        r, dr = _ramp(t, a, b)
        v += s * V * r
        dv += s * V * dr
    psi, r, dr = (np.zeros_like(t) for _ in range(3))
    for a, b, ang in [(9.0, 15.0, np.pi / 2), (30.0, 36.0, -np.pi / 2)]:
        p_, r_, dr_ = _turn(t, a, b, ang)
        psi, r, dr = psi + p_, r + r_, dr + dr_
    return v, dv, psi, r, dr


@pytest.fixture(scope="module")
def truth():
    """Truth on a 1-kHz grid: t, p_WB (trapezoid of the analytic velocity), psi."""
    t = np.arange(0.0, DURATION_S + 1e-9, 1e-3)
    v, _, psi, _, _ = motion(t)
    vel = np.stack([v * np.cos(psi), v * np.sin(psi)], -1)
    p = np.zeros((t.size, 3))
    p[1:, :2] = np.cumsum(0.5 * (vel[1:] + vel[:-1]) * 1e-3, axis=0)
    return t, p, psi


def imu_samples(t, lever_arm, R_mount, rng):
    """(gyro, accel) rows in the IMU's axes: exact rigid-body values at ``lever_arm`` plus noise."""
    v, dv, psi, r, dr = motion(t)
    z = np.zeros_like(t)
    # body frame: acceleration of B in B (planar), angular rate and acceleration about z
    a_B = np.stack([dv, v * r, z], -1)
    f_B = a_B + np.array([0.0, 0.0, G])
    w_B = np.stack([z, z, r], -1)
    al_B = np.stack([z, z, dr], -1)
    f_B = f_B + np.cross(al_B, lever_arm) + np.cross(w_B, np.cross(w_B, lever_arm))
    g_I = w_B @ R_mount + rng.normal(0, SIGMA_G, w_B.shape) @ R_mount
    a_I = f_B @ R_mount + rng.normal(0, SIGMA_A, f_B.shape) @ R_mount
    return g_I, a_I  # the noise is the same vector in B for the mounted and the un-rotated IMU


def odom_samples(t, rng):
    v, _, _, r, _ = motion(t)
    z = np.zeros_like(t)
    v_O = np.stack([v, z, z], -1) + np.cross(np.stack([z, z, r], -1), T_BO)
    return v_O + rng.normal(0, SIGMA_V, v_O.shape), np.stack([z, z, r], -1)


def write_bag(path: Path, ros1: bool, mounted: bool, seed: int = 13) -> Path:
    """The bag of a robot as another lab records it (real ROS type names, /tf_static latched)."""
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if "tf2_msgs/msg/TFMessage" not in ts.types:  # rosbags' Noetic store lacks tf2_msgs: its definition
        from rosbags.typesys import get_types_from_msg

        ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    T = ts.types
    ser = ts.serialize_ros1 if ros1 else ts.serialize_cdr

    def hdr(t_ns, frame):
        stamp = T["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9)
        return T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame) if ros1 else \
            T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)

    def vec(x):
        return T["geometry_msgs/msg/Vector3"](x=float(x[0]), y=float(x[1]), z=float(x[2]))

    def quat(q):
        return T["geometry_msgs/msg/Quaternion"](x=float(q[1]), y=float(q[2]), z=float(q[3]), w=float(q[0]))

    msgs = []  # (topic, msgtype, t_ns, message)
    rng = np.random.default_rng(seed)
    ti = np.arange(0.0, DURATION_S, 1.0 / 30.0) + 0.004
    g, a = imu_samples(ti, T_BI if mounted else np.zeros(3), R_BI if mounted else np.eye(3), rng)
    zero9 = np.zeros(9)
    for k in range(ti.size):
        t_ns = T0_NS + int(round(ti[k] * 1e9))
        msgs.append(("/imu/data_raw", "sensor_msgs/msg/Imu", t_ns, T["sensor_msgs/msg/Imu"](
            header=hdr(t_ns, "imu_link" if mounted else "base_link"), orientation=quat((1.0, 0, 0, 0)),
            orientation_covariance=np.r_[-1.0, np.zeros(8)], angular_velocity=vec(g[k]),
            angular_velocity_covariance=zero9, linear_acceleration=vec(a[k]), linear_acceleration_covariance=zero9)))
    to = np.arange(0.0, DURATION_S, 0.1) + 0.017
    vo, wo = odom_samples(to, rng)
    cov = np.diag([SIGMA_V ** 2] * 3 + [1e-3] * 3).ravel()
    for k in range(to.size):
        t_ns = T0_NS + int(round(to[k] * 1e9))
        pose = T["geometry_msgs/msg/PoseWithCovariance"](pose=T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=0.0), orientation=quat((1.0, 0, 0, 0))),
            covariance=np.zeros(36))
        twist = T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](linear=vec(vo[k]), angular=vec(wo[k])), covariance=cov)
        msgs.append(("/odom", "nav_msgs/msg/Odometry", t_ns, T["nav_msgs/msg/Odometry"](
            header=hdr(t_ns, "odom"), child_frame_id="wheel_odom", pose=pose, twist=twist)))
    tfs = [("imu_link", T_BI, R_to_quat_wxyz(R_BI)), ("wheel_odom", T_BO, (1.0, 0.0, 0.0, 0.0))]
    tf = T["tf2_msgs/msg/TFMessage"](transforms=[T["geometry_msgs/msg/TransformStamped"](
        header=hdr(T0_NS, "base_link"), child_frame_id=child,
        transform=T["geometry_msgs/msg/Transform"](translation=vec(tr), rotation=quat(q))) for child, tr, q in tfs])
    msgs.insert(0, ("/tf_static", "tf2_msgs/msg/TFMessage", T0_NS, tf))
    msgs.sort(key=lambda m: m[2])
    if ros1:
        from rosbags.rosbag1 import Writer

        path = path.with_suffix(".bag")
        with Writer(path) as w:
            conns = {}
            for topic, mt, t_ns, m in msgs:
                if topic not in conns:
                    conns[topic] = w.add_connection(topic, mt, typestore=ts, latching=1 if topic == "/tf_static" else 0)
                w.write(conns[topic], t_ns, ser(m, mt))
    else:
        from rosbags.rosbag2 import Writer

        with Writer(path, version=8) as w:  # sqlite3, as ROS 2 Humble records by default
            conns = {}
            for topic, mt, t_ns, m in msgs:
                if topic not in conns:
                    conns[topic] = w.add_connection(topic, mt, typestore=ts)
                w.write(conns[topic], t_ns, ser(m, mt))
    return path


def _run(bag: Path, toml: Path, out: Path):
    from typer.testing import CliRunner

    from pipeodo.app.cli import app

    res = CliRunner().invoke(app, ["run", str(bag), "-c", str(toml), "-o", str(out), "-q"])
    assert res.exit_code == 0, res.output + repr(res.exception)
    return read_tum(out / "trajectory.tum"), res.output


def _errors(traj, truth):
    t, p, psi = truth
    ts = traj.t_s - T0_NS * 1e-9
    pt_ = np.stack([np.interp(ts, t, p[:, i]) for i in range(3)], -1)
    horiz = np.linalg.norm(traj.p_WB[:, :2] - pt_[:, :2], axis=1)
    q = traj.quat_wxyz
    yaw = np.arctan2(2 * (q[:, 0] * q[:, 3] + q[:, 1] * q[:, 2]), 1 - 2 * (q[:, 2] ** 2 + q[:, 3] ** 2))
    dyaw = np.angle(np.exp(1j * (yaw - np.interp(ts, t, psi))))
    return horiz, dyaw


def readme_toml() -> str:
    """The TOML of the README's "Running a foreign bag" section (the example users copy)."""
    text = README.read_text(encoding="utf-8")
    section = text[text.index("## Running a foreign bag"):]
    return section[section.index("```toml\n") + 8:section.index("```\n", section.index("```toml"))]


@pytest.fixture
def example_toml(tmp_path):
    path = tmp_path / "robot.toml"
    path.write_text(readme_toml(), encoding="utf-8")
    return path


def test_example_toml_is_short():
    lines = [ln for ln in readme_toml().splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    assert len(lines) <= 15, lines


@pytest.mark.parametrize("ros1", [True, False], ids=["ros1", "ros2"])
def test_foreign_bag_runs_with_a_short_toml(tmp_path, truth, example_toml, ros1):
    bag = write_bag(tmp_path / "robot", ros1=ros1, mounted=True)
    traj, output = _run(bag, example_toml, tmp_path / "out")
    horiz, dyaw = _errors(traj, truth)
    path_m = float(np.sum(np.linalg.norm(np.diff(truth[1], axis=0), axis=1)))
    assert path_m > 20.0
    assert traj.t_s[-1] - traj.t_s[0] > DURATION_S - 2.0
    # yaw is gyro integration after the static start (no heading reference): its error grows with
    # the bias left by the ~1-s static window, sigma ~ density / sqrt(1 s); bound at 4 sigma over the
    # run, the position error at that yaw error over the path. A wrong mounting gives 100+ m.
    yaw_bound = 4.0 * 2.4e-4 / np.sqrt(1.0) * DURATION_S
    assert np.abs(dyaw).max() < yaw_bound, np.degrees(np.abs(dyaw).max())
    assert horiz.max() < yaw_bound * path_m / 2, (horiz.max(), path_m)
    assert "wheel_odometry" in output
    # the same data from an IMU at the body origin, un-rotated (a TOML without the frames would do)
    plain = write_bag(tmp_path / "plain", ros1=ros1, mounted=False)
    toml = tmp_path / "plain.toml"
    toml.write_text(readme_toml().replace('imu = "imu_link" ', 'imu = ""         '))
    traj0, _ = _run(plain, toml, tmp_path / "out0")
    assert traj0.t_s.size == traj.t_s.size
    assert np.abs(traj0.p_WB - traj.p_WB).max() < 0.02
