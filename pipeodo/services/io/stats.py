"""Per-topic timing of a log: rate, gaps and time jumps (for ``pipeodo info``), by the source monitor.

A *gap* is an inter-message interval (bag log time) longer than ``gap_periods`` (3, from
``robot.health.info``) times the topic's median period (and than ``gap_min_s``, 0 there); a *time
jump* is a header stamp smaller than the previous one in log order (stamps going backwards). Both
come from :class:`~pipeodo.core.monitor.SourceMonitor`: one over the sorted log times with the
median period as its nominal one, one over the header stamps for the steps back.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeodo.core.health_config import HealthConfig, SourceMonitorConfig
from pipeodo.core.monitor import SourceMonitor

_INFO_DEFAULT = HealthConfig().info


@dataclass(frozen=True, slots=True)
class TopicTiming:
    count: int
    first_ns: int | None
    last_ns: int | None
    rate_hz: float | None  # (count - 1) / span; None below two messages
    median_period_s: float | None
    max_gap_s: float | None
    n_gaps: int
    n_backwards: int
    max_backwards_s: float

    @property
    def duration_s(self) -> float:
        return 0.0 if self.first_ns is None else (self.last_ns - self.first_ns) * 1e-9


def timing(log_ns: np.ndarray, header_ns: np.ndarray | None = None, gap_factor: float | None = None,
           config: SourceMonitorConfig = _INFO_DEFAULT) -> TopicTiming:
    """Timing of one topic from its log times (and header stamps, in the same order).

    config: the monitor thresholds (``robot.health.info``); gap_factor, if given, replaces its
    ``gap_periods``."""
    if gap_factor is not None:
        config = config.model_copy(update={"gap_periods": float(gap_factor)})
    log_ns = np.asarray(log_ns, dtype=np.int64)
    hdr = log_ns if header_ns is None else np.asarray(header_ns, dtype=np.int64)
    n = len(log_ns)
    if n == 0:
        return TopicTiming(0, None, None, None, None, None, 0, 0, 0.0)
    stamps = SourceMonitor("header", config)
    stamps.feed(hdr)
    n_back, max_back = stamps.n_steps_back, stamps.max_step_back_ns * 1e-9
    if n < 2:
        return TopicTiming(n, int(log_ns[0]), int(log_ns[0]), None, None, None, 0, n_back, max_back)
    t = np.sort(log_ns)  # integer ns: no rounding at the gap threshold
    med_ns = float(np.median(np.diff(t)))
    mon = SourceMonitor("log", config, period_ns=med_ns)
    mon.feed(t)
    mon.finish()
    span = (mon.max_ns - mon.min_ns) * 1e-9
    rate = (n - 1) / span if span > 0 else None
    # a gap longer than a clock jump is still a gap here; no period (all stamps equal): no gap
    n_gaps = mon.counts["gap"] + mon.counts["clock_jump_forward"] if med_ns > 0 else 0
    return TopicTiming(n, mon.min_ns, mon.max_ns, rate, med_ns * 1e-9, mon.max_step_ns * 1e-9, n_gaps, n_back, max_back)


def log_timing(log, topics=None, config: SourceMonitorConfig | None = None) -> dict[str, TopicTiming]:
    """{topic: TopicTiming} of a :class:`~pipeodo.services.io.reader.RunLog` (reads it once, no decoding);
    config: the monitor thresholds (default: the log's ``robot.health.info``)."""
    cfg = log.robot.health.info if config is None else config
    return {t: timing(a, b, config=cfg) for t, (a, b) in log.stamps(topics).items()}
