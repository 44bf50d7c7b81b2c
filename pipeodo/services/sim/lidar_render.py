"""Forward-looking LiDAR / depth camera (L515 class) by ray casting the true pipe.

Rays form the sensor's pixel grid (``robot.lidar`` cols x rows over fov_h x fov_v, pinhole
spacing: equal steps in tan(angle), as a depth camera), in the optical frame L (z forward,
x right, y down), mounted at T_BL. Each return gets Gaussian range noise along its ray
(``range_noise_m``); returns on standing water drop out with ``water_dropout_probability``
(specular surface), returns outside [range_min_m, range_max_m] and misses are omitted.
The 0.4-6 m crop (crop_min_m/crop_max_m) is applied downstream, not here.
"""

from __future__ import annotations

import math

import numpy as np

from pipeodo.core.config import RobotDescription


class LidarRenderer:
    def __init__(self, world, robot: RobotDescription):
        cfg = robot.lidar
        self.world = world
        self.cfg = cfg
        tx = math.tan(math.radians(cfg.fov_h_deg) / 2.0)
        ty = math.tan(math.radians(cfg.fov_v_deg) / 2.0)
        x = np.linspace(-tx, tx, cfg.cols)
        y = np.linspace(-ty, ty, cfg.rows)
        X, Y = np.meshgrid(x, y)
        d = np.stack([X, Y, np.ones_like(X)], axis=-1).reshape(-1, 3)
        self.rays_L = d / np.linalg.norm(d, axis=1, keepdims=True)
        self.T_BL = cfg.T_BL.matrix()

    def T_WL(self, T_WB: np.ndarray) -> np.ndarray:
        return np.asarray(T_WB, dtype=np.float64) @ self.T_BL

    def render(self, T_WB: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(N, 3) float32 points in L (rows then columns of the grid, misses omitted)."""
        T_WL = self.T_WL(T_WB)
        D = self.rays_L @ T_WL[:3, :3].T
        h = self.world.raycast(T_WL[:3, 3], D, t_max=self.cfg.range_max_m + 1.0)
        n = h.range_m.size
        r = h.range_m + self.cfg.range_noise_m * rng.standard_normal(n)
        keep = h.surface > 0
        keep &= ~((h.surface == 2) & (rng.random(n) < self.cfg.water_dropout_probability))
        keep &= (r >= self.cfg.range_min_m) & (r <= self.cfg.range_max_m)
        return (self.rays_L[keep] * r[keep, None]).astype(np.float32)
