"""The estimator's parts on their own: IMU buffer, propagator room-making, input checks, queue,
model return type, and the estimator with another input monitor plugged in."""

from __future__ import annotations

import numpy as np
import pytest

from fusion import input_checks as checks
from fusion.estimator import Estimator
from fusion.health import Health
from fusion.imu_buffer import ImuBuffer
from fusion.models.measurement import Measurement, Rejection
from fusion.models.zupt import residual as zupt_residual
from fusion.propagator import Propagator, imu_gap_s
from fusion.queue import MeasurementQueue
from fusion.snapshot import Snapshot
from fusion.state import Layout
from fusion.synthetic import make_run
from pipeodo.core.config import RobotDescription


def _sample(i: int) -> tuple:
    return (float(i), 0.0, 0.0, 0.0, 0.0, 9.8 + i)


def test_imu_buffer_keeps_time_order_through_insert_drop_and_grow():
    b = ImuBuffer(capacity=4)
    for i in (0, 1, 3):
        b.append(float(i), *_sample(i))
    i = b.position(2.0)
    assert i == 2 and not b.has_stamp_at(i, 2.0) and b.has_stamp_at(b.position(3.0), 3.0)
    b.insert(i, 2.0, *_sample(2))
    assert b.full and list(b.t[: b.n]) == [0.0, 1.0, 2.0, 3.0]
    np.testing.assert_array_equal(b.a[: b.n, 2], [9.8, 10.8, 11.8, 12.8])
    b.grow()
    assert b.capacity == 8 and list(b.t[: b.n]) == [0.0, 1.0, 2.0, 3.0]
    b.append(4.0, *_sample(4))
    b.drop_front(2)
    assert len(b) == 3 and list(b.t[:3]) == [2.0, 3.0, 4.0]
    np.testing.assert_array_equal(b.g[:3, 0], [2.0, 3.0, 4.0])


def test_propagator_compacts_when_more_than_half_can_go_else_grows():
    robot = RobotDescription()
    pr = Propagator(robot.imu, Layout(), per_sample=False)
    b = pr.buffer
    cap = b.capacity
    for i in range(cap):
        b.append(i * 0.005, *_sample(0))
    pr.k = cap - 1
    pr.make_room(t_oldest_needed=0.005 * cap)  # everything older than 1 s before the end can go
    drop = cap - len(b)
    assert b.capacity == cap and drop > cap // 2 and pr.k == cap - 1 - drop
    assert b.t[0] == pytest.approx(0.005 * cap - 1.0, abs=0.011)
    while not b.full:
        b.append(b.t[b.n - 1] + 0.005, *_sample(0))
    pr.make_room(t_oldest_needed=0.0)  # a snapshot needs everything: the buffer doubles
    assert b.capacity == 2 * cap and b.full is False


def _checks():
    robot = RobotDescription()
    h = Health()
    return checks.ImuInputChecks(robot.imu, h, imu_gap_s(robot.imu.rate_hz)), h, robot


