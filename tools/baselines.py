"""Baselines side by side on one run log (IMU + CAN encoder), evaluated against ground truth.

    python tools/baselines.py LOG [-o OUT]

1. linear referencing: encoder distance laid along a straight assumed pipe (what industry
   does: chainage from the tether/wheel counter);
2. encoder + IMU dead reckoning without a filter: attitude integrated from the gyro (bias and
   roll/pitch from the static start), position advanced by each encoder increment along the body
   x axis;
3. the ES-UKF with IMU + encoder, without and with the straight-pipe constraint
   (``--sensors imu,can,-straight_pipe`` and ``imu,can``).

Prints a BENCHMARKS.md table (drift_pct, ATE) and the heading error after each elbow (elbows
found in the ground-truth path as stretches where the direction of travel turns faster than
0.3 rad/m; the error is the angle between estimated and true forward axes 1 m after the elbow,
after the drift alignment).
"""

from __future__ import annotations

import argparse
import datetime
import platform
import sys
import tempfile
from pathlib import Path

import numpy as np
from numba import njit

from drivers.can.decode import EncoderDecoder
from fusion.init import rotation_from_gravity
from pipeodo.services.eval import align, associate, evaluate
from pipeodo.services.io import open_log
from pipeodo.core.lie import R_to_quat_wxyz, quat_wxyz_to_R
from pipeodo.app.pipeline import run_log
from pipeodo.core.trajectory import Trajectory, read_tum
from pipeodo.services.io.ground_truth import ground_truth_from_log
from pipeodo.core.types import CanFrame, ImuSample


@njit(cache=True)
def _integrate_attitude(t, gyro, bg, R0):
    n = t.shape[0]
    R = np.empty((n, 3, 3))
    R[0] = R0
    for i in range(1, n):
        dt = t[i] - t[i - 1]
        w = (0.5 * (gyro[i] + gyro[i - 1]) - bg) * dt
        th = np.sqrt(w[0] ** 2 + w[1] ** 2 + w[2] ** 2)
        K = np.zeros((3, 3))
        K[0, 1], K[0, 2], K[1, 0], K[1, 2], K[2, 0], K[2, 1] = -w[2], w[1], w[2], -w[0], -w[1], w[0]
        if th < 1e-9:
            E = np.eye(3) + K
        else:
            E = np.eye(3) + np.sin(th) / th * K + (1 - np.cos(th)) / th ** 2 * (K @ K)
        R[i] = R[i - 1] @ E
    return R


