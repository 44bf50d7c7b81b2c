"""Zero-velocity and zero-rate updates while the robot stands still (the detector that decides when
is :class:`fusion.updaters.stillness.StillnessUpdater`).

The IMU witness: over the window, the per-axis standard deviation of gyro and accelerometer stays
within ``k`` times the sigma a still sensor shows, ``sqrt(sigma_n^2 + lsb^2 / 12)``: the white noise at
the sample rate and the ADC quantisation (``robot.imu.gyro_lsb_rad_s`` / ``accel_lsb_m_s2``; a 10-bit
IMU at rest jumps between two levels an LSB apart). Then ``h(x) = v_W = 0`` with sigma
``robot.filter.zupt_velocity_sigma_m_s``.

While still, the gyro reads its bias (a parked robot is exactly still): the zero-rate update
(ZARU) ``h(x) = b_g`` with ``z`` the mean gyro over samples not used before (non-overlapping
windows, so no sample is counted twice) and ``R = sigma_g^2 / N`` per axis plus a floor for residual
vibration, plus the quantisation bias of a mean: when the noise does not dither the ADC (sigma_g
small against the LSB) the mean of N samples stays off the true rate by up to
``(lsb / pi) exp(-2 pi^2 sigma_g^2 / lsb^2)`` (Widrow's quantisation theorem; exactly 0 in float64 for
a 16-bit part, about 0.3 LSB for a 10-bit one at rest). It makes the heading-relevant gyro bias
observable at every stop.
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
    """True if every axis of gyro and accelerometer stays within k sigma (sigmas of a still sensor)."""
    if gyro_B.shape[0] < 5:
        return False
    return bool(np.all(gyro_B.std(axis=0) < k * sigma_g) and np.all(accel_B.std(axis=0) < k * sigma_a))


def still_sigma(sigma_n: float, lsb: float) -> float:
    """The standard deviation of a still, quantised sensor channel: sqrt(sigma_n^2 + lsb^2 / 12)."""
    return float(np.sqrt(sigma_n * sigma_n + lsb * lsb / 12.0))


def quantisation_bias(sigma_n: float, lsb: float) -> float:
    """Bound of the offset of a long mean of quantised samples from the true value, the noise dithering
    the quantiser with sigma_n: (lsb / pi) exp(-2 pi^2 sigma_n^2 / lsb^2) (0 without quantisation)."""
    if lsb <= 0.0:
        return 0.0
    return float(lsb / np.pi * np.exp(-2.0 * np.pi ** 2 * sigma_n * sigma_n / (lsb * lsb)))


class ZuptModel:
    """gyro_lsb_rad_s / accel_lsb_m_s2: one ADC step (0: unquantised), ``robot.imu.gyro_lsb_rad_s``."""

    name = "zupt"
    dim = 3

    def __init__(self, sigma_m_s: float, imu_rate_hz: float, gyro_density: float, accel_density: float,
                 window_s: float = 0.25, gyro_lsb_rad_s: float = 0.0, accel_lsb_m_s2: float = 0.0):
        self.z = np.zeros(3)
        self.R = np.eye(3) * sigma_m_s ** 2
        self.params = np.zeros(1)
        self.window_s = window_s
        self.sigma_g = gyro_density * np.sqrt(imu_rate_hz)  # white noise at the sample rate
        self.sigma_a = accel_density * np.sqrt(imu_rate_hz)
        self.still_g = still_sigma(self.sigma_g, gyro_lsb_rad_s)  # what a still channel shows
        self.still_a = still_sigma(self.sigma_a, accel_lsb_m_s2)
        self.quant_bias_g = quantisation_bias(self.sigma_g, gyro_lsb_rad_s)

    def is_stationary(self, encoder_still_s: float, gyro_B: np.ndarray, accel_B: np.ndarray) -> bool:
        if encoder_still_s < self.window_s:
            return False
        return self.imu_quiet(gyro_B, accel_B)

    def imu_quiet(self, gyro_B: np.ndarray, accel_B: np.ndarray, k: float = 3.0) -> bool:
        """The IMU witness over these samples (see the module docstring)."""
        return imu_is_static(gyro_B, accel_B, self.still_g, self.still_a, k)

    def measurement(self) -> Measurement:
        """v_W = 0."""
        return Measurement(residual, self.z, self.R, self.params)

    def rate_measurement(self, gyro_B: np.ndarray, floor_rad_s: float = 2e-5):
        """The zero-rate update (b_g = mean gyro) from N fresh gyro samples."""
        n = gyro_B.shape[0]
        z = gyro_B.mean(axis=0)
        R = np.eye(3) * (self.sigma_g ** 2 / n + floor_rad_s ** 2 + self.quant_bias_g ** 2)
        return Measurement(residual_rate, z, R, self.params)
