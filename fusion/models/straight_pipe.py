"""Straight-pipe constraint: between elbows the pipe is straight, so the crawler's direction of
travel and its lateral position across the pipe stay what they were where the straight began.

When the pitch/yaw rate (gyro minus bias, averaged over ``window_s``) has stayed below
``enter_rad_s`` for ``settle_s``, the filter clones the pose (R_c, p_c) into its clone slot
(stochastic cloning: the clone carries its cross-covariance with the state, so the constraint
is consistent). While the straight lasts:

    h(x) = [ (R e_x) . (R_c e_y),  (R e_x) . (R_c e_z),          heading/pitch against the clone
             (a - a_c) . (R_c e_y), (a - a_c) . (R_c e_z) ] = 0   lateral offset against the clone

with a = p + R (0, 0, d) the point of the body on the pipe axis (d = ``axis_offset_m``: the
crawler's z axis points from the wall to the axis). Roll about the pipe axis is free: the crawler
wanders around the pipe, and as it rolls by phi its body origin moves d sin(phi) sideways while
``a`` stays on the axis (d = 0 holds the body origin itself, which is then off by the roll wander
times d: 2 mm for 4 deg at 30 mm). Noise: ``sigma_dir`` (pitch/yaw vibration of the body, both
ends) and ``sigma_lat`` (what moves ``a`` off the line: roll wobble about the contact line, an
error in ``d`` times the roll, joint offsets). An elbow ends the straight: a rate above ``exit_rad_s`` over a short
window, or a direction residual above ``exit_angle_rad``; updates are skipped whenever the short
window shows any turning. This makes gyro bias (pitch/yaw axes) observable between elbows,
which IMU + encoder alone cannot, and is what keeps the heading between elbows.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from fusion._so3 import exp3
from fusion.models.measurement import Measurement
from fusion.state import EP, ETH, NP, NR, Layout, clone_pose


@njit(cache=True)
def residual(x, X, z, params):
    """params = [nominal offset of the clone, error offset of the clone, axis offset d (m)]."""
    N = X.shape[0]
    xa = int(params[0])
    ea = int(params[1])
    d = params[2]
    Y = np.empty((N, 4))
    E = np.empty((3, 3))
    R = x[NR:NR + 9].reshape(3, 3)
    Rc = x[xa:xa + 9].reshape(3, 3)
    for i in range(N):
        Xi = X[i]
        exp3(Xi[ETH], Xi[ETH + 1], Xi[ETH + 2], E)
        Ri = R @ E
        exp3(Xi[ea], Xi[ea + 1], Xi[ea + 2], E)
        Rci = Rc @ E
        dpx = x[NP] + Xi[EP] - x[xa + 9] - Xi[ea + 3] + d * (Ri[0, 2] - Rci[0, 2])
        dpy = x[NP + 1] + Xi[EP + 1] - x[xa + 10] - Xi[ea + 4] + d * (Ri[1, 2] - Rci[1, 2])
        dpz = x[NP + 2] + Xi[EP + 2] - x[xa + 11] - Xi[ea + 5] + d * (Ri[2, 2] - Rci[2, 2])
        Y[i, 0] = z[0] - (Ri[0, 0] * Rci[0, 1] + Ri[1, 0] * Rci[1, 1] + Ri[2, 0] * Rci[2, 1])
        Y[i, 1] = z[1] - (Ri[0, 0] * Rci[0, 2] + Ri[1, 0] * Rci[1, 2] + Ri[2, 0] * Rci[2, 2])
        Y[i, 2] = z[2] - (dpx * Rci[0, 1] + dpy * Rci[1, 1] + dpz * Rci[2, 1])
        Y[i, 3] = z[3] - (dpx * Rci[0, 2] + dpy * Rci[1, 2] + dpz * Rci[2, 2])
    return Y


class StraightPipeModel:
    name = "straight_pipe"
    dim = 4

    def __init__(self, layout, *, axis_offset_m: float = 0.0, sigma_dir_rad: float = 4e-3, sigma_lat_m: float = 0.01,
                 window_s: float = 0.5,
                 short_window_s: float = 0.25, enter_rad_s: float = 0.02, exit_rad_s: float = 0.05,
                 exit_angle_rad: float = 0.02, settle_s: float = 1.0, period_s: float = 0.2):
        self.layout = layout
        cn = layout.nominal_clone(0)
        ce = layout.clone(0)
        self.xa, self.ea = cn.start, ce.start
        if not (np.isfinite(axis_offset_m) and axis_offset_m >= 0.0):
            raise ValueError(f"straight pipe: axis_offset_m must be a finite distance >= 0 (got {axis_offset_m})")
        self.params = np.array([float(self.xa), float(self.ea), float(axis_offset_m)])
        self.z = np.zeros(4)
        self.R = np.diag([sigma_dir_rad ** 2, sigma_dir_rad ** 2, sigma_lat_m ** 2, sigma_lat_m ** 2])
        self.window_s, self.short_window_s = window_s, short_window_s
        self.enter, self.exit, self.exit_angle = enter_rad_s, exit_rad_s, exit_angle_rad
        self.settle_s, self.period_s = settle_s, period_s
        # state (snapshot/restore)
        self.active = False
        self.quiet_since = np.inf
        self.last_update_t = -np.inf
        self.last_check_t = -np.inf
        self.t_begin = 0.0
        self.segments = 0

    def snapshot(self):
        return (self.active, self.quiet_since, self.last_update_t, self.last_check_t, self.t_begin, self.segments)

    def restore(self, s) -> None:
        self.active, self.quiet_since, self.last_update_t, self.last_check_t, self.t_begin, self.segments = s

    @staticmethod
    def turn_rate(gyro_B: np.ndarray, b_g: np.ndarray) -> float:
        """|mean pitch/yaw rate| over the samples (bias removed)."""
        if gyro_B.shape[0] == 0:
            return np.inf
        m = gyro_B[:, 1:3].mean(axis=0) - b_g[1:3]
        return float(np.hypot(m[0], m[1]))

    def clone(self, x: np.ndarray, P: np.ndarray) -> None:
        """Copy the current pose into the clone slot, with its covariance and cross-covariances."""
        clone_pose(x, P, self.xa, self.ea)

    def release(self, P: np.ndarray) -> None:
        c = slice(self.ea, self.ea + 6)
        P[c, :] = 0.0
        P[:, c] = 0.0
        P[c, c] = np.eye(6) * 1e-10

    def direction_residual(self, x: np.ndarray) -> float:
        R = x[Layout.nominal_R].reshape(3, 3)
        Rc = x[self.xa:self.xa + 9].reshape(3, 3)
        return float(np.hypot(R[:, 0] @ Rc[:, 1], R[:, 0] @ Rc[:, 2]))

    def step(self, t: float, x: np.ndarray, P: np.ndarray, rate_long: float, rate_short: float):
        """Advance the state machine; returns True when an update is due now."""
        if self.active:
            if rate_short > self.exit or self.direction_residual(x) > self.exit_angle:
                self.active = False
                self.release(P)
                self.quiet_since = np.inf
                return False
            if rate_short > self.enter:
                return False
            self.last_update_t = t
            return True
        if rate_long < self.enter:
            if not np.isfinite(self.quiet_since):
                self.quiet_since = t
            if t - self.quiet_since >= self.settle_s:
                self.active = True
                self.segments += 1
                self.t_begin = t
                self.clone(x, P)
                self.last_update_t = t
        else:
            self.quiet_since = np.inf
        return False

    def measurement(self) -> Measurement:
        """The constraint h(x) = 0 against the clone."""
        return Measurement(residual, self.z, self.R, self.params)
