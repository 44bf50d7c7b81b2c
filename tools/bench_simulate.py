#!/usr/bin/env python
"""Real-time factor of ``pipeodo simulate`` on one core; prints rows for BENCHMARKS.md.

    python tools/bench_simulate.py [--scenario elbows-12in] [--duration 60] [--profile]

Cases: (a) all sensors for ``--duration`` simulated seconds (target: wall <= simulated time,
i.e. >= 1x), (b) IMU + CAN encoders only (target >= 100x real time). The process pins itself to
one core (``sched_setaffinity``) and sets OMP/NUMBA/OPENBLAS threads to 1 before numpy is
imported. The first case is preceded by a short warm-up run so that imports and numba compilation
(cached on disk) are not counted. Each row gives the wall-clock real-time factor and the one per
CPU second of the process (less sensitive to a shared machine). ``--profile`` prints the 25 most
expensive functions of each case.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "NUMBA_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import cProfile  # noqa: E402
import datetime as _dt  # noqa: E402
import platform  # noqa: E402
import pstats  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from benchmachine import cpu_model  # noqa: E402  (tools/ is on sys.path when run as a script)


def _machine() -> str:
    return f"{cpu_model()}, 1 core ({platform.machine()}, Python {platform.python_version()})"


def _run(scenario: str, duration: float, sensors: tuple[str, ...], tmp: Path, profile: bool):
    from pipeodo.services.sim.simulate import simulate

    out = tmp / f"log_{'_'.join(sensors)}"
    shutil.rmtree(out, ignore_errors=True)
    prof = cProfile.Profile() if profile else None
    if prof:
        prof.enable()
    cpu0 = time.process_time()
    res = simulate(scenario, out, duration_s=duration, sensors=sensors, progress=False)
    cpu = time.process_time() - cpu0
    if prof:
        prof.disable()
        pstats.Stats(prof).sort_stats("cumulative").print_stats(25)
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    return res, size, cpu


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="elbows-12in")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--imu-can-duration", type=float, default=300.0, help="simulated seconds for case (b)")
    ap.add_argument("--skip-all", action="store_true", help="only case (b)")
    ap.add_argument("--profile", action="store_true")
    args = ap.parse_args()
    try:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    except (AttributeError, OSError):
        pass
    import numpy  # noqa: F401  (after the thread variables)

    date = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d")
    machine = _machine()
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_simulate_") as d:
        tmp = Path(d)
        cases = []
        if not args.skip_all:
            _run(args.scenario, 1.0, ("imu", "can", "camera", "lidar", "gps"), tmp, False)  # warm-up (numba cache)
            cases.append(
                (f"simulate {args.scenario}, all sensors", args.duration, ("imu", "can", "camera", "lidar", "gps"), 1.0)
            )
        cases.append((f"simulate {args.scenario}, IMU + CAN only", args.imu_can_duration, ("imu", "can"), 100.0))
        for label, dur, sensors, target in cases:
            res, size, cpu = _run(args.scenario, dur, sensors, tmp, args.profile)
            rtf = res.real_time_factor
            rtf_cpu = res.duration_s / cpu if cpu > 0 else float("inf")
            n = sum(res.counts.values())
            rows.append(
                f"| {machine} | {date} | {label} | {res.duration_s:.0f} s simulated in {res.wall_s:.1f} s wall / "
                f"{cpu:.1f} s CPU, {n} msgs, {size / 1e6:.1f} MB | **{rtf:.1f}x real time** wall, {rtf_cpu:.1f}x per "
                f"CPU second (target >= {target:g}x: {'met' if rtf >= target else 'NOT met'}) |"
            )
    print("| machine | date | benchmark | work | figure |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(r)


if __name__ == "__main__":
    main()
