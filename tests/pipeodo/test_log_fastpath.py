"""LogWriter's fast path (CDR templates, direct MCAP records, batch writes) against rosbags."""

from __future__ import annotations

import numpy as np
import pytest

from pipeodo.core import types as pt
from pipeodo.core.config import RobotDescription
from pipeodo.core.errors import LogError
from pipeodo.services.io import LogWriter, open_log
from pipeodo.services.io.convert import CdrTemplates, can_to_ros, imu_to_ros, pose_to_ros
from pipeodo.services.io.ros_types import typestore

T0 = 1_700_000_000_000_000_000


def _messages(n=1500):
    rng = np.random.default_rng(4)
    out = []
    for k in range(n):
        t = T0 + k * 5_000_000
        out.append(pt.Pose(t, rng.standard_normal(4), rng.standard_normal(3)))
        out.append(pt.ImuSample(t, rng.standard_normal(3), rng.standard_normal(3)))
        if k % 4 == 0:
            out.append(pt.CanFrame(t + 1000, 0x180 + k % 7, bytes(rng.integers(0, 256, k % 9).astype(np.uint8)),
                                   is_extended=bool(k % 3 == 0)))
    return out


def test_templates_reproduce_the_typestore_bytes():
    store = typestore()
    c = CdrTemplates(store)
    assert c.self_check()
    rng = np.random.default_rng(1)
    for t in (0, 999_999_999, T0 + 123):
        g, a, q, p = rng.standard_normal(3), rng.standard_normal(3), rng.standard_normal(4), rng.standard_normal(3)
        assert bytes(c.imu_cdr(t, g, a)) == bytes(
            store.serialize_cdr(imu_to_ros(pt.ImuSample(t, g, a)), "sensor_msgs/msg/Imu")
        )
        assert bytes(c.pose_cdr(t, q, p)) == bytes(
            store.serialize_cdr(pose_to_ros(pt.Pose(t, q, p)), "geometry_msgs/msg/PoseStamped")
        )
        f = pt.CanFrame(t, 0x1FFFFFFF, b"\xff\x00\x7f", is_extended=True, is_remote=True)
        assert bytes(c.can_cdr(f)) == bytes(store.serialize_cdr(can_to_ros(f), "can_msgs/msg/Frame"))
    with pytest.raises(LogError, match=r"CAN frame at t=5 ns id=0x12: 9 data bytes, expected at most 8"):
        c.can_cdr(pt.CanFrame(5, 0x12, bytes(9)))


@pytest.mark.parametrize("batch", [False, True])
def test_fast_path_writes_the_same_log_as_rosbags(tmp_path, batch):
    robot = RobotDescription()
    msgs = _messages()
    logs = {}
    for mode in ("slow", "fast"):
        path = tmp_path / mode / "run"
        with LogWriter(path, robot, t0_ns=T0) as w:
            assert w._fast
            if mode == "slow":
                w._fast = False  # every message through rosbags' serialiser and writer
                for m in msgs:
                    w.write(m)
            elif batch:  # one-element batches keep the interleaving of the other two logs
                for m in msgs:
                    if isinstance(m, pt.Pose):
                        w.write_pose_batch([m.t_ns], m.quat_wxyz[None], m.p_WB[None])
                    elif isinstance(m, pt.ImuSample):
                        w.write_imu_batch([m.t_ns], m.gyro_B[None], m.accel_B[None])
                    else:
                        w.write(m)
            else:
                for m in msgs:
                    w.write(m)
            counts = dict(w.counts)
        logs[mode] = (path, counts)
    (ps, cs), (pf, cf) = logs["slow"], logs["fast"]
    assert cs == cf
    assert (ps / "run.mcap").read_bytes() == (pf / "run.mcap").read_bytes()
    assert (ps / "metadata.yaml").read_text() == (pf / "metadata.yaml").read_text()
    with open_log(pf) as log:
        imu = list(log.messages(types=[pt.ImuSample]))
    ref = [m for m in msgs if isinstance(m, pt.ImuSample)]
    assert [m.t_ns for m in imu] == [m.t_ns for m in ref]
    np.testing.assert_array_equal(np.array([m.accel_B for m in imu]), np.array([m.accel_B for m in ref]))


def test_batches_check_their_shapes(tmp_path):
    with LogWriter(tmp_path / "run", RobotDescription(), t0_ns=T0) as w:
        with pytest.raises(
            LogError,
            match=r"run: write_imu_batch: expected \(2,\) stamps with \(2, 3\) and \(2, "
            r"3\) arrays, got \(2, 4\) and \(2, 3\)",
        ):
            w.write_imu_batch([T0, T0 + 1], np.zeros((2, 4)), np.zeros((2, 3)))
        with pytest.raises(LogError, match=r"run: write_pose_batch: stamps must be non-decreasing"):
            w.write_pose_batch([T0 + 2, T0 + 1], np.zeros((2, 4)), np.zeros((2, 3)))
        w.write_pose_batch(np.array([T0, T0 + 5]), np.tile([1.0, 0, 0, 0], (2, 1)), np.zeros((2, 3)))
        assert w.counts[w.robot.topics.ground_truth] == 2
