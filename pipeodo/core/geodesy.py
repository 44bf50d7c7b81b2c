"""WGS84 geodesy: geodetic <-> ECEF <-> local East-North-Up, exact to rounding, vectorised.

Ellipsoid: a = 6378137 m, f = 1/298.257223563 (WGS84 = GRS80 to 0.1 mm).

* geodetic (latitude, longitude in degrees, ellipsoidal height in metres) -> ECEF: the closed form
  with the prime-vertical radius ``N = a / sqrt(1 - e^2 sin^2(lat))``;
* ECEF -> geodetic: Vermeille's closed form (J. Geodesy 76:451-454, 2002), no iteration, exact to
  rounding for every point outside the ellipsoid's evolute, i.e. anything further than ~43 km from
  the Earth's centre (the whole atmosphere and near space); on the polar axis it gives +-90 deg;
* ENU: the tangent plane at an origin (lat0, lon0, h0): ``x_ECEF = x0_ECEF + R_ECEF_ENU @ p_ENU``,
  the columns of ``R_ECEF_ENU`` the unit east, north and up vectors at (lat0, lon0).

Accuracy: a round trip reproduces a point to a few float64 ulps of an ECEF coordinate
(one ulp is 0.93 nm at 6.4e6 m), i.e. below 1e-8 m; latitude and longitude to 1e-13 deg.

Every function broadcasts over leading axes: scalars in, scalars out; (N,) or (..., 3) arrays in,
arrays out. Angles are degrees here because this is the GPS/GIS interface (NavSatFix, GeoJSON);
inside the estimator only the ENU metres are used.
"""

from __future__ import annotations

import numpy as np

WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_B = WGS84_A * (1.0 - WGS84_F)
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)

__all__ = [
    "WGS84_A",
    "WGS84_B",
    "WGS84_E2",
    "WGS84_F",
    "R_ecef_enu",
    "ecef_to_geodetic",
    "enu_to_geodetic",
    "geodetic_to_ecef",
    "geodetic_to_enu",
]


def geodetic_to_ecef(lat_deg, lon_deg, h_m) -> np.ndarray:
    """(...) latitude, longitude [deg], ellipsoidal height [m] -> (..., 3) ECEF [m]."""
    lat = np.radians(np.asarray(lat_deg, dtype=np.float64))
    lon = np.radians(np.asarray(lon_deg, dtype=np.float64))
    h = np.asarray(h_m, dtype=np.float64)
    sl, cl = np.sin(lat), np.cos(lat)
    N = WGS84_A / np.sqrt(1.0 - WGS84_E2 * sl * sl)
    return np.stack([(N + h) * cl * np.cos(lon), (N + h) * cl * np.sin(lon), (N * (1.0 - WGS84_E2) + h) * sl], axis=-1)


def ecef_to_geodetic(xyz) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(..., 3) ECEF [m] -> (lat_deg, lon_deg, h_m), each of shape (...): Vermeille's closed form."""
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
    """(3, 3) rotation whose columns are east, north, up at (lat0, lon0) in ECEF: x_ECEF = R @ p_ENU."""
    la, lo = np.radians(float(lat0_deg)), np.radians(float(lon0_deg))
    sla, cla, slo, clo = np.sin(la), np.cos(la), np.sin(lo), np.cos(lo)
    return np.array([[-slo, -sla * clo, cla * clo], [clo, -sla * slo, cla * slo], [0.0, cla, sla]])


def enu_to_geodetic(p_ENU, lat0_deg: float, lon0_deg: float, h0_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(..., 3) ENU [m] in the tangent plane at (lat0, lon0, h0) -> (lat_deg, lon_deg, h_m)."""
    x0 = geodetic_to_ecef(lat0_deg, lon0_deg, h0_m)
    x = x0 + np.asarray(p_ENU, dtype=np.float64) @ R_ecef_enu(lat0_deg, lon0_deg).T
    return ecef_to_geodetic(x)


def geodetic_to_enu(lat_deg, lon_deg, h_m, lat0_deg: float, lon0_deg: float, h0_m: float) -> np.ndarray:
    """(...) geodetic points -> (..., 3) ENU [m] at (lat0, lon0, h0); inverse of :func:`enu_to_geodetic`."""
    d = geodetic_to_ecef(lat_deg, lon_deg, h_m) - geodetic_to_ecef(lat0_deg, lon0_deg, h0_m)
    return d @ R_ecef_enu(lat0_deg, lon0_deg)
