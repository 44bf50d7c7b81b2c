"""Bad input to open_log: each case checks the message a user sees."""

from __future__ import annotations

import logging
import shutil

import numpy as np
import pytest

from pipeodo.core import types as pt
from pipeodo.core.config import RobotDescription, apply_overrides
from pipeodo.core.errors import LogError
from pipeodo.services.io import LogWriter, open_log


def test_missing_path(tmp_path):
    with pytest.raises(LogError, match=r"nothere: run log not found$"):
        open_log(tmp_path / "nothere")


def test_random_bytes(tmp_path):
    p = tmp_path / "noise.mcap"
    p.write_bytes(np.random.default_rng(1).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(LogError) as exc:
        open_log(p)
    msg = str(exc.value)
    assert msg.startswith(f"{p}: not a run log")
    assert "expected a rosbag2 directory (metadata.yaml + .mcap/.db3), an .mcap file or a ROS 1 .bag" in msg


def test_text_file(tmp_path):
    p = tmp_path / "notes.txt"
    p.write_text("field notes, not a bag\n")
    with pytest.raises(LogError, match=r"notes.txt: not a run log \(it looks like a text file\)"):
        open_log(p)


def test_empty_file_and_directory(tmp_path):
    (tmp_path / "empty.mcap").write_bytes(b"")
    with pytest.raises(LogError, match="empty.mcap: empty file, not a run log"):
        open_log(tmp_path / "empty.mcap")
    (tmp_path / "d").mkdir()
    with pytest.raises(LogError, match="d: not a run log: the directory has neither metadata.yaml nor an .mcap file"):
        open_log(tmp_path / "d")


def test_wrong_topic_type(tmp_path, robot):
    path = tmp_path / "run"
    with LogWriter(path, robot) as w:
        w.write_text("/imu/data", 1000, "I am not an IMU")
    with pytest.raises(LogError) as exc:
        open_log(path)
    assert str(exc.value) == (
        f"{path}: topic /imu/data (topic map 'imu') has type std_msgs/msg/String, expected sensor_msgs/msg/Imu"
    )


def test_missing_topic_is_reported_not_an_error(tmp_path, robot, caplog):
    path = tmp_path / "run"
    with LogWriter(path, robot) as w:
        w.write(pt.ImuSample(1000, np.zeros(3), np.zeros(3)))
    with caplog.at_level(logging.INFO, logger="pipeodo.services.io.reader"):
        log = open_log(path)
    assert ("lidar", "/lidar/points") in log.missing
    assert "topics of the topic map not in the log:" in caplog.text and "lidar=/lidar/points" in caplog.text
    log.require(["imu", "tf_static"])  # present: no error
    with pytest.raises(LogError) as exc:
        log.require(["imu", "lidar"])
    assert str(exc.value).startswith(
        f"{path}: required topic(s) missing or empty: /lidar/points (lidar, sensor_msgs/msg/PointCloud2); the log has: "
    )
    with pytest.raises(LogError, match="unknown topic-map key 'lidr'"):
        log.require(["lidr"])
    log.close()


def test_nan_is_yielded_and_counted(tmp_path, robot, caplog):
    path = tmp_path / "run"
    with LogWriter(path, robot) as w:
        w.write(pt.ImuSample(1000, np.array([np.nan, 0, 0]), np.zeros(3)))
        w.write(pt.ImuSample(2000, np.zeros(3), np.array([0, np.inf, 0])))
        w.write(pt.ImuSample(3000, np.zeros(3), np.zeros(3)))
    with caplog.at_level(logging.WARNING), open_log(path) as log:
        imu = list(log.messages(types=[pt.ImuSample]))
        assert len(imu) == 3 and np.isnan(imu[0].gyro_B[0]) and np.isinf(imu[1].accel_B[1])
        assert log.health.nonfinite == {"/imu/data": 2}
    assert (
        "/imu/data: message at t=0.000001 s holds NaN/inf; yielded and counted in log.health.nonfinite" in caplog.text
    )
    assert caplog.text.count("holds NaN/inf") == 1  # one warning per topic


def test_nonfinite_cloud_points_are_dropped(tmp_path, robot):
    pts = np.array([[1, 2, 3], [np.nan, 0, 0], [4, 5, 6]], dtype=np.float32)
    with LogWriter(tmp_path / "run", robot) as w:
        w.write(pt.PointCloud(1000, pts))
    with open_log(tmp_path / "run") as log:
        (cloud,) = log.messages(types=[pt.PointCloud])
        assert log.health.nonfinite == {}
    np.testing.assert_array_equal(cloud.points_L, pts[[0, 2]])


def test_foreign_bag_uses_defaults_with_warning(tmp_path, caplog):
    from rosbags.rosbag2 import StoragePlugin, Writer

    from pipeodo.services.io import convert
    from pipeodo.services.io.ros_types import typestore

    store = typestore()
    path = tmp_path / "foreign"
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/crawler/imu", "sensor_msgs/msg/Imu", typestore=store)
        for i in range(5):
            m = pt.ImuSample(i * 1000, np.full(3, float(i)), np.zeros(3))
            w.write(c, m.t_ns, store.serialize_cdr(convert.imu_to_ros(m), "sensor_msgs/msg/Imu"))
    with caplog.at_level(logging.WARNING):
        log = open_log(path)
    assert (
        "foreign bag without a robot description on /pipeodo/robot; using the reference robot's defaults" in caplog.text
    )
    assert log.robot == RobotDescription() and list(log.messages()) == []
    log.close()
    # with a robot whose topic map names the foreign topic, the IMU is read
    robot = apply_overrides(RobotDescription(), ["topics.imu=/crawler/imu"])
    with open_log(path, robot) as log:
        assert [m.gyro_B[0] for m in log.messages()] == [0.0, 1.0, 2.0, 3.0, 4.0]


# ----------------------------------------------------------------- truncation
def _write_long(path, robot, seconds=3.0, flush=0.25):
    stamps = []
    with LogWriter(path, robot, flush_interval_s=flush) as w:
        for i in range(int(seconds * 200)):
            t = 1_000_000_000 + i * 5_000_000
            w.write(pt.ImuSample(t, np.full(3, float(i)), np.zeros(3)))
            stamps.append(t)
            if i % 20 == 0:
                w.write(pt.PointCloud(t, np.full((300, 3), i, dtype=np.float32)))
    return stamps


@pytest.mark.parametrize("fraction", [0.1, 0.37, 0.5, 0.81, 0.999])
def test_truncated_log_reads_to_last_complete_chunk(tmp_path, robot, caplog, fraction):
    src = tmp_path / "run"
    stamps = _write_long(src, robot)
    total = sum(1 for _ in open_log(src).raw())
    cut = tmp_path / "cut"
    shutil.copytree(src, cut)
    mcap = cut / "run.mcap"
    data = mcap.read_bytes()
    mcap.write_bytes(data[: int(len(data) * fraction)])
    with caplog.at_level(logging.WARNING), open_log(cut) as log:
        imu = list(log.messages(types=[pt.ImuSample]))
        assert log.recovered
        n = log.message_count
        lost_s = (stamps[-1] - log.end_ns) * 1e-9
    # a prefix of what was written, in order, with nothing invented
    assert [m.t_ns for m in imu] == stamps[: len(imu)]
    assert [m.gyro_B[0] for m in imu] == [float(i) for i in range(len(imu))]
    assert len(imu) > 0 if fraction > 0.3 else True
    assert f"read {n} of {total} messages up to t=" in caplog.text
    assert f"lost {total - n} messages ({lost_s:.3f} s) after the last complete chunk" in caplog.text


@pytest.mark.parametrize("cut_at", [4, 8, 60, 3000, -30])
def test_truncated_bare_mcap_reports_bytes(tmp_path, robot, caplog, cut_at):
    src = tmp_path / "run"
    _write_long(src, robot, seconds=1.0)
    data = (src / "run.mcap").read_bytes()
    p = tmp_path / "cut.mcap"
    p.write_bytes(data[:cut_at])
    if 0 <= cut_at < 8:
        with pytest.raises(LogError, match=r"cut.mcap: MCAP file cut off within its first 8 bytes; it holds no data"):
            open_log(p)
        return
    with caplog.at_level(logging.WARNING), open_log(p) as log:
        n = sum(1 for _ in log.raw())
        assert log.recovered and log.message_count == n
        if cut_at == -30:  # only the footer is gone: every message survives
            assert n == sum(1 for _ in open_log(src).raw())
    assert "log is cut off mid-write (MCAP file without footer, e.g. a power cut); read" in caplog.text
    assert "bytes (at most one flush interval of data)" in caplog.text


def test_damaged_chunk_is_skipped_and_reported(tmp_path, robot, caplog):
    from pipeodo.services.io.mcap_scan import McapScan

    src = tmp_path / "run"
    stamps = _write_long(src, robot, seconds=2.0)
    data = bytearray((src / "run.mcap").read_bytes())
    chunk = McapScan(src / "run.mcap").chunks[2]
    data[chunk.offset + 1 : chunk.offset + 9] = b"\xff" * 8  # first inner record's length: framing broken
    p = tmp_path / "damaged.mcap"
    p.write_bytes(bytes(data[:-40]))  # and the footer cut off
    with caplog.at_level(logging.WARNING), open_log(p) as log:
        imu = [m.t_ns for m in log.messages(types=[pt.ImuSample])]
    assert "1 damaged chunk(s) skipped as well" in caplog.text
    assert imu[-1] == stamps[-1]  # chunks after the damaged one are read
    assert set(imu) < set(stamps) and len(imu) < len(stamps)
    assert imu == sorted(imu)
    # footer intact: the indexed reader stops at the damage with a message naming the file
    q = tmp_path / "damaged_full.mcap"
    q.write_bytes(bytes(data))
    from pipeodo.services.io.sources import RecoveredMcapSource

    rec = RecoveredMcapSource(q)
    assert rec.scan.complete and len(rec.scan.damaged) == 1
    with open_log(q) as log, pytest.raises(LogError, match=r"damaged.full.mcap: damaged log, reading stopped: "):
        for _ in log.messages():
            pass


def test_undecodable_message_is_skipped_and_counted(tmp_path, robot, caplog):
    from rosbags.rosbag2 import StoragePlugin, Writer

    from pipeodo.services.io import convert
    from pipeodo.services.io.ros_types import typestore

    store = typestore()
    path = tmp_path / "bad"
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/imu/data", "sensor_msgs/msg/Imu", typestore=store)
        good = store.serialize_cdr(
            convert.imu_to_ros(pt.ImuSample(1000, np.zeros(3), np.zeros(3))), "sensor_msgs/msg/Imu"
        )
        w.write(c, 1000, good)
        w.write(c, 2000, good[:30])  # cut short
        w.write(c, 3000, good)
    with caplog.at_level(logging.WARNING), open_log(path, robot) as log:
        imu = list(log.messages())
        assert log.health.undecodable == {"/imu/data": 1}
    assert [m.t_ns for m in imu] == [1000, 1000]  # header stamps of the two good ones
    assert "/imu/data: message at log time 0.000002 s does not decode as sensor_msgs/msg/Imu" in caplog.text
