"""Stillness: one detector for every combination of speed sensors, and its updates (ZUPT, ZARU), as
OpenVINS's UpdaterZeroVelocity keeps detection and update together.

Witnesses, all of which must agree:

* each speed sensor present, i.e. that spoke within ``silence_s``: a CAN encoder that has not counted
  for the window (:meth:`fusion.models.encoder.EncoderModel.still_for`), wheel-odometry twists whose
  every component stayed within ``k`` sigma of zero (sigma from the message covariance, the floor only
  where it states none: :func:`twist_noise`) for the window;
* the IMU quiet over the window (:meth:`fusion.models.zupt.ZuptModel.imu_quiet`: spread within ``k``
  times noise and quantisation).

With no speed sensor present the IMU alone decides, by a stricter test: a window of
``imu_only_window_s`` (4 x longer) and, besides the spread, the mean rate must be small,
``|mean(gyro) - b_g| < k sqrt(sigma_still^2 / N + q^2 + P_bg)`` per axis (q: the quantisation bias
of a mean, :func:`fusion.models.zupt.quantisation_bias`; a steady turn is quiet but not still), and
the means of the window's two halves must agree within ``k 2 sigma_still / sqrt(N)`` (a smooth start
moves the mean long before it widens the spread). What no IMU test can tell apart is a motion without
any vibration at constant velocity in a straight line from standing still; a real crawl or drive
vibrates, and the spread test sees it.

Triggers: an encoder reading (the encoder witness of that encoder, the twist's if present: today's
CAN-only numbers unchanged), a twist when no encoder is present, and, with no speed sensor present,
the estimator's propagation ticks. Then ZUPT (``v_W = 0``) and, on gyro samples no earlier ZARU used,
ZARU (``b_g`` = their mean).
"""

from __future__ import annotations

import logging

import numpy as np

from fusion.models.zupt import ZuptModel
from fusion.state import Layout
from fusion.updaters.shared import FilterView, SharedUpdate

log = logging.getLogger(__name__)

ZARU_MIN_SAMPLES = 10  # fresh gyro samples a zero-rate update needs
_BG = Layout.b_g


def twist_noise(covariance: np.ndarray, floor_m_s: float) -> np.ndarray:
    """Per-component noise sigma of a twist's linear part for the stillness witness: the message's own
    (not the update's floor, which keeps a zero covariance from making the update singular and would let
    a robot creeping at 2-3 cm/s pass for still), the floor only where the message states none."""
    C = np.asarray(covariance, dtype=np.float64)
    var = np.diag(C)[:3] if C.shape == (6, 6) else np.zeros(3)
    return np.where(np.isfinite(var) & (var > 0.0), np.sqrt(np.abs(var)), floor_m_s)


