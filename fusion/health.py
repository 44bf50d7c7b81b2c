"""Health and statistics of the estimator: what came in, what was fused, what was rejected and why.

Two kinds of bookkeeping:

* ``received`` counts (per source) and input faults found on arrival (non-finite IMU,
  duplicates, stalled clock, too late): never rewound;
* per-model NIS statistics, rejections at update time (gate, jump, slip) and intervals (slip
  bursts, IMU gaps): these are produced while measurements are applied, so they are part of the
  queue's snapshots and are rolled back and re-produced when late measurements force a replay.

Memory is bounded whatever the length of the run (``pipeodo live`` runs for hours):

* NIS is kept per model as running statistics (:class:`NisStats`): count, finite count and sum
  (the mean; expected: the measurement dimension m), the count inside the two-sided 95%
  chi-square band of dimension m (the band fraction; expected 0.95), a histogram of
  log10(NIS) with ``NIS_BINS_PER_DECADE`` bins per decade over [1e-6, 1e6] (the median, to
  within half a bin: 1.2 % relative) and the last ``NIS_WINDOW`` values (the self-switching
  test). Mean, band fraction and count are exact; only the median is read off the histogram.
* With ``max_intervals`` set (the live runner sets ``MAX_INTERVALS``; a replay of a log keeps
  them all, like its trajectory), at most that many intervals are kept in memory (the newest). Older ones are retired:
  written to ``interval_sink`` when one is set (the live runner streams them to
  ``intervals.jsonl`` in the session directory) and always added to per source/cause totals
  (count, total duration, first start, last end), which the summary reports as
  ``intervals_retired`` together with where the full list went (``intervals_file``).
* ``events`` stop at ``MAX_EVENTS`` (the first five of each input fault); every fault is still
  counted in ``rejected``.

Self-switching (DESIGN.md "Health"): when the mean NIS of a model's last ``NIS_WINDOW`` values
exceeds the 99.9% quantile of chi2(W m) / W, the model is switched off for ``OFF_S`` seconds
(an interval ``nis_out_of_band`` is recorded) and then back on with a fresh window.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Callable
from functools import lru_cache

import numpy as np
from scipy.stats import chi2

from fusion.update import nis_band

MAX_EVENTS = 500
MAX_INTERVALS = 1000
NIS_WINDOW = 50
OFF_S = 2.0
# NIS histogram: log10 bins over [10^NIS_LOG_MIN, 10^NIS_LOG_MAX], plus an underflow bin (0 and
# smaller values) and an overflow bin (larger values, inf)
NIS_LOG_MIN = -6
NIS_LOG_MAX = 6
NIS_BINS_PER_DECADE = 100
_NB = (NIS_LOG_MAX - NIS_LOG_MIN) * NIS_BINS_PER_DECADE


@lru_cache(maxsize=16)
def _window_limit(dim: int) -> float:
    return float(chi2.ppf(0.999, NIS_WINDOW * dim) / NIS_WINDOW)


@lru_cache(maxsize=16)
def _band(dim: int) -> tuple[float, float]:
    return nis_band(dim)


class NisStats:
    """Running NIS statistics of one model (bounded: a fixed histogram and a ring of the last
    ``NIS_WINDOW`` values, whatever the number of updates)."""

    __slots__ = ("count", "dim", "hi", "hist", "last", "lo", "n_finite", "n_in_band", "sum_finite")

    def __init__(self, dim: int) -> None:
        self.dim = int(dim)
        self.lo, self.hi = _band(self.dim)
        self.count = 0  # every recorded value (non-finite included)
        self.n_finite = 0
        self.sum_finite = 0.0
        self.n_in_band = 0
        self.hist: list[int] = [0] * (_NB + 2)  # a list: one increment per update is cheaper than numpy
        self.last: list[float] = [0.0] * NIS_WINDOW  # value number k at index k % NIS_WINDOW

    def add(self, v: float) -> None:
        v = float(v)
        n = self.count
        self.last[n % NIS_WINDOW] = v
        self.count = n + 1
        if v - v == 0.0:  # finite
            self.n_finite += 1
            self.sum_finite += v
            if self.lo <= v <= self.hi:
                self.n_in_band += 1
            if v <= 0.0:
                self.hist[0] += 1
            else:  # log bin 1.._NB, _NB + 1 overflow (inline: one call per update less)
                b = math.floor((math.log10(v) - NIS_LOG_MIN) * NIS_BINS_PER_DECADE)
                self.hist[0 if b < 0 else (_NB + 1 if b >= _NB else b + 1)] += 1

    def window(self) -> list[float]:
        """The last ``min(count, NIS_WINDOW)`` values, oldest first."""
        n = self.count
        if n <= NIS_WINDOW:
            return self.last[:n]
        i = n % NIS_WINDOW
        return self.last[i:] + self.last[:i]

    def median(self) -> float | None:
        """The median of the finite values from the histogram (geometric interpolation within
        the bin: relative error below 10^(1/NIS_BINS_PER_DECADE) - 1)."""
        n = self.n_finite
        if n == 0:
            return None
        half = 0.5 * n
        c = np.cumsum(np.asarray(self.hist, dtype=np.int64))
        b = int(np.searchsorted(c, half))
        if b == 0:
            return 0.0 if c[0] >= half else 10.0 ** NIS_LOG_MIN
        if b == _NB + 1:
            return float("inf")
        below = c[b - 1]
        u = (half - below) / self.hist[b] if self.hist[b] else 0.5
        return float(10.0 ** (NIS_LOG_MIN + (b - 1 + u) / NIS_BINS_PER_DECADE))

    def copy(self) -> NisStats:
        o = NisStats.__new__(NisStats)
        o.dim, o.lo, o.hi = self.dim, self.lo, self.hi
        o.count, o.n_finite, o.sum_finite, o.n_in_band = self.count, self.n_finite, self.sum_finite, self.n_in_band
        o.hist = list(self.hist)
        o.last = list(self.last)
        return o

    def as_dict(self) -> dict:
        n = self.n_finite
        return {
            "dim": self.dim,
            "count": self.count,
            "mean": self.sum_finite / n if n else None,
            "median": self.median(),
            "band_fraction": self.n_in_band / n if n else None,
            "band": list(_band(self.dim)),
        }


class Health:
    """The estimator's bookkeeping; every structure is bounded (see the module docstring).

    interval_sink: optional callable receiving each interval retired from memory (a dict with
    source, cause, t0_s, t1_s); set it before the run to keep the full list on disk.
    max_intervals: bound on the intervals kept in memory (None: all; ``pipeodo live`` uses
    :data:`MAX_INTERVALS`)."""

    def __init__(self, interval_sink: Callable[[dict], None] | None = None, max_intervals: int | None = None):
        if max_intervals is not None and max_intervals < 16:
            raise ValueError(f"max_intervals={max_intervals}: expected at least 16 (the rewindable tail is 8)")
        self.received: dict[str, int] = defaultdict(int)
        self.input_rejected: dict[str, int] = defaultdict(int)
        self.events: list[dict] = []
        self.interval_sink = interval_sink
        self.intervals_file: str | None = None  # where interval_sink writes (reported in the summary)
        self.max_intervals = max_intervals
        # intervals retired from memory (never rewound: far older than any snapshot's tail)
        self.intervals_retired: dict[str, dict] = {}
        self.n_intervals_retired = 0
        # rewindable
        self.fused: dict[str, int] = defaultdict(int)
        self.rejected: dict[str, int] = defaultdict(int)
        self.nis: dict[str, NisStats] = {}
        self.intervals: list[dict] = []
        self._input_ids: set[int] = set()  # intervals of inputs (IMU gaps, ...): a rewind keeps them
        self.spd_repairs = 0
        self.off_until: dict[str, float] = {}
        self.window_start: dict[str, int] = {}

    # -- arrival -------------------------------------------------------------------------
    def receive(self, source: str) -> None:
        self.received[source] += 1

    def reject_input(self, source: str, reason: str, t_s: float) -> None:
        key = f"{source}:{reason}"
        self.input_rejected[key] += 1
        if self.input_rejected[key] <= 5 and len(self.events) < MAX_EVENTS:
            self.events.append({"t_s": round(float(t_s), 6), "source": source, "reason": reason})

    # -- application (rewindable) ----------------------------------------------------------
    def enabled(self, model: str, t_s: float) -> bool:
        off = self.off_until.get(model)
        if off is None:
            return True
        if t_s < off:
            return False
        del self.off_until[model]
        return True

    def nis_record(self, model: str, dim: int, nis: float, accepted: bool, t_s: float | None = None) -> None:
        st = self.nis.get(model)
        if st is None:
            st = self.nis[model] = NisStats(dim)
        st.add(nis)
        if accepted:
            self.fused[model] += 1
        else:
            self.rejected[f"{model}:gate"] += 1
        n = st.count
        start = self.window_start.get(model, 0)
        if t_s is not None and n - start >= NIS_WINDOW and n % 10 == 0:
            w = st.window()
            if sum(min(v, 1e6) for v in w) / NIS_WINDOW > _window_limit(dim):
                self.off_until[model] = t_s + OFF_S
                self.window_start[model] = n
                self.interval(model, "nis_out_of_band", t_s, t_s + OFF_S)

    def reject(self, model: str, reason: str) -> None:
        self.rejected[f"{model}:{reason}"] += 1

    def interval(self, source: str, cause: str, t0_s: float, t1_s: float, *, input: bool = False) -> None:
        """Record (or extend, if it touches the last one of the same cause) an interval.

        ``input``: the interval belongs to an input as it arrived (an IMU gap, a stuck or
        saturated sample), which a rewind of the filter does not replay, so :meth:`restore`
        keeps it (measurement intervals are recorded again when the queue replays them)."""
        for iv in reversed(self.intervals[-8:]):
            if iv["source"] == source and iv["cause"] == cause and t0_s <= iv["t1_s"] + 1e-9:
                iv["t1_s"] = max(iv["t1_s"], t1_s)
                return
        iv = {"source": source, "cause": cause, "t0_s": float(t0_s), "t1_s": float(t1_s)}
        self.intervals.append(iv)
        if input:
            self._input_ids.add(id(iv))
        if self.max_intervals is not None and len(self.intervals) > self.max_intervals:
            self._retire(len(self.intervals) - self.max_intervals // 2)

    def _retire(self, n: int) -> None:
        """Move the ``n`` oldest intervals out of memory: to the sink and into the totals
        (in batches of half the bound, so the list is not shifted at every new interval)."""
        old = self.intervals[:n]
        del self.intervals[:n]
        for iv in old:
            self._input_ids.discard(id(iv))
        self.n_intervals_retired += n
        for iv in old:
            key = f"{iv['source']}:{iv['cause']}"
            tot = self.intervals_retired.get(key)
            if tot is None:
                tot = self.intervals_retired[key] = {"count": 0, "total_s": 0.0, "first_t0_s": iv["t0_s"],
                                                     "last_t1_s": iv["t1_s"]}
            tot["count"] += 1
            tot["total_s"] += iv["t1_s"] - iv["t0_s"]
            tot["first_t0_s"] = min(tot["first_t0_s"], iv["t0_s"])
            tot["last_t1_s"] = max(tot["last_t1_s"], iv["t1_s"])
            if self.interval_sink is not None:
                self.interval_sink(dict(iv))

    def snapshot(self):
        return (
            dict(self.fused),
            dict(self.rejected),
            {k: v.copy() for k, v in self.nis.items()},
            [dict(iv) for iv in self.intervals[-8:]],
            self.n_intervals_retired + len(self.intervals),  # absolute count: retirement does not shift it
            self.spd_repairs,
            dict(self.off_until),
            dict(self.window_start),
        )

    def restore(self, s) -> None:
        fused, rejected, nis, tail, n_iv, spd, off, ws = s
        self.off_until = dict(off)
        self.window_start = dict(ws)
        self.fused = defaultdict(int, fused)
        self.rejected = defaultdict(int, rejected)
        self.nis = {k: v.copy() for k, v in nis.items()}  # the snapshot may be restored again
        n = max(0, n_iv - self.n_intervals_retired)
        kept = [iv for iv in self.intervals[n:] if id(iv) in self._input_ids]  # inputs are not replayed
        del self.intervals[n:]
        lo = max(0, n - len(tail))
        was_input = [id(iv) in self._input_ids for iv in self.intervals[lo:n]]
        for iv in self.intervals[lo:n]:
            self._input_ids.discard(id(iv))
        copies = [dict(iv) for iv in tail[max(0, len(tail) - n):]]
        self.intervals[lo:n] = copies
        for iv, flag in zip(copies, was_input):
            if flag:
                self._input_ids.add(id(iv))
        self.intervals.extend(kept)
        self.spd_repairs = spd

    # -- summary -------------------------------------------------------------------------
    def nis_summary(self) -> dict:
        return {k: v.as_dict() for k, v in self.nis.items()}

    def summary(self) -> dict:
        out = {
            "received": dict(self.received),
            "fused": dict(self.fused),
            "rejected": {**dict(self.input_rejected), **dict(self.rejected)},
            "rejected_total": int(sum(self.input_rejected.values()) + sum(self.rejected.values())),
            "nis": self.nis_summary(),
            "intervals": list(self.intervals),
            "events": list(self.events),
            "covariance_repairs": self.spd_repairs,
        }
        if self.n_intervals_retired:
            out["intervals_retired"] = {
                "count": self.n_intervals_retired,
                "note": f"the oldest {self.n_intervals_retired} intervals are not listed in 'intervals' (at most "
                        f"{self.max_intervals} are kept in memory)"
                        + (f"; they were written to {self.intervals_file}" if self.intervals_file else "")
                        + "; by_cause has their totals per source:cause",
                "file": self.intervals_file,
                "by_cause": {k: dict(v) for k, v in self.intervals_retired.items()},
            }
        return out
