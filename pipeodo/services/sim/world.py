"""The true pipe: centreline, pipe frame, wall radius with defects, water, texture, fog.

Conventions (docs/scenarios.md):

* World W = local ENU (x east, y north, z up), origin at the entry centreline point.
* Chainage s = centreline arc length from the entry; an elbow's chainage is that of its
  midpoint.
* Pipe frame R_WP(s): column 0 the tangent, rotation-minimising along the network; at the
  entry column 2 is the upward direction perpendicular to the tangent and column 1 = col2 x col0
  (left). The pipe angle phi of a point is measured about the tangent from column 1 toward
  column 2 (so at the entry phi = +90 deg is the crown and -90 deg the invert).
* Wall radius r(s, phi) = nominal(s) * (1 + a cos 2(phi - theta)) with dislocations
  (diameter step + axis offset), minus bumps and dents, plus crack grooves.

The numerics live in :mod:`pipeodo.services.sim.pipe_geometry` and :mod:`pipeodo.services.sim.raycast`
(numba); textures in :mod:`pipeodo.services.sim.texture`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from pipeodo.core.errors import ConfigError
from pipeodo.services.sim import pipe_geometry as pg
from pipeodo.services.sim.raycast import cast_rays
from pipeodo.services.sim.scenario import Environment, Scenario

log = logging.getLogger(__name__)

SURFACE_MISS, SURFACE_WALL, SURFACE_WATER = 0, 1, 2


@dataclass(frozen=True)
class Georef:
    """W is ENU at (latitude_deg, longitude_deg, altitude_m) = entry centreline point."""

    latitude_deg: float
    longitude_deg: float
    altitude_m: float
    azimuth_deg: float
    marker_chainage_m: float | None


@dataclass(frozen=True)
class RayHits:
    """Ray-cast result per ray: range along the unit direction (inf on a miss), the hit's
    chainage and pipe angle (nan on a miss), surface (0 miss, 1 wall, 2 water) and the cosine
    of the incidence angle (between the reversed ray and the surface normal)."""

    range_m: np.ndarray
    s: np.ndarray
    phi: np.ndarray
    surface: np.ndarray
    cos_incidence: np.ndarray


def _initial_frame(azimuth_deg: float, slope_deg: float) -> np.ndarray:
    az, sl = math.radians(azimuth_deg), math.radians(slope_deg)
    t = np.array([math.sin(az) * math.cos(sl), math.cos(az) * math.cos(sl), math.sin(sl)])
    up = np.array([0.0, 0.0, 1.0])
    z = up - (t @ up) * t
    z /= np.linalg.norm(z)
    y = np.cross(z, t)
    return np.stack([t, y, z], axis=1)


class PipeWorld:
    """The simulated pipe network (see the module docstring for frames and angles)."""

    def __init__(self, env: Environment, seed: int = 0):
        self.env = env
        self.seed = int(seed)
        self._build_segments()
        self._build_defects()
        self._build_zones()
        g = env.georef
        self.georef = Georef(g.latitude_deg, g.longitude_deg, g.altitude_m, g.azimuth_deg, g.marker_chainage_m)
        self._texture = None

    @classmethod
    def from_environment(cls, env: Environment, seed: int = 0) -> "PipeWorld":
        return cls(env, seed)

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> "PipeWorld":
        return cls(scenario.environment, scenario.seed)

    # ------------------------------------------------------------------ construction
    def _build_segments(self) -> None:
        env = self.env
        rows = []
        s0 = 0.0
        d = env.diameter_m
        p0 = np.zeros(3)
        R0 = _initial_frame(env.georef.azimuth_deg, env.slope_deg)
        fr = np.empty(12)
        self.elbows: list[dict] = []
        for i, sg in enumerate(env.segments):
            row = np.zeros(pg.SEG_W)
            row[6:9] = p0
            row[9:18] = R0.reshape(-1)
            if sg.kind == "elbow":
                rb = sg.bend_radius_D * d
                if rb <= 0.5 * d * 1.05:
                    raise ConfigError(f"environment.segments.{i}: bend radius {rb:.3f} m must exceed the pipe radius")
                th = math.radians(sg.angle_deg)
                length = th * rb
                pl = math.radians(sg.plane_deg)
                nP = np.array([0.0, math.cos(pl), math.sin(pl)])
                bP = np.array([0.0, -math.sin(pl), math.cos(pl)])
                row[2] = 1.0
                row[3] = rb
                row[18:21] = nP
                row[21:24] = bP
                row[24:27] = p0 + R0 @ (rb * nP)
                row[27:30] = R0 @ nP
                row[30:33] = R0 @ bP
                d_out = d
                self.elbows.append(
                    {"index": i, "chainage_m": s0 + 0.5 * length, "angle_deg": sg.angle_deg, "plane_deg": sg.plane_deg,
                     "bend_radius_m": rb, "start_m": s0, "end_m": s0 + length}
                )
            else:
                length = float(sg.length_m)
                d_out = sg.diameter_m if sg.kind == "reducer" else d
            row[0] = s0
            row[1] = length
            row[4] = d
            row[5] = d_out
            rows.append(row)
            seg = np.array(rows)
            pg.frame_at(seg, len(rows) - 1, s0 + length, fr)
            p0 = fr[0:3].copy()
            R0 = fr[3:12].reshape(3, 3).copy()
            s0 += length
            d = d_out
        self.seg = np.ascontiguousarray(np.array(rows))
        self.length_m = float(s0)
        ov = env.ovality
        self.ov = np.array(
            [
                ov.percent / 200.0,
                math.radians(ov.orientation_deg),
                ov.start_m,
                ov.end_m if ov.end_m is not None else 1e9,
            ]
        )
        w = env.water
        self.wat = np.array([[iv.start_m, iv.end_m, iv.depth_m] for iv in w.intervals], dtype=np.float64).reshape(-1, 3)
        self.wramp = float(w.ramp_m)

    def _build_defects(self) -> None:
        rows = []
        zones = []  # (lo, hi, cap, drin)
        for i, df in enumerate(self.env.defects):
            r = 0.5 * self._nominal_diameter(df.at_m)
            row = np.zeros(pg.DEF_W)
            if df.kind == "dislocation":
                if df.offset_m >= r:
                    raise ConfigError(f"environment.defects.{i}: offset_m {df.offset_m} must be below the pipe radius")
                row[:7] = [
                    0,
                    df.at_m,
                    df.length_m,
                    0.5 * df.diameter_step_m,
                    df.offset_m,
                    math.radians(df.offset_angle_deg),
                    df.edge_m,
                ]
                drin = max(0.0, -0.5 * df.diameter_step_m) + df.offset_m + 5e-4
                for c in (df.at_m, df.at_m + df.length_m):
                    zones.append((c - df.edge_m, c + df.edge_m, df.edge_m / 4.0, drin))
            elif df.kind in ("bump", "dent"):
                h = df.height_m if df.kind == "bump" else df.depth_m
                if h >= 0.8 * r:
                    raise ConfigError(f"environment.defects.{i}: {df.kind} of {h} m closes the pipe (radius {r:.3f} m)")
                hw = math.radians(df.angular_width_deg) / 2.0
                row[:6] = [1, df.at_m, df.length_m / 2.0, h, math.radians(df.angle_deg), hw]
                cap = 0.25 * min(df.length_m, r * 2.0 * hw)
                zones.append((df.at_m - df.length_m / 2.0, df.at_m + df.length_m / 2.0, cap, h + 5e-4))
            elif df.kind == "crack":
                hw = df.width_m / 2.0
                drin = df.lip_height_m + 5e-4
                if df.orientation == "circumferential":
                    row[:7] = [2, df.at_m, hw, df.depth_m, df.lip_height_m, math.radians(df.angle_deg),
                               math.radians(df.angular_extent_deg) / 2.0]
                    zones.append((df.at_m - 3 * hw, df.at_m + 3 * hw, hw / 2.0, drin))
                else:
                    row[:8] = [3, df.at_m, df.length_m, df.depth_m, df.lip_height_m, math.radians(df.angle_deg), hw, r]
                    zones.append((df.at_m, df.at_m + df.length_m, hw / 2.0, drin))
            rows.append(row)
        self.dfx = np.ascontiguousarray(np.array(rows, dtype=np.float64).reshape(-1, pg.DEF_W))
        self._defect_zones = zones

    def _build_zones(self) -> None:
        b = {0.0, self.length_m}
        b.update(float(x) for x in self.seg[:, 0])
        for lo, hi, _, _ in self._defect_zones:
            b.update((lo, hi))
        # where the ovality window and the water intervals switch on and off (prismatic zones below)
        if self.ov[0] != 0.0:
            b.update((self.ov[2] - 0.05, self.ov[2] + 0.05, self.ov[3] - 0.05, self.ov[3] + 0.05))
        for w0, w1, _ in self.wat:
            b.update((w0 - self.wramp, w1 + self.wramp))
        zs = np.array(sorted(x for x in b if 0.0 <= x <= self.length_m))
        cap = np.full(len(zs) - 1, 1e9)
        drin = np.zeros(len(zs) - 1)
        mid = 0.5 * (zs[:-1] + zs[1:])
        for lo, hi, c, dr in self._defect_zones:
            m = (mid > lo) & (mid < hi)
            cap[m] = np.minimum(cap[m], c)
            drin[m] = np.maximum(drin[m], dr)
        self.zone_s, self.zone_cap, self.zone_drin = zs, cap, drin
        # "prismatic" zones: the wall there is exactly r0 (1 + A cos 2(phi - theta)) with constant
        # r0 and A (no defect, water or reducer reaches into the zone and the ovality window is
        # either fully on or off), so the ray caster may solve a straight's hit in the
        # cross-section (closed form / 2-D Newton), sphere-trace bends (the wall is at least
        # r0 (1 - |A|) from the centreline) and take the normal analytically.
        # zone_prism[z] = (start, end of the run of such zones with equal r0 and A around z, A),
        # nan where the zone is not prismatic.
        reach = [(lo, hi) for lo, hi, _, _ in self._defect_zones]
        for df in self.env.defects:  # whole influence intervals (zones hold only the edges)
            if df.kind == "dislocation":
                reach.append((df.at_m - df.edge_m, df.at_m + df.length_m + df.edge_m))
            elif df.kind in ("bump", "dent"):
                reach.append((df.at_m - df.length_m / 2.0, df.at_m + df.length_m / 2.0))
            elif df.kind == "crack" and df.orientation == "circumferential":
                reach.append((df.at_m - 1.5 * df.width_m, df.at_m + 1.5 * df.width_m))
            elif df.kind == "crack":
                reach.append((df.at_m, df.at_m + df.length_m))
        for w0, w1, _ in self.wat:
            reach.append((w0 - self.wramp, w1 + self.wramp))
        for row in self.seg:
            if row[4] != row[5]:
                reach.append((row[0], row[0] + row[1]))
        lo_z, hi_z = zs[:-1], zs[1:]
        prism = np.ones(len(zs) - 1, dtype=bool)
        for lo, hi in reach:
            prism &= ~((lo_z < hi) & (hi_z > lo))
        A = np.zeros(len(zs) - 1)
        if self.ov[0] != 0.0:  # the window is exactly 1 beyond 0.025 m inside its ends, 0 beyond 0.025 m outside
            inside = (lo_z >= self.ov[2] + 0.05) & (hi_z <= self.ov[3] - 0.05)
            outside = (hi_z <= self.ov[2] - 0.05) | (lo_z >= self.ov[3] + 0.05)
            prism &= inside | outside
            A[inside] = self.ov[0]
        kz = np.clip(np.searchsorted(self.seg[:, 0], mid, side="right") - 1, 0, len(self.seg) - 1)
        dz = self.seg[kz, 4]
        zp = np.full((len(zs) - 1, 3), np.nan)
        i = 0
        while i < len(prism):
            if not prism[i]:
                i += 1
                continue
            j = i
            while j + 1 < len(prism) and prism[j + 1] and dz[j + 1] == dz[i] and A[j + 1] == A[i]:
                j += 1
            zp[i: j + 1] = (zs[i], zs[j + 1], A[i])
            i = j + 1
        self.zone_prism = np.ascontiguousarray(zp)
        # a displacement dq moves the nearest centreline chainage by at most |dq| rb / (rb - r)
        arcs = self.seg[self.seg[:, 2] != 0.0]
        self.sphere_kappa = float(np.min((arcs[:, 3] - 0.5 * arcs[:, 4]) / arcs[:, 3])) if len(arcs) else 1.0

    def _nominal_diameter(self, s: float) -> float:
        k = int(pg.seg_index(self.seg, float(s)))
        return 2.0 * pg.nominal_radius(self.seg, k, float(s))

    # ------------------------------------------------------------------ geometry
    def centreline(self, s) -> tuple[np.ndarray, np.ndarray]:
        """(N,) chainage -> ((N, 3) p_W, (N, 3, 3) R_WP); column 0 of R_WP is the tangent."""
        S = np.ascontiguousarray(np.atleast_1d(np.asarray(s, dtype=np.float64)).ravel())
        p = np.empty((S.size, 3))
        R = np.empty((S.size, 3, 3))
        pg.centreline_kernel(S, self.seg, p, R)
        shape = np.shape(s)
        return p.reshape(shape + (3,)), R.reshape(shape + (3, 3))

    def curvature(self, s) -> np.ndarray:
        """Centreline curvature 1/m at chainage s (0 on straights and reducers)."""
        S = np.asarray(s, dtype=np.float64)
        k = np.searchsorted(self.seg[:, 0], S, side="right") - 1
        k = np.clip(k, 0, len(self.seg) - 1)
        rb = self.seg[k, 3]
        return np.where(self.seg[k, 2] != 0.0, 1.0 / np.where(rb > 0, rb, 1.0), 0.0)

    def nominal_diameter(self, s) -> np.ndarray:
        """Design diameter at chainage s (reducers interpolate; defects and ovality excluded)."""
        S = np.atleast_1d(np.asarray(s, dtype=np.float64))
        out = np.array([self._nominal_diameter(x) for x in S.ravel()]).reshape(S.shape)
        return out if np.ndim(s) else float(out[0])

    def radius(self, s, phi) -> np.ndarray:
        """True wall radius at chainage s and pipe angle phi (broadcast), defects included."""
        S, PHI = np.broadcast_arrays(np.asarray(s, dtype=np.float64), np.asarray(phi, dtype=np.float64))
        out = np.empty(S.size)
        pg.radius_kernel(
            np.ascontiguousarray(S.ravel()), np.ascontiguousarray(PHI.ravel()), self.seg, self.ov, self.dfx, out
        )
        return out.reshape(S.shape) if S.ndim else float(out[0])

    def wall_point(self, s, phi) -> np.ndarray:
        """(..., 3) world position of the true wall at (s, phi)."""
        S, PHI = np.broadcast_arrays(np.asarray(s, dtype=np.float64), np.asarray(phi, dtype=np.float64))
        c, R = self.centreline(S)
        r = np.asarray(self.radius(S, PHI))
        return c + r[..., None] * (np.cos(PHI)[..., None] * R[..., :, 1] + np.sin(PHI)[..., None] * R[..., :, 2])

    def pipe_coords(self, p_W) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(..., 3) world points -> (s, rho, phi): nearest centreline chainage, distance from
        the centreline, pipe angle (rad, about the tangent from column 1 of R_WP)."""
        P = np.asarray(p_W, dtype=np.float64)
        flat = np.ascontiguousarray(P.reshape(-1, 3))
        out = np.empty((flat.shape[0], 3))
        pg.pipe_coords_kernel(flat, self.seg, out)
        out = out.reshape(P.shape[:-1] + (3,))
        return out[..., 0], out[..., 1], out[..., 2]

    def invert_angle(self, s) -> np.ndarray:
        """Pipe angle phi of the lowest wall point (gravity projected into the cross-section),
        unwrapped along increasing s; at the entry it is -pi/2."""
        S = np.asarray(s, dtype=np.float64)
        _, R = self.centreline(S)
        g_P = -R[..., 2, :]  # R^T @ (0, 0, -1)
        phi = np.arctan2(g_P[..., 2], g_P[..., 1])
        return phi

    def water_depth(self, s) -> np.ndarray:
        """Standing-water depth above the invert at chainage s (0 where dry)."""
        S = np.atleast_1d(np.asarray(s, dtype=np.float64))
        out = np.empty(S.size)
        pg.water_kernel(np.ascontiguousarray(S.ravel()), self.wat, self.wramp, out)
        return out.reshape(S.shape) if np.ndim(s) else float(out[0])

    # ------------------------------------------------------------------ rays
    def raycast(self, o_W, d_W, t_max: float = 30.0) -> RayHits:
        """First hit of each ray o + t d (d normalised here) with the wall or the water surface.

        o_W: (3,) or (N, 3); d_W: (N, 3). Rays leaving the network through an open end,
        or longer than t_max, miss (surface 0, range inf).
        """
        D = np.asarray(d_W, dtype=np.float64).reshape(-1, 3)
        D = np.ascontiguousarray(D / np.linalg.norm(D, axis=1, keepdims=True))
        O = np.ascontiguousarray(np.broadcast_to(np.asarray(o_W, dtype=np.float64).reshape(-1, 3), D.shape))
        n = D.shape[0]
        t = np.empty(n)
        s = np.empty(n)
        phi = np.empty(n)
        surf = np.empty(n, dtype=np.int8)
        cos = np.empty(n)
        self._last_iter = it = np.zeros(n, dtype=np.int32)
        cast_rays(O, D, self.seg, self.ov, self.dfx, self.wat, self.wramp, self.zone_s, self.zone_cap,
                     self.zone_drin, self.zone_prism, self.sphere_kappa, self.length_m, float(t_max),
                     t, s, phi, surf, cos, it)
        return RayHits(t, s, phi, surf, cos)

    # ------------------------------------------------------------------ appearance
    @property
    def texture(self):
        if self._texture is None:
            from pipeodo.services.sim.texture import WallTexture

            self._texture = WallTexture(self.env, self.seed)
            self._texture.bind_defects(self.dfx)
        return self._texture

    def albedo(self, s, phi) -> np.ndarray:
        """(..., 3) BGR reflectance in [0, 1] of the wall at (s, phi)."""
        return self.texture.albedo(s, phi)

    def fog(self, t_s: float, s_m: float | None = None) -> tuple[float, float]:
        """(contrast_loss in [0, 1], blur sigma in px) at time t_s (and camera chainage s_m)."""
        loss, blur = 0.0, 0.0
        for f in self.env.fog:
            if f.t_start_s is not None:
                w = _ramp_window(t_s, f.t_start_s, f.t_end_s, f.ramp_s)
            elif s_m is not None:
                w = _ramp_window(s_m, f.start_m, f.end_m, f.ramp_m)
            else:
                w = 0.0
            loss = max(loss, w * f.contrast_loss)
            blur = max(blur, w * f.blur_px)
        return loss, blur

    def ambient(self, s) -> np.ndarray:
        """Daylight entering the open ends, as a fraction of full scale on a white wall."""
        lit = self.env.lighting
        S = np.asarray(s, dtype=np.float64)
        d0 = np.maximum(S, 0.0)
        d1 = np.maximum(self.length_m - S, 0.0)
        return lit.ambient_at_ends * (np.exp(-d0 / lit.ambient_decay_m) + np.exp(-d1 / lit.ambient_decay_m))


def _ramp_window(x: float, lo: float, hi: float, ramp: float) -> float:
    if ramp <= 0:
        return 1.0 if lo <= x <= hi else 0.0
    a = min(max((x - lo) / ramp, 0.0), 1.0)
    b = min(max((hi - x) / ramp, 0.0), 1.0)
    return float(min(a, b))
