"""``pipeodo check`` end to end on short simulated logs (gas-main-500ft around its dislocated joint)."""

import csv
import json
import re
from pathlib import Path

import numpy as np
import pytest

SCENARIOS = Path(__file__).resolve().parents[2] / "pipeodo" / "sim" / "scenarios"


def _scenario(tmp: Path, start_m: float, distance_m: float) -> Path:
    text = (SCENARIOS / "gas-main-500ft.toml").read_text()
    text = re.sub(r"(?m)^start_chainage_m = .*$", f"start_chainage_m = {start_m}", text)
    text = re.sub(r"(?m)^distance_m = .*$", f"distance_m = {distance_m}", text)
    text = re.sub(r"(?m)^stops = .*$", "stops = []", text)
    p = tmp / "scenario.toml"
    p.write_text(text)
    return p


@pytest.fixture(scope="module")
def joint_log(tmp_path_factory):
    from pipeodo.sim.simulate import simulate

    tmp = tmp_path_factory.mktemp("check")
    log = tmp / "joint"
    # the crawler rests, then drives from 101.8 m: the rings (0.25 m ahead) cross the joint at 102.41 m
    simulate(_scenario(tmp, 101.8, 1.2), log, duration_s=8.5, sensors="imu,can,camera,gps", progress=False)
    return tmp, log


@pytest.fixture(scope="module")
def joint_report(joint_log):
    from pipeodo.commands.check import run_check

    tmp, log = joint_log
    summary = run_check(log, tmp / "report", ground_truth=True, start_chainage_m=101.8, ring_stride=1, progress=False)
    return tmp / "report", summary


def test_check_finds_the_dislocation_and_the_diameter(joint_report):
    out, summary = joint_report
    s = json.loads((out / "summary.json").read_text())
    assert abs(s["diameter_mm"] - 304.8) < 1.0  # median over the run: mostly the nominal section
    assert s["nominal_diameter_mm"] == pytest.approx(304.8)
    dis = [d for d in s["defects"] if d["kind"] == "dislocation"]
    assert len(dis) == 1
    assert abs(dis[0]["chainage_m"] - 102.41) < 0.3
    assert abs(dis[0]["diameter_step_mm"] - 18.0) < 2.0
    assert abs(dis[0]["chainage_ft"] - 336.0) < 1.0
    assert {d["kind"] for d in s["defects"]} <= {"dislocation", "bump"}
    assert s["sensors"]["imu"]["verdict"] == "ok" and s["sensors"]["lidar"]["verdict"] == "missing"
    assert s["elbows"] == []


def test_check_writes_every_output_and_says_why_no_georef(joint_report):
    from mapping.ring_map import read_ply

    out, summary = joint_report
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
    dev = ply["deviation_mm"]
    assert np.isfinite(dev).all()
    assert abs(np.median(dev[before])) < 1.5 and abs(np.median(dev[after]) - 9.0) < 1.5
    rows = list(csv.DictReader(open(out / "frames.csv")))
    assert len(rows) == summary["rings"] and rows[0]["latitude"] == ""
    # one GPS fix (entry) in 8.5 s: the heading needs the second marker
    assert any("second marker" in n for n in summary["notes"])
    assert not (out / "run.geojson").exists()


def test_check_cli_without_camera_says_what_is_missing(joint_log, tmp_path):
    from typer.testing import CliRunner

    from pipeodo.cli import app
    from pipeodo.sim.simulate import simulate

    tmp, _ = joint_log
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
