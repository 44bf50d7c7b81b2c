"""What the live runner sees of each source (rate, gaps, order, non-finite, stuck IMU).
"""

from __future__ import annotations

import logging
from collections import deque

import numpy as np

from pipeodo.core import types as pt
from pipeodo.core.config import ImuConfig
from pipeodo.core.freeze import IMU_GROUPS, imu_channel_model
from pipeodo.core.health_config import HealthConfig, SourceMonitorConfig
from pipeodo.core.monitor import SourceMonitor

log = logging.getLogger(__name__)


class SensorHealth:
    """What the runner sees of one source (the driver adds its own counters via ``health()``): the
    stream's stamps and values go through the one source monitor
    (:class:`pipeodo.core.monitor.SourceMonitor`, the robot's ``[health.live]`` thresholds: a gap
    after 3 nominal periods, an IMU channel stuck when it repeats longer than its noise, quantisation
    and the motion make plausible (the whole sample after at least 50 repeats), healthy above 0.5 of
    the rate);
    the host-time rate and the age of the newest message are the runner's own."""

    def __init__(self, rate_hz_expected: float | None = None, monitor: SourceMonitorConfig | None = None,
                 imu: ImuConfig | None = None) -> None:
        self.rate_hz_expected = rate_hz_expected
        self.imu_cfg = imu if imu is not None else ImuConfig()  # an IMU's noise and quantisation (freezes)
        self.cfg = monitor if monitor is not None else HealthConfig().live
        self._period_ns = 1e9 / rate_hz_expected if rate_hz_expected else None
        # made on the first message: six channels (stuck, NaN) for an IMU, stamps only otherwise
        self.monitor: SourceMonitor | None = None
        self.count = 0
        self.last_t_ns: int | None = None
        self.first_t_ns: int | None = None
        self.stuck_events = 0
        self._recent: deque = deque(maxlen=256)

    def observe(self, msg, t_host_ns: int) -> None:
        t = msg.t_ns
        imu = isinstance(msg, pt.ImuSample)
        if self.monitor is None:
            if imu:
                lsb, sigma = imu_channel_model(self.imu_cfg)
                self.monitor = SourceMonitor("imu", self.cfg, self._period_ns, n_channels=6, lsb=lsb,
                                             noise_sigma=sigma, groups=IMU_GROUPS)
            else:
                self.monitor = SourceMonitor("source", self.cfg, self._period_ns, n_channels=0)
        if imu:
            vals = (*np.asarray(msg.gyro_B).tolist(), *np.asarray(msg.accel_B).tolist())
            was_stuck = self.stuck
            self.monitor.update(t, vals)
            self.stuck_events += int(self.stuck and not was_stuck)
        else:
            self.monitor.update(t)
        if self.first_t_ns is None:
            self.first_t_ns = t
        self.last_t_ns = max(t, self.last_t_ns or t)
        self.count += 1
        self._recent.append(t_host_ns)

    @property
    def gaps(self) -> int:
        c = self.monitor.counts if self.monitor is not None else {}
        return c.get("gap", 0) + c.get("clock_jump_forward", 0)

    @property
    def reordered(self) -> int:
        c = self.monitor.counts if self.monitor is not None else {}
        return c.get("reordered", 0) + c.get("clock_jump_back", 0)

    @property
    def non_finite(self) -> int:
        return self.monitor.counts["nonfinite"] if self.monitor is not None else 0

    @property
    def stuck(self) -> bool:
        """Some IMU channel is frozen now (:mod:`pipeodo.core.freeze`: all six, a triad or one axis)."""
        return self.monitor is not None and self.monitor.k == 6 and self.monitor.stuck_mask != 0

    def rate_hz(self, now_ns: int, window_s: float = 2.0) -> float:
        # a copy (one C call under the GIL): the dispatcher appends while the status thread reads
        r = tuple(self._recent)
        lo = now_ns - int(window_s * 1e9)
        n = sum(1 for t in r if t >= lo)
        if n == len(r) and len(r) >= 2:  # the deque is shorter than the window
            span = (r[-1] - r[0]) / 1e9
            return (len(r) - 1) / span if span > 0 else 0.0
        return n / window_s

    def as_dict(self, now_ns: int) -> dict:
        rate = self.rate_hz(now_ns)
        age_s = None if self.last_t_ns is None else (now_ns - self.last_t_ns) / 1e9
        ok = self.count > 0 and self.non_finite == 0 and not self.stuck
        if self.rate_hz_expected:
            fresh = age_s is not None and age_s < 1.0 + 5.0 / self.rate_hz_expected
            ok = ok and rate > self.cfg.rate_min_fraction * self.rate_hz_expected and fresh
        return {
            "healthy": bool(ok),
            "count": self.count,
            "rate_hz": round(rate, 2),
            "rate_hz_expected": self.rate_hz_expected,
            "age_s": None if age_s is None else round(age_s, 3),
            "span_s": None if self.first_t_ns is None else round((self.last_t_ns - self.first_t_ns) / 1e9, 3),
            "gaps": self.gaps,
            "reordered": self.reordered,
            "non_finite": self.non_finite,
            "stuck": self.stuck,
        }
