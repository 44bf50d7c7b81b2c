"""GPS markers: surveyed points at the pipe entry and along its axis, as NavSatFix fixes.

Geodesy (WGS84; the local East-North-Up tangent plane at the entry point (lat0, lon0, h0)) is
:mod:`pipeodo.core.geodesy`; its four conversions are re-exported here for existing callers.

A fix's noise is drawn in ENU, N(0, diag(h, h, v)^2) with ``robot.gps.horizontal_sigma_m`` and
``vertical_sigma_m``, and the fix carries that covariance (ENU, m^2, as NavSatFix does).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeodo.core.config import GpsConfig
from pipeodo.core.geodesy import ecef_to_geodetic, enu_to_geodetic, geodetic_to_ecef, geodetic_to_enu  # noqa: F401
from pipeodo.core.types import GpsFix


@dataclass(frozen=True, slots=True)
class MarkerTruth:
    label: str
    t_ns: int
    p_ENU: np.ndarray  # true surveyed position
    p_ENU_measured: np.ndarray  # with the GPS error


class GpsModel:
    """Fixes of surveyed points given in the local ENU frame of the entry ``(lat0, lon0, h0)``."""

    def __init__(self, cfg: GpsConfig, rng: np.random.Generator, lat0_deg: float, lon0_deg: float, h0_m: float):
        self.cfg = cfg
        self.rng = rng
        self.origin = (float(lat0_deg), float(lon0_deg), float(h0_m))
        self.sigma_ENU = np.array([cfg.horizontal_sigma_m, cfg.horizontal_sigma_m, cfg.vertical_sigma_m])
        self.truth: list[MarkerTruth] = []

    def fix(self, t_ns: int, p_ENU, label: str) -> GpsFix:
        p = np.asarray(p_ENU, dtype=np.float64).reshape(3)
        noisy = p + self.sigma_ENU * self.rng.standard_normal(3)
        lat, lon, h = enu_to_geodetic(noisy, *self.origin)
        self.truth.append(MarkerTruth(label, int(t_ns), p, noisy))
        return GpsFix(
            t_ns=int(t_ns),
            latitude_deg=float(lat),
            longitude_deg=float(lon),
            altitude_m=float(h),
            position_covariance=np.diag(self.sigma_ENU**2),
            label=label,
        )
