"""Elbows from the trajectory's heading change, truth from the centreline geometry."""

import numpy as np
import pytest
from test_profile_synth import PipeSpec, make_pipe_run

from mapping.elbows import ElbowParams, detect_elbows, detect_elbows_on_path
from mapping.profile import compute_profile


def _run(**kw):
    spec = PipeSpec(
        **{
            "start_m": 105.0,
            "end_m": 128.0,
            "points_per_ring": 8,
            "step_at_m": None,
            "bump_at_m": None,
            "stop_at_m": None,
            **kw,
        }
    )
    return make_pipe_run(spec)


@pytest.mark.parametrize(
    "angle,left,noise",
    [(45.0, True, 0.0), (45.0, True, 1e-3), (90.0, False, 2e-3), (22.5, True, 1e-3), (11.25, False, 5e-4)],
)
def test_elbow_angle_and_midpoint_chainage(angle, left, noise):
    run = _run(elbow_angle_deg=angle, elbow_left=left, pose_noise_m=noise)
    found = detect_elbows(run.traj, start_chainage_m=105.0)
    assert len(found) == 1
    e = found[0]
    assert abs(e.chainage_m - 117.04) < 0.3
    assert abs(e.angle_deg - angle) < 2.0
    assert e.turn == ("left" if left else "right")
    assert e.confidence > 0.9
    assert e.start_m < e.chainage_m < e.end_m
    assert abs(e.chainage_ft - e.chainage_m / 0.3048) < 1e-9


def test_straight_noisy_path_has_no_elbow():
    run = _run(elbow_at_m=None, pose_noise_m=2e-3)
    assert detect_elbows(run.traj, start_chainage_m=105.0) == []


def test_two_close_turns_merge_into_one_elbow_and_far_ones_do_not():
    ds = 0.02
    s = np.arange(0.0, 30.0, ds)

    def path(turns):  # turns: (chainage, angle_deg, length_m) of constant-curvature arcs in the plane
        kappa = np.zeros_like(s)
        for at, ang, length in turns:
            kappa[np.abs(s - at) < length / 2] = np.radians(ang) / length
        heading = np.cumsum(kappa) * ds
        p = np.cumsum(np.stack([np.cos(heading), np.sin(heading), np.zeros_like(s)], 1), axis=0) * ds
        return p

    merged = detect_elbows_on_path(s, path([(10.0, 22.5, 0.3), (10.6, 22.5, 0.3)]))
    assert len(merged) == 1
    assert abs(merged[0].angle_deg - 45.0) < 1.0
    assert abs(merged[0].chainage_m - 10.3) < 0.1  # half the total turn is done between the two
    apart = detect_elbows_on_path(s, path([(8.0, 30.0, 0.4), (20.0, -60.0, 0.5)]))
    assert [round(e.angle_deg) for e in apart] == [30, 60]
    assert [e.turn for e in apart] == ["left", "right"]
    assert abs(apart[1].chainage_m - 20.0) < 0.05


def test_vertical_bend_is_up_or_down():
    ds = 0.02
    s = np.arange(0.0, 12.0, ds)
    kappa = np.where(np.abs(s - 6.0) < 0.25, np.radians(30.0) / 0.5, 0.0)
    pitch = np.cumsum(kappa) * ds
    p = np.cumsum(np.stack([np.cos(pitch), np.zeros_like(s), np.sin(pitch)], 1), axis=0) * ds
    (e,) = detect_elbows_on_path(s, p)
    assert e.turn == "up" and abs(e.angle_deg - 30.0) < 1.0
    assert ElbowParams().min_angle_deg == 5.0


def test_profile_and_elbow_chainages_agree():
    run = _run(stop_at_m=110.0)
    prof = compute_profile(run.rings, run.traj, 0.3048, start_chainage_m=105.0)
    assert np.abs(prof.chainage_m - run.ring_chainage_m).max() < 0.02
    (e,) = detect_elbows(run.traj, start_chainage_m=105.0)
    assert abs(e.chainage_m - 117.04) < 0.05


def test_midpoint_from_the_attitude_when_the_position_path_lags():
    """An estimated position path turns late (it integrates a velocity the filter corrects after
    the gyro has turned); the body's attitude follows the gyro: the midpoint comes from it."""
    from mapping.elbows import path_on_chainage
    from pipeodo.core.lie import R_to_quat_wxyz
    from pipeodo.core.trajectory import Trajectory

    ds = 0.02
    s = np.arange(0.0, 30.0, ds)

    def heading_at(x):
        return np.radians(45.0) * np.clip((x - 11.82) / 0.36, 0.0, 1.0)  # 45 degrees over 0.36 m at 12 m

    heading = heading_at(s)
    path_heading = heading_at(s - 0.3)  # the position path turns 0.3 m late
    p = np.cumsum(np.stack([np.cos(path_heading), np.sin(path_heading), np.zeros_like(s)], 1), axis=0) * ds
    c, sn = np.cos(heading), np.sin(heading)
    R = np.zeros((s.size, 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -sn, sn, c, 1.0
    traj = Trajectory(s / 0.2, p, R_to_quat_wxyz(R), name="estimate")
    with_attitude = detect_elbows(traj)
    positions_only = detect_elbows_on_path(*path_on_chainage(traj))
    assert len(with_attitude) == 1 and len(positions_only) == 1
    assert abs(with_attitude[0].chainage_m - 12.0) < 0.03
    assert abs(positions_only[0].chainage_m - 12.3) < 0.03
