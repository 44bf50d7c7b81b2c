"""Trajectory container, TUM/KITTI round trips, parse errors, geometry and interpolation."""

from __future__ import annotations

import numpy as np
import pytest

from pipeodo.core import lie
from pipeodo.core.errors import TrajectoryError
from pipeodo.core.trajectory import (
    Trajectory,
    distance_travelled,
    from_poses,
    interpolate,
    path_length_m,
    read_kitti,
    read_tum,
    write_kitti,
    write_tum,
)
from pipeodo.core.types import Pose
from pipeodo.services.io.ground_truth import ground_truth_from_log


def helix(n=200, t0=1_700_000_000.0, dt=0.005):
    rng = np.random.default_rng(7)
    t = t0 + dt * np.arange(n) + rng.uniform(0, 1e-3, n)
    s = np.arange(n) * 0.05
    p = np.column_stack([np.cos(s), np.sin(s), 0.1 * s])
    phi = np.column_stack([0.1 * np.sin(s), 0.2 * np.cos(s), s])
    q = lie.R_to_quat_wxyz(lie.so3_exp(phi))
    return Trajectory(t, p, q, name="helix")


# ---------------------------------------------------------------------------------- container
def test_trajectory_is_frozen_and_read_only():
    tr = helix(5)
    with pytest.raises(AttributeError):
        tr.t_s = np.zeros(5)
    with pytest.raises(ValueError):
        tr.p_WB[0, 0] = 1.0
    assert len(tr) == 5 and tr.T_WB.shape == (5, 4, 4)


def test_trajectory_validation_messages():
    t = np.array([0.0, 1.0, 2.0])
    p = np.zeros((3, 3))
    q = np.tile([1.0, 0, 0, 0], (3, 1))
    with pytest.raises(TrajectoryError, match=r"^x: p_WB must have shape \(3, 3\), got \(2, 3\)$"):
        Trajectory(t, p[:2], q, name="x")
    with pytest.raises(TrajectoryError, match=r"^x: quat_wxyz must have shape \(3, 4\), got \(3, 3\)$"):
        Trajectory(t, p, q[:, :3], name="x")
    with pytest.raises(TrajectoryError, match=r"^x: t_s must have shape \(N,\)"):
        Trajectory(t[:, None], p, q, name="x")
    p_nan = p.copy()
    p_nan[1, 2] = np.nan
    with pytest.raises(TrajectoryError, match=r"^x: pose 1 has a NaN or infinite p_WB"):
        Trajectory(t, p_nan, q, name="x")
    q_bad = q.copy()
    q_bad[2] = [1.0, 1.0, 0, 0]
    with pytest.raises(TrajectoryError, match=r"^x: pose 2 quat_wxyz has norm 1.41421356, expected a unit quaternion$"):
        Trajectory(t, p, q_bad, name="x")
    with pytest.raises(TrajectoryError, match=r"^x: pose 2 time 1.000000000 s is not after the previous one"):
        Trajectory([0.0, 1.0, 1.0], p, q, name="x")


def test_from_T_and_transformed_compose():
    tr = helix(20)
    T = lie.se3_exp(np.array([1.0, 2.0, 3.0, 0.1, -0.2, 0.3]))
    moved = tr.transformed(T)
    assert np.allclose(moved.T_WB, T @ tr.T_WB, atol=1e-12)
    back = Trajectory.from_T(tr.t_s, tr.T_WB)
    assert np.allclose(back.p_WB, tr.p_WB)
    assert np.allclose(back.R_WB, tr.R_WB, atol=1e-12)


# ---------------------------------------------------------------------------------- TUM
def test_tum_round_trip_keeps_nanosecond_stamps(tmp_path):
    tr = helix()
    f = tmp_path / "sub" / "est.tum"
    write_tum(f, tr)
    lines = f.read_text().splitlines()
    assert lines[0].startswith("#")
    first = lines[1].split()
    assert len(first) == 8 and len(first[0].split(".")[1]) == 9
    back = read_tum(f)
    assert np.array_equal(back.t_s, tr.t_s)  # 9 decimals identify every float64 stamp of 1.7e9 s
    assert np.allclose(back.p_WB, tr.p_WB, atol=1e-9)
    assert np.allclose(back.R_WB, tr.R_WB, atol=1e-8)
    assert back.name == str(f)


