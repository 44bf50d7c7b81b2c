"""Laser-scaled visual velocity: the body velocity v_B measured by KLT flow + ring-laser depth.

The front-end (:mod:`mapping.visual_velocity`, wired by :mod:`pipeodo.app.frontends`) gives the mean
velocity of B over a frame interval [t0, t1], expressed in B, with the camera lever arm and the
gyro-measured rotation over the interval already removed (``v_B = (R_BC t + (I - R_B0B1) t_BC) / dt``).
The measurement is stamped at the interval's midpoint, where the mean velocity equals the
instantaneous one to second order in the acceleration:

    h(x) = R_WB^T v_W                        (3,)

R = the front-end's covariance (fit residuals and the wall-model scale), plus ``sigma_floor_m_s``
per axis, plus ``(a_max dt)^2 / 12`` for the midpoint approximation, plus a speed-proportional
term ``(sigma_scale * z)(sigma_scale * z)^T`` along the measured velocity. The last two are
measured, not assumed. On the simulated logs (pairs of consecutive visual frames at half
resolution, the pipeline's KLT settings, truth interpolated to the frame times) the front-end's
forward speed has a scatter of 0.4-0.9 % per pair (2-3 mm/s, about 1.5x its fit covariance; so
``sigma_floor = 2 mm/s``) and a mean error of +0.04 % (gas-main-500ft, 30-90 s) and +0.26 %
(elbows-12in, 30-90 s): ``sigma_scale = 0.01``. Its bias used to be -1.1 % (the refinement's
gain + bias model absorbed the LEDs' changing brightness gradient as a shift, and a single
ring's ellipse took an oval pipe for a tilted one), so the speed term was 5 % and left the
distance scale to the encoder; with the bias gone the visual speed calibrates the encoder scale
(tools/visual_speed_bias.py, docs/perception.md).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from fusion.models._kinematics import body_velocity
from fusion.models.measurement import Measurement, ModelOutput, Rejection


@njit(cache=True)
def residual(x, X, z, params):
    """Y[i] = z - R_i^T v_i (params unused)."""
    N = X.shape[0]
    Y = np.empty((N, 3))
    E = np.empty((3, 3))
    vb = np.empty(3)
    for i in range(N):
        body_velocity(x, X[i], E, vb)
        Y[i, 0] = z[0] - vb[0]
        Y[i, 1] = z[1] - vb[1]
        Y[i, 2] = z[2] - vb[2]
    return Y


class VisualVelocityModel:
    name = "visual_velocity"
    dim = 3

    def __init__(self, *, sigma_floor_m_s: float = 2e-3, sigma_scale: float = 0.01, accel_max_m_s2: float = 0.2,
                 max_speed_m_s: float = 3.0):
        self.sigma_floor = sigma_floor_m_s
        self.sigma_scale = sigma_scale
        self.accel_max = accel_max_m_s2
        self.max_speed = max_speed_m_s
        self.params = np.zeros(1)

    def measurement(self, m) -> ModelOutput:
        """The measurement of a :class:`pipeodo.core.types.BodyVelocity`, or Rejection('nonfinite') if unusable."""
        z = np.asarray(m.v_B, dtype=np.float64).reshape(3)
        C = np.asarray(m.covariance, dtype=np.float64).reshape(3, 3)
        if not (np.isfinite(z).all() and np.isfinite(C).all()) or float(np.linalg.norm(z)) > self.max_speed:
            return Rejection("nonfinite")
        dt = max((int(m.t1_ns) - int(m.t0_ns)) * 1e-9, 0.0)
        R = 0.5 * (C + C.T) + np.eye(3) * (self.sigma_floor ** 2 + (self.accel_max * dt) ** 2 / 12.0)
        R += self.sigma_scale ** 2 * np.outer(z, z)
        return Measurement(residual, z.copy(), R, self.params)
