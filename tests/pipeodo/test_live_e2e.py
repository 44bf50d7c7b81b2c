"""End to end: device models feed `pipeodo live` for 20 s, camera and LiDAR on; the recorded log
replays through `pipeodo run` (pipeodo.app.pipeline.run_log), every sensor fused, to the same
trajectory.

Tolerance: 5e-6 m, the TUM file's printing precision (1 um) with margin; the two runs are the
same session (pipeodo.app.session.EstimationSession) on the same messages in the same order, so
any real difference (a frame the live estimator lost, a different decimation) shows as
millimetres or more."""

import json
import subprocess
import sys

import numpy as np
import pytest

from pipeodo.core import types as pt
from pipeodo.core.trajectory import read_tum
from pipeodo.services.io import open_log


@pytest.mark.slow
def test_live_recording_replays_to_the_same_trajectory(tmp_path):
    out = tmp_path / "live"
    cmd = [sys.executable, "-m", "pipeodo.app.cli", "live", "--simulate", "straight-12in", "-o", str(out),
           "--duration", "20", "--udp", "none", "--image-scale", "0.5", "--lidar"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["dropped"]["imu"] == 0 and summary["late"]["imu"] == 0
    assert summary["received"]["imu"] > 0.9 * 200 * 18  # the I2C driver delivered the whole stream
    live = read_tum(out / "trajectory.tum")
    assert live.t_s.size > 500

    log = open_log(out / "log")
    for topic in ("/imu/data", "/can/rx", "/camera/visual/compressed", "/camera/profile/compressed",
                  "/gps/fix", "/ground_truth/pose", "/odometry/fallback", "/pipeodo/robot", "/lidar/points"):
        assert topic in log.topics, topic
    # camera frames were paired with the right trigger: LED frames show the grey wall, laser
    # frames only the red ring (the simulated camera renders each kind differently)
    n = 0
    for m in log.messages(types=[pt.ImageFrame]):
        img = m.decode().astype(float)
        grey = img[:, :, 0].mean() > 20
        assert grey == (m.kind == "visual"), f"frame at {m.t_ns} classified {m.kind}"
        n += 1
        if n == 60:
            break
    assert n == 60
    # the live poses are in the recording too (nav_msgs/Odometry)
    assert log.topics["/odometry/fallback"].count == live.t_s.size

    from pipeodo.app.pipeline import run_log

    # live fuses every sensor it records, front-ends included, as the replay does
    fe_live = summary["drivers"]["frontends"]
    assert fe_live["processed"]["ring"] > 0 and fe_live["processed"]["visual"] > 0 and fe_live["processed"]["lidar"] > 0
    rep = run_log(out / "log", tmp_path / "replay", progress=False)
    assert {"visual_velocity", "cylinder_axis", "icp", "encoder"} <= set(rep["sensors"])
    # the same frames went through the front-ends (live admitted them ahead of its estimator)
    assert rep["frontends"]["processed"] == fe_live["processed"]
    assert rep["frontends"]["outputs"] == fe_live["outputs"]
    replay = [m for m in open_log(tmp_path / "replay" / "odometry").messages(types=[pt.Odometry])]
    t_r = np.array([m.t_ns for m in replay]) * 1e-9
    p_r = np.array([m.p_WB for m in replay])
    idx = np.clip(np.searchsorted(t_r, live.t_s), 0, t_r.size - 1)
    same_t = np.abs(t_r[idx] - live.t_s) < 1e-6
    assert same_t.sum() >= 0.9 * min(t_r.size, live.t_s.size)
    # identical up to the TUM file's printing precision (1 um)
    assert np.abs(p_r[idx[same_t]] - live.p_WB[same_t]).max() < 5e-6
    # and the crawler really moved, as the simulator's truth says: not a trivially equal pair of
    # empty paths (how far depends on how long the rig took to start on a loaded machine)
    from pipeodo.services.io.ground_truth import ground_truth_from_log

    gt = ground_truth_from_log(out / "log")
    moved_true = np.linalg.norm(gt.p_WB[-1] - gt.p_WB[0])
    moved_live = np.linalg.norm(live.p_WB[-1] - live.p_WB[0])
    assert moved_true > 1.0 and abs(moved_live - moved_true) < 0.1 * moved_true
