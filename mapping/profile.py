"""Pipe profile along chainage from laser rings registered with the trajectory.

For every ring (:class:`mapping.profile_types.RingObservation`) and its pose ``T_WB``:

1. the ring points go to W; each point's radius is its distance from the pipe axis through the
   fitted centre (axis direction ``R_WB @ axis_B``), its angle is the clock position around that
   axis (0 at the crown, clockwise looking along the direction of travel, see docs/profile.md);
2. the points are binned into ``n_bins`` angular sectors (median radius per sector), which gives
   the (rings x sectors) radius grid behind the unrolled-pipe OOR map;
3. a robust (Huber, then Tukey biweight IRLS) Fourier series ``r(theta) = r0 + sum_k a_k cos k theta
   + b_k sin k theta`` up to ``harmonics`` (default 2: an ellipse's 4th harmonic is ~e^2 r, 6 um at
   2 % ovality, while harmonics 3-4 would absorb part of a wide dent) is fitted to each ring's
   sectors, batched over all rings.
   ``2 r0`` is the ring's mean diameter; the first harmonic refines the centre (a shift ``d`` of
   the centre adds ``d . u(theta)`` to the radii); the even harmonics give the diameter function
   ``D(theta) = r(theta) + r(theta + pi)`` and so ``Dmax`` and ``Dmin`` (ovality), free of the
   centre offset and of local dents, which the biweight leaves out of the fit and which remain in
   the residual grid (radius minus fit) for :mod:`mapping.defects`.

Definitions (API 579-1/ASME FFS-1 Part 8, see docs/profile.md):
* out-of-roundness per point, percent: ``oor_pct = (r - R_nom) / R_nom * 100``;
* ovality per ring, percent: ``(Dmax - Dmin) / D_nom * 100``.

The work per ring is vectorised over its points; :class:`ProfileBuilder` takes rings one at a
time (the ring map can stream the same per-point results to disk) and keeps only the per-ring
sector grid.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from pipeodo.core import lie
from pipeodo.core.trajectory import Trajectory, distance_travelled
from mapping.profile_types import ProfileError, RingObservation

logger = logging.getLogger(__name__)

_UP_W = np.array([0.0, 0.0, 1.0])


# ------------------------------------------------------------------------------ geometry helpers
def ring_frame_W(R_WB: np.ndarray, axis_B: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit (axis_W, up_W, right_W) of one ring: ``up`` is W's z made perpendicular to the axis
    (the crown direction), ``right = axis x up``. A vertical pipe takes the body z axis as crown."""
    R_WB = np.asarray(R_WB, dtype=np.float64)
    a_B = np.array([1.0, 0.0, 0.0]) if axis_B is None else np.asarray(axis_B, dtype=np.float64)
    axis = R_WB @ a_B
    axis = axis / np.linalg.norm(axis)
    ref = _UP_W
    if abs(float(axis @ ref)) > 0.97:  # (near-)vertical pipe: no crown from gravity
        ref = R_WB[:, 2]
        if abs(float(axis @ ref)) > 0.97:
            ref = R_WB[:, 1]
    up = ref - (ref @ axis) * axis
    up = up / np.linalg.norm(up)
    return axis, up, np.cross(axis, up)


@dataclass(frozen=True, slots=True)
class RingPoints:
    """Per-point results of one ring in W (what the ring map writes)."""

    points_W: np.ndarray  # (N, 3)
    angle_rad: np.ndarray  # (N,) clock position in [0, 2 pi)
    radius_m: np.ndarray  # (N,) distance from the pipe axis
    deviation_m: np.ndarray  # (N,) radius - nominal radius (positive outward)
    centre_W: np.ndarray  # (3,)
    axis_W: np.ndarray
    up_W: np.ndarray
    right_W: np.ndarray
    chainage_m: float = float("nan")  # set by ProfileBuilder.add: the ring's own chainage

    def oor_pct(self, nominal_radius_m: float) -> np.ndarray:
        return self.deviation_m / nominal_radius_m * 100.0


