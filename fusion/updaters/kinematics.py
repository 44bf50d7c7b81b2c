"""Kinematic updates of the speed sensors: the CAN encoders' speed and wheel-odometry twists (with
their scale and slip checks), the non-holonomic constraint (joint with the main encoder's speed when
both are due, at the twist rate when the twist is the speed sensor and does not carry it itself), and
the stillness updates (:class:`fusion.updaters.stillness.StillnessUpdater`) that they trigger."""

from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np

from fusion.models.encoder import EncoderModel
from fusion.models.measurement import Measurement, Rejection
from fusion.models.nonholonomic import NonholonomicModel
from fusion.models.wheel_odometry import WheelOdometryModel
from fusion.models.wheel_slip import WheelSlip
from fusion.models.wheel_speed_scale import predicted_twist
from fusion.propagator import body_rate_at
from fusion.state import Layout
from fusion.updaters.shared import FilterView, SharedUpdate
from fusion.updaters.stillness import ZARU_MIN_SAMPLES, StillnessUpdater, twist_noise

__all__ = ["ZARU_MIN_SAMPLES", "KinematicUpdater"]
log = logging.getLogger(__name__)

_B_G = Layout.nominal_b_g
_B_GX = Layout.nominal_b_g.start  # nominal index of the gyro bias about body x


class KinematicUpdater:
    """sensors: the estimator's sensor set ("encoder", "wheel_odometry", "nonholonomic", "zupt" used here).
    A twist is fused as a velocity only with "wheel_odometry"; with "zupt" or "nonholonomic" alone it is
    a stillness witness and the trigger of the constraint."""

    def __init__(self, f: FilterView, update: SharedUpdate, robot, sensors: set[str]):
        fc = robot.filter
        self.f = f
        self.update = update
        self.encoders = {e.name: EncoderModel(e, i) for i, e in enumerate(robot.encoders)}
        self.main_encoder = robot.encoders[0].name if robot.encoders else ""
        self.nhc = NonholonomicModel(fc.nonholonomic_sigma_m_s, robot.crawler.axis_offset_m)
        self.stillness = StillnessUpdater(f, update, robot, self.encoders)
        wo = robot.wheel_odometry
        self.use_wheel = "wheel_odometry" in sensors
        self.wheel = WheelOdometryModel(wo, f.layout.nominal_wheel_scale if self.use_wheel else -1)
        self.wheel_T_BO = wo.T_BO.matrix()
        self.wheel_floor_m_s = wo.velocity_sigma_floor_m_s
        self.wheel_rate_window_s = min(0.1, 1.0 / wo.rate_hz)
        self.wheel_scale_sigma = wo.scale_prior_sigma
        self.slip = WheelSlip(wo.rate_hz)
        self.use_encoder = "encoder" in sensors
        self.use_nhc = "nonholonomic" in sensors
        self.use_zupt = "zupt" in sensors

    zupt = property(lambda self: self.stillness.zupt)

    def prior(self, P: np.ndarray) -> None:
        """Write the priors of this updater's states into a fresh covariance (the wheel-odometry scale)."""
        i = self.f.layout.wheel_scale_index
        if i >= 0:
            P[i, :] = 0.0
            P[:, i] = 0.0
            P[i, i] = self.wheel_scale_sigma ** 2

    # -- rewind ---------------------------------------------------------------------------
    def snapshot(self) -> tuple:
        return tuple(e.snapshot() for e in self.encoders.values()), self.stillness.snapshot(), self.slip.snapshot()

    def restore(self, s: tuple) -> None:
        encs, still, slip = s
        for e, es in zip(self.encoders.values(), encs):
            e.restore(es)
        self.stillness.restore(still)
        self.slip.restore(slip)

    def encoder_present(self, t: float) -> bool:
        """True while a CAN encoder speaks (read within the stillness detector's silence)."""
        return bool(self.stillness.present_encoders(t))

    def tick(self, t: float) -> None:
        """On the estimator's propagation tick grid: IMU-only stillness (when no speed sensor speaks)."""
        if self.use_zupt:
            self.stillness.on_tick(t)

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
            self.stillness.on_encoder(t, model)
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

    def _body_rate(self, t: float) -> np.ndarray:
        """Mean body rate (gyro minus bias) over the twist's lever-arm window up to t (0 without a lever arm)."""
        if not np.any(self.wheel_T_BO[:3, 3]):
            return np.zeros(3)
        f = self.f
        i1 = f.k + 1
        if i1 <= 0:
            return np.zeros(3)
        i0 = min(int(f.imu.t[:i1].searchsorted(t - self.wheel_rate_window_s)), i1 - 1)  # at least one sample
        return f.imu.g[i0:i1].sum(axis=0) / (i1 - i0) - f.x[_B_G]

    # -- wheel odometry -------------------------------------------------------------------
    def wheel_twist(self, t: float, m) -> bool:
        """Apply a :class:`pipeodo.core.types.TwistMeasurement`: fused with "wheel_odometry", and a
        stillness witness and NHC trigger; False if it was unusable."""
        out = self.wheel.measurement(m, self._body_rate(t))
        if isinstance(out, Rejection):
            self.f.health.reject(self.wheel.name, out.reason)
            return False
        self.stillness.twist_witness(t, out.z, twist_noise(m.covariance, self.wheel_floor_m_s))
        if self.use_wheel:
            self._twist_update(t, out)
        # the NHC: a fused twist carries it in its own lateral components unless its covariance says it
        # does not measure them; with a CAN encoder present the encoder's readings apply it
        nhc_var = self.nhc.R[0, 0]
        lateral_measured = self.use_wheel and max(out.R[1, 1], out.R[2, 2]) <= nhc_var
        if self.use_nhc and not lateral_measured and not self.encoder_present(t):
            self.update("nonholonomic", self.nhc.measurement(self._roll_rate(t)))
        if self.use_zupt:
            self.stillness.on_twist(t)
        return True

    def _twist_update(self, t: float, z: Measurement) -> None:
        """The gated twist update with its slip bookkeeping (bursts are not fused)."""
        f, sl, name = self.f, self.slip, self.wheel.name
        h = f.health
        if not h.enabled(name, t):
            h.reject(name, "switched_off")
            return
        if sl.in_slip(t):
            h.reject(name, "slip")
            return
        z_hat = predicted_twist(f.x, f.layout.dim, z.params)
        if sl.force_due:
            z = replace(z, R=z.R * sl.inflation, force=True)
        res = self.update(name, z)
        if sl.after_update(t, res.accepted, float(z.z[0]), float(z_hat[0]), float(np.sqrt(z.R[0, 0]))):
            log.debug("slip burst on %s at t=%.3f s", name, t)
        if sl.in_slip(t):
            h.interval(name, "slip", sl.burst_t0, sl.slip_until)
