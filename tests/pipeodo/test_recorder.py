"""Recorder: data reaches the disk on the wall clock even when log time stands still."""

import threading
import time

import numpy as np

from pipeodo.core import types as pt
from pipeodo.core.config import RobotDescription
from pipeodo.services.io import open_log
from pipeodo.app.recorder import Recorder


def test_wall_clock_flush_makes_data_readable_while_open(tmp_path):
    robot = RobotDescription()
    rec = Recorder(tmp_path / "log", robot, flush_interval_s=0.2, t0_ns=1_000_000_000)
    try:
        for i in range(10):  # all at nearly one stamp: log time alone would never trigger a flush
            rec.write(pt.ImuSample(1_000_000_000 + i, np.array([0.0, 0.0, 0.1 * i]), np.array([0.0, 0.0, 9.8])))
        time.sleep(0.7)
        assert rec.flushes >= 1
        log = open_log(tmp_path / "log")  # the writer is still open: no footer, no metadata
        got = [m for m in log.messages(types=[pt.ImuSample])]
        assert len(got) == 10
        np.testing.assert_allclose([m.gyro_B[2] for m in got], 0.1 * np.arange(10))
    finally:
        rec.close()
    assert open_log(tmp_path / "log").topics["/imu/data"].count == 10


def test_unloggable_message_is_counted_not_raised(tmp_path):
    with Recorder(tmp_path / "log", RobotDescription()) as rec:
        assert not rec.write(pt.EncoderReading(5, 100))
        assert rec.write(pt.ImuSample(6, np.zeros(3), np.zeros(3)))
        assert rec.errors == 1 and rec.written == 1


def test_concurrent_writers(tmp_path):
    rec = Recorder(tmp_path / "log", RobotDescription(), flush_interval_s=0.05)

    def w(k):
        for i in range(300):
            rec.write(pt.ImuSample(10_000 + 3 * i + k, np.zeros(3), np.zeros(3)))

    ts = [threading.Thread(target=w, args=(k,)) for k in range(3)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    rec.close()
    log = open_log(tmp_path / "log")
    t_ns = [m.t_ns for m in log.messages(types=[pt.ImuSample])]
    assert sorted(t_ns) == list(range(10_000, 10_900))
