"""Trajectory evaluation: evo-compatible association, alignment, ATE, RPE and drift.

Definitions (DESIGN.md; the numbers equal evo's on the same inputs):

* Association (:func:`associate`) is ``evo.core.sync.associate_trajectories`` with the
  nearest-time method: the trajectory with fewer poses is matched pose by pose to the nearest
  stamp of the other within ``max_diff`` (0.01 s), after adding ``offset_s`` to the stamps
  of the *second* (estimate) trajectory, as ``evo_ape --t_offset`` does.
* ATE (:func:`ate`) is ``evo_ape ref est -a``: SE(3) Umeyama alignment of the estimate's
  positions onto the reference's over all matched poses, then the statistics of
  ``|p_est_aligned - p_ref|``.
* RPE (:func:`rpe`) is ``evo_rpe ref est --delta D --delta_unit m`` (translation part,
  consecutive pairs): pairs are cut from the *estimate's* path every D metres of travel and
  the error is the translation of ``(Q_i^-1 Q_j)^-1 (P_i^-1 P_j)``.
* ``drift_pct`` (:func:`drift_pct`) follows the VILL-SLAM evaluation: yaw + translation
  (4-DoF, closed form) alignment on the first ``align_first_m`` metres of ground-truth travel,
  then ``100 * max |p_est_aligned - p_ref| / path_length(ref)`` over all matched poses.

"First N metres" always counts the ground truth's travel along the matched poses: the
estimate's own scale may be wrong, the reference's is not.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from pipeodo.core import lie
from pipeodo.core.errors import TrajectoryError
from pipeodo.core.trajectory import Trajectory, distance_travelled, path_length_m

logger = logging.getLogger(__name__)

MAX_DIFF_S = 0.01
MIN_MATCHED = 3


class DegenerateAlignmentError(TrajectoryError):
    """The positions do not determine an SE(3) alignment (all on one line or at one point)."""


# ---------------------------------------------------------------------------------- association
def matching_time_indices(
    stamps_1: np.ndarray, stamps_2: np.ndarray, max_diff: float = MAX_DIFF_S, offset_2: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised ``evo.core.sync.matching_time_indices`` for sorted ``stamps_2``.

    For every stamp of ``stamps_1``, the index of the nearest stamp of ``stamps_2 + offset_2``
    within ``max_diff`` (ties go to the earlier stamp, as in evo). Returns two int arrays.
    """
    s1 = np.asarray(stamps_1, dtype=np.float64)
    s2 = np.asarray(stamps_2, dtype=np.float64) + offset_2
    if s1.size == 0 or s2.size == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    in_range = (s1 >= s2[0] - max_diff) & (s1 <= s2[-1] + max_diff)
    idx = np.searchsorted(s2, s1, side="right")
    idx = np.minimum(idx, s2.size - 1)
    diff_ub = s2[idx] - s1
    has_lb = idx > 0
    diff_lb = np.where(has_lb, s1 - s2[np.maximum(idx - 1, 0)], np.inf)
    take_ub = (diff_ub <= max_diff) & (diff_ub < diff_lb)
    take_lb = ~take_ub & (diff_lb <= max_diff) & (diff_lb <= diff_ub)
    ok = in_range & (take_ub | take_lb)
    best = np.where(take_ub, idx, idx - 1)
    i1 = np.nonzero(ok)[0]
    return i1.astype(np.int64), best[ok].astype(np.int64)


def associate(
    ref: Trajectory, est: Trajectory, max_diff: float = MAX_DIFF_S, offset_s: float = 0.0
) -> tuple[Trajectory, Trajectory]:
    """Matched copies (ref_m, est_m) with equal length, as ``evo.core.sync.associate_trajectories``.

    ``offset_s`` is added to ``est``'s stamps for the matching only; both outputs keep their
    own stamps. Raises :class:`TrajectoryError` when nothing matches.
    """
    second_longer = len(est) > len(ref)
    short, long_ = (ref, est) if second_longer else (est, ref)
    i_short, i_long = matching_time_indices(
        short.t_s, long_.t_s, max_diff, offset_s if second_longer else -offset_s
    )
    if i_short.size == 0:
        raise TrajectoryError(
            f"no matching stamps between {ref.name} [{_span(ref)}] and {est.name} [{_span(est)}] "
            f"within {max_diff} s with time offset {offset_s} s added to {est.name}; "
            "the trajectories do not overlap in time (check --offset)"
        )
    short_m = _take(short, i_short)
    long_m = _take(long_, i_long)
    return (short_m, long_m) if second_longer else (long_m, short_m)


