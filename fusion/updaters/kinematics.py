"""Kinematic updates at the encoder rate: the CAN encoders' speed, the non-holonomic constraint
(joint with the main encoder's speed when both are due), the zero-velocity and zero-rate
updates when encoder and IMU both say the crawler stands still, and wheel-odometry twists."""

from __future__ import annotations

import logging

import numpy as np

from fusion.models.encoder import EncoderModel
from fusion.models.measurement import Measurement, Rejection
from fusion.models.nonholonomic import NonholonomicModel
from fusion.models.wheel_odometry import WheelOdometryModel
from fusion.models.zupt import ZuptModel
from fusion.propagator import body_rate_at
from fusion.state import Layout
from fusion.updaters.shared import FilterView, SharedUpdate

log = logging.getLogger(__name__)

ZARU_MIN_SAMPLES = 10  # fresh gyro samples a zero-rate update needs
_B_GX = Layout.nominal_b_g.start  # nominal index of the gyro bias about body x


class KinematicUpdater:
    """sensors: the estimator's sensor set ("encoder", "nonholonomic", "zupt" used here)."""

    def __init__(self, f: FilterView, update: SharedUpdate, robot, sensors: set[str]):
        fc, imu = robot.filter, robot.imu
        self.f = f
        self.update = update
        self.encoders = {e.name: EncoderModel(e, i) for i, e in enumerate(robot.encoders)}
        self.main_encoder = robot.encoders[0].name
        self.nhc = NonholonomicModel(fc.nonholonomic_sigma_m_s, robot.crawler.axis_offset_m)
        self.zupt = ZuptModel(fc.zupt_velocity_sigma_m_s, imu.rate_hz, imu.gyro_noise_density_rad_s_sqrt_hz,
                              imu.accel_noise_density_m_s2_sqrt_hz)
        self.wheel = WheelOdometryModel(robot.wheel_odometry)
        self.use_encoder = "encoder" in sensors
        self.use_nhc = "nonholonomic" in sensors
        self.use_zupt = "zupt" in sensors
        self.zaru_t = -np.inf  # newest gyro sample used by a zero-rate update

    # -- rewind ---------------------------------------------------------------------------
    def snapshot(self) -> tuple:
        return tuple(e.snapshot() for e in self.encoders.values()), self.zaru_t

    def restore(self, s: tuple) -> None:
        encs, self.zaru_t = s
        for e, es in zip(self.encoders.values(), encs):
            e.restore(es)

    # -- encoders -------------------------------------------------------------------------
    def set_reference(self, t: float, source: str, ticks: int) -> None:
        """A reading from before the start: only the reference of the next increment."""
        if source in self.encoders:
            self.encoders[source].set_reference(t, ticks)

    def encoder(self, t: float, m) -> EncoderModel | None:
        """Apply an :class:`pipeodo.core.types.EncoderReading`; its model if it formed an increment."""
        h = self.f.health
        model = self.encoders.get(m.source)
        if model is None:
            h.reject(f"encoder:{m.source}", "unknown_source")
            return None
        out = model.measurement(t, int(m.ticks), int(m.bits),
                                w_B=body_rate_at(self.f.imu, t, self.f.x) if model.has_contact_arm else None)
        if isinstance(out, Rejection):
            if out.reason in ("jump", "gap", "duplicate"):
                h.reject(model.name, out.reason)
                h.interval(model.name, out.reason, t, t)
            return None
        use_nhc = self.use_nhc and m.source == self.main_encoder
        done_nhc = self._encoder_update(t, model, out, use_nhc) if self.use_encoder else False
        if use_nhc and not done_nhc:
            self.update("nonholonomic", self.nhc.measurement(self._roll_rate(t)))
        if self.use_zupt:
            self._zero_velocity(t, model)
        return model

    def _encoder_update(self, t: float, model: EncoderModel, z: Measurement, use_nhc: bool) -> bool:
        """The encoder's speed (joint with the NHC when due); True if the NHC went with it."""
        f = self.f
        h = f.health
        if not h.enabled(model.name, t):
            h.reject(model.name, "switched_off")
            return False
        z_hat = model.predicted_speed(f.x, body_rate_at(f.imu, t, f.x) if model.has_contact_arm else None)
        nis = None
        if use_nhc and not z.force and h.enabled(model.name, t) and h.enabled("nonholonomic", t):
            # encoder and NHC in one joint update (marginal NIS gated per model)
            nhc = self.nhc.measurement(self._roll_rate(t))
            nis = self.update.joint([z, nhc])
        if nis is not None:
            h.nis_record(model.name, z.dim, nis[0], True, t)
            h.nis_record("nonholonomic", nhc.dim, nis[1], True, t)
            accepted = True
        else:
            accepted = self.update(model.name, z).accepted
        if model.after_update(t, accepted, float(z.z[0]), z_hat):
            log.debug("slip burst on %s at t=%.3f s", model.name, t)
        if model.in_slip(t):
            h.interval(model.name, "slip", t, model.slip_until)
        return nis is not None

    def _roll_rate(self, t: float) -> float:
        """Mean roll rate (gyro x minus its bias) over the NHC's window up to t, rad/s."""
        if self.nhc.axis_offset_m == 0.0:
            return 0.0  # the NHC's expected sideways speed d w_x is then zero anyway
        f = self.f
        i1 = f.k + 1
        i0 = int(f.imu.t[:i1].searchsorted(t - self.nhc.window_s))
        if i1 <= i0:
            return 0.0
        return float(f.imu.g[i0:i1, 0].sum()) / (i1 - i0) - float(f.x[_B_GX])  # sum / n: a third of mean()'s cost

    def _zero_velocity(self, t: float, model: EncoderModel) -> None:
        """ZUPT when encoder and IMU both stand still for the window; ZARU on fresh samples."""
        zu = self.zupt
        still = model.still_for(t)
        if still < zu.window_s:
            return
        f = self.f
        b = f.imu
        i1 = f.k + 1
        i0 = max(0, int(np.searchsorted(b.t[:i1], t - zu.window_s)))
        if not zu.is_stationary(still, b.g[i0:i1], b.a[i0:i1]):
            return
        self.update("zupt", zu.measurement())
        # zero-rate update on samples not used by the previous one
        if t - self.zaru_t >= zu.window_s:
            j0 = max(i0, int(np.searchsorted(b.t[:i1], self.zaru_t, side="right")))
            if i1 - j0 >= ZARU_MIN_SAMPLES:
                self.update("zaru", zu.rate_measurement(b.g[j0:i1]))
                self.zaru_t = b.t[i1 - 1]

    # -- wheel odometry -------------------------------------------------------------------
    def wheel_twist(self, m) -> bool:
        """Apply a :class:`pipeodo.core.types.TwistMeasurement`; False if it was unusable."""
        out = self.wheel.measurement(m, body_rate_at(self.f.imu, self.f.t_s, self.f.x))
        if isinstance(out, Rejection):
            self.f.health.reject(self.wheel.name, out.reason)
            return False
        self.update(self.wheel.name, out)
        return True
