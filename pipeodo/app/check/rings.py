"""Laser rings from profiling frames, and their colours from the visual frames."""

from __future__ import annotations

import cv2
import numpy as np

from mapping.circle_fit import fit_ring_fast
from mapping.profile_types import RingObservation
from mapping.ring_extract import extract_ring
from mapping.ring_triangulate import LaserPlane, triangulate_ring
from pipeodo.core.errors import PipeodoError

#: fewer ring pixels than this: no usable ring
MIN_RING_PIXELS = 30


class RingMaker:
    """One profiling frame -> laser ring (fast path: coarse scan at 2 px / 4 bins, algebraic
    fit; the ring pixels and the fit agree with the full path to ~0.02 mm on simulator frames)."""

    def __init__(self, robot, cam):
        self.robot, self.cam = robot, cam
        self.plane = LaserPlane.from_config(robot.laser)
        self.T_BC = robot.camera.T_BC.matrix()
        self.rng = np.random.default_rng(0)

    def __call__(self, m):
        """(RingObservation, triangulated ring) or None when the frame has no usable ring."""
        try:
            px = extract_ring(
                m.decode(), (self.robot.camera.cx, self.robot.camera.cy), coarse_bin_step=4, coarse_step_px=2.0
            )
            if px.uv.shape[0] < MIN_RING_PIXELS:
                return None
            rp = triangulate_ring(px.uv, self.cam, self.plane, self.T_BC)
            fit = fit_ring_fast(rp.plane_xy, rng=self.rng)
        except PipeodoError:
            return None
        if fit is None:
            return None
        T = self.T_BC
        c_B = T[:3, :3] @ self.plane.from_plane(fit.centre_xy) + T[:3, 3]
        ring = RingObservation(
            m.t_ns,
            rp.points_B,
            c_B,
            fit.diameter_m,
            fit.ellipse.semi_major,
            fit.ellipse.semi_minor,
            fit.inlier_fraction,
        )
        return ring, rp


class RingColours:
    """Colours of the ring points from the latest visual frame, decoded (half size) only when a
    ring needs them."""

    def __init__(self, robot, cam):
        self.cam = cam
        T_BC = robot.camera.T_BC.matrix()
        self.R_CB, self.t_CB = T_BC[:3, :3].T, -T_BC[:3, :3].T @ T_BC[:3, 3]
        self._frame = None
        self._img = None
        self._scale = 1.0

    def see(self, frame) -> None:
        """The latest visual frame (not decoded yet)."""
        self._frame, self._img, self._scale = frame, None, 1.0

    def of(self, points_B: np.ndarray) -> np.ndarray | None:
        """(N, 3) RGB of the points (body frame), None before the first visual frame."""
        if self._frame is None:
            return None
        if self._img is None:  # colours only: half-size JPEG decode (DCT scaling, ~3x faster)
            self._img, self._scale = decode_half(self._frame)
        return colours(self._img, self.cam, points_B @ self.R_CB.T + self.t_CB, self._scale)


def decode_half(frame) -> tuple[np.ndarray, float]:
    """(image, its size / the camera model's) of a visual frame decoded at half size (JPEG DCT
    scaling); full size if that fails."""
    img = cv2.imdecode(np.frombuffer(frame.data, dtype=np.uint8), cv2.IMREAD_REDUCED_COLOR_2)
    return (img, 0.5) if img is not None else (frame.decode(), 1.0)


def colours(img, cam, p_C, scale: float = 1.0):
    """BGR image -> (N, 3) RGB of the pixels where the points p_C (N, 3) project (grey outside);
    ``scale`` = image size / camera model size."""
    uv, ok = cam.project(p_C)
    uv = (uv + 0.5) * scale - 0.5
    h, w = img.shape[:2]
    u = np.clip(np.rint(uv[:, 0]).astype(np.int64), 0, w - 1)
    v = np.clip(np.rint(uv[:, 1]).astype(np.int64), 0, h - 1)
    inside = np.asarray(ok, dtype=bool) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    rgb = img[v, u, ::-1].copy()
    rgb[~inside] = 128
    return rgb
