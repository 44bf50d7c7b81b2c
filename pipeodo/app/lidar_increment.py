"""A KISS-ICP increment of the LiDAR, with its information, expressed in the body frame."""

from __future__ import annotations

import numpy as np


def _se3_inv(T: np.ndarray) -> np.ndarray:
    Ti = np.eye(4)
    Ti[:3, :3] = T[:3, :3].T
    Ti[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return Ti


def increment_to_body(T_L0L1: np.ndarray, info_L: np.ndarray, cov_L: np.ndarray, T_BL: np.ndarray):
    """An increment of the LiDAR (T_L0L1, information / covariance over [dtheta, dp_L0]) -> B.

    ``T_B0B1 = T_BL T_L0L1 T_LB``. The error maps linearly: a right perturbation
    ``xi_B = [dtheta_B, dp_B]`` of T_B0B1 gives ``dtheta_L = R_LB dtheta_B`` and
    ``dp_L = R_LB (dp_B + R_B0B1 [t_BL]x ... )``; the exact Jacobian J (xi_L = J xi_B) is taken
    by central differences (6 evaluations, negligible), information_B = J^T info_L J.
    """
    from pipeodo.core.lie import so3_exp, so3_log

    T_LB = _se3_inv(T_BL)
    T_B = T_BL @ T_L0L1 @ T_LB

    def to_L(xi):
        Tb = T_B.copy()
        Tb[:3, :3] = T_B[:3, :3] @ so3_exp(xi[:3])
        Tb[:3, 3] = T_B[:3, 3] + xi[3:]
        Tl = T_LB @ Tb @ T_BL
        return np.concatenate([so3_log(T_L0L1[:3, :3].T @ Tl[:3, :3]), Tl[:3, 3] - T_L0L1[:3, 3]])

    h = 1e-6
    J = np.zeros((6, 6))
    for j in range(6):
        e = np.zeros(6)
        e[j] = h
        J[:, j] = (to_L(e) - to_L(-e)) / (2 * h)
    Ji = np.linalg.inv(J)
    return T_B, J.T @ info_L @ J, Ji @ cov_L @ Ji.T
