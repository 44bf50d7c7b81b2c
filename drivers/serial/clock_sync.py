"""Map a device clock onto the host clock from one-way messages (passive synchronisation).

Each message carries the device time ``t_dev`` at which it was made and is received by the
host at ``t_rx = t_dev + offset + delay`` with a random, non-negative transport delay.
The smallest observed ``t_rx - t_dev`` is the best bound on the offset; because the two
oscillators drift apart, the bound is allowed to grow by at most ``max_skew`` per second
of device time (E. Olson, "A passive solution to the sensor synchronization problem",
IROS 2010). The estimate then follows the lower envelope of the delays: it drops at once
when a fast message arrives and rises slowly when the device clock runs slow.
"""

from __future__ import annotations


class PassiveClockSync:
    """Offset of a device clock against the host clock, both in integer nanoseconds."""

    def __init__(self, max_skew: float = 200e-6) -> None:
        self.max_skew = max_skew
        self.offset_ns: int | None = None
        self._t_dev_last: int | None = None
        self.resets = 0
        self.samples = 0  # updates since the last (re)start; the minimum needs a few to settle

    def update(self, t_dev_ns: int, t_rx_ns: int) -> int:
        """Feed one (device time, host receive time) pair; return the host time of ``t_dev_ns``."""
        o = t_rx_ns - t_dev_ns
        if self.offset_ns is None or self._t_dev_last is None or t_dev_ns < self._t_dev_last:
            if self._t_dev_last is not None and t_dev_ns < self._t_dev_last:
                self.resets += 1  # the device restarted its clock
            self.offset_ns = o
            self.samples = 0
        else:
            grown = self.offset_ns + int(self.max_skew * (t_dev_ns - self._t_dev_last))
            self.offset_ns = min(o, grown)
        self._t_dev_last = t_dev_ns
        self.samples += 1
        return t_dev_ns + self.offset_ns

    def to_host(self, t_dev_ns: int) -> int:
        if self.offset_ns is None:
            raise ValueError("clock sync has no measurement yet")
        return t_dev_ns + self.offset_ns


class HostClock:
    """The host clock the drivers stamp with: wall time in ns, optionally accelerated.

    ``speed`` > 1 runs a simulated session faster than real time (device models and
    drivers share one instance, so every stamp stays consistent). ``now_ns`` is monotonic:
    it is the wall time at construction plus the scaled monotonic time elapsed since.
    """

    def __init__(self, speed: float = 1.0, start_ns: int | None = None) -> None:
        import time

        if speed <= 0:
            raise ValueError(f"clock speed must be positive (got {speed})")
        self.speed = float(speed)
        self._mono0 = time.monotonic_ns()
        self.start_ns = time.time_ns() if start_ns is None else int(start_ns)

    def now_ns(self) -> int:
        import time

        return self.start_ns + int((time.monotonic_ns() - self._mono0) * self.speed)

    def sleep_until(self, t_ns: int, stop=None) -> None:
        """Sleep until host time ``t_ns``; returns early if ``stop`` (an Event) is set."""
        import time

        dt = (t_ns - self.now_ns()) / self.speed / 1e9
        if dt <= 0:
            return
        if stop is not None:
            stop.wait(dt)
        else:
            time.sleep(dt)

    def sleep(self, dt_s: float, stop=None) -> None:
        self.sleep_until(self.now_ns() + int(dt_s * 1e9), stop)
