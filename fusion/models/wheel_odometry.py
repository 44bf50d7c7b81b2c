"""Wheel odometry twist (nav_msgs/Odometry or TwistWithCovarianceStamped of a robot that publishes one).

The twist is the linear velocity of the origin of frame O (the message's ``child_frame_id``),
expressed in O; O sits at ``T_BO`` in the body frame (``robot.wheel_odometry.T_BO``):

    h(x) = R_BO^T (R_WB^T v_W + w_B x t_BO) / s_w,    w_B = w_m - b_g

with ``w_B`` the bias-corrected gyro rate near the stamp, which the caller provides (the sigma
points' gyro-bias errors enter it too), and ``s_w`` the speed-scale state when the filter carries one
(the compiled residual and its params: :mod:`fusion.models.wheel_speed_scale`). R is the linear 3x3
block of the message covariance (in O), floored at ``velocity_sigma_floor_m_s`` so that a zero
covariance, common in bags, does not make the update singular. The angular part duplicates the gyro
and is not fused. With ``T_BO`` = identity and no scale state the model is ``h = R_WB^T v_W``, the
linear part of :class:`pipeodo.core.types.TwistMeasurement` ``v_B`` (the velocity of O's origin in O).
"""

from __future__ import annotations

import numpy as np

from fusion.errors import EstimatorError
from fusion.models.measurement import Measurement, ModelOutput, Rejection
from fusion.models.wheel_speed_scale import residual, twist_params
from pipeodo.core.config import WheelOdometryConfig
from pipeodo.core.types import TwistMeasurement


class WheelOdometryModel:
    """cfg: the robot's ``[wheel_odometry]`` section (extrinsic ``T_BO``, covariance floor);
    scale_index: nominal index of the speed-scale state (-1: none)."""

    name = "wheel_odometry"
    dim = 3

    def __init__(self, cfg: WheelOdometryConfig | None = None, scale_index: int = -1):
        cfg = cfg if cfg is not None else WheelOdometryConfig()
        self.cfg = cfg
        self.floor = cfg.velocity_sigma_floor_m_s ** 2
        self.T_BO = np.asarray(cfg.T_BO.matrix(), dtype=np.float64)
        self.t_BO = self.T_BO[:3, 3].copy()
        self.has_lever_arm = bool(np.any(self.t_BO != 0.0))
        self.scale_index = int(scale_index)

    def measurement(self, m: TwistMeasurement, w_B: np.ndarray | None = None) -> ModelOutput:
        """The linear twist as a velocity measurement of O's origin, or Rejection('nonfinite').

        w_B: bias-corrected gyro rate near the stamp (rad/s, B); needed when ``T_BO`` has a lever arm."""
        z = np.asarray(m.v_B, dtype=np.float64).reshape(3)
        C = np.asarray(m.covariance, dtype=np.float64)
        R = 0.5 * (C[:3, :3] + C[:3, :3].T) if C.shape == (6, 6) else np.zeros((3, 3))
        R = R + np.eye(3) * self.floor
        if not (np.all(np.isfinite(z)) and np.all(np.isfinite(R))):
            return Rejection("nonfinite")
        if w_B is None:
            if self.has_lever_arm:
                raise EstimatorError(f"wheel odometry: robot.wheel_odometry.T_BO has a lever arm {tuple(self.t_BO)} m, "
                                     "so the measurement needs the body rate w_B near the stamp (got None)")
            w_B = np.zeros(3)
        return Measurement(residual, z, R, twist_params(self.scale_index, self.T_BO, w_B))
