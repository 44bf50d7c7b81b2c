"""Laser-scaled visual velocity: KLT flow + wall depth -> metric camera/body velocity.

Frames: C0, C1 the camera at the previous and the current visual frame, ``T_C0C1 = (R, t)``
with ``p_C0 = R @ p_C1 + t``. The rotation ``R`` comes from the gyro (integrated by the
filter and handed in, as ``R_B0B1``, turned into C by the extrinsic); the translation ``t`` is
what the flow measures. A feature seen along the unit ray ``r0`` in C0 lies on the pipe wall,
modelled locally as a cylinder (from the nearest ring fits, given as parameters): ``X = d r0``
with ``d`` the ray's range to the wall. Seen again along ``b1`` in C1, ``R b1`` is parallel to
``X - t``, i.e. ``[R b1]x t = (R b1) x X``: two independent linear equations in ``t`` per
feature, weighted by ``1/|X|`` so that residuals are angles.

1. RANSAC over pairs of features (vectorised: every hypothesis solves its 3x3 normal
   equations at once), inliers by the angular reprojection error (``ransac_threshold_px``);
2. weighted linear least squares on the inliers, then Gauss-Newton on the
   exact angular reprojection residuals (two tangent components of ``R^T (X - t) / |.| - b1``);
3. covariance ``s^2 (J^T J)^-1`` with ``s`` the residual RMS (this includes the wall-model and
   tracking errors actually present, not only a nominal pixel noise).

The body velocity averaged over the interval, in B0, follows from ``T_B0B1 = T_BC T_C0C1 T_CB``:
``v_B = (R_BC t + (I - R_B0B1) t_BC) / dt``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from mapping.least_squares import gauss_newton
from pipeodo.core.camera import FisheyeCamera
from pipeodo.core.errors import PipeodoError
from pipeodo.core.lie import hat

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class WallCylinder:
    """Local wall model: cylinder with a point on its axis, the axis direction, the radius."""

    point: np.ndarray  # (3,)
    axis: np.ndarray  # (3,) unit
    radius: float

    @classmethod
    def make(cls, point, axis, radius: float) -> "WallCylinder":
        a = np.asarray(axis, np.float64).reshape(3)
        n = float(np.linalg.norm(a))
        if not n > 1e-9 or not radius > 0:
            raise PipeodoError(
                f"wall model: need a non-zero axis and a positive radius (got axis {a}, radius {radius})"
            )
        return cls(np.asarray(point, np.float64).reshape(3), a / n, float(radius))

    def transformed(self, T_CB: np.ndarray) -> "WallCylinder":
        """The same cylinder in another frame (``T_CB`` maps this frame's coordinates into the new one)."""
        T = np.asarray(T_CB, np.float64)
        return WallCylinder(T[:3, :3] @ self.point + T[:3, 3], T[:3, :3] @ self.axis, self.radius)

    def range_along(self, rays: np.ndarray, origin=None) -> np.ndarray:
        """Range from ``origin`` (default 0, must be inside) along (N, 3) unit rays to the wall."""
        o = np.zeros(3) if origin is None else np.asarray(origin, np.float64)
        a = self.axis
        oc = o - self.point
        rp = rays - (rays @ a)[:, None] * a
        op = oc - (oc @ a) * a
        A = np.einsum("ij,ij->i", rp, rp)
        B = 2 * (rp @ op)
        C = op @ op - self.radius**2
        disc = B * B - 4 * A * C
        good = (A > 1e-12) & (disc >= 0)
        t = (-B + np.sqrt(np.where(good, disc, 0.0))) / (2 * np.where(good, A, 1.0))
        return np.where(good & (t > 0), t, np.inf)


def wall_from_ring(ring_fit, plane, T_BC: np.ndarray, axis_hint_B=(1.0, 0.0, 0.0)) -> WallCylinder:
    """Local wall cylinder in B from one ring fit (:class:`mapping.circle_fit.RingFit`).

    Axis point = where the axis crosses the laser plane (the ellipse centre), radius = half
    the ring's mean diameter, direction = the one of the two tilt candidates closest to ``axis_hint_B`` (the
    previous wall axis, or the body's forward axis x_B), pointing along the hint.
    """
    T_BC = np.asarray(T_BC, np.float64)
    R_BC, t_BC = T_BC[:3, :3], T_BC[:3, 3]
    cand_B = plane.directions_to_C(ring_fit.axis_candidates()) @ R_BC.T
    hint = np.asarray(axis_hint_B, np.float64)
    dots = cand_B @ hint
    k = int(np.argmax(np.abs(dots)))
    axis = cand_B[k] * (1.0 if dots[k] >= 0 else -1.0)
    point = R_BC @ plane.from_plane(ring_fit.centre_xy) + t_BC
    return WallCylinder.make(point, axis, ring_fit.diameter_m / 2)


def axis_from_ring_chord(
    centre_B0, centre_B1, T_B0B1: np.ndarray, axis_hint_B1, min_chord_m: float
) -> np.ndarray | None:
    """Pipe-axis direction in B1 through two ring centres (the axis points in the laser plane).

    ``centre_B0`` was measured at an earlier ring, in that body frame B0; ``T_B0B1`` (the filter's
    motion between the two rings) brings it into B1. The chord between the two centres follows the
    pipe axis (its mean direction over the interval), unlike the single ring's ellipse tilt,
    which cannot tell a tilt from an oval pipe (1 % ovality reads as an 8-degree tilt).
    None when the chord is shorter than ``min_chord_m`` (a stop) or turns more than 30 degrees from
    the hint (a motion glitch). The result points along ``axis_hint_B1``.
    """
    T = np.asarray(T_B0B1, np.float64)
    c0_B1 = T[:3, :3].T @ (np.asarray(centre_B0, np.float64) - T[:3, 3])
    chord = np.asarray(centre_B1, np.float64) - c0_B1
    n = float(np.linalg.norm(chord))
    if not n >= min_chord_m:
        return None
    axis = chord / n
    hint = np.asarray(axis_hint_B1, np.float64)
    c = float(axis @ hint) / max(float(np.linalg.norm(hint)), 1e-12)
    if abs(c) < np.cos(np.radians(30.0)):
        return None
    return axis if c > 0 else -axis


@dataclass(frozen=True, slots=True)
class TranslationEstimate:
    t_C0: np.ndarray  # (3,) camera displacement, expressed in C0
    cov: np.ndarray  # (3, 3)
    inliers: np.ndarray  # (N,) bool over the input features (False where no wall depth)
    rms_rad: float
    n_used: int


@dataclass(frozen=True, slots=True)
class VisualVelocity:
    v_B: np.ndarray  # (3,) mean body velocity over the interval, in B0, m/s
    cov: np.ndarray  # (3, 3)
    translation: TranslationEstimate


def _tangent_basis(b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    seed = np.where(np.abs(b[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
    e1 = seed - np.einsum("ij,ij->i", seed, b)[:, None] * b
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    return e1, np.cross(b, e1)


def _angular_residuals(t, X, b1, R, e1, e2):
    q = (X - t) @ R  # rows: R^T (X - t)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    d = q - b1
    return np.concatenate([np.einsum("ij,ij->i", d, e1), np.einsum("ij,ij->i", d, e2)])


def _patch_mean_offset(uv0: np.ndarray, t: np.ndarray, camera: FisheyeCamera, wall_C0: WallCylinder, R: np.ndarray,
                       sigma_px: float) -> np.ndarray:
    """(N, 2) Gaussian-weighted mean of a patch's reprojected pixels minus its centre's (see estimate_translation).

    The wall point under each pixel ``uv0 + x`` is moved by the camera motion ``(R, t)`` and
    reprojected; the mean over ``x ~ N(0, sigma^2 I)`` is taken by the five-point rule
    ``E f = (f(+s e_u) + f(-s e_u) + f(+s e_v) + f(-s e_v)) / 2 - f(0)`` (exact to second order).
    Samples without wall depth or outside the image fall back to the centre (no correction).
    """
    offs = np.array([[0.0, 0.0], [sigma_px, 0.0], [-sigma_px, 0.0], [0.0, sigma_px], [0.0, -sigma_px]])
    uvs = uv0[:, None, :] + offs[None]  # (N, 5, 2)
    rays = camera.unproject(uvs.reshape(-1, 2))
    d = wall_C0.range_along(rays)
    X = np.where(np.isfinite(d)[:, None], d[:, None] * rays, 0.0)
    uv1, valid = camera.project((X - t) @ R)  # rows R^T (X - t)
    uv1 = uv1.reshape(-1, 5, 2)
    good = (np.isfinite(d) & valid).reshape(-1, 5).all(axis=1)
    mean = 0.5 * uv1[:, 1:].sum(axis=1) - uv1[:, 0]
    return np.where(good[:, None], mean - uv1[:, 0], 0.0)


def estimate_translation(
    uv0: np.ndarray,
    uv1: np.ndarray,
    camera: FisheyeCamera,
    wall_C0: WallCylinder,
    R_C0C1: np.ndarray,
    max_depth_m: float = 1.5,
    ransac_threshold_px: float = 1.5,
    ransac_iterations: int = 100,
    min_features: int = 8,
    rng: np.random.Generator | None = None,
    patch_sigma_px: float = 0.0,
) -> TranslationEstimate | None:
    """Camera translation between two visual frames (see module docstring); None if too few features.

    ``patch_sigma_px`` (pixels of ``camera``): the Gaussian weight of the tracker's matching window.
    A tracker that fits a patch's translation (and gain, or an affine warp) reports the weighted
    *mean* motion of the patch, not the motion of its centre; where the flow field curves (the
    wall expanding past the camera) the two differ by ``sigma^2 / 2`` times the flow's Laplacian,
    which reads the speed short by ~1 % on half-resolution simulator frames with a 15-px window.
    With ``patch_sigma_px > 0`` that offset is predicted from the fitted motion (five-point
    Gaussian quadrature of the wall point's reprojection) and removed from ``uv1``, and the
    fit repeated once (the offset is nearly proportional to the translation).
    """
    uv0 = np.asarray(uv0, np.float64).reshape(-1, 2)
    uv1 = np.asarray(uv1, np.float64).reshape(-1, 2)
    if uv0.shape != uv1.shape:
        raise PipeodoError(f"visual velocity: uv0 {uv0.shape} and uv1 {uv1.shape} must have the same shape")
    R = np.asarray(R_C0C1, np.float64)
    r0 = camera.unproject(uv0)
    b1 = camera.unproject(uv1)
    d = wall_C0.range_along(r0)
    has = np.isfinite(d) & (d < max_depth_m)
    idx = np.flatnonzero(has)
    if len(idx) < min_features:
        log.debug("visual velocity: %d features with wall depth < %d", len(idx), min_features)
        return None
    X = d[idx, None] * r0[idx]
    B1 = b1[idx]
    Rb = B1 @ R.T  # rows R b1
    w = 1.0 / np.linalg.norm(X, axis=1)
    A = hat(Rb) * w[:, None, None]  # (M, 3, 3)
    y = np.cross(Rb, X) * w[:, None]
    thr = ransac_threshold_px / max(camera.fx, camera.fy)
    e1, e2 = _tangent_basis(B1)

    def ang_err(t):  # (K, 3) hypotheses -> (K, M) angular errors
        q = X[None, :, :] - t[:, None, :]
        q = q @ R  # R^T (X - t)
        q /= np.linalg.norm(q, axis=2, keepdims=True)
        return np.linalg.norm(q - B1[None], axis=2)

    rng = np.random.default_rng(0) if rng is None else rng
    m = len(idx)
    pairs = rng.integers(0, m, (ransac_iterations, 2))
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    Ak = A[pairs].reshape(len(pairs), 6, 3)
    yk = y[pairs].reshape(len(pairs), 6)
    N = np.einsum("kij,kil->kjl", Ak, Ak) + 1e-12 * np.eye(3)
    g = np.einsum("kij,ki->kj", Ak, yk)
    t_hyp = np.linalg.solve(N, g[..., None])[..., 0]
    err = ang_err(t_hyp)
    best = int(np.argmax((err < thr).sum(axis=1)))
    inl = err[best] < thr
    if inl.sum() < min_features:
        log.debug("visual velocity: %d RANSAC inliers < %d", int(inl.sum()), min_features)
        return None
    Ai, yi = A[inl].reshape(-1, 3), y[inl].reshape(-1)
    t0, *_ = np.linalg.lstsq(Ai, yi, rcond=None)
    def fit(t_init, s):
        Xs, Bs, e1s, e2s = X[s], B1[s], e1[s], e2[s]
        return gauss_newton(lambda t: _angular_residuals(t, Xs, Bs, R, e1s, e2s), t_init)

    res = fit(t0, inl)
    inl = ang_err(res.x[None])[0] < thr  # re-classify at the refined solution
    res = fit(res.x, inl)
    if patch_sigma_px > 0:
        # once: the offset scales with t, so a 1 % error in t leaves 1 % of a 0.1 % offset
        B1 = camera.unproject(uv1[idx] - _patch_mean_offset(uv0[idx], res.x, camera, wall_C0, R, patch_sigma_px))
        e1, e2 = _tangent_basis(B1)
        inl = ang_err(res.x[None])[0] < thr
        if inl.sum() < min_features:
            return None
        res = fit(res.x, inl)
    r = res.fun
    dof = max(r.size - 3, 1)
    s2 = float(r @ r) / dof
    try:
        cov = s2 * np.linalg.inv(res.jac.T @ res.jac)
    except np.linalg.LinAlgError:
        return None
    mask = np.zeros(len(uv0), bool)
    mask[idx[inl]] = True
    return TranslationEstimate(res.x.copy(), cov, mask, float(np.sqrt(s2)), int(inl.sum()))


def estimate_body_velocity(
    uv0: np.ndarray,
    uv1: np.ndarray,
    dt_s: float,
    camera: FisheyeCamera,
    wall_B: WallCylinder,
    T_BC: np.ndarray,
    R_B0B1: np.ndarray,
    depth_scale_sigma: float = 0.0,
    **kwargs,
) -> VisualVelocity | None:
    """Mean body velocity (in B0) between two visual frames ``dt_s`` apart.

    ``wall_B`` is the local wall cylinder in B0, ``R_B0B1`` the body rotation over the interval
    (from the gyro), ``T_BC`` the camera extrinsic; ``kwargs`` go to :func:`estimate_translation`.
    ``depth_scale_sigma`` is the relative uncertainty of the wall model's scale (e.g. the ring
    radius sigma over the radius): every depth, and so the camera translation, scales with
    it, so ``(sigma t)(sigma t)^T`` is added to the covariance (the fit residuals cannot see it).
    """
    if not dt_s > 0:
        raise PipeodoError(f"visual velocity: the time between frames must be positive (got {dt_s} s)")
    T_BC = np.asarray(T_BC, np.float64)
    R_BC, t_BC = T_BC[:3, :3], T_BC[:3, 3]
    R_B = np.asarray(R_B0B1, np.float64)
    R_C = R_BC.T @ R_B @ R_BC
    T_CB = np.eye(4)
    T_CB[:3, :3], T_CB[:3, 3] = R_BC.T, -R_BC.T @ t_BC
    est = estimate_translation(uv0, uv1, camera, wall_B.transformed(T_CB), R_C, **kwargs)
    if est is None:
        return None
    v = (R_BC @ est.t_C0 + (np.eye(3) - R_B) @ t_BC) / dt_s
    cov_t = est.cov + depth_scale_sigma**2 * np.outer(est.t_C0, est.t_C0)
    cov = R_BC @ cov_t @ R_BC.T / dt_s**2
    return VisualVelocity(v, cov, est)
