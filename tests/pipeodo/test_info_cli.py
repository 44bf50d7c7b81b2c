"""`pipeodo info LOG`: the table a user sees, gaps and time jumps flagged."""

from __future__ import annotations

import re

import numpy as np

from pipeodo.core import types as pt
from pipeodo.services.io import LogWriter


def run_info(path, *args) -> str:
    from typer.testing import CliRunner

    from pipeodo.app.cli import app

    res = CliRunner().invoke(app, ["info", str(path), *args])
    assert res.exit_code == 0, res.output
    return res.output


def _row(out: str, topic: str) -> list[str]:
    line = next(l for l in out.splitlines() if f" {topic} " in l)
    return [c.strip() for c in re.split(r"[│┃]", line)[1:-1]]


def test_info_lists_topics_counts_rates(small_log):
    path, written = small_log
    out = run_info(path)
    row = _row(out, "/imu/data")
    assert row[:4] == ["/imu/data", "sensor_msgs/msg/Imu", "imu", "400"]
    assert row[4] == "200.00" and row[5] == "1.995" and row[6] == "0.005" and row[7] == "0" and row[8] == "0"
    assert _row(out, "/lidar/points")[3:5] == ["20", "10.00"]
    assert _row(out, "/can/rx")[1] == "can_msgs/msg/Frame"
    assert "robot: reference-crawler-12in" in out
    assert re.search(r"duration: 1\.995 s, \d+ messages, 11 topics", out)


def test_info_flags_gaps_and_backward_stamps(tmp_path, robot):
    from rosbags.rosbag2 import StoragePlugin, Writer

    from pipeodo.services.io import convert
    from pipeodo.services.io.ros_types import typestore

    path = tmp_path / "run"
    t = [1_000_000_000 + i * 5_000_000 for i in range(100)]
    t = t[:40] + t[60:]  # a 0.105 s hole = 21 periods
    with LogWriter(path, robot) as w:
        for k in t:
            w.write(pt.ImuSample(k, np.zeros(3), np.zeros(3)))
    out = run_info(path)
    imu = _row(out, "/imu/data")
    assert imu[6] == "0.105" and imu[7] == "1" and imu[8] == "0"

    # a recorder that logs on arrival: log time increases, header stamps go backwards twice
    store = typestore()
    path2 = tmp_path / "arrival"
    with Writer(path2, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/can/rx", "can_msgs/msg/Frame", typestore=store)
        for i, k in enumerate((0, 10, 20, 15, 30, 25, 40)):
            msg = convert.can_to_ros(pt.CanFrame(2_000_000_000 + k * 1_000_000, 0x185, b"\x00"))
            w.write(c, 2_000_000_000 + i * 10_000_000, store.serialize_cdr(msg, "can_msgs/msg/Frame"))
    assert _row(run_info(path2), "/can/rx")[8] == "2 (max 0.005 s)"


def test_info_gap_factor_comes_from_the_robot_health_info(tmp_path, robot):
    path = tmp_path / "run"
    t = [1_000_000_000 + i * 5_000_000 for i in range(100)]
    with LogWriter(path, robot) as w:
        for k in t[:40] + t[60:]:  # a 0.105 s hole = 21 periods
            w.write(pt.ImuSample(k, np.zeros(3), np.zeros(3)))
    toml = tmp_path / "robot.toml"
    toml.write_text("[health.info]\ngap_periods = 25.0\n")
    out = run_info(path, "--robot", str(toml))
    assert _row(out, "/imu/data")[7] == "0" and "intervals > 25x the median period" in out
    out = run_info(path, "--robot", str(toml), "--gap-factor", "3")  # the option still wins
    assert _row(out, "/imu/data")[7] == "1" and "intervals > 3x the median period" in out


def test_info_error_message(tmp_path):
    from pipeodo.app.cli import main

    assert main(["info", str(tmp_path / "missing")]) == 2


def test_help_registers_info():
    from typer.testing import CliRunner

    from pipeodo.app.cli import app

    res = CliRunner().invoke(app, ["--help"])
    assert "info" in res.output


def test_info_on_a_cut_off_log(small_log, tmp_path):
    path, _ = small_log
    data = (path / "run.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    out = run_info(cut)
    assert "MCAP file (recovered)" in out
    assert re.search(r"recovered: .*cut\.mcap: log is cut off mid-write", out.replace("\n", " "))
    assert "robot: reference-crawler-12in" in out  # the embedded robot survives in the first chunk
