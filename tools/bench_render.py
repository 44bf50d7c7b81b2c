"""Benchmark the simulator's renderers: visual and profile frames/s, LiDAR scans/s.

Run from a checkout: ``/tmp/venv/bin/python tools/bench_render.py [SCENARIO] [--frames N]``.
Prints Markdown rows for BENCHMARKS.md: machine, date, figure. CPU time of this process
(``time.process_time``) is reported beside wall time because the machines are shared; the
real-time factor is against the camera's frame rate (2 x rate_hz frames/s) and the LiDAR rate.
"""

from __future__ import annotations

import argparse
import datetime as dt
import platform
import time

import numpy as np
from benchmachine import cpu_model  # noqa: E402  (tools/ is on sys.path when run as a script)


def _machine() -> str:
    return f"{cpu_model()}, {platform.system()} {platform.release().split('-')[0]}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", nargs="?", default="gas-main-500ft")
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--t0", type=float, default=20.0, help="start time of the benchmarked stretch (s)")
    args = ap.parse_args()

    from pipeodo.services.sim.camera_render import CameraRenderer
    from pipeodo.services.sim.lidar_render import LidarRenderer
    from pipeodo.services.sim.motion import simulate_motion
    from pipeodo.services.sim.scenario import load_scenario
    from pipeodo.services.sim.world import PipeWorld

    sc = load_scenario(args.scenario)
    world = PipeWorld.from_scenario(sc)
    duration = args.t0 + args.frames / sc.robot.camera.rate_hz + 1.0
    c0, w0 = time.process_time(), time.perf_counter()
    truth = simulate_motion(sc, world, rng=np.random.default_rng(0), duration_s=duration)
    motion_cpu, motion_wall = time.process_time() - c0, time.perf_counter() - w0
    cam = CameraRenderer(world, sc.robot)
    lid = LidarRenderer(world, sc.robot)
    ts = args.t0 + np.arange(args.frames) / sc.robot.camera.rate_hz
    T = truth.pose_at(ts)
    rng = np.random.default_rng(1)
    # warm up (numba cache load / compile)
    cam.render(ts[0], T[0], "visual")
    cam.render(ts[0], T[0], "profile")
    lid.render(T[0], rng)

    rows = []
    for kind in ("visual", "profile"):
        c0, w0 = time.process_time(), time.perf_counter()
        for t, Tk in zip(ts, T):
            cam.render(float(t), Tk, kind)
        cpu, wall = time.process_time() - c0, time.perf_counter() - w0
        rows.append((f"{kind} frame {sc.robot.camera.width}x{sc.robot.camera.height} ({args.scenario})",
                     args.frames / cpu, args.frames / wall, 1000 * cpu / args.frames))
    n_scan = max(args.frames // 3, 5)
    c0, w0 = time.process_time(), time.perf_counter()
    for Tk in T[:n_scan]:
        lid.render(Tk, rng)
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    rows.append((f"LiDAR scan {sc.robot.lidar.cols}x{sc.robot.lidar.rows} ({args.scenario})",
                 n_scan / cpu, n_scan / wall, 1000 * cpu / n_scan))

    fps_pair = 2 * sc.robot.camera.rate_hz
    cam_cpu_per_s = fps_pair / 2 * (1 / rows[0][1] + 1 / rows[1][1])
    lidar_cpu_per_s = sc.robot.lidar.rate_hz / rows[2][1]
    date = dt.date.today().isoformat()
    machine = _machine()
    print("| machine | date | benchmark | figure |")
    print("|---|---|---|---|")
    for name, per_cpu, per_wall, ms in rows:
        print(f"| {machine} | {date} | {name} | {per_cpu:.1f} /s CPU ({ms:.1f} ms), {per_wall:.1f} /s wall |")
    print(f"| {machine} | {date} | camera pairs at {sc.robot.camera.rate_hz:g} Hz (render only, no JPEG) | "
          f"real-time factor {1 / cam_cpu_per_s:.2f} (CPU) |")
    print(
        f"| {machine} | {date} | LiDAR at {sc.robot.lidar.rate_hz:g} Hz | "
        f"real-time factor {1 / lidar_cpu_per_s:.1f} (CPU) |"
    )
    print(f"| {machine} | {date} | crawler truth {duration:.0f} s at {sc.robot.imu.rate_hz:g} Hz | "
          f"real-time factor {duration / motion_cpu:.0f} (CPU), {duration / motion_wall:.0f} (wall) |")


if __name__ == "__main__":
    main()
