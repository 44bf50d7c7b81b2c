"""Benchmark ``pipeodo check`` on simulated logs: log seconds per CPU second, per stage.

    /tmp/venv/bin/python tools/bench_check.py LOG [LOG ...] [--stride 4] [--estimator]

Runs :func:`pipeodo.commands.check.run_check` in this process (ground-truth trajectory unless
``--estimator``, so the figure is the check's own cost) and prints one Markdown row per log for
BENCHMARKS.md: machine, date, log length, CPU seconds, real-time factor (log s / CPU s, > 10
meets "a 10-minute log in under 60 s on one core"), the CPU per stage from ``summary["cpu_s"]``,
and the rings of the coarse and the refining pass. CPU time (``time.process_time``), not wall:
the machine is shared.
"""

from __future__ import annotations

import argparse
import datetime
import platform
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("logs", nargs="+", type=Path)
    ap.add_argument("--stride", type=int, default=4)
    ap.add_argument("--no-refine", action="store_true")
    ap.add_argument("--estimator", action="store_true", help="run the ES-UKF instead of using the ground truth")
    a = ap.parse_args()

    from pipeodo.commands.check import run_check

    machine = f"{platform.machine()} {platform.processor() or platform.node()}"
    date = datetime.date.today().isoformat()
    print("| machine | date | log | log s | CPU s | log s / CPU s | stages (CPU s) | rings coarse + refined |")
    print("|---|---|---|---|---|---|---|---|")
    for log in a.logs:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.process_time()
            s = run_check(log, Path(tmp) / "rep", ground_truth=not a.estimator, ring_stride=a.stride, progress=False, refine=not a.no_refine)
            cpu = time.process_time() - t0
        stages = ", ".join(f"{k} {v:.2f}" for k, v in s.get("cpu_s", {}).items())
        rp = s.get("ring_passes") or {}
        print(f"| {machine} | {date} | {log.name} (stride {a.stride}{', refine' if not a.no_refine else ''}) | {s['duration_s']:.1f} | {cpu:.2f} | "
              f"{s['duration_s'] / cpu:.1f} | {stages} | {rp.get('coarse_rings', 0)} + {rp.get('refined_rings', 0)} |")


if __name__ == "__main__":
    main()