def ring_points_W(ring: RingObservation, T_WB: np.ndarray, nominal_radius_m: float) -> RingPoints:
    """Register one ring with its pose and give each point's angle, radius and deviation."""
    T_WB = np.asarray(T_WB, dtype=np.float64)
    R_WB, p_WB = T_WB[:3, :3], T_WB[:3, 3]
    pts_W = ring.points_B @ R_WB.T + p_WB
    c_W = R_WB @ ring.centre_B + p_WB
    axis, up, right = ring_frame_W(R_WB, ring.axis_B)
    v = pts_W - c_W
    x_up = v @ up
    x_right = v @ right
    radius = np.hypot(x_up, x_right)
    angle = np.mod(np.arctan2(x_right, x_up), 2.0 * np.pi)
    return RingPoints(pts_W, angle, radius, radius - nominal_radius_m, c_W, axis, up, right)


def sector_medians(angle_rad: np.ndarray, values: np.ndarray, n_bins: int) -> np.ndarray:
    """(n_bins,) median of ``values`` per angular sector of width 2 pi / n_bins (NaN where empty)."""
    out = np.full(n_bins, np.nan)
    if values.size == 0:
        return out
    b = np.minimum((angle_rad * (n_bins / (2.0 * np.pi))).astype(np.int64), n_bins - 1)
    order = np.lexsort((values, b))
    bs, vs = b[order], values[order]
    counts = np.bincount(bs, minlength=n_bins)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    ok = counts > 0
    lo = starts[ok] + (counts[ok] - 1) // 2
    hi = starts[ok] + counts[ok] // 2
    out[ok] = 0.5 * (vs[lo] + vs[hi])
    return out


# ------------------------------------------------------------------------------ robust harmonic fit
def harmonic_design(theta: np.ndarray, order: int) -> np.ndarray:
    """(K, 1 + 2 order) columns [1, cos t, sin t, cos 2t, sin 2t, ...]."""
    cols = [np.ones_like(theta)]
    for k in range(1, order + 1):
        cols += [np.cos(k * theta), np.sin(k * theta)]
    return np.stack(cols, axis=1)


