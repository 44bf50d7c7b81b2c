"""Wheel odometry twist (nav_msgs/Odometry of a robot that already publishes one).

``h(x) = R_WB^T v_W`` (the linear part of :class:`pipeodo.core.types.TwistMeasurement` ``v_B``) with
R the linear 3x3 block of the message covariance (floored so that a zero covariance, common in
bags, does not make the update singular). The angular part duplicates the gyro and is not fused.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from fusion.models._kinematics import body_velocity
from fusion.models.measurement import Measurement, ModelOutput, Rejection
from pipeodo.core.types import TwistMeasurement


@njit(cache=True)
def residual(x, X, z, params):
    N = X.shape[0]
    Y = np.empty((N, 3))
    E = np.empty((3, 3))
    vb = np.empty(3)
    for i in range(N):
        body_velocity(x, X[i], E, vb)
        for a in range(3):
            Y[i, a] = z[a] - vb[a]
    return Y


class WheelOdometryModel:
    name = "wheel_odometry"
    dim = 3

    def __init__(self, floor_sigma_m_s: float = 0.01):
        self.floor = floor_sigma_m_s ** 2
        self.params = np.zeros(1)

    def measurement(self, m: TwistMeasurement) -> ModelOutput:
        """The linear twist as a body-velocity measurement, or Rejection('nonfinite')."""
        z = np.asarray(m.v_B, dtype=np.float64).reshape(3)
        C = np.asarray(m.covariance, dtype=np.float64)
        R = 0.5 * (C[:3, :3] + C[:3, :3].T) if C.shape == (6, 6) else np.zeros((3, 3))
        R = R + np.eye(3) * self.floor
        if not (np.all(np.isfinite(z)) and np.all(np.isfinite(R))):
            return Rejection("nonfinite")
        return Measurement(residual, z, R, self.params)