def _take(traj: Trajectory, idx: np.ndarray) -> Trajectory:
    # evo may match one long-trajectory pose twice; keep that (no monotonicity check needed
    # for the matched copy, so bypass the strictly-increasing validation only in that case).
    if idx.size > 1 and np.any(np.diff(idx) <= 0):
        out = object.__new__(Trajectory)
        object.__setattr__(out, "t_s", traj.t_s[idx])
        object.__setattr__(out, "p_WB", traj.p_WB[idx])
        object.__setattr__(out, "quat_wxyz", traj.quat_wxyz[idx])
        object.__setattr__(out, "name", traj.name)
        return out
    return traj.subset(idx)


def _span(traj: Trajectory) -> str:
    if len(traj) == 0:
        return "empty"
    return f"{traj.t_s[0]:.3f}..{traj.t_s[-1]:.3f} s"


# ---------------------------------------------------------------------------------- alignment
@dataclass(frozen=True)
class Alignment:
    """A similarity y ~= s * R @ x + t mapping estimate coordinates onto reference coordinates."""

    R: np.ndarray
    t: np.ndarray
    s: float = 1.0

    @property
    def T(self) -> np.ndarray:
        """(4, 4) transform (scale not included)."""
        return lie.se3_from_Rp(self.R, self.t)

    def apply_points(self, p: np.ndarray) -> np.ndarray:
        return self.s * (np.asarray(p) @ self.R.T) + self.t

    def apply(self, traj: Trajectory) -> Trajectory:
        """The trajectory with positions mapped by s R p + t and rotations by R."""
        R_new = self.R @ traj.R_WB
        return Trajectory(traj.t_s, self.apply_points(traj.p_WB), lie.R_to_quat_wxyz(R_new), name=traj.name)


def align_umeyama(x: np.ndarray, y: np.ndarray, with_scale: bool = False) -> Alignment:
    """Least-squares (Umeyama 1991) R, t (and s) minimising sum |y_i - (s R x_i + t)|^2.

    x, y: (N, 3) corresponding points (estimate, reference). As ``evo.core.geometry.umeyama_alignment``.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 2 or x.shape[1] != 3:
        raise TrajectoryError(f"alignment needs two (N, 3) point sets of equal shape, got {x.shape} and {y.shape}")
    n = x.shape[0]
    mean_x = x.mean(axis=0)
    mean_y = y.mean(axis=0)
    xc = x - mean_x
    yc = y - mean_y
    sigma_x = np.sum(xc * xc) / n
    cov = (yc.T @ xc) / n
    U, d, Vt = np.linalg.svd(cov)
    if np.count_nonzero(d > np.finfo(d.dtype).eps) < 2:
        raise DegenerateAlignmentError(
            f"SE(3) alignment is degenerate on {n} poses: the positions lie on a line or a point "
            "(need motion in at least two directions)"
        )
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0.0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float(np.trace(np.diag(d) @ S) / sigma_x) if with_scale else 1.0
    t = mean_y - s * (R @ mean_x)
    return Alignment(R, t, s)


def align_yaw_translation(x: np.ndarray, y: np.ndarray) -> Alignment:
    """Closed-form 4-DoF alignment: rotation about W's z (yaw) and translation.

    Minimises sum |y_i - (Rz(psi) x_i + t)|^2: with centred points, psi = atan2(sum (x X y)_z,
    sum (x . y)_xy) and t = mean_y - Rz mean_x.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 2 or x.shape[1] != 3 or x.shape[0] < 1:
        raise TrajectoryError(f"alignment needs two (N, 3) point sets of equal shape, got {x.shape} and {y.shape}")
    mean_x = x.mean(axis=0)
    mean_y = y.mean(axis=0)
    xc = x - mean_x
    yc = y - mean_y
    s_dot = np.sum(xc[:, 0] * yc[:, 0] + xc[:, 1] * yc[:, 1])
    s_cross = np.sum(xc[:, 0] * yc[:, 1] - xc[:, 1] * yc[:, 0])
    psi = float(np.arctan2(s_cross, s_dot)) if (s_dot != 0.0 or s_cross != 0.0) else 0.0
    c, s = np.cos(psi), np.sin(psi)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return Alignment(R, mean_y - R @ mean_x)


def first_metres_count(ref: Trajectory, metres: float) -> int:
    """Number of leading poses whose ground-truth travel from the first pose is <= ``metres``."""
    d = distance_travelled(ref)
    total = float(d[-1]) if d.size else 0.0
    if metres > total:
        raise TrajectoryError(
            f"{ref.name}: path of the matched poses is {total:.3f} m, shorter than the {metres:g} m "
            "alignment length (lower --align-first-m)"
        )
    return int(np.searchsorted(d, metres, side="right"))


