"""Elbows (bends) from the heading change of the trajectory.

1. The path is resampled on a uniform chainage grid (positions thinned as for the profile's
   chainage, so stops add nothing); the tangent at each cell is the chord direction over
   ``+- smooth_D x D`` (a low-pass on the position noise).
2. The turn rate ``omega = |d tangent / ds|`` has a robust noise floor measured on the run itself;
   cells above ``max(median + z sigma, floor)`` are turning, where ``floor`` is the turn rate of
   a ``min_angle_deg`` bend spread over ``10 D``. Turning runs closer than ``merge_D x D`` are merged
   into one elbow (a double fitting, or a bend broken up by noise).
3. The elbow angle is the angle between the chord directions of the straights on either side
   (``flank_D x D`` long, clipped by the neighbouring elbows and the ends of the run); the chainage
   is where the integrated turn ``int omega ds`` over the bend's core (turn rate above half its
   peak) reaches half of its total: the bend's midpoint, which a slow tail of curvature on an
   estimated path (heading corrections after the elbow) does not move. The bend plane's normal
   says left/right (horizontal) or up/down.
4. Confidence: ``Phi((angle - min_angle) / sigma_angle)`` with ``sigma_angle`` from the turn-rate
   noise integrated over the elbow's length.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.special import ndtr

from pipeodo.core.trajectory import Trajectory
from mapping.profile import chainage_at
from mapping.profile_types import Elbow

logger = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class ElbowParams:
    diameter_m: float = 0.3048  # nominal pipe diameter: the length scale of everything below
    step_m: float = 0.02
    smooth_D: float = 0.5  # tangent chord half-length, x D
    merge_D: float = 3.0  # turns closer than this are one elbow
    flank_D: float = 4.0  # straight used either side for the angle
    min_angle_deg: float = 5.0
    z: float = 6.0  # robust sigmas of the turn rate
    min_step_m: float = 0.1  # thinning of positions for the chainage (as the profile)


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def _attitude_midpoint(s, x_W, lo: int, a: int, b: int, hi: int, path_angle_rad: float) -> float | None:
    """Chainage where the forward axis has turned half way from its mean over [lo, a] to [b, hi];
    None when that turn differs from the path's by more than 10 degrees."""
    x_in, x_out = _unit(x_W[lo : a + 1].mean(axis=0)), _unit(x_W[b : hi + 1].mean(axis=0))
    total = float(np.arccos(np.clip(x_in @ x_out, -1.0, 1.0)))
    if not total > 0 or abs(total - path_angle_rad) > np.radians(10.0):
        return None
    ang = np.maximum.accumulate(np.arccos(np.clip(x_W[a : b + 1] @ x_in, -1.0, 1.0)))
    sa = s[a : b + 1]
    if ang[-1] < 0.5 * total:
        return None
    # the middle of where the turn passes half (a plateau there: the straight between two merged turns)
    tol = 0.02 * total
    return 0.5 * float(np.interp(0.5 * total - tol, ang, sa) + np.interp(0.5 * total + tol, ang, sa))


def path_on_chainage(traj: Trajectory, start_chainage_m: float = 0.0, step_m: float = 0.02, min_step_m: float = 0.1):
    """(s (n,), p_W (n, 3)) positions of ``traj`` on a uniform chainage grid."""
    s, (p,) = _on_chainage(traj, [traj.p_WB], start_chainage_m, step_m, min_step_m)
    return s, p


def _on_chainage(traj: Trajectory, columns, start_chainage_m: float, step_m: float, min_step_m: float):
    """(s (n,), [each (N, k) per-pose array of ``columns`` resampled on the uniform chainage grid s])."""
    s_pose = chainage_at(traj, traj.t_s, start_chainage_m, min_step_m)
    keep = np.concatenate([[True], np.diff(s_pose) > 1e-9])
    s_k = s_pose[keep]
    if s_k.size < 2:
        return s_k, [c[keep] for c in columns]
    s = np.arange(s_k[0], s_k[-1], step_m)
    return s, [np.stack([np.interp(s, s_k, c[keep][:, i]) for i in range(c.shape[1])], axis=1) for c in columns]


def detect_elbows(traj: Trajectory, start_chainage_m: float = 0.0, params: ElbowParams = ElbowParams()) -> list[Elbow]:
    """Elbows along a trajectory; chainage as in :func:`mapping.profile.chainage_at`.

    The bend's midpoint is taken from the body's forward axis (the trajectory's attitude) where
    it has one: an estimator's attitude follows the gyro, while its positions integrate the
    velocity and carry corrections (elbows-12in / gas-main: the position path's half-turn lagged
    the truth by 0.3 m with the IMU + CAN estimate, its attitude by 0.2 m)."""
    from pipeodo.core.lie import quat_wxyz_to_R

    forward = quat_wxyz_to_R(traj.quat_wxyz)[:, :, 0]
    s, (p, x) = _on_chainage(traj, [traj.p_WB, forward], start_chainage_m, params.step_m, params.min_step_m)
    return detect_elbows_on_path(s, p, params, _unit(x))


