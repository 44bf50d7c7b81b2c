"""When to refine: a compute budget and the pipeline's real-time margin.

The scheduler is asked ``decide(log_t_s, lag_s=None, behind=None)`` when a refinement is due
(every ``every_s`` seconds of log time). It refuses (counts a skip with its reason) when

* ``behind``: the caller says the pipeline is behind real time, or the reported lag of the
  processed measurements behind the newest input, ``lag_s``, exceeds ``max_lag_s``, or the
  measured real-time factor (log seconds processed per wall second since the first call, the
  pipeline's real-time margin) is below ``min_realtime_factor`` (1 = just real time);
* ``budget``: the wall time already spent refining plus the expected cost of this one (the
  running mean of the last ones) would exceed ``budget_fraction`` of one core over the log time
  elapsed since the first call (on the target the log runs in real time, so a fraction of log
  time is a fraction of a core).

``run(log_t_s, fn, ...)`` decides, and when allowed times ``fn()`` with the injected clock
(``time.perf_counter`` by default) and returns its result, else None. A refinement that raises a
:class:`~pipeodo.core.errors.PipeodoError` (e.g. a singular window) is logged and counted as failed;
the pipeline goes on with the filter's own state. ``stats()`` gives the counts
for the run summary: done, skipped (by reason), wall time per refinement and budget used.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

from pipeodo.core.errors import PipeodoError

log = logging.getLogger(__name__)


class SchedulerError(PipeodoError):
    """A scheduler setting is out of range."""


@dataclass(frozen=True, slots=True)
class Decision:
    run: bool
    reason: str  # "ok", "not_due", "behind", "budget"


class RefinementScheduler:
    def __init__(self, budget_fraction: float = 0.3, every_s: float = 2.0, max_lag_s: float = 0.25,
                 min_realtime_factor: float = 1.0, clock=time.perf_counter, ema: float = 0.3):
        if not 0.0 < budget_fraction <= 1.0:
            raise SchedulerError(f"budget_fraction: expected a fraction of one core in (0, 1], got {budget_fraction!r}")
        if not every_s > 0:
            raise SchedulerError(f"every_s: expected > 0 s, got {every_s!r}")
        self.budget_fraction = float(budget_fraction)
        self.every_s = float(every_s)
        self.max_lag_s = float(max_lag_s)
        self.min_rtf = float(min_realtime_factor)
        self.wall_start: float | None = None
        self.rtf: float | None = None
        self.clock = clock
        self.ema = float(ema)
        self.t_start: float | None = None
        self.t_last: float | None = None
        self.spent_s = 0.0
        self.expected_s = 0.0
        self.max_s = 0.0
        self.done = 0
        self.failed = 0
        self.skipped = {"behind": 0, "budget": 0}

    def due(self, log_t_s: float) -> bool:
        if self.t_start is None:
            self.t_start = float(log_t_s)
            self.wall_start = self.clock()
        ref = self.t_last if self.t_last is not None else self.t_start
        return log_t_s - ref >= self.every_s

    def decide(self, log_t_s: float, lag_s: float | None = None, behind: bool | None = None) -> Decision:
        if not self.due(log_t_s):
            return Decision(False, "not_due")
        self.t_last = float(log_t_s)  # one decision per period, taken or skipped
        wall = self.clock() - self.wall_start
        self.rtf = (float(log_t_s) - self.t_start) / wall if wall > 0 else float("inf")
        if behind or (lag_s is not None and lag_s > self.max_lag_s) or self.rtf < self.min_rtf:
            self.skipped["behind"] += 1
            log.debug("refinement skipped at %.3f s: pipeline behind real time (lag %s s)", log_t_s, lag_s)
            return Decision(False, "behind")
        elapsed = float(log_t_s) - self.t_start
        if self.spent_s + self.expected_s > self.budget_fraction * elapsed:
            self.skipped["budget"] += 1
            log.debug("refinement skipped at %.3f s: budget %.3f s of %.3f s used", log_t_s, self.spent_s,
                      self.budget_fraction * elapsed)
            return Decision(False, "budget")
        return Decision(True, "ok")

    def record(self, wall_s: float) -> None:
        """Account one refinement that took wall_s seconds."""
        self.done += 1
        self.spent_s += wall_s
        self.max_s = max(self.max_s, wall_s)
        self.expected_s = wall_s if self.done == 1 else (1 - self.ema) * self.expected_s + self.ema * wall_s

    def run(self, log_t_s: float, fn, lag_s: float | None = None, behind: bool | None = None):
        d = self.decide(log_t_s, lag_s, behind)
        if not d.run:
            return None
        t0 = self.clock()
        try:
            out = fn()
        except PipeodoError as e:
            self.failed += 1
            self.spent_s += self.clock() - t0
            log.warning("refinement at %.3f s failed: %s", log_t_s, e)
            return None
        self.record(self.clock() - t0)
        return out

    def stats(self) -> dict:
        elapsed = (self.t_last - self.t_start) if (self.t_last is not None and self.t_start is not None) else 0.0
        return {
            "refinements_done": self.done,
            "refinements_skipped": sum(self.skipped.values()),
            "refinements_failed": self.failed,
            "skipped_behind": self.skipped["behind"],
            "skipped_budget": self.skipped["budget"],
            "refine_wall_s_mean": self.spent_s / self.done if self.done else 0.0,
            "refine_wall_s_max": self.max_s,
            "budget_used_fraction": self.spent_s / elapsed if elapsed > 0 else 0.0,
            "realtime_factor_at_last_decision": self.rtf,
        }
