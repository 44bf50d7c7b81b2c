"""IMU propagation: owns the IMU buffer, integrates it with the compiled
:func:`fusion.propagation.propagate`, and prunes what no snapshot can need any more.

As OpenVINS's Propagator: the estimator hands it samples and asks for the state at a time; the
index ``k`` of the last sample integrated is part of every rewind snapshot.

Lever arm. The state is T_WB of the body B; the buffered samples are in B's axes (the estimator
rotates them with R_BI) but measured at the IMU point ``t_BI``. With a non-zero lever arm the
state is shifted to the IMU point before the kernel runs and back after it (:mod:`fusion.lever_arm`):
``p_I = p_B + R t_BI``, ``v_I = v_B + R (w x t_BI)`` with ``w`` the bias-corrected rate at each
end; the kernel's trajectory rows are converted back to B. A zero lever arm does no shift at all.
"""

from __future__ import annotations

import numpy as np

from fusion import lever_arm, propagation
from fusion.imu_buffer import ImuBuffer
from fusion.state import Layout

from pipeodo.core.health_config import HealthConfig, SourceMonitorConfig

_EMPTY_T = np.empty(0)
_EMPTY_X = np.empty((0, 7))
KEEP_BEFORE_SNAPSHOT_S = 1.0  # samples kept before the oldest snapshot when the buffer compacts


def imu_gap_s(rate_hz: float, monitor: SourceMonitorConfig | None = None) -> float:
    """An interval between samples longer than this is a gap (bridged, not integrated):
    ``max(gap_periods / rate, gap_min_s)`` of the robot's ``[health.estimator]`` thresholds."""
    cfg = monitor if monitor is not None else HealthConfig().estimator
    return max(cfg.gap_periods * (1.0 / rate_hz), cfg.gap_min_s)


def body_rate_at(buffer: ImuBuffer, t: float, x) -> np.ndarray:
    """The bias-corrected angular rate ``w_B = w_m(t) - b_g`` (rad/s, B) at t, on the kernel's signal
    model: linear between buffered samples, the nearest sample held outside them; zeros if empty."""
    n = buffer.n
    if n == 0:
        return np.zeros(3)
    bt, g = buffer.t, buffer.g
    if t <= bt[0]:
        w = g[0].copy()
    elif t >= bt[n - 1]:
        w = g[n - 1].copy()
    else:
        i = int(np.searchsorted(bt[:n], t, side="right")) - 1
        u = (t - bt[i]) / (bt[i + 1] - bt[i])
        w = g[i] + u * (g[i + 1] - g[i])
    return w - x[Layout.nominal_b_g]


class Propagator:
    """IMU buffer + integration for one filter. imu: :class:`pipeodo.core.config` IMU section."""

    def __init__(self, imu, layout: Layout, *, per_sample: bool, monitor: SourceMonitorConfig | None = None):
        self.buffer = ImuBuffer()
        self.dt = 1.0 / imu.rate_hz
        self.gap_s = imu_gap_s(imu.rate_hz, monitor)
        self.q = propagation.noise_densities(imu)
        # crawler motion across an IMU gap: 0.5 rad/s/sqrt(s) turn, 0.5 m/s^2/sqrt(s) accel
        self.gap_q = np.array([0.5 ** 2, 0.5 ** 2])
        self.per_sample = per_sample
        self.ika = layout.nominal_k_a
        self.eka = layout.k_a.start if layout.accel_scale else -1
        self.k = 0  # index of the last sample integrated
        t_BI = np.asarray(imu.T_BI.translation_m, dtype=np.float64)
        self.t_BI: np.ndarray | None = t_BI if np.any(t_BI != 0.0) else None  # None: no lever arm

    def rate_at(self, t: float, x) -> np.ndarray:
        """The bias-corrected angular rate w_B at t: :func:`body_rate_at` on this buffer."""
        return body_rate_at(self.buffer, t, x)

    def _run(self, x, P, t0: float, t1: float, rec_t, rec_x, n_rec: int) -> int:
        """The kernel from t0 to t1 (shifted to the IMU point and back with a lever arm); new n_rec."""
        b = self.buffer
        arm = self.t_BI
        if arm is not None:
            lever_arm.to_imu_point(x, P, arm, self.rate_at(t0, x))
        n0 = n_rec
        self.k, n_rec = propagation.propagate(
            x, P, t0, t1, b.t, b.g, b.a, self.k, b.n, self.q, self.gap_s, self.gap_q, self.per_sample,
            rec_t, rec_x, n_rec, self.ika, self.eka,
        )
        if arm is not None:
            lever_arm.to_body(x, P, arm, self.rate_at(t1, x))
            lever_arm.rows_to_body(rec_x[n0:n_rec], arm)
        return n_rec

    def propagate(self, x, P, t0: float, t1: float, rec_t=_EMPTY_T, rec_x=_EMPTY_X, n_rec: int = 0) -> int:
        """Integrate (x, P) in place from t0 to t1, writing trajectory rows from n_rec; new n_rec."""
        return self._run(x, P, t0, t1, rec_t, rec_x, n_rec)

    def predict(self, x, P, t0: float, t1: float):
        """(x, P) at t1 >= t0, by propagating copies (the filter itself is not touched)."""
        x, P = x.copy(), P.copy()
        if t1 > t0:
            k = self.k
            self._run(x, P, t0, t1, _EMPTY_T, _EMPTY_X, 0)
            self.k = k
        return x, P

    def pose_ahead(self, x, P, t0: float, t1: float):
        """(R_WB, p_WB, cov6 over [dtheta, dp]) predicted at t1 >= t0 (copies)."""
        x, P = self.predict(x, P, t0, t1)
        return x[Layout.nominal_R].reshape(3, 3).copy(), x[Layout.nominal_p].copy(), P[Layout.pose, Layout.pose].copy()

    def append(self, t: float, vals, oldest_needed_s) -> int:
        """Store a sample after the newest (vals: gyro xyz, accel xyz); its index. A full buffer
        first makes room (``oldest_needed_s()``: the oldest time still needed)."""
        if self.buffer.full:
            self.make_room(oldest_needed_s())
        return self.buffer.append(t, *vals)

    def insert(self, t: float, vals, oldest_needed_s) -> bool:
        """Store a late sample in time order; False if a sample with its stamp is buffered."""
        b = self.buffer
        i = b.position(t)
        if b.has_stamp_at(i, t):
            return False
        if b.full:
            self.make_room(oldest_needed_s())
            i = b.position(t)
        b.insert(i, t, *vals)
        return True

    def make_room(self, t_oldest_needed: float) -> None:
        """The buffer is full: drop the samples older than ``t_oldest_needed`` minus a margin if
        that frees more than half of it, else double it."""
        b = self.buffer
        n = b.n
        drop = int(np.searchsorted(b.t[:n], t_oldest_needed - KEEP_BEFORE_SNAPSHOT_S)) - 2
        if drop > n // 2:
            b.drop_front(drop)
            self.k = max(0, self.k - drop)
            return
        b.grow()

    def window_start(self, t: float, i1: int) -> int:
        """Index of the first sample at or after t among the first i1."""
        return int(np.searchsorted(self.buffer.t[:i1], t))
