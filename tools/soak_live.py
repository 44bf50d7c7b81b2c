"""Soak test of the live runner: 30 simulated minutes (accelerated) with RSS sampled.

Every source is fed by its device model (I2C IMU register model behind the real driver,
python-can virtual bus, pty trigger controller and GPS, triggered camera) on a clock that
runs ``--speed`` times faster than real time. RSS is sampled every simulated minute; the
memory slope is fitted after a warm-up. Prints a row for BENCHMARKS.md::

    python tools/soak_live.py --minutes 30 --speed 10 --mode record
    python tools/soak_live.py --minutes 30 --speed 10 --mode live

At speed S the camera would have to deliver 60*S frames per second: most are dropped and
counted, by design (the IMU path is never blocked); IMU samples must all arrive.

The JSON line after the table also has the slope over the second half alone (a transient
backlog on a loaded machine raises the allocator's high-water mark once, which weighs on the
whole-run slope), the lengths of the runner's and estimator's growable structures at the end
(``structures_end``) and those that grew after the warm-up (``structures_grew``: a leak shows
by name). To locate Python-level growth, ``--tracemalloc N`` compares heap snapshots taken
after the warm-up and at 90 % of the run and prints the N largest differences (run it slower,
e.g. ``--speed 3 --image-scale 0.25``: tracing costs CPU, and its RSS figures are not a benchmark).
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


def structure_sizes(runner) -> dict:
    """Lengths of the runner's and the estimator's growable structures (the soak reports
    those that grew between the warm-up and the end: a leak shows by name)."""
    out = {
        "queue": len(runner.queue),
        "estimator_inbox": runner.inbox.backlog(),
        "recorder_inbox": runner.rec_inbox.backlog(),
        "status_history": len(runner.status_history),
    }
    rec = runner.recorder
    for k in ("pending_bytes", "chunks"):
        v = getattr(rec, k, None)
        if isinstance(v, int):
            out[f"recorder.{k}"] = v
    oe = runner.estimator
    est = getattr(oe, "est", None)
    if est is not None:
        h, q = est.health, est.queue
        out.update(
            {
                "est.queue.heap": len(q._heap),
                "est.queue.history": len(q._history),
                "est.queue.snapshots": len(q._snaps),
                "est.queue.keys": len(q._keys),
                "est.imu_buffer": int(est.imu_t.shape[0]),
                "est.rec_rows": int(est.rec_t.shape[0]),
                "est.odo_rows": int(est.odo.shape[0]),
                "est.rings": len(est.rings),
                "health.intervals": len(h.intervals),
                "health.events": len(h.events),
                "health.nis_models": len(h.nis),
                "health.keys": len(h.fused) + len(h.rejected) + len(h.received) + len(h.input_rejected),
            }
        )
    return out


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
    ap.add_argument(
        "--tracemalloc",
        type=int,
        default=0,
        metavar="N",
        help="locate growth: snapshot the Python heap after the warm-up and near the end, print the "
        "N largest differences grouped by traceback (slows the run down; the RSS row is then not a benchmark)",
    )
    ap.add_argument(
        "--trace-frames", type=int, default=1, help="frames per tracemalloc traceback (more frames: slower)"
    )
    args = ap.parse_args()

    from drivers.serial.clock_sync import HostClock

    from pipeodo.core.config import RobotDescription, apply_overrides
    from pipeodo.app.live import run_session
    from pipeodo.app.live.sim_rig import SimRig

    robot = RobotDescription()
    if args.image_scale != 1.0:
        c = robot.camera
        w, h = round(c.width * args.image_scale), round(c.height * args.image_scale)
        robot = apply_overrides(
            robot,
            [
                f"camera.width={w}",
                f"camera.height={h}",
                f"camera.fx={c.fx * w / c.width}",
                f"camera.fy={c.fy * h / c.height}",
                f"camera.cx={(c.cx + 0.5) * w / c.width - 0.5}",
                f"camera.cy={(c.cy + 0.5) * h / c.height - 0.5}",
            ],
        )
    sim_s = args.minutes * 60.0
    clock = HostClock(args.speed)
    rig = SimRig(robot, None, clock=clock, duration_s=sim_s, camera=not args.no_camera)
    out = args.keep or Path(tempfile.mkdtemp(prefix="pipeodo-soak-"))
    if args.keep is None:
        out = out / "session"

    samples: list[tuple[float, float]] = []  # (simulated s, RSS MB)
    stop = threading.Event()
    t_start = [None]
    warm_s = min(120.0, 0.2 * sim_s)
    snaps: list = []  # tracemalloc (simulated s, snapshot) after the warm-up and at 90 % of the run
    sizes: list[tuple[float, dict]] = []  # (simulated s, structure_sizes) after the warm-up
    the_runner = [None]
    if args.tracemalloc:
        import tracemalloc

        tracemalloc.start(max(1, args.trace_frames))

    def sampler() -> None:
        while not stop.wait(min(5.0, 60.0 / args.speed / 2)):
            if t_start[0] is not None:
                t_sim = (clock.now_ns() - t_start[0]) / 1e9
                samples.append((t_sim, rss_mb()))
                if the_runner[0] is not None and t_sim >= warm_s:
                    try:
                        sizes.append((t_sim, structure_sizes(the_runner[0])))
                    except Exception as exc:  # diagnostics only
                        sizes.append((t_sim, {"error": str(exc)}))
                if args.tracemalloc and len(snaps) < 2 and t_sim >= (warm_s if not snaps else 0.9 * sim_s):
                    snaps.append((t_sim, tracemalloc.take_snapshot()))

    def on_start(runner) -> None:
        t_start[0] = clock.now_ns()
        the_runner[0] = runner
        samples.append((0.0, rss_mb()))

    th = threading.Thread(target=sampler, daemon=True)
    th.start()
    wall0 = time.perf_counter()
    try:
        summary = run_session(robot, rig.sources, out, clock=clock.now_ns, estimate=args.mode == "live",
                              topics=rig.topics(), duration_s=sim_s, status_address=("127.0.0.1", 9), on_start=on_start)
    finally:
        stop.set()
        rig.close()
    wall = time.perf_counter() - wall0
    samples.append((summary.duration_s, rss_mb()))
    t = np.array([s[0] for s in samples])
    m = np.array([s[1] for s in samples])
    warm = t >= warm_s
    slope = float(np.polyfit(t[warm] / 60.0, m[warm], 1)[0]) if warm.sum() >= 3 else float("nan")
    # the second half alone: a step from a transient backlog (an fsync stall on a loaded machine
    # raises the allocator's high-water mark once) weighs on the whole-run slope, not on this one
    late = t >= 0.5 * max(float(t[-1]), 1e-9)
    slope2 = float(np.polyfit(t[late] / 60.0, m[late], 1)[0]) if late.sum() >= 3 else float("nan")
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
        "rss_slope_second_half_mb_per_sim_min": round(slope2, 3),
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
    print(
        "| machine | date | mode | simulated min | speed | wall s | RSS "
        "start/after warm-up/end MB | RSS slope MB per sim-min "
        "| IMU received / expected | IMU dropped by runner | IMU lost in device FIFO | camera frames in / dropped |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    print(
        f"| {row['machine']} | {row['date']} | {row['mode']} | "
        f"{row['simulated_min']} | {row['speed']}x | {row['wall_s']} | "
        f"{row['rss_start_mb']} / {row['rss_after_warmup_mb']} / "
        f"{row['rss_end_mb']} | {row['rss_slope_mb_per_sim_min']} | "
        f"{row['imu_received_ratio']} | {row['imu_dropped']} | "
        f"{row['imu_fifo_lost_samples']} | {cam_total} / {cam_dropped} |"
    )
    grew = {}
    if len(sizes) >= 2:
        # grown: larger at the end than the largest value in the first half after the warm-up
        first = sizes[: max(1, len(sizes) // 2)]
        for k, v in sizes[-1][1].items():
            if isinstance(v, (int, float)) and v > max(d[1].get(k, 0) for d in first):
                grew[k] = [sizes[0][1].get(k), v]
    print(json.dumps({"row": row, "rss_samples": [[round(a, 1), round(b, 1)] for a, b in samples],
                      "structures_end": sizes[-1][1] if sizes else None, "structures_grew": grew}))
    if len(snaps) == 2:
        print_growth(snaps, args.tracemalloc)
    if args.keep is None:
        shutil.rmtree(out.parent, ignore_errors=True)


def print_growth(snaps, n: int) -> None:
    """The ``n`` tracebacks whose live Python allocations grew most between the two snapshots."""
    import tracemalloc

    (t0, s0), (t1, s1) = snaps
    flt = [tracemalloc.Filter(False, tracemalloc.__file__), tracemalloc.Filter(False, "<frozen importlib._bootstrap>")]
    s0, s1 = s0.filter_traces(flt), s1.filter_traces(flt)
    dmin = (t1 - t0) / 60.0
    total = sum(st.size for st in s1.statistics("filename")) - sum(st.size for st in s0.statistics("filename"))
    print(f"# tracemalloc: {total / 2**20:+.3f} MB of Python allocations between {t0:.0f} s and {t1:.0f} s "
          f"({total / 2**20 / max(dmin, 1e-9):+.3f} MB per simulated minute)")
    for st in s1.compare_to(s0, "traceback")[:n]:
        print(
            f"{st.size_diff / 2**10:+10.1f} KiB {st.count_diff:+8d} blocks "
            f"({st.size_diff / 2**10 / max(dmin, 1e-9):+.1f} KiB/sim-min)"
        )
        for line in st.traceback.format()[-12:]:
            print("    " + line)


if __name__ == "__main__":
    main()
