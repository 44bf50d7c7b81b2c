"""Laser-ring triangulation: fisheye rays through ring pixels intersected with the laser plane.

The ring laser (a conic mirror) spans the plane ``normal_C . p_C = offset_m`` in the camera
frame C (:class:`pipeodo.core.config.LaserConfig`). A ring pixel is unprojected through the
equidistant fisheye model (:class:`pipeodo.core.camera.FisheyeCamera`) to a unit ray ``r_C``; the
wall point is ``p_C = offset_m / (normal_C . r_C) * r_C``. Points are handed on in C, in the
body frame B (``p_B = R_BC @ p_C + t_BC``) and as 2-D coordinates in the laser plane, where the
circle and ellipse fits (:mod:`mapping.circle_fit`) work.

Plane coordinates: origin ``o_C = offset_m * normal_C`` (the foot of the perpendicular from the
camera centre), axes ``e1_C`` = the camera x axis projected into the plane (normalised), and
``e2_C = normal_C x e1_C``; so for the default plane (normal = z_C) the plane axes are x_C, y_C.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeodo.core.camera import FisheyeCamera
from pipeodo.core.config import LaserConfig
from pipeodo.core.errors import ConfigError

_MIN_COS = 1e-3  # rays closer than ~0.06 deg to the plane are rejected (range would explode)


@dataclass(frozen=True, slots=True)
class LaserPlane:
    """The laser plane ``normal_C . p_C = offset_m`` with its in-plane basis."""

    normal_C: np.ndarray  # (3,) unit
    offset_m: float

    @classmethod
    def from_config(cls, laser: LaserConfig) -> "LaserPlane":
        return cls.make(laser.normal_C, laser.offset_m)

    @classmethod
    def make(cls, normal_C, offset_m: float) -> "LaserPlane":
        n = np.asarray(normal_C, dtype=np.float64).reshape(3)
        norm = float(np.linalg.norm(n))
        if not norm > 1e-9:
            raise ConfigError("laser.normal_C: the laser plane normal must be a non-zero 3-vector")
        if not offset_m > 0:
            raise ConfigError(f"laser.offset_m: expected a positive plane offset in metres (got {offset_m})")
        return cls(n / norm, float(offset_m))

    @property
    def origin_C(self) -> np.ndarray:
        return self.offset_m * self.normal_C

    @property
    def basis_C(self) -> np.ndarray:
        """(3, 3) rows e1_C, e2_C, normal_C: a right-handed frame of the plane."""
        n = self.normal_C
        seed = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        e1 = seed - (seed @ n) * n
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        return np.stack([e1, e2, n])

    def to_plane(self, p_C: np.ndarray) -> np.ndarray:
        """(..., 3) points in C -> (..., 2) coordinates in the plane (out-of-plane part dropped)."""
        E = self.basis_C
        return (np.asarray(p_C, dtype=np.float64) - self.origin_C) @ E[:2].T

    def from_plane(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) plane coordinates -> (..., 3) points in C."""
        E = self.basis_C
        return self.origin_C + np.asarray(xy, dtype=np.float64) @ E[:2]

    def directions_to_C(self, d_plane: np.ndarray) -> np.ndarray:
        """(..., 3) directions in plane coordinates (e1, e2, normal) -> (..., 3) in C.

        E.g. ``plane.directions_to_C(ring_fit.axis_candidates())`` for the pipe axis in C."""
        return np.asarray(d_plane, dtype=np.float64) @ self.basis_C


@dataclass(frozen=True, slots=True)
class RingPoints:
    """Triangulated ring: only the valid pixels are kept (``index`` maps back to the input)."""

    points_C: np.ndarray  # (N, 3)
    points_B: np.ndarray  # (N, 3)
    plane_xy: np.ndarray  # (N, 2)
    index: np.ndarray  # (N,) int, row of each point in the input pixel array


def intersect_rays_with_plane(rays_C: np.ndarray, plane: LaserPlane) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) rays from the camera centre -> ((N, 3) points in C, (N,) valid: hits in front)."""
    rays_C = np.asarray(rays_C, dtype=np.float64)
    c = rays_C @ plane.normal_C
    valid = c > _MIN_COS * np.linalg.norm(rays_C, axis=-1)
    lam = np.where(valid, plane.offset_m / np.where(valid, c, 1.0), np.nan)
    return lam[..., None] * rays_C, valid


def triangulate_ring(
    uv: np.ndarray, camera: FisheyeCamera, plane: LaserPlane, T_BC: np.ndarray | None = None
) -> RingPoints:
    """Ring pixels (N, 2) -> wall points in C, B (via the 4x4 ``T_BC``; identity if None) and plane."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    rays = camera.unproject(uv)
    p_C, valid = intersect_rays_with_plane(rays, plane)
    valid &= np.isfinite(uv).all(axis=1)
    idx = np.flatnonzero(valid)
    p_C = p_C[idx]
    if T_BC is None:
        p_B = p_C.copy()
    else:
        T_BC = np.asarray(T_BC, dtype=np.float64)
        p_B = p_C @ T_BC[:3, :3].T + T_BC[:3, 3]
    return RingPoints(p_C, p_B, plane.to_plane(p_C), idx)


def point_jacobian_px(uv: np.ndarray, camera: FisheyeCamera, plane: LaserPlane, h_px: float = 0.25) -> np.ndarray:
    """(N, 3, 2) d p_C / d uv by central differences: maps pixel noise to point noise."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    J = np.empty((uv.shape[0], 3, 2))
    for k in range(2):  # two columns, each vectorised over all points
        d = np.zeros(2)
        d[k] = h_px
        pp, _ = intersect_rays_with_plane(camera.unproject(uv + d), plane)
        pm, _ = intersect_rays_with_plane(camera.unproject(uv - d), plane)
        J[:, :, k] = (pp - pm) / (2 * h_px)
    return J
