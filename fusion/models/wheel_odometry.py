"""Wheel odometry twist (nav_msgs/Odometry or TwistWithCovarianceStamped of a robot that publishes one).

The twist is the linear velocity of the origin of frame O (the message's ``child_frame_id``),
expressed in O; O sits at ``T_BO`` in the body frame (``robot.wheel_odometry.T_BO``):

    h(x) = R_BO^T (R_WB^T v_W + w_B x t_BO),    w_B = w_m - b_g

with ``w_B`` the bias-corrected gyro rate near the stamp, which the caller provides (the sigma
points' gyro-bias errors enter it too). R is the linear 3x3 block of the message covariance (in O),
floored at ``velocity_sigma_floor_m_s`` so that a zero covariance, common in bags, does not make the
update singular. The angular part duplicates the gyro and is not fused. With ``T_BO`` = identity the
model is ``h = R_WB^T v_W``, the linear part of :class:`pipeodo.core.types.TwistMeasurement` ``v_B``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from fusion.errors import EstimatorError
from fusion.models._kinematics import body_velocity
from fusion.models.measurement import Measurement, ModelOutput, Rejection
from fusion.state import EBG
from pipeodo.core.config import WheelOdometryConfig
from pipeodo.core.types import TwistMeasurement


@njit(cache=True)
def residual(x, X, z, params):
    """Y[i] = z - R_BO^T (v_B,i + (w_B - db_g,i) x t_BO); params = [R_BO row-major (9), w_B (3), t_BO (3)],
    or fewer values for O = B (``Y[i] = z - v_B,i``)."""
    N = X.shape[0]
    Y = np.empty((N, 3))
    E = np.empty((3, 3))
    vb = np.empty(3)
    if params.shape[0] < 15:
        for i in range(N):
            body_velocity(x, X[i], E, vb)
            for a in range(3):
                Y[i, a] = z[a] - vb[a]
        return Y
    tx, ty, tz = params[12], params[13], params[14]
    for i in range(N):
        body_velocity(x, X[i], E, vb)
        wx = params[9] - X[i, EBG]
        wy = params[10] - X[i, EBG + 1]
        wz = params[11] - X[i, EBG + 2]
        ux = vb[0] + wy * tz - wz * ty
        uy = vb[1] + wz * tx - wx * tz
        uz = vb[2] + wx * ty - wy * tx
        for a in range(3):
            Y[i, a] = z[a] - (params[a] * ux + params[3 + a] * uy + params[6 + a] * uz)
    return Y


class WheelOdometryModel:
    """cfg: the robot's ``[wheel_odometry]`` section (extrinsic ``T_BO``, covariance floor)."""

    name = "wheel_odometry"
    dim = 3

    def __init__(self, cfg: WheelOdometryConfig | None = None):
        cfg = cfg if cfg is not None else WheelOdometryConfig()
        self.cfg = cfg
        self.floor = cfg.velocity_sigma_floor_m_s ** 2
        T = np.asarray(cfg.T_BO.matrix(), dtype=np.float64)
        self.R_BO = T[:3, :3].copy()
        self.t_BO = T[:3, 3].copy()
        self.has_lever_arm = bool(np.any(self.t_BO != 0.0))
        self.is_body = not self.has_lever_arm and bool(np.array_equal(self.R_BO, np.eye(3)))  # O = B
        self._params = np.zeros(1) if self.is_body else np.concatenate([self.R_BO.ravel(), np.zeros(3), self.t_BO])

    def measurement(self, m: TwistMeasurement, w_B: np.ndarray | None = None) -> ModelOutput:
        """The linear twist as a velocity measurement of O's origin, or Rejection('nonfinite').

        w_B: bias-corrected gyro rate near the stamp (rad/s, B); needed when ``T_BO`` has a lever arm."""
        z = np.asarray(m.v_B, dtype=np.float64).reshape(3)
        C = np.asarray(m.covariance, dtype=np.float64)
        R = 0.5 * (C[:3, :3] + C[:3, :3].T) if C.shape == (6, 6) else np.zeros((3, 3))
        R = R + np.eye(3) * self.floor
        if not (np.all(np.isfinite(z)) and np.all(np.isfinite(R))):
            return Rejection("nonfinite")
        if self.is_body:
            return Measurement(residual, z, R, self._params)
        params = self._params.copy()
        if w_B is not None:
            params[9:12] = np.asarray(w_B, dtype=np.float64).reshape(3)
        elif self.has_lever_arm:
            raise EstimatorError(f"wheel odometry: robot.wheel_odometry.T_BO has a lever arm {tuple(self.t_BO)} m, "
                                 "so the measurement needs the body rate w_B near the stamp (got None)")
        return Measurement(residual, z, R, params)
