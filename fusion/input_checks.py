"""The estimator's checks of its IMU input: non-finite values, repeated stamps (a stalled clock),
out-of-order samples, a stuck sensor, saturation, gaps and clock jumps.

The estimator talks to them through :class:`ImuInputMonitor` only, so that the shared source
monitor (``pipeodo.core.monitor``) can be plugged in in their place. The thresholds are the
robot description's ``[health.estimator]`` section (:class:`pipeodo.core.health_config.SourceMonitorConfig`,
the monitor's own): a gap after ``max(5 / rate, 0.05)`` s, a clock jump after 10 s, saturation at
0.999 of the range; a stalled clock after 3 repeated stamps. They stay inline here (not a
SourceMonitor per sample) because they sit on the filter's hottest path.

Stuck values are judged per channel by the source monitor's own freeze detector
(:class:`pipeodo.core.freeze.FreezeDetector`, with the IMU's quantisation step
``robot.imu.resolution_bits`` and noise densities): one axis, a triad (the gyros alone) or the
whole sample, each when it repeats longer than noise, quantisation and motion make plausible.
A sample with a stuck accelerometer channel is dropped: its frozen values are not integrated as if
true, and the propagation bridges the drop as an IMU gap (no inertial information, the crawler-motion
process noise); dropping the whole sample loses its good channels too, but the propagation has no
partial-sample mode, and a frozen accelerometer axis is rare and short. Gyros frozen while the
accelerometer goes on (the common fault: a gyro's data-ready stalls) keep the sample: the check says
which gyro axes (:attr:`ImuInputChecks.frozen_gyro_mask`), the estimator integrates the frozen rate
(a crawler's roll and turn rates are steady) and widens the attitude about those axes as over a gap,
while the accelerometer keeps the velocity; the speed sensors, crawler constraints and gravity take the
attitude back. A 2-s gap instead would leave the velocity unobserved by the IMU for 2 s. Each stuck
entity is reported as an interval ``stuck`` of source ``imu`` (all six), ``imu gyro`` /
``imu accel`` (a triad) or ``imu gyro_x`` ... (one axis), from its first repeated sample (the
samples before the verdict were already integrated), and its dropped samples as
``rejected["<source>:stuck"]``.
"""

from __future__ import annotations

import math
from typing import Protocol

from pipeodo.core.freeze import IMU_GROUPS, FreezeDetector, imu_channel_model, imu_entity_name
from pipeodo.core.health_config import HealthConfig, SourceMonitorConfig

# verdicts of a check
ACCEPT = 0  # store and integrate
ACCEPT_AFTER_JUMP = 1  # store; the interval before it is a clock jump, not a journey
LATE = 2  # older than the newest sample: insert it in time order (if still within the lag)
DROP = 3  # unusable (reported)
GYRO_BITS = 0b000111  # freeze-mask bits of the gyro axes (pipeodo.core.freeze channel order gx gy gz ax ay az)

STALL_REPEATS = 3


class ImuInputMonitor(Protocol):
    """What the estimator needs from an IMU input check."""

    last_ns: int | None  # stamp of the newest sample accepted in order
    frozen_gyro_mask: int  # of the last sample checked: gyro axes frozen (bits 0-2), the accelerometer good

    def check(self, t_ns: int, t0_ns: int, vals: tuple[float, float, float, float, float, float]) -> int:
        """Verdict (ACCEPT, ACCEPT_AFTER_JUMP, LATE or DROP) for one sample (gyro xyz, accel xyz)."""
        ...


class ImuInputChecks:
    """Today's IMU checks; they report to :class:`fusion.health.Health` (rejections, intervals)."""

    def __init__(self, imu, health, gap_s: float, monitor: SourceMonitorConfig | None = None):
        cfg = monitor if monitor is not None else HealthConfig().estimator
        self.health = health
        self.dt = 1.0 / imu.rate_hz
        self.gap_s = gap_s
        self.time_jump_s = cfg.clock_jump_s  # longer IMU silences are clock jumps (a crawler gap is bridged)
        self.stuck_repeats = cfg.stuck_repeats
        self.gyro_limit = cfg.saturation_fraction * imu.gyro_range_rad_s
        self.accel_limit = cfg.saturation_fraction * imu.accel_range_m_s2
        lsb, sigma = imu_channel_model(imu)
        limit = [self.gyro_limit] * 3 + [self.accel_limit] * 3
        self.freeze = FreezeDetector(6, cfg, imu.rate_hz, lsb, sigma, IMU_GROUPS, limit)
        self.last_ns: int | None = None
        self.frozen_gyro_mask = 0
        self._stall = 0
        self._stall_t0 = 0.0

    def check(self, t_ns: int, t0_ns: int, vals) -> int:
        h = self.health
        t = (t_ns - t0_ns) * 1e-9
        g0, g1, g2, a0, a1, a2 = vals
        if not (math.isfinite(g0 + g1 + g2 + a0 + a1 + a2)):
            h.reject_input("imu", "nonfinite", t)
            return DROP
        last = self.last_ns
        if last is not None and t_ns <= last:
            if t_ns < last:
                return LATE
            self._stall += 1
            if self._stall == 1:
                self._stall_t0 = t
            h.reject_input("imu", "duplicate_stamp", t)
            if self._stall >= STALL_REPEATS:
                h.interval("imu", "stalled_clock", self._stall_t0, t + self._stall * self.dt)
            return DROP
        self._stall = 0
        if max(abs(g0), abs(g1), abs(g2)) >= self.gyro_limit or max(abs(a0), abs(a1), abs(a2)) >= self.accel_limit:
            # clipped: still the best rate available; reported with its interval
            h.reject_input("imu", "saturated", t)
            h.interval("imu", "saturated", t - self.dt, t, input=True)
        mask = self.freeze.update(t_ns, vals)
        self.frozen_gyro_mask = 0
        if mask:  # a channel repeats longer than plausible
            for r in self.freeze.runs:
                src = imu_entity_name(r.kind, r.index)
                h.reject_input(src, "stuck", t)
                h.interval(src, "stuck", (r.t0_ns - t0_ns) * 1e-9, t, input=True)
            if mask & ~GYRO_BITS:
                return DROP  # an accelerometer axis frozen: the propagation bridges it as a gap
            # gyros only: the accelerometer is good; the estimator widens the attitude about the frozen axes
            self.frozen_gyro_mask = mask
        self.last_ns = t_ns
        if last is None:
            return ACCEPT
        dt = (t_ns - last) * 1e-9
        if dt > self.time_jump_s:
            # a clock jump, not a journey: the filter skips the interval without motion
            h.interval("imu", "time_jump", (last - t0_ns) * 1e-9, t, input=True)
            h.reject_input("imu", "time_jump", t)
            return ACCEPT_AFTER_JUMP
        if dt > self.gap_s:
            h.interval("imu", "gap", (last - t0_ns) * 1e-9, t, input=True)
            h.reject_input("imu", "gap", t)  # reported; the gap is bridged, not integrated
        return ACCEPT
