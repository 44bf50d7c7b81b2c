"""Optional LiDAR / depth source through pyrealsense2 (Intel RealSense L515, D4xx).

``pip install pipeodo[realsense]`` installs the extra; pyrealsense2 is imported only when a
source is opened, and its absence is a :class:`~pipeodo.core.errors.DeviceError` that says how
to install it. Each depth frame becomes a :class:`pipeodo.core.types.PointCloud` in the sensor's
optical frame L (x right, y down, z forward), the RealSense depth-frame convention, with
invalid (zero-depth) points removed and the range cropped to the configured band.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator

import numpy as np

from pipeodo.core.errors import DeviceError
from pipeodo.core.types import PointCloud


def _import_rs():
    try:
        import pyrealsense2 as rs  # type: ignore[import-not-found]
    except ImportError:
        raise DeviceError(
            "LiDAR source: pyrealsense2 is not installed; install the extra with "
            "'pip install pipeodo[realsense]' (or disable the LiDAR in the robot description)"
        ) from None
    return rs


def depth_to_points(vertices: np.ndarray, range_min_m: float, range_max_m: float) -> np.ndarray:
    """(N, 3) float32 points from RealSense vertices, dropping zeros and out-of-band ranges."""
    v = np.asarray(vertices, dtype=np.float32).reshape(-1, 3)
    r = np.linalg.norm(v, axis=1)
    keep = (v[:, 2] > 0) & (r >= range_min_m) & (r <= range_max_m)
    return np.ascontiguousarray(v[keep])


class RealSenseSource:
    name = "lidar"

    def __init__(
        self,
        *,
        serial: str | None = None,
        width: int = 320,
        height: int = 240,
        rate_hz: int = 30,
        range_min_m: float = 0.25,
        range_max_m: float = 9.0,
        decimate: int = 2,
        clock: Callable[[], int] | None = None,
    ) -> None:
        import time

        self._rs = _import_rs()
        rs = self._rs
        self._pipe = rs.pipeline()
        cfg = rs.config()
        if serial:
            cfg.enable_device(serial)
        cfg.enable_stream(rs.stream.depth, width, height, rs.format.z16, rate_hz)
        try:
            self._profile = self._pipe.start(cfg)
        except RuntimeError as exc:
            raise DeviceError(f"RealSense {serial or '(first device)'}: cannot start depth stream ({exc})") from None
        self._pc = rs.pointcloud()
        self._decimate = rs.decimation_filter(decimate) if decimate > 1 else None
        self._clock = clock or time.time_ns
        self.range = (range_min_m, range_max_m)
        self._stop = threading.Event()
        self.count = 0

    def health(self) -> dict:
        return {"count": self.count}

    def close(self) -> None:
        self._stop.set()
        try:
            self._pipe.stop()
        except Exception:
            pass

    def __iter__(self) -> Iterator[PointCloud]:
        while not self._stop.is_set():
            try:
                frames = self._pipe.wait_for_frames(500)
            except RuntimeError:
                continue
            depth = frames.get_depth_frame()
            if not depth:
                continue
            if self._decimate is not None:
                depth = self._decimate.process(depth)
            # the frame's own timestamp is device/global time in ms; stamp on the host clock
            t_ns = self._clock()
            verts = np.asanyarray(self._pc.calculate(depth).get_vertices()).view(np.float32).reshape(-1, 3)
            self.count += 1
            yield PointCloud(t_ns, depth_to_points(verts, *self.range))