def test_tum_column_order_is_xyzw(tmp_path):
    f = tmp_path / "a.tum"
    s = np.sin(np.pi / 4)
    f.write_text(f"# comment\n\n1.5 1 2 3 0 0 {s} {s}\n2.5 1 2 4 0 0 0 1\n")
    tr = read_tum(f)
    assert np.allclose(tr.quat_wxyz[0], [s, 0, 0, s])
    assert np.allclose(tr.R_WB[0] @ [1, 0, 0], [0, 1, 0])
    assert np.array_equal(tr.t_s, [1.5, 2.5])


def test_tum_rounded_quaternion_is_renormalised(tmp_path):
    f = tmp_path / "a.tum"
    f.write_text("0 0 0 0 0 0 0.7071 0.7071\n1 0 0 0 0 0 0 1\n")
    tr = read_tum(f)
    assert abs(np.linalg.norm(tr.quat_wxyz[0]) - 1.0) < 1e-15


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ("0 0 0 0 0 0 0 1\n1 0 0 0 0 0 1\n", r"a\.tum: line 2: 7 fields, expected 8 \(TUM"),
        ("# head\n0 0 0 0 0 0 0 1\n1 0 zero 0 0 0 0 1\n", r"a\.tum: line 3: not a number in '1 0 zero"),
        ("0 0 0 0 0 0 0 1\n1 0 nan 0 0 0 0 1\n", r"a\.tum: line 2: NaN or infinite value, expected finite numbers"),
        ("0 0 0 0 0 0 0 1\n0 0 0 0 0 0 0 1\n", r"a\.tum: line 2: time 0\.000000000 s is not after"),
        ("0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 2\n", r"a\.tum: line 2: quaternion norm 2, expected a unit quaternion"),
        ("# only a comment\n", r"a\.tum: no poses"),
    ],
)
def test_tum_errors_name_file_and_line(tmp_path, body, message):
    f = tmp_path / "a.tum"
    f.write_text(body)
    with pytest.raises(TrajectoryError, match=message):
        read_tum(f)


def test_tum_missing_file(tmp_path):
    with pytest.raises(TrajectoryError, match=r"nope\.tum: no such file"):
        read_tum(tmp_path / "nope.tum")


# ---------------------------------------------------------------------------------- KITTI
def test_kitti_round_trip_with_and_without_times(tmp_path):
    tr = helix(30, t0=10.0)
    f, ft = tmp_path / "poses.txt", tmp_path / "times.txt"
    write_kitti(f, tr, times_path=ft)
    rows = np.loadtxt(f)
    assert rows.shape == (30, 12)
    assert np.allclose(rows[3].reshape(3, 4), tr.T_WB[3, :3, :])  # row-major [R | p]
    back = read_kitti(f, ft)
    assert np.allclose(back.t_s, tr.t_s, atol=1e-9)
    assert np.allclose(back.T_WB, tr.T_WB, atol=1e-8)
    idx = read_kitti(f)
    assert np.array_equal(idx.t_s, np.arange(30.0))
    arr = read_kitti(f, tr.t_s)
    assert np.array_equal(arr.t_s, tr.t_s)


def test_kitti_errors(tmp_path):
    f = tmp_path / "poses.txt"
    f.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n2 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(TrajectoryError, match=r"poses\.txt: line 2: the 3x3 part is not a rotation matrix"):
        read_kitti(f)
    f.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")
    ft = tmp_path / "times.txt"
    ft.write_text("0\n1\n")
    with pytest.raises(TrajectoryError, match=r"times\.txt: 2 times, expected 1"):
        read_kitti(f, ft)


# ---------------------------------------------------------------------------------- constructors
def test_from_poses_converts_ns_to_seconds():
    poses = [
        Pose(t_ns=1_000_000_000 * k + 5, quat_wxyz=np.array([1.0, 0, 0, 0]), p_WB=np.array([k, 0.0, 0.0]))
        for k in range(4)
    ]
    tr = from_poses(poses)
    assert np.allclose(tr.t_s, [1.000000005 * 0 + 5e-9, 1.000000005, 2.000000005, 3.000000005], atol=1e-12)
    assert np.array_equal(tr.p_WB[:, 0], [0, 1, 2, 3])


class _FakeLog:
    path = "fake_run"

    def __init__(self, msgs):
        self._msgs = msgs
        self.asked = None

    def messages(self, types=None, start_ns=None, end_ns=None):
        self.asked = types
        return iter(self._msgs)


