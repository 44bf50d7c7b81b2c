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