def test_input_checks_verdicts():
    c, h, robot = _checks()
    dt_ns = round(1e9 / robot.imu.rate_hz)
    rng = np.random.default_rng(0)

    def vals():
        return tuple(rng.normal(0.0, 0.01, 6).tolist())

    assert c.check(0, 0, vals()) == checks.ACCEPT and c.last_ns == 0
    assert c.check(dt_ns, 0, (np.nan, 0, 0, 0, 0, 9.8)) == checks.DROP
    assert h.input_rejected["imu:nonfinite"] == 1 and c.last_ns == 0
    assert c.check(dt_ns, 0, vals()) == checks.ACCEPT
    assert c.check(dt_ns // 2, 0, vals()) == checks.LATE  # older than the newest: inserted by the caller
    for _ in range(checks.STALL_REPEATS):
        assert c.check(dt_ns, 0, vals()) == checks.DROP
    assert h.input_rejected["imu:duplicate_stamp"] == checks.STALL_REPEATS
    assert any(iv["cause"] == "stalled_clock" for iv in h.intervals)
    v = vals()
    t = 2 * dt_ns
    assert c.check(t, 0, v) == checks.ACCEPT
    for r in range(1, c.stuck_repeats + 1):
        t += dt_ns
        assert c.check(t, 0, v) == (checks.DROP if r >= c.stuck_repeats else checks.ACCEPT)
    assert h.input_rejected["imu:stuck"] == 1
    t += dt_ns
    assert c.check(t, 0, (robot.imu.gyro_range_rad_s, 0, 0, 0, 0, 9.8)) == checks.ACCEPT  # clipped, still used
    assert h.input_rejected["imu:saturated"] == 1
    t += round(0.2e9)
    assert c.check(t, 0, vals()) == checks.ACCEPT and h.input_rejected["imu:gap"] == 1
    t += round((c.time_jump_s + 1.0) * 1e9)
    assert c.check(t, 0, vals()) == checks.ACCEPT_AFTER_JUMP and h.input_rejected["imu:time_jump"] == 1


class _DropAll:
    """An input monitor of another kind: the estimator takes its verdicts as they are."""

    last_ns = None

    def __init__(self):
        self.seen = 0

    def check(self, t_ns, t0_ns, vals):
        self.seen += 1
        return checks.DROP


def test_estimator_takes_any_input_monitor():
    robot = RobotDescription()
    run = make_run(robot, 3.0, seed=0)
    est = Estimator(robot)
    mon = _DropAll()
    est.input_checks = mon
    for m in run.measurements():
        est.feed(m)
    est.flush()
    assert mon.seen > 0 and len(est.imu) == 0 and not est.initialised


def test_queue_has_due_and_named_snapshots():
    q = MeasurementQueue(max_lag_ns=10)
    assert not q.has_due(None) and q.peek_time() is None
    q.push((5, 0, ""), "a")
    assert q.has_due(None) and q.has_due(5) and not q.has_due(4) and q.peek_time() == 5
    robot = RobotDescription()
    est = Estimator(robot)
    for m in make_run(robot, 4.0, seed=1).measurements():
        est.feed(m)
    snaps = [s for _, _, s in est.queue.snapshots()]
    assert snaps and all(isinstance(s, Snapshot) for s in snaps)
    assert all(s.x.shape == (est.layout.nominal_dim,) and s.n_rec <= est.n_rec for s in snaps)


def test_measurement_dimension_is_that_of_its_noise():
    m = Measurement(zupt_residual, np.zeros(3), np.eye(3), np.zeros(1))
    assert m.dim == 3 and not m.force
    assert Rejection("gap") == Rejection("gap") != Rejection("jump")


def test_input_checks_take_the_robots_estimator_thresholds():
    from pipeodo.core.health_config import SourceMonitorConfig

    robot = RobotDescription()
    cfg = SourceMonitorConfig(stuck_repeats=4, clock_jump_s=30.0, saturation_fraction=0.9, gap_periods=8.0)
    c = checks.ImuInputChecks(robot.imu, Health(), imu_gap_s(robot.imu.rate_hz, cfg), cfg)
    assert (c.stuck_repeats, c.time_jump_s) == (4, 30.0)
    assert c.gyro_limit == 0.9 * robot.imu.gyro_range_rad_s
    assert c.gap_s == max(8.0 / robot.imu.rate_hz, cfg.gap_min_s)
    dflt = robot.health.estimator  # today's thresholds are the defaults
    assert (dflt.stuck_repeats, dflt.clock_jump_s, dflt.saturation_fraction) == (2, 10.0, 0.999)
    assert imu_gap_s(200.0) == max(5.0 / 200.0, 0.05)


def _turning(bits: int = 10, seconds: float = 12.0, seed: int = 0):
    """A 10-bit (or ``bits``) IMU at 100 Hz turned by hand: every gyro axis swings over many steps,
    the accelerometer sees gravity turn; a second at rest at the start."""
    robot = RobotDescription()
    imu = robot.imu.model_copy(update={"rate_hz": 100.0, "resolution_bits": bits})
    robot = robot.model_copy(update={"imu": imu})
    imu, rng = robot.imu, np.random.default_rng(seed)
    n = int(seconds * 100)
    t = np.arange(n) / 100.0
    on = np.clip(t - 1.0, 0.0, 1.0)[:, None]
    w = on * np.column_stack([np.sin(5.1 * t), np.sin(3.3 * t + 1), np.cos(4.2 * t)])
    tilt = on[:, 0] * 0.8 * np.sin(2.3 * t)
    f = 9.81 * np.column_stack([np.sin(tilt), np.sin(0.5 * tilt), np.cos(tilt)])
    g = np.round((w + rng.normal(0, 2.4e-3, (n, 3))) / imu.gyro_lsb_rad_s) * imu.gyro_lsb_rad_s
    a = np.round((f + rng.normal(0, 1.8e-2, (n, 3))) / imu.accel_lsb_m_s2) * imu.accel_lsb_m_s2
    return robot, np.round(t * 1e9).astype(np.int64), np.hstack([g, a])


# a whole sample frozen has no other channel to show that the rig still turns: it is told from a
# stop by its abruptness alone, which a 10-bit IMU in this smooth motion does not resolve (12 bit do)
@pytest.mark.parametrize("channels, source, bits", [((0, 1, 2), "imu gyro", 10), ((2,), "imu gyro_z", 10),
                                                    ((0, 1, 2), "imu gyro", 12), (tuple(range(6)), "imu", 12)])
def test_input_checks_hold_frozen_gyros_drop_a_frozen_sample_and_report_it_from_its_start(channels, source, bits):
    """A frozen sample is dropped; frozen gyros alone keep the sample (the accelerometer is good) with the
    frozen axes named in ``frozen_gyro_mask`` (the estimator holds them at the bias)."""
    robot, t_ns, v = _turning(bits)
    k0, k1 = 500, 650  # 1.5 s while turning
    v[k0:k1, list(channels)] = v[k0 - 1, list(channels)]
    h = Health()
    c = checks.ImuInputChecks(robot.imu, h, imu_gap_s(100.0), robot.health.estimator)
    out = [(c.check(int(a), 0, tuple(b)), c.frozen_gyro_mask) for a, b in zip(t_ns, v.tolist())]
    verdicts, masks = np.array([o[0] for o in out]), np.array([o[1] for o in out])
    gyro_only = max(channels) < 3
    held = np.flatnonzero(masks != 0) if gyro_only else np.flatnonzero(verdicts == checks.DROP)
    assert held.size and k0 < held[0] < k0 + 60 and held[-1] == k1 - 1  # judged within 0.6 s
    if gyro_only:
        assert (masks[held[0]:k1] == sum(1 << ch for ch in channels)).all()  # from the verdict on, held
        assert (verdicts == checks.ACCEPT).all()  # the accelerometer's samples are all integrated
    else:
        assert (verdicts[held[0]:k1] == checks.DROP).all()  # from the verdict on, none integrated
    stuck = [iv for iv in h.intervals if iv["cause"] == "stuck"]
    assert [iv["source"] for iv in stuck] == [source]
    assert stuck[0]["t0_s"] == pytest.approx(k0 / 100.0) and stuck[0]["t1_s"] == pytest.approx((k1 - 1) / 100.0)
    assert h.input_rejected[f"{source}:stuck"] == k1 - held[0]


def test_input_checks_take_quantised_rest_and_turning_as_healthy():
    robot, t_ns, v = _turning()
    c = checks.ImuInputChecks(robot.imu, Health(), imu_gap_s(100.0), robot.health.estimator)
    assert all(c.check(int(a), 0, tuple(b)) == checks.ACCEPT for a, b in zip(t_ns, v.tolist()))
    assert (np.diff(v[:100], axis=0) == 0).all(axis=1).mean() > 0.5  # at rest all six repeat, legitimately
