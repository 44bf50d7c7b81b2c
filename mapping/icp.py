"""KISS-ICP scan-to-map increments with a covariance that exposes degenerate directions.

:class:`IcpOdometry` follows ``kiss_icp.kiss_icp.KissICP`` (double voxelisation of each scan,
adaptive correspondence threshold, robust point-to-point ICP against a voxel hash map, map
update at the registered pose) but takes the initial guess from the filter's prediction
instead of a constant-velocity model, caps the iterations, and returns the increment with a
covariance. No deskewing: the crawler moves a few centimetres per scan.

Covariance. The Gauss-Newton information of point-to-point ICP with *fixed* correspondences,
``sum_i J_i^T J_i`` with ``J_i = [-R [p_i]x, I]``, has the identity in its translation block
whatever the geometry, so it cannot show that a straight pipe leaves the motion along its
axis unobserved: there the nearest neighbour just slides along the wall. What ICP really
constrains is the component of each point-to-point residual along the local surface normal
(Censi 2007; the point-to-plane Hessian used in degeneracy analyses, Zhang et al. 2016). So
:func:`icp_information` projects each point-to-point residual onto the normal of the map at
its correspondence (PCA of the map's k nearest points) and accumulates
``Lambda = sum_i J_i^T n_i n_i^T J_i / sigma^2`` over the 6 increment parameters
``[dtheta, dp]`` (right perturbation, as :mod:`pipeodo.core.types` covariances). In a straight pipe
the normals are radial: translation along the axis and rotation about it get (near) zero
information (normals from 30 neighbours: with 4 mm range noise, 8 neighbours leave normal
errors whose squares alone give the axis ~3 % of the radial information). A torus (elbow) has
its own near-symmetry, sliding round the bend (a rotation about the bend axis with a
translation), but the pure axial translation is constrained there. The eigen-analysis is done on the
information with rotations scaled to arc
length at the mean point range (so metres and radians compare), and the covariance is the
inverse of ``Lambda`` plus a weak prior (``prior_sigma_rad``, ``prior_sigma_m``), so degenerate
directions come out with prior-sized variance instead of inf, and ``degenerate`` lists them.
The information along degenerate directions (what is left there is normal-estimation noise)
is dropped before the inversion, and the solution is remapped (Zhang, Kaess, Singh 2016): along
those directions the increment keeps the filter's prediction instead of ICP's wandering.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from pipeodo.core.errors import PipeodoError
from pipeodo.core.lie import hat

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class IcpIncrement:
    """Relative motion ``T_prev_curr`` of the sensor between two scans (4x4, sensor frame)."""

    T_prev_curr: np.ndarray
    cov: np.ndarray  # (6, 6) over [dtheta, dp] of the increment (right perturbation)
    information: np.ndarray  # (6, 6) Lambda (without the prior)
    eigenvalues: np.ndarray  # (6,) ascending, of the length-scaled information
    eigenvectors: np.ndarray  # (6, 6) columns, [dtheta * L, dp] coordinates
    degenerate: np.ndarray  # (k, 6) unit directions (scaled coordinates) with little information
    n_correspondences: int
    rms_m: float  # RMS point-to-plane residual at the solution
    converged: bool  # False for the first scan (no map yet) or too few correspondences

    @property
    def degeneracy_ratio(self) -> float:
        """lambda_min / lambda_max of the scaled information (0: fully degenerate direction)."""
        return float(self.eigenvalues[0] / self.eigenvalues[-1]) if self.eigenvalues[-1] > 0 else 0.0


def _as_cloud(points) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise PipeodoError(f"ICP: expected an (N, 3) LiDAR scan, got shape {p.shape}")
    return p[np.isfinite(p).all(axis=1)]


def icp_information(
    points_curr: np.ndarray,
    T_map_prev: np.ndarray,
    T_prev_curr: np.ndarray,
    map_points: np.ndarray,
    max_distance_m: float,
    sigma_m: float,
    k_normal: int = 30,
    tree: cKDTree | None = None,
    max_points: int = 800,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Point-to-plane information of the increment ``T_prev_curr`` (see module docstring).

    At most ``max_points`` scan points (a fixed random subset) are evaluated and the
    information is scaled by (all / evaluated), an unbiased estimate of the full sum.
    Returns (Lambda (6, 6) over [dtheta, dp], residuals (M,), number of correspondences M,
    counted over the evaluated subset and scaled to the whole scan).
    """
    n_all = len(points_curr)
    if n_all == 0 or len(map_points) == 0:
        return np.zeros((6, 6)), np.zeros(0), 0
    scale = 1.0
    if n_all > max_points:
        sel = np.random.default_rng(0).choice(n_all, max_points, replace=False)
        points_curr = points_curr[sel]
        scale = n_all / max_points
    T_map_curr = T_map_prev @ T_prev_curr
    R_new, R_prev = T_map_curr[:3, :3], T_map_prev[:3, :3]
    q = points_curr @ R_new.T + T_map_curr[:3, 3]
    if tree is None:  # only the map near this scan matters
        lo, hi = q.min(axis=0) - max_distance_m, q.max(axis=0) + max_distance_m
        near = np.all((map_points >= lo) & (map_points <= hi), axis=1)
        map_points = map_points[near]
        if len(map_points) < 6:
            return np.zeros((6, 6)), np.zeros(0), 0
        tree = cKDTree(map_points)
    dist, idx = tree.query(q, k=1, distance_upper_bound=max_distance_m)
    ok = np.isfinite(dist)
    if ok.sum() < 6:
        return np.zeros((6, 6)), np.zeros(0), int(ok.sum())
    p, q, tgt = points_curr[ok], q[ok], map_points[idx[ok]]
    k = min(k_normal, len(map_points))
    _, nb = tree.query(tgt, k=k)
    X = map_points[nb]
    X = X - X.mean(axis=1, keepdims=True)
    _, V = np.linalg.eigh(np.einsum("nki,nkj->nij", X, X))
    n = V[:, :, 0]  # (M, 3) normals of the map at the correspondences
    r = np.einsum("ni,ni->n", n, q - tgt)
    # d q / d dtheta = -R_new [p]x ; d q / d dp = R_prev
    J_rot = -np.einsum("ni,nij->nj", n @ R_new, hat(p))
    J_pos = n @ R_prev
    J = np.concatenate([J_rot, J_pos], axis=1)
    return scale * (J.T @ J) / sigma_m**2, r, int(round(scale * len(r)))


