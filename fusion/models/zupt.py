"""Zero-velocity update while the crawler stands still.

Detection needs both witnesses: the encoder has not counted for ``window_s`` and the IMU is
quiet over the same window (per-axis standard deviation of gyro and accelerometer within
``k`` times their white-noise sigma at the sample rate). An IMU alone cannot tell a smooth
constant-speed crawl from standing still; an encoder alone cannot tell a stalled wheel that
slides. Then ``h(x) = v_W = 0`` with sigma ``robot.filter.zupt_velocity_sigma_m_s``.

While still, the gyro reads its bias (a parked crawler is exactly still): the zero-rate update
(ZARU) ``h(x) = b_g`` with ``z`` the mean gyro over samples not used before (non-overlapping
windows, so no sample is counted twice) and ``R = sigma_g^2 / N`` per axis (plus a floor for
residual vibration). It makes the heading-relevant gyro bias observable at every stop.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from fusion.models.measurement import Measurement
from fusion.state import EBG, EV, NBG, NV


@njit(cache=True)
def residual(x, X, z, params):
    N = X.shape[0]
    Y = np.empty((N, 3))
    for i in range(N):
        for a in range(3):
            Y[i, a] = z[a] - (x[NV + a] + X[i, EV + a])
    return Y


@njit(cache=True)
def residual_rate(x, X, z, params):
    """ZARU: Y[i] = z - (b_g + db_g,i)."""
    N = X.shape[0]
    Y = np.empty((N, 3))
    for i in range(N):
        for a in range(3):
            Y[i, a] = z[a] - (x[NBG + a] + X[i, EBG + a])
    return Y


def imu_is_static(gyro_B: np.ndarray, accel_B: np.ndarray, sigma_g: float, sigma_a: float, k: float = 3.0) -> bool:
    """True if every axis of gyro and accelerometer stays within k sigma of white noise."""
    if gyro_B.shape[0] < 5:
        return False
    return bool(np.all(gyro_B.std(axis=0) < k * sigma_g) and np.all(accel_B.std(axis=0) < k * sigma_a))


class ZuptModel:
    name = "zupt"
    dim = 3

    def __init__(self, sigma_m_s: float, imu_rate_hz: float, gyro_density: float, accel_density: float,
                 window_s: float = 0.25):
        self.z = np.zeros(3)
        self.R = np.eye(3) * sigma_m_s ** 2
        self.params = np.zeros(1)
        self.window_s = window_s
        self.sigma_g = gyro_density * np.sqrt(imu_rate_hz)
        self.sigma_a = accel_density * np.sqrt(imu_rate_hz)

    def is_stationary(self, encoder_still_s: float, gyro_B: np.ndarray, accel_B: np.ndarray) -> bool:
        if encoder_still_s < self.window_s:
            return False
        return imu_is_static(gyro_B, accel_B, self.sigma_g, self.sigma_a)

    def measurement(self) -> Measurement:
        """v_W = 0."""
        return Measurement(residual, self.z, self.R, self.params)

    def rate_measurement(self, gyro_B: np.ndarray, floor_rad_s: float = 2e-5):
        """The zero-rate update (b_g = mean gyro) from N fresh gyro samples."""
        n = gyro_B.shape[0]
        z = gyro_B.mean(axis=0)
        R = np.eye(3) * (self.sigma_g ** 2 / n + floor_rad_s ** 2)
        return Measurement(residual_rate, z, R, self.params)
