"""Watchers the log pass feeds one message at a time: encoder distance and CAN losses, IMU
saturation, wheel odometry (distance, NaN, stuck)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from drivers.can.bank import DecoderBank, EncoderOdometer
from pipeodo.app.check.result import HealthInterval
from pipeodo.app.check.thresholds import IMU_BLOCK, TWIST_STUCK_S
from pipeodo.app.plausibility import TwistDistance
from pipeodo.core.freeze import ALL, CHANNEL, GROUP, IMU_GROUPS, imu_channel_model, imu_entity_name
from pipeodo.core.health_config import SourceMonitorConfig
from pipeodo.core.monitor import FLAG_NONFINITE, FLAG_SATURATED, SourceMonitor


@dataclass
class CanHealth:
    """Per encoder decoder: its counters (frames seen, decoded, garbled, estimated lost); the bus's error frames."""

    decoders: dict[str, dict]
    error_frames: int = 0


@dataclass
class ImuHealth:
    """IMU samples checked, saturated, non-finite; the saturated stretches."""

    samples: int
    saturated: int
    nonfinite: int
    saturated_intervals: list[HealthInterval] = field(default_factory=list)
    stuck_intervals: list[HealthInterval] = field(default_factory=list)  # "imu", "imu gyro", "imu gyro_z"


class EncoderDistance:
    """Distance by encoder (metres) from the CAN frames fed one at a time: the tether if there
    is one, else the mean of the wheels. The robot's one decoder bank and odometer
    (:mod:`drivers.can.bank`), as the estimation session uses them."""

    def __init__(self, robot):
        self.bank = DecoderBank(robot.encoders)
        self.odometer = EncoderOdometer(robot.encoders)
        self.error_frames = 0

    def feed(self, frame) -> None:
        if frame.is_error:
            self.error_frames += 1
            return
        for r in self.bank.decode(frame):
            self.odometer.push(r)

    def health(self) -> CanHealth:
        return CanHealth(self.bank.stats(), self.error_frames)

    def result(self) -> float | None:
        return self.odometer.path_length_m()


class ImuWatch:
    """IMU samples fed one at a time, checked in vectorised blocks by the one source monitor
    (:class:`pipeodo.core.monitor.SourceMonitor`, the robot's ``[health.check]`` thresholds): samples
    with an axis at its range (saturated: ``>= saturation_fraction`` of ``gyro_range_rad_s`` /
    ``accel_range_m_s2``) and non-finite samples, with the log seconds of the saturated ones, and the
    frozen channels (the per-channel freeze detector with the IMU's noise and quantisation,
    :mod:`pipeodo.core.freeze`: all six, the gyro or accelerometer triad, or one axis)."""

    def __init__(self, cfg, start_ns: int, monitor: SourceMonitorConfig, block: int = IMU_BLOCK):
        scale = [float(cfg.gyro_range_rad_s)] * 3 + [float(cfg.accel_range_m_s2)] * 3
        lsb, sigma = imu_channel_model(cfg)
        self.monitor = SourceMonitor("imu", monitor, period_ns=1e9 / cfg.rate_hz, full_scale=scale, n_channels=6,
                                     lsb=lsb, noise_sigma=sigma, groups=IMU_GROUPS)
        self.start_ns, self.block = start_ns, block
        self._t: list[int] = []
        self._v: list = []
        self.n = self.n_saturated = self.n_nonfinite = 0
        self.saturated_t: list[float] = []

    def feed(self, m) -> None:
        self._t.append(m.t_ns)
        self._v.append((m.gyro_B, m.accel_B))
        if len(self._t) >= self.block:
            self.flush()

    def flush(self) -> None:
        if not self._t:
            return
        g = np.array([v[0] for v in self._v], dtype=np.float64)
        a = np.array([v[1] for v in self._v], dtype=np.float64)
        t = np.array(self._t, dtype=np.int64)
        flags = self.monitor.feed(t, np.hstack([g, a]))
        bad = (flags & FLAG_NONFINITE) != 0
        sat = (flags & FLAG_SATURATED) != 0
        self.n += t.size
        self.n_nonfinite += int(bad.sum())
        self.n_saturated += int(sat.sum())
        self.saturated_t.extend(((t[sat] - self.start_ns) * 1e-9).tolist())
        self._t, self._v = [], []

    def health(self, gap_s: float) -> ImuHealth:
        """Flush and sum up; saturated samples closer than ``gap_s`` make one interval."""
        self.flush()
        stuck = [HealthInterval(imu_entity_name(iv.cause, iv.channel), (iv.t0_ns - self.start_ns) * 1e-9,
                                (iv.t1_ns - self.start_ns) * 1e-9, "IMU stuck")
                 for iv in self.monitor.finish() if iv.cause in (ALL, GROUP, CHANNEL)]
        return ImuHealth(
            self.n,
            self.n_saturated,
            self.n_nonfinite,
            runs(self.saturated_t, gap_s=gap_s, min_len=1, source="imu", cause="IMU saturated"),
            stuck,
        )


