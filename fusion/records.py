"""Records and queries of the estimate: a trajectory row (t, p_WB, quat_wxyz) at every IMU sample
time reached, an odometry row (pose, 6x6 covariance, v_W and its covariance) at every fused
encoder / twist / visual-velocity time; poses and relative motions in the past from them.

Row numbers are absolute through ``rec_base`` / ``odo_base``: :meth:`Records.forget` drops old
rows for flat memory in long live runs.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from fusion._so3 import mat_to_quat_wxyz
from fusion.errors import EstimatorError
from fusion.sigma_points import make_spd
from fusion.state import Layout
from pipeodo.core.lie import hat, quat_wxyz_to_R, so3_exp, so3_log

ODO_COLS = 1 + 3 + 4 + 36 + 3 + 9  # t, p, q, cov6, v, vcov
_POSE = Layout.pose
_V = Layout.v


class Records:
    """Trajectory rows ``rec_t[:n_rec]``, ``rec_x[:n_rec]`` (p, quat_wxyz) and odometry rows
    ``odo[:n_odo]`` (:data:`ODO_COLS` columns); nothing is kept when ``enabled`` is False."""

    def __init__(self, enabled: bool = True):
        self.enabled = enabled
        self.rec_t = np.empty(1 << 15)
        self.rec_x = np.empty((1 << 15, 7))
        self.n_rec = 0
        self.odo = np.empty((1 << 13, ODO_COLS))
        self.n_odo = 0
        # absolute row numbers of rec/odo row 0 (rows before them were dropped by forget)
        self.rec_base = 0
        self.odo_base = 0

    # -- writing ------------------------------------------------------------------------------
    def reserve(self, need: int) -> None:
        """Room for ``need`` more trajectory rows."""
        cap = self.rec_t.shape[0]
        if self.n_rec + need <= cap:
            return
        while cap < self.n_rec + need:
            cap *= 2
        t = np.empty(cap)
        x = np.empty((cap, 7))
        t[: self.n_rec] = self.rec_t[: self.n_rec]
        x[: self.n_rec] = self.rec_x[: self.n_rec]
        self.rec_t, self.rec_x = t, x

    def trajectory_row(self, t: float, x: np.ndarray) -> None:
        if not self.enabled:
            return
        self.reserve(1)
        n = self.n_rec
        self.rec_t[n] = t
        self.rec_x[n, 0:3] = x[Layout.nominal_p]
        mat_to_quat_wxyz(x[Layout.nominal_R].reshape(3, 3), self.rec_x[n, 3:7])
        self.n_rec = n + 1

    def odometry_row(self, t: float, x: np.ndarray, P: np.ndarray) -> None:
        if not self.enabled:
            return
        if self.n_odo == self.odo.shape[0]:
            new = np.empty((2 * self.odo.shape[0], ODO_COLS))
            new[: self.n_odo] = self.odo[: self.n_odo]
            self.odo = new
        r = self.odo[self.n_odo]
        r[0] = t
        r[1:4] = x[Layout.nominal_p]
        mat_to_quat_wxyz(x[Layout.nominal_R].reshape(3, 3), r[4:8])
        r[8:44] = P[_POSE, _POSE].ravel()
        r[44:47] = x[Layout.nominal_v]
        r[47:56] = P[_V, _V].ravel()
        self.n_odo += 1

    def truncate(self, n_rec: int, n_odo: int) -> None:
        """Back to at most these row counts (a rewind rewrites the rows after its snapshot)."""
        self.n_rec, self.n_odo = min(n_rec, self.n_rec), min(n_odo, self.n_odo)

    def forget(self, cut_s: float, queue, min_rows: int, t0_ns: int, on_drop=None) -> None:
        """Drop the rows before ``cut_s``, but none that a snapshot in ``queue``
        (:class:`fusion.queue.MeasurementQueue`) can return to, once at least ``min_rows``
        trajectory rows can go (amortised). ``on_drop(t_ns, p_WB, quat_wxyz, odometry)`` first
        receives the rows about to go (as :meth:`trajectory_arrays` and :meth:`odometry_arrays`
        give them): final rows, which no rewind can change, e.g. to stream them to disk. The
        snapshots' row numbers are shifted with the rows."""
        snaps = [s for _, _, s in queue.snapshots()]
        dr = min([int(np.searchsorted(self.rec_t[: self.n_rec], cut_s))] + [s.n_rec for s in snaps])
        do = min([int(np.searchsorted(self.odo[: self.n_odo, 0], cut_s))] + [s.n_odo for s in snaps])
        if dr < min_rows:
            return
        if on_drop is not None:
            t_ns, p, q = self.trajectory_arrays(t0_ns)
            odo = self.odometry_arrays(t0_ns)
            on_drop(t_ns[:dr], p[:dr], q[:dr], {k: v[:do] for k, v in odo.items()})
        n_r, n_o = self.n_rec - dr, self.n_odo - do
        self.rec_t[:n_r] = self.rec_t[dr : self.n_rec]
        self.rec_x[:n_r] = self.rec_x[dr : self.n_rec]
        self.odo[:n_o] = self.odo[do : self.n_odo]
        self.n_rec, self.n_odo = n_r, n_o
        self.rec_base += dr
        self.odo_base += do
        queue.map_snapshots(lambda s: replace(s, n_rec=s.n_rec - dr, n_odo=s.n_odo - do))

    # -- reading ------------------------------------------------------------------------------
    def trajectory_arrays(self, t0_ns: int):
        """(t_ns (N,), p_WB (N, 3), quat_wxyz (N, 4))."""
        n = self.n_rec
        t_ns = t0_ns + np.round(self.rec_t[:n] * 1e9).astype(np.int64)
        return t_ns, self.rec_x[:n, 0:3].copy(), self.rec_x[:n, 3:7].copy()

    def odometry_arrays(self, t0_ns: int) -> dict:
        """Odometry rows: t_ns, p_WB, quat_wxyz, cov6, v_W, v_cov."""
        n = self.n_odo
        o = self.odo[:n]
        return {
            "t_ns": t0_ns + np.round(o[:, 0] * 1e9).astype(np.int64),
            "p_WB": o[:, 1:4].copy(),
            "quat_wxyz": o[:, 4:8].copy(),
            "cov6": o[:, 8:44].reshape(n, 6, 6).copy(),
            "v_W": o[:, 44:47].copy(),
            "v_cov": o[:, 47:56].reshape(n, 3, 3).copy(),
        }

    def pose_cov_at(self, t: float, P_now: np.ndarray):
        """(R_WB, p_WB, cov6) at a past time t (s): the trajectory rows interpolated on SE(3)'s
        parts, the covariance of the last odometry row at or before t (else ``P_now``'s)."""
        if not self.enabled or self.n_rec == 0:
            raise EstimatorError(f"pose at t={t:.6f} s is in the past and the estimator does not record (record=False)")
        rt = self.rec_t[: self.n_rec]
        if t < rt[0] - 1e-9:
            raise EstimatorError(f"pose at t={t:.6f} s precedes the start of the estimate ({rt[0]:.6f} s)")
        if self.n_rec > 1:
            i = int(np.clip(np.searchsorted(rt, t), 1, self.n_rec - 1))
            t0, t1 = rt[i - 1], rt[i]
            u = 0.0 if t1 <= t0 else float(np.clip((t - t0) / (t1 - t0), 0.0, 1.0))
            R0 = quat_wxyz_to_R(self.rec_x[i - 1, 3:7])
            R1 = quat_wxyz_to_R(self.rec_x[i, 3:7])
            R = R0 @ so3_exp(u * so3_log(R0.T @ R1))
            p = (1 - u) * self.rec_x[i - 1, 0:3] + u * self.rec_x[i, 0:3]
        else:
            R = quat_wxyz_to_R(self.rec_x[0, 3:7])
            p = self.rec_x[0, 0:3].copy()
        if self.n_odo:
            j = int(np.clip(np.searchsorted(self.odo[: self.n_odo, 0], t, side="right") - 1, 0, self.n_odo - 1))
            cov = self.odo[j, 8:44].reshape(6, 6).copy()
        else:
            cov = P_now[_POSE, _POSE].copy()
        return R, p, cov