def _weighted_solve(A: np.ndarray, y: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Batched weighted least squares: A (K, P), y and w (M, K) -> (M, P)."""
    P = A.shape[1]
    WA = w[:, :, None] * A[None]  # (M, K, P)
    AtWA = np.swapaxes(WA, 1, 2) @ A + 1e-12 * np.eye(P)
    AtWy = (w * y) @ A
    return np.linalg.solve(AtWA, AtWy[..., None])[..., 0]


def robust_harmonic_fit(
    theta: np.ndarray, grid: np.ndarray, order: int = 4, scale_floor_m: float = 1e-4
) -> tuple[np.ndarray, np.ndarray]:
    """Fit ``r(theta)`` per row of ``grid`` (M, K), NaN = no data, robustly.

    Huber IRLS at order 2 (a stable start: mean radius, centre, ovality), then Tukey biweight
    IRLS at ``order`` so local dents and bumps get zero weight. Returns the coefficients
    (M, 1 + 2 order) and the robust residual scale per row (M,). Rows with too few sectors for
    the order fall back to order 2, rows with fewer than 5 sectors are NaN.
    """
    grid = np.atleast_2d(np.asarray(grid, dtype=np.float64))
    M, K = grid.shape
    valid = np.isfinite(grid)
    y = np.where(valid, grid, 0.0)
    w0 = valid.astype(np.float64)
    P = 1 + 2 * order
    A2 = harmonic_design(theta, 2)
    A = harmonic_design(theta, order)
    n_valid = valid.sum(axis=1)

    def scale_of(res, w):
        a = np.where(w > 0, np.abs(res), np.nan)
        with np.errstate(all="ignore"):
            s = 1.4826 * np.nanmedian(a, axis=1)
        return np.maximum(np.nan_to_num(s, nan=scale_floor_m), scale_floor_m)

    coef2 = _weighted_solve(A2, y, w0)
    for _ in range(4):  # Huber
        res = y - coef2 @ A2.T
        s = scale_of(res, w0)
        u = np.abs(res) / (1.345 * s[:, None])
        w = w0 * np.where(u <= 1.0, 1.0, 1.0 / np.maximum(u, 1e-12))
        coef2 = _weighted_solve(A2, y, w)
    coef = np.zeros((M, P))
    coef[:, : A2.shape[1]] = coef2
    w = w0.copy()
    for _ in range(6):  # Tukey biweight
        res = y - coef @ A.T
        s = scale_of(res, w0 * (w > 0))
        u = res / (4.685 * s[:, None])
        w = w0 * np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0)
        enough = (w > 1e-3).sum(axis=1) >= P + 3
        new = _weighted_solve(A, y, np.where(enough[:, None], w, w0))
        coef = np.where(enough[:, None], new, coef)
    res = y - coef @ A.T
    s = scale_of(res, w0 * (w > 0))
    few = n_valid < 2 * P
    if few.any():  # low order only where the ring covers too few sectors
        coef[few, A2.shape[1]:] = 0.0
        coef[few, : A2.shape[1]] = coef2[few]
    coef[n_valid < 5] = np.nan
    s[n_valid < 5] = np.nan
    return coef, s


def diameter_function(coef: np.ndarray, n: int = 180) -> tuple[np.ndarray, np.ndarray]:
    """Diameters ``D(theta) = r(theta) + r(theta + pi)`` on ``n`` angles in [0, pi): (theta (n,), D (M, n)).

    Only the even harmonics survive (odd ones are a centre shift and cancel)."""
    coef = np.atleast_2d(coef)
    order = (coef.shape[1] - 1) // 2
    theta = np.arange(n) * (np.pi / n)
    D = 2.0 * coef[:, :1] + np.zeros((1, n))
    for k in range(2, order + 1, 2):
        D = D + 2.0 * (coef[:, 2 * k - 1 : 2 * k] * np.cos(k * theta) + coef[:, 2 * k : 2 * k + 1] * np.sin(k * theta))
    return theta, D


# ------------------------------------------------------------------------------ the profile
@dataclass(frozen=True, eq=False)
class Profile:
    """Per-ring profile along chainage (M rings, K angular sectors). Metres and radians."""

    t_ns: np.ndarray  # (M,) int64
    chainage_m: np.ndarray  # (M,)
    diameter_m: np.ndarray  # (M,) mean diameter 2 r0 of the robust fit
    fitted_diameter_m: np.ndarray  # (M,) the front-end's ellipse diameter (2 b)
    dmax_m: np.ndarray  # (M,)
    dmin_m: np.ndarray  # (M,)
    ovality_pct: np.ndarray  # (M,) (Dmax - Dmin) / D_nom * 100
    oor_max_pct: np.ndarray  # (M,) largest |OOR| over the ring's sectors
    centre_W: np.ndarray  # (M, 3) refined ring centre (a point of the pipe axis)
    p_WB: np.ndarray  # (M, 3) body position at the ring time
    axis_W: np.ndarray  # (M, 3)
    up_W: np.ndarray  # (M, 3)
    right_W: np.ndarray  # (M, 3)
    quality: np.ndarray  # (M,)
    sector_angle_rad: np.ndarray  # (K,) sector centres
    radius_grid_m: np.ndarray  # (M, K) median radius per sector, NaN where empty
    residual_grid_m: np.ndarray  # (M, K) radius minus the robust low-order fit
    fit_scale_m: np.ndarray  # (M,) robust residual scale of each ring's fit
    nominal_diameter_m: float

    def __len__(self) -> int:
        return int(self.chainage_m.shape[0])

    @property
    def nominal_radius_m(self) -> float:
        return 0.5 * self.nominal_diameter_m

    @property
    def oor_grid_pct(self) -> np.ndarray:
        """(M, K) out-of-roundness per sector, percent of the nominal radius."""
        return (self.radius_grid_m - self.nominal_radius_m) / self.nominal_radius_m * 100.0

    def median_diameter_m(self) -> float:
        d = self.diameter_m[np.isfinite(self.diameter_m)]
        return float(np.median(d)) if d.size else float("nan")


class ProfileBuilder:
    """Accumulates rings one at a time; :meth:`finish` fits them all at once.

    ``add`` returns the ring's :class:`RingPoints` so a caller can stream them to the ring map.
    Memory: one sector grid row (n_bins floats) and a few scalars per ring.
    """

    def __init__(self, nominal_diameter_m: float, n_bins: int = 72, harmonics: int = 2):
        if not nominal_diameter_m > 0:
            raise ProfileError(f"nominal diameter: expected a positive diameter in metres, got {nominal_diameter_m}")
        if n_bins < 12:
            raise ProfileError(f"n_bins: expected at least 12 angular sectors, got {n_bins}")
        self.nominal_diameter_m = float(nominal_diameter_m)
        self.n_bins = int(n_bins)
        self.harmonics = int(harmonics)
        self._rows: list[np.ndarray] = []
        self._scalars: list[tuple] = []
        self._vecs: list[np.ndarray] = []

    def add(self, ring: RingObservation, T_WB: np.ndarray, chainage_m: float) -> RingPoints:
        """Add one ring with its pose and the chainage of the body at the ring time."""
        rp = ring_points_W(ring, T_WB, 0.5 * self.nominal_diameter_m)
        self._rows.append(sector_medians(rp.angle_rad, rp.radius_m, self.n_bins))
        # the ring cuts the pipe ahead of (or behind) the body: its chainage is the body's plus the
        # along-axis distance of the ring centre from the body origin
        ahead = float((rp.centre_W - np.asarray(T_WB)[:3, 3]) @ rp.axis_W)
        s_ring = float(chainage_m) + ahead
        self._scalars.append((ring.t_ns, s_ring, float(ring.diameter_m), float(ring.quality)))
        self._vecs.append(np.concatenate([rp.centre_W, np.asarray(T_WB)[:3, 3], rp.axis_W, rp.up_W, rp.right_W]))
        return replace(rp, chainage_m=s_ring)

    def finish(self) -> Profile:
        if not self._rows:
            raise ProfileError("profile: no laser rings were given (expected at least one RingObservation)")
        K = self.n_bins
        theta = (np.arange(K) + 0.5) * (2.0 * np.pi / K)
        # rings may be added out of time order (a refinement pass fills in frames): sort by time
        t_ns = np.array([s[0] for s in self._scalars], dtype=np.int64)
        order = np.argsort(t_ns, kind="stable")
        t_ns = t_ns[order]
        grid = np.vstack(self._rows)[order]
        chain = np.array([s[1] for s in self._scalars])[order]
        fitted_d = np.array([s[2] for s in self._scalars])[order]
        quality = np.array([s[3] for s in self._scalars])[order]
        vecs = np.vstack(self._vecs)[order]
        centre, p_WB, axis, up, right = (vecs[:, 3 * i : 3 * i + 3] for i in range(5))
        coef, scale = robust_harmonic_fit(theta, grid, order=self.harmonics)
        fit = coef @ harmonic_design(theta, self.harmonics).T
        residual = grid - fit
        centre_ref = centre + np.nan_to_num(coef[:, 1:2]) * up + np.nan_to_num(coef[:, 2:3]) * right
        _, D = diameter_function(coef)
        dmax, dmin = D.max(axis=1), D.min(axis=1)
        r_nom = 0.5 * self.nominal_diameter_m
        with np.errstate(all="ignore"):
            oor_max = np.nanmax(np.abs(grid - r_nom), axis=1) / r_nom * 100.0 if grid.size else np.zeros(0)
        return Profile(
            t_ns=t_ns,
            chainage_m=chain,
            diameter_m=2.0 * coef[:, 0],
            fitted_diameter_m=fitted_d,
            dmax_m=dmax,
            dmin_m=dmin,
            ovality_pct=(dmax - dmin) / self.nominal_diameter_m * 100.0,
            oor_max_pct=oor_max,
            centre_W=centre_ref,
            p_WB=p_WB,
            axis_W=axis,
            up_W=up,
            right_W=right,
            quality=quality,
            sector_angle_rad=theta,
            radius_grid_m=grid,
            residual_grid_m=residual,
            fit_scale_m=scale,
            nominal_diameter_m=self.nominal_diameter_m,
        )


def profile_subset(profile: Profile, mask) -> Profile:
    """The rings of ``profile`` selected by the (M,) bool mask or index array (same sectors)."""
    idx = np.arange(len(profile))[np.asarray(mask)]
    per_ring = {
        f: getattr(profile, f)[idx]
        for f in profile.__dataclass_fields__
        if isinstance(getattr(profile, f), np.ndarray) and f != "sector_angle_rad"
    }
    return replace(profile, **per_ring)


def chainage_at(traj: Trajectory, t_s, start_chainage_m: float = 0.0, min_step_m: float = 0.0) -> np.ndarray:
    """Chainage (metres) at times ``t_s``: distance travelled along ``traj`` plus the start chainage.

    ``min_step_m > 0`` measures the path on positions thinned to at least that spacing, so a noisy
    estimate that jitters while the crawler stands still does not accumulate phantom distance.
    """
    t_q = np.asarray(t_s, dtype=np.float64)
    if min_step_m > 0 and len(traj) > 2:
        keep = _thin(traj.p_WB, min_step_m)
        s_keep = distance_travelled(traj.subset(keep))
        # each pose: chainage of the last kept point plus its distance from it (not interpolated in
        # time, which would spread a stop's distance over its duration), made non-decreasing
        j = np.clip(np.searchsorted(keep, np.arange(len(traj)), side="right") - 1, 0, keep.size - 1)
        seg = np.append(np.diff(s_keep), 0.0)
        d = np.minimum(np.linalg.norm(traj.p_WB - traj.p_WB[keep[j]], axis=1), seg[j])
        s = np.maximum.accumulate(s_keep[j] + d)
    else:
        s = distance_travelled(traj)
    return start_chainage_m + np.interp(t_q, traj.t_s, s)


def _thin(p: np.ndarray, step: float) -> np.ndarray:
    """Indices of positions at least ``step`` apart, walking along the path (first and last kept)."""
    keep = [0]
    last = p[0]
    # chunked vectorised search: next index whose distance from the last kept point >= step
    i = 1
    n = len(p)
    while i < n:
        j_end = min(n, i + 4096)
        d = np.linalg.norm(p[i:j_end] - last, axis=1)
        hit = np.flatnonzero(d >= step)
        if hit.size == 0:
            i = j_end
            continue
        k = i + int(hit[0])
        keep.append(k)
        last = p[k]
        i = k + 1
    if keep[-1] != n - 1:
        keep.append(n - 1)
    return np.array(keep)


def poses_at(traj: Trajectory, t_s) -> tuple[np.ndarray, np.ndarray]:
    """(R_WB (M, 3, 3), p_WB (M, 3)) at times ``t_s`` (any order, repeats allowed) within the span:
    positions linear, rotations along the geodesic between the neighbouring poses."""
    t_q = np.asarray(t_s, dtype=np.float64)
    n = len(traj)
    if n == 1:
        return np.repeat(traj.R_WB, t_q.size, axis=0), np.repeat(traj.p_WB, t_q.size, axis=0)
    i1 = np.clip(np.searchsorted(traj.t_s, t_q, side="right"), 1, n - 1)
    i0 = i1 - 1
    u = np.clip((t_q - traj.t_s[i0]) / (traj.t_s[i1] - traj.t_s[i0]), 0.0, 1.0)
    p = traj.p_WB[i0] + u[:, None] * (traj.p_WB[i1] - traj.p_WB[i0])
    R0 = lie.quat_wxyz_to_R(traj.quat_wxyz[i0])
    R1 = lie.quat_wxyz_to_R(traj.quat_wxyz[i1])
    d = lie.so3_log(np.swapaxes(R0, -1, -2) @ R1)
    return R0 @ lie.so3_exp(u[:, None] * d), p


def compute_profile(
    rings: Sequence[RingObservation],
    traj: Trajectory,
    nominal_diameter_m: float,
    start_chainage_m: float = 0.0,
    n_bins: int = 72,
    harmonics: int = 2,
    min_step_m: float = 0.1,
) -> Profile:
    """The profile of ``rings`` registered with ``traj`` (interpolated at each ring time).

    Rings outside the trajectory's time span are dropped with a warning. Chainage is measured on
    positions thinned to ``min_step_m`` (see :func:`chainage_at`)."""
    if len(rings) == 0:
        raise ProfileError("profile: no laser rings were given (expected at least one RingObservation)")
    t_s = np.array([r.t_ns for r in rings], dtype=np.int64) * 1e-9
    inside = (t_s >= traj.t_s[0]) & (t_s <= traj.t_s[-1])
    if not inside.any():
        raise ProfileError(
            f"profile: no ring time lies within the trajectory {traj.name} "
            f"([{traj.t_s[0]:.3f}, {traj.t_s[-1]:.3f}] s; rings [{t_s.min():.3f}, {t_s.max():.3f}] s)"
        )
    if not inside.all():
        logger.warning(
            "profile: %d of %d rings lie outside the trajectory's time span; dropped", int((~inside).sum()), len(rings)
        )
    idx = np.flatnonzero(inside)
    order = idx[np.argsort(t_s[idx], kind="stable")]
    t_sorted = t_s[order]
    R_WB, p_WB = poses_at(traj, t_sorted)
    T_WB = lie.se3_from_Rp(R_WB, p_WB)
    chain = chainage_at(traj, t_sorted, start_chainage_m, min_step_m)
    b = ProfileBuilder(nominal_diameter_m, n_bins, harmonics)
    for k, i in enumerate(order):
        b.add(rings[i], T_WB[k], chain[k])
    return b.finish()