def detect_elbows_on_path(
    s: np.ndarray, p_W: np.ndarray, params: ElbowParams = ElbowParams(), forward_W: np.ndarray | None = None
) -> list[Elbow]:
    """Elbows of a path sampled on the uniform chainage grid ``s`` (n,) with positions (n, 3);
    ``forward_W`` (n, 3): the body's forward axis on the same grid, for the bend's midpoint."""
    s = np.asarray(s, dtype=np.float64)
    p_W = np.asarray(p_W, dtype=np.float64)
    D = params.diameter_m
    ds = float(s[1] - s[0]) if s.size > 1 else params.step_m
    h = max(1, int(round(params.smooth_D * D / ds)))
    n = s.size
    if n < 4 * h + 4:
        return []
    t = np.full((n, 3), np.nan)
    t[h:-h] = _unit(p_W[2 * h :] - p_W[: -2 * h])
    omega = np.full(n, np.nan)
    dot = np.clip(np.sum(t[h : n - h - 2] * t[h + 2 : n - h], axis=1), -1.0, 1.0)
    omega[h + 1 : n - h - 1] = np.arccos(dot) / (2.0 * ds)
    ok = np.isfinite(omega)
    med = float(np.median(omega[ok]))
    sig = float(1.4826 * np.median(np.abs(omega[ok] - med)))
    floor = np.radians(params.min_angle_deg) / (10.0 * D)
    thr = max(med + params.z * sig, floor)
    turning = ok & (omega > thr)
    if not turning.any():
        return []
    # runs of turning cells, widened by the tangent baseline, merged when close
    edges = np.diff(np.concatenate([[0], turning.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    merge = max(1, int(round(params.merge_D * D / ds)))
    runs: list[list[int]] = []
    for a, b in zip(starts, ends):
        if runs and a - runs[-1][1] <= merge:
            runs[-1][1] = int(b)
        else:
            runs.append([int(a), int(b)])
    runs = [[max(0, a - h), min(n - 1, b + h)] for a, b in runs]
    flank = max(2, int(round(params.flank_D * D / ds)))
    out: list[Elbow] = []
    om = np.clip(np.nan_to_num(omega) - med, 0.0, None)  # turn above the noise level
    for k, (a, b) in enumerate(runs):
        lo = max(0, a - flank, (runs[k - 1][1] if k > 0 else 0))
        hi = min(n - 1, b + flank, (runs[k + 1][0] if k + 1 < len(runs) else n - 1))
        if a - lo < max(2, flank // 2) or hi - b < max(2, flank // 2):
            continue  # under half the flank of straight to measure against (a turn at an end of the run)
        t_in = _unit(p_W[a] - p_W[lo])
        t_out = _unit(p_W[hi] - p_W[b])
        angle = float(np.degrees(np.arccos(np.clip(t_in @ t_out, -1.0, 1.0))))
        if angle < params.min_angle_deg:
            continue
        # midpoint of the bend's core (turn rate above half its peak): a slow tail of curvature that
        # an estimated path carries after an elbow (heading corrections) must not pull it along
        w = om[a : b + 1]
        w = np.where(w >= 0.5 * w.max(), w, 0.0) if w.max() > 0 else w
        cum = np.cumsum(w) * ds + 1e-12 * np.arange(w.size)  # at each cell's end, strictly increasing
        x_end = s[a : b + 1] + 0.5 * ds
        tol = 0.02 * cum[-1]  # the middle of where it passes half (a plateau: the straight between merged turns)
        s_mid = 0.5 * float(np.interp(0.5 * cum[-1] - tol, cum, x_end) + np.interp(0.5 * cum[-1] + tol, cum, x_end))
        if forward_W is not None:  # unless the body's axis does not follow the path here (reversing, a glitch)
            s_att = _attitude_midpoint(s, forward_W, lo, a, b, hi, np.radians(angle))
            s_mid = s_att if s_att is not None else s_mid
        nrm = np.cross(t_in, t_out)
        nrm = nrm / np.linalg.norm(nrm) if np.linalg.norm(nrm) > 0 else np.array([0.0, 0.0, 1.0])
        if abs(nrm[2]) > 0.7:
            turn = "left" if nrm[2] > 0 else "right"
        else:
            turn = "up" if t_out[2] > t_in[2] else "down"
        sig_ang = max(np.degrees(sig * ds * np.sqrt(b - a + 1)), 0.1)
        out.append(
            Elbow(
                chainage_m=s_mid,
                angle_deg=angle,
                confidence=float(ndtr((angle - params.min_angle_deg) / sig_ang)),
                start_m=float(s[a]),
                end_m=float(s[b]),
                plane_normal_W=tuple(float(x) for x in nrm),
                turn=turn,
            )
        )
    logger.info("elbows: %d found (%s)", len(out), ", ".join(f"{e.angle_deg:.1f}deg@{e.chainage_m:.2f}m" for e in out))
    return out
