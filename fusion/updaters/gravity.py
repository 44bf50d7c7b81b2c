"""When the tilt update (:mod:`fusion.models.gravity`) is applied: on a fixed time grid of
``robot.filter.gravity_rate_hz`` (absolute, so that a rewind replays the same updates), whatever the
IMU rate, on the samples of the last grid period that the filter has integrated, unless the filter
knows its velocity to better than ``robot.filter.gravity_velocity_sigma_m_s`` (largest axis): then a
speed sensor (encoder, wheel odometry, ZUPT, visual velocity) already observes tilt through the
integrated specific force (dv/dt = R f + g), and fusing the same samples a second time as a
gravity direction would count them twice and add the robot's acceleration as a tilt error. So the
update carries the attitude whenever nothing else does: IMU only, a moving start, a speed-sensor
outage. The estimator queues a
:class:`GravityTick` per grid point (a queue rank of its own) and hands it here when it comes out."""

from __future__ import annotations

import numpy as np

from fusion.init import white_sigmas
from fusion.models.gravity import CONTEXT_S, GravityModel
from fusion.models.measurement import Rejection
from fusion.propagation import quantisation_bias_variances
from fusion.state import Layout
from fusion.updaters.shared import FilterView, SharedUpdate


class GravityTick:
    """Queue item: apply the tilt update at this grid time."""

    __slots__ = ()


TICK = GravityTick()


REACQUIRE_AFTER = 10  # gated rejections in a row (1 s at 10 Hz) of quiet windows before the tilt starts over
REACQUIRE_TILT_SIGMA_RAD = 0.5  # the roll/pitch sigma it starts over from


class GravityUpdater:
    """The tilt update on the 10-Hz grid; after :data:`REACQUIRE_AFTER` gated rejections in a row it
    widens the tilt covariance so that gravity is taken again (re-acquisition)."""

    def __init__(self, f: FilterView, update: SharedUpdate, robot):
        fc, imu = robot.filter, robot.imu
        self.f = f
        self.update = update
        self.gated_in_row = 0
        self.period_s = 1.0 / fc.gravity_rate_hz
        self.period_ns = round(self.period_s * 1e9)
        self.aside_var = fc.gravity_velocity_sigma_m_s ** 2
        _, sa = white_sigmas(imu)
        layout = f.layout
        self.model = GravityModel(sa, fc.gravity_sigma_floor_m_s2, fc.gravity_max_deviation_m_s2,
                                  fc.gravity_max_rate_rad_s, imu.T_BI.translation_m, layout.nominal_k_a,
                                  layout.k_a.start if layout.accel_scale else -1, quantisation_bias_variances(imu)[1])

    def step(self, t: float) -> bool:
        """Tilt update at filter time t on the samples in (t - period, t]; True if it was applied."""
        f = self.f
        if np.max(np.diag(f.P[Layout.v, Layout.v])) < self.aside_var:
            return False  # stands aside: the velocity route observes tilt (not a rejection)
        b = f.imu
        i1 = min(f.k + 1, b.n)
        i0 = int(np.searchsorted(b.t[:i1], t - self.period_s, side="right"))
        i1 = int(np.searchsorted(b.t[:i1], t + 1e-9, side="right"))
        ic = int(np.searchsorted(b.t[:i1], t - CONTEXT_S, side="right"))
        out = self.model.measurement(b.t[i0:i1], b.g[i0:i1], b.a[i0:i1], f.x[Layout.nominal_b_g], b.a[ic:i1])
        if isinstance(out, Rejection):
            f.health.reject(self.model.name, out.reason)
            return False
        if not f.health.enabled(self.model.name, f.t_s):
            return self.update(self.model.name, out).accepted  # switched off (counted as such there)
        if self.gated_in_row >= REACQUIRE_AFTER:
            # a quiet window says where gravity is and the filter has refused it for a second: the tilt
            # has diverged (an undetected gyro freeze, a shock); it starts over from a wide prior
            self._widen_tilt()
            self.gated_in_row = 0
            f.health.reject(self.model.name, "reacquire")
        accepted = self.update(self.model.name, out).accepted
        self.gated_in_row = 0 if accepted else self.gated_in_row + 1
        return accepted

    def _widen_tilt(self) -> None:
        """Add REACQUIRE_TILT_SIGMA_RAD^2 to the roll and pitch variance (in W's axes: the tilt about the
        horizontal world axes, expressed in the right-perturbation body frame), keeping P symmetric PD."""
        f = self.f
        R_WB = f.x[Layout.nominal_R].reshape(3, 3)
        G = R_WB.T @ np.diag([1.0, 1.0, 0.0]) @ R_WB  # body-frame projector onto the world-horizontal axes
        f.P[Layout.theta, Layout.theta] += REACQUIRE_TILT_SIGMA_RAD ** 2 * G

    def snapshot(self) -> int:
        return self.gated_in_row

    def restore(self, s: int) -> None:
        self.gated_in_row = s