def relative_motion(R0, p0, S0, R1, p1, S1):
    """(T_B0B1 (4, 4), cov6 over [dtheta, dp] of the relative pose, dp in B0) of two poses with
    their covariances. With ``xi_1 = B xi_0 + C xi_rel`` (first order, xi_rel independent of
    xi_0), ``Sigma_rel = C^-1 (Sigma_1 - B Sigma_0 B^T) C^-T``, projected to the nearest SPD matrix.
    """
    dR = R0.T @ R1
    dp = R0.T @ (p1 - p0)
    T = np.eye(4)
    T[:3, :3] = dR
    T[:3, 3] = dp
    B = np.zeros((6, 6))
    B[:3, :3] = dR.T
    B[3:, :3] = -R0 @ hat(dp)
    B[3:, 3:] = np.eye(3)
    Ci = np.zeros((6, 6))
    Ci[:3, :3] = np.eye(3)
    Ci[3:, 3:] = R0.T
    S = Ci @ (S1 - B @ S0 @ B.T) @ Ci.T
    return T, make_spd(S, floor=1e-12)


def state_summary(x: np.ndarray, P: np.ndarray, layout: Layout) -> dict:
    """Biases and speed-sensor scales (with the scales' sigmas) of a state, as lists for JSON; the
    wheel-odometry scale (true / reported speed) only when the state carries it."""
    out = {
        "b_g": x[layout.nominal_b_g].tolist(),
        "b_a": x[layout.nominal_b_a].tolist(),
        "encoder_scale": x[layout.nominal_scale].tolist(),
        "sigma_encoder_scale": np.sqrt(np.diag(P)[layout.scale]).tolist(),
    }
    if layout.wheel_scale:
        out["wheel_odometry_scale"] = float(x[layout.nominal_wheel_scale])
        out["sigma_wheel_odometry_scale"] = float(np.sqrt(P[layout.wheel_scale_index, layout.wheel_scale_index]))
    return out