def align(
    est: Trajectory, ref: Trajectory, first_m: float | None = None, method: str = "se3"
) -> Alignment:
    """Align matched ``est`` onto ``ref`` on all poses or on the first ``first_m`` metres of ``ref``.

    method: "se3" (Umeyama), "sim3" (Umeyama with scale) or "yaw" (4-DoF yaw + translation).
    """
    if len(est) != len(ref):
        raise TrajectoryError(f"align: {len(est)} estimate poses vs {len(ref)} reference poses; associate first")
    n = len(ref) if first_m is None or first_m <= 0 else first_metres_count(ref, first_m)
    if n < MIN_MATCHED:
        raise TrajectoryError(
            f"{ref.name}: only {n} poses within the first {first_m} m, need at least {MIN_MATCHED} to align"
        )
    x, y = est.p_WB[:n], ref.p_WB[:n]
    if method == "se3":
        return align_umeyama(x, y, with_scale=False)
    if method == "sim3":
        return align_umeyama(x, y, with_scale=True)
    if method == "yaw":
        return align_yaw_translation(x, y)
    raise TrajectoryError(f"alignment method {method!r} unknown, expected 'se3', 'sim3' or 'yaw'")


# ---------------------------------------------------------------------------------- metrics
def _stats(err: np.ndarray) -> dict[str, float]:
    return {
        "rmse": float(np.sqrt(np.mean(err * err))),
        "mean": float(np.mean(err)),
        "median": float(np.median(err)),
        "std": float(np.std(err)),
        "min": float(np.min(err)),
        "max": float(np.max(err)),
        "sse": float(np.sum(err * err)),
    }


def _check_matched(ref: Trajectory, est: Trajectory) -> None:
    if len(ref) != len(est):
        raise TrajectoryError(f"{len(est)} estimate poses vs {len(ref)} reference poses; associate first")
    if len(ref) < MIN_MATCHED:
        raise TrajectoryError(
            f"only {len(ref)} matched poses between {ref.name} and {est.name}, need at least {MIN_MATCHED}"
        )


def ate(ref: Trajectory, est: Trajectory, align_method: str | None = "se3") -> dict[str, float]:
    """Absolute trajectory error (translation) of matched trajectories, as ``evo_ape -a``.

    Returns {"rmse", "mean", "median", "std", "min", "max", "sse"} in metres.
    """
    _check_matched(ref, est)
    p = est.p_WB
    if align_method is not None:
        p = align(est, ref, None, align_method).apply_points(p)
    return _stats(np.linalg.norm(p - ref.p_WB, axis=1))


def _rpe_pair_ids(p: np.ndarray, delta_m: float) -> np.ndarray:
    """Indices cut every ``delta_m`` of travel: evo's ``filter_pairs_by_path`` (consecutive pairs).

    evo resets an accumulator at each cut and adds step lengths one by one; the same float
    summation order is kept here (numba loop) so that the cuts agree exactly.
    """
    steps = np.linalg.norm(p[1:] - p[:-1], axis=1)
    return _cut_ids(np.ascontiguousarray(steps), float(delta_m))


def _cut_ids_py(steps: np.ndarray, delta: float) -> np.ndarray:
    ids = np.empty(steps.size + 1, dtype=np.int64)
    ids[0] = 0
    k = 1
    acc = 0.0
    for i in range(steps.size):
        acc += steps[i]
        if acc >= delta:
            ids[k] = i + 1
            k += 1
            acc = 0.0
    return ids[:k]


try:
    from numba import njit

    _cut_ids = njit(cache=True, nogil=True)(_cut_ids_py)
except ImportError:  # pragma: no cover - numba is a runtime dependency
    _cut_ids = _cut_ids_py


def rpe(ref: Trajectory, est: Trajectory, delta_m: float = 1.0) -> dict[str, float]:
    """Relative pose error, translation part, per ``delta_m`` metres of the estimate's travel.

    As ``evo.core.metrics.RPE(translation_part, delta_m, Unit.meters, all_pairs=False)`` with
    data (ref, est). Returns the statistics (metres) plus "pairs". Raises when no pair fits.
    """
    _check_matched(ref, est)
    if delta_m <= 0:
        raise TrajectoryError(f"RPE delta must be positive, got {delta_m} m")
    ids = _rpe_pair_ids(est.p_WB, delta_m)
    if ids.size < 2:
        raise TrajectoryError(
            f"{est.name}: path {path_length_m(est):.3f} m is shorter than the RPE delta {delta_m:g} m"
        )
    i, j = ids[:-1], ids[1:]
    Q = ref.T_WB
    P = est.T_WB
    Q_rel = lie.se3_inverse(Q[i]) @ Q[j]
    P_rel = lie.se3_inverse(P[i]) @ P[j]
    E = lie.se3_inverse(Q_rel) @ P_rel
    out = _stats(np.linalg.norm(E[:, :3, 3], axis=1))
    out["pairs"] = int(i.size)
    return out


