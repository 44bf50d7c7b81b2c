"""Benchmark ``pipeodo check`` on simulated logs: log seconds per CPU second, per stage.

    /tmp/venv/bin/python tools/bench_check.py LOG [LOG ...] [--stride 4] [--no-refine]
                                              [--ground-truth | --estimator] [--sensors imu,can]
                                              [--generic-decode] [--out DIR]

Runs :func:`pipeodo.app.check.engine.run_check` in this process and prints one Markdown row per
log for BENCHMARKS.md: machine, date, log length, trajectory source, CPU seconds, real-time
factor (log s / CPU s; > 10 meets "a 10-minute log in under 60 s on one core"), the CPU per
stage from ``result.cpu_s``, the estimator's own split (message loop, of which the
front-ends), and the rings of the coarse and the refining pass. The trajectory is what
``pipeodo check LOG -o REPORT`` uses by default (the ES-UKF with IMU + CAN) unless
``--ground-truth`` (the check's own cost) or ``--sensors``. ``--generic-decode`` reads every
message through rosbags' deserialiser (the state before pipeodo.services.io.cdr_read), for comparison.
CPU time (``time.process_time``), not wall: the machine is shared. Run a log once before
measuring it if numba's cache may be cold.
"""

from __future__ import annotations

import argparse
import datetime
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from benchmachine import cpu_model  # noqa: E402  (tools/ is on sys.path when run as a script)


def _row(log: Path, a, machine: str, date: str) -> str:
    import json

    from pipeodo.app.check.engine import run_check
    from pipeodo.app.check.options import ESTIMATOR_SENSORS, CheckOptions

    if a.generic_decode:
        import pipeodo.services.io.reader as reader

        real = reader.open_log

        def generic(path, robot=None):
            lg = real(path, robot)
            lg.fast_decode = False
            return lg

        reader.open_log = generic
    try:
        with tempfile.TemporaryDirectory() as tmp:
            rep = (a.out / log.name) if a.out is not None else Path(tmp) / "rep"
            t0 = time.process_time()
            opts = CheckOptions(ground_truth=a.ground_truth, ring_stride=a.stride, refine=not a.no_refine,
                                sensors=a.sensors or ESTIMATOR_SENSORS)
            r = run_check(log, rep, opts)
            cpu = time.process_time() - t0
            est_path = rep / "estimate" / "summary.json"
            est = json.loads(est_path.read_text()) if est_path.is_file() else None
    finally:
        if a.generic_decode:
            reader.open_log = real
    stages = ", ".join(f"{k} {v:.2f}" for k, v in r.cpu_s.items())
    split = "-"
    if est is not None:
        fe = sum((est.get("frontends") or {}).get("cpu_s", {}).values())
        split = f"loop {est['cpu_s']:.2f}, front-ends {fe:.2f}"
    rp = r.ring_passes
    traj = r.trajectory_source
    if traj == "ES-UKF estimate":
        traj += f" ({a.sensors or ESTIMATOR_SENSORS})"
    return (
        f"| {machine} | {date} | {log.name} (stride "
        f"{a.stride}{', refine' if not a.no_refine else ''}{', generic decode' if a.generic_decode else ''}) | "
        f"{traj} | {r.duration_s:.1f} | {cpu:.2f} | {r.duration_s / cpu:.1f} | {stages} | {split} | "
        f"{rp.coarse_rings} + {rp.refined_rings} |"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("logs", nargs="+", type=Path)
    ap.add_argument("--stride", type=int, default=4)
    ap.add_argument("--no-refine", action="store_true")
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--ground-truth", action="store_true", help="use /ground_truth/pose: the check's own cost")
    g.add_argument("--estimator", action="store_true", help="the ES-UKF (the default; kept for old command lines)")
    ap.add_argument("--sensors", default=None, help="what the ES-UKF fuses (default: pipeodo check's, IMU + CAN)")
    ap.add_argument("--generic-decode", action="store_true", help="every message through rosbags' deserialiser")
    ap.add_argument(
        "--out", type=Path, default=None, help="keep the reports in OUT/<log name>/ (default: a temporary directory)"
    )
    a = ap.parse_args()

    machine, date = cpu_model(), datetime.date.today().isoformat()
    print(
        "| machine | date | log | trajectory | log s | CPU s | log s / CPU s | "
        "stages (CPU s) | estimator (CPU s) | rings coarse + refined |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for log in a.logs:
        print(_row(log, a, machine, date), flush=True)


if __name__ == "__main__":
    main()
