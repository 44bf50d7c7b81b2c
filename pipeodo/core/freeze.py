"""Per-channel freeze detection, aware of noise and quantisation (DESIGN.md "Health"; issue #13).

A channel is *stuck* when it repeats its value for longer than its noise, its quantisation and the
motion it has just shown make plausible. One :class:`FreezeDetector` is used by the source monitor
(:class:`pipeodo.core.monitor.SourceMonitor`: live, check, info) and by the estimator's input
checks (:mod:`fusion.input_checks`), so that they agree.

The test, per channel ``c`` with quantisation step ``L`` (one LSB):

* the channel's expected first-difference spread ``s`` is the smaller of two exponential moving
  RMS of its first differences (a run of ``r`` repeats and the step that ends it counted as
  ``r + 1`` steps of ``step / (r + 1)``), one over ``freeze_window_s`` and one over
  ``freeze_local_window_s``, both taken *before* the run starts. The long one starts from the
  noise model, ``sqrt(2) * noise_sigma`` (white noise of density ``n`` at rate ``f``:
  ``noise_sigma = n * sqrt(f)``); the short, local one sees the motion slow down before a
  turning point of the signal, where a quantised channel legitimately holds its value;
* the probability that one more sample repeats is at most ``q = erf(L / (2 s))``: a Gaussian step
  of spread ``s`` stays in one bin of width ``L`` with at most that probability (the worst case,
  the value at the centre of its bin). ``q`` is ~1 when the channel varies less than one LSB
  (quantised data at rest repeats legitimately) and ~``L / (sqrt(pi) s)`` when it varies a lot;
* each repeat adds ``log q`` to the run's log plausibility while a channel outside the run shows
  motion over a local window that lies inside the run (a rig that stops stops all its channels
  within that window), else ``log q_rest``, the same at rest (from the noise model, or without one
  the quietest local spread seen); the run is implausible, and the channel stuck from its first
  repeated sample on, when the sum falls below ``log(freeze_alpha)`` after at least
  ``stuck_channel_repeats`` repeats (docs/health.md).

A *group* of channels (the gyro triad, the accelerometer triad) that repeats together is judged
on the sum over its members (from ``stuck_channel_repeats`` repeats): the three gyros frozen while
the accelerometer goes on are flagged sooner than any one of them alone. All channels together
have nothing outside to show motion: they are judged on their spread before the run for their
first local window only (from ``stuck_repeats`` repeats), i.e. on how abrupt the stop is; a whole
frozen sample of a noisy 16-bit IMU is flagged after ``stuck_repeats`` repeats, as before.

The quantisation step is the robot description's (``robot.imu.gyro_lsb_rad_s`` /
``accel_lsb_m_s2``, :func:`imu_channel_model`); a step of 0 (unknown) is learned from the data
as the smallest non-zero first difference seen (a step never overestimated by less than it is,
so ``q`` errs on the side of plausibility).

Feed only *accepted* samples (finite, in time order): a late, duplicate or NaN sample neither
breaks nor extends a run. The state depends on the samples only, not on how they are grouped.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

from pipeodo.core.health_config import SourceMonitorConfig

#: the six channels of an IMU sample (gyro xyz, accel xyz) and its two triads
IMU_CHANNELS = ("gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z")
IMU_GROUPS = ((0, 1, 2), (3, 4, 5))
IMU_GROUP_NAMES = ("gyro", "accel")

ALL = "stuck"  # every channel of the source
GROUP = "stuck_group"
CHANNEL = "stuck_channel"

_DEFAULT_WINDOW = 100  # samples, when the rate is unknown
#: a channel shows motion when its range over the local window exceeds what it spans at rest:
#: REST_LSB steps (a value at a bin edge flips between two bins) plus REST_SIGMA noise sigmas
REST_LSB, REST_SIGMA = 2.0, 6.0
_LOG_TINY = -745.0  # log of the smallest double: q == 0 (an exact repeat of an unquantised channel)


@dataclass(frozen=True, slots=True)
class FrozenRun:
    """A stuck entity at one sample: ``kind`` (ALL, GROUP or CHANNEL), ``index`` (the group or the
    channel; -1 for ALL), ``t0_ns`` the stamp of its first repeated sample, ``n`` repeats so far."""

    kind: str
    index: int
    t0_ns: int
    n: int


def imu_channel_model(imu) -> tuple[list[float], list[float]]:
    """(LSB, white-noise sigma) of the six channels of ``robot.imu`` (an ``ImuConfig``), per sample."""
    root_f = math.sqrt(imu.rate_hz)
    lsb = [imu.gyro_lsb_rad_s] * 3 + [imu.accel_lsb_m_s2] * 3
    sigma = [imu.gyro_noise_density_rad_s_sqrt_hz * root_f] * 3 + [imu.accel_noise_density_m_s2_sqrt_hz * root_f] * 3
    return lsb, sigma


def repeat_probability(lsb: float, spread: float) -> float:
    """Upper bound of the probability that a channel of step ``lsb`` whose first differences spread
    ``spread`` repeats its value once: ``erf(lsb / (2 spread))`` (1 for no spread)."""
    if spread <= 0.0 or math.isinf(lsb):
        return 1.0
    return math.erf(lsb / (2.0 * spread))


def imu_entity_name(kind: str, index: int) -> str:
    """What the estimator and the check call a stuck IMU entity: "imu", "imu gyro", "imu gyro_z"."""
    if kind == ALL:
        return "imu"
    if kind == GROUP:
        return f"imu {IMU_GROUP_NAMES[index]}"
    return f"imu {IMU_CHANNELS[index]}"


def _broadcast(x, k: int) -> list[float]:
    if x is None:
        return [0.0] * k
    if isinstance(x, (int, float)):
        return [float(x)] * k
    out = [float(v) for v in x]
    if len(out) != k:
        raise ValueError(f"freeze detector: {len(out)} value(s) for {k} channel(s)")
    return out


class FreezeDetector:
    """``FreezeDetector(n_channels, config, rate_hz=None, lsb=None, noise_sigma=None, groups=())``.

    lsb, noise_sigma: per channel (or one for all); 0 / None: the step is learned, no noise model.
    groups: tuples of channel indices judged together (:data:`IMU_GROUPS` for an IMU).
    limit: per channel (or one) saturation level: a value at or beyond it is saturated, not stuck
    (a clipped channel repeats its rail), and does not count as a repeat; None: no limit.
    :meth:`update` takes one accepted sample and returns the bit mask of the channels stuck at it;
    :attr:`runs` then lists the stuck entities (an entity covered by a larger one left out) and
    :attr:`started` those that became stuck at this sample (their run began at ``t0_ns``).
    """

    def __init__(self, n_channels: int, config: SourceMonitorConfig, rate_hz: float | None = None,
                 lsb: Sequence[float] | float | None = None, noise_sigma: Sequence[float] | float | None = None,
                 groups: Sequence[Sequence[int]] = (), limit: Sequence[float] | float | None = None) -> None:
        k = self.k = int(n_channels)
        self._limit = [math.inf if x <= 0.0 else x for x in _broadcast(limit, k)]
        self.log_alpha = math.log(config.freeze_alpha)
        n_long = config.freeze_window_s * rate_hz if rate_hz else _DEFAULT_WINDOW
        n_short = config.freeze_local_window_s * rate_hz if rate_hz else _DEFAULT_WINDOW / 10
        self._b_long, self._b_short = 1.0 / max(1.0, n_long), 1.0 / max(1.0, n_short)
        self.n_local = max(1, round(n_short))  # repeats judged on the spread before, without other evidence
        self._win = max(2, round(n_short))  # samples of the local window
        self._hist: deque[list[float]] = deque(maxlen=self._win + 1)
        self.floor_channel, self.floor_all = config.stuck_channel_repeats, config.stuck_repeats
        step = _broadcast(lsb, k)
        self._learn = [s <= 0.0 for s in step]
        self.lsb = [math.inf if s <= 0.0 else s for s in step]  # learned: inf until a step is seen
        sigma = _broadcast(noise_sigma, k)
        s0 = [2.0 * s * s for s in sigma]
        self._prior = any(s > 0.0 for s in s0)
        self._long, self._short = list(s0), list(s0)
        self._w_long = self._w_short = 1.0 if self._prior else 0.0  # weight of the EMAs (bias correction)
        self._rest_span = [REST_SIGMA * x for x in sigma]
        # the spread of a channel at rest: the noise model's, or (without one) the quietest local
        # spread seen so far; the repeat probability at rest of a run is fixed at its start
        self._rest2 = list(s0) if self._prior else [math.inf] * k
        self._lq_rest = [0.0] * k
        self._n = 0
        self.groups = tuple(tuple(int(c) for c in g) for g in groups)
        for g in self.groups:
            if not g or min(g) < 0 or max(g) >= k:
                raise ValueError(f"freeze detector: group {g} outside channels 0..{k - 1}")
        self._outside = [tuple(j for j in range(k) if j not in g) for g in self.groups]
        self._others = [tuple(j for j in range(k) if j != c) for c in range(k)]
        self.run = [0] * k  # repeats of the current value (0: the last sample changed it)
        self._t0 = [0] * k  # stamp of the first repeated sample of the run
        self._lq = [0.0] * k  # log repeat probability from the spread before the run (fixed at its start)
        self._ell = [0.0] * k  # log plausibility of each channel's run, of each group's, of all together
        self._ell_g = [0.0] * len(self.groups)
        self._ell_all = 0.0
        self._prev: list[float] | None = None
        self._was: dict[tuple[str, int], int] = {}  # entity -> start of the run last reported
        self._mv: list[bool] | None = None
        self.mask = 0
        self.runs: list[FrozenRun] = []
        self.started: list[FrozenRun] = []

    def _log_q(self, c: int, spread: float) -> float:
        q = repeat_probability(self.lsb[c], spread)
        return math.log(q) if q > 0.0 else _LOG_TINY

    def _motion(self) -> list[bool]:
        """Which channels vary now: moved over the local window (from its oldest sample, or from
        its middle one) by more than noise and quantisation span at rest (``REST_LSB`` steps, a value
        at a bin edge flipping, plus ``REST_SIGMA`` sigmas); one frozen over the window does not.
        Worked out once per sample, when a judgement needs it."""
        if self._mv is None:
            h, cur, lsb, span = self._hist, self._prev, self.lsb, self._rest_span
            old, mid = h[0], h[len(h) // 2]
            self._mv = [max(abs(cur[j] - old[j]), abs(cur[j] - mid[j]))
                        > (0.0 if lsb[j] == math.inf else REST_LSB * lsb[j]) + span[j] for j in range(self.k)]
        return self._mv

    def update(self, t_ns: int, vals: Sequence[float]) -> int:
        """One accepted sample (finite, later than every one before); returns the mask of stuck channels."""
        prev = self._prev
        self._prev = list(vals)
        self._hist.append(self._prev)
        if prev is None:
            return self._judge(t_ns)
        run, bl, bs = self.run, self._b_long, self._b_short
        long_, short = self._long, self._short
        wl = self._w_long if self._w_long > 0 else 1.0
        ws = self._w_short if self._w_short > 0 else 1.0
        for c in range(self.k):
            d = vals[c] - prev[c]
            if d == 0.0 and abs(vals[c]) < self._limit[c]:
                if run[c] == 0:  # a run starts: its repeat probability from the spread before it
                    self._lq[c] = self._log_q(c, math.sqrt(min(long_[c] / wl, short[c] / ws)))
                    rest2 = self._rest2[c]
                    self._lq_rest[c] = 0.0 if rest2 == math.inf else self._log_q(c, math.sqrt(rest2))
                    self._t0[c] = t_ns
                    self._ell[c] = 0.0
                run[c] += 1
            else:
                if self._learn[c] and abs(d) < self.lsb[c]:
                    self.lsb[c] = abs(d)
                if run[c]:  # the step that ends a run of r repeats was made over r + 1 samples:
                    r1 = run[c] + 1  # as if each of them had moved by step / (r + 1)
                    run[c] = 0
                    dd = (d / r1) ** 2
                    long_[c] = (1.0 - bl) * long_[c] + dd * (1.0 - (1.0 - bl) ** r1)
                    short[c] = (1.0 - bs) * short[c] + dd * (1.0 - (1.0 - bs) ** r1)
                    continue
            dd = d * d
            long_[c] += bl * (dd - long_[c])
            short[c] += bs * (dd - short[c])
        if not self._prior:
            self._w_long += bl * (1.0 - self._w_long)
            self._w_short += bs * (1.0 - self._w_short)
            self._n += 1
            if self._n > self._win:
                w = self._w_short
                self._rest2 = [min(r, x / w) for r, x in zip(self._rest2, short)]
        return self._judge(t_ns)

    def _add(self, members: Sequence[int], outside: Sequence[int], n: int) -> float:
        """Log plausibility of one more joint repeat of ``members``: the spread before the run while
        a channel outside shows motion over a window that lies inside the run (a rig that stops
        stops all its channels within that window), else noise at rest; all channels together (nothing outside)
        on the spread before for their first ``n_local`` repeats (a stop that abrupt is a freeze:
        each member's own run no longer than that)."""
        if not outside:
            lim = self.n_local if n <= self.n_local else -1
            return sum(self._lq[c] if self.run[c] <= lim else self._lq_rest[c] for c in members)
        if n > self._win:  # the evidence from a window inside the run: not the rig's own stop
            mv = self._motion()
            if any(mv[j] for j in outside):
                return sum(self._lq[c] for c in members)
        return sum(self._lq_rest[c] for c in members)

    def _judge(self, t_ns: int) -> int:
        run = self.run
        if not any(run):  # the common case: every channel changed
            self.mask = 0
            self._was.clear()
            self.runs = self.started = []
            return 0
        self._mv = None  # motion of the channels now, worked out when needed
        la, runs = self.log_alpha, []
        for c in range(self.k):
            if run[c]:
                self._ell[c] += self._add((c,), self._others[c], run[c])
        for i, g in enumerate(self.groups):
            n = min(run[c] for c in g)
            self._ell_g[i] = self._ell_g[i] + self._add(g, self._outside[i], n) if n else 0.0
        n_all = min(run)
        self._ell_all = self._ell_all + self._add(range(self.k), (), n_all) if n_all else 0.0
        if n_all >= self.floor_all and self._ell_all < la:
            runs.append(FrozenRun(ALL, -1, max(self._t0), n_all))
            covered = (1 << self.k) - 1
        else:
            covered = 0
            for i, g in enumerate(self.groups):
                n = min(run[c] for c in g)
                if n >= self.floor_channel and self._ell_g[i] < la:
                    runs.append(FrozenRun(GROUP, i, max(self._t0[c] for c in g), n))
                    for c in g:
                        covered |= 1 << c
            for c in range(self.k):
                if run[c] >= self.floor_channel and self._ell[c] < la and not covered >> c & 1:
                    runs.append(FrozenRun(CHANNEL, c, self._t0[c], run[c]))
                    covered |= 1 << c
        # a run covered for a while by a larger one and reported again is not new; one that comes
        # out of a larger stuck entity (its other channels moved again) is reported from now on
        started = []
        for i, r in enumerate(runs):
            key = (r.kind, r.index)
            if self._was.get(key) == r.t0_ns:
                continue
            self._was[key] = r.t0_ns
            if self.mask & self._bits(r):
                r = runs[i] = FrozenRun(r.kind, r.index, t_ns, 1)
            started.append(r)
        self.started, self.runs, self.mask = started, runs, covered
        return covered

    def _bits(self, r: FrozenRun) -> int:
        if r.kind == ALL:
            return (1 << self.k) - 1
        return sum(1 << c for c in self.groups[r.index]) if r.kind == GROUP else 1 << r.index

    @property
    def repeats(self) -> int:
        """How many samples in a row every channel repeated (0: the last sample changed one)."""
        return min(self.run) if self.k else 0
