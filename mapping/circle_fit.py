"""Circle and ellipse fits of a laser ring in the laser plane.

A plane cutting a round pipe of radius ``r`` at the angle ``alpha`` between the plane normal
and the pipe axis gives an ellipse with semi-minor axis ``b = r`` and semi-major axis
``a = r / cos(alpha)``, its major axis along the projection of the pipe axis into the plane,
its centre where the axis crosses the plane. So one ring gives the diameter ``2 b``, the
lateral offset of the camera against the axis (the centre) and the tilt
``alpha = arccos(b / a)`` of the laser plane (and so of the body) against the pipe axis. The
sign of the tilt about the minor axis is not observable from one ellipse: both candidates
``cos(alpha) n +- sin(alpha) u_major`` are returned.

Ovality and tilt look alike: an oval (deformed) pipe gives ``a != b`` without any tilt, and a
1 % ovality reads as a 10-degree tilt (seen on the simulator's ``gas-main-500ft`` and
``stormwater-18in``, whose walls are 0.75-1 % oval). So the reported ``diameter_m`` is the
mean ``a + b``: exact for an oval pipe seen square-on, and for a round pipe biased only to
second order in the tilt (``r (1 + 1 / cos(alpha))``: +0.07 % at 3 degrees, +0.19 % at 5),
where ``2 b`` would be off to first order in the ovality (-0.75 % on the gas main).
``min_diameter_m = 2 b`` and ``max_diameter_m = 2 a`` are given too. The ellipse tilt is a
round-pipe reading: on a deformed pipe use the LiDAR axis or the estimator's attitude for
the tilt, and the ellipse for ovality.

Pipeline (:func:`fit_ring`):
1. RANSAC circle (vectorised circumcircles of random triplets) rejects gross outliers:
   water-line chords, reflections, stray pixels;
2. algebraic fits on the inliers: Taubin circle (Chernov's Newton form), Fitzgibbon direct
   ellipse (Halir-Flusser, numerically stable form) on normalised coordinates;
3. geometric refinement by Gauss-Newton (:func:`gauss_newton`) with a Huber loss: orthogonal
   distance for the circle, first-order (Sampson) orthogonal distance in the ellipse's own
   frame for the ellipse (exact to second order for the near-circles seen here);
4. inliers re-classified on the refined ellipse (3 robust sigma) and the ellipse refitted;
5. covariances ``s^2 (J^T J)^-1`` with ``s^2`` the residual variance of the inliers.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from mapping.ellipse_fit import (
    EllipseFit,
    conic_to_ellipse,
    ellipse_residuals,
    fit_ellipse_direct,
    fit_ellipse_geometric,
)
from mapping.least_squares import FitError, check_plane_xy, gauss_newton, lsq_cov

__all__ = [  # FitError and gauss_newton are re-exported for the callers that import them from here
    "CircleFit", "FitError", "RingFit", "fit_circle_geometric", "fit_circle_kasa", "fit_circle_taubin", "fit_ring",
    "fit_ring_fast", "gauss_newton", "ransac_circle",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class CircleFit:
    centre: np.ndarray  # (2,)
    radius: float
    cov: np.ndarray  # (3, 3) over (cx, cy, r)
    rms: float


@dataclass(frozen=True, slots=True)
class RingFit:
    """Everything one laser ring tells (plane coordinates, metres, radians)."""

    circle: CircleFit
    ellipse: EllipseFit
    inliers: np.ndarray  # (N,) bool over the input points
    diameter_m: float  # a + b: mean of the ring's largest and smallest diameter (see module doc)
    diameter_sigma_m: float
    min_diameter_m: float  # 2 b: the pipe diameter exactly if the pipe is round (any tilt)
    max_diameter_m: float  # 2 a
    centre_xy: np.ndarray  # (2,) where the pipe axis crosses the laser plane
    centre_cov: np.ndarray  # (2, 2)
    tilt_rad: float  # angle between plane normal and pipe axis
    tilt_sigma_rad: float
    tilt_axis_angle: float  # direction of the major axis in the plane (where the axis leans)

    @property
    def mean_diameter_m(self) -> float:
        return self.diameter_m

    @property
    def inlier_fraction(self) -> float:
        return float(np.mean(self.inliers)) if self.inliers.size else 0.0

    def axis_candidates(self) -> np.ndarray:
        """(2, 3) unit pipe-axis directions in plane coordinates (e1, e2, normal), both signs of tilt."""
        c, s = np.cos(self.tilt_rad), np.sin(self.tilt_rad)
        u = np.array([np.cos(self.tilt_axis_angle), np.sin(self.tilt_axis_angle), 0.0])
        n = np.array([0.0, 0.0, 1.0])
        return np.stack([c * n + s * u, c * n - s * u])


# --------------------------------------------------------------------------------------
# circles
# --------------------------------------------------------------------------------------
def fit_circle_kasa(xy) -> tuple[np.ndarray, float]:
    """Algebraic (Kasa) fit: least squares on x^2 + y^2 + D x + E y + F = 0."""
    xy = check_plane_xy(xy, 3)
    m = xy.mean(axis=0)
    q = xy - m
    A = np.column_stack([q, np.ones(len(q))])
    b = -(q * q).sum(axis=1)
    (D, E, F), *_ = np.linalg.lstsq(A, b, rcond=None)
    c = -0.5 * np.array([D, E])
    r = float(np.sqrt(max(c @ c - F, 0.0)))
    return c + m, r


def fit_circle_taubin(xy) -> tuple[np.ndarray, float]:
    """Taubin's algebraic fit (Chernov's Newton form); nearly unbiased, a good start for LS."""
    xy = check_plane_xy(xy, 3)
    m = xy.mean(axis=0)
    X, Y = (xy - m).T
    Z = X * X + Y * Y
    Mxy, Mxx, Myy = np.mean(X * Y), np.mean(X * X), np.mean(Y * Y)
    Mxz, Myz, Mzz = np.mean(X * Z), np.mean(Y * Z), np.mean(Z * Z)
    Mz = Mxx + Myy
    cov_xy = Mxx * Myy - Mxy * Mxy
    var_z = Mzz - Mz * Mz
    A3, A2 = 4 * Mz, -3 * Mz * Mz - Mzz
    A1 = var_z * Mz + 4 * cov_xy * Mz - Mxz * Mxz - Myz * Myz
    A0 = Mxz * (Mxz * Myy - Myz * Mxy) + Myz * (Myz * Mxx - Mxz * Mxy) - var_z * cov_xy
    x, y = 0.0, A0
    for _ in range(50):
        dy = A1 + x * (2 * A2 + 3 * A3 * x)
        if dy == 0:
            break
        xn = x - y / dy
        if not np.isfinite(xn) or xn == x:
            break
        yn = A0 + xn * (A1 + xn * (A2 + xn * A3))
        if abs(yn) >= abs(y):
            break
        x, y = xn, yn
    det = x * x - x * Mz + cov_xy
    if abs(det) < 1e-300:
        raise FitError("ring fit: points are collinear, no circle")
    xc = (Mxz * (Myy - x) - Myz * Mxy) / det / 2
    yc = (Myz * (Mxx - x) - Mxz * Mxy) / det / 2
    return np.array([xc, yc]) + m, float(np.sqrt(xc * xc + yc * yc + Mz))


def fit_circle_geometric(xy, init: tuple[np.ndarray, float] | None = None, f_scale: float = 1e-3) -> CircleFit:
    """Orthogonal-distance circle fit (Huber loss, scale ``f_scale`` in metres)."""
    xy = check_plane_xy(xy, 3)
    c0, r0 = init if init is not None else fit_circle_taubin(xy)

    def fun(p):
        return np.hypot(xy[:, 0] - p[0], xy[:, 1] - p[1]) - p[2]

    def jac(p):
        d = xy - p[:2]
        rho = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)
        return np.column_stack([-d[:, 0] / rho, -d[:, 1] / rho, -np.ones(len(d))])

    res = gauss_newton(fun, np.array([c0[0], c0[1], r0]), jac=jac, f_scale=f_scale)
    r = res.fun
    cov, rms = lsq_cov(res, len(xy), r)
    return CircleFit(res.x[:2].copy(), float(res.x[2]), cov, rms)


def _circumcircles(a, b, c):
    d = 2 * (a[:, 0] * (b[:, 1] - c[:, 1]) + b[:, 0] * (c[:, 1] - a[:, 1]) + c[:, 0] * (a[:, 1] - b[:, 1]))
    ok = np.abs(d) > 1e-12
    d = np.where(ok, d, 1.0)
    a2, b2, c2 = (a * a).sum(1), (b * b).sum(1), (c * c).sum(1)
    ux = (a2 * (b[:, 1] - c[:, 1]) + b2 * (c[:, 1] - a[:, 1]) + c2 * (a[:, 1] - b[:, 1])) / d
    uy = (a2 * (c[:, 0] - b[:, 0]) + b2 * (a[:, 0] - c[:, 0]) + c2 * (b[:, 0] - a[:, 0])) / d
    return ux, uy, np.hypot(a[:, 0] - ux, a[:, 1] - uy), ok


def ransac_circle(
    xy, threshold: float, iterations: int = 200, rng: np.random.Generator | None = None,
    confidence: float = 0.999, chunk: int = 32, max_score_points: int = 256,
) -> np.ndarray:
    """(N,) bool inliers of the circle through 3 random points that gathers most points.

    Hypotheses are drawn and scored in vectorised chunks on at most ``max_score_points``
    points; sampling stops once ``confidence`` of having drawn an all-inlier triplet is
    reached for the best inlier ratio so far (at most ``iterations`` hypotheses).
    """
    xy = check_plane_xy(xy, 3)
    rng = np.random.default_rng(0) if rng is None else rng
    n = len(xy)
    score_pts = xy if n <= max_score_points else xy[rng.choice(n, max_score_points, replace=False)]
    best, best_c = -1, None
    drawn = 0
    needed = iterations
    while drawn < min(iterations, needed):
        k = min(chunk, iterations - drawn)
        idx = rng.integers(0, n, (k, 3))
        ux, uy, r, ok = _circumcircles(xy[idx[:, 0]], xy[idx[:, 1]], xy[idx[:, 2]])
        dist = np.abs(np.hypot(score_pts[None, :, 0] - ux[:, None], score_pts[None, :, 1] - uy[:, None]) - r[:, None])
        counts = np.where(ok, (dist < threshold).sum(axis=1), -1)
        j = int(np.argmax(counts))
        if counts[j] > best:
            best, best_c = int(counts[j]), (ux[j], uy[j], r[j])
            w = best / len(score_pts)
            needed = (
                iterations if w <= 0 else (0 if w >= 1 else int(np.ceil(np.log(1 - confidence) / np.log(1 - w**3))))
            )
        drawn += k
    ux, uy, r = best_c
    return np.abs(np.hypot(xy[:, 0] - ux, xy[:, 1] - uy) - r) < threshold


# --------------------------------------------------------------------------------------
# one ring
# --------------------------------------------------------------------------------------
def _tilt(ell: EllipseFit) -> tuple[float, float]:
    """alpha = arccos(b/a) and its sigma (delta method, bounded near alpha = 0)."""
    a, b = ell.semi_major, ell.semi_minor
    c = min(b / a, 1.0)
    g = np.array([-b / a**2, 1.0 / a])  # d(b/a)/d(a, b)
    var_c = float(g @ ell.cov[2:4, 2:4] @ g) if np.isfinite(ell.cov[2:4, 2:4]).all() else np.inf
    sig_c = np.sqrt(max(var_c, 0.0))
    alpha = float(np.arccos(c))
    # near alpha = 0, alpha ~ sqrt(2 (1 - c)): the uncertainty grows like sqrt(2 sigma_c)
    sig = sig_c / max(np.sin(alpha), np.sqrt(2 * sig_c), 1e-12)
    return alpha, float(sig)


def fit_ring(
    xy,
    sigma_m: float = 2e-4,
    ransac_threshold_m: float = 6e-3,
    ransac_iterations: int = 200,
    min_points: int = 20,
    rng: np.random.Generator | None = None,
) -> RingFit | None:
    """Fit circle and ellipse to one ring's plane coordinates (N, 2); None if too few inliers.

    ``sigma_m`` is the expected point noise (``laser.stripe_sigma_m``); it sets the Huber scale
    and the floor of the inlier gate.
    """
    xy = check_plane_xy(xy, 0)
    if len(xy) < max(min_points, 6):
        log.debug("ring fit: %d points < %d, skipped", len(xy), min_points)
        return None
    inl = ransac_circle(xy, ransac_threshold_m, ransac_iterations, rng)
    if inl.sum() < min_points:
        log.debug("ring fit: %d RANSAC inliers < %d, skipped", int(inl.sum()), min_points)
        return None
    f_scale = 3.0 * sigma_m
    try:
        ell = fit_ellipse_geometric(xy[inl], f_scale=f_scale)
        for _ in range(2):  # re-classify on the ellipse, refit
            r = ellipse_residuals([*ell.centre, ell.semi_major, ell.semi_minor, ell.angle], xy)
            mad = 1.4826 * np.median(np.abs(r[inl]))
            new = np.abs(r) < max(3.0 * mad, 3.0 * sigma_m)
            if new.sum() < min_points:
                break
            inl = new
            ell = fit_ellipse_geometric(
                xy[inl], init=(ell.centre, ell.semi_major, ell.semi_minor, ell.angle), f_scale=f_scale
            )
        circ = fit_circle_geometric(xy[inl], f_scale=f_scale)
    except FitError as exc:
        log.debug("ring fit failed: %s", exc)
        return None
    alpha, sig_alpha = _tilt(ell)
    return RingFit(
        circle=circ,
        ellipse=ell,
        inliers=inl,
        diameter_m=ell.semi_major + ell.semi_minor,
        diameter_sigma_m=float(np.sqrt(max(ell.cov[2, 2] + ell.cov[3, 3] + 2 * ell.cov[2, 3], 0.0))),
        min_diameter_m=2 * ell.semi_minor,
        max_diameter_m=2 * ell.semi_major,
        centre_xy=ell.centre.copy(),
        centre_cov=ell.cov[:2, :2].copy(),
        tilt_rad=alpha,
        tilt_sigma_rad=sig_alpha,
        tilt_axis_angle=ell.angle,
    )


def fit_ring_fast(
    xy,
    sigma_m: float = 2e-4,
    ransac_threshold_m: float = 6e-3,
    ransac_iterations: int = 200,
    min_points: int = 20,
    rng: np.random.Generator | None = None,
) -> RingFit | None:
    """Algebraic-only ring fit for the fast path of ``pipeodo check`` (no Gauss-Newton).

    RANSAC circle, then the Taubin circle and the direct (Fitzgibbon) ellipse on the inliers,
    inliers re-classified once on the circle (3 robust sigma, at least ``3 sigma_m``) and
    both refitted. The centre and axes agree with :func:`fit_ring` to a fraction of the point
    noise on well-sampled rings (the algebraic fits are unbiased to first order for
    near-circles); covariances are NaN (not computed)."""
    xy = check_plane_xy(xy, 0)
    if len(xy) < max(min_points, 6):
        return None
    inl = ransac_circle(xy, ransac_threshold_m, ransac_iterations, rng)
    if inl.sum() < min_points:
        return None
    try:
        c, r = fit_circle_taubin(xy[inl])
        d = np.abs(np.hypot(xy[:, 0] - c[0], xy[:, 1] - c[1]) - r)
        mad = 1.4826 * np.median(d[inl])
        new = d < max(3.0 * mad, 3.0 * sigma_m, 0.5 * ransac_threshold_m)
        if new.sum() >= min_points:
            inl = new
            c, r = fit_circle_taubin(xy[inl])
        centre, a, b, t = conic_to_ellipse(fit_ellipse_direct(xy[inl]))
    except FitError as exc:
        log.debug("fast ring fit failed: %s", exc)
        return None
    nan5 = np.full((5, 5), np.nan)
    res = np.hypot(xy[inl, 0] - c[0], xy[inl, 1] - c[1]) - r
    circ = CircleFit(np.asarray(c, float), float(r), np.full((3, 3), np.nan), float(np.sqrt(np.mean(res**2))))
    ell = EllipseFit(np.asarray(centre, float), a, b, t, nan5, float("nan"))
    return RingFit(
        circle=circ,
        ellipse=ell,
        inliers=inl,
        diameter_m=a + b,
        diameter_sigma_m=float("nan"),
        min_diameter_m=2 * b,
        max_diameter_m=2 * a,
        centre_xy=np.asarray(centre, float).copy(),
        centre_cov=np.full((2, 2), np.nan),
        tilt_rad=float(np.arccos(min(b / a, 1.0))),
        tilt_sigma_rad=float("nan"),
        tilt_axis_angle=t,
    )