def analyse_information(Lam: np.ndarray, length_m: float, ratio: float = 1e-3):
    """Eigen-analysis with rotations scaled by ``length_m`` -> (eigvals, eigvecs, degenerate dirs)."""
    S = np.diag([1 / length_m] * 3 + [1.0] * 3)  # x_scaled = [dtheta * L, dp]
    Ls = S @ Lam @ S
    w, V = np.linalg.eigh(Ls)
    w = np.maximum(w, 0.0)
    deg = V[:, w < ratio * max(w[-1], 1e-300)].T
    return w, V, deg


def remap_solution(T_inc: np.ndarray, T_pred: np.ndarray, degenerate: np.ndarray, length_m: float) -> np.ndarray:
    """Solution remapping (Zhang et al. 2016): keep the prediction along degenerate directions.

    The correction ``[dtheta, dp]`` from ``T_pred`` to ``T_inc`` (right perturbation) is
    projected, in length-scaled coordinates, onto the complement of ``degenerate`` (k, 6).
    """
    from pipeodo.core.lie import so3_exp, so3_log

    R_p, t_p = T_pred[:3, :3], T_pred[:3, 3]
    d = np.concatenate([so3_log(R_p.T @ T_inc[:3, :3]) * length_m, T_inc[:3, 3] - t_p])
    d = d - degenerate.T @ (degenerate @ d)
    out = np.eye(4)
    out[:3, :3] = R_p @ so3_exp(d[:3] / length_m)
    out[:3, 3] = t_p + d[3:]
    return out


