"""Per-topic timing of a log: rate, gaps and time jumps (for ``pipeodo info``), vectorised.

A *gap* is an inter-message interval (bag log time) longer than ``gap_factor`` (3) times
the topic's median period; a *time jump* is a header stamp smaller than the previous
one in log order (stamps going backwards).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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


def timing(log_ns: np.ndarray, header_ns: np.ndarray | None = None, gap_factor: float = 3.0) -> TopicTiming:
    """Timing of one topic from its log times (and header stamps, in the same order)."""
    log_ns = np.asarray(log_ns, dtype=np.int64)
    hdr = log_ns if header_ns is None else np.asarray(header_ns, dtype=np.int64)
    n = len(log_ns)
    if n == 0:
        return TopicTiming(0, None, None, None, None, None, 0, 0, 0.0)
    first, last = int(log_ns.min()), int(log_ns.max())
    dh = np.diff(hdr)
    back = dh < 0
    n_back = int(back.sum())
    max_back = float(-dh[back].min() * 1e-9) if n_back else 0.0
    if n < 2:
        return TopicTiming(n, first, last, None, None, None, 0, n_back, max_back)
    d_ns = np.diff(np.sort(log_ns))  # integer ns: no rounding at the gap threshold
    span = (last - first) * 1e-9
    rate = (n - 1) / span if span > 0 else None
    med_ns = float(np.median(d_ns))
    n_gaps = int((d_ns > gap_factor * med_ns).sum()) if med_ns > 0 else 0
    med, dmax = med_ns * 1e-9, float(d_ns.max()) * 1e-9
    return TopicTiming(n, first, last, rate, med, dmax, n_gaps, n_back, max_back)


def log_timing(log, topics=None) -> dict[str, TopicTiming]:
    """{topic: TopicTiming} of a :class:`~pipeodo.services.io.reader.RunLog` (reads it once, no decoding)."""
    return {t: timing(a, b) for t, (a, b) in log.stamps(topics).items()}
