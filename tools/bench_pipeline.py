"""Per-stage costs and the full pipeline's real-time factor on one core (rows for BENCHMARKS.md).

    python tools/bench_pipeline.py LOG [--sensors imu,can,camera,lidar] [--rates ring=2,visual=3,lidar=2] [--seconds S]

Replays LOG (or its first S seconds, copied by time range into a temporary log) through
``pipeodo.app.pipeline.run_log`` with OpenCV and numba on one thread, and prints: the CPU time per
log second of each front-end stage (decode, ring, KLT, image quality, visual velocity, cylinder
fit, ICP: process time accumulated by pipeodo.app.frontends), of the keyframe window refinements, of
the rest (log reading, CAN decoding, the filter), and the real-time factors (log seconds per CPU
second, and per wall second on this shared machine), and the memory: peak RSS and its slope
after the first fifth of the run (RSS sampled every 0.5 s against process time, the slope
turned into MB per log minute with the run's own CPU real-time factor).
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import tempfile
import threading
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _memory(samples: list, cpu_per_log_s: float) -> tuple[float, float]:
    """(peak RSS MB, RSS slope MB per log minute after the first fifth)."""
    import numpy as np

    a = np.array(samples)
    peak = float(a[:, 1].max())
    tail = a[a[:, 0] >= a[0, 0] + 0.2 * (a[-1, 0] - a[0, 0])]
    if len(tail) < 3:
        return peak, float("nan")
    slope_per_cpu_s = np.polyfit(tail[:, 0], tail[:, 1], 1)[0]
    return peak, float(slope_per_cpu_s * cpu_per_log_s * 60.0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log")
    ap.add_argument("--sensors", default="imu,can,camera,lidar")
    ap.add_argument("--rates", default=None)
    ap.add_argument("--no-window", action="store_true", help="without keyframe window refinement")
    a = ap.parse_args(argv)

    import cv2

    cv2.setNumThreads(1)
    from pipeodo.app.frontend_rates import FrontendRates
    from pipeodo.app.pipeline import run_log

    rates = FrontendRates.parse(a.rates)
    out = tempfile.mkdtemp(prefix="pipeodo_bench_")
    opts = {"refine_window": False} if a.no_window else None
    samples, done = [], threading.Event()

    def sample():
        while not done.is_set():
            samples.append((time.process_time(), _rss_mb()))
            done.wait(0.5)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    try:
        s = run_log(a.log, out, sensors=a.sensors, progress=False, write_bag=False, rates=rates, estimator_options=opts)
    finally:
        done.set()
        th.join()
    dur = s["duration_s"]
    fe = s.get("frontends") or {"cpu_s": {}}
    ref = s.get("refinement") or {}
    machine = f"{platform.machine()} {platform.system()} (shared, 2 cores, load {os.getloadavg()[0]:.1f})"
    date = datetime.date.today().isoformat()
    name = os.path.basename(os.path.normpath(a.log))
    print("| machine | date | benchmark | figure |")
    print("|---|---|---|---|")
    fe_total = 0.0
    for k, v in fe["cpu_s"].items():
        fe_total += v
        print(
            f"| {machine} | {date} | pipeline stage: {k} ({name}, {dur:.0f} s) | "
            f"{v / dur * 1e3:.1f} ms CPU per log second "
            f"({100 * v / max(s['cpu_s'], 1e-9):.0f} % of the run) |"
        )
    refine_s = ref.get("refine_wall_s_mean", 0.0) * ref.get("refinements_done", 0)
    print(
        f"| {machine} | {date} | pipeline stage: keyframe window refinement "
        f"({ref.get('refinements_done', 0)} done, "
        f"{ref.get('refinements_skipped', 0)} skipped) | "
        f"{refine_s / dur * 1e3:.1f} ms wall per log second |"
    )
    rest = s["cpu_s"] - fe_total - refine_s
    print(
        f"| {machine} | {date} | pipeline stage: log reading, CAN decoding, "
        f"filter ({name}) | {rest / dur * 1e3:.1f} ms CPU per log second |"
    )
    print(
        f"| {machine} | {date} | full pipeline {a.sensors}, rates ring "
        f"{rates.ring_hz:g} Hz / visual pairs {rates.visual_hz:g} Hz / LiDAR "
        f"{rates.lidar_hz:g} Hz, {name} | "
        f"{s['cpu_realtime_factor']:.1f}x real time per CPU second (one core), {s['realtime_factor']:.1f}x wall |"
    )
    peak, slope = _memory(samples, s["cpu_s"] / dur)
    print(f"| {machine} | {date} | memory of the full pipeline ({name}, {dur:.0f} s) | peak RSS {peak:.0f} MB; "
          f"slope after the first fifth {slope:+.2f} MB per log minute |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
