"""Non-holonomic constraint: a crawler in a pipe neither slides sideways nor jumps.

The point of the body on the pipe axis, a = p + R (0, 0, d) (d = ``robot.crawler.axis_offset_m``),
moves along the pipe only: its body-frame velocity v_B + w_B x (0, 0, d) has no y or z part, so

    h(x) = (R_WB^T v_W)[y, z] = (d w_x, 0)

where w_x is the roll rate about the pipe axis (gyro minus bias, averaged over ``window_s`` so
that the body's fast rocking on its suspension, which turns it about B rather than about the axis,
averages out). A crawler drifting around the pipe (the simulator's 4 deg roll wander at 30 mm
offset) thus moves its IMU sideways on a circle about the axis instead of being held on a line.
Noise ``robot.filter.nonholonomic_sigma_m_s`` (it also absorbs the lever arm between the IMU and
the wheel contact in bends). Applied at the encoder rate.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from fusion.models._kinematics import body_velocity
from fusion.models.measurement import Measurement


@njit(cache=True)
def residual(x, X, z, params):
    N = X.shape[0]
    Y = np.empty((N, 2))
    E = np.empty((3, 3))
    vb = np.empty(3)
    for i in range(N):
        body_velocity(x, X[i], E, vb)
        Y[i, 0] = z[0] - vb[1]
        Y[i, 1] = z[1] - vb[2]
    return Y


class NonholonomicModel:
    name = "nonholonomic"
    dim = 2

    def __init__(self, sigma_m_s: float, axis_offset_m: float = 0.0, window_s: float = 0.5):
        if not (np.isfinite(axis_offset_m) and axis_offset_m >= 0.0):
            raise ValueError(f"nonholonomic: axis_offset_m must be a finite distance >= 0 (got {axis_offset_m})")
        self.axis_offset_m = float(axis_offset_m)
        self.window_s = float(window_s)
        self.R = np.eye(2) * sigma_m_s ** 2
        self.params = np.zeros(1)

    def measurement(self, roll_rate_rad_s: float = 0.0) -> Measurement:
        """The constraint for a roll rate about the pipe axis (body x), rad/s."""
        return Measurement(residual, np.array([self.axis_offset_m * float(roll_rate_rad_s), 0.0]), self.R, self.params)
