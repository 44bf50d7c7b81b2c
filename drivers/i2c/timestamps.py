"""Sample times of a FIFO-buffered sensor, reconstructed from FIFO counts and the ODR.

An IMU FIFO carries no host time: the driver knows only how many samples it read and when
(on the host clock) it read the FIFO count. Sample ``k`` of a sensor whose oscillator runs
at the true period ``T`` (the nominal ``1/ODR`` off by a few hundred ppm, drifting with
temperature) is produced at ``t_k = t_0 + k T``. A read at host time ``r_i`` that leaves
``K_i`` as the newest sample index satisfies ::

    r_i = t_0 + K_i T + u_i T + e_i,    u_i in [0, 1) (phase),  e_i >= e_min (read latency)

so ``r_i - K_i T`` is bounded *below* by ``t_0 + e_min``, reached by reads that happen just
after a sample with the smallest latency. The estimator here:

* ``T``: least squares slope of ``r`` over ``K`` across a sliding window of reads (one
  intercept per gap segment, robust to latency spikes by one MAD-based rejection pass),
  fused with the nominal ``1/ODR`` as a prior of relative sigma ``rate_prior_sigma``
  (MEMS oscillators are within about 1 %), weighted by the fit's own variance; clamped to
  ``nominal * (1 +- max_rate_error)``. The slope follows oscillator drift because the
  window slides.
* ``t_0``: the lower envelope ``min_i (r_i - K_i T)`` over the reads of the last
  ``envelope_s`` (jitter only adds latency, so the minimum is the robust statistic, not the
  mean; a short envelope bounds what a period error can tilt), less ``T / (n + 1)``, the
  expected minimum phase of ``n`` reads (so the first readouts are centred, not up to one
  period late). ``latency_s`` (the known bus time of the count read) is subtracted.
* lost samples: when a FIFO overflowed the driver passes ``n_lost`` (known from a skip frame)
  or ``None`` (unknown: reset FIFO). Unknown gaps are estimated from the host time
  (the sensor keeps sampling while its FIFO is full, so the gap is an integer number of
  periods), and corrected by whole periods within the next reads if the new segment's
  envelope disagrees with the old one by more than half a period.

Emitted times are int64 ns on the host clock, strictly increasing, never after the read.

Interface::

    ts = FifoTimestamper(odr_hz=200.0)
    t_ns = ts.update(t_read_ns, n_new, n_lost=0)   # (n_new,) int64, oldest first
    ts.rate_hz, ts.period_s, ts.stats              # estimated true rate; TimestampStats
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)


@dataclass
class TimestampStats:
    samples: int = 0
    reads: int = 0
    lost_reported: int = 0  # from the device (skip frames)
    lost_estimated: int = 0  # from the host clock (overflow with unknown count)
    gap_corrections: int = 0  # whole-period corrections of estimated gaps
    clamped: int = 0  # samples whose time was pushed forward to keep times increasing
    rate_hz: float = 0.0
    residual_median_s: float = 0.0  # typical read latency + phase above the envelope

    def as_dict(self) -> dict[str, float]:
        return dict(self.__dict__)


class FifoTimestamper:
    """Host-clock times for FIFO samples (see module docstring)."""

    def __init__(
        self,
        odr_hz: float,
        *,
        window: int = 400,
        envelope_s: float = 1.0,
        rate_prior_sigma: float = 0.01,
        max_rate_error: float = 0.05,
        latency_s: float = 0.0,
        correction_reads: int = 25,
        refit_every: int = 10,
    ) -> None:
        if not odr_hz > 0:
            raise ValueError(f"odr_hz must be positive, got {odr_hz}")
        self.nominal_period_s = 1.0 / float(odr_hz)
        self.window = int(window)
        self.envelope_s = float(envelope_s)
        self.rate_prior_sigma = float(rate_prior_sigma)
        self.max_rate_error = float(max_rate_error)
        self.latency_s = float(latency_s)
        self.correction_reads = int(correction_reads)
        self.refit_every = int(refit_every)
        self.stats = TimestampStats(rate_hz=float(odr_hz))
        self.reset()

    def reset(self) -> None:
        """Forget everything (after a reconfiguration of the sensor)."""
        self._t_ref_ns: int | None = None
        self._K: deque[int] = deque(maxlen=self.window)
        self._t: deque[float] = deque(maxlen=self.window)
        self._seg: deque[int] = deque(maxlen=self.window)
        self._segment = 0
        self._estimated_gap_segment: int | None = None  # segment opened by an estimated gap
        self._segment_reads = 0
        self._since_fit = 0
        self._modulo: int | None = None
        self._K_next = 0
        self.period_s = self.nominal_period_s
        self._anchor_K = 0
        self._anchor_t = 0.0
        self._have_anchor = False
        self._last_emitted_ns: int | None = None

    @property
    def rate_hz(self) -> float:
        return 1.0 / self.period_s

    # -- estimation ---------------------------------------------------------------------
    def _fit_period(self, K: np.ndarray, t: np.ndarray, seg: np.ndarray) -> float:
        """Least-squares period (one intercept per segment) fused with the nominal prior."""
        Kc = np.empty_like(t)
        tc = np.empty_like(t)
        for s in np.unique(seg):
            m = seg == s
            Kc[m] = K[m] - K[m].mean()
            tc[m] = t[m] - t[m].mean()
        T0 = self.nominal_period_s
        den = float(Kc @ Kc)
        if t.size < 4 or den <= 0:
            return T0
        T = float(Kc @ tc) / den
        res = tc - T * Kc
        med = np.median(res)
        mad = 1.4826 * np.median(np.abs(res - med)) + 1e-9
        keep = res < med + 4.0 * mad
        if keep.sum() >= 4 and not keep.all():
            den = float(Kc[keep] @ Kc[keep])
            if den > 0:
                T = float(Kc[keep] @ tc[keep]) / den
                res = tc[keep] - T * Kc[keep]
        n_used = int(keep.sum())
        dof = max(1, n_used - len(np.unique(seg)) - 1)
        # small-sample inflation: with a handful of skewed (one-sided) residuals the
        # variance estimate itself is unreliable, so let the prior lead early on
        var_ls = max(float(res @ res) / dof, mad * mad) / max(den, 1e-30) * (1.0 + 20.0 / n_used)
        var_prior = (self.rate_prior_sigma * T0) ** 2
        T = (T0 / var_prior + T / var_ls) / (1.0 / var_prior + 1.0 / var_ls)
        lo, hi = T0 * (1 - self.max_rate_error), T0 * (1 + self.max_rate_error)
        return float(min(max(T, lo), hi))

    def _refresh(self) -> None:
        # the period changes slowly: refit it every `refit_every` reads (always while young
        # or while an estimated gap may still need correcting); the envelope every read
        self._since_fit += 1
        if self._estimated_gap_segment is not None or len(self._K) < 64 or self._since_fit >= self.refit_every:
            self._since_fit = 0
            self._refit()
        T = self.period_s
        t_last = self._t[-1]
        rk: list[int] = []
        rt: list[float] = []
        # envelope over the recent reads only: a period error then tilts it by at most
        # (error x envelope_s) instead of (error x window)
        for k_, t_ in zip(reversed(self._K), reversed(self._t)):
            if t_ < t_last - self.envelope_s and len(rk) >= 8:
                break
            rk.append(k_)
            rt.append(t_)
        Kc = self._K[-1]
        r = np.asarray(rt) - (np.asarray(rk, dtype=np.float64) - Kc) * T
        # E[min of n uniform phases] = T / (n + 1): unbiased for the phase, exact in the limit
        b = float(r.min()) - T / (r.size + 1)
        if self._since_fit == 0:
            self.stats.residual_median_s = float(np.median(r) - b)
        self._anchor_K = int(Kc)
        self._anchor_t = b
        self._have_anchor = True
        self.stats.rate_hz = 1.0 / T

    def _refit(self) -> None:
        K = np.asarray(self._K, dtype=np.float64)
        t = np.asarray(self._t, dtype=np.float64)
        seg = np.asarray(self._seg)
        self.period_s = self._fit_period(K, t, seg)
        T = self.period_s
        Kc = K[-1]
        # correct an estimated gap by whole periods while its segment is young
        if self._estimated_gap_segment is not None:
            new = seg == self._estimated_gap_segment
            old = ~new
            if old.any() and self._segment_reads <= self.correction_reads:
                b_old = np.min(t[old] - (K[old] - Kc) * T)
                r_new = np.min(t[new] - (K[new] - Kc) * T) - b_old
                m = self._modulo or 1
                shift = m * int(round(r_new / (T * m)))
                if shift != 0:
                    # residual too big -> indices too small (gap underestimated), and vice versa
                    for i, s_ in enumerate(self._seg):
                        if s_ == self._estimated_gap_segment:
                            self._K[i] += shift
                    self._K_next += shift
                    self.stats.lost_estimated += shift
                    self.stats.gap_corrections += 1
                    log.debug("FIFO gap estimate corrected by %+d samples", shift)
            elif self._segment_reads > self.correction_reads:
                self._estimated_gap_segment = None

    def _time_of(self, k: np.ndarray | int) -> np.ndarray:
        return self._anchor_t + (np.asarray(k, dtype=np.float64) - self._anchor_K) * self.period_s - self.latency_s

    # -- public -------------------------------------------------------------------------
    def update(
        self,
        t_read_ns: int,
        n_new: int,
        n_lost: int | None = 0,
        lost_modulo: tuple[int, int] | None = None,
        observe: bool = True,
    ) -> np.ndarray:
        """Times (int64 ns, oldest first) of ``n_new`` samples read when the count was read at ``t_read_ns``.

        ``n_lost``: samples lost since the previous read (before these ``n_new``), 0 if none,
        ``None`` if the FIFO overflowed and the device does not say how many.
        ``lost_modulo = (r, m)``: with ``n_lost=None``, the device still tells the loss modulo
        ``m`` (e.g. the LSM6DSOX's 2-bit slot counter: ``(r, 4)``); the estimate from the host
        time is then snapped to the nearest count ``= r (mod m)``, exact while the host-time
        estimate is within ``m / 2`` samples.
        ``observe=False``: the readout may hold samples produced after ``t_read_ns`` (a retried
        read that fetched newer data than the count said), so it is not used to fit the clock;
        its samples are stamped with the current estimate.
        """
        t_read_ns = int(t_read_ns)
        n_new = int(n_new)
        if n_new < 0 or (n_lost is not None and n_lost < 0):
            raise ValueError(f"sample counts must not be negative (n_new={n_new}, n_lost={n_lost})")
        if self._t_ref_ns is None:
            self._t_ref_ns = t_read_ns
        t = (t_read_ns - self._t_ref_ns) * 1e-9
        self.stats.reads += 1
        self._segment_reads += 1
        if n_lost is None:
            if self._have_anchor and self._K_next > 0:
                T = self.period_s
                x = self._anchor_K + (t + self.latency_s - self._anchor_t) / T - (self._K_next + n_new - 1)
                # a read lands typically residual_median_s after the envelope (phase + latency):
                # centre on that rather than flooring, so latency jitter errs both ways evenly
                x -= self.stats.residual_median_s / T
                if lost_modulo is not None:
                    r, m = int(lost_modulo[0]) % lost_modulo[1], int(lost_modulo[1])
                    n_lost = r + m * max(0, int(round((x - r) / m)))
                else:
                    n_lost = max(0, int(round(x)))
            else:
                n_lost = 0 if lost_modulo is None else int(lost_modulo[0]) % int(lost_modulo[1])
            self._modulo = None if lost_modulo is None else int(lost_modulo[1])
            self.stats.lost_estimated += n_lost
            self._segment += 1
            self._segment_reads = 1
            self._estimated_gap_segment = self._segment
        else:
            self.stats.lost_reported += int(n_lost)
        first = self._K_next + int(n_lost)
        K_last = first + n_new - 1
        if K_last >= 0 and (observe or not self._have_anchor):
            self._K.append(K_last)
            self._t.append(t)
            self._seg.append(self._segment)
            self._refresh()
            # the correction may have shifted the indices of this segment
            K_last = self._K[-1]
            first = K_last - n_new + 1
        self._K_next = K_last + 1
        if n_new == 0:
            return np.empty(0, dtype=np.int64)
        t_s = self._time_of(np.arange(first, K_last + 1))
        out = self._t_ref_ns + np.round(t_s * 1e9).astype(np.int64)
        if observe:
            out = np.minimum(out, t_read_ns)
        if self._last_emitted_ns is not None:
            floor = self._last_emitted_ns + 1 + np.arange(n_new, dtype=np.int64)
            bad = out < floor
            if bad.any():
                self.stats.clamped += int(bad.sum())
                out = np.maximum(out, floor)
        out = np.maximum.accumulate(out)
        self._last_emitted_ns = int(out[-1])
        self.stats.samples += n_new
        return out
