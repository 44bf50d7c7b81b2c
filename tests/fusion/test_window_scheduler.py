"""Refinement scheduler: skips when behind real time or over budget, counts done and skipped."""

from __future__ import annotations

import pytest

from fusion.window.scheduler import RefinementScheduler, SchedulerError


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_skips_when_told_the_pipeline_is_behind():
    s = RefinementScheduler(budget_fraction=0.3, every_s=2.0, clock=FakeClock())
    calls = []
    assert s.run(0.0, lambda: calls.append(1)) is None  # not due at the start
    assert s.run(2.0, lambda: "a", behind=True) is None
    assert s.run(4.0, lambda: "b", lag_s=1.0) is None  # lag above max_lag_s
    assert s.run(6.0, lambda: "c", lag_s=0.01) == "c"
    st = s.stats()
    counts = (st["refinements_done"], st["refinements_skipped"], st["skipped_behind"], st["skipped_budget"])
    assert counts == (1, 2, 2, 0)
    assert calls == []


def test_budget_fraction_of_one_core_is_respected():
    clock = FakeClock()
    s = RefinementScheduler(budget_fraction=0.3, every_s=1.0, clock=clock)

    def refine():  # each refinement costs 0.5 s of wall time
        clock.t += 0.5
        return True

    s.due(0.0)
    done = [s.run(float(t), refine) is not None for t in range(1, 41)]
    st = s.stats()
    # 0.5 s per refinement within 30 % of 40 s: at most 24 refinements, and it does use the budget
    assert st["refinements_done"] == sum(done)
    assert 0.5 * st["refinements_done"] <= 0.3 * 40.0 + 1e-9
    assert st["refinements_done"] >= 20
    assert st["skipped_budget"] == 40 - st["refinements_done"]
    assert st["budget_used_fraction"] <= 0.3 + 1e-9
    assert st["refine_wall_s_mean"] == pytest.approx(0.5)
    assert st["refine_wall_s_max"] == pytest.approx(0.5)


def test_cheap_refinements_are_never_skipped():
    clock = FakeClock()
    s = RefinementScheduler(budget_fraction=0.3, every_s=2.0, clock=clock)

    def refine():
        clock.t += 0.01
        return 1

    s.due(0.0)
    for t in range(2, 62, 2):
        assert s.run(float(t), refine) == 1
    assert s.stats()["refinements_done"] == 30 and s.stats()["refinements_skipped"] == 0


@pytest.mark.parametrize("kw, msg", [
    ({"budget_fraction": 0.0}, "budget_fraction: expected a fraction of one core in \\(0, 1\\], got 0.0"),
    ({"every_s": -1.0}, "every_s: expected > 0 s, got -1.0"),
])
def test_bad_settings(kw, msg):
    with pytest.raises(SchedulerError, match=msg):
        RefinementScheduler(**kw)


def test_skips_when_the_measured_realtime_factor_falls_below_one():
    clock = FakeClock()
    s = RefinementScheduler(budget_fraction=1.0, every_s=1.0, clock=clock)
    s.due(0.0)
    clock.t = 0.5  # 1 s of log in 0.5 s of wall: 2x real time
    assert s.run(1.0, lambda: 1) == 1
    clock.t = 3.0  # 2 s of log in 3 s of wall: behind
    assert s.run(2.0, lambda: 1) is None
    st = s.stats()
    assert st["skipped_behind"] == 1 and st["realtime_factor_at_last_decision"] == pytest.approx(2.0 / 3.0)


def test_a_failing_refinement_is_counted_and_does_not_stop_the_pipeline():
    from fusion.window.solver import SolverError

    s = RefinementScheduler(every_s=1.0, clock=FakeClock())
    s.due(0.0)

    def bad():
        raise SolverError("window normal equations: expected a non-singular information matrix")

    assert s.run(1.0, bad) is None
    assert s.run(2.0, lambda: 5) == 5
    st = s.stats()
    assert (st["refinements_failed"], st["refinements_done"]) == (1, 1)
