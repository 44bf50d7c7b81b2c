"""The simulated sources of pipeodo.app.live_sim deliver the true motion table once, in order, on the clock."""

from __future__ import annotations

import numpy as np

from drivers.serial.clock_sync import HostClock
from pipeodo.app.live.sim_motion import analytic_motion
from pipeodo.app.live.sim_sources import SimImuSource, SimTruthSource
from pipeodo.core import types as pt
from pipeodo.core.config import load_robot
from pipeodo.core.lie import quat_wxyz_to_R


def _run(src):
    out = list(src)
    return out, src.count


def test_truth_source_yields_every_row_once_in_order():
    truth = analytic_motion(200.0, 1.5)
    clock = HostClock(speed=50.0)
    t0 = clock.now_ns()
    poses, count = _run(SimTruthSource(clock, t0, truth, burst_s=0.05))
    assert count == len(poses) == truth.t_s.size
    t_ns = np.array([p.t_ns for p in poses])
    np.testing.assert_array_equal(t_ns, t0 + np.round(truth.t_s * 1e9).astype(np.int64))
    np.testing.assert_allclose(np.array([p.p_WB for p in poses]), truth.p_WB, atol=0)
    R = quat_wxyz_to_R(np.array([p.quat_wxyz for p in poses]))
    np.testing.assert_allclose(R, truth.R_WB, atol=1e-12)


def test_imu_source_stamps_match_the_table_and_measure_gravity_at_rest():
    truth = analytic_motion(200.0, 1.0)  # the first 2 s are at rest
    clock = HostClock(speed=50.0)
    t0 = clock.now_ns()
    samples, count = _run(SimImuSource(clock, t0, truth, load_robot(), seed=1, burst_s=0.02))
    assert count == len(samples) == truth.t_s.size and all(isinstance(s, pt.ImuSample) for s in samples)
    np.testing.assert_array_equal([s.t_ns for s in samples], t0 + np.round(truth.t_s * 1e9).astype(np.int64))
    acc = np.array([s.accel_B for s in samples])
    assert abs(np.linalg.norm(acc.mean(axis=0)) - 9.80665) < 0.3  # specific force at rest: gravity


def test_a_closed_source_stops():
    truth = analytic_motion(200.0, 60.0)
    clock = HostClock(speed=1.0)
    src = SimTruthSource(clock, clock.now_ns(), truth, burst_s=0.01)
    it = iter(src)
    first = next(it)
    src.close()
    rest = list(it)
    assert first.t_ns == src.t0_ns and len(rest) < 50 and src.count == 1 + len(rest)