@dataclass
class TwistHealth:
    """Wheel-odometry messages checked, non-finite, and the stretches where a non-zero twist repeated."""

    samples: int
    nonfinite: int
    stuck_intervals: list[HealthInterval] = field(default_factory=list)


class TwistWatch:
    """Wheel odometry (TwistMeasurement) fed one message at a time: the distance integrated from
    the twist's speed (:class:`pipeodo.app.plausibility.TwistDistance`) and, at the end, the one
    source monitor over [v_B, w_B] (the robot's ``[health.check]`` thresholds, ``stuck_repeats``
    raised to :data:`~pipeodo.app.check.thresholds.TWIST_STUCK_S` of messages): non-finite
    messages, and stuck ones where the repeated twist is not zero (at rest zeros repeat)."""

    def __init__(self, cfg, start_ns: int, monitor: SourceMonitorConfig):
        self.rate_hz = float(cfg.rate_hz)
        repeats = max(int(monitor.stuck_repeats), int(round(TWIST_STUCK_S * self.rate_hz)))
        self.monitor_cfg = monitor.model_copy(update={"stuck_repeats": repeats})
        self.start_ns = start_ns
        self.distance = TwistDistance()
        self._t: list[int] = []
        self._v: list = []

    def feed(self, m) -> None:
        self._t.append(m.t_ns)
        self._v.append(np.r_[m.v_B, m.w_B])
        self.distance.push(m.t_ns, m.v_B)

    def health(self, gap_s: float) -> TwistHealth:
        if not self._t:
            return TwistHealth(0, 0)
        t = np.array(self._t, dtype=np.int64)
        v = np.array(self._v, dtype=np.float64).reshape(-1, 6)
        mon = SourceMonitor("wheel_odometry", self.monitor_cfg, period_ns=1e9 / self.rate_hz, n_channels=6)
        flags = mon.feed(t, v)
        nonfinite = (flags & FLAG_NONFINITE) != 0
        stuck = _repeated_nonzero(v, int(self.monitor_cfg.stuck_repeats))
        stuck_t = ((t[stuck] - self.start_ns) * 1e-9).tolist()
        ivs = runs(stuck_t, gap_s=gap_s, min_len=1, source="wheel_odometry", cause="wheel odometry stuck")
        return TwistHealth(int(t.size), int(nonfinite.sum()), ivs)


def _repeated_nonzero(v: np.ndarray, repeats: int) -> np.ndarray:
    """Rows of v (N, 6) inside a run of more than ``repeats`` identical, not all-zero rows: a noisy wheel
    odometry never repeats a non-zero twist exactly (a robot at rest repeats zeros, which is fine)."""
    same = np.r_[False, np.all(v[1:] == v[:-1], axis=1)]
    start = np.flatnonzero(~same)
    length = np.diff(np.r_[start, v.shape[0]])
    run_len = np.repeat(length, length)
    return (run_len > repeats) & np.any(np.abs(np.nan_to_num(v)) > 0.0, axis=1)


def runs(
    t: list[float], gap_s: float, min_len: int = 3, source: str = "camera", cause: str = "laser ring lost"
) -> list[HealthInterval]:
    """Intervals of at least ``min_len`` times closer than ``gap_s`` to each other."""
    out, start, prev, n = [], None, None, 0
    for x in t:
        if prev is None or x - prev > gap_s:
            if start is not None and n >= min_len:
                out.append(HealthInterval(source, start, prev, cause))
            start, n = x, 0
        prev, n = x, n + 1
    if start is not None and n >= min_len:
        out.append(HealthInterval(source, start, prev, cause))
    return out
