"""LiDAR cylinder fit: crop, voxel grid, normals, RANSAC cylinder (numba), least-squares refinement.

Pipeline (:func:`fit_cylinder`), all in the frame of the input cloud (L for the LiDAR):

1. crop to ``crop_min_m <= |p| <= crop_max_m`` (``lidar.crop_*``: the near field is the
   crawler itself, the far field is too sparse and too noisy);
2. voxel downsample: centroid per occupied voxel (integer voxel keys, ``np.unique`` +
   ``bincount``, vectorised);
3. normals by PCA of the k nearest neighbours (``scipy.spatial.cKDTree``, batched ``eigh``);
4. LO-RANSAC in numba (``cache=True``): a pair of points with normals fixes the axis
   (``n_i x n_j``) and, in the plane orthogonal to it, the centre (intersection of the two
   normal lines) and the radius; the score counts points within ``threshold_m`` of the
   surface whose normal is radial within ``normal_tol_deg``. Every new best hypothesis is
   locally optimised (axis = direction most orthogonal to the inlier normals, the smallest
   eigenvector of sum n n^T; centre and radius by a Kasa circle across it), because an axis
   from two noisy normals is degrees off and would only cover a short stretch of the pipe;
5. Gauss-Newton (Huber, analytic Jacobian) on the inliers of the *cropped,
   not downsampled* cloud over 5 parameters: two for the axis direction (tangent plane of
   the sphere at the RANSAC axis), two for the axis point (plane orthogonal to the axis),
   the radius; covariance ``s^2 (J^T J)^-1`` in those coordinates.

Cylindrical regularity ``R`` = (cropped points within ``threshold_m`` of the refined
cylinder) / (all cropped points). It is computed on the cropped raw cloud, not on voxels,
because voxelisation keeps one point per sparse outlier but merges many wall points, which
would bias the fraction. VILL-SLAM uses the cylinder pseudo-measurement where R is high and
falls back to ICP where it is low (elbows, junctions, collapses). Measured on synthetic
90-degree torus clouds (4 mm noise, 12 mm gate): R ~ 0.35 for a 3D bend, ~ 0.29 for 5D, but
~ 0.53 for a tight 1.5D elbow seen alone (a cylinder still covers half of a short bend), so a
selection threshold near 0.6-0.7 separates straights (R > 0.9 without outliers) from bends.
On the simulator's 1.5D elbows (``elbows-12in``, 96x72 LiDAR) R falls from 1.0 to ~0.65 as the
bend enters the view, then, *inside* the bend, the near wall is closer than the 0.4 m crop
and R is ~1.0 again on the straight after the bend: that fit is of another pipe, recognised
by the sensor lying outside it (:attr:`CylinderFit.origin_inside` False) and by the crop
keeping fewer than half of the usual points. Gate the pseudo-measurement on all three.

Conventions: ``axis`` is a unit vector pointing away from the sensor (``axis . centroid > 0``);
``point`` is the point of the axis closest to the frame origin (the sensor), so ``-point`` is
the sensor's lateral offset from the pipe axis.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.spatial import cKDTree

from mapping.least_squares import gauss_newton
from pipeodo.core.errors import PipeodoError

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class CylinderFit:
    axis: np.ndarray  # (3,) unit direction
    point: np.ndarray  # (3,) point of the axis closest to the origin
    radius: float
    regularity: float  # inliers / all cropped points
    cov: np.ndarray  # (5, 5) over (axis tangent e1, e2 [rad], point e1, e2 [m], radius [m])
    tangent_basis: np.ndarray  # (2, 3) e1, e2 orthogonal to the (RANSAC) axis: cov coordinates
    rms: float
    n_points: int  # cropped points
    n_inliers: int
    n_input: int = 0  # points before the crop

    @property
    def origin_offset_m(self) -> float:
        """Distance of the sensor (frame origin) from the fitted axis."""
        return float(np.linalg.norm(self.point))

    @property
    def origin_inside(self) -> bool:
        """The sensor lies inside the fitted cylinder (half a radius from the axis at most).

        False when the cloud's best cylinder is another pipe: in a tight elbow the near bend
        wall is closer than the crop and what remains is the straight *after* the bend.
        """
        return self.origin_offset_m < 0.5 * self.radius

    def transformed(self, T_BL: np.ndarray) -> "CylinderFit":
        """The same fit in another frame (``T_BL`` maps this frame into it, e.g. L -> B).

        The tangent basis rotates with the frame; the axis point moves along the axis to the
        point closest to the new origin, which couples its uncertainty with the axis tilt.
        """
        T = np.asarray(T_BL, dtype=np.float64)
        R, t = T[:3, :3], T[:3, 3]
        ax = R @ self.axis
        pt = R @ self.point + t
        lam = -(pt @ ax)
        return CylinderFit(ax, pt + lam * ax, self.radius, self.regularity, _shift_cov(self.cov, lam),
                           self.tangent_basis @ R.T, self.rms, self.n_points, self.n_inliers, self.n_input)

    def offset_from_axis(self) -> np.ndarray:
        """(3,) position of the frame origin relative to the axis, orthogonal to it (= -point)."""
        return -self.point

    def cov_tilt_offset(self, basis: np.ndarray) -> np.ndarray:
        """(4, 4) covariance over [axis tilt (2), origin offset (2)] in the columns of ``basis``.

        ``basis`` (3, 2): two unit vectors orthogonal to the axis (e.g. the estimator's
        perpendicular basis of the measured axis). The tilt is the change of the unit axis,
        the offset that of :meth:`offset_from_axis` (``-point``).
        """
        B = np.asarray(basis, dtype=np.float64).reshape(3, 2)
        M = B.T @ self.tangent_basis.T  # (2, 2): tangent-basis coordinates -> basis coordinates
        J = np.zeros((4, 4))
        J[:2, :2] = M
        J[2:, 2:] = -M  # offset = -point: flips its correlation with the tilt
        return J @ self.cov[:4, :4] @ J.T

    @property
    def axis_sigma_rad(self) -> float:
        """RMS angular uncertainty of the axis (sqrt of the trace of its 2x2 block)."""
        return float(np.sqrt(max(np.trace(self.cov[:2, :2]), 0.0)))


def _as_points(points) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise PipeodoError(f"cylinder fit: expected an (N, 3) point cloud, got shape {p.shape}")
    return p[np.isfinite(p).all(axis=1)]


def crop_range(points, r_min_m: float = 0.4, r_max_m: float = 6.0) -> np.ndarray:
    p = _as_points(points)
    r = np.linalg.norm(p, axis=1)
    return p[(r >= r_min_m) & (r <= r_max_m)]


def voxel_downsample(points, voxel_m: float) -> np.ndarray:
    """Centroid of the points in each occupied cubic voxel of edge ``voxel_m``."""
    p = _as_points(points)
    if len(p) == 0:
        return p
    key = np.floor(p / voxel_m).astype(np.int64)
    key -= key.min(axis=0)
    span = key.max(axis=0) + 1
    flat = (key[:, 0] * span[1] + key[:, 1]) * span[2] + key[:, 2]
    _, inv, counts = np.unique(flat, return_inverse=True, return_counts=True)
    out = np.empty((len(counts), 3))
    for k in range(3):
        out[:, k] = np.bincount(inv, weights=p[:, k]) / counts
    return out


@njit(cache=True)
def _pca_normals(P, idx):
    n, k = idx.shape
    out = np.empty((n, 3))
    C = np.empty((3, 3))
    for i in range(n):
        mx = my = mz = 0.0
        for j in range(k):
            q = P[idx[i, j]]
            mx += q[0]
            my += q[1]
            mz += q[2]
        mx /= k
        my /= k
        mz /= k
        C[:, :] = 0.0
        for j in range(k):
            q = P[idx[i, j]]
            dx, dy, dz = q[0] - mx, q[1] - my, q[2] - mz
            C[0, 0] += dx * dx
            C[0, 1] += dx * dy
            C[0, 2] += dx * dz
            C[1, 1] += dy * dy
            C[1, 2] += dy * dz
            C[2, 2] += dz * dz
        C[1, 0] = C[0, 1]
        C[2, 0] = C[0, 2]
        C[2, 1] = C[1, 2]
        _, V = np.linalg.eigh(C)
        out[i, 0] = V[0, 0]
        out[i, 1] = V[1, 0]
        out[i, 2] = V[2, 0]
    return out


def estimate_normals(points, k: int = 12, at: np.ndarray | None = None) -> np.ndarray:
    """Unit normals: eigenvector of the smallest eigenvalue of each k-NN covariance.

    Normals of ``points`` (N, 3), or of the query points ``at`` (M, 3) using neighbours
    among ``points``."""
    p = np.ascontiguousarray(_as_points(points))
    q = p if at is None else np.ascontiguousarray(_as_points(at))
    k = min(k, len(p))
    _, idx = cKDTree(p).query(q, k=k)
    return _pca_normals(p, np.ascontiguousarray(idx.reshape(len(q), k).astype(np.int64)))


@njit(cache=True)
def _basis(a):
    s = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = s - (s @ a) * a
    u = u / np.sqrt(u @ u)
    return u, np.cross(a, u)


@njit(cache=True)
def _score(P, N, a, cu, cw, r, thr, cos_tol, mask):
    """Count (and mark in mask) points within thr of the surface with a radial normal."""
    u, w = _basis(a)
    cnt = 0
    for k in range(P.shape[0]):
        px, py, pz = P[k, 0], P[k, 1], P[k, 2]
        qx = px * u[0] + py * u[1] + pz * u[2] - cu
        qy = px * w[0] + py * w[1] + pz * w[2] - cw
        rho = np.sqrt(qx * qx + qy * qy)
        ok = False
        if abs(rho - r) < thr and rho > 1e-9:
            rx = (qx * u[0] + qy * w[0]) / rho
            ry = (qx * u[1] + qy * w[1]) / rho
            rz = (qx * u[2] + qy * w[2]) / rho
            if abs(N[k, 0] * rx + N[k, 1] * ry + N[k, 2] * rz) > cos_tol:
                ok = True
                cnt += 1
        mask[k] = ok
    return cnt


@njit(cache=True)
def _local_opt(P, N, a, mask):
    """LO step: axis = least-squares normal-orthogonal direction, then a Kasa circle across it."""
    m = 0
    S = np.zeros((3, 3))
    for k in range(P.shape[0]):
        if mask[k]:
            S += np.outer(N[k], N[k])
            m += 1
    if m < 6:
        return a, 0.0, 0.0, -1.0
    _, V = np.linalg.eigh(S)
    a2 = V[:, 0].copy()
    u, w = _basis(a2)
    A = np.empty((m, 3))
    b = np.empty(m)
    j = 0
    for k in range(P.shape[0]):
        if mask[k]:
            x = P[k] @ u
            y = P[k] @ w
            A[j, 0] = x
            A[j, 1] = y
            A[j, 2] = 1.0
            b[j] = -(x * x + y * y)
            j += 1
    sol = np.linalg.lstsq(A, b)[0]
    cu, cw = -0.5 * sol[0], -0.5 * sol[1]
    r2 = cu * cu + cw * cw - sol[2]
    if r2 <= 0:
        return a, 0.0, 0.0, -1.0
    return a2, cu, cw, np.sqrt(r2)


@njit(cache=True)
def _ransac_cylinder(P, N, iters, thr, cos_tol, r_lo, r_hi, seed):
    """Pair-of-normals RANSAC with local optimisation of every new best hypothesis."""
    np.random.seed(seed)
    n = P.shape[0]
    best = -1
    best_a = np.array([0.0, 0.0, 1.0])
    best_cu = 0.0
    best_cw = 0.0
    best_r = 0.0
    mask = np.zeros(n, dtype=np.bool_)
    for _ in range(iters):
        i = np.random.randint(n)
        j = np.random.randint(n)
        if i == j:
            continue
        a = np.cross(N[i], N[j])
        na = np.sqrt(a @ a)
        if na < 0.5:  # normals less than 30 deg apart: the axis would be too noisy
            continue
        a = a / na
        u, w = _basis(a)
        pix, piy = P[i] @ u, P[i] @ w
        pjx, pjy = P[j] @ u, P[j] @ w
        nix, niy = N[i] @ u, N[i] @ w
        njx, njy = N[j] @ u, N[j] @ w
        det = -nix * njy + niy * njx
        if abs(det) < 1e-9:
            continue
        dx, dy = pjx - pix, pjy - piy
        t = (-dx * njy + dy * njx) / det
        cu, cw = pix + t * nix, piy + t * niy
        r = 0.5 * (np.hypot(pix - cu, piy - cw) + np.hypot(pjx - cu, pjy - cw))
        if r < r_lo or r > r_hi:
            continue
        cnt = _score(P, N, a, cu, cw, r, thr, cos_tol, mask)
        if cnt <= best:
            continue
        best, best_a, best_cu, best_cw, best_r = cnt, a, cu, cw, r
        for _lo in range(4):  # inner refinement on a looser gate, kept while it gains inliers
            _score(P, N, best_a, best_cu, best_cw, best_r, 2.0 * thr, cos_tol, mask)
            a2, cu2, cw2, r2 = _local_opt(P, N, best_a, mask)
            if r2 < r_lo or r2 > r_hi:
                break
            c2 = _score(P, N, a2, cu2, cw2, r2, thr, cos_tol, mask)
            if c2 <= best:
                break
            best, best_a, best_cu, best_cw, best_r = c2, a2, cu2, cw2, r2
    u, w = _basis(best_a)
    return best, best_a, best_cu * u + best_cw * w, best_r


def _shift_cov(cov: np.ndarray, lam: float) -> np.ndarray:
    """Covariance of (tilt, point, radius) after moving the axis point by ``lam`` along the axis."""
    J = np.eye(5)
    J[2, 0] = J[3, 1] = lam  # d(point + lam axis) = d point + lam d axis (components orthogonal to it)
    return J @ cov @ J.T


def _tangent(a: np.ndarray) -> np.ndarray:
    s = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = s - (s @ a) * a
    u /= np.linalg.norm(u)
    return np.stack([u, np.cross(a, u)])


def cylinder_residuals(P: np.ndarray, axis: np.ndarray, point: np.ndarray, radius: float) -> np.ndarray:
    """Signed distances of points to the cylinder surface (positive outside)."""
    q = P - point
    return np.linalg.norm(q - (q @ axis)[:, None] * axis, axis=1) - radius


def fit_cylinder(
    points,
    crop_min_m: float = 0.4,
    crop_max_m: float = 6.0,
    voxel_m: float = 0.03,
    threshold_m: float = 0.012,
    normal_tol_deg: float = 25.0,
    iterations: int = 200,
    radius_bounds_m: tuple[float, float] = (0.03, 1.5),
    k_normals: int = 10,
    max_ransac_points: int = 2000,
    seed: int = 0,
    min_points: int = 50,
) -> CylinderFit | None:
    """Fit one cylinder to a cloud (N, 3); None if the cloud is too small or no cylinder is found."""
    n_input = len(_as_points(points))
    P = crop_range(points, crop_min_m, crop_max_m)
    if len(P) < min_points:
        log.debug("cylinder fit: %d points after crop < %d", len(P), min_points)
        return None
    V = voxel_downsample(P, voxel_m)
    if len(V) < 10:
        return None
    S = V
    if len(V) > max_ransac_points:  # bound the cost: hypotheses and scores on a random subset
        S = V[np.random.default_rng(seed).choice(len(V), max_ransac_points, replace=False)]
    Nrm = estimate_normals(V, k_normals, at=S)
    cos_tol = np.cos(np.radians(normal_tol_deg))
    r_lo, r_hi = radius_bounds_m
    cnt, a, c, r = _ransac_cylinder(S, Nrm, iterations, threshold_m, cos_tol, r_lo, r_hi, seed)
    if cnt < 10:
        log.debug("cylinder fit: RANSAC found no cylinder (best %d voxels)", cnt)
        return None
    inl = np.abs(cylinder_residuals(P, a, c, r)) < threshold_m
    if inl.sum() < min_points:
        return None
    problem = _TangentCylinder(a, c)
    res, ax, pt, rr, resid, gate = _refine(P, inl, problem, r, threshold_m, min_points)
    ri = resid[np.abs(resid) < gate]
    inl = np.abs(resid) < threshold_m
    cov_x = _covariance(res, ri)
    # express in the tangent basis of the refined axis (to first order the same as at a)
    if ax @ P.mean(axis=0) < 0:  # point the axis away from the sensor; its perturbation flips too
        ax = -ax
        F = np.diag([-1.0, -1.0, 1.0, 1.0, 1.0])
        cov_x = F @ cov_x @ F
    lam = -(pt @ ax)
    pt = pt + lam * ax
    cov_x = _shift_cov(cov_x, lam)
    return CylinderFit(
        axis=ax,
        point=pt,
        radius=float(rr),
        regularity=float(inl.mean()),
        cov=cov_x,
        tangent_basis=problem.E,
        rms=float(np.sqrt(np.mean(ri**2))) if len(ri) else float("nan"),
        n_points=int(len(P)),
        n_inliers=int(inl.sum()),
        n_input=n_input,
    )


class _TangentCylinder:
    """The cylinder in 5 local parameters about a RANSAC axis ``a`` through ``c``: two for the axis
    direction (tangent plane of the sphere at a), two for the axis point (plane orthogonal to a),
    the radius; residuals and their analytic Jacobian for one point set."""

    def __init__(self, a: np.ndarray, c: np.ndarray) -> None:
        self.a = a
        self.c = c
        self.E = _tangent(a)

    def unpack(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        a, c, E = self.a, self.c, self.E
        ax = a + x[0] * E[0] + x[1] * E[1]
        ax = ax / np.linalg.norm(ax)
        return ax, c + x[2] * E[0] + x[3] * E[1], x[4]

    def make(self, Q: np.ndarray):
        """(residual function, Jacobian function) of the points Q."""
        a, E, unpack = self.a, self.E, self.unpack

        def fun(x):
            ax, pt, rr = unpack(x)
            return cylinder_residuals(Q, ax, pt, rr)

        def jac(x):
            # analytic: with q = p - c, w = q - (q.a) a, u = w / |w| (radial, u . a = 0):
            # dr/d(axis tangent k) = -(q.a)(u.e_k) / |a_raw|, dr/d(point tangent k) = -u.e_k (to first order)
            ax, pt, _ = unpack(x)
            q = Q - pt
            qa = q @ ax
            w = q - qa[:, None] * ax
            u = w / np.maximum(np.linalg.norm(w, axis=1, keepdims=True), 1e-12)
            ue = u @ E.T  # (M, 2)
            scale = 1.0 / np.linalg.norm(a + x[0] * E[0] + x[1] * E[1])
            return np.column_stack(
                [-qa * ue[:, 0] * scale, -qa * ue[:, 1] * scale, -ue[:, 0], -ue[:, 1], -np.ones(len(Q))]
            )

        return fun, jac


def _refine(P: np.ndarray, inl: np.ndarray, problem: _TangentCylinder, r: float, threshold_m: float,
            min_points: int):
    """Gauss-Newton on the cropped cloud P from the RANSAC cylinder (radius r): refit and re-gate while
    the inliers grow, then once more on a gate from the residual spread. Returns (solver result, axis,
    point, radius, residuals of P, that gate)."""
    fs = threshold_m / 3
    x = np.array([0.0, 0.0, 0.0, 0.0, r])
    for _ in range(6):  # refit and re-gate while the inlier set grows (LO on the raw cloud)
        fun, jac = problem.make(P[inl])
        res = gauss_newton(fun, x, jac=jac, f_scale=fs)
        x = res.x
        ax, pt, rr = problem.unpack(x)
        resid = cylinder_residuals(P, ax, pt, rr)
        new = np.abs(resid) < threshold_m
        grew = new.sum() > inl.sum() * 1.001
        inl = new
        if not grew:
            break
    # second pass with a gate from the residual spread itself (3 robust sigma, never wider
    # than threshold_m): sparse outliers near the wall then hardly pull the fit
    mad = 1.4826 * float(np.median(np.abs(resid[inl])))
    gate = min(threshold_m, max(3.0 * mad, 1e-4))
    ref = np.abs(resid) < gate
    if ref.sum() >= min_points:
        inl = ref
    fun, jac = problem.make(P[inl])
    res = gauss_newton(fun, res.x, jac=jac, f_scale=fs)
    ax, pt, rr = problem.unpack(res.x)
    return res, ax, pt, rr, cylinder_residuals(P, ax, pt, rr), gate


def _covariance(res, ri: np.ndarray) -> np.ndarray:
    """``s^2 (J^T J)^-1`` over the 5 parameters, s^2 from the gated residuals ``ri``."""
    dof = max(len(ri) - 5, 1)
    s2 = float(ri @ ri) / dof
    J = res.jac
    try:
        return s2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return np.full((5, 5), np.inf)
