"""What the live runner sees of each source (rate, gaps, order, non-finite, stuck IMU).
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from pipeodo.core import types as pt

log = logging.getLogger(__name__)


@dataclass
class SensorHealth:
    """What the runner sees of one source (the driver adds its own counters via ``health()``)."""

    rate_hz_expected: float | None = None
    count: int = 0
    last_t_ns: int | None = None
    first_t_ns: int | None = None
    gaps: int = 0
    reordered: int = 0
    non_finite: int = 0
    stuck_run: int = 0  # consecutive identical IMU readings
    stuck_events: int = 0
    _recent: deque = field(default_factory=lambda: deque(maxlen=256), repr=False)
    _last_val: tuple | None = field(default=None, repr=False)

    def observe(self, msg, t_host_ns: int) -> None:
        t = msg.t_ns
        if self.last_t_ns is not None:
            if t < self.last_t_ns:
                self.reordered += 1
            elif self.rate_hz_expected and (t - self.last_t_ns) > 3e9 / self.rate_hz_expected:
                self.gaps += 1
        if self.first_t_ns is None:
            self.first_t_ns = t
        self.last_t_ns = max(t, self.last_t_ns or t)
        self.count += 1
        self._recent.append(t_host_ns)
        if isinstance(msg, pt.ImuSample):
            g, a = msg.gyro_B, msg.accel_B
            if not (np.all(np.isfinite(g)) and np.all(np.isfinite(a))):
                self.non_finite += 1
            val = (*np.asarray(g).tolist(), *np.asarray(a).tolist())
            if val == self._last_val:
                self.stuck_run += 1
                if self.stuck_run == 50:
                    self.stuck_events += 1
            else:
                self.stuck_run = 0
            self._last_val = val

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
        ok = self.count > 0 and self.non_finite == 0 and self.stuck_run < 50
        if self.rate_hz_expected:
            fresh = age_s is not None and age_s < 1.0 + 5.0 / self.rate_hz_expected
            ok = ok and rate > 0.5 * self.rate_hz_expected and fresh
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
            "stuck": self.stuck_run >= 50,
        }
