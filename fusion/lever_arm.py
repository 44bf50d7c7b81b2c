"""The IMU lever arm: the state of the body B shifted to the IMU point and back, with its covariance.

The IMU at ``t_BI`` (in B) moves rigidly with B (right perturbation ``R = R_hat Exp(dtheta)``,
``w = w_m - b_g`` the bias-corrected body rate):

    p_I = p_B + R t_BI                 dp_I = dp_B - R [t_BI]x dtheta
    v_I = v_B + R (w x t_BI)           dv_I = dv_B - R [w x t_BI]x dtheta + R [t_BI]x db_g

and the inverse shift with the opposite signs. Attitude, biases and every other state are the same
for B and I. The propagator integrates the IMU point (where the specific force is measured) between
the two shifts, so no angular acceleration is differenced; tests/fusion/test_frames.py checks the
Jacobians against finite differences of the shifts.
"""

from __future__ import annotations

import numpy as np

from fusion.state import EBG, EP, ETH, EV, NP, NR, NV


def _hat(a: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def shift_jacobian(R_WB: np.ndarray, t_BI: np.ndarray, w_B: np.ndarray, n: int, sign: float) -> np.ndarray:
    """J (n x n) of the error state of the shifted state against the unshifted one; ``sign`` +1 for
    B -> I (:func:`to_imu_point`), -1 for I -> B (:func:`to_body`)."""
    J = np.eye(n)
    A = R_WB @ _hat(t_BI)
    J[EP:EP + 3, ETH:ETH + 3] = -sign * A
    J[EV:EV + 3, ETH:ETH + 3] = -sign * (R_WB @ _hat(np.cross(w_B, t_BI)))
    J[EV:EV + 3, EBG:EBG + 3] = sign * A
    return J


def _shift(x: np.ndarray, P: np.ndarray, t_BI: np.ndarray, w_B: np.ndarray, sign: float) -> None:
    R = x[NR:NR + 9].reshape(3, 3)
    J = shift_jacobian(R, t_BI, w_B, P.shape[0], sign)
    x[NP:NP + 3] += sign * (R @ t_BI)
    x[NV:NV + 3] += sign * (R @ np.cross(w_B, t_BI))
    JP = J @ P @ J.T
    P[:, :] = 0.5 * (JP + JP.T)


def to_imu_point(x: np.ndarray, P: np.ndarray, t_BI: np.ndarray, w_B: np.ndarray) -> None:
    """In place: (x, P) of B -> (x, P) of the IMU point (position and velocity of I, same attitude)."""
    _shift(x, P, t_BI, w_B, 1.0)


def to_body(x: np.ndarray, P: np.ndarray, t_BI: np.ndarray, w_B: np.ndarray) -> None:
    """In place: (x, P) of the IMU point -> (x, P) of B (the inverse of :func:`to_imu_point`)."""
    _shift(x, P, t_BI, w_B, -1.0)


def rows_to_body(rows: np.ndarray, t_BI: np.ndarray) -> None:
    """Trajectory rows ``(p_WI, quat_wxyz)`` (m, 7) -> ``(p_WB, quat_wxyz)`` in place: p -= R(q) t_BI."""
    if rows.shape[0] == 0:
        return
    w = rows[:, 3:4]
    u = rows[:, 4:7]
    t = np.broadcast_to(t_BI, u.shape)
    c = np.cross(u, t)
    rows[:, 0:3] -= t + 2.0 * w * c + 2.0 * np.cross(u, c)
