"""On-manifold IMU preintegration between two keyframes (Forster et al., TRO 2017).

Between keyframes i and j (times t_i < t_j) the IMU samples are summarised, for a bias
linearisation point (b_g0, b_a0), by

    dR_ij = prod Exp((w_k - b_g0) dt_k)
    dv_ij = sum dR_ik (f_k - b_a0) dt_k
    dp_ij = sum dv_ik dt_k + 1/2 dR_ik (f_k - b_a0) dt_k^2

so that (right perturbation, W z up, g_W = (0, 0, -9.80665), as :mod:`fusion.state`)

    R_j = R_i dR_ij,   v_j = v_i + g dt + R_i dv_ij,   p_j = p_i + v_i dt + g dt^2 / 2 + R_i dp_ij.

Signal model as :mod:`fusion.propagation`: linear between samples, each piece integrated with
its midpoint value (the increments of rotation used for the velocity and position pieces are
taken at the middle of the piece), the nearest sample held before the first / after the last.

Alongside, the first-order Jacobians of the deltas with respect to the biases
(``J_R_bg``, ``J_v_bg``, ``J_v_ba``, ``J_p_bg``, ``J_p_ba``) for the bias correction
``dR(b) = dR Exp(J_R_bg (b_g - b_g0))``, ``dv(b) = dv + J_v_bg db_g + J_v_ba db_a`` (same for p),
and the 9x9 covariance of the delta errors ordered ``[dtheta, dv, dp]`` from the white gyro
and accelerometer noise densities (continuous-time, per sqrt(Hz)): per piece,
``Sigma <- A Sigma A^T + B_g (sigma_g^2 / dt) B_g^T + B_a (sigma_a^2 / dt) B_a^T`` with
``B_g = [Jr(w dt) dt; 0; 0]``, ``B_a = [0; dR dt; dR dt^2 / 2]`` (Forster, eq. 62-63: the
mean of white noise of density sigma over a piece of length dt has variance sigma^2 / dt).

Everything runs in one numba call per keyframe interval.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from fusion._so3 import exp3
from pipeodo.core.errors import PipeodoError


class PreintegrationError(PipeodoError):
    """The IMU samples cannot cover a keyframe interval."""


@njit(cache=True, inline="always")
def _jr(px, py, pz, out):
    """Right Jacobian of SO(3) at [px, py, pz] into out (3, 3)."""
    t2 = px * px + py * py + pz * pz
    if t2 < 1e-8:
        B = 0.5 - t2 / 24.0
        C = 1.0 / 6.0 - t2 / 120.0
    else:
        t = np.sqrt(t2)
        B = (1.0 - np.cos(t)) / t2
        C = (t - np.sin(t)) / (t2 * t)
    # I - B K + C K^2, K = hat(p); K^2 = p p^T - t2 I
    out[0, 0] = 1.0 + C * (px * px - t2)
    out[1, 1] = 1.0 + C * (py * py - t2)
    out[2, 2] = 1.0 + C * (pz * pz - t2)
    out[0, 1] = B * pz + C * px * py
    out[1, 0] = -B * pz + C * px * py
    out[0, 2] = -B * py + C * px * pz
    out[2, 0] = B * py + C * px * pz
    out[1, 2] = B * px + C * py * pz
    out[2, 1] = -B * px + C * py * pz


# numba kernel over 80 lines: one loop over the pieces; split, its parts would pass state arrays by the dozen
@njit(cache=True)
def _preintegrate(it, ig, ia, t0, t1, bg, ba, sg2, sa2, out_R, out_v, out_p, J, cov):
    """Kernel: fills out_R (3,3), out_v, out_p (3,), J (5,3,3) = [R_bg, v_bg, v_ba, p_bg, p_ba],
    cov (9,9). Returns the number of pieces integrated."""
    n = it.shape[0]
    dR = np.eye(3)
    dv = np.zeros(3)
    dp = np.zeros(3)
    JRg = np.zeros((3, 3))
    Jvg = np.zeros((3, 3))
    Jva = np.zeros((3, 3))
    Jpg = np.zeros((3, 3))
    Jpa = np.zeros((3, 3))
    S = np.zeros((9, 9))
    E = np.empty((3, 3))
    Eh = np.empty((3, 3))
    Jr = np.empty((3, 3))
    Jh = np.empty((3, 3))
    A = np.zeros((9, 9))
    Bg = np.zeros((9, 3))
    Ba = np.zeros((9, 3))
    Ra = np.empty((3, 3))
    k = 0
    while k + 1 < n and it[k + 1] <= t0:
        k += 1
    t = t0
    pieces = 0
    while t < t1 - 1e-12:
        if t < it[0]:
            tb = min(t1, it[0])
            w = ig[0].copy()
            f = ia[0].copy()
        elif k + 1 < n:
            tb = min(t1, it[k + 1])
            u = (0.5 * (t + tb) - it[k]) / (it[k + 1] - it[k])
            w = ig[k] + u * (ig[k + 1] - ig[k])
            f = ia[k] + u * (ia[k + 1] - ia[k])
        else:
            tb = t1
            w = ig[n - 1].copy()
            f = ia[n - 1].copy()
        dt = tb - t
        w = w - bg
        f = f - ba
        exp3(0.5 * w[0] * dt, 0.5 * w[1] * dt, 0.5 * w[2] * dt, Eh)
        exp3(w[0] * dt, w[1] * dt, w[2] * dt, E)
        _jr(w[0] * dt, w[1] * dt, w[2] * dt, Jr)
        Rm = dR @ Eh
        a = Rm @ f
        # Rm @ hat(f)
        for r in range(3):
            Ra[r, 0] = Rm[r, 1] * f[2] - Rm[r, 2] * f[1]
            Ra[r, 1] = -Rm[r, 0] * f[2] + Rm[r, 2] * f[0]
            Ra[r, 2] = Rm[r, 0] * f[1] - Rm[r, 1] * f[0]
        h = 0.5 * dt * dt
        # covariance (errors at the start of the piece)
        A[:, :] = 0.0
        Bg[:, :] = 0.0
        Ba[:, :] = 0.0
        for r in range(3):
            for c in range(3):
                A[r, c] = E[c, r]
                A[3 + r, c] = -Ra[r, c] * dt
                A[6 + r, c] = -Ra[r, c] * h
                Bg[r, c] = Jr[r, c] * dt
                Ba[3 + r, c] = Rm[r, c] * dt
                Ba[6 + r, c] = Rm[r, c] * h
            A[3 + r, 3 + r] = 1.0
            A[6 + r, 6 + r] = 1.0
            A[6 + r, 3 + r] = dt
        S = A @ S @ A.T + (sg2 / dt) * (Bg @ Bg.T) + (sa2 / dt) * (Ba @ Ba.T)
        # bias Jacobians (p before v before R: each uses the previous values)
        # the mid-piece rotation dR Exp(w dt / 2) depends on b_g through J_R_bg at mid-piece
        _jr(0.5 * w[0] * dt, 0.5 * w[1] * dt, 0.5 * w[2] * dt, Jh)
        RaJ = Ra @ (Eh.T @ JRg - (0.5 * dt) * Jh)
        Jpa = Jpa + Jva * dt - h * Rm
        Jpg = Jpg + Jvg * dt - h * RaJ
        Jva = Jva - dt * Rm
        Jvg = Jvg - dt * RaJ
        JRg = E.T @ JRg - Jr * dt
        # deltas
        dp = dp + dv * dt + h * a
        dv = dv + a * dt
        dR = dR @ E
        t = tb
        pieces += 1
        if t >= it[0] and k + 1 < n and t >= it[k + 1]:
            k += 1
    out_R[:, :] = dR
    out_v[:] = dv
    out_p[:] = dp
    J[0] = JRg
    J[1] = Jvg
    J[2] = Jva
    J[3] = Jpg
    J[4] = Jpa
    cov[:, :] = 0.5 * (S + S.T)
    return pieces


@dataclass(frozen=True, slots=True)
class Preintegrated:
    """IMU deltas between two keyframes, with bias Jacobians and their 9x9 covariance.

    ``cov`` is over ``[dtheta, dv, dp]``; ``b_g0``, ``b_a0`` the bias linearisation point.
    """

    dt: float
    dR: np.ndarray
    dv: np.ndarray
    dp: np.ndarray
    J_R_bg: np.ndarray
    J_v_bg: np.ndarray
    J_v_ba: np.ndarray
    J_p_bg: np.ndarray
    J_p_ba: np.ndarray
    cov: np.ndarray
    b_g0: np.ndarray
    b_a0: np.ndarray

    def corrected(self, b_g, b_a):
        """(dR, dv, dp) corrected to first order for biases (b_g, b_a)."""
        from pipeodo.core.lie import so3_exp

        dbg = np.asarray(b_g, dtype=float) - self.b_g0
        dba = np.asarray(b_a, dtype=float) - self.b_a0
        dR = self.dR @ so3_exp(self.J_R_bg @ dbg)
        dv = self.dv + self.J_v_bg @ dbg + self.J_v_ba @ dba
        dp = self.dp + self.J_p_bg @ dbg + self.J_p_ba @ dba
        return dR, dv, dp


def preintegrate(t_s, gyro_B, accel_B, t0_s: float, t1_s: float, b_g, b_a, sigma_g: float,
                 sigma_a: float) -> Preintegrated:
    """Preintegrate IMU samples (t_s (N,), gyro_B (N, 3) rad/s, accel_B (N, 3) m/s^2) over [t0_s, t1_s].

    sigma_g, sigma_a: white-noise densities (rad/s/sqrt(Hz), m/s^2/sqrt(Hz)).
    """
    t = np.ascontiguousarray(t_s, dtype=np.float64)
    g = np.ascontiguousarray(gyro_B, dtype=np.float64).reshape(-1, 3)
    a = np.ascontiguousarray(accel_B, dtype=np.float64).reshape(-1, 3)
    if t.shape[0] == 0 or g.shape[0] != t.shape[0] or a.shape[0] != t.shape[0]:
        raise PreintegrationError(
            f"IMU samples: expected matching non-empty t (N,), gyro (N, 3), accel (N, 3); "
            f"got {t.shape}, {g.shape}, {a.shape}"
        )
    if not t1_s > t0_s:
        raise PreintegrationError(f"keyframe interval: expected t1 > t0, got t0={t0_s!r} s, t1={t1_s!r} s")
    bg = np.asarray(b_g, dtype=np.float64).copy()
    ba = np.asarray(b_a, dtype=np.float64).copy()
    dR = np.empty((3, 3))
    dv = np.empty(3)
    dp = np.empty(3)
    J = np.empty((5, 3, 3))
    cov = np.empty((9, 9))
    _preintegrate(t, g, a, float(t0_s), float(t1_s), bg, ba, sigma_g ** 2, sigma_a ** 2, dR, dv, dp, J, cov)
    return Preintegrated(float(t1_s - t0_s), dR, dv, dp, J[0].copy(), J[1].copy(), J[2].copy(), J[3].copy(),
                         J[4].copy(), cov, bg, ba)