class StillnessUpdater:
    """encoders: the kinematic updater's ``{name: EncoderModel}`` (read, never changed here)."""

    def __init__(self, f: FilterView, update: SharedUpdate, robot, encoders: dict, *, k: float = 3.0,
                 silence_s: float = 1.0, imu_only_factor: float = 4.0):
        fc, imu = robot.filter, robot.imu
        self.f = f
        self.update = update
        self.encoders = encoders
        self.zupt = ZuptModel(fc.zupt_velocity_sigma_m_s, imu.rate_hz, imu.gyro_noise_density_rad_s_sqrt_hz,
                              imu.accel_noise_density_m_s2_sqrt_hz, gyro_lsb_rad_s=imu.gyro_lsb_rad_s,
                              accel_lsb_m_s2=imu.accel_lsb_m_s2)
        self.k = float(k)
        self.silence_s = float(silence_s)
        self.imu_only_window_s = imu_only_factor * self.zupt.window_s
        # mutable (snapshot/restore): newest gyro sample used by a ZARU, last twist, last moving twist,
        # detections per trigger
        self.zaru_t = -np.inf
        self.twist_t = -np.inf
        self.twist_moving_t = -np.inf
        self.fired = {"encoder": 0, "twist": 0, "imu": 0}

    # -- rewind ---------------------------------------------------------------------------
    def snapshot(self) -> tuple:
        return self.zaru_t, self.twist_t, self.twist_moving_t, dict(self.fired)

    def restore(self, s: tuple) -> None:
        self.zaru_t, self.twist_t, self.twist_moving_t, fired = s
        self.fired = dict(fired)

    # -- witnesses ------------------------------------------------------------------------
    def present_encoders(self, t: float) -> list:
        return [e for e in self.encoders.values() if e.last_ticks is not None and t - e.last_t <= self.silence_s]

    def twist_present(self, t: float) -> bool:
        return t - self.twist_t <= self.silence_s

    def twist_witness(self, t: float, v: np.ndarray, sigma: np.ndarray) -> None:
        """Record one twist (linear part v, m/s): moving unless every component is within k sigma of
        zero, sigma the noise the message states per component (:func:`twist_noise`). After a silence
        the twists must show stillness for a whole window again."""
        if not self.twist_present(t):
            self.twist_moving_t = t
        if np.any(np.abs(v) > self.k * sigma):
            self.twist_moving_t = t
        self.twist_t = t

    def twist_still_for(self, t: float) -> float:
        return t - self.twist_moving_t if self.twist_present(t) else 0.0

    # -- triggers -------------------------------------------------------------------------
    def on_encoder(self, t: float, model) -> None:
        """After a reading of this encoder (EncoderModel)."""
        still = model.still_for(t)
        if self.twist_present(t):
            still = min(still, self.twist_still_for(t))
        self._check(t, still, "encoder")

    def on_twist(self, t: float) -> None:
        """After a twist; the encoders' readings trigger instead while one is present."""
        encs = self.present_encoders(t)
        if encs:
            return
        self._check(t, self.twist_still_for(t), "twist")

    def on_tick(self, t: float) -> None:
        """On the propagation tick grid: the IMU-only test when no speed sensor is present."""
        if self.present_encoders(t) or self.twist_present(t):
            return
        self._check(t, self.imu_only_window_s, "imu", self.imu_only_window_s)

    # -- detection and update -------------------------------------------------------------
    def _check(self, t: float, still_s: float, trigger: str, window_s: float | None = None) -> bool:
        zu = self.zupt
        window_s = zu.window_s if window_s is None else window_s
        if still_s < window_s:
            return False
        f = self.f
        b = f.imu
        i1 = f.k + 1
        i0 = max(0, int(np.searchsorted(b.t[:i1], t - window_s)))
        g, a = b.g[i0:i1], b.a[i0:i1]
        if not zu.imu_quiet(g, a, self.k):
            return False
        if trigger == "imu" and not (self._rate_small(g) and self._steady(g, a)):
            return False
        self.fired[trigger] += 1
        self.update("zupt", zu.measurement())
        # zero-rate update on samples not used by the previous one
        if t - self.zaru_t >= zu.window_s:
            j0 = max(i0, int(np.searchsorted(b.t[:i1], self.zaru_t, side="right")))
            if i1 - j0 >= ZARU_MIN_SAMPLES:
                self.update("zaru", zu.rate_measurement(b.g[j0:i1]))
                self.zaru_t = b.t[i1 - 1]
        return True

    def _steady(self, g: np.ndarray, a: np.ndarray) -> bool:
        """The two halves of the window have the same mean within k sigma (IMU-only test): a motion that
        starts or ends smoothly inside the window moves the mean long before it widens the spread."""
        zu, h = self.zupt, g.shape[0] // 2
        if h < 2:
            return False
        c = self.k * 2.0 / np.sqrt(2 * h)  # sigma of a difference of two means of h samples: 2 sigma / sqrt(n)
        dg = np.abs(g[:h].sum(axis=0) - g[h:2 * h].sum(axis=0)) / h
        da = np.abs(a[:h].sum(axis=0) - a[h:2 * h].sum(axis=0)) / h
        return bool(np.all(dg < c * zu.still_g) and np.all(da < c * zu.still_a))

    def _rate_small(self, g: np.ndarray) -> bool:
        """The mean rate minus the bias within k sigma of what a still gyro gives (IMU-only test)."""
        f = self.f
        n = g.shape[0]
        m = g.sum(axis=0) / n - f.x[Layout.nominal_b_g]
        zu = self.zupt
        sig = np.sqrt(zu.still_g ** 2 / n + zu.quant_bias_g ** 2 + np.diag(f.P)[_BG])
        return bool(np.all(np.abs(m) < self.k * sig))