def _read(log_path):
    with open_log(log_path) as lg:
        robot = lg.robot
        dec = EncoderDecoder(robot.encoders[0])
        ti, g, a, te, ticks = [], [], [], [], []
        for m in lg.messages(types=[ImuSample, CanFrame]):
            if type(m) is ImuSample:
                ti.append(m.t_ns)
                g.append(m.gyro_B)
                a.append(m.accel_B)
            else:
                r = dec.decode(m)
                if r is not None:
                    te.append(r.t_ns)
                    ticks.append(r.ticks)
        gt = ground_truth_from_log(lg)
    cfg = robot.encoders[0]
    ticks = np.array(ticks, dtype=np.int64)
    mod = 1 << cfg.bits
    d = np.diff(ticks)
    d = ((d + mod // 2) % mod) - mod // 2
    dist = np.concatenate([[0.0], np.cumsum(d)]) * cfg.metres_per_tick * cfg.direction
    return robot, np.array(ti), np.array(g), np.array(a), np.array(te), dist, gt


def linear_referencing(ti, te, dist):
    t = ti * 1e-9
    d = np.interp(t, te * 1e-9, dist)
    p = np.zeros((t.size, 3))
    p[:, 0] = d
    q = np.tile([1.0, 0, 0, 0], (t.size, 1))
    return Trajectory(t, p, q, name="linear referencing")


def dead_reckoning(robot, ti, g, a, te, dist):
    t = (ti - ti[0]) * 1e-9
    n0 = max(10, int(np.searchsorted(t, robot.filter.static_init_s)))
    R0 = rotation_from_gravity(a[:n0].mean(axis=0))
    bg = g[:n0].mean(axis=0)
    R = _integrate_attitude(t, g, bg, R0)
    d = np.interp(t, (te - ti[0]) * 1e-9, dist)
    dd = np.diff(d, prepend=d[0])
    p = np.cumsum(R[:, :, 0] * dd[:, None], axis=0)
    return Trajectory(ti * 1e-9, p, R_to_quat_wxyz(R), name="encoder+IMU dead reckoning")


def elbow_heading_errors(est, gt, turn_rad_per_m=0.3, after_m=1.0):
    """[(chainage at the elbow's end, heading error in degrees after_m later)] per elbow.

    Elbows are found in the ground-truth path as stretches where the direction of travel (chord
    over 0.5 m of chainage, so body vibration does not count) turns faster than turn_rad_per_m.
    """
    gm, em = associate(gt, est)
    al = align(em, gm, 10.0, "yaw")
    Rg = quat_wxyz_to_R(gm.quat_wxyz)
    Re = al.R @ quat_wxyz_to_R(em.quat_wxyz)
    d = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(gm.p_WB, axis=0), axis=1))])
    grid = np.arange(0.5, d[-1] - 0.5, 0.05)
    P = np.stack(
        [
            np.interp(grid + s, d, gm.p_WB[:, k]) - np.interp(grid - s, d, gm.p_WB[:, k])
            for k in range(3)
            for s in (0.25,)
        ],
        -1,
    )
    tang = P / np.maximum(np.linalg.norm(P, axis=1, keepdims=True), 1e-12)
    turn = np.linalg.norm(np.diff(tang, axis=0), axis=1) / 0.05
    turning = turn > turn_rad_per_m
    ends = np.flatnonzero(np.diff(turning.astype(int)) == -1)
    out = []
    for e in ends:
        j = min(int(np.searchsorted(d, grid[e] + after_m)), d.size - 1)
        # heading error: angle between the true and estimated forward axes (roll excluded)
        ang = np.degrees(np.arccos(np.clip(Rg[j][:, 0] @ Re[j][:, 0], -1, 1)))
        out.append((float(grid[e]), float(ang)))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("log")
    ap.add_argument("-o", "--out", default=None)
    a = ap.parse_args(argv)
    out = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="pipeodo-baselines-"))
    robot, ti, g, acc, te, dist, gt = _read(a.log)
    rows = []
    trajs = {
        "linear referencing (encoder along a straight pipe)": linear_referencing(ti, te, dist),
        "encoder + IMU dead reckoning (no filter)": dead_reckoning(robot, ti, g, acc, te, dist),
    }
    for label, sensors in (
        ("ES-UKF IMU + encoder, no straight-pipe constraint", "imu,can,-straight_pipe"),
        ("ES-UKF IMU + encoder (all crawler constraints)", "imu,can"),
    ):
        d = out / sensors.replace(",", "_").replace("-", "no")
        s = run_log(a.log, d, sensors=sensors, progress=False, write_bag=False)
        trajs[label] = read_tum(d / "trajectory.tum")
        rows.append((label, s["cpu_realtime_factor"]))
    date = datetime.date.today().isoformat()
    machine = f"{platform.machine()} {platform.system()}"
    print(f"# baselines on {a.log}")
    print(
        "| machine | date | method | drift_pct | ATE rmse m | ATE max m | "
        "heading error after each elbow (chainage m: deg) |"
    )
    print("|---|---|---|---|---|---|---|")
    for label, tr in trajs.items():
        ev = evaluate(tr, gt)
        elb = elbow_heading_errors(tr, gt) if "linear" not in label else []
        es = ", ".join(f"{c:.0f}: {e:.2f}" for c, e in elb) if elb else "n/a (no heading)"
        ate = f"{ev['ate_rmse_m']:.3f}" if ev["ate_rmse_m"] is not None else "n/a"
        amax = f"{ev['ate_max_m']:.3f}" if ev["ate_max_m"] is not None else "n/a"
        print(f"| {machine} | {date} | {label} | {ev['drift_pct']:.2f} | {ate} | {amax} | {es} |")
    for label, rtf in rows:
        print(f"# {label}: {rtf:.0f}x real time per CPU second")
    return 0


if __name__ == "__main__":
    sys.exit(main())
