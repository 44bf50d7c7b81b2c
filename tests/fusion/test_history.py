"""Bounded history for long live runs: forgetting old rows changes nothing else."""

import numpy as np
import pytest

from fusion.estimator import Estimator, EstimatorError
from fusion.synthetic import make_run
from pipeodo.core.config import RobotDescription


def test_forget_history_keeps_the_estimate_and_bounds_the_records():
    robot = RobotDescription()
    run = make_run(robot, 90.0, seed=21)
    full, bounded = Estimator(robot), Estimator(robot)
    peak_rows = 0
    for i, m in enumerate(run.measurements()):
        full.feed(m)
        bounded.feed(m)
        if i % 200 == 0:
            bounded.forget_history(5.0, min_rows=500)
            peak_rows = max(peak_rows, bounded.n_rec)
    full.flush()
    bounded.flush()
    # the filter itself is untouched: same state and covariance to the last bit
    assert np.array_equal(full.x, bounded.x) and np.array_equal(full.P, bounded.P)
    # the rows kept are the newest rows of the full run, under their absolute numbers
    assert bounded.rec_base > 0 and bounded.odo_base > 0
    assert bounded.rec_base + bounded.n_rec == full.n_rec
    assert bounded.odo_base + bounded.n_odo == full.n_odo
    assert np.array_equal(bounded.odo[: bounded.n_odo], full.odo[bounded.odo_base : full.n_odo])
    # memory is bounded by the kept span (5 s + the amortisation step), not by the run length
    assert peak_rows < 0.25 * full.n_rec
    # recent poses are still answered, and equal; forgotten ones are a clear error
    t_recent = full.state_time_ns() - 1_000_000_000
    assert np.allclose(full.pose_at(t_recent).p_WB, bounded.pose_at(t_recent).p_WB, atol=1e-12)
    with pytest.raises(EstimatorError, match="precedes"):
        bounded.pose_at(int(run.t_ns[0]) + 3_000_000_000)
