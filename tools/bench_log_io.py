"""Run-log write/read throughput (messages/s) of IMU samples and 640x480 JPEG frames.

Prints BENCHMARKS.md rows: machine | date | figure. Run from a checkout:
    /tmp/venv/bin/python tools/bench_log_io.py [--imu 20000] [--images 300]
The figures are real-time factors against the reference crawler's rates (200 Hz IMU,
2 x 30 Hz images), so they stay comparable on a shared, noisy machine.
"""

from __future__ import annotations

import argparse
import datetime as dt
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from pipeodo.core import types as pt
from pipeodo.core.config import RobotDescription
from pipeodo.services.io import LogWriter, open_log


def _jpeg() -> bytes:
    import cv2

    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:480, 0:640]
    img = (128 + 60 * np.sin(x / 17.0) * np.cos(y / 23.0) + rng.normal(0, 8, (480, 640))).clip(0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", cv2.merge([img, img, img]), [cv2.IMWRITE_JPEG_QUALITY, 85])
    assert ok
    return buf.tobytes()


def bench(kind: str, n: int, root: Path) -> tuple[float, float, int]:
    robot = RobotDescription()
    path = root / kind
    if kind == "imu":
        msgs = [pt.ImuSample(10**9 + i * 5_000_000, np.ones(3), np.array([0, 0, 9.81])) for i in range(n)]
        want = pt.ImuSample
    else:
        data = _jpeg()
        msgs = [pt.ImageFrame(10**9 + i * 16_666_667, "visual", data) for i in range(n)]
        want = pt.ImageFrame
    t0 = time.perf_counter()
    with LogWriter(path, robot) as w:
        for m in msgs:
            w.write(m)
    t_write = time.perf_counter() - t0
    t0 = time.perf_counter()
    with open_log(path) as log:
        k = sum(1 for _ in log.messages(types=[want]))
    t_read = time.perf_counter() - t0
    assert k == n
    size = sum(f.stat().st_size for f in path.iterdir())
    return n / t_write, n / t_read, size


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--imu", type=int, default=20000)
    ap.add_argument("--images", type=int, default=300)
    a = ap.parse_args()
    machine = f"{platform.machine()} {platform.processor() or platform.node()} py{platform.python_version()}"
    date = dt.datetime.now(dt.UTC).strftime("%Y-%m-%d")
    with tempfile.TemporaryDirectory() as d:
        for kind, n, rate in (("imu", a.imu, 200.0), ("jpeg640x480", a.images, 60.0)):
            w, r, size = bench(kind, n, Path(d))
            print(f"| {machine} | {date} | log I/O {kind}: write {w:,.0f} msg/s ({w / rate:,.0f}x real time), "
                  f"read {r:,.0f} msg/s ({r / rate:,.0f}x real time), {size / n:,.0f} B/msg |")


if __name__ == "__main__":
    main()