def test_ground_truth_from_log_object():
    poses = [
        Pose(t_ns=10_000_000 * k, quat_wxyz=np.array([1.0, 0, 0, 0]), p_WB=np.array([0.1 * k, 0, 0])) for k in range(5)
    ]
    log = _FakeLog(poses)
    tr = ground_truth_from_log(log)
    assert log.asked == {Pose}
    assert len(tr) == 5 and np.isclose(path_length_m(tr), 0.4)
    with pytest.raises(
        TrajectoryError,
        match=r"^fake_run:/ground_truth/pose: no ground truth poses \(simulated logs only carry /ground_truth/pose\)$",
    ):
        ground_truth_from_log(_FakeLog([]))


def test_ground_truth_from_log_packs_many_poses_in_chunks_and_sorts(caplog):
    n = 20_000  # more than one chunk
    order = np.random.default_rng(0).permutation(n)
    poses = [
        Pose(t_ns=1_000_000 * int(k), quat_wxyz=np.array([1.0, 0, 0, 0]), p_WB=np.array([float(k), 0, 0]))
        for k in order
    ]
    poses.append(Pose(t_ns=1_000_000 * 5, quat_wxyz=np.array([1.0, 0, 0, 0]), p_WB=np.array([-1.0, 0, 0])))
    tr = ground_truth_from_log(_FakeLog(poses))
    assert len(tr) == n
    assert np.array_equal(tr.p_WB[:, 0], np.arange(n, dtype=float))  # sorted, first of the repeated stamp kept
    assert np.allclose(tr.t_s, np.arange(n) * 1e-3)
    assert "1 ground truth poses repeat a stamp" in caplog.text


def test_ground_truth_from_a_written_log(tmp_path):
    try:
        from pipeodo.services import io

        io.open_log, io.LogWriter  # noqa: B018 - lazy attributes of pipeodo.services.io
    except ImportError:
        pytest.skip("pipeodo.services.io has no log reader yet")
    from pipeodo.core.config import load_robot

    tr = helix(50, t0=100.0)
    out = tmp_path / "run"
    with io.LogWriter(out, load_robot(None)) as w:
        for k in range(len(tr)):
            w.write(Pose(t_ns=int(round(tr.t_s[k] * 1e9)), quat_wxyz=tr.quat_wxyz[k], p_WB=tr.p_WB[k]))
    got = ground_truth_from_log(out)
    assert len(got) == 50
    assert np.allclose(got.t_s, tr.t_s, atol=1e-9)
    assert np.allclose(got.p_WB, tr.p_WB, atol=1e-9)
    assert np.allclose(got.R_WB, tr.R_WB, atol=1e-9)


# ---------------------------------------------------------------------------------- geometry
def test_path_length_of_a_polygon_and_cumulative_distance():
    n = 1000
    a = np.linspace(0, 2 * np.pi, n)
    p = np.column_stack([3 * np.cos(a), 3 * np.sin(a), np.zeros(n)])
    tr = Trajectory(np.arange(n, dtype=float), p, np.tile([1.0, 0, 0, 0], (n, 1)))
    chord = 2 * 3 * np.sin(np.pi / (n - 1))
    assert np.isclose(path_length_m(tr), (n - 1) * chord, rtol=1e-12)
    d = distance_travelled(tr)
    assert d[0] == 0.0 and np.isclose(d[-1], path_length_m(tr)) and np.all(np.diff(d) > 0)
    assert np.isclose(d[(n - 1) // 2], (n - 1) // 2 * chord)


def test_interpolate_linear_positions_and_slerp():
    yaw = np.array([0.0, 1.0, 2.5])
    q = lie.R_to_quat_wxyz(lie.so3_exp(np.column_stack([0 * yaw, 0 * yaw, yaw])))
    tr = Trajectory([0.0, 1.0, 2.0], [[0, 0, 0], [1, 0, 0], [1, 2, 0]], q)
    out = interpolate(tr, [0.0, 0.25, 1.0, 1.5, 2.0])
    assert np.allclose(out.p_WB, [[0, 0, 0], [0.25, 0, 0], [1, 0, 0], [1, 1, 0], [1, 2, 0]])
    yaw_out = lie.so3_log(out.R_WB)[:, 2]
    assert np.allclose(yaw_out, [0.0, 0.25, 1.0, 1.75, 2.5], atol=1e-12)
    # slerp takes the short way across q / -q
    tr2 = Trajectory([0.0, 1.0], np.zeros((2, 3)), np.vstack([q[0], -q[1]]))
    assert np.isclose(lie.so3_log(tr2.interpolate([0.5]).R_WB)[0, 2], 0.5)
    with pytest.raises(TrajectoryError, match=r"interpolation times \[2\.500000000, 2\.500000000\] s leave"):
        interpolate(tr, [2.5])
