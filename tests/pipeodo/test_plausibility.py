"""The verdict on an estimated path (pipeodo.app.plausibility) and what a run says it fused.

Pure cases of :func:`assess` with numbers from the issue (a 5 km path for a 360 m drive), the
distance helpers against exact integrals, then simulated runs: a good IMU + CAN run is ok, the
same log IMU-only is "attitude only; position unbounded", an encoder scale wrong by 5x is
implausible, and summary.json's ``fusion`` lists only models that had accepted updates."""

import math

import numpy as np
import pytest

from pipeodo.app.plausibility import (
    DEGRADED,
    IMPLAUSIBLE,
    OK,
    PlausibilityInputs,
    SpeedSensorDistances,
    TwistDistance,
    assess,
    peak_speed,
)
from pipeodo.core.types import EncoderReading


def _codes(v):
    return [r.code for r in v.reasons]


def test_a_path_that_agrees_with_the_encoder_is_ok_and_trusted():
    v = assess(PlausibilityInputs(90.0, 17.2, 1.0, {"encoder": 17.1}, fused={"encoder:wheel": 4400, "zupt": 40},
                                  nis={"encoder:wheel": {"mean": 0.03, "dim": 1}}, position_sigma_m=0.3,
                                  peak_speed_m_s=0.21))
    assert v.status == OK and v.reasons == [] and v.position == "bounded" and v.geometry_trusted
    d = v.to_dict()
    assert d["status"] == "ok" and d["measures"]["speed_models_fused"] == ["encoder"]
    assert d["measures"]["max_plausible_path_m"] == pytest.approx(91.0)
    assert v.warning() is None


def test_five_km_for_a_360_m_drive_is_implausible():
    # the wheeled robot: ~360 m driven in ~30 min at most 2 m/s; the estimate said 5 km
    v = assess(PlausibilityInputs(1800.0, 5000.0, 2.0, {"wheel_odometry": 360.0}, fused={"wheel_odometry": 18000},
                                  position_sigma_m=2.0))
    assert v.status == IMPLAUSIBLE and not v.geometry_trusted
    assert {"faster_than_robot", "distance_mismatch", "covariance_overconfident"} <= set(_codes(v))
    assert v.warning().startswith("WARNING: estimate IMPLAUSIBLE: path 5000.0 m in 1800 s")
    # within the robot's speed but 3x the wheel odometry: still implausible (distance)
    v = assess(PlausibilityInputs(1800.0, 1100.0, 2.0, {"wheel_odometry": 360.0}, fused={"wheel_odometry": 1}))
    assert v.status == IMPLAUSIBLE and _codes(v) == ["distance_mismatch"]
    # and 1/3 of it
    v = assess(PlausibilityInputs(1800.0, 110.0, 2.0, {"wheel_odometry": 360.0}, fused={"wheel_odometry": 1}))
    assert v.status == IMPLAUSIBLE and _codes(v) == ["distance_mismatch"]


def test_distance_bands():
    def status(L):
        return assess(PlausibilityInputs(600.0, L, 1.0, {"encoder": 100.0}, fused={"encoder:tether": 1})).status

    # degraded beyond 20 % + 1 m, implausible beyond 2x (+- 1 m)
    assert status(120.9) == OK and status(79.1) == OK
    assert status(121.1) == DEGRADED and status(78.9) == DEGRADED
    assert status(200.9) == DEGRADED and status(49.1) == DEGRADED
    assert status(201.1) == IMPLAUSIBLE and status(48.9) == IMPLAUSIBLE


def test_imu_only_is_attitude_only_with_the_position_unbounded():
    # ZUPT and the non-holonomic constraint ran, but nothing measured speed or displacement
    v = assess(PlausibilityInputs(30.0, 3.0, 1.0, {}, fused={"zupt": 10, "nonholonomic": 100, "encoder:wheel": 0}))
    assert v.position == "unbounded" and v.status == DEGRADED and _codes(v) == ["attitude_only"]
    assert not v.geometry_trusted
    assert "attitude only; position unbounded" in v.warning()


