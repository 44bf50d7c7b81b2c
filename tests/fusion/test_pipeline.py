"""Replay wiring: a short simulated log through `pipeodo run` gives the documented outputs."""

import json

import numpy as np
import pytest

from pipeodo.app.cli import main
from pipeodo.core.errors import ConfigError
from pipeodo.app.session import parse_sensors


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory):
    from pipeodo.services.sim.simulate import simulate

    d = tmp_path_factory.mktemp("sim")
    simulate("straight-12in", d / "log", duration_s=25.0, sensors="imu,can", progress=False)
    return d / "log"


def test_parse_sensors():
    assert parse_sensors("imu,can") == {"imu", "encoder", "zupt", "nonholonomic", "straight_pipe", "gravity"}
    assert parse_sensors("imu,can,-straight_pipe") == {"imu", "encoder", "zupt", "nonholonomic", "gravity"}
    assert parse_sensors("imu,-gravity") == {"imu", "zupt", "nonholonomic", "straight_pipe"}
    with pytest.raises(ConfigError, match="unknown sensor"):
        parse_sensors("imu,lidarr")
    with pytest.raises(ConfigError, match="'imu' must be in the list"):
        parse_sensors("can")


def test_run_writes_outputs(sim_log, tmp_path):
    out = tmp_path / "out"
    assert main(["run", str(sim_log), "-o", str(out), "-q", "--set", "filter.max_lag_s=0.3"]) == 0
    s = json.loads((out / "summary.json").read_text())
    for key in ("path_length_m", "duration_s", "realtime_factor", "counts", "rejected", "nis"):
        assert key in s
    assert s["counts"]["imu"] > 4000 and s["counts"]["encoder:wheel"] > 1000
    assert s["nis"]["encoder:wheel"]["count"] > 1000
    assert 0.0 <= s["nis"]["encoder:wheel"]["band_fraction"] <= 1.0
    rows = np.loadtxt(out / "trajectory.tum")
    assert rows.shape[1] == 8 and np.all(np.isfinite(rows))
    assert s["path_length_m"] > 1.0
    from pipeodo.services.io import open_log
    from pipeodo.core.types import Odometry

    with open_log(out / "odometry") as lg:
        odo = list(lg.messages(types=[Odometry]))
    assert len(odo) > 100 and np.all(np.linalg.eigvalsh(odo[-1].covariance) > 0)


def test_run_with_bad_override_is_a_user_error(sim_log, tmp_path, capsys):
    assert main(["run", str(sim_log), "-o", str(tmp_path / "o"), "-q", "--set", "filter.nope=1"]) == 2
    assert "unknown key 'nope'" in capsys.readouterr().err


def test_session_plan_follows_the_topics():
    from pipeodo.app.session import SessionPlan
    from pipeodo.core.config import RobotDescription
    from pipeodo.core.types import CanFrame, ImageFrame, ImuSample, PointCloud

    robot = RobotDescription()
    tp = robot.topics
    only = SessionPlan.for_topics(robot, None, {tp.imu, tp.can})
    assert not ({"visual_velocity", "cylinder_axis", "icp"} & only.sensors) and only.frontends == ()
    assert only.types == (ImuSample, CanFrame)
    cam = SessionPlan.for_topics(robot, None, {tp.imu, tp.can, tp.camera_visual, tp.camera_profile})
    assert "visual_velocity" in cam.sensors and set(cam.frontends) == {"visual_velocity", "ring"}
    assert ImageFrame in cam.types and PointCloud not in cam.types
    lid = SessionPlan.for_topics(robot, "imu,can,lidar,-icp", {tp.imu, tp.can, tp.lidar})
    assert lid.frontends == ("cylinder_axis",) and PointCloud in lid.types


class _Seen:
    def __init__(self):
        self.imu, self.readings, self.outputs = 0, [], []

    def on_imu(self, sample):
        self.imu += 1

    def on_reading(self, reading, distance_m):
        self.readings.append((reading.t_ns, distance_m))

    def on_frontend_output(self, output):
        self.outputs.append(output)


def test_session_observers_see_imu_and_encoder_distance_and_replay_is_the_session(sim_log, tmp_path):
    """What the check needs comes out of the session (IMU samples, encoder distance by the bank and
    odometer); feeding the log into a session by hand gives run_log's trajectory exactly."""
    from drivers.can.bank import DecoderBank, EncoderOdometer
    from pipeodo.app.pipeline import run_log
    from pipeodo.app.session import EstimationSession, SessionPlan
    from pipeodo.core.types import CanFrame, ImuSample
    from pipeodo.services.io import open_log

    s = run_log(sim_log, tmp_path / "out", progress=False, write_bag=False)
    seen = _Seen()
    with open_log(sim_log) as lg:
        plan = SessionPlan.for_topics(lg.robot, None, lg.topics)
        session = EstimationSession(lg.robot, plan, observers=[seen], start_ns=lg.start_ns)
        msgs = list(lg.messages(types=list(session.types)))
        for m in msgs:
            session.feed(m)
        session.finish()
        robot = lg.robot
    assert seen.imu == sum(type(m) is ImuSample for m in msgs) == s["counts"]["imu"]
    bank, odo = DecoderBank(robot.encoders), EncoderOdometer(robot.encoders)
    expect = [(r.t_ns, odo.push(r)) for m in msgs if type(m) is CanFrame for r in bank.decode(m)]
    assert seen.readings == expect and len(expect) > 1000
    assert session.odometer.path_length_m() == odo.path_length_m() > 1.0
    t_ns, p, _ = session.estimator.trajectory_arrays()
    rows = np.loadtxt(tmp_path / "out" / "trajectory.tum")
    assert rows.shape[0] == t_ns.size and np.abs(rows[:, 1:4] - p).max() < 1e-6  # TUM prints 6 decimals
    assert session.summary(s["duration_s"])["can_decoders"] == s["can_decoders"]
