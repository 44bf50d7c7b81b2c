"""Compiled SO(3) kernels (numba, cache=True) for the hot paths of the filter.

Same conventions as :mod:`pipeodo.core.lie` (right perturbation ``R = R_hat @ Exp(dtheta)``); these
are scalar (one rotation) versions so that numba loops over sigma points and IMU samples can
call them without allocation-heavy numpy broadcasting. Tested against :mod:`pipeodo.core.lie`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, inline="always")
def exp3(px, py, pz, out):
    """Write Exp([px, py, pz]) into the (3, 3) array ``out`` (Rodrigues, series near 0)."""
    t2 = px * px + py * py + pz * pz
    if t2 < 1e-8:
        A = 1.0 - t2 / 6.0 + t2 * t2 / 120.0
        B = 0.5 - t2 / 24.0 + t2 * t2 / 720.0
    else:
        t = math.sqrt(t2)
        A = math.sin(t) / t
        B = (1.0 - math.cos(t)) / t2
    out[0, 0] = 1.0 - B * (py * py + pz * pz)
    out[1, 1] = 1.0 - B * (px * px + pz * pz)
    out[2, 2] = 1.0 - B * (px * px + py * py)
    out[0, 1] = -A * pz + B * px * py
    out[1, 0] = A * pz + B * px * py
    out[0, 2] = A * py + B * px * pz
    out[2, 0] = -A * py + B * px * pz
    out[1, 2] = -A * px + B * py * pz
    out[2, 1] = A * px + B * py * pz


@njit(cache=True)
def log3(R, out):
    """Write Log(R) into ``out`` (3,); angle from atan2 (accurate near 0 and pi)."""
    wx = 0.5 * (R[2, 1] - R[1, 2])
    wy = 0.5 * (R[0, 2] - R[2, 0])
    wz = 0.5 * (R[1, 0] - R[0, 1])
    s = math.sqrt(wx * wx + wy * wy + wz * wz)
    c = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    theta = math.atan2(s, c)
    if theta < 1e-6:
        k = 1.0 + theta * theta / 6.0
        out[0] = k * wx
        out[1] = k * wy
        out[2] = k * wz
        return
    if theta < math.pi - 1e-3:
        k = theta / s
        out[0] = k * wx
        out[1] = k * wy
        out[2] = k * wz
        return
    # near pi: axis from the symmetric part
    best = 0
    d0 = R[0, 0]
    if R[1, 1] > d0:
        best = 1
        d0 = R[1, 1]
    if R[2, 2] > d0:
        best = 2
    ax = np.empty(3)
    for j in range(3):
        ax[j] = 0.5 * (R[best, j] + R[j, best])
    ax[best] -= c
    n = math.sqrt(ax[0] ** 2 + ax[1] ** 2 + ax[2] ** 2)
    sgn = 1.0
    if ax[0] * wx + ax[1] * wy + ax[2] * wz < 0:
        sgn = -1.0
    for j in range(3):
        out[j] = sgn * theta * ax[j] / n


@njit(cache=True)
def mat_to_quat_wxyz(R, out):
    """Rotation matrix -> unit quaternion (w, x, y, z), w >= 0 (Shepperd)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > R[0, 0] and tr > R[1, 1] and tr > R[2, 2]:
        s = 2.0 * math.sqrt(max(1.0 + tr, 1e-300))
        w = 0.25 * s
        x = (R[2, 1] - R[1, 2]) / s
        y = (R[0, 2] - R[2, 0]) / s
        z = (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(max(1.0 + R[0, 0] - R[1, 1] - R[2, 2], 1e-300))
        w = (R[2, 1] - R[1, 2]) / s
        x = 0.25 * s
        y = (R[0, 1] + R[1, 0]) / s
        z = (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(max(1.0 + R[1, 1] - R[0, 0] - R[2, 2], 1e-300))
        w = (R[0, 2] - R[2, 0]) / s
        x = (R[0, 1] + R[1, 0]) / s
        y = 0.25 * s
        z = (R[1, 2] + R[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(max(1.0 + R[2, 2] - R[0, 0] - R[1, 1], 1e-300))
        w = (R[1, 0] - R[0, 1]) / s
        x = (R[0, 2] + R[2, 0]) / s
        y = (R[1, 2] + R[2, 1]) / s
        z = 0.25 * s
    if w < 0:
        w, x, y, z = -w, -x, -y, -z
    n = math.sqrt(w * w + x * x + y * y + z * z)
    out[0] = w / n
    out[1] = x / n
    out[2] = y / n
    out[3] = z / n


@njit(cache=True)
def orthonormalise(R):
    """Re-orthonormalise R in place (Gram-Schmidt on rows; drift after long integration is ~1e-15)."""
    n0 = math.sqrt(R[0, 0] ** 2 + R[0, 1] ** 2 + R[0, 2] ** 2)
    for j in range(3):
        R[0, j] /= n0
    d = R[0, 0] * R[1, 0] + R[0, 1] * R[1, 1] + R[0, 2] * R[1, 2]
    for j in range(3):
        R[1, j] -= d * R[0, j]
    n1 = math.sqrt(R[1, 0] ** 2 + R[1, 1] ** 2 + R[1, 2] ** 2)
    for j in range(3):
        R[1, j] /= n1
    R[2, 0] = R[0, 1] * R[1, 2] - R[0, 2] * R[1, 1]
    R[2, 1] = R[0, 2] * R[1, 0] - R[0, 0] * R[1, 2]
    R[2, 2] = R[0, 0] * R[1, 1] - R[0, 1] * R[1, 0]