class IcpOdometry:
    """Scan-to-map KISS-ICP with the filter's prediction as initial guess.

    ``register(points, T_pred)`` takes a scan (N, 3) in the sensor frame and the predicted
    motion ``T_prev_curr`` of the sensor since the previous scan (identity if None), and
    returns an :class:`IcpIncrement`. ``pose`` is the sensor pose in the map frame.
    """

    def __init__(
        self,
        voxel_m: float = 0.05,
        max_range_m: float = 6.0,
        min_range_m: float = 0.4,
        max_points_per_voxel: int = 10,
        max_iterations: int = 30,
        convergence: float = 1e-4,
        initial_threshold_m: float = 0.1,
        min_motion_m: float = 0.005,
        fixed_threshold_m: float | None = None,
        sigma_m: float = 0.004,
        prior_sigma_rad: float = 0.1,
        prior_sigma_m: float = 0.1,
        degeneracy_ratio: float = 1e-3,
        remap_degenerate: bool = True,
        min_points: int = 30,
    ):
        from kiss_icp.mapping import VoxelHashMap
        from kiss_icp.registration import Registration
        from kiss_icp.pybind import kiss_icp_pybind

        self.voxel_m = voxel_m
        self.max_range_m, self.min_range_m = max_range_m, min_range_m
        self.sigma_m = sigma_m
        self.degeneracy_ratio = degeneracy_ratio
        self.remap_degenerate = remap_degenerate
        self.min_points = min_points
        self._prior = np.diag([prior_sigma_rad**-2] * 3 + [prior_sigma_m**-2] * 3)
        self._map = VoxelHashMap(
            voxel_size=voxel_m, max_distance=max_range_m, max_points_per_voxel=max_points_per_voxel
        )
        self._reg = Registration(
            max_num_iterations=max_iterations, convergence_criterion=convergence, max_num_threads=1
        )
        self._fixed = fixed_threshold_m
        self._adaptive = kiss_icp_pybind._AdaptiveThreshold(
            initial_threshold=initial_threshold_m, min_motion_th=min_motion_m, max_range=max_range_m
        )
        self._vds = kiss_icp_pybind._voxel_down_sample
        self._vec = kiss_icp_pybind._Vector3dVector
        self.pose = np.eye(4)
        self.n_scans = 0

    def _voxel(self, p: np.ndarray, size: float) -> np.ndarray:
        return np.asarray(self._vds(self._vec(p), size))

    def threshold(self) -> float:
        return self._fixed if self._fixed is not None else float(self._adaptive._compute_threshold())

    def register(self, points, T_pred: np.ndarray | None = None) -> IcpIncrement:
        p = _as_cloud(points)
        r = np.linalg.norm(p, axis=1)
        p = p[(r >= self.min_range_m) & (r <= self.max_range_m)]
        frame = self._voxel(p, 0.5 * self.voxel_m)
        source = self._voxel(frame, 1.5 * self.voxel_m)
        T_pred = np.eye(4) if T_pred is None else np.asarray(T_pred, dtype=np.float64)
        guess = self.pose @ T_pred
        self.n_scans += 1
        if len(source) < self.min_points:  # nothing to register (blocked view, dropout)
            log.debug("ICP: %d points after voxelisation < %d, prediction kept", len(source), self.min_points)
            self.pose = guess
            return self._result(T_pred, np.zeros((6, 6)), np.zeros(0), 0, source, converged=False)
        if self._map.empty():
            self._map.update(frame, guess)
            self.pose = guess
            return self._result(T_pred, np.zeros((6, 6)), np.zeros(0), 0, source, converged=False)
        sigma = self.threshold()
        new_pose = self._reg.align_points_to_map(
            points=source, voxel_map=self._map, initial_guess=guess, max_correspondance_distance=3 * sigma, kernel=sigma
        )
        if self._fixed is None:
            self._adaptive._update_model_deviation(model_deviation=np.linalg.inv(guess) @ new_pose)
        T_inc = np.linalg.inv(self.pose) @ new_pose
        map_pts = self._map.point_cloud()
        Lam, res, m = icp_information(source, self.pose, T_inc, map_pts, 3 * sigma, self.sigma_m)
        if len(res):
            # residuals at the solution wider than the range noise (voxel map, registration
            # error): scale the information down to them (never up)
            rms = float(np.sqrt(np.mean(res**2)))
            Lam = Lam * min(1.0, (self.sigma_m / max(rms, 1e-12)) ** 2)
        L = self._length(source)
        _, _, deg = analyse_information(Lam, L, self.degeneracy_ratio)
        if self.remap_degenerate and len(deg):
            T_inc = remap_solution(T_inc, T_pred, deg, L)
            new_pose = self.pose @ T_inc
        self._map.update(frame, new_pose)
        self.pose = new_pose
        return self._result(T_inc, Lam, res, m, source, converged=m >= 6)

    @staticmethod
    def _length(source) -> float:
        return float(np.mean(np.linalg.norm(source, axis=1))) if len(source) else 1.0

    def _result(self, T_inc, Lam, res, m, source, converged) -> IcpIncrement:
        L = self._length(source)
        w, V, deg = analyse_information(Lam, L, self.degeneracy_ratio)
        # degenerate directions carry no information, only normal-estimation noise: drop it,
        # so the covariance there is the prior's (the filter's prediction then rules)
        S_inv = np.diag([L] * 3 + [1.0] * 3)
        keep = np.where(w >= self.degeneracy_ratio * max(w[-1], 1e-300), w, 0.0)
        Lam_clean = S_inv @ (V * keep) @ V.T @ S_inv
        cov = np.linalg.inv(Lam_clean + self._prior)
        return IcpIncrement(
            T_prev_curr=T_inc,
            cov=0.5 * (cov + cov.T),
            information=Lam,
            eigenvalues=w,
            eigenvectors=V,
            degenerate=deg,
            n_correspondences=m,
            rms_m=float(np.sqrt(np.mean(res**2))) if len(res) else float("nan"),
            converged=converged,
        )
