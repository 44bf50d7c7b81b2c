"""Test helper: a wheel-odometry-only run log made from a simulated one (IMU + ground truth kept,
CAN left out, nav_msgs/Odometry twists at ``rate_hz`` computed from the ground truth with a scale
error and white noise), until the simulator writes its own wheel odometry."""

from __future__ import annotations

import numpy as np

from pipeodo.core import lie
from pipeodo.core.types import ImuSample, TwistMeasurement
from pipeodo.services.io import LogWriter, open_log
from pipeodo.services.io.ground_truth import ground_truth_from_log


def truth_twists(gt, rate_hz: float, scale: float = 1.01, noise_m_s: float = 0.005, seed: int = 0):
    """(t_ns, v_B, w_B) of B from a ground-truth trajectory at ``rate_hz``: v_B = R_WB^T dp/dt,
    w_B = Log(R_k^T R_k+1)/dt, the speed scaled by ``scale`` and noised."""
    rng = np.random.default_rng(seed)
    t = gt.t_s
    R = np.asarray(lie.quat_wxyz_to_R(gt.quat_wxyz)).reshape(-1, 3, 3)
    v_W = np.gradient(gt.p_WB, t, axis=0)
    step = max(1, int(round(1.0 / (rate_hz * np.median(np.diff(t))))))
    idx = np.arange(1, t.size - 1, step)
    v_B = np.einsum("nji,nj->ni", R[idx], v_W[idx]) * scale + rng.normal(0.0, noise_m_s, (idx.size, 3))
    dR = np.einsum("nji,njk->nik", R[idx], R[idx + 1])
    w_B = np.stack([lie.so3_log(m) for m in dR]) / (t[idx + 1] - t[idx])[:, None]
    return np.round(t[idx] * 1e9).astype(np.int64), v_B, w_B


def write_wheel_odometry_log(src, dst, rate_hz: float = 10.0, scale: float = 1.01, seed: int = 0,
                             sigma_m_s: float = 0.01) -> None:
    """``dst``: the IMU and ground truth of the simulated log ``src`` with wheel odometry instead of CAN."""
    with open_log(src) as lg:
        robot = lg.robot
        gt = ground_truth_from_log(lg)
        imu = [(m.t_ns, m.gyro_B, m.accel_B) for m in lg.messages(types=[ImuSample])]
    t_imu = np.array([x[0] for x in imu], np.int64)
    g = np.array([x[1] for x in imu])
    a = np.array([x[2] for x in imu])
    tw_t, v_B, w_B = truth_twists(gt, rate_hz, scale, seed=seed)
    cov = np.diag([sigma_m_s**2] * 3 + [1e-4] * 3)
    gt_t = np.round(gt.t_s * 1e9).astype(np.int64)
    with LogWriter(dst, robot) as w:
        edges = np.arange(t_imu[0], t_imu[-1] + 1_000_000_001, 1_000_000_000)
        for lo, hi in zip(edges[:-1], edges[1:], strict=True):
            s = (t_imu >= lo) & (t_imu < hi)
            if s.any():
                w.write_imu_batch(t_imu[s], g[s], a[s])
            s = (gt_t >= lo) & (gt_t < hi)
            if s.any():
                w.write_pose_batch(gt_t[s], gt.quat_wxyz[s], gt.p_WB[s])
            for i in np.flatnonzero((tw_t >= lo) & (tw_t < hi)):
                w.write(TwistMeasurement(int(tw_t[i]), v_B[i], w_B[i], cov))
