"""Scenario TOML: shipped scenarios, validation messages, robot merge."""

from __future__ import annotations

import math

import pytest

from pipeodo.core.errors import ConfigError
from pipeodo.services.sim.scenario import list_scenarios, load_scenario, network_length_estimate, scenario_from_toml

SHIPPED = ["duct-90", "elbows-12in", "gas-main-500ft", "ground-robot", "stormwater-18in", "straight-12in"]

MINIMAL = """
name = "t"
[environment]
[[environment.segments]]
kind = "straight"
length_m = 10.0
"""


def test_shipped_scenarios_load():
    assert list_scenarios() == SHIPPED
    for name in SHIPPED:
        sc = load_scenario(name)
        assert sc.name == name
        assert sc.source_toml.startswith("#")


@pytest.mark.parametrize(
    "name, length",
    [("straight-12in", 30.0), ("elbows-12in", 100.0), ("gas-main-500ft", 152.0), ("stormwater-18in", 40.0),
     ("ground-robot", 265.0 + math.pi * (3.0 / 2 + 5.0 / 2 + 4.0 + 6.0 / 4 + 3.0 * 3 / 4))],
)
def test_network_lengths(name, length):
    assert network_length_estimate(load_scenario(name).environment) == pytest.approx(length, abs=1e-5)


def test_gas_main_numbers_from_the_report():
    sc = load_scenario("gas-main-500ft")
    disl = [d for d in sc.environment.defects if d.kind == "dislocation"][0]
    bump = [d for d in sc.environment.defects if d.kind == "bump"][0]
    assert disl.at_m == pytest.approx(336 * 0.3048, abs=0.01)
    assert disl.diameter_step_m == 0.018
    assert bump.height_m == 0.019
    assert sc.environment.diameter_m == pytest.approx(12 * 0.0254)


def test_stormwater_records_differ_from_truth():
    sc = load_scenario("stormwater-18in")
    assert sc.environment.diameter_m == pytest.approx(18 * 0.0254)
    assert sc.robot.pipe.nominal_diameter_m == pytest.approx(24 * 0.0254)
    assert sc.robot.imu.rate_hz == 200.0  # the rest of the robot keeps its defaults
    assert sc.robot.pipe.material == "concrete"


def test_unknown_key_names_file_and_key():
    text = MINIMAL.replace("[environment]", "[environment]\ndiamter_m = 0.3")
    with pytest.raises(ConfigError) as e:
        scenario_from_toml(text, "my.toml")
    assert "my.toml" in str(e.value)
    assert "unknown key 'environment.diamter_m'" in str(e.value)


def test_defect_kind_fields_are_checked():
    text = MINIMAL + '\n[[environment.defects]]\nkind = "bump"\nat_m = 2.0\n'
    with pytest.raises(ConfigError, match=r"missing key 'environment\.defects\.0\.bump\.height_m'"):
        scenario_from_toml(text, "b.toml")
    text = MINIMAL + '\n[[environment.defects]]\nkind = "bump"\nat_m = 20.0\nheight_m = 0.01\n'
    with pytest.raises(ConfigError, match="beyond the network"):
        scenario_from_toml(text, "b.toml")


def test_segment_requirements():
    text = MINIMAL.replace('kind = "straight"\nlength_m = 10.0', 'kind = "elbow"')
    with pytest.raises(ConfigError, match="an elbow segment needs angle_deg"):
        scenario_from_toml(text, "e.toml")


def test_fog_needs_one_interval_kind():
    text = MINIMAL + "\n[[environment.fog]]\nt_start_s = 1.0\nt_end_s = 2.0\nstart_m = 1.0\nend_m = 2.0\n"
    with pytest.raises(ConfigError, match="give either t_start_s and t_end_s, or start_m and end_m"):
        scenario_from_toml(text, "f.toml")


def test_robot_section_is_validated_by_the_robot_schema():
    text = MINIMAL + "\n[robot.imu]\nrate_hz = 5.0\n"  # below the 10-Hz floor
    with pytest.raises(ConfigError, match=r"r\.toml \[robot\]"):
        scenario_from_toml(text, "r.toml")
    sc = scenario_from_toml(MINIMAL + "\n[[robot.encoders]]\nwheel_radius_m = 0.05\n", "r.toml")
    assert sc.robot.encoders[0].wheel_radius_m == 0.05
    assert sc.robot.encoders[0].protocol == "cia406"  # merged over the default encoder


def test_unknown_scenario_name_lists_the_shipped_ones(tmp_path):
    with pytest.raises(ConfigError, match="unknown scenario 'nope': expected a TOML path or one of duct-90"):
        load_scenario("nope")
    with pytest.raises(ConfigError, match="scenario file not found"):
        load_scenario(tmp_path / "missing.toml")
    p = tmp_path / "mine.toml"
    p.write_text(MINIMAL)
    assert load_scenario(p).name == "t"


def test_base_scenario_merges_tables_replaces_lists_and_rebuilds_from_the_log_text(tmp_path):
    p = tmp_path / "v.toml"
    p.write_text('base = "elbows-12in"\nname = "v"\n[mission]\nstops = [{ at_m = 50.0, duration_s = 3.0 }]\n'
                 '[robot.imu]\nrate_hz = 30.0\nresolution_bits = 10\n[crawler]\nvibration_hz = 9.0\n')
    sc = load_scenario(p)
    base = load_scenario("elbows-12in")
    assert sc.name == "v" and sc.environment == base.environment
    assert [s.at_m for s in sc.mission.stops] == [50.0]  # a list is replaced, not merged
    assert sc.mission.cruise_speed_m_s == base.mission.cruise_speed_m_s  # a table merges key by key
    assert sc.robot.imu.rate_hz == 30.0 and sc.robot.imu.resolution_bits == 10 and sc.crawler.vibration_hz == 9.0
    again = scenario_from_toml(sc.source_toml, "log /sim/scenario")  # needs no base file any more
    assert (again.environment, again.mission, again.robot, again.crawler) == (sc.environment, sc.mission, sc.robot,
                                                                              sc.crawler)
    p.write_text('base = "no-such-scenario"\nname = "v"\n')
    with pytest.raises(ConfigError, match="v.toml: base unknown scenario 'no-such-scenario'"):
        load_scenario(p)


def test_robot_base_loads_a_shipped_robot_under_the_scenario_robot_table():
    text = 'robot_base = "wheeled-robot"\n' + MINIMAL + "\n[robot.imu]\nrate_hz = 100.0\n"
    sc = scenario_from_toml(text, "r.toml")
    assert sc.robot.name == "wheeled-robot" and sc.robot.encoders == []
    assert sc.robot.imu.rate_hz == 100.0 and sc.robot.imu.resolution_bits == 12  # [robot] wins over the base
    with pytest.raises(ConfigError, match="robot_base 'nope' is neither a shipped robot"):
        scenario_from_toml('robot_base = "nope"\n' + MINIMAL, "r.toml")
