"""Crash safety: a copy of the log taken mid-write (as a power cut leaves it) reads back
everything except at most the last flush interval."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from pipeodo.core import types as pt
from pipeodo.services.io import LogWriter, open_log

T0 = 1_000_000_000


@pytest.mark.parametrize("flush_s", [1.0, 0.3])
def test_copy_mid_write_loses_at_most_one_flush_interval(tmp_path, robot, flush_s):
    path = tmp_path / "run"
    copies = {}
    with LogWriter(path, robot, flush_interval_s=flush_s) as w:
        for i in range(int(6.0 * 200)):
            t = T0 + i * 5_000_000
            w.write(pt.ImuSample(t, np.full(3, float(i)), np.zeros(3)))
            if i % 20 == 0:
                w.write(pt.PointCloud(t, np.zeros((10, 3), dtype=np.float32)))
            if i in (350, 700, 1001):  # "power cut" after 1.75 s, 3.5 s, 5.005 s
                dst = tmp_path / f"copy{i}"
                shutil.copytree(path, dst)  # the bag directory as a power cut leaves it: no metadata.yaml, no footer
                assert not (dst / "metadata.yaml").exists()
                copies[t] = dst if i != 700 else dst / "run.mcap"  # the directory, or the bare file
    for t_cut, copy in copies.items():
        with open_log(copy) as log:
            assert log.recovered
            imu = [m.t_ns for m in log.messages(types=[pt.ImuSample])]
            clouds = [m.t_ns for m in log.messages(types=[pt.PointCloud])]
            assert log.robot == robot  # the robot description survives any cut after the first flush
        assert imu == list(range(T0, imu[-1] + 1, 5_000_000))
        lost_s = (t_cut - imu[-1]) * 1e-9
        assert 0 <= lost_s <= flush_s + 0.005, (t_cut, imu[-1])
        assert clouds and clouds[-1] <= imu[-1]