def drift_pct(ref: Trajectory, est: Trajectory, align_first_m: float = 10.0) -> float:
    """VILL-SLAM drift: yaw+translation alignment on the first ``align_first_m`` metres of ``ref``
    (0 or None: the whole path), then 100 * max position error / path length of ``ref``
    (matched trajectories)."""
    _check_matched(ref, est)
    length = path_length_m(ref)
    if length <= 0.0:
        raise TrajectoryError(f"{ref.name}: the matched ground truth does not move (path length 0 m)")
    a = align(est, ref, align_first_m, "yaw")
    err = np.linalg.norm(a.apply_points(est.p_WB) - ref.p_WB, axis=1)
    return float(100.0 * np.max(err) / length)


def evaluate(
    est: Trajectory,
    gt: Trajectory,
    align_first_m: float = 10.0,
    offset_s: float = 0.0,
    max_diff_s: float = MAX_DIFF_S,
    rpe_delta_m: float = 1.0,
) -> dict:
    """All figures of an estimate against ground truth, as one JSON-ready dict.

    Keys: ``ate_rmse_m``, ``ate_max_m``, ``ate_mean_m``, ``ate_median_m``, ``ate_std_m`` (SE(3)
    alignment on the whole path), ``drift_pct`` (yaw+translation on the first ``align_first_m``),
    ``drift_max_error_m``, ``path_length_m`` (matched ground truth), ``rpe_delta_m``,
    ``rpe_rmse_m``, ``rpe_mean_m``, ``rpe_max_m``, ``rpe_pairs`` (None when the path is shorter
    than ``rpe_delta_m``), ``matched_poses``, ``est_poses``, ``gt_poses``, ``duration_s``,
    ``offset_s``, ``align_first_m``.

    ``align_first_m`` <= 0 aligns the drift on the whole path. When the positions do not span
    two directions (a perfectly straight, noise-free run) the SE(3) alignment of evo is
    undetermined: the ``ate_*`` values are then None, ``ate_note`` says why, and a warning is
    logged; drift_pct (4-DoF alignment) is still defined.
    """
    gt_m, est_m = associate(gt, est, max_diff=max_diff_s, offset_s=offset_s)
    if len(gt_m) < MIN_MATCHED:
        raise TrajectoryError(
            f"only {len(gt_m)} poses of {est.name} match {gt.name} within {max_diff_s} s "
            f"(offset {offset_s} s), need at least {MIN_MATCHED}"
        )
    length = path_length_m(gt_m)
    if align_first_m is None:
        align_first_m = 0.0
    if length <= 0.0:
        raise TrajectoryError(f"{gt.name}: the matched ground truth does not move (path length 0 m)")
    if length < align_first_m:
        raise TrajectoryError(
            f"{gt.name}: matched ground-truth path is {length:.3f} m, shorter than the "
            f"{align_first_m:g} m alignment length for drift_pct (lower --align-first-m)"
        )
    try:
        a: dict = ate(gt_m, est_m, "se3")
        ate_note = None
    except DegenerateAlignmentError as exc:
        logger.warning("ATE not computed: %s", exc)
        a = dict.fromkeys(("rmse", "max", "mean", "median", "std"))
        ate_note = str(exc)
    drift_a = align(est_m, gt_m, align_first_m, "yaw")
    drift_err = np.linalg.norm(drift_a.apply_points(est_m.p_WB) - gt_m.p_WB, axis=1)
    out: dict = {
        "ate_rmse_m": a["rmse"],
        "ate_max_m": a["max"],
        "ate_mean_m": a["mean"],
        "ate_median_m": a["median"],
        "ate_std_m": a["std"],
        "ate_note": ate_note,
        "drift_pct": float(100.0 * np.max(drift_err) / length),
        "drift_max_error_m": float(np.max(drift_err)),
        "path_length_m": float(length),
        "rpe_delta_m": float(rpe_delta_m),
        "rpe_rmse_m": None,
        "rpe_mean_m": None,
        "rpe_max_m": None,
        "rpe_pairs": 0,
        "matched_poses": len(gt_m),
        "est_poses": len(est),
        "gt_poses": len(gt),
        "duration_s": float(gt_m.t_s[-1] - gt_m.t_s[0]),
        "offset_s": float(offset_s),
        "align_first_m": float(align_first_m),
    }
    if path_length_m(est_m) >= rpe_delta_m:
        try:
            r = rpe(gt_m, est_m, rpe_delta_m)
        except TrajectoryError as exc:
            logger.warning("RPE skipped: %s", exc)
        else:
            out.update(rpe_rmse_m=r["rmse"], rpe_mean_m=r["mean"], rpe_max_m=r["max"], rpe_pairs=r["pairs"])
    else:
        logger.warning("RPE skipped: estimate path %.3f m shorter than delta %g m", path_length_m(est_m), rpe_delta_m)
    return out
