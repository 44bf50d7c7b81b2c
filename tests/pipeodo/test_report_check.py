"""``pipeodo check`` end to end on short simulated logs (gas-main-500ft around its dislocated joint)."""

import csv
import json
import re
from pathlib import Path

import numpy as np
import pytest

from pipeodo.services.sim.scenario import SCENARIO_DIR

SCENARIOS = SCENARIO_DIR


def _scenario(
    tmp: Path, start_m: float, distance_m: float, fog: tuple[float, float] | None = None, name: str = "gas-main-500ft"
) -> Path:
    text = (SCENARIOS / f"{name}.toml").read_text()
    text = re.sub(r"(?m)^start_chainage_m = .*$", f"start_chainage_m = {start_m}", text)
    text = re.sub(r"(?m)^distance_m = .*$", f"distance_m = {distance_m}", text)
    text = re.sub(r"(?m)^stops = .*$", "stops = []", text)
    if fog is not None:  # move the scenario's fog (full fog: contrast loss 0.7, blur 4 px) to a short stretch
        text = re.sub(r"(?m)^start_m = 60.0$", f"start_m = {fog[0]}", text)
        text = re.sub(r"(?m)^end_m = 72.0$", f"end_m = {fog[1]}", text)
        text = re.sub(r"(?m)^ramp_m = 1.0$", "ramp_m = 0.05", text)
    p = tmp / f"{name}.toml"
    p.write_text(text)
    return p


FOG = (103.0, 103.3)  # camera chainage of the moved fog: after the joint, so the joint's rings are clear


@pytest.fixture(scope="module")
def joint_log(tmp_path_factory):
    from pipeodo.services.sim.simulate import simulate

    tmp = tmp_path_factory.mktemp("check")
    log = tmp / "joint"
    # the crawler rests, then drives from 101.8 m: the rings (0.25 m ahead) cross the joint at 102.41 m,
    # then the camera goes through a fogged stretch and out of it
    simulate(_scenario(tmp, 101.8, 1.9, FOG), log, duration_s=12.5, sensors="imu,can,camera,gps", progress=False)
    return tmp, log


@pytest.fixture(scope="module")
def joint_report(joint_log):
    from pipeodo.app.check.engine import run_check
    from pipeodo.app.check.options import CheckOptions

    tmp, log = joint_log
    result = run_check(
        log, tmp / "report", CheckOptions(ground_truth=True, start_chainage_m=101.8)
    )  # fast path: stride 4 + refinement
    return tmp / "report", result


def test_check_finds_the_dislocation_and_the_diameter(joint_report):
    out, _ = joint_report
    s = json.loads((out / "summary.json").read_text())
    assert abs(s["diameter_mm"] - 304.8) < 1.0  # median over the run: mostly the nominal section
    assert s["nominal_diameter_mm"] == pytest.approx(304.8)
    dis = [d for d in s["defects"] if d["kind"] == "dislocation"]
    assert len(dis) == 1
    assert abs(dis[0]["chainage_m"] - 102.41) < 0.3
    assert abs(dis[0]["diameter_step_mm"] - 18.0) < 2.0
    assert abs(dis[0]["chainage_ft"] - 336.0) < 1.0
    assert {d["kind"] for d in s["defects"]} <= {"dislocation", "bump"}
    # coarse-to-fine: the 19 mm bump 8 cm long is sized on the full-rate rings around it
    bump = [d for d in s["defects"] if d["kind"] == "bump"]
    assert len(bump) == 1 and abs(bump[0]["size_mm"] - 19.0) < 3.0 and abs(bump[0]["chainage_m"] - 102.47) < 0.05
    assert s["ring_passes"]["stride"] == 4 and s["ring_passes"]["refined_rings"] > 0
    assert s["sensors"]["imu"]["verdict"] == "ok" and s["sensors"]["lidar"]["verdict"] == "missing"
    assert s["elbows"] == []


