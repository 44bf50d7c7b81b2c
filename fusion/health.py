"""Health and statistics of the estimator: what came in, what was fused, what was rejected and why.

Two kinds of bookkeeping:

* ``received`` counts (per source) and input faults found on arrival (non-finite IMU,
  duplicates, stalled clock, too late): never rewound;
* per-model NIS values, rejections at update time (gate, jump, slip) and intervals (slip bursts,
  IMU gaps): these are produced while measurements are applied, so they are part of the
  queue's snapshots and are rolled back and re-produced when late measurements force a replay.

NIS is summarised per model as the mean (expected: the measurement dimension m) and the
fraction of values inside the two-sided 95% chi-square band of dimension m (expected 0.95).

Self-switching (DESIGN.md "Health"): when the mean NIS of a model's last ``NIS_WINDOW`` values
exceeds the 99.9% quantile of chi2(W m) / W, the model is switched off for ``OFF_S`` seconds
(an interval ``nis_out_of_band`` is recorded) and then back on with a fresh window.
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np

from functools import lru_cache

from scipy.stats import chi2

from fusion.update import nis_band


@lru_cache(maxsize=16)
def _window_limit(dim: int) -> float:
    return float(chi2.ppf(0.999, NIS_WINDOW * dim) / NIS_WINDOW)

MAX_EVENTS = 500
NIS_WINDOW = 50
OFF_S = 2.0


class Health:
    def __init__(self):
        self.received: dict[str, int] = defaultdict(int)
        self.input_rejected: dict[str, int] = defaultdict(int)
        self.events: list[dict] = []
        # rewindable
        self.fused: dict[str, int] = defaultdict(int)
        self.rejected: dict[str, int] = defaultdict(int)
        self.nis: dict[str, list[float]] = {}
        self.nis_dim: dict[str, int] = {}
        self.intervals: list[dict] = []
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
        lst = self.nis.get(model)
        if lst is None:
            lst = self.nis[model] = []
            self.nis_dim[model] = dim
        lst.append(nis)
        if accepted:
            self.fused[model] += 1
        else:
            self.rejected[f"{model}:gate"] += 1
        n = len(lst)
        start = self.window_start.get(model, 0)
        if t_s is not None and n - start >= NIS_WINDOW and n % 10 == 0:
            w = lst[n - NIS_WINDOW:]
            if sum(min(v, 1e6) for v in w) / NIS_WINDOW > _window_limit(dim):
                self.off_until[model] = t_s + OFF_S
                self.window_start[model] = n
                self.interval(model, "nis_out_of_band", t_s, t_s + OFF_S)

    def reject(self, model: str, reason: str) -> None:
        self.rejected[f"{model}:{reason}"] += 1

    def interval(self, source: str, cause: str, t0_s: float, t1_s: float) -> None:
        """Record (or extend, if it touches the last one of the same cause) an interval."""
        for iv in reversed(self.intervals[-8:]):
            if iv["source"] == source and iv["cause"] == cause and t0_s <= iv["t1_s"] + 1e-9:
                iv["t1_s"] = max(iv["t1_s"], t1_s)
                return
        self.intervals.append({"source": source, "cause": cause, "t0_s": float(t0_s), "t1_s": float(t1_s)})

    def snapshot(self):
        return (
            dict(self.fused),
            dict(self.rejected),
            {k: len(v) for k, v in self.nis.items()},
            [dict(iv) for iv in self.intervals[-8:]],
            len(self.intervals),
            self.spd_repairs,
            dict(self.off_until),
            dict(self.window_start),
        )

    def restore(self, s) -> None:
        fused, rejected, nis_len, tail, n_iv, spd, off, ws = s
        self.off_until = off
        self.window_start = ws
        self.fused = defaultdict(int, fused)
        self.rejected = defaultdict(int, rejected)
        for k in list(self.nis):
            if k in nis_len:
                del self.nis[k][nis_len[k]:]
            else:
                del self.nis[k]
                del self.nis_dim[k]
        del self.intervals[n_iv:]
        self.intervals[max(0, n_iv - len(tail)):n_iv] = tail
        self.spd_repairs = spd

    # -- summary -------------------------------------------------------------------------
    def nis_summary(self) -> dict:
        out = {}
        for k, v in self.nis.items():
            a = np.asarray(v)
            m = self.nis_dim[k]
            lo, hi = nis_band(m)
            fin = a[np.isfinite(a)]
            out[k] = {
                "dim": m,
                "count": int(a.size),
                "mean": float(fin.mean()) if fin.size else None,
                "median": float(np.median(fin)) if fin.size else None,
                "band_fraction": float(np.mean((fin >= lo) & (fin <= hi))) if fin.size else None,
                "band": [lo, hi],
            }
        return out

    def summary(self) -> dict:
        return {
            "received": dict(self.received),
            "fused": dict(self.fused),
            "rejected": {**dict(self.input_rejected), **dict(self.rejected)},
            "rejected_total": int(sum(self.input_rejected.values()) + sum(self.rejected.values())),
            "nis": self.nis_summary(),
            "intervals": list(self.intervals),
            "events": list(self.events),
            "covariance_repairs": self.spd_repairs,
        }
