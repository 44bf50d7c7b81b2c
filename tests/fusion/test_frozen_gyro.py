"""Frozen gyro axes (fusion.frozen_gyro): held at the recent mean rate, attitude widened on those axes only."""

import numpy as np

from fusion.frozen_gyro import FREEZE_HOLD_S, FREEZE_TURN_Q, FrozenGyroHold
from fusion.imu_buffer import ImuBuffer
from pipeodo.core.lie import so3_exp


def _buffer(rate_hz=200.0, seconds=2.0):
    b = ImuBuffer()
    rng = np.random.default_rng(0)
    for k in range(int(rate_hz * seconds)):
        t = k / rate_hz
        g = np.array([0.13, -0.02, 0.05]) + 0.18 * np.sin(2 * np.pi * 14 * t) + rng.normal(0, 3e-3, 3)
        b.append(t, *g, 0.0, 0.0, 9.81)
    return b


def test_frozen_axes_read_the_recent_mean_and_only_their_attitude_widens():
    b = _buffer()
    P = np.eye(15) * 1e-6
    hold = FrozenGyroHold(None)
    vals = (9.0, 9.0, 9.0, 0.1, 0.2, 9.8)  # a frozen vibration peak on every gyro axis
    out = hold.apply(vals, 0b101, b, P, slice(0, 3), 1.0 / 200.0)  # gx, gz frozen; gy good
    i0 = int(np.searchsorted(b.t[:b.n], b.t[b.n - 1] - FREEZE_HOLD_S))
    mean = b.g[i0:b.n].mean(axis=0)
    assert abs(mean[0] - 0.13) < 0.01  # the vibration averages out over the window
    assert out == (mean[0], 9.0, mean[2], 0.1, 0.2, 9.8)
    dq = FREEZE_TURN_Q / 200.0
    np.testing.assert_allclose(np.diag(P)[:3], [1e-6 + dq, 1e-6, 1e-6 + dq])
    assert np.allclose(P, P.T) and np.all(np.diag(P)[3:] == 1e-6)
    hold.apply(vals, 0b101, _buffer(seconds=3.0), P, slice(0, 3), 1.0 / 200.0)
    assert hold.hold_I[0] == mean[0]  # one freeze holds one value
    hold.reset()
    assert hold.hold_I is None


def test_a_rotated_imu_holds_in_its_own_axes_and_widens_in_the_body_axes():
    R_BI = so3_exp(np.array([0.4, -1.2, 0.7]))
    b = _buffer()  # the buffer is in B's axes
    P = np.zeros((15, 15))
    hold = FrozenGyroHold(R_BI)
    out = hold.apply((9.0, 9.0, 9.0, 0.0, 0.0, 9.8), 0b010, b, P, slice(0, 3), 0.01)
    i0 = int(np.searchsorted(b.t[:b.n], b.t[b.n - 1] - FREEZE_HOLD_S))
    w_I = R_BI.T @ b.g[i0:b.n].mean(axis=0)
    assert out[1] == w_I[1] and out[0] == 9.0 and out[2] == 9.0
    e_y = R_BI[:, 1]  # the frozen I axis in B
    np.testing.assert_allclose(P[:3, :3], np.outer(e_y, e_y) * FREEZE_TURN_Q * 0.01, atol=1e-15)
