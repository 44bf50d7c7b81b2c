"""Ride disturbances of a real robot beyond the crawler's smooth vibration: motor vibration and shocks.

* Motor vibration (``crawler.motor_vibration_hz`` > 0): a tone locked to the wheels, its frequency
  proportional to speed (``motor_vibration_hz`` at the cruise speed), so its phase is
  2 pi f_cruise u / v_cruise for travel u; pitch and yaw (``motor_vibration_rad``) and vertical
  (``motor_vibration_m``) RMS amplitudes scale with speed like the other disturbances. Above the IMU's
  Nyquist frequency it aliases into the samples (the truth is sampled at >= 200 Hz).
* Shocks (``crawler.shocks_per_100m`` > 0): Poisson in distance (joints, kerbs, debris); each is a
  half-sine pulse of ``shock_duration_s`` in pitch (peak ``shock_rad``, random sign) and vertical
  position (peak ``shock_m``).

Both are off by default (and then draw nothing from the motion's random stream, so a scenario without
them gives the same motion as before they existed).
"""

from __future__ import annotations

import math

import numpy as np


def extra_ride(cr, t: np.ndarray, u: np.ndarray, v_cruise: float, moving: np.ndarray,
               rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pitch, yaw, z) added to the body's ride at the samples ``t`` of travel ``u``."""
    pitch = np.zeros_like(t)
    yaw = np.zeros_like(t)
    z = np.zeros_like(t)
    if cr.motor_vibration_hz > 0:
        phase = 2.0 * math.pi * cr.motor_vibration_hz * u / v_cruise
        off = rng.uniform(0.0, 2.0 * math.pi, 3)
        amp = math.sqrt(2.0) * np.clip(moving, 0.0, 1.0)
        pitch += cr.motor_vibration_rad * amp * np.sin(phase + off[0])
        yaw += cr.motor_vibration_rad * amp * np.sin(phase + off[1])
        z += cr.motor_vibration_m * amp * np.sin(phase + off[2])
    if cr.shocks_per_100m > 0 and u[-1] > 0:
        n = int(rng.poisson(cr.shocks_per_100m * u[-1] / 100.0))
        t_c = np.interp(rng.uniform(0.0, u[-1], n), u, t)
        sign = rng.choice([-1.0, 1.0], n)
        for tc, sg in zip(t_c, sign):
            x = (t - tc) / cr.shock_duration_s
            pulse = np.where((x >= 0.0) & (x <= 1.0), np.sin(np.pi * np.clip(x, 0.0, 1.0)), 0.0)
            pitch += sg * cr.shock_rad * pulse
            z += cr.shock_m * pulse
    return pitch, yaw, z