def test_nonfinite_path_speed_peak_nis_and_covariance():
    v = assess(PlausibilityInputs(30.0, math.nan, 1.0, {}, fused={"encoder:wheel": 5}))
    assert v.status == IMPLAUSIBLE and _codes(v) == ["nonfinite_path"]
    v = assess(PlausibilityInputs(100.0, 20.0, 0.5, {}, fused={"wheel_odometry": 5}, peak_speed_m_s=0.8))
    assert v.status == DEGRADED and _codes(v) == ["peak_speed"]
    v = assess(PlausibilityInputs(100.0, 20.0, 0.5, {}, fused={"wheel_odometry": 5}, peak_speed_m_s=0.7))
    assert v.status == OK
    v = assess(PlausibilityInputs(100.0, 20.0, 0.5, {}, fused={"wheel_odometry": 5},
                                  nis={"wheel_odometry": {"mean": 9.5, "dim": 3}, "zupt": {"mean": 50.0, "dim": 3}}))
    assert v.status == DEGRADED and _codes(v) == ["speed_sensor_inconsistent"]
    # 30 % off the encoder while the filter claims 5 cm: overconfident; with 3 m it is not
    base = dict(duration_s=100.0, path_length_m=26.0, max_speed_m_s=1.0, speed_distance_m={"encoder": 20.0},
                fused={"encoder:wheel": 5})
    assert "covariance_overconfident" in _codes(assess(PlausibilityInputs(**base, position_sigma_m=0.05)))
    assert "covariance_overconfident" not in _codes(assess(PlausibilityInputs(**base, position_sigma_m=3.0)))


def test_peak_speed_over_five_seconds():
    t = np.arange(0.0, 60.0, 0.1)
    v = np.where((t >= 20.0) & (t < 30.0), 1.0, 0.2)
    d = np.r_[0.0, np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))]
    assert peak_speed(t, d) == pytest.approx(1.0, abs=0.02)
    assert peak_speed(t[:30], d[:30]) is None  # shorter than the window


def test_twist_distance_integrates_the_speed_and_does_not_bridge_gaps():
    td = TwistDistance()
    for k in range(101):  # 10 s at 10 Hz, 0.3 m/s forward, 0.4 m/s sideways: |v| = 0.5 m/s
        td.push(int(k * 1e8), (0.3, 0.4, 0.0))
    assert td.result() == pytest.approx(5.0)
    td.push(int(20e9), (0.5, 0.0, 0.0))  # a 10-s gap: not bridged
    td.push(int(20.1e9), (0.5, 0.0, 0.0))
    td.push(int(20.2e9), (math.nan, 0.0, 0.0))  # ignored
    assert td.result() == pytest.approx(5.05)
    assert TwistDistance().result() is None


def test_encoder_path_counts_a_reversal():
    from pipeodo.core.config import EncoderConfig

    sd = SpeedSensorDistances([EncoderConfig(name="wheel")])
    for d in (0.0, 1.0, 0.5):
        sd.on_reading(EncoderReading(0, 0, source="wheel"), d)
    assert sd.distances() == {"encoder": pytest.approx(1.5)}


# ---------------------------------------------------------------- simulated runs


@pytest.fixture(scope="module")
def crawler_log(tmp_path_factory):
    from pipeodo.services.sim.scenario import SCENARIO_DIR
    from pipeodo.services.sim.simulate import simulate

    tmp = tmp_path_factory.mktemp("plaus")
    log = tmp / "log"
    simulate(SCENARIO_DIR / "elbows-12in.toml", log, duration_s=25.0, sensors="imu,can", progress=False, seed=2)
    return tmp, log


def _robot(log, *overrides):
    from pipeodo.core.config import apply_overrides
    from pipeodo.services.io import open_log

    with open_log(log) as lg:
        # a crawler that cannot go faster than 0.5 m/s (the scenario cruises at 0.2 m/s)
        return apply_overrides(lg.robot, ["crawler.max_speed_m_s=0.5", *overrides])


