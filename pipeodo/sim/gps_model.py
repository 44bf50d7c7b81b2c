"""GPS markers: surveyed points at the pipe entry and along its axis, as NavSatFix fixes.

Geodesy (WGS84 ellipsoid, a = 6378137 m, f = 1/298.257223563):

* local East-North-Up tangent plane at the entry point (lat0, lon0, h0):
  ``x_ECEF = x0_ECEF + R_ECEF_ENU @ p_ENU`` with the columns of R_ECEF_ENU the unit east, north
  and up vectors at (lat0, lon0);
* ECEF -> geodetic by Vermeille's closed form (J. Geodesy 76, 2002), exact to rounding for points
  outside the ellipsoid's evolute (anything within ~6000 km of the surface), no iteration.

A fix's noise is drawn in ENU, N(0, diag(h, h, v)^2) with ``robot.gps.horizontal_sigma_m`` and
``vertical_sigma_m``, and the fix carries that covariance (ENU, m^2, as NavSatFix does).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeodo.config import GpsConfig
from pipeodo.types import GpsFix

WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)


def geodetic_to_ecef(lat_deg, lon_deg, h_m) -> np.ndarray:
    """(...) latitude, longitude [deg], ellipsoidal height [m] -> (..., 3) ECEF [m]."""
    lat = np.radians(np.asarray(lat_deg, dtype=np.float64))
    lon = np.radians(np.asarray(lon_deg, dtype=np.float64))
    h = np.asarray(h_m, dtype=np.float64)
    sl, cl = np.sin(lat), np.cos(lat)
    N = WGS84_A / np.sqrt(1.0 - WGS84_E2 * sl * sl)
    return np.stack([(N + h) * cl * np.cos(lon), (N + h) * cl * np.sin(lon), (N * (1.0 - WGS84_E2) + h) * sl], axis=-1)


def ecef_to_geodetic(xyz) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(..., 3) ECEF -> (lat_deg, lon_deg, h_m), Vermeille's closed form."""
    xyz = np.asarray(xyz, dtype=np.float64)
    X, Y, Z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    a2 = WGS84_A * WGS84_A
    e4 = WGS84_E2 * WGS84_E2
    rho = np.hypot(X, Y)
    p = rho * rho / a2
    q = (1.0 - WGS84_E2) / a2 * Z * Z
    r = (p + q - e4) / 6.0
    s = e4 * p * q / (4.0 * r**3)
    t = np.cbrt(1.0 + s + np.sqrt(s * (2.0 + s)))
    u = r * (1.0 + t + 1.0 / t)
    v = np.sqrt(u * u + e4 * q)
    w = WGS84_E2 * (u + v - q) / (2.0 * v)
    k = np.sqrt(u + v + w * w) - w
    D = k * rho / (k + WGS84_E2)
    dz = np.hypot(D, Z)
    lat = 2.0 * np.arctan2(Z, D + dz)
    lon = np.arctan2(Y, X)
    h = (k + WGS84_E2 - 1.0) / k * dz
    return np.degrees(lat), np.degrees(lon), h


def R_ecef_enu(lat0_deg: float, lon0_deg: float) -> np.ndarray:
    """Rotation whose columns are east, north, up at (lat0, lon0) in ECEF: x_ECEF = R @ p_ENU."""
    la, lo = np.radians(lat0_deg), np.radians(lon0_deg)
    sla, cla, slo, clo = np.sin(la), np.cos(la), np.sin(lo), np.cos(lo)
    return np.array([[-slo, -sla * clo, cla * clo], [clo, -sla * slo, cla * slo], [0.0, cla, sla]])


def enu_to_geodetic(p_ENU, lat0_deg: float, lon0_deg: float, h0_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(..., 3) ENU [m] in the tangent plane at (lat0, lon0, h0) -> (lat_deg, lon_deg, h_m)."""
    x0 = geodetic_to_ecef(lat0_deg, lon0_deg, h0_m)
    x = x0 + np.asarray(p_ENU, dtype=np.float64) @ R_ecef_enu(lat0_deg, lon0_deg).T
    return ecef_to_geodetic(x)


def geodetic_to_enu(lat_deg, lon_deg, h_m, lat0_deg: float, lon0_deg: float, h0_m: float) -> np.ndarray:
    """Inverse of :func:`enu_to_geodetic`."""
    d = geodetic_to_ecef(lat_deg, lon_deg, h_m) - geodetic_to_ecef(lat0_deg, lon0_deg, h0_m)
    return d @ R_ecef_enu(lat0_deg, lon0_deg)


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
