"""Dead-reckoning bridges over bends for the ring map's trajectory.

Along a straight the filter cannot tell a pitch error from an accelerometer bias, so its vertical
position drifts (IMU + CAN on the gas main: sigma 0.65 m after the 117-m straight). A bend turns
the body, the two separate, and the filter corrects the whole straight's drift within a second or
two: on the gas main's 45-deg elbow 0.3 m, in encoder + NHC updates of 10-14 mm each. The
correction is right, but it is a step in time, and the rings registered while it happens draw the
bend with the step in it (10 mm per point over the elbow's two pipe sections).

A bridge replaces the trajectory's positions over each bend span [t_a, t_b] by dead reckoning
from the pose at t_a: the filter's attitude (good: the gyro) times the encoder's distance
increments,

    p(t) = p(t_a) + sum over samples of R(t) e_x dd(t),

and moves everything after t_b by the difference J = p(t_b) - p_bridge(t_b), so the map's
trajectory stays continuous (its frame after the bend is the filter's minus J, which the
corrected straights before and after do not notice: a rigid offset). The encoder's scale error
(about 1 %) bends the bridge by millimetres over a 2-m span. Measured on the gas main's elbow:
the two sections 10.2 / 4.2 mm -> 0.54 / 0.31 mm per point (docs/profile.md).

Pure numpy on a :class:`pipeodo.core.trajectory.Trajectory`; the caller gives the spans and the
encoder's distance as a time series.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from pipeodo.core.errors import PipeodoError
from pipeodo.core.lie import quat_wxyz_to_R


class BendBridgeError(PipeodoError):
    """Bridge input is unusable (shapes, non-finite or unordered distance samples)."""


@dataclass(frozen=True, slots=True)
class Bridge:
    """One bridged span: its times (the trajectory's time base, s), the jump J taken out (W,
    metres), the encoder distance over it."""

    t0_s: float
    t1_s: float
    jump_W: tuple[float, float, float]
    distance_m: float


def bridge_bends(traj, spans_t_s, distance_t_s, distance_m, max_gap_s: float = 0.5) -> tuple[object, list[Bridge]]:
    """(trajectory with every span bridged, the bridges made).

    spans_t_s: (t_a, t_b) pairs in the trajectory's time base (seconds), any order, may overlap
    (merged). distance_t_s, distance_m: the encoder's signed distance along the body x axis at
    increasing times. A span the distance series does not cover, or with a gap in it longer than
    ``max_gap_s``, is left as it is."""
    t = np.asarray(traj.t_s, dtype=np.float64)
    dt_s = np.asarray(distance_t_s, dtype=np.float64).reshape(-1)
    d = np.asarray(distance_m, dtype=np.float64).reshape(-1)
    if dt_s.shape != d.shape:
        raise BendBridgeError(f"bridge_bends: distance times {dt_s.shape} and values {d.shape} differ in length")
    if dt_s.size and (not np.isfinite(dt_s).all() or not np.isfinite(d).all() or np.any(np.diff(dt_s) <= 0)):
        raise BendBridgeError("bridge_bends: the encoder distance needs finite values at strictly increasing times")
    spans = sorted((float(min(a, b)), float(max(a, b))) for a, b in spans_t_s)
    merged: list[list[float]] = []
    for a, b in spans:
        if merged and a <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], b)
        else:
            merged.append([a, b])
    p = np.array(traj.p_WB, dtype=np.float64, copy=True)
    bridges: list[Bridge] = []
    if dt_s.size < 2 or t.size < 2:
        return traj, bridges
    R = None
    for a, b in merged:  # in time order; each bridge moves every later sample at once
        ia, ib = int(np.searchsorted(t, a)), int(np.searchsorted(t, b, side="right")) - 1
        if ib <= ia or t[ia] < dt_s[0] or t[ib] > dt_s[-1]:
            continue
        inside = (dt_s >= t[ia]) & (dt_s <= t[ib])
        edges = np.concatenate([[t[ia]], dt_s[inside], [t[ib]]])
        if np.diff(edges).max() > max_gap_s:
            continue
        if R is None:
            R = quat_wxyz_to_R(traj.quat_wxyz)
        dd = np.diff(np.interp(t[ia : ib + 1], dt_s, d))
        x_mid = 0.5 * (R[ia:ib, :, 0] + R[ia + 1 : ib + 1, :, 0])  # forward axis over each step
        dr = p[ia] + np.vstack([np.zeros(3), np.cumsum(x_mid * dd[:, None], axis=0)])
        jump = p[ib] - dr[-1]
        p[ia : ib + 1] = dr
        p[ib + 1 :] -= jump
        bridges.append(Bridge(float(t[ia]), float(t[ib]), tuple(float(v) for v in jump), float(np.sum(np.abs(dd)))))
    return (replace(traj, p_WB=p) if bridges else traj), bridges
