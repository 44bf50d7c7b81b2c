"""What the plane and cylinder fits share: :class:`FitError`, the plane-point check, a small dense
Levenberg-damped Gauss-Newton with Huber weights (:func:`gauss_newton`) and the covariance of its
solution (:func:`lsq_cov`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeodo.core.errors import PipeodoError


class FitError(PipeodoError):
    """A geometric fit got unusable input (wrong shape, too few points, degenerate)."""


def check_plane_xy(xy, min_points: int) -> np.ndarray:
    """``xy`` as a float (N, 2) array of finite plane coordinates with N >= ``min_points``, else FitError."""
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise FitError(f"ring fit: expected (N, 2) plane coordinates, got shape {xy.shape}")
    if xy.shape[0] < min_points:
        raise FitError(f"ring fit: need at least {min_points} points, got {xy.shape[0]}")
    if not np.isfinite(xy).all():
        raise FitError("ring fit: plane coordinates contain NaN or inf")
    return xy


@dataclass(frozen=True, slots=True)
class GNResult:
    """Solution of :func:`gauss_newton`."""

    x: np.ndarray
    fun: np.ndarray  # residuals at x
    jac: np.ndarray  # Jacobian at x (unweighted)
    iterations: int  # Gauss-Newton steps taken (each with up to 10 damping trials)


def gauss_newton(
    fun, x0, jac=None, f_scale: float | None = None, max_iter: int = 20, xtol: float = 1e-9, ftol: float = 1e-10
) -> GNResult:
    """Small dense Levenberg-damped Gauss-Newton with Huber IRLS weights (``f_scale``; None: L2).

    Cheaper than ``scipy.optimize.least_squares`` for the 3-6 parameter fits here (no per-call
    set-up, vectorised forward-difference Jacobian when ``jac`` is None).
    """
    x = np.asarray(x0, dtype=np.float64).copy()
    p = x.size

    def J_of(x, r):
        if jac is not None:
            return jac(x)
        h = 1e-7 * np.maximum(np.abs(x), 1e-3)
        J = np.empty((r.size, p))
        for k in range(p):  # p residual evaluations, each vectorised over all points
            xk = x.copy()
            xk[k] += h[k]
            J[:, k] = (fun(xk) - r) / h[k]
        return J

    def cost(r):
        if f_scale is None:
            return 0.5 * float(r @ r)
        a = np.abs(r)
        return float(np.sum(np.where(a <= f_scale, 0.5 * r * r, f_scale * (a - 0.5 * f_scale))))

    r = fun(x)
    c = cost(r)
    lam = 1e-6
    it = 0
    for _it in range(1, max_iter + 1):
        it = _it  # iterations done
        J = J_of(x, r)
        w = np.ones_like(r) if f_scale is None else np.minimum(1.0, f_scale / np.maximum(np.abs(r), 1e-300))
        JW = J * w[:, None]
        H = JW.T @ J
        g = JW.T @ r
        improved = False
        for _ in range(10):
            try:
                dx = -np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-300), g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            xn = x + dx
            rn = fun(xn)
            cn = cost(rn)
            if np.isfinite(cn) and cn <= c:
                small_step = c - cn <= ftol * c
                x, r, c = xn, rn, cn
                lam = max(lam / 10, 1e-9)
                improved = True
                break
            lam *= 10
        if not improved or small_step or np.linalg.norm(dx) <= xtol * (np.linalg.norm(x) + xtol):
            break
    return GNResult(x, r, J_of(x, r), it)


def lsq_cov(res, n_inliers: int, residuals: np.ndarray) -> tuple[np.ndarray, float]:
    """(covariance ``s^2 (J^T J)^-1`` of the solution, rms of the residuals) with ``s^2`` their variance."""
    p = res.x.size
    dof = max(n_inliers - p, 1)
    s2 = float(residuals @ residuals) / dof
    J = res.jac
    try:
        cov = s2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        cov = np.full((p, p), np.inf)
    return cov, float(np.sqrt(s2 * dof / max(n_inliers, 1)))
