"""The check's result object and its summary.json form (keys and their order as before the check became a library)."""

import json

import pytest

from mapping.profile_types import Defect, Elbow
from pipeodo.app.check.result import (
    BendBridge,
    CheckResult,
    Diameter,
    DiameterMeasurement,
    Distance,
    HealthInterval,
    MapAnchor,
    Outputs,
    RingPasses,
    SensorVerdict,
    summary_dict,
)
from pipeodo.app.check.thresholds import confirmed_dislocation, diameter_step_floor_mm, lateral_only
from pipeodo.core.jsonio import json_default


def _result(**kw):
    fog = HealthInterval("camera", 1.0, 2.0, "fogged (sharpness)", 10.0, 10.2)
    r = CheckResult(
        log="runs/x",
        duration_s=60.0,
        sensors={
            "imu": SensorVerdict("ok", [], count=12000, timed=True, rate_hz=200.0, expected_hz=200.0),
            "camera": SensorVerdict(
                "degraded", ["fogged"], count=900, timed=True, rate_hz=30.0, expected_hz=30.0, fogged_intervals=[fog]
            ),
            "gps": SensorVerdict("missing", ["no /gps/fix in the log"]),
        },
        missing=["gps"],
        trajectory_source="ES-UKF estimate",
        estimator_sensors=["encoder", "imu"],
        distance=Distance(11.0, 11.1),
        diameter=Diameter(304.8, 25.4, DiameterMeasurement(305.0, 1.2, 3.4, 200)),
        elbows=[Elbow(20.7, 90.0, 1.0, 20.4, 21.0)],
        defects=[Defect("bump", 12.0, 19.0, 0.9)],
        not_assessed=[],
        georef=None,
        intervals=[fog, HealthInterval("encoder", 3.0, 4.0, "stuck")],
        notes=["a note"],
        outputs=Outputs(ply="r/ring_map.ply", csv="r/frames.csv", report="r/report.html", summary="r/summary.json"),
        ring_passes=RingPasses(100, 20, 4, 900, [(1.0, 1.5)]),
        ring_map_anchor=MapAnchor({"pieces": 2, "rings_moved": 90}, [BendBridge(20.7, [1.0, 2.0, 3.0], 1.2)]),
        cpu_s={"sensor_health": 0.1},
    )
    for k, v in kw.items():
        setattr(r, k, v)
    return r


def test_summary_has_the_keys_of_summary_json_in_order():
    s = summary_dict(_result())
    assert list(s) == [
        "nominal_diameter_mm",
        "diameter_tolerance_mm",
        "diameter_mm",
        "elbows",
        "defects",
        "georef",
        "outputs",
        "ovality_pct",
        "oor_max_pct",
        "rings",
        "diameter_mismatch",
        "measured_diameter_in",
        "nominal_diameter_in",
        "log",
        "duration_s",
        "sensors",
        "missing",
        "trajectory_source",
        "estimator_sensors",
        "distance",
        "intervals",
        "notes",
        "cpu_s",
        "ring_map_anchor",
        "ring_passes",
    ]
    assert list(s["outputs"]) == ["ply", "csv", "report", "summary"]  # not written: left out
    assert s["diameter_mismatch"] is False and s["nominal_diameter_in"] == pytest.approx(12.0)
    assert s["sensors"]["gps"] == {"verdict": "missing", "notes": ["no /gps/fix in the log"]}
    assert s["sensors"]["camera"]["fogged_intervals"] == [s["intervals"][0]]
    assert "start_chainage_m" not in s["intervals"][1]
    assert s["ring_map_anchor"] == {
        "pieces": 2,
        "rings_moved": 90,
        "bends_bridged": [{"elbow_chainage_m": 20.7, "jump_mm": [1.0, 2.0, 3.0], "distance_m": 1.2}],
    }
    assert s["elbows"][0]["chainage_ft"] == pytest.approx(20.7 / 0.3048)
    json.dumps(s, default=json_default)  # serialisable as is


def test_without_rings_the_diameter_keys_are_the_nominal_ones_only():
    r = _result(diameter=Diameter(304.8, 25.4), defects=None, not_assessed=[Defect("dent", 10.1, 5.0, 0.8)])
    s = summary_dict(r)
    assert s["diameter_mm"] is None and s["defects"] is None and "rings" not in s and "diameter_mismatch" not in s
    assert r.diameter.mismatch is None
    assert list(s)[6:8] == ["outputs", "not_assessed"] and s["not_assessed"][0]["kind"] == "dent"


def test_a_dislocation_is_confirmed_by_a_diameter_step_of_half_a_percent():
    D = 0.3048
    assert diameter_step_floor_mm(D) == pytest.approx(1.524)
    step, lateral = (
        Defect("dislocation", 1.0, 18.0, 1.0, diameter_step_mm=-18.0),
        Defect("dislocation", 2.0, 4.0, 1.0, diameter_step_mm=0.5),
    )
    assert confirmed_dislocation(step, D) and not lateral_only(step, D)
    assert lateral_only(lateral, D) and not confirmed_dislocation(lateral, D)
    bump = Defect("bump", 3.0, 19.0, 1.0)
    assert not lateral_only(bump, D) and not confirmed_dislocation(bump, D)
