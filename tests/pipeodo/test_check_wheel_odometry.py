"""``pipeodo run`` and ``pipeodo check`` on a robot whose only speed sensor is wheel odometry
(nav_msgs/Odometry twists made from the simulated truth, no CAN), and the wheel-odometry
verdict row: stuck and NaN twists through the one source monitor."""

import json

import numpy as np
import pytest
from wheel_log import write_wheel_odometry_log

from pipeodo.app.check.health import apply_pass_health
from pipeodo.app.check.result import SensorVerdict
from pipeodo.app.check.watch import TwistWatch
from pipeodo.core.config import RobotDescription
from pipeodo.core.types import TwistMeasurement


@pytest.fixture(scope="module")
def wheel_log(tmp_path_factory):
    from pipeodo.services.sim.scenario import SCENARIO_DIR
    from pipeodo.services.sim.simulate import simulate

    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "sim"
    simulate(SCENARIO_DIR / "elbows-12in.toml", src, duration_s=25.0, sensors="imu", progress=False, seed=3)
    log = tmp / "log"
    write_wheel_odometry_log(src, log, rate_hz=10.0, scale=1.01, seed=3)
    return tmp, log


def _truth_path_m(log):
    from pipeodo.services.io.ground_truth import ground_truth_from_log

    gt = ground_truth_from_log(log)
    return float(np.linalg.norm(np.diff(gt.p_WB, axis=0), axis=1).sum())


def test_run_fuses_the_wheel_odometry_and_says_so(wheel_log):
    from pipeodo.app.pipeline import run_log

    tmp, log = wheel_log
    s = run_log(log, tmp / "run", progress=False, write_bag=False)
    fu = s["fusion"]
    assert "wheel_odometry" in fu["fused"] and not [m for m in fu["fused"] if m.startswith("encoder")]
    assert fu["not_fused"]["encoder"] == "no /can/rx in the log"
    assert fu["speed_sensors"] == {"in_log": ["wheel_odometry"], "fused": ["wheel_odometry"]}
    pl = s["plausibility"]
    assert pl["status"] == "ok" and pl["geometry_trusted"], pl
    truth = _truth_path_m(log)
    assert pl["measures"]["speed_distance_m"]["wheel_odometry"] == pytest.approx(1.01 * truth, rel=0.03)


def test_check_uses_the_wheel_odometry_and_has_its_row(wheel_log):
    from rich.console import Console

    from pipeodo.app.check.engine import run_check
    from pipeodo.app.check.result import summary_dict
    from pipeodo.app.commands.check import print_summary

    tmp, log = wheel_log
    r = run_check(log, tmp / "rep")
    assert "wheel_odometry" in r.estimator_sensors and not [m for m in r.estimator_sensors if "encoder" in m]
    wo = r.sensors["wheel_odometry"]
    assert wo.verdict == "ok", wo.notes
    assert wo.rate_hz == pytest.approx(10.0, rel=0.05) and wo.expected_hz == 10.0
    assert r.sensors["encoders"].verdict == "missing"
    truth = _truth_path_m(log)
    assert r.distance.wheel_odometry_m == pytest.approx(1.01 * truth, rel=0.03)
    assert r.distance.encoder_m is None
    assert r.distance.estimate_m == pytest.approx(truth, rel=0.05)
    s = summary_dict(r)
    assert s == json.loads((tmp / "rep" / "summary.json").read_text())
    assert s["plausibility"]["status"] == "ok" and s["distance"]["wheel_odometry_m"] == r.distance.wheel_odometry_m
    con = Console(record=True, width=200)
    print_summary(con, s)
    text = con.export_text()
    fusing = text.split("fusing ", 1)[1].split(")", 1)[0].split(", ")
    assert {"imu", "wheel_odometry"} <= set(fusing) and not [m for m in fusing if "encoder" in m]
    assert fusing == r.estimator_sensors  # the printout lists exactly what was fused
    assert "distance by wheel odometry" in text and "plausibility: ok" in text


