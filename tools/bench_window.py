"""Keyframe-window benchmark: wall time of one refinement of 10 keyframes over 5 s
(IMU 200 Hz preintegrated, encoder, non-holonomic, visual velocity, ICP with axial degeneracy),
and what it buys against the filter-like guesses.

    python tools/bench_window.py [--windows 20]

Prints rows for BENCHMARKS.md: machine, date, figure (ratios and real-time shares; the shared
machine's absolute times are noisy). The synthetic windows come from tests/fusion/test_window_synthetic.py.
"""

from __future__ import annotations

import argparse
import datetime
import importlib
import os
import platform
import sys
import time

import numpy as np

from fusion.window.factors import make_batches
from fusion.window.solver import linearise, marginal_covariance_last, solve
from pipeodo.core.config import RobotDescription


def _synthetic():
    """tests/fusion/test_window_synthetic.py, where the synthetic windows are made."""
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests", "fusion"))
    return importlib.import_module("test_window_synthetic")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--windows", type=int, default=20)
    a = ap.parse_args(argv)
    robot = RobotDescription()
    syn = _synthetic()
    make_problem, core_error = syn.make_problem, syn.core_error
    make_problem(robot, np.random.default_rng(0)).window.refine()  # warm numba cache
    walls, cpus, iters, lin, solves, marg = [], [], [], [], [], []
    e_dr, e_one, e_ref = [], [], []
    for w in range(a.windows):
        pr = make_problem(robot, np.random.default_rng(1000 + w))
        x_dr = pr.window.keyframes[-1].x.copy()
        t0 = time.perf_counter()
        c0 = time.process_time()
        ref = pr.window.refine()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
        iters.append(ref.iterations)
        pr1 = make_problem(robot, np.random.default_rng(1000 + w), max_iterations=1)
        ref1 = pr1.window.refine()
        e_dr.append(np.linalg.norm(core_error(x_dr, pr.truth_last)[3:6]))
        e_one.append(np.linalg.norm(core_error(ref1.x, pr.truth_last)[3:6]))
        e_ref.append(np.linalg.norm(core_error(ref.x, pr.truth_last)[3:6]))
        # parts: one linearisation, one sparse solve, the marginal
        fs = pr.window.factors()
        st = pr.window.initial_state()
        b = make_batches(fs)
        t0 = time.perf_counter()
        linearise(b, st)
        lin.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        res = solve(fs, st, max_iterations=1)
        solves.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        marginal_covariance_last(res.H, 16)
        marg.append(time.perf_counter() - t0)
    walls = np.array(walls)
    machine = f"{platform.machine()} {os.cpu_count()} cores (shared)"
    date = datetime.date.today().isoformat()
    print("| machine | date | figure |")
    print("|---|---|---|")
    row = f"| {machine} | {date} |"
    print(f"{row} window refinement, 10 keyframes / 5 s, {len(fs)} factors: median {np.median(walls) * 1e3:.0f} ms "
          f"wall ({np.median(cpus) * 1e3:.0f} ms CPU), p90 {np.percentile(walls, 90) * 1e3:.0f} ms, "
          f"{np.mean(iters):.1f} LM iterations, load average {os.getloadavg()[0]:.1f} |")
    print(f"{row} share of one core when refined every 2 s: {np.median(cpus) / 2.0 * 100:.1f} % CPU "
          f"(every 5 s: {np.median(cpus) / 5.0 * 100:.1f} %) |")
    print(f"{row} parts: linearisation {np.median(lin) * 1e3:.1f} ms, one LM iteration incl. relinearisation "
          f"{np.median(solves) * 1e3:.1f} ms, Schur marginal {np.median(marg) * 1e3:.1f} ms |")
    print(f"{row} last-keyframe position error vs truth: dead reckoning {np.mean(e_dr):.3f} m, one linearised step "
          f"{np.mean(e_one):.3f} m, refined {np.mean(e_ref):.3f} m ({np.mean(e_ref) / np.mean(e_one):.2f}x of the "
          f"linearised) |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
