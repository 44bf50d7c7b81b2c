"""Source-monitor thresholds of the robot description (``[health.*]``; DESIGN.md "Health").

Part of :mod:`pipeodo.core.config` (``RobotDescription.health``), kept in its own file.
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, model_validator


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


def _finite(lo: float, hi: float, *, lo_open: bool = False, hi_open: bool = False) -> Any:
    """A finite float bounded to [lo, hi] (either end open on request)."""
    bounds = {"gt" if lo_open else "ge": lo, "lt" if hi_open else "le": hi}
    return Annotated[float, Field(allow_inf_nan=False, **bounds)]


class SourceMonitorConfig(_Strict):
    """Thresholds of one :class:`~pipeodo.core.monitor.SourceMonitor` (DESIGN.md "Health").

    A gap is a step past the latest stamp longer than ``max(gap_periods * period, gap_min_s)``, a
    clock jump one longer than ``clock_jump_s`` (or back by more than that); the rate is counted in
    windows of ``rate_window_s`` and is out of band outside ``[rate_min_fraction,
    rate_max_fraction]`` times the nominal rate; a value is saturated at ``saturation_fraction`` of
    its full scale; flagged samples within ``merge_s`` of each other make one interval.

    Stuck values (:mod:`pipeodo.core.freeze`): a channel is stuck when it repeats its value ``k``
    times with ``q**k < freeze_alpha``, ``q`` the largest probability that it repeats once given its
    quantisation step and the spread of its first differences before the run (RMS over
    ``freeze_window_s`` and, the smaller of the two, over ``freeze_local_window_s``), and ``k`` at
    least ``stuck_channel_repeats``; a group of channels (an IMU triad) repeating together is judged
    on the product of its members' ``q`` (also from ``stuck_channel_repeats`` repeats), all channels
    together from ``stuck_repeats`` repeats. ``freeze_alpha`` is the chance of a false alarm per run
    start: a 200-Hz IMU starts at most 1200 runs a second, so 1e-8 is ~0.04 false alarm an hour at
    worst. The defaults here are the ones the project converges on (see :class:`HealthConfig`).
    """

    gap_periods: _finite(1.0, 1000.0) = 3.0
    gap_min_s: _finite(0.0, 60.0) = 0.05
    clock_jump_s: _finite(0.0, 86400.0, lo_open=True) = 10.0
    rate_window_s: _finite(0.1, 60.0) = 2.0
    rate_min_fraction: _finite(0.0, 1.0, hi_open=True) = 0.8
    rate_max_fraction: _finite(1.0, 100.0, lo_open=True) = 1.25
    saturation_fraction: _finite(0.5, 1.0, lo_open=True) = 0.999
    stuck_repeats: Annotated[int, Field(ge=1, le=100_000)] = 2
    stuck_channel_repeats: Annotated[int, Field(ge=1, le=1_000_000)] = 3
    freeze_alpha: _finite(1e-300, 0.1) = 1e-8
    freeze_window_s: _finite(0.01, 60.0) = 1.0
    freeze_local_window_s: _finite(0.001, 60.0) = 0.1
    merge_s: _finite(0.0, 60.0) = 0.5

    @model_validator(mode="after")
    def _jump_beyond_gap(self) -> SourceMonitorConfig:
        if self.clock_jump_s <= self.gap_min_s:
            raise ValueError(f"clock_jump_s ({self.clock_jump_s}) must exceed gap_min_s ({self.gap_min_s})")
        return self


#: where a user's thresholds differ from SourceMonitorConfig's defaults today (HealthConfig)
_HEALTH_USER_DEFAULTS: dict[str, dict[str, Any]] = {
    "estimator": {"gap_periods": 5.0, "gap_min_s": 0.05},
    "live": {"gap_min_s": 0.0, "stuck_repeats": 50, "rate_min_fraction": 0.5},
    "check": {"gap_min_s": 0.5},
    "info": {"gap_min_s": 0.0},
}


class HealthConfig(_Strict):
    """Source-monitor thresholds per user. Each default keeps what that user does today:

    * ``estimator`` (fusion input checks): gap over 5 IMU periods and 50 ms, clock jump over 10 s,
      stuck after 2 repeats of all six values, saturated at 0.999 of the range;
    * ``live`` (``pipeodo live`` status): gap over 3 nominal periods, stuck after 50 repeats,
      rate below 0.5 of the nominal one over 2 s;
    * ``check`` (``pipeodo check`` sensor verdicts): degraded by a gap over 3 periods that is longer
      than 0.5 s or by a rate below 0.8 of the nominal one; saturated intervals joined within 0.5 s;
    * ``info`` (``pipeodo info`` table): gap over 3 median periods.

    Where they differ, the project converges on :class:`SourceMonitorConfig`'s own defaults:
    3 nominal periods but at least 50 ms (below that, scheduler jitter of a Linux host is not a
    loss of data), stuck after 2 repeats of all channels (a noisy MEMS never repeats six floats;
    50 repeats integrate 0.25 s of a dead IMU at 200 Hz), a rate band of 0.8-1.25 over 2 s.
    """

    estimator: SourceMonitorConfig = SourceMonitorConfig(**_HEALTH_USER_DEFAULTS["estimator"])
    live: SourceMonitorConfig = SourceMonitorConfig(**_HEALTH_USER_DEFAULTS["live"])
    check: SourceMonitorConfig = SourceMonitorConfig(**_HEALTH_USER_DEFAULTS["check"])
    info: SourceMonitorConfig = SourceMonitorConfig(**_HEALTH_USER_DEFAULTS["info"])

    @model_validator(mode="before")
    @classmethod
    def _user_defaults(cls, data: Any) -> Any:
        """A partial user section (``[health.check]`` with one key) keeps that user's other defaults."""
        if not isinstance(data, dict):
            return data
        return {k: {**_HEALTH_USER_DEFAULTS[k], **v} if k in _HEALTH_USER_DEFAULTS and isinstance(v, dict) else v
                for k, v in data.items()}
