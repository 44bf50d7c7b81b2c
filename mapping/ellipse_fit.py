"""Ellipse fits in the laser plane: Fitzgibbon's direct fit (Halir-Flusser form), the conic's
centre, axes and angle, and the geometric (Sampson-distance) refinement by Gauss-Newton.
:mod:`mapping.circle_fit` explains what an ellipse of the laser ring tells (tilt, ovality).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapping.least_squares import FitError, check_plane_xy, gauss_newton, lsq_cov


@dataclass(frozen=True, slots=True)
class EllipseFit:
    centre: np.ndarray  # (2,)
    semi_major: float
    semi_minor: float
    angle: float  # orientation of the major axis against plane axis e1, rad in (-pi/2, pi/2]
    cov: np.ndarray  # (5, 5) over (cx, cy, a, b, angle)
    rms: float


def fit_ellipse_direct(xy) -> np.ndarray:
    """Fitzgibbon's direct least-squares ellipse (Halir-Flusser form).

    Returns the conic (A, B, C, D, E, F) of ``A x^2 + B xy + C y^2 + D x + E y + F = 0``.
    """
    xy = check_plane_xy(xy, 5)
    m = xy.mean(axis=0)
    s = float(np.sqrt(((xy - m) ** 2).sum(axis=1).mean())) or 1.0
    x, y = ((xy - m) / s).T
    D1 = np.column_stack([x * x, x * y, y * y])
    D2 = np.column_stack([x, y, np.ones_like(x)])
    S1, S2, S3 = D1.T @ D1, D1.T @ D2, D2.T @ D2
    try:
        T = -np.linalg.solve(S3, S2.T)
    except np.linalg.LinAlgError:
        raise FitError("ring fit: degenerate point set for an ellipse") from None
    M = S1 + S2 @ T
    M = np.array([M[2] / 2, -M[1], M[0] / 2])
    w, V = np.linalg.eig(M)
    V = np.real(V)
    cond = 4 * V[0] * V[2] - V[1] ** 2
    pos = np.flatnonzero(cond > 0)
    if pos.size == 0:
        raise FitError("ring fit: the points do not define an ellipse")
    a1 = V[:, pos[0]]
    A, B, C = a1
    Dn, En, Fn = T @ a1
    # undo the normalisation x_n = (x - m) / s
    mx, my = m
    D = Dn / s - 2 * A * mx / s**2 - B * my / s**2
    E = En / s - 2 * C * my / s**2 - B * mx / s**2
    F = Fn + (A * mx * mx + B * mx * my + C * my * my) / s**2 - (Dn * mx + En * my) / s
    return np.array([A / s**2, B / s**2, C / s**2, D, E, F])


def conic_to_ellipse(conic) -> tuple[np.ndarray, float, float, float]:
    """Conic coefficients -> (centre (2,), semi_major, semi_minor, angle of the major axis)."""
    A, B, C, D, E, F = np.asarray(conic, dtype=np.float64)
    if A + C < 0:
        A, B, C, D, E, F = -A, -B, -C, -D, -E, -F
    M = np.array([[2 * A, B], [B, 2 * C]])
    try:
        centre = np.linalg.solve(M, [-D, -E])
    except np.linalg.LinAlgError:
        raise FitError("ring fit: conic has no centre (parabola)") from None
    F0 = F + 0.5 * (D * centre[0] + E * centre[1])
    lam, vec = np.linalg.eigh(np.array([[A, B / 2], [B / 2, C]]))
    if not (lam[0] > 0 and F0 < 0):
        raise FitError("ring fit: conic is not a real ellipse")
    a, b = np.sqrt(-F0 / lam[0]), np.sqrt(-F0 / lam[1])  # lam[0] smallest -> major axis
    u = vec[:, 0]
    return centre, float(a), float(b), _wrap_half_pi(float(np.arctan2(u[1], u[0])))


def _wrap_half_pi(t: float) -> float:
    t = (t + np.pi / 2) % np.pi - np.pi / 2
    return t if t > -np.pi / 2 else t + np.pi


def ellipse_residuals(params, xy) -> np.ndarray:
    """First-order orthogonal (Sampson) distances of points to the ellipse (cx, cy, a, b, angle)."""
    cx, cy, a, b, t = params
    c, s = np.cos(t), np.sin(t)
    dx, dy = xy[:, 0] - cx, xy[:, 1] - cy
    u, v = c * dx + s * dy, -s * dx + c * dy
    g = (u / a) ** 2 + (v / b) ** 2 - 1.0
    grad = 2.0 * np.hypot(u / (a * a), v / (b * b))
    return g / np.maximum(grad, 1e-300)


def fit_ellipse_geometric(xy, init=None, f_scale: float = 1e-3) -> EllipseFit:
    """Geometric ellipse fit started from ``init`` (centre, a, b, angle) or the direct fit."""
    xy = check_plane_xy(xy, 6)
    if init is None:
        init = conic_to_ellipse(fit_ellipse_direct(xy))
    centre, a, b, t = init
    if a - b < 1e-9 * a:  # near circle: the angle is free; keep the solve well posed
        b = a * (1 - 1e-6)
    p0 = np.array([centre[0], centre[1], a, b, t])
    res = gauss_newton(lambda p: ellipse_residuals(p, xy), p0, f_scale=f_scale)
    cx, cy, a, b, t = res.x
    cov, rms = lsq_cov(res, len(xy), res.fun)
    if b > a:  # keep a >= b: swap axes and turn the angle by 90 deg (and the covariance)
        a, b, t = b, a, t + np.pi / 2
        P = np.eye(5)[[0, 1, 3, 2, 4]]
        cov = P @ cov @ P.T
    return EllipseFit(np.array([cx, cy]), float(abs(a)), float(abs(b)), _wrap_half_pi(float(t)), cov, rms)
