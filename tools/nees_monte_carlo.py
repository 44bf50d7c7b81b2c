"""Monte Carlo NEES of the ES-UKF with IMU + encoder (tools script, prints a BENCHMARKS.md row).

Each run draws a new analytic trajectory noise/bias realisation (fusion.synthetic, sensors that
follow the filter's noise models at the robot's densities), runs the estimator, and computes at
every odometry row the pose NEES ``e^T P^-1 e`` with ``e = [Log(R_hat^T R), p - p_hat]``
(right perturbation) and the 3-d velocity NEES. Over M runs the mean NEES at a time is
chi2(d M) / M under consistency: the two-sided 95% band is printed with the fraction of times
inside it.

    python tools/nees_monte_carlo.py --runs 20 --duration 40
"""

from __future__ import annotations

import argparse
import datetime
import platform
import sys
import time

import numpy as np
from scipy.stats import chi2

from fusion.estimator import Estimator
from fusion.init import ACCEL_BIAS_PRIOR_M_S2
from fusion.synthetic import make_run
from pipeodo.core.config import RobotDescription, apply_overrides
from pipeodo.core.lie import quat_wxyz_to_R, so3_log


def mc_robot(propagation: str = "per_sample") -> RobotDescription:
    """Reference robot with the encoder noise at its quantisation level and a tight NHC."""
    r = RobotDescription()
    q = r.encoders[0].metres_per_tick / np.sqrt(12.0)
    return apply_overrides(
        r,
        [
            f"encoders.0.distance_noise_m={q * 1.5:.3e}",
            "filter.nonholonomic_sigma_m_s=0.005",
            f'filter.covariance_propagation="{propagation}"',
        ],
    )


IMU_ENCODER = ("imu", "encoder", "zupt", "nonholonomic")
ALL = IMU_ENCODER + ("straight_pipe",)


def nees_run(robot, seed: int, duration_s: float, path: str = "scurve", sensors=IMU_ENCODER):
    rng = np.random.default_rng(1000 + seed)
    shape = {} if path == "scurve" else {"A": 0.0, "B": 0.0}
    run = make_run(
        robot,
        duration_s,
        seed=seed,
        accel_bias_B=rng.normal(0, ACCEL_BIAS_PRIOR_M_S2, 3),
        encoder_scale_error=rng.normal(0, robot.encoders[0].scale_prior_sigma),
        **shape,
    )
    est = Estimator(robot, sensors=sensors)
    for m in run.measurements():
        est.feed(m)
    est.flush()
    o = est.odometry_arrays()
    # truth at the odometry stamps (linear in p, v; nearest R: the IMU grid is 5 ms)
    tt = (run.t_ns - run.t_ns[0]) * 1e-9
    to = (o["t_ns"] - run.t_ns[0]) * 1e-9
    p_true = np.stack([np.interp(to, tt, run.p_WB[:, a]) for a in range(3)], axis=-1)
    v_true = np.stack([np.interp(to, tt, run.v_W[:, a]) for a in range(3)], axis=-1)
    R_est = quat_wxyz_to_R(o["quat_wxyz"])
    j = np.clip(np.round(to / (tt[1] - tt[0])).astype(int), 0, tt.size - 1)
    dth = so3_log(np.swapaxes(R_est, -1, -2) @ run.R_WB[j])
    # R at the nearest grid time: correct for the sub-sample rotation with the rate
    e = np.concatenate([dth, p_true - o["p_WB"]], axis=-1)
    nees_pose = np.einsum("ni,nij,nj->n", e, np.linalg.inv(o["cov6"]), e)
    ev = v_true - o["v_W"]
    nees_v = np.einsum("ni,nij,nj->n", ev, np.linalg.inv(o["v_cov"]), ev)
    return to, nees_pose, nees_v, est


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--duration", type=float, default=40.0)
    ap.add_argument("--propagation", choices=["per_sample", "at_update"], default="at_update")
    ap.add_argument(
        "--path",
        choices=["scurve", "straight"],
        default="scurve",
        help="scurve: curved path, IMU + encoder (+ZUPT, NHC); straight: straight "
        "pipe, all constraints incl. straight_pipe",
    )
    a = ap.parse_args(argv)
    robot = mc_robot(a.propagation)
    t0 = time.perf_counter()
    P, V = [], []
    n_min = None
    for s in range(a.runs):
        to, npose, nv, _ = nees_run(robot, s, a.duration, a.path, IMU_ENCODER if a.path == "scurve" else ALL)
        P.append(npose)
        V.append(nv)
        n_min = npose.size if n_min is None else min(n_min, npose.size)
    P = np.stack([p[:n_min] for p in P])
    V = np.stack([v[:n_min] for v in V])
    M = a.runs
    out = []
    for name, arr, d in (("pose", P, 6), ("velocity", V, 3)):
        mean_t = arr.mean(axis=0)
        lo, hi = chi2.ppf(0.025, d * M) / M, chi2.ppf(0.975, d * M) / M
        frac = float(np.mean((mean_t >= lo) & (mean_t <= hi)))
        out.append((name, d, float(mean_t.mean()), lo, hi, frac))
    wall = time.perf_counter() - t0
    date = datetime.date.today().isoformat()
    machine = f"{platform.machine()} {platform.processor() or platform.system()}"
    print(
        f"# NEES Monte Carlo: {M} runs x {a.duration:.0f} s, IMU 200 Hz + "
        f"encoder 50 Hz, covariance {a.propagation}, path {a.path}, {wall:.1f} "
        "s wall"
    )
    print(
        "| machine | date | state | dof | mean NEES (time-avg of run-mean) | "
        "95% band of run-mean | fraction of times in band |"
    )
    print("|---|---|---|---|---|---|---|")
    for name, d, m, lo, hi, frac in out:
        print(f"| {machine} | {date} | {name} | {d} | {m:.2f} | [{lo:.2f}, {hi:.2f}] | {frac:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
