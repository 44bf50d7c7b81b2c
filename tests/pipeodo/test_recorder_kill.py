"""The kill test: SIGKILL a recording mid-run; the log read back loses at most one second."""

import os
import signal
import subprocess
import sys
import time

import numpy as np

from pipeodo.core import types as pt
from pipeodo.services.io import open_log


def _record_cmd(out):
    """``pipeodo record`` of a simulated 60 s run into ``out``, small images, no status stream."""
    return [sys.executable, "-m", "pipeodo.app.cli", "record", "--simulate", "straight-12in", "-o", str(out),
            "--duration", "60", "--udp", "none", "--image-scale", "0.25"]


def _wait_for_imu(log_dir, proc, n, deadline_s):
    """True once a copy of the growing log holds at least n IMU samples."""
    import logging
    import shutil

    t_end = time.monotonic() + deadline_s
    copy = log_dir.parent / "copy"
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            return False
        if (log_dir / "log.mcap").exists():
            shutil.rmtree(copy, ignore_errors=True)
            copy.mkdir()
            shutil.copy(log_dir / "log.mcap", copy / "log.mcap")
            logging.disable(logging.WARNING)  # the copy is cut off by construction
            try:
                got = open_log(copy / "log.mcap").topics.get("/imu/data")
                if got is not None and got.count >= n:
                    return True
            except Exception:
                pass
            finally:
                logging.disable(logging.NOTSET)
        time.sleep(0.5)
    return False


def test_sigkill_loses_at_most_one_second(tmp_path):
    out = tmp_path / "rec"
    cmd = _record_cmd(out)
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    try:
        # wait until the recorder has flushed 3 s of IMU data (a loaded machine may take a
        # while to start the simulated devices), then let it record a little more
        assert _wait_for_imu(out / "log", proc, n=200 * 3, deadline_s=120), proc.stderr.read().decode()
        time.sleep(1.5)
        assert proc.poll() is None, proc.stderr.read().decode()
        os.kill(proc.pid, signal.SIGKILL)
        t_kill_ns = time.time_ns()
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL
    assert not (out / "summary.json").exists()  # it really died mid-run

    log = open_log(out / "log")
    assert log.robot is not None  # the log is self-contained even when cut off
    t_imu = np.array([m.t_ns for m in log.messages(types=[pt.ImuSample])], dtype=np.int64)
    assert t_imu.size > 200 * 3
    lost_s = (t_kill_ns - t_imu[-1]) / 1e9
    # (a FIFO-reconstructed IMU stamp may lead the host clock by a few ms)
    assert -0.05 <= lost_s <= 1.0, f"lost {lost_s:.3f} s of IMU data before the kill"
    # what was recorded is complete: no IMU gap (every sample kept, never dropped)
    assert np.diff(t_imu).max() <= 1.5 * 1e9 / 200
    topics = set(log.topics)
    for topic in (
        "/imu/data",
        "/can/rx",
        "/ground_truth/pose",
        "/camera/visual/compressed",
        "/camera/profile/compressed",
    ):
        assert topic in topics, f"{topic} missing in {sorted(topics)}"


def test_sigterm_stops_cleanly(tmp_path):
    """systemd stops the service with SIGTERM: the queues drain and the log is closed."""
    out = tmp_path / "rec"
    cmd = _record_cmd(out)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        mcap = out / "log" / "log.mcap"
        t_end = time.monotonic() + 60
        while not (mcap.exists() and mcap.stat().st_size > 50_000) and time.monotonic() < t_end:
            time.sleep(0.1)
        time.sleep(1.0)
        os.kill(proc.pid, signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=120)  # harness limit; a loaded machine drains slowly
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
    assert proc.returncode == 0, stderr.decode()
    assert b"recorded" in stdout
    assert (out / "summary.json").exists()
    assert (out / "log" / "metadata.yaml").exists()  # closed properly, not cut off
    log = open_log(out / "log")
    assert log.topics["/imu/data"].count > 100
