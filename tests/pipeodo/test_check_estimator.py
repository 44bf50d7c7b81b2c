"""``pipeodo check`` with the ES-UKF trajectory: IMU + CAN by default, ``sensors`` otherwise; one open of the log."""

import json
import re
from pathlib import Path

import pytest

from pipeodo.services.sim.scenario import SCENARIO_DIR

SCENARIOS = SCENARIO_DIR


@pytest.fixture(scope="module")
def short_log(tmp_path_factory):
    from pipeodo.services.sim.simulate import simulate

    tmp = tmp_path_factory.mktemp("check_est")
    text = (SCENARIOS / "gas-main-500ft.toml").read_text()
    text = re.sub(r"(?m)^start_chainage_m = .*$", "start_chainage_m = 30.0", text)
    text = re.sub(r"(?m)^distance_m = .*$", "distance_m = 0.6", text)
    text = re.sub(r"(?m)^stops = .*$", "stops = []", text)
    sc = tmp / "sc.toml"
    sc.write_text(text)
    log = tmp / "log"
    simulate(sc, log, duration_s=6.0, sensors="imu,can,camera", progress=False)
    return tmp, log


def test_default_estimator_fuses_imu_and_can_and_the_log_is_opened_once(short_log, monkeypatch):
    import pipeodo.services.io.reader as reader
    from pipeodo.app.commands.check import ESTIMATOR_SENSORS, run_check

    tmp, log = short_log
    opened = []
    real = reader.open_log

    def counting(path, robot=None):
        opened.append(Path(path))
        return real(path, robot)

    monkeypatch.setattr(reader, "open_log", counting)
    s = run_check(log, tmp / "rep", progress=False)
    assert opened == [log]
    assert ESTIMATOR_SENSORS == "imu,can"
    assert s["trajectory_source"] == "ES-UKF estimate"
    assert "encoder" in s["estimator_sensors"] and "imu" in s["estimator_sensors"]
    assert not {"visual_velocity", "cylinder_axis", "icp"} & set(s["estimator_sensors"])
    est = json.loads((tmp / "rep" / "estimate" / "summary.json").read_text())
    assert est["frontends"] is None and est["counts"]["imu"] > 1000
    # the rings still come from the camera in the check's own pass, placed on the estimate
    assert s["ring_passes"]["coarse_rings"] > 10 and abs(s["diameter_mm"] - 304.8) < 3.0
    assert s["distance"]["estimate_m"] == pytest.approx(s["distance"]["encoder_m"], abs=0.1)
    from rich.console import Console

    from pipeodo.app.commands.check import _print_summary

    con = Console(record=True, width=200)
    _print_summary(con, s)
    assert "trajectory: ES-UKF estimate fusing encoder, imu, nonholonomic, straight_pipe, zupt" in con.export_text()


def test_sensors_option_reaches_the_estimator(short_log):
    from pipeodo.app.commands.check import run_check

    tmp, log = short_log
    s = run_check(log, tmp / "rep_vv", progress=False, sensors="imu,can,camera")
    assert "visual_velocity" in s["estimator_sensors"]
    est = json.loads((tmp / "rep_vv" / "estimate" / "summary.json").read_text())
    assert est["frontends"] is not None and est["frontends"]["processed"]["visual"] > 0
