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
    from pipeodo.app.check.engine import run_check
    from pipeodo.app.check.options import ESTIMATOR_SENSORS, CheckOptions
    from pipeodo.app.check.result import summary_dict
    from pipeodo.app.commands import check as check_cmd
    from pipeodo.services.io import reader

    tmp, log = short_log
    opened = []
    real = reader.open_log

    def counting(path, robot=None):
        opened.append(Path(path))
        return real(path, robot)

    monkeypatch.setattr(reader, "open_log", counting)
    r = run_check(log, tmp / "rep")
    assert opened == [log]
    assert ESTIMATOR_SENSORS == "imu,can" and CheckOptions().sensors == ESTIMATOR_SENSORS == check_cmd.ESTIMATOR_SENSORS
    assert r.trajectory_source == "ES-UKF estimate"
    assert "encoder" in r.estimator_sensors and "imu" in r.estimator_sensors
    assert not {"visual_velocity", "cylinder_axis", "icp"} & set(r.estimator_sensors)
    est = json.loads((tmp / "rep" / "estimate" / "summary.json").read_text())
    assert est["frontends"] is None and est["counts"]["imu"] > 1000
    # the rings still come from the camera in the check's own pass, placed on the estimate
    assert r.ring_passes.coarse_rings > 10 and abs(r.diameter.measured.median_mm - 304.8) < 3.0
    assert r.distance.estimate_m == pytest.approx(r.distance.encoder_m, abs=0.1)
    s = summary_dict(r)
    assert s == json.loads((tmp / "rep" / "summary.json").read_text())
    from rich.console import Console

    con = Console(record=True, width=200)
    check_cmd.print_summary(con, s)
    fused = "trajectory: ES-UKF estimate fusing encoder, gravity, imu, nonholonomic, straight_pipe, zupt"
    assert fused in con.export_text()


def test_sensors_option_reaches_the_estimator(short_log):
    from pipeodo.app.check.engine import run_check
    from pipeodo.app.check.options import CheckOptions

    tmp, log = short_log
    r = run_check(log, tmp / "rep_vv", CheckOptions(sensors="imu,can,camera"))
    assert "visual_velocity" in r.estimator_sensors
    est = json.loads((tmp / "rep_vv" / "estimate" / "summary.json").read_text())
    assert est["frontends"] is not None and est["frontends"]["processed"]["visual"] > 0
