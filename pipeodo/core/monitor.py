"""One watcher for one stream of stamped samples (DESIGN.md "Health"), the same live and in replay.

:class:`SourceMonitor` watches the stamps (and, for vector sensors such as the IMU, the values) of
one source and reports :class:`MonitorInterval` s with a cause:

* ``gap``: a stamp later than the latest one before it by more than
  ``max(gap_periods * period, gap_min_s)``; ``clock_jump_forward``: later by more than
  ``clock_jump_s`` (and than the gap threshold); ``clock_jump_back``: earlier than the latest one
  by more than ``clock_jump_s`` (a clock reset: the new clock is followed from there on);
* ``reordered``: a stamp earlier than the latest one before it (a late sample); ``duplicate``: equal to it;
* ``rate_low`` / ``rate_high``: the count of samples in a window of ``rate_window_s`` (windows laid
  end to end from the first sample, on the clock of the latest stamp) outside
  ``[rate_min_fraction, rate_max_fraction]`` times the nominal rate (only with a nominal period);
* ``nonfinite``: a NaN or inf in any channel; ``saturated``: a finite sample with a channel at or
  beyond ``saturation_fraction`` of its full scale (only with a full scale);
* ``stuck`` (all channels), ``stuck_group`` (``channel``: the index of a group of channels given
  to the monitor, e.g. the gyro triad) and ``stuck_channel`` (one channel, ``channel``): values
  repeated longer than their noise, quantisation and recent motion make plausible
  (:class:`pipeodo.core.freeze.FreezeDetector`, thresholds ``stuck_repeats``,
  ``stuck_channel_repeats``, ``freeze_*``); an entity inside a larger stuck one is not reported
  apart. The interval starts at the first repeated sample (the detector knows the run's start when
  it judges it implausible); ``n_samples`` counts the repeats from there. Values are compared
  between *accepted* samples only: finite and stamped later than every sample before them (a late,
  duplicate or NaN sample neither breaks nor extends a frozen stretch).

Per-sample causes (reordered, duplicate, nonfinite, saturated, stuck, stuck_channel) are joined into
one interval while the flagged samples follow each other within ``merge_s``: ``t0_ns``/``t1_ns`` are
the smallest and largest stamp of the flagged samples, ``n_samples`` their count. A gap or clock jump
is one interval per step (``t0_ns`` the latest stamp before, ``t1_ns`` the new one; a step back has
``t0_ns == t1_ns`` at the new stamp), ``value`` the step in seconds (negative back). A rate interval
covers whole windows; ``value`` is the lowest (``rate_low``) or highest (``rate_high``) rate, Hz.

:meth:`SourceMonitor.feed` takes a block (or one sample: :meth:`SourceMonitor.update`) and returns
one flag word per sample (the ``FLAG_*`` bits), so a consumer can drop flagged samples at once. The
state carried between blocks makes the result independent of how a stream is cut:
feeding a recording sample by sample, in blocks or whole (:func:`monitor_array`) gives the same
flags, counters and, after :meth:`SourceMonitor.finish`, the same intervals.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import pairwise

import numpy as np

from pipeodo.core import freeze as fz
from pipeodo.core.errors import PipeodoError
from pipeodo.core.health_config import SourceMonitorConfig

FLAG_GAP = 1
FLAG_CLOCK_JUMP_FORWARD = 2
FLAG_CLOCK_JUMP_BACK = 4
FLAG_REORDERED = 8
FLAG_DUPLICATE = 16
FLAG_NONFINITE = 32
FLAG_SATURATED = 64
FLAG_STUCK = 128
FLAG_STUCK_CHANNEL = 256
FLAG_STUCK_GROUP = 512
FLAGS_STUCK = FLAG_STUCK | FLAG_STUCK_GROUP | FLAG_STUCK_CHANNEL
_STUCK_FLAG = {fz.ALL: FLAG_STUCK, fz.GROUP: FLAG_STUCK_GROUP, fz.CHANNEL: FLAG_STUCK_CHANNEL}

#: per-sample causes and their flag, in the order their intervals are built
_SAMPLE_CAUSES = (("reordered", FLAG_REORDERED), ("duplicate", FLAG_DUPLICATE), ("nonfinite", FLAG_NONFINITE),
                  ("saturated", FLAG_SATURATED))
CAUSES = ("gap", "clock_jump_forward", "clock_jump_back", "reordered", "duplicate", "rate_low", "rate_high",
          "nonfinite", "saturated", "stuck", "stuck_group", "stuck_channel")


class MonitorError(PipeodoError):
    """A stream fed to a :class:`SourceMonitor` that does not fit it (shape, channel count)."""


@dataclass(frozen=True, slots=True)
class MonitorInterval:
    """One interval of one cause (see the module docstring for the meaning of each field per cause)."""

    source: str
    cause: str
    t0_ns: int
    t1_ns: int
    n_samples: int
    channel: int = -1  # stuck_channel: the channel, stuck_group: the group; -1 for every other cause
    value: float = 0.0  # gap / clock jump: the step, s; rate: the extreme rate, Hz

    @property
    def duration_s(self) -> float:
        return (self.t1_ns - self.t0_ns) * 1e-9


@dataclass(slots=True)
class _Run:
    """An open run of flagged samples (per-sample causes) or of out-of-band rate windows."""

    t0: int
    t1: int
    n: int
    last: int  # stamp of the last flagged sample (merge test) or index of the last window
    value: float = 0.0


class SourceMonitor:
    """Watches one source: ``SourceMonitor(source, config, period_ns=None, full_scale=None, n_channels=0)``.

    source: the name reported in the intervals. config: thresholds (``robot.health.<user>``).
    period_ns: nominal period in ns (``1e9 / rate_hz``; None: no gap and rate tests).
    full_scale: per-channel (or one) full scale of the values (None: no saturation test).
    n_channels: channels per sample (0: stamps only, e.g. camera frames).
    lsb, noise_sigma, groups: the channels' quantisation step and white-noise sigma per sample
    (None: the step is learned from the data, no noise model) and the groups judged together, for
    the stuck tests (:class:`pipeodo.core.freeze.FreezeDetector`; for an IMU
    :func:`pipeodo.core.freeze.imu_channel_model` and :data:`pipeodo.core.freeze.IMU_GROUPS`).
    """

    def __init__(self, source: str, config: SourceMonitorConfig, period_ns: float | None = None,
                 full_scale: np.ndarray | float | None = None, n_channels: int = 0, lsb=None,
                 noise_sigma=None, groups=()) -> None:
        self.source, self.cfg, self.k = source, config, int(n_channels)
        self.period_ns = None if period_ns is None or period_ns <= 0 else float(period_ns)
        self.gap_ns = (
            None if self.period_ns is None else max(config.gap_periods * self.period_ns, config.gap_min_s * 1e9)
        )
        self.jump_ns = config.clock_jump_s * 1e9
        self.merge_ns = config.merge_s * 1e9
        self.win_ns = round(config.rate_window_s * 1e9)
        self.sat = None
        if full_scale is not None and self.k:
            self.sat = config.saturation_fraction * np.broadcast_to(np.asarray(full_scale, dtype=np.float64), (self.k,))
        self._sat_l = None if self.sat is None else self.sat.tolist()
        self._fwd_lim = self.jump_ns if self.gap_ns is None else max(self.jump_ns, self.gap_ns)
        self.count = 0
        self.min_ns: int | None = None
        self.max_ns: int | None = None
        self.max_step_ns: int | None = None  # largest step of a stamp past the latest one before it
        self.n_steps_back = 0  # stamps smaller than the previous sample's (arrival order)
        self.max_step_back_ns = 0
        self.counts: dict[str, int] = dict.fromkeys(CAUSES, 0)  # flagged samples / steps / windows per cause
        self.intervals: list[MonitorInterval] = []  # closed intervals, in the order they closed
        self._prev: int | None = None  # stamp of the previous sample
        self._ref: int | None = None  # latest stamp since the last clock reset
        rate = None if self.period_ns is None else 1e9 / self.period_ns
        self.freeze = fz.FreezeDetector(self.k, config, rate, lsb, noise_sigma, groups, self.sat) if self.k else None
        self._open: dict[tuple[str, int], _Run] = {}
        self._bin: tuple[int, int, int] | None = None  # (origin ns, open window index, its count)
        self._rate_open: _Run | None = None
        self._rate_cause = ""

    @property
    def repeats(self) -> int:
        """How many times in a row the last accepted sample repeated all its channels (0: it did not)."""
        return self.freeze.repeats if self.freeze is not None else 0

    @property
    def channel_repeats(self) -> tuple[int, ...]:
        """The same, per channel."""
        return tuple(self.freeze.run) if self.freeze is not None else ()

    @property
    def stuck_mask(self) -> int:
        """Bit mask of the channels stuck at the last accepted sample (0: none)."""
        return self.freeze.mask if self.freeze is not None else 0

    # -- input ---------------------------------------------------------------------------
    def update(self, t_ns: int, values=None) -> int:
        """One sample; returns its flag word. A scalar path (no numpy per sample) with the same
        result as :meth:`feed` of a block of one."""
        t = int(t_ns)
        vals = self._check_one(values)
        ref = self._ref
        start = ref is None or t < ref - self.jump_ns
        step = 0 if ref is None else t - ref
        self._ref = t if start else max(ref, t)
        f = 0
        if start:
            if step < 0:
                f = FLAG_CLOCK_JUMP_BACK
                self._step_interval("clock_jump_back", t, t, step)
        elif step > self._fwd_lim:
            f = FLAG_CLOCK_JUMP_FORWARD
            self._step_interval("clock_jump_forward", t - step, t, step)
        elif self.gap_ns is not None and step > self.gap_ns:
            f = FLAG_GAP
            self._step_interval("gap", t - step, t, step)
        elif step < 0:
            f = FLAG_REORDERED
        elif step == 0:
            f = FLAG_DUPLICATE
        if self.period_ns is not None:
            self._rate_one(self._ref, start or f == FLAG_CLOCK_JUMP_FORWARD)
        if vals is not None:
            f = self._value_one(t, vals, f)
        for cause, bit in _SAMPLE_CAUSES:
            if f & bit:
                self.counts[cause] += 1
                self._run_one(cause, t, -1)
        self.count += 1
        self.min_ns = t if self.min_ns is None else min(self.min_ns, t)
        self.max_ns = t if self.max_ns is None else max(self.max_ns, t)
        if not start:
            self.max_step_ns = step if self.max_step_ns is None else max(self.max_step_ns, step)
        if self._prev is not None and t < self._prev:
            self.n_steps_back += 1
            self.max_step_back_ns = max(self.max_step_back_ns, self._prev - t)
        self._prev = t
        return f

    def _check_one(self, values) -> tuple[float, ...] | None:
        if values is None:
            if self.k:
                raise MonitorError(f"{self.source}: values missing (the monitor watches {self.k} channel(s))")
            return None
        if isinstance(values, np.ndarray):
            vals = tuple(values.astype(np.float64, copy=False).reshape(-1).tolist())
        else:
            vals = tuple(float(x) for x in values)
        if len(vals) != self.k:
            raise MonitorError(f"{self.source}: a sample of {len(vals)} value(s), expected {self.k}")
        return vals

    def _step_interval(self, cause: str, t0: int, t1: int, step: int) -> None:
        self.counts[cause] += 1
        self.intervals.append(MonitorInterval(self.source, cause, t0, t1, 1, value=step * 1e-9))

    def _rate_one(self, clock: int, restart: bool) -> None:
        if restart or self._bin is None:
            self._close_rate()
            self._bin = (clock, 0, 1)
            return
        origin, b0, c0 = self._bin
        if (clock - origin) // self.win_ns == b0:
            self._bin = (origin, b0, c0 + 1)
        else:
            self._rate_windows(np.array([clock], dtype=np.int64))

    def _value_one(self, t: int, vals: tuple[float, ...], f: int) -> int:
        if not all(math.isfinite(x) for x in vals):
            return f | FLAG_NONFINITE
        if self._sat_l is not None and any(abs(x) >= s for x, s in zip(vals, self._sat_l)):
            f |= FLAG_SATURATED
        if f & (FLAG_REORDERED | FLAG_DUPLICATE):
            return f
        return f | self._freeze_one(t, vals)

    def _freeze_one(self, t: int, vals) -> int:
        """Feed an accepted sample to the freeze detector; count and join its stuck entities."""
        fr = self.freeze
        fr.update(t, vals)
        f = 0
        for r in fr.runs:
            f |= _STUCK_FLAG[r.kind]
            if r in fr.started:  # judged now, stuck since its first repeat
                self.counts[r.kind] += r.n
                self._run_from(r.kind, r.t0_ns, t, r.n, r.index)
            else:
                self.counts[r.kind] += 1
                self._run_one(r.kind, t, r.index)
        return f

    def _run_from(self, cause: str, t0: int, t: int, n: int, ch: int) -> None:
        """Open (or extend) the interval of ``cause`` with a run of ``n`` samples from ``t0`` to ``t``."""
        key = (cause, ch)
        run = self._open.get(key)
        if run is not None and t0 - run.last <= self.merge_ns:
            run.t0, run.t1, run.n, run.last = min(run.t0, t0), max(run.t1, t), run.n + n, t
            return
        if run is not None:
            self._close(cause, run, ch)
        self._open[key] = _Run(t0, t, n, t)

    def _run_one(self, cause: str, t: int, ch: int) -> None:
        key = (cause, ch)
        run = self._open.get(key)
        if run is not None and abs(t - run.last) <= self.merge_ns:
            run.t0, run.t1, run.n, run.last = min(run.t0, t), max(run.t1, t), run.n + 1, t
            return
        if run is not None:
            self._close(cause, run, ch)
        self._open[key] = _Run(t, t, 1, t)

    def feed(self, t_ns: np.ndarray, values: np.ndarray | None = None) -> np.ndarray:
        """A block of samples in arrival order: stamps (n,) and values (n, n_channels) or None;
        returns one flag word per sample (uint16)."""
        t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
        n = t.shape[0]
        flags = np.zeros(n, dtype=np.uint16)
        if n == 0:
            return flags
        v = self._check_values(values, n)
        rb, start = self._reference(t)
        step = t - rb
        self._stamp_flags(t, step, start, flags)
        self._rate(t, rb, start, flags)
        if v is not None:
            self._value_flags(t, v, flags)
        self._sample_intervals(t, flags)
        self._counters(t, step, start)
        return flags

    def finish(self) -> list[MonitorInterval]:
        """Close the open intervals (end of the stream) and return every interval, sorted by start.
        The open rate window is incomplete and not judged."""
        for (cause, ch), run in sorted(self._open.items()):
            self._close(cause, run, ch)
        self._open.clear()
        self._close_rate()
        self._bin = None
        return sorted(self.intervals, key=lambda iv: (iv.t0_ns, iv.cause, iv.channel, iv.t1_ns, iv.n_samples, iv.value))

    def _check_values(self, values, n: int) -> np.ndarray | None:
        if values is None:
            if self.k:
                raise MonitorError(f"{self.source}: values missing (the monitor watches {self.k} channel(s))")
            return None
        v = np.asarray(values, dtype=np.float64)
        if v.ndim == 1 and self.k == 1:
            v = v.reshape(-1, 1)
        if v.shape != (n, self.k):
            raise MonitorError(f"{self.source}: values of shape {v.shape}, expected ({n}, {self.k})")
        return v

    # -- stamps --------------------------------------------------------------------------
    def _reference(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(latest stamp before each sample, whether the sample starts a clock: the first one or
        one after a clock jump back)."""
        n = t.shape[0]
        rb = np.empty(n, dtype=np.int64)
        start = np.zeros(n, dtype=bool)
        i0, ref = 0, self._ref
        if ref is None:  # the first sample of the stream
            start[0], rb[0], ref, i0 = True, t[0], int(t[0]), 1
        while i0 < n:
            seg = t[i0:]
            cm = np.maximum(np.maximum.accumulate(seg), ref)
            before = np.concatenate(([ref], cm[:-1]))
            back = np.flatnonzero(seg < before - self.jump_ns)
            if back.size == 0:
                rb[i0:] = before
                ref = int(cm[-1])
                break
            j = int(back[0])  # a clock reset: the sample starts a new clock
            rb[i0:i0 + j + 1] = before[:j + 1]
            start[i0 + j] = True
            ref, i0 = int(seg[j]), i0 + j + 1
        self._ref = ref
        return rb, start

    def _stamp_flags(self, t: np.ndarray, step: np.ndarray, start: np.ndarray, flags: np.ndarray) -> None:
        later = ~start
        back = start & (step < 0)
        back[0] &= self._prev is not None
        jump = later & (step > self._fwd_lim)
        flags[back] |= FLAG_CLOCK_JUMP_BACK
        flags[jump] |= FLAG_CLOCK_JUMP_FORWARD
        flags[later & (step < 0)] |= FLAG_REORDERED
        flags[later & (step == 0)] |= FLAG_DUPLICATE
        if self.gap_ns is not None:
            flags[later & (step > self.gap_ns) & ~jump] |= FLAG_GAP
        for cause, mask in (("gap", (flags & FLAG_GAP) > 0), ("clock_jump_forward", jump), ("clock_jump_back", back)):
            for i in np.flatnonzero(mask).tolist():
                t1 = int(t[i])
                t0 = t1 if cause == "clock_jump_back" else t1 - int(step[i])
                self.intervals.append(MonitorInterval(self.source, cause, t0, t1, 1, value=float(step[i]) * 1e-9))
            self.counts[cause] += int(mask.sum())

    def _counters(self, t: np.ndarray, step: np.ndarray, start: np.ndarray) -> None:
        self.count += t.shape[0]
        lo, hi = int(t.min()), int(t.max())
        self.min_ns = lo if self.min_ns is None else min(self.min_ns, lo)
        self.max_ns = hi if self.max_ns is None else max(self.max_ns, hi)
        s = step[~start]
        if s.size:
            m = int(s.max())
            self.max_step_ns = m if self.max_step_ns is None else max(self.max_step_ns, m)
        d = np.diff(t) if self._prev is None else np.diff(t, prepend=self._prev)
        back = d[d < 0]
        if back.size:
            self.n_steps_back += int(back.size)
            self.max_step_back_ns = max(self.max_step_back_ns, int(-back.min()))
        self._prev = int(t[-1])

    # -- values --------------------------------------------------------------------------
    def _value_flags(self, t: np.ndarray, v: np.ndarray, flags: np.ndarray) -> None:
        finite = np.isfinite(v).all(axis=1)
        flags[~finite] |= FLAG_NONFINITE
        if self.sat is not None:
            with np.errstate(invalid="ignore"):
                flags[finite & (np.abs(v) >= self.sat).any(axis=1)] |= FLAG_SATURATED
        acc = np.flatnonzero(finite & ((flags & (FLAG_REORDERED | FLAG_DUPLICATE)) == 0))
        if acc.size == 0:
            return
        for i, row in zip(acc.tolist(), v[acc].tolist()):
            flags[i] |= self._freeze_one(int(t[i]), row)

    # -- intervals -----------------------------------------------------------------------
    def _sample_intervals(self, t: np.ndarray, flags: np.ndarray) -> None:
        for cause, bit in _SAMPLE_CAUSES:
            hit = (flags & bit) > 0
            if hit.any():
                self.counts[cause] += int(hit.sum())
                self._runs(cause, t[hit], -1)

    def _runs(self, cause: str, tf: np.ndarray, ch: int) -> None:
        """Join the flagged stamps ``tf`` (arrival order) into runs within ``merge_s``, continuing
        the open run of the cause; the last run stays open."""
        brk = np.flatnonzero(np.abs(np.diff(tf)) > self.merge_ns) + 1
        starts = np.concatenate(([0], brk))
        lo, hi = np.minimum.reduceat(tf, starts), np.maximum.reduceat(tf, starts)
        n = np.diff(np.append(starts, tf.size))
        last = tf[np.append(brk, tf.size) - 1]
        runs = [_Run(int(a), int(b), int(c), int(d)) for a, b, c, d in zip(lo, hi, n, last)]
        key = (cause, ch)
        old = self._open.pop(key, None)
        if old is not None:
            if abs(int(tf[0]) - old.last) <= self.merge_ns:
                r = runs[0]
                runs[0] = _Run(min(old.t0, r.t0), max(old.t1, r.t1), old.n + r.n, r.last)
            else:
                self._close(cause, old, ch)
        for r in runs[:-1]:
            self._close(cause, r, ch)
        self._open[key] = runs[-1]

    def _close(self, cause: str, run: _Run, ch: int = -1) -> None:
        self.intervals.append(MonitorInterval(self.source, cause, run.t0, run.t1, run.n, ch, run.value))

    # -- rate ----------------------------------------------------------------------------
    def _rate(self, t: np.ndarray, rb: np.ndarray, start: np.ndarray, flags: np.ndarray) -> None:
        """Count samples in windows of ``rate_window_s`` on the clock of the latest stamp; a clock
        jump (either way) starts new windows."""
        if self.period_ns is None:
            return
        clock = np.where(start, t, np.maximum(rb, t))
        cuts = np.flatnonzero(start | ((flags & FLAG_CLOCK_JUMP_FORWARD) > 0)).tolist()
        bounds = [0, *[c for c in cuts if c > 0], t.shape[0]]
        for a, b in pairwise(bounds):
            if a in cuts or self._bin is None:
                self._close_rate()
                self._bin = (int(clock[a]), 0, 0)
            self._rate_windows(clock[a:b])

    def _rate_windows(self, clock: np.ndarray) -> None:
        origin, b0, c0 = self._bin
        idx = (clock - origin) // self.win_ns
        counts = np.bincount(idx - b0)
        counts[0] += c0
        win_s = self.win_ns * 1e-9
        expect = win_s / (self.period_ns * 1e-9)
        lo, hi = self.cfg.rate_min_fraction * expect, self.cfg.rate_max_fraction * expect
        for j in np.flatnonzero((counts[:-1] < lo) | (counts[:-1] > hi)).tolist():
            cause = "rate_low" if counts[j] < lo else "rate_high"
            w = b0 + j
            rate = counts[j] / win_s
            run = self._rate_open
            if run is not None and run.last == w - 1 and self._rate_cause == cause:
                run.t1, run.n, run.last = origin + (w + 1) * self.win_ns, run.n + int(counts[j]), w
                run.value = min(run.value, rate) if cause == "rate_low" else max(run.value, rate)
            else:
                self._close_rate()
                t0 = origin + w * self.win_ns
                self._rate_open, self._rate_cause = _Run(t0, t0 + self.win_ns, int(counts[j]), w, rate), cause
            self.counts[cause] += 1
        done = b0 + counts.size - 1  # windows before this one are judged
        if self._rate_open is not None and self._rate_open.last < done - 1:
            self._close_rate()
        self._bin = (origin, done, int(counts[-1]))

    def _close_rate(self) -> None:
        if self._rate_open is not None:
            self._close(self._rate_cause, self._rate_open)
            self._rate_open = None


def monitor_array(source: str, config: SourceMonitorConfig, t_ns: np.ndarray, values: np.ndarray | None = None,
                  period_ns: float | None = None, full_scale=None) -> tuple[SourceMonitor, np.ndarray]:
    """A whole recorded stream at once (replay): the finished monitor and the flags of every sample."""
    k = 0 if values is None else (1 if np.ndim(values) == 1 else int(np.shape(values)[1]))
    mon = SourceMonitor(source, config, period_ns, full_scale, k)
    flags = mon.feed(t_ns, values)
    mon.finish()
    return mon, flags
