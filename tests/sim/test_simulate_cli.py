"""``pipeodo simulate`` on the command line: the full-sensor log, and the user errors."""

from __future__ import annotations

import pytest

from pipeodo.app.cli import main
from pipeodo.core.config import TopicMap
from pipeodo.services.io import open_log

# every DESIGN.md run-log topic a simulated log carries (/odometry/fallback is the estimator's output
# and /wheel/odometry a foreign-bag input, neither is a raw sensor)
DESIGN_TOPICS = {v for k, v in TopicMap().topic_names().items() if k not in ("odometry", "wheel_odometry")}


@pytest.mark.slow
def test_simulate_elbows_lists_every_design_topic(tmp_path, capsys):
    out = tmp_path / "log"
    assert main(["simulate", "elbows-12in", "-o", str(out), "--duration", "3"]) == 0
    assert "wrote" in capsys.readouterr().out
    log = open_log(out)
    missing = DESIGN_TOPICS - set(log.topics)
    assert not missing, f"missing topics: {sorted(missing)}"
    assert log.duration_s == pytest.approx(3.0, abs=0.01)
    cam = log.robot.camera
    assert log.topics["/camera/visual/compressed"].count == pytest.approx(3.0 * cam.rate_hz, abs=1)
    assert log.topics["/camera/profile/compressed"].count == pytest.approx(3.0 * cam.rate_hz, abs=1)
    assert log.topics["/lidar/points"].count == pytest.approx(3.0 * log.robot.lidar.rate_hz, abs=1)
    from pipeodo.core.types import ImageFrame

    img = next(m for m in log.messages(types={ImageFrame}))
    assert img.decode().shape == (cam.height, cam.width, 3)
    assert "/sim/scenario" in log.topics


def test_refuses_to_overwrite_and_replaces_with_force(tmp_path, capsys):
    out = tmp_path / "log"
    args = ["simulate", "straight-12in", "-o", str(out), "--duration", "1", "--sensors", "imu"]
    assert main(args) == 0
    capsys.readouterr()
    assert main(args) == 2
    assert f"{out}: exists already; pass --force to replace it" in capsys.readouterr().err
    assert main(args + ["--force"]) == 0
    assert open_log(out).topics["/imu/data"].count == 201
    other = tmp_path / "notes"
    other.mkdir()
    (other / "keep.txt").write_text("precious")
    assert main(["simulate", "straight-12in", "-o", str(other), "--duration", "1", "--sensors", "imu", "--force"]) == 2
    assert "is not a run log" in capsys.readouterr().err
    assert (other / "keep.txt").read_text() == "precious"


def test_unknown_scenario_and_sensor_are_clear_errors(tmp_path, capsys):
    assert main(["simulate", "no-such-pipe", "-o", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "unknown scenario 'no-such-pipe'" in err and "elbows-12in" in err and "straight-12in" in err
    assert main(["simulate", "straight-12in", "-o", str(tmp_path / "y"), "--sensors", "imu,sonar"]) == 2
    assert "unknown sensor(s) 'sonar'; valid: imu,can,camera,lidar,gps" in capsys.readouterr().err
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
    assert main(["simulate", "straight-12in", "-o", str(tmp_path / "z"), "--duration", "-1"]) == 2
    assert "--duration must be > 0 s" in capsys.readouterr().err


def test_scenario_from_a_toml_path_and_seed(tmp_path, capsys):
    from pipeodo.services.sim.scenario import SCENARIO_DIR

    toml = tmp_path / "mine.toml"
    toml.write_text(
        (SCENARIO_DIR / "straight-12in.toml").read_text().replace('name = "straight-12in"', 'name = "mine"')
    )
    out = tmp_path / "log"
    assert (
        main(["simulate", str(toml), "-o", str(out), "--duration", "1.5", "--sensors", "imu,gps", "--seed", "5"]) == 0
    )
    said = capsys.readouterr().out
    assert "1.5 s of mine (seed 5, sensors imu,gps)" in said
    log = open_log(out)
    assert 'name = "mine"' in log.text("/sim/scenario")
    assert log.topics["/gps/fix"].count == 1 and "/can/rx" not in log.topics
