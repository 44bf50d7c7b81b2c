"""Dead-reckoning bridges over bends: the filter's correction step leaves the bend's shape."""

import numpy as np
import pytest

from mapping.bend_bridge import BendBridgeError, bridge_bends
from pipeodo.core.lie import R_to_quat_wxyz, so3_exp
from pipeodo.core.trajectory import Trajectory


def _arc_run(rate=200.0, v=0.2):
    """Straight 2 m, a 45-deg bend of radius 0.457 m, straight 2 m, at v m/s: truth."""
    rb, ang = 0.457, np.pi / 4
    L1, L2, L3 = 2.0, rb * ang, 2.0
    s = np.arange(0.0, L1 + L2 + L3, v / rate)
    yaw = np.clip((s - L1) / rb, 0.0, ang)
    x = np.where(s < L1, s, 0.0)
    y = np.zeros_like(s)
    inb = (s >= L1) & (s < L1 + L2)
    x[inb] = L1 + rb * np.sin(yaw[inb])
    y[inb] = rb * (1 - np.cos(yaw[inb]))
    after = s >= L1 + L2
    x[after] = L1 + rb * np.sin(ang) + (s[after] - L1 - L2) * np.cos(ang)
    y[after] = rb * (1 - np.cos(ang)) + (s[after] - L1 - L2) * np.sin(ang)
    p = np.stack([x, y, np.zeros_like(s)], 1)
    q = R_to_quat_wxyz(np.stack([so3_exp(np.array([0.0, 0.0, a])) for a in yaw]))
    return s / v + 100.0, s, p, q, (L1 / v + 100.0, (L1 + L2) / v + 100.0)


def test_a_correction_step_inside_the_bend_is_taken_out_and_the_shape_kept():
    t, s, p, q, (tb0, tb1) = _arc_run()
    est = p.copy()
    step = np.array([0.0, 0.0, 0.3])  # the filter corrects its vertical by 0.3 m during the bend
    ramp = np.clip((t - (tb0 + 0.5)) / 1.0, 0.0, 1.0)[:, None]
    est += ramp * step
    traj = Trajectory(t_s=t, p_WB=est, quat_wxyz=q)
    d_t = np.arange(t[0], t[-1] + 1e-9, 0.02)
    d = np.interp(d_t, t, s) * 1.01  # the encoder reads 1 % long
    out, bridges = bridge_bends(traj, [(tb0 - 0.5, tb1 + 0.5)], d_t, d)
    assert len(bridges) == 1
    np.testing.assert_allclose(bridges[0].jump_W, step, atol=0.02)
    # before the span untouched; the bridge and what follows it are the truth up to the encoder's 1 %
    np.testing.assert_array_equal(out.p_WB[t < tb0 - 0.5], est[t < tb0 - 0.5])
    err = np.linalg.norm(out.p_WB - p, axis=1)
    assert err[(t > tb0 - 0.5) & (t < tb1 + 0.5)].max() < 0.01  # was 0.3 m
    assert np.abs(np.diff(out.p_WB, axis=0)).max() < 0.002  # no step anywhere (1 mm per sample at 0.2 m/s)
    np.testing.assert_array_equal(out.quat_wxyz, traj.quat_wxyz)


def test_spans_without_distance_are_left_and_bad_distance_is_refused():
    t, s, p, q, (tb0, tb1) = _arc_run()
    traj = Trajectory(t_s=t, p_WB=p, quat_wxyz=q)
    d_t = np.arange(t[0], tb0, 0.02)  # the encoder stops before the bend
    out, bridges = bridge_bends(traj, [(tb0, tb1)], d_t, np.interp(d_t, t, s))
    assert bridges == [] and out is traj
    gap_t = np.concatenate([np.arange(t[0], tb0, 0.02), np.arange(tb1, t[-1], 0.02)])  # 2-s gap
    out, bridges = bridge_bends(traj, [(tb0 - 0.1, tb1 + 0.1)], gap_t, np.interp(gap_t, t, s))
    assert bridges == []
    with pytest.raises(BendBridgeError, match="strictly increasing"):
        bridge_bends(traj, [(tb0, tb1)], [1.0, 1.0, 2.0], [0.0, 0.1, 0.2])
    with pytest.raises(BendBridgeError, match="differ in length"):
        bridge_bends(traj, [(tb0, tb1)], [1.0, 2.0], [0.0])
