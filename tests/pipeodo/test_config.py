"""Robot description: defaults, round trip, and the messages a user sees for bad values."""

import math

import numpy as np
import pytest

from pipeodo.core import config, lie
from pipeodo.core.errors import ConfigError


def test_defaults_round_trip_through_toml():
    robot = config.RobotDescription()
    text = config.robot_to_toml(robot)
    assert config.robot_from_toml(text) == robot


def test_default_optical_mount_looks_forward():
    robot = config.RobotDescription()
    T_BC = robot.camera.T_BC.matrix()
    # the optical axis z_C points along the crawler's forward axis x_B
    assert np.allclose(T_BC[:3, :3] @ [0, 0, 1], [1, 0, 0])
    # image x (right) is -y_B (y_B points left), image y (down) is -z_B
    assert np.allclose(T_BC[:3, :3] @ [1, 0, 0], [0, -1, 0])
    assert np.allclose(T_BC[:3, :3] @ [0, 1, 0], [0, 0, -1])
    assert lie.is_rotation(T_BC[:3, :3])


def test_typo_names_the_key(tmp_path):
    p = tmp_path / "robot.toml"
    p.write_text("[imu]\nrate_hzz = 400\n")
    with pytest.raises(ConfigError) as exc:
        config.load_robot(p)
    msg = str(exc.value)
    assert str(p) in msg
    assert "unknown key 'imu.rate_hzz'" in msg


def test_out_of_range_value_names_key_value_and_expectation():
    with pytest.raises(ConfigError) as exc:
        config.robot_from_toml("[camera]\nwidth = -1\n", "bad.toml")
    msg = str(exc.value)
    assert "'camera.width' = -1" in msg and "greater than or equal to 32" in msg


def test_syntax_error_names_the_file(tmp_path):
    p = tmp_path / "broken.toml"
    p.write_text("[imu\nrate_hz = 1\n")
    with pytest.raises(ConfigError, match="broken.toml: not valid TOML"):
        config.load_robot(p)


def test_missing_file():
    with pytest.raises(ConfigError, match="nope.toml: robot description not found"):
        config.load_robot("nope.toml")


def test_quaternion_must_be_unit():
    with pytest.raises(ConfigError, match="unit norm"):
        config.robot_from_toml("[camera.T_BC]\nquat_wxyz = [2.0, 0.0, 0.0, 0.0]\n")


def test_dbc_protocol_needs_its_file():
    with pytest.raises(ConfigError, match="dbc_file"):
        config.robot_from_toml('[[encoders]]\nprotocol = "dbc"\n')


def test_encoder_cob_ids_and_scale():
    enc = config.EncoderConfig(node_id=5)
    assert enc.cob_id == 0x185
    assert config.EncoderConfig(protocol="odrive", node_id=3).cob_id == (3 << 5) | 0x009
    assert math.isclose(enc.metres_per_tick * enc.counts_per_turn, 2 * math.pi * enc.wheel_radius_m)


def test_overrides_apply_and_validate():
    robot = config.RobotDescription()
    r2 = config.apply_overrides(robot, ["imu.rate_hz=400", "encoders.0.wheel_radius_m=0.031", "name=test"])
    assert r2.imu.rate_hz == 400 and r2.encoders[0].wheel_radius_m == 0.031 and r2.name == "test"
    with pytest.raises(ConfigError, match="unknown key 'rate'"):
        config.apply_overrides(robot, ["imu.rate=400"])
    with pytest.raises(ConfigError, match="section.key=value"):
        config.apply_overrides(robot, ["imu.rate_hz"])
    with pytest.raises(ConfigError, match="imu.rate_hz"):
        config.apply_overrides(robot, ["imu.rate_hz=5"])


def test_topic_names_must_be_absolute():
    with pytest.raises(ConfigError, match="topics.imu"):
        config.robot_from_toml('[topics]\nimu = "imu/data"\n')


def test_health_defaults_keep_each_users_thresholds():
    h = config.RobotDescription().health
    assert (h.estimator.gap_periods, h.estimator.gap_min_s, h.estimator.clock_jump_s) == (5.0, 0.05, 10.0)
    assert (h.estimator.stuck_repeats, h.estimator.saturation_fraction) == (2, 0.999)
    assert (h.live.gap_periods, h.live.gap_min_s, h.live.stuck_repeats, h.live.rate_min_fraction) == (3.0, 0.0, 50, 0.5)
    assert (h.check.gap_periods, h.check.gap_min_s, h.check.rate_min_fraction, h.check.merge_s) == (3.0, 0.5, 0.8, 0.5)
    assert (h.info.gap_periods, h.info.gap_min_s) == (3.0, 0.0)


def test_health_round_trips_and_overrides():
    robot = config.apply_overrides(
        config.RobotDescription(), ["health.live.stuck_repeats=10", "health.info.gap_periods=4.5"]
    )
    assert robot.health.live.stuck_repeats == 10 and robot.health.info.gap_periods == 4.5
    back = config.robot_from_toml(config.robot_to_toml(robot))
    assert back == robot and back.health.live.stuck_repeats == 10
    part = config.robot_from_toml("[health.check]\nmerge_s = 1.0\n")  # a partial section keeps the other defaults
    assert (
        part.health.check.merge_s == 1.0 and part.health.check.gap_min_s == 0.5 and part.health.live.stuck_repeats == 50
    )


@pytest.mark.parametrize(
    ("text", "expect"),
    [
        (
            "[health.live]\nstuck_repeats = 0\n",
            "'health.live.stuck_repeats' = 0: Input should be greater than or equal to 1",
        ),
        ("[health.check]\ngap_min_s = inf\n", "'health.check.gap_min_s' = inf: Input should be a finite number"),
        ("[health.info]\nrate_window_s = nan\n", "'health.info.rate_window_s' = nan: Input should be a finite number"),
        ("[health.estimator]\nsaturation_fraction = 1.5\n", "'health.estimator.saturation_fraction' = 1.5"),
        (
            "[health.estimator]\nrate_min_fraction = 1.0\n",
            "'health.estimator.rate_min_fraction' = 1.0: Input should be less than 1",
        ),
        ("[health.info]\ngap_factor = 3\n", "unknown key 'health.info.gap_factor'"),
        ("[health.monitor]\ngap_periods = 3\n", "unknown key 'health.monitor'"),
        ("[health.live]\ngap_min_s = 20.0\nclock_jump_s = 10.0\n", "'health.live'"),
    ],
)
def test_health_validation_names_the_key(text, expect):
    with pytest.raises(ConfigError) as exc:
        config.robot_from_toml(text, "robot.toml")
    assert expect in str(exc.value)