def test_good_run_is_ok_and_says_what_it_fused(crawler_log):
    from pipeodo.app.pipeline import run_log

    tmp, log = crawler_log
    s = run_log(log, tmp / "good", robot=_robot(log), progress=False, write_bag=False)
    pl, fu = s["plausibility"], s["fusion"]
    assert pl["status"] == "ok", pl
    assert pl["measures"]["speed_distance_m"]["encoder"] == pytest.approx(s["path_length_m"], rel=0.1)
    assert fu["speed_sensors"] == {"in_log": ["encoder"], "fused": ["encoder"]}
    # fused: only models with accepted updates, each with a count in "fused"
    assert fu["fused"][0] == "imu" and all(s["fused"][m] > 0 for m in fu["fused"][1:])
    assert "encoder:wheel" in fu["fused"]
    # a log without the twist topic: wheel odometry is not planned at all (as a camera without images)
    assert "wheel_odometry" not in fu["configured"] and "wheel_odometry" not in fu["not_fused"]
    assert set(fu["configured"]) >= {"encoder", "zupt", "nonholonomic", "straight_pipe"}


def test_imu_only_run_is_flagged_attitude_only(crawler_log):
    from pipeodo.app.pipeline import run_log

    tmp, log = crawler_log
    s = run_log(log, tmp / "imu", robot=_robot(log), sensors="imu", progress=False, write_bag=False)
    pl = s["plausibility"]
    assert pl["position"] == "unbounded" and not pl["geometry_trusted"] and pl["status"] in ("degraded", "implausible")
    assert "attitude_only" in [r["code"] for r in pl["reasons"]]
    assert not [m for m in s["fusion"]["fused"] if m.startswith("encoder")]
    assert s["fusion"]["speed_sensors"] == {"in_log": ["encoder"], "fused": []}


def test_encoder_scale_wrong_by_five_is_implausible(crawler_log, capsys):
    from typer.testing import CliRunner

    from pipeodo.app.cli import app

    tmp, log = crawler_log
    r = CliRunner().invoke(app, ["run", str(log), "-o", str(tmp / "x5"), "-q", "--set", "crawler.max_speed_m_s=0.5",
                                 "--set", "encoders.0.wheel_radius_m=0.15"])
    assert r.exit_code == 0, r.output  # the exit status stays 0 (issue #14 adds --strict)
    import json

    s = json.loads((tmp / "x5" / "summary.json").read_text())
    pl = s["plausibility"]
    assert pl["status"] == "implausible" and not pl["geometry_trusted"], pl
    assert "faster_than_robot" in [x["code"] for x in pl["reasons"]]
    assert pl["measures"]["path_length_m"] > 3.0 * 0.2 * 25.0
    assert "WARNING: estimate IMPLAUSIBLE" in r.output.splitlines()[-1]


def test_report_shows_the_verdict_and_no_chainage_from_an_untrusted_path(tmp_path):
    from pipeodo.app.check.result import _defect_dict
    from pipeodo.services.report.html import render_report
    from mapping.profile_types import Defect

    v = assess(PlausibilityInputs(30.0, 3.0, 1.0, {}, fused={"zupt": 10})).to_dict()
    d = _defect_dict(Defect("bump", 12.5, 4.0, 0.9), v)
    assert d["chainage_m"] is None and d["chainage_ft"] is None and d["size_mm"] == 4.0 and d["chainage_suppressed"]
    assert _defect_dict(Defect("bump", 12.5, 4.0, 0.9), None)["chainage_m"] == 12.5
    page = render_report({"log": "x", "plausibility": v, "elbows": None, "defects": [d], "nominal_diameter_mm": 304.8},
                         {}, tmp_path / "r.html").read_text()
    assert "TRAJECTORY DEGRADED" in page and "attitude only; position unbounded" in page
    assert "Elbows not reported: the trajectory is not trusted" in page
    ok = assess(PlausibilityInputs(30.0, 3.0, 1.0, {"encoder": 3.0}, fused={"encoder:wheel": 10})).to_dict()
    page = render_report({"log": "x", "plausibility": ok, "elbows": [], "defects": []}, {}, tmp_path / "o.html")
    assert "TRAJECTORY" not in page.read_text() and "position bounded" in page.read_text()