def test_check_writes_every_output_and_says_why_no_georef(joint_report):
    from mapping.ring_map import read_ply

    out, result = joint_report
    html = (out / "report.html").read_text()
    assert "Missing in this log: lidar" in html and "DIAMETER MISMATCH" not in html
    assert html.count("data:image/png;base64,") == 3
    for png in ("path.png", "diameter.png", "oor_map.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    ply = read_ply(out / "ring_map.ply")
    assert ply.shape[0] > 1000
    # the map is a tube of the pipe's radius around its (straight) axis: the first principal direction
    xyz = np.stack([ply["x"], ply["y"], ply["z"]], 1).astype(float)
    c = xyz.mean(axis=0)
    axis = np.linalg.svd(xyz - c, full_matrices=False)[2][0]
    v = xyz - c
    r = np.linalg.norm(v - (v @ axis)[:, None] * axis, axis=1)
    before, after = ply["chainage"] < 102.35, ply["chainage"] > 102.5  # the joint: +18 mm in diameter
    assert abs(np.median(r[before]) - 0.1524) < 0.003
    assert abs(np.median(r[after]) - 0.1614) < 0.003
    # the map is registered on the pipe axis by default; with the true trajectory that moves the
    # rings by a fraction of a millimetre (the joint's step is kept: the radii above)
    anchor = result.ring_map_anchor.anchor
    assert anchor["rings_moved"] > 0 and anchor["max_correction_mm"] < 1.0
    dev = ply["deviation_mm"]
    assert np.isfinite(dev).all()
    assert abs(np.median(dev[before])) < 1.5 and abs(np.median(dev[after]) - 9.0) < 1.5
    with open(out / "frames.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == result.diameter.measured.rings and rows[0]["latitude"] == ""
    # one GPS fix (entry) in 8.5 s: the heading needs the second marker
    assert any("second marker" in n for n in result.notes)
    assert not (out / "run.geojson").exists()


def test_check_cli_without_camera_says_what_is_missing(joint_log, tmp_path):
    from typer.testing import CliRunner

    from pipeodo.app.cli import app
    from pipeodo.services.sim.simulate import simulate

    log = tmp_path / "imu_only"
    simulate(_scenario(tmp_path, 50.0, 1.0), log, duration_s=2.0, sensors="imu,can", progress=False)
    res = CliRunner().invoke(app, ["check", str(log), "-o", str(tmp_path / "rep"), "--ground-truth", "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "MISSING" in res.output and "camera" in res.output
    s = json.loads((tmp_path / "rep" / "summary.json").read_text())
    assert set(s["missing"]) == {"camera", "lidar", "gps"}
    assert s["diameter_mm"] is None and s["defects"] is None
    html = (tmp_path / "rep" / "report.html").read_text()
    assert "Missing in this log: camera, lidar, gps" in html and "No diameter measured" in html


def test_check_reports_the_fogged_stretch_with_chainage(joint_report):
    out, _ = joint_report
    s = json.loads((out / "summary.json").read_text())
    cam = s["sensors"]["camera"]
    assert cam["verdict"] == "degraded"
    fog = [iv for iv in s["intervals"] if iv["cause"].startswith("fogged")]
    assert len(fog) == 1 and fog == cam["fogged_intervals"]
    iv = fog[0]
    assert iv["start_s"] < iv["end_s"] < s["duration_s"]  # it entered and left the fog
    # body chainage: the camera sees the fog from a little behind it to a little past it
    assert FOG[0] - 0.5 < iv["start_chainage_m"] < FOG[0] + 0.1 and FOG[1] - 0.3 < iv["end_chainage_m"] < FOG[1] + 0.3
    assert any("fogged" in n for n in cam["notes"])
    assert "Health intervals" in (out / "report.html").read_text()
    enc = s["sensors"]["encoders"]
    wheel = enc["decoders"]["wheel"]
    assert wheel["missing"] < 0.05 * wheel["decoded"] and enc["verdict"] == "ok"  # 1 % dropped frames is normal
    assert s["sensors"]["imu"]["saturated_samples"] == 0


def test_check_flags_the_stormwater_diameter_mismatch(tmp_path):
    from pipeodo.app.check.engine import run_check
    from pipeodo.app.check.options import CheckOptions
    from pipeodo.services.sim.simulate import simulate

    log = tmp_path / "storm"
    simulate(
        _scenario(tmp_path, 0.6, 0.5, name="stormwater-18in"),
        log,
        duration_s=4.0,
        sensors="imu,can,camera",
        progress=False,
    )
    r = run_check(log, tmp_path / "rep", CheckOptions(ground_truth=True))
    assert abs(r.diameter.measured.median_mm - 457.2) < 2.0 and r.diameter.nominal_mm == pytest.approx(609.6)
    assert r.diameter.mismatch is True
    s = json.loads((tmp_path / "rep" / "summary.json").read_text())
    assert s["diameter_mismatch"] is True and s["diameter_mm"] == pytest.approx(r.diameter.measured.median_mm)
    assert "DIAMETER MISMATCH" in (tmp_path / "rep" / "report.html").read_text()
