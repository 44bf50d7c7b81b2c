"""Camera projection models shared by the simulator (rendering) and mapping (ring, KLT).

Equidistant fisheye exactly as OpenCV's ``cv2.fisheye``: for a ray (x, y, z) in the optical
frame C, theta = atan2(sqrt(x^2 + y^2), z),
theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8),
u = fx * theta_d * x / r + cx, v = fy * theta_d * y / r + cy. Vectorised over points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeodo.core.config import CameraConfig


@dataclass(frozen=True, slots=True)
class FisheyeCamera:
    """Equidistant fisheye intrinsics (pixels); ``k`` = (k1, k2, k3, k4)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    k: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)

    @classmethod
    def from_config(cls, cam: CameraConfig) -> "FisheyeCamera":
        if cam.model != "equidistant":
            raise NotImplementedError(f"camera model {cam.model!r}: only 'equidistant' is implemented")
        return cls(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, tuple(cam.distortion))

    def scaled(self, s: float) -> "FisheyeCamera":
        """The model of images scaled by ``s`` (a JPEG decoded at 1/2 or 1/4 size): pixel centres
        map as ``u' = (u + 0.5) s - 0.5``; the distortion is unchanged."""
        return FisheyeCamera(int(self.width * s), int(self.height * s), self.fx * s, self.fy * s,
                             (self.cx + 0.5) * s - 0.5, (self.cy + 0.5) * s - 0.5, self.k)

    def _distort(self, theta: np.ndarray) -> np.ndarray:
        k1, k2, k3, k4 = self.k
        t2 = theta * theta
        return theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))

    def project(self, p_C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(..., 3) points in C -> ((..., 2) pixels (u, v), (...) bool valid: in front, in image)."""
        p_C = np.asarray(p_C, dtype=np.float64)
        x, y, z = p_C[..., 0], p_C[..., 1], p_C[..., 2]
        r = np.hypot(x, y)
        theta = np.arctan2(r, z)
        td = self._distort(theta)
        scale = np.where(r > 1e-12, td / np.maximum(r, 1e-12), 1.0 / np.maximum(z, 1e-12))
        u = self.fx * x * scale + self.cx
        v = self.fy * y * scale + self.cy
        uv = np.stack([u, v], axis=-1)
        valid = (theta < np.pi / 2) & (u >= 0) & (u <= self.width - 1) & (v >= 0) & (v <= self.height - 1)
        return uv, valid

    def _theta_d_max(self) -> float:
        """Largest distorted angle the polynomial reaches while still monotonic (theta <= pi)."""
        theta = np.linspace(0.0, np.pi, 4097)
        td = self._distort(theta)
        falling = np.nonzero(np.diff(td) <= 0)[0]
        return float(td[falling[0]] if falling.size else td[-1])

    def unproject(self, uv: np.ndarray) -> np.ndarray:
        """(..., 2) pixels -> (..., 3) unit rays in C (Newton inversion of the distortion).

        Pixels beyond the range where the distortion polynomial is invertible (corners of a
        fisheye image with strong k's) have no ray: they come back as NaN.
        """
        uv = np.asarray(uv, dtype=np.float64)
        mx = (uv[..., 0] - self.cx) / self.fx
        my = (uv[..., 1] - self.cy) / self.fy
        td = np.hypot(mx, my)
        theta = td.copy()
        if any(self.k):
            k1, k2, k3, k4 = self.k
            td_max = self._theta_d_max()
            theta = np.minimum(theta, td_max)
            for _ in range(20):
                t2 = theta * theta
                f = theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) - td
                df = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
                theta = theta - f / df
            bad = (td > td_max) | (np.abs(self._distort(theta) - td) > 1e-9)
            theta = np.where(bad, np.nan, theta)
        s = np.where(td > 1e-12, np.sin(theta) / np.maximum(td, 1e-12), 1.0)
        return np.stack([mx * s, my * s, np.cos(theta)], axis=-1)

    def pixel_rays(self) -> np.ndarray:
        """(H, W, 3) unit rays through every pixel centre (for ray-cast rendering)."""
        v, u = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
        return self.unproject(np.stack([u, v], axis=-1))
