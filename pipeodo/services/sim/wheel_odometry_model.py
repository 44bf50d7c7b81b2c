"""Wheel odometry as a robot publishes it (nav_msgs/Odometry twist): true motion -> TwistMeasurement.

At ``robot.wheel_odometry.rate_hz`` (samples ``k / rate`` from the log start) the twist of frame O
(``T_BO``: p_B = R_BO p_O + t_BO; ROS child_frame_id) in O's axes:

    v_O = R_BO^T (R_WB^T v_W + w_B x t_BO) * (1 + scale_error) * slip + n_v
    w_O = R_BO^T w_B + n_w

``slip`` = wheel speed / true forward speed of B, > 1 inside the wheels' slip bursts (the slip
process of the motion, :func:`pipeodo.services.sim.motion.simulate_motion`: ``encoders[0].sim``, or
``wheel_odometry.sim`` on a robot without encoders). ``n_v``, ``n_w`` are white, sigma
``sim.noise_m_s`` and ``sim.angular_noise_rad_s``; the message's covariance is diag(sigma^2) of both.
Wheels that do not turn count no ticks: at rest (|wheel speed| < 1e-4 m/s and |w| < 1e-4 rad/s) the
twist is exactly 0.
The estimator's ``TwistMeasurement.v_B`` field carries v_O (the reader maps O to B with T_BO).
"""

from __future__ import annotations

import numpy as np

from pipeodo.core.config import RobotDescription
from pipeodo.core.types import TwistMeasurement

STILL_M_S = 1e-4


class WheelOdometryModel:
    """Simulated wheel odometry of ``robot.wheel_odometry``; call :meth:`measure` chunk by chunk."""

    def __init__(self, robot: RobotDescription, rng: np.random.Generator):
        self.cfg = robot.wheel_odometry
        T_BO = self.cfg.T_BO.matrix()
        self.R_BO = T_BO[:3, :3]
        self.t_BO = T_BO[:3, 3]
        self.rng = rng
        sim = self.cfg.sim
        self.covariance = np.diag([sim.noise_m_s**2] * 3 + [sim.angular_noise_rad_s**2] * 3)

    def true_twist(self, truth, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(v_O, w_O) (N, 3): the true velocity of O's origin and angular rate, in O's axes."""
        R_WB, _, v_W, _, w_B = truth.state_at(t_s)
        v_B = np.einsum("nji,nj->ni", R_WB, v_W) + np.cross(w_B, self.t_BO)
        return v_B @ self.R_BO, w_B @ self.R_BO

    def measure(self, truth, t_s: np.ndarray, t0_ns: int) -> list[TwistMeasurement]:
        """Twist messages at the times ``t_s`` (s from the log start) of the motion ``truth``."""
        t_s = np.asarray(t_s, dtype=np.float64)
        n = t_s.size
        if n == 0:
            return []
        sim = self.cfg.sim
        v_O, w_O = self.true_twist(truth, t_s)
        R_WB, _, v_W, _, _ = truth.state_at(t_s)
        v_fwd = np.einsum("ni,ni->n", v_W, R_WB[:, :, 0])
        wheel = truth.wheel_speed_at(t_s)
        slip = np.where(np.abs(v_fwd) > STILL_M_S, wheel / np.where(np.abs(v_fwd) > STILL_M_S, v_fwd, 1.0), 1.0)
        v = v_O * ((1.0 + sim.scale_error) * slip)[:, None] + sim.noise_m_s * self.rng.standard_normal((n, 3))
        w = w_O + sim.angular_noise_rad_s * self.rng.standard_normal((n, 3))
        still = (np.abs(wheel) < STILL_M_S) & (np.linalg.norm(w_O, axis=1) < STILL_M_S)
        v[still] = 0.0
        w[still] = 0.0
        t_ns = t0_ns + np.round(t_s * 1e9).astype(np.int64)
        return [TwistMeasurement(int(t_ns[k]), v[k], w[k], self.covariance.copy()) for k in range(n)]
