"""Shared test fixtures (keep small): a default robot and a short run log with every topic."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture
def robot():
    from pipeodo.core.config import RobotDescription

    return RobotDescription()


def make_measurements(t0_ns: int = 1_000_000_000, seconds: float = 2.0, imu_hz: float = 200.0, seed: int = 0):
    """A deterministic mixed stream of pipeodo.core.types measurements in time order."""
    from pipeodo.core import types as pt

    rng = np.random.default_rng(seed)
    out = []
    n = int(seconds * imu_hz)
    for i in range(n):
        t = t0_ns + int(round(i * 1e9 / imu_hz))
        out.append(pt.ImuSample(t, rng.normal(size=3), rng.normal(size=3) + [0, 0, 9.81]))
        if i % 20 == 0:  # 10 Hz
            out.append(pt.PointCloud(t, rng.normal(size=(50, 3)).astype(np.float32)))
            out.append(pt.CanFrame(t, 0x185, bytes(rng.integers(0, 256, 4, dtype=np.uint8))))
            out.append(pt.ImageFrame(t, "visual", b"\xff\xd8visual" + bytes([i % 256]), "jpeg"))
            out.append(pt.ImageFrame(t + 1000, "profile", b"\x89PNGprofile", "png"))
            q = rng.normal(size=4)
            q /= np.linalg.norm(q)
            out.append(pt.Pose(t, q, rng.normal(size=3)))
    out.append(pt.GpsFix(t0_ns, 52.1, 4.3, 12.0, np.diag([0.25, 0.25, 1.0]), "entry"))
    return out


@pytest.fixture
def small_log(tmp_path, robot):
    """Path of a 2 s run log (rosbag2/MCAP) written by LogWriter, and the measurements in it."""
    from pipeodo.services.io import LogWriter

    msgs = make_measurements()
    path = tmp_path / "run"
    with LogWriter(path, robot) as w:
        for m in msgs:
            w.write(m)
        w.write_text("/sim/scenario", msgs[0].t_ns, "[mission]\ndistance_m = 10.0\n")
    return path, msgs
