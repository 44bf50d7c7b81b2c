"""pipeodo against plain dead reckoning on a ground robot's log (IMU + wheel odometry), horizontal error.

    python tools/ground_compare.py LOG [LOG ...] [-c ROBOT.toml] [--out DIR]

The issue #13 acceptance on the held-back wheeled-robot bag: the whole-path horizontal error of
pipeodo (IMU + wheel odometry) below that of a plain dead reckoning of wheel speed and gyro yaw rate.
The dead reckoning integrates, in the plane, the heading from the gyro's rate about the body z axis
(the IMU reading rotated into B by ``robot.imu.T_BI``; no bias correction: "plain") and advances the
position by the wheel odometry's forward speed along that heading (each twist held until the next).
Both trajectories are compared with the ground truth (``/ground_truth/pose``) in the horizontal plane
after the 2D rigid alignment (rotation about z and translation) that fits them best over the whole path
(closed form, as evo's Umeyama without scale); printed: RMS and maximum horizontal error, the final
error and the path length, per log.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np  # noqa: E402


def align_2d(p_est: np.ndarray, p_gt: np.ndarray) -> np.ndarray:
    """p_est (N, 2) moved by the rotation + translation that best fits it to p_gt (least squares)."""
    me, mg = p_est.mean(axis=0), p_gt.mean(axis=0)
    H = (p_est - me).T @ (p_gt - mg)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return (p_est - me) @ R.T + mg


def horizontal_errors(t_est: np.ndarray, p_est: np.ndarray, t_gt: np.ndarray, p_gt: np.ndarray) -> dict:
    """Errors of the estimate at its stamps against the truth interpolated there, after align_2d."""
    keep = (t_est >= t_gt[0]) & (t_est <= t_gt[-1])
    t, p = t_est[keep], p_est[keep, :2]
    g = np.column_stack([np.interp(t, t_gt, p_gt[:, k]) for k in range(2)])
    e = np.linalg.norm(align_2d(p, g) - g, axis=1)
    path = float(np.linalg.norm(np.diff(g, axis=0), axis=1).sum())
    return {"rms_m": float(np.sqrt(np.mean(e ** 2))), "max_m": float(e.max()), "final_m": float(e[-1]),
            "path_m": path}


def dead_reckoning(robot, t_imu, gyro_I, t_tw, v_O):
    """(t, p (N, 2)) of the plain wheel-speed + gyro-yaw-rate dead reckoning (module docstring)."""
    R_BI = np.asarray(robot.imu.T_BI.matrix())[:3, :3]
    R_BO = np.asarray(robot.wheel_odometry.T_BO.matrix())[:3, :3]
    w_z = (gyro_I @ R_BI.T)[:, 2]
    speed_fwd = (v_O @ R_BO.T)[:, 0]  # forward speed in B (the lever arm's turn term left out: plain)
    dt = np.diff(t_imu, prepend=t_imu[0])
    yaw = np.cumsum(w_z * dt)
    idx = np.clip(np.searchsorted(t_tw, t_imu, side="right") - 1, 0, len(t_tw) - 1)
    v = np.where(t_imu >= t_tw[0], speed_fwd[idx], 0.0)
    p = np.cumsum(np.column_stack([v * np.cos(yaw) * dt, v * np.sin(yaw) * dt]), axis=0)
    return t_imu, p


def read_inputs(log_path, robot):
    from pipeodo.core.types import ImuSample, TwistMeasurement
    from pipeodo.services.io import open_log

    ti, g, tt, v = [], [], [], []
    with open_log(log_path, robot) as lg:
        robot = lg.robot
        for m in lg.messages(types=(ImuSample, TwistMeasurement)):
            if isinstance(m, ImuSample):
                ti.append(m.t_ns)
                g.append(m.gyro_B)
            else:
                tt.append(m.t_ns)
                v.append(m.v_B)
    if not tt:
        raise SystemExit(f"{log_path}: no wheel odometry on {robot.topics.wheel_odometry}")
    return robot, np.array(ti) * 1e-9, np.array(g), np.array(tt) * 1e-9, np.array(v)


def compare(log_path: str, robot=None, out_root: str | None = None) -> dict:
    from pipeodo.app.extrinsics import robot_for_log
    from pipeodo.app.pipeline import run_log
    from pipeodo.core.trajectory import read_tum
    from pipeodo.services.io import open_log
    from pipeodo.services.io.ground_truth import ground_truth_from_log

    with open_log(log_path, robot) as lg:
        robot = robot_for_log(lg)
    robot, ti, g, tt, v = read_inputs(log_path, robot)
    gt = ground_truth_from_log(log_path)
    t_gt, p_gt = gt.t_s, gt.p_WB
    out = Path(out_root or tempfile.mkdtemp(prefix="pipeodo_ground_")) / Path(log_path).name
    run_log(log_path, out, robot=robot, sensors="imu,wheel_odometry", progress=False, write_bag=False)
    est = read_tum(out / "trajectory.tum")
    t_dr, p_dr = dead_reckoning(robot, ti, g, tt, v)
    return {"log": str(log_path),
            "pipeodo": horizontal_errors(est.t_s, est.p_WB, t_gt, p_gt),
            "dead_reckoning": horizontal_errors(t_dr, p_dr, t_gt, p_gt)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("logs", nargs="+")
    ap.add_argument("-c", "--config", default=None, help="robot TOML for a foreign bag")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    from pipeodo.core.config import load_robot

    robot = load_robot(a.config) if a.config else None
    print("| log | path m | pipeodo RMS / max / final m | dead reckoning RMS / max / final m |")
    print("|---|---|---|---|")
    for lg in a.logs:
        r = compare(lg, robot, a.out)
        p, d = r["pipeodo"], r["dead_reckoning"]
        print(f"| {Path(lg).name} | {p['path_m']:.1f} | {p['rms_m']:.2f} / {p['max_m']:.2f} / {p['final_m']:.2f} | "
              f"{d['rms_m']:.2f} / {d['max_m']:.2f} / {d['final_m']:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
