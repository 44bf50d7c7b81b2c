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

from pipeodo.core.errors import PipeodoError

log = logging.getLogger(__name__)


class FitError(PipeodoError):
    """A geometric fit got unusable input (wrong shape, too few points, degenerate)."""


@dataclass(frozen=True, slots=True)
class CircleFit:
    centre: np.ndarray  # (2,)
    radius: float
    cov: np.ndarray  # (3, 3) over (cx, cy, r)
    rms: float


@dataclass(frozen=True, slots=True)
class EllipseFit:
    centre: np.ndarray  # (2,)
    semi_major: float
    semi_minor: float
    angle: float  # orientation of the major axis against plane axis e1, rad in (-pi/2, pi/2]
    cov: np.ndarray  # (5, 5) over (cx, cy, a, b, angle)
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


def _check_xy(xy, min_points: int) -> np.ndarray:
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise FitError(f"ring fit: expected (N, 2) plane coordinates, got shape {xy.shape}")
    if xy.shape[0] < min_points:
        raise FitError(f"ring fit: need at least {min_points} points, got {xy.shape[0]}")
    if not np.isfinite(xy).all():
        raise FitError("ring fit: plane coordinates contain NaN or inf")
    return xy


# --------------------------------------------------------------------------------------
# circles
# --------------------------------------------------------------------------------------
def fit_circle_kasa(xy) -> tuple[np.ndarray, float]:
    """Algebraic (Kasa) fit: least squares on x^2 + y^2 + D x + E y + F = 0."""
    xy = _check_xy(xy, 3)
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
    xy = _check_xy(xy, 3)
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


@dataclass(frozen=True, slots=True)
class GNResult:
    x: np.ndarray
    fun: np.ndarray  # residuals at x
    jac: np.ndarray  # Jacobian at x (unweighted)
    iterations: int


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


def _lsq_cov(res, n_inliers: int, residuals: np.ndarray) -> tuple[np.ndarray, float]:
    p = res.x.size
    dof = max(n_inliers - p, 1)
    s2 = float(residuals @ residuals) / dof
    J = res.jac
    try:
        cov = s2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        cov = np.full((p, p), np.inf)
    return cov, float(np.sqrt(s2 * dof / max(n_inliers, 1)))


def fit_circle_geometric(xy, init: tuple[np.ndarray, float] | None = None, f_scale: float = 1e-3) -> CircleFit:
    """Orthogonal-distance circle fit (Huber loss, scale ``f_scale`` in metres)."""
    xy = _check_xy(xy, 3)
    c0, r0 = init if init is not None else fit_circle_taubin(xy)

    def fun(p):
        return np.hypot(xy[:, 0] - p[0], xy[:, 1] - p[1]) - p[2]

    def jac(p):
        d = xy - p[:2]
        rho = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)
        return np.column_stack([-d[:, 0] / rho, -d[:, 1] / rho, -np.ones(len(d))])

    res = gauss_newton(fun, np.array([c0[0], c0[1], r0]), jac=jac, f_scale=f_scale)
    r = res.fun
    cov, rms = _lsq_cov(res, len(xy), r)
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
    xy = _check_xy(xy, 3)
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
# ellipses
# --------------------------------------------------------------------------------------
def fit_ellipse_direct(xy) -> np.ndarray:
    """Fitzgibbon's direct least-squares ellipse (Halir-Flusser form).

    Returns the conic (A, B, C, D, E, F) of ``A x^2 + B xy + C y^2 + D x + E y + F = 0``.
    """
    xy = _check_xy(xy, 5)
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
    xy = _check_xy(xy, 6)
    if init is None:
        init = conic_to_ellipse(fit_ellipse_direct(xy))
    centre, a, b, t = init
    if a - b < 1e-9 * a:  # near circle: the angle is free; keep the solve well posed
        b = a * (1 - 1e-6)
    p0 = np.array([centre[0], centre[1], a, b, t])
    res = gauss_newton(lambda p: ellipse_residuals(p, xy), p0, f_scale=f_scale)
    cx, cy, a, b, t = res.x
    cov, rms = _lsq_cov(res, len(xy), res.fun)
    if b > a:  # keep a >= b: swap axes and turn the angle by 90 deg (and the covariance)
        a, b, t = b, a, t + np.pi / 2
        P = np.eye(5)[[0, 1, 3, 2, 4]]
        cov = P @ cov @ P.T
    return EllipseFit(np.array([cx, cy]), float(abs(a)), float(abs(b)), _wrap_half_pi(float(t)), cov, rms)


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
    xy = _check_xy(xy, 0)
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
    xy = _check_xy(xy, 0)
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