def test_check_on_a_crawler_log_has_no_wheel_odometry_row():
    from pipeodo.app.check.health import stamp_health

    class _Log:
        topics = {"/imu/data": None, "/can/rx": None}

    robot = RobotDescription()
    import pipeodo.app.check.health as h

    real = h.log_timing
    h.log_timing = lambda log, topics: {tp: _Timing() for tp in topics}
    try:
        sensors, missing = stamp_health(_Log(), robot)
    finally:
        h.log_timing = real
    assert "wheel_odometry" not in sensors and "wheel_odometry" not in missing
    _Log.topics = {"/imu/data": None}
    h.log_timing = lambda log, topics: {tp: _Timing() for tp in topics}
    try:
        sensors, missing = stamp_health(_Log(), robot)
    finally:
        h.log_timing = real
    # neither speed sensor: both rows say so
    assert sensors["wheel_odometry"].verdict == "missing" and {"encoders", "wheel_odometry"} <= set(missing)


class _Timing:
    count, rate_hz, n_gaps, max_gap_s, n_backwards = 1000, 200.0, 0, None, 0


def _twists(v_rows, rate_hz=10.0):
    return [TwistMeasurement(int(1e9 + k * 1e9 / rate_hz), np.asarray(v, float), np.zeros(3), np.eye(6) * 1e-4)
            for k, v in enumerate(v_rows)]


def test_a_frozen_non_zero_twist_is_stuck_and_zeros_at_rest_are_not():
    robot = RobotDescription()
    rng = np.random.default_rng(0)
    moving = [(0.2 + rng.normal(0, 0.005), 0.0, 0.0) for _ in range(50)]
    rest = [(0.0, 0.0, 0.0)] * 100  # 10 s at rest: zeros repeat, that is no fault
    frozen = [(0.213, 0.001, 0.0)] * 30  # 3 s of one non-zero twist
    w = TwistWatch(robot.wheel_odometry, 0, robot.health.check)
    for m in _twists(moving + rest + moving + frozen + moving):
        w.feed(m)
    h = w.health(gap_s=robot.health.check.merge_s)
    assert h.samples == 280 and h.nonfinite == 0
    assert len(h.stuck_intervals) == 1
    iv = h.stuck_intervals[0]
    assert iv.source == "wheel_odometry" and 21.0 <= iv.start_s <= 23.1 and iv.end_s == pytest.approx(23.9)
    sv = {"wheel_odometry": SensorVerdict("ok", [])}
    apply_pass_health(sv, [], 0.0, None, None, h)
    assert sv["wheel_odometry"].verdict == "degraded" and "stuck" in sv["wheel_odometry"].notes[0]
    # a frozen stretch shorter than TWIST_STUCK_S is a steady speed, not a fault
    w = TwistWatch(robot.wheel_odometry, 0, robot.health.check)
    for m in _twists(moving + [(0.213, 0.0, 0.0)] * 15 + moving):
        w.feed(m)
    assert w.health(gap_s=0.5).stuck_intervals == []


def test_nan_twists_degrade_the_row():
    robot = RobotDescription()
    w = TwistWatch(robot.wheel_odometry, 0, robot.health.check)
    for m in _twists([(0.2 + 0.001 * k, 0.0, 0.0) for k in range(20)] + [(np.nan, 0.0, 0.0)] * 3):
        w.feed(m)
    h = w.health(gap_s=0.5)
    exact = sum(0.2 + 0.001 * (k + 0.5) for k in range(19)) * 0.1  # trapezoids of a linear ramp
    assert h.nonfinite == 3 and w.distance.result() == pytest.approx(exact)
    sv = {"wheel_odometry": SensorVerdict("ok", [], timed=True)}
    apply_pass_health(sv, [], 0.0, None, None, h)
    assert sv["wheel_odometry"].verdict == "degraded" and sv["wheel_odometry"].to_dict()["nonfinite_samples"] == 3
