"""Filter-core benchmark: real-time factor with IMU 200 Hz + encoder 50 Hz, and the cost of one
3-d unscented update vs a vectorised numpy UKF step and filterpy's UKF of the same size (n = 16).

    python tools/bench_filter.py [--duration 120]

Prints rows for BENCHMARKS.md (machine, date, figure as ratio / real-time factor).
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import time

import numpy as np

from fusion.estimator import Estimator
from fusion.models import wheel_odometry
from fusion.models.wheel_speed_scale import twist_params
from fusion.sigma_points import merwe_weights
from fusion.synthetic import make_run
from fusion.update import unscented_update
from pipeodo.core.config import RobotDescription


def _numpy_ukf_step(x, P, Wm, Wc, R, z, lam_n):
    L = np.linalg.cholesky(lam_n * P)
    X = np.vstack([x, x + L.T, x - L.T])
    Z = X[:, 6:9]
    zm = Wm @ Z
    dZ = Z - zm
    dX = X - Wm @ X
    S = (dZ.T * Wc) @ dZ + R
    Pxz = (dX.T * Wc) @ dZ
    K = np.linalg.solve(S, Pxz.T).T
    return x + K @ (z - zm), P - K @ S @ K.T


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=120.0)
    a = ap.parse_args(argv)
    robot = RobotDescription()
    run = make_run(robot, a.duration, seed=0)
    ms = run.measurements()
    Estimator(robot)  # warm the numba cache
    warm = Estimator(robot)
    for m in ms[:3000]:
        warm.feed(m)
    est = Estimator(robot)
    t0 = time.perf_counter()
    c0 = time.process_time()
    for m in ms:
        est.feed(m)
    est.flush()
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0
    rtf = a.duration / wall
    rtf_cpu = a.duration / cpu
    # one 3-d update
    n = est.layout.dim
    w = merwe_weights(n)
    x, P = est.x.copy(), est.P.copy()
    z = np.array([0.3, 0.0, 0.0])
    R = np.eye(3) * 1e-4
    reps = 2000
    twist_at_b = twist_params(-1, np.eye(4), np.zeros(3))
    t0 = time.perf_counter()
    for _ in range(reps):
        xx, PP = x.copy(), P.copy()
        unscented_update(xx, PP, w, 1, 0, wheel_odometry.residual, z, R, 1e9, twist_at_b)
    ours = (time.perf_counter() - t0) / reps
    t0 = time.perf_counter()
    xv = np.zeros(n)
    for _ in range(reps):
        _numpy_ukf_step(xv, P, w.Wm, w.Wc, R, z, w.spread)
    numpy_t = (time.perf_counter() - t0) / reps
    from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

    f = UnscentedKalmanFilter(
        n, 3, 0.02, hx=lambda s: s[6:9], fx=lambda s, dt: s, points=MerweScaledSigmaPoints(n, 1.0, 2.0, 0.0)
    )
    f.P = P.copy()
    f.R = R
    f.predict()
    reps_f = 300
    t0 = time.perf_counter()
    for _ in range(reps_f):
        f.x = np.zeros(n)
        f.P = P.copy()
        f.update(z)
    fp = (time.perf_counter() - t0) / reps_f
    machine = f"{platform.machine()} {platform.system()} (shared, 2 cores)"
    date = datetime.date.today().isoformat()
    print("| machine | date | benchmark | figure |")
    print("|---|---|---|---|")
    load = os.getloadavg()[0]
    print(
        f"| {machine} | {date} | filter core, IMU 200 Hz + encoder 50 Hz (+NHC, "
        f"ZUPT, straight pipe), {a.duration:.0f} s synthetic | {rtf_cpu:.0f}x "
        f"real time per CPU second ({rtf:.0f}x wall, load {load:.1f}) |"
    )
    print(
        f"| {machine} | {date} | one 3-d unscented update, n={n} (ours, numba) "
        f"vs vectorised numpy UKF step | {ours * 1e6:.1f} us vs "
        f"{numpy_t * 1e6:.1f} us (ratio {ours / numpy_t:.2f}) |"
    )
    print(
        f"| {machine} | {date} | one 3-d unscented update, n={n} (ours) vs "
        f"filterpy UKF.update | {ours * 1e6:.1f} us vs {fp * 1e6:.1f} us (ratio "
        f"{ours / fp:.3f}) |"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
