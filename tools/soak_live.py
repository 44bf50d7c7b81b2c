"""Soak test of the live runner: 30 simulated minutes (accelerated) with RSS sampled.

Every source is fed by its device model (I2C IMU register model behind the real driver,
python-can virtual bus, pty trigger controller and GPS, triggered camera) on a clock that
runs ``--speed`` times faster than real time. RSS is sampled every simulated minute; the
memory slope is fitted after a warm-up. Prints a row for BENCHMARKS.md::

    python tools/soak_live.py --minutes 30 --speed 10 --mode record
    python tools/soak_live.py --minutes 30 --speed 10 --mode live

At speed S the camera would have to deliver 60*S frames per second: most are dropped and
counted, by design (the IMU path is never blocked); IMU samples must all arrive.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from benchmachine import cpu_model  # noqa: E402  (tools/ is on sys.path when run as a script)


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def machine() -> str:
    return f"{cpu_model()}, {os.cpu_count()} cores (shared)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=30.0, help="simulated minutes")
    ap.add_argument("--speed", type=float, default=10.0, help="clock speed (simulated s per wall s)")
    ap.add_argument("--mode", choices=("record", "live"), default="record")
    ap.add_argument("--image-scale", type=float, default=0.5)
    ap.add_argument("--no-camera", action="store_true")
    ap.add_argument("--keep", type=Path, default=None, help="keep the session here (default: a temp dir, removed)")
    args = ap.parse_args()

    from drivers.serial.clock_sync import HostClock

    from pipeodo.config import RobotDescription, apply_overrides
    from pipeodo.live import run_session
    from pipeodo.live_sim import SimRig

    robot = RobotDescription()
    if args.image_scale != 1.0:
        c = robot.camera
        w, h = round(c.width * args.image_scale), round(c.height * args.image_scale)
        robot = apply_overrides(robot, [f"camera.width={w}", f"camera.height={h}", f"camera.fx={c.fx * w / c.width}",
                                        f"camera.fy={c.fy * h / c.height}", f"camera.cx={(c.cx + 0.5) * w / c.width - 0.5}",
                                        f"camera.cy={(c.cy + 0.5) * h / c.height - 0.5}"])
    sim_s = args.minutes * 60.0
    clock = HostClock(args.speed)
    rig = SimRig(robot, None, clock=clock, duration_s=sim_s, camera=not args.no_camera)
    out = args.keep or Path(tempfile.mkdtemp(prefix="pipeodo-soak-"))
    if args.keep is None:
        out = out / "session"

    samples: list[tuple[float, float]] = []  # (simulated s, RSS MB)
    stop = threading.Event()
    t_start = [None]

    def sampler() -> None:
        while not stop.wait(min(5.0, 60.0 / args.speed / 2)):
            if t_start[0] is not None:
                samples.append(((clock.now_ns() - t_start[0]) / 1e9, rss_mb()))

    def on_start(runner) -> None:
        t_start[0] = clock.now_ns()
        samples.append((0.0, rss_mb()))

    th = threading.Thread(target=sampler, daemon=True)
    th.start()
    wall0 = time.perf_counter()
    try:
        summary = run_session(robot, rig.sources, out, clock=clock.now_ns, estimate=args.mode == "live",
                              duration_s=sim_s, status_address=("127.0.0.1", 9), on_start=on_start)
    finally:
        stop.set()
        rig.close()
    wall = time.perf_counter() - wall0
    samples.append((summary.duration_s, rss_mb()))
    t = np.array([s[0] for s in samples])
    m = np.array([s[1] for s in samples])
    warm = t >= min(120.0, 0.2 * sim_s)
    slope = float(np.polyfit(t[warm] / 60.0, m[warm], 1)[0]) if warm.sum() >= 3 else float("nan")
    rec = summary.received
    imu_h = summary.sensors.get("imu", {})
    # samples expected over the span the IMU stream covers (the driver starts after the session)
    imu_expected = (imu_h.get("span_s") or 0.0) * robot.imu.rate_hz + 1
    drv = imu_h.get("driver") or {}
    cam_total = rec.get("camera", 0)
    cam_dropped = summary.dropped.get("camera", 0)
    row = {
        "machine": machine(),
        "date": time.strftime("%Y-%m-%d", time.gmtime()),
        "mode": args.mode,
        "simulated_min": round(summary.duration_s / 60.0, 2),
        "speed": args.speed,
        "wall_s": round(wall, 1),
        "real_time_factor": round(summary.duration_s / wall, 2),
        "rss_start_mb": round(float(m[0]), 1),
        "rss_after_warmup_mb": round(float(m[warm][0]) if warm.any() else float("nan"), 1),
        "rss_end_mb": round(float(m[-1]), 1),
        "rss_slope_mb_per_sim_min": round(slope, 3),
        "imu_received": rec.get("imu", 0),
        "imu_received_ratio": round(rec.get("imu", 0) / imu_expected, 4) if imu_expected else None,
        "imu_dropped": summary.dropped.get("imu", 0),
        "imu_gaps": imu_h.get("gaps"),
        "imu_fifo_overflows": drv.get("overflows"),
        "imu_fifo_lost_samples": drv.get("lost_samples"),
        "camera_received": cam_total,
        "camera_dropped": cam_dropped,
        "poses": summary.poses,
        "log_mb": round(sum(f.stat().st_size for f in (out / "log").iterdir()) / 2**20, 1),
    }
    print("| machine | date | mode | simulated min | speed | wall s | RSS start/after warm-up/end MB | RSS slope MB per sim-min "
          "| IMU received / expected | IMU dropped by runner | IMU lost in device FIFO | camera frames in / dropped |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    print(f"| {row['machine']} | {row['date']} | {row['mode']} | {row['simulated_min']} | {row['speed']}x | {row['wall_s']} | "
          f"{row['rss_start_mb']} / {row['rss_after_warmup_mb']} / {row['rss_end_mb']} | {row['rss_slope_mb_per_sim_min']} | "
          f"{row['imu_received_ratio']} | {row['imu_dropped']} | {row['imu_fifo_lost_samples']} | {cam_total} / {cam_dropped} |")
    print(json.dumps({"row": row, "rss_samples": [[round(a, 1), round(b, 1)] for a, b in samples]}))
    if args.keep is None:
        shutil.rmtree(out.parent, ignore_errors=True)


if __name__ == "__main__":
    main()
