"""Synthetic pipe runs made from geometry for the profile, defect, elbow and ring-map tests.

A centreline of straight - circular arc (elbow) - straight in a horizontal plane; the wall
radius at chainage s and clock angle phi (from the crown, clockwise looking downstream) is
``r(s, phi) = (D(s) / 2) (1 + e cos 2 (phi - phi_ov)) - bump(s, phi)`` with a diameter step over
one dislocated pipe section whose axis is also shifted laterally. The crawler body follows the
centreline; each ring is the exact cross-section of the wall a fixed distance ahead of the body,
handed on in B with the pipe-axis direction. Everything is truth from geometry.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mapping.profile_types import RingObservation
from pipeodo.core import lie
from pipeodo.core.trajectory import Trajectory


@dataclass
class PipeSpec:
    diameter_m: float = 0.3048
    ovality_pct: float = 2.0  # (Dmax - Dmin) / D * 100
    ovality_angle_deg: float = 30.0
    step_at_m: float | None = 102.41
    step_length_m: float = 3.6576
    step_m: float = 0.018
    offset_m: float = 0.004
    offset_angle_deg: float = 90.0  # clock position of the lateral shift of the dislocated section
    bump_at_m: float | None = 102.47 + 3.0
    bump_height_m: float = 0.019
    bump_angle_deg: float = 300.0
    bump_width_deg: float = 50.0
    bump_length_m: float = 0.08
    elbow_at_m: float | None = 117.04
    elbow_angle_deg: float = 45.0
    elbow_radius_D: float = 1.5
    elbow_left: bool = True
    heading_deg: float = 20.0
    start_m: float = 95.0
    end_m: float = 125.0
    speed_m_s: float = 0.2
    ring_hz: float = 15.0
    pose_hz: float = 50.0
    stop_at_m: float | None = 100.0
    stop_s: float = 3.0
    ring_ahead_m: float = 0.15
    points_per_ring: int = 360
    radial_noise_m: float = 3e-4
    centre_noise_m: float = 1e-3
    pose_noise_m: float = 0.0
    seed: int = 0
    extra: dict = field(default_factory=dict)


class Centreline:
    """Straight - arc - straight in the horizontal plane, parametrised by chainage s."""

    def __init__(self, spec: PipeSpec):
        self.spec = spec
        h = np.radians(spec.heading_deg)
        self.t0 = np.array([np.cos(h), np.sin(h), 0.0])
        self.rb = spec.elbow_radius_D * spec.diameter_m
        if spec.elbow_at_m is None:
            self.a0 = self.a1 = np.inf
            self.th = 0.0
        else:
            self.th = np.radians(spec.elbow_angle_deg)
            half = 0.5 * self.th * self.rb
            self.a0, self.a1 = spec.elbow_at_m - half, spec.elbow_at_m + half
        self.sign = 1.0 if spec.elbow_left else -1.0

    def _rot(self, ang):
        ang = self.sign * np.asarray(ang)
        c, s = np.cos(ang), np.sin(ang)
        x, y = self.t0[0], self.t0[1]
        return np.stack([c * x - s * y, s * x + c * y, np.zeros_like(c)], axis=-1)

    def frame(self, s):
        """(p (N,3), tangent (N,3), up (N,3), right (N,3)) at chainage s (origin at s = 0)."""
        s = np.atleast_1d(np.asarray(s, dtype=float))
        p = np.empty((s.size, 3))
        before = s <= self.a0
        p[before] = s[before, None] * self.t0
        ang = np.clip((s - self.a0) / self.rb, 0.0, self.th) if np.isfinite(self.a0) else np.zeros_like(s)
        tang = self._rot(ang)
        if np.isfinite(self.a0):
            pa = self.a0 * self.t0
            lft = np.stack([-tang[:, 1], tang[:, 0], np.zeros(s.size)], axis=1)
            lft0 = np.array([-self.t0[1], self.t0[0], 0.0])
            centre = pa + self.sign * self.rb * lft0
            parc = centre - self.sign * self.rb * lft
            inarc = (s > self.a0) & (s <= self.a1)
            p[inarc] = parc[inarc]
            after = s > self.a1
            p[after] = parc[after] + (s[after] - self.a1)[:, None] * tang[after]
        up = np.tile([0.0, 0.0, 1.0], (s.size, 1))
        right = np.cross(tang, up)
        return p, tang, up, right


def wall_radius(spec: PipeSpec, s, phi):
    s = np.asarray(s, dtype=float)
    phi = np.asarray(phi, dtype=float)
    D = np.full(np.broadcast(s, phi).shape, spec.diameter_m)
    if spec.step_at_m is not None:
        inside = (s >= spec.step_at_m) & (s < spec.step_at_m + spec.step_length_m)
        D = D + np.where(inside, spec.step_m, 0.0)
    e = spec.ovality_pct / 200.0
    r = 0.5 * D * (1.0 + e * np.cos(2.0 * (phi - np.radians(spec.ovality_angle_deg))))
    if spec.bump_at_m is not None:
        ds = (s - spec.bump_at_m) / (0.5 * spec.bump_length_m)
        dphi = np.angle(np.exp(1j * (phi - np.radians(spec.bump_angle_deg)))) / np.radians(0.5 * spec.bump_width_deg)
        shape = np.where(
            (np.abs(ds) < 1) & (np.abs(dphi) < 1), 0.25 * (1 + np.cos(np.pi * ds)) * (1 + np.cos(np.pi * dphi)), 0.0
        )
        r = r - spec.bump_height_m * shape
    return r


def axis_shift(spec: PipeSpec, s, up, right):
    s = np.atleast_1d(s)
    out = np.zeros((s.size, 3))
    if spec.step_at_m is not None and spec.offset_m:
        inside = (s >= spec.step_at_m) & (s < spec.step_at_m + spec.step_length_m)
        a = np.radians(spec.offset_angle_deg)
        d = np.cos(a) * up + np.sin(a) * right
        out[inside] = spec.offset_m * d[inside]
    return out


def body_chainage(spec: PipeSpec, t):
    """Chainage of the body at times t: constant speed with one stop."""
    s = spec.start_m + spec.speed_m_s * t
    if spec.stop_at_m is not None:
        t_stop = (spec.stop_at_m - spec.start_m) / spec.speed_m_s
        s = np.where(
            t < t_stop,
            s,
            np.where(t < t_stop + spec.stop_s, spec.stop_at_m, spec.start_m + spec.speed_m_s * (t - spec.stop_s)),
        )
    return s


@dataclass
class PipeRun:
    spec: PipeSpec
    traj: Trajectory
    rings: list
    ring_chainage_m: np.ndarray  # true chainage of each ring's cross-section
    centreline: Centreline


def make_pipe_run(spec: PipeSpec | None = None, **kw) -> PipeRun:
    spec = spec or PipeSpec(**kw)
    rng = np.random.default_rng(spec.seed)
    cl = Centreline(spec)
    duration = (spec.end_m - spec.start_m - spec.ring_ahead_m - 0.05) / spec.speed_m_s + (
        spec.stop_s if spec.stop_at_m else 0.0
    )
    t_pose = np.arange(0.0, duration, 1.0 / spec.pose_hz)
    s_body = body_chainage(spec, t_pose)
    p, tang, up, right = cl.frame(s_body)
    left = -right
    R_WB = np.stack([tang, left, up], axis=-1)
    p_WB = p + spec.pose_noise_m * rng.standard_normal(p.shape)
    traj = Trajectory(t_pose + 1.0, p_WB, lie.R_to_quat_wxyz(R_WB), name="synthetic")
    t_ring = np.arange(0.0, duration - 0.1, 1.0 / spec.ring_hz)
    s_b = body_chainage(spec, t_ring)
    pb, tb, ub, rb_ = cl.frame(s_b)
    Rb = np.stack([tb, -rb_, ub], axis=-1)
    s_r = s_b + spec.ring_ahead_m  # the ring cuts the pipe ahead of the body (straight: exact)
    pr, tr, ur, rr = cl.frame(s_r)
    shift = axis_shift(spec, s_r, ur, rr)
    rings = []
    phi = np.linspace(0.0, 2.0 * np.pi, spec.points_per_ring, endpoint=False)
    for k in range(t_ring.size):
        rad = wall_radius(spec, s_r[k], phi) + spec.radial_noise_m * rng.standard_normal(phi.size)
        c_W = pr[k] + shift[k]
        pts_W = c_W + rad[:, None] * (np.cos(phi)[:, None] * ur[k] + np.sin(phi)[:, None] * rr[k])
        R = Rb[k]
        pts_B = (pts_W - pb[k]) @ R
        c_B = R.T @ (c_W - pb[k]) + spec.centre_noise_m * rng.standard_normal(3) * np.array([0, 1, 1])
        rings.append(
            RingObservation(
                t_ns=int(round((t_ring[k] + 1.0) * 1e9)),
                points_B=pts_B,
                centre_B=c_B,
                diameter_m=2.0 * float(np.median(rad)),
                quality=0.95,
                axis_B=R.T @ tr[k],
            )
        )
    return PipeRun(spec, traj, rings, s_r, cl)


# ------------------------------------------------------------------ tests of the generator itself
def test_centreline_is_unit_speed_and_turns_by_the_elbow_angle():
    spec = PipeSpec()
    cl = Centreline(spec)
    s = np.linspace(100.0, 130.0, 30001)
    p, t, _, _ = cl.frame(s)
    speed = np.linalg.norm(np.diff(p, axis=0), axis=1) / np.diff(s)
    assert np.allclose(speed, 1.0, atol=1e-6)
    ang = np.degrees(np.arccos(np.clip(t[0] @ t[-1], -1, 1)))
    assert abs(ang - 45.0) < 1e-9
    # the tangent is the derivative of the position
    d = np.diff(p, axis=0) / np.diff(s)[:, None]
    assert np.abs(d - 0.5 * (t[1:] + t[:-1])).max() < 5e-4  # chord vs tangent at the curvature jumps


def test_wall_radius_truth():
    spec = PipeSpec(bump_at_m=None, step_at_m=None)
    phi = np.linspace(0, 2 * np.pi, 3600, endpoint=False)
    r = wall_radius(spec, 50.0, phi)
    D = r + np.roll(r, -1800)
    assert abs((D.max() - D.min()) / spec.diameter_m * 100 - 2.0) < 1e-6
