"""Georeferencing: W (local odometry frame, z up) -> ENU at the pipe entry -> WGS84; GeoJSON and CSV.

* WGS84 geodetic <-> ECEF <-> ENU (the local tangent plane at the entry fix,
  ``x_ECEF = x0_ECEF + R_ECEF_ENU @ p_ENU``) is :mod:`pipeodo.core.geodesy`; its four conversions are re-exported here.
* W -> ENU: W's z is up already (gravity), so the transform is a yaw about up and a translation,
  ``p_ENU = Rz(yaw) p_W + t``: two GPS markers (entry and a point along the axis) fix it; more
  are fitted by weighted least squares (2-D Procrustes, weights from the fixes' horizontal
  covariances). The ratio of the ENU to the W marker baseline is reported as a scale check (the
  odometry's distance error), never applied. One marker fixes the translation only; then the yaw
  must come from elsewhere (a surveyed azimuth of the first straight).
* GeoJSON per RFC 7946: a FeatureCollection in WGS84 with positions ``[longitude, latitude,
  height]``; the trajectory as a LineString, defects and elbows as Points (their position is the
  path point at their chainage) with chainage in metres and feet.
* CSV (linear referencing for a GIS): one row per profile frame with time, chainage (m, ft),
  OOR, diameter, latitude and longitude; empty latitude/longitude when there is no georeference.
"""

from __future__ import annotations

import csv
import datetime as _dt
import json
import logging
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeodo.core.errors import PipeodoError
from pipeodo.core.geodesy import ecef_to_geodetic, enu_to_geodetic, geodetic_to_ecef, geodetic_to_enu  # noqa: F401
from pipeodo.core.trajectory import Trajectory
from pipeodo.core.units import M_PER_FT

logger = logging.getLogger(__name__)



class GeorefError(PipeodoError):
    """GPS markers cannot georeference the run (too few, coincident, not covered by the trajectory)."""


# ------------------------------------------------------------------------------ W -> ENU
@dataclass(frozen=True, slots=True)
class Georef:
    """``p_ENU = Rz(yaw) p_W + [t_east, t_north, t_up]``; ENU at (lat0, lon0, h0)."""

    lat0_deg: float
    lon0_deg: float
    h0_m: float
    yaw_rad: float
    t_ENU: tuple[float, float, float]
    scale_check: float  # |ENU baseline| / |W baseline| of the markers (1 = odometry distance right)
    residual_m: float  # rms horizontal misfit of the markers after the fit
    n_markers: int
    yaw_source: str = "markers"

    def W_to_ENU(self, p_W) -> np.ndarray:
        p = np.asarray(p_W, dtype=np.float64)
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return p @ R.T + np.asarray(self.t_ENU)

    def W_to_geodetic(self, p_W):
        """(lat_deg, lon_deg, h_m) of W points (..., 3)."""
        return enu_to_geodetic(self.W_to_ENU(p_W), self.lat0_deg, self.lon0_deg, self.h0_m)

    def to_dict(self) -> dict:
        return {
            "origin_lat_deg": self.lat0_deg,
            "origin_lon_deg": self.lon0_deg,
            "origin_h_m": self.h0_m,
            "yaw_deg": math.degrees(self.yaw_rad),
            "t_ENU_m": list(self.t_ENU),
            "scale_check": self.scale_check,
            "residual_m": self.residual_m,
            "n_markers": self.n_markers,
            "yaw_source": self.yaw_source,
        }


def _origin_index(fixes: Sequence) -> int:
    for i, f in enumerate(fixes):
        if f.label.lower() == "entry":
            return i
    return int(np.argmin([f.t_ns for f in fixes]))


def fit_georef(p_W, fixes: Sequence, yaw_rad: float | None = None) -> Georef:
    """Fit W -> ENU from marker positions in W (K, 3) and their GPS fixes (``pipeodo.core.types.GpsFix``).

    The ENU origin is the fix labelled "entry" (else the earliest). ``yaw_rad`` (ENU yaw of W's x
    axis, from a surveyed azimuth) is needed when only one marker is given and overrides the fit."""
    p_W = np.asarray(p_W, dtype=np.float64).reshape(-1, 3)
    K = len(fixes)
    if K == 0 or p_W.shape[0] != K:
        raise GeorefError(f"georef: expected one W position per GPS fix, got {p_W.shape[0]} positions for {K} fixes")
    o = fixes[_origin_index(fixes)]
    enu = np.stack(
        [
            geodetic_to_enu(
                f.latitude_deg, f.longitude_deg, f.altitude_m, o.latitude_deg, o.longitude_deg, o.altitude_m
            )
            for f in fixes
        ]
    )
    var_h = np.array(
        [
            max(
                0.5 * (float(np.asarray(f.position_covariance)[0, 0]) + float(np.asarray(f.position_covariance)[1, 1])),
                1e-6,
            )
            for f in fixes
        ]
    )
    var_v = np.array([max(float(np.asarray(f.position_covariance)[2, 2]), 1e-6) for f in fixes])
    w = (1.0 / var_h) / np.sum(1.0 / var_h)
    a, b = p_W[:, :2], enu[:, :2]
    a_bar, b_bar = w @ a, w @ b
    A, B = a - a_bar, b - b_bar
    base_W = float(np.sqrt(np.max(np.sum(A * A, axis=1)))) if K > 1 else 0.0
    source = "markers"
    if yaw_rad is None:
        if K < 2:
            raise GeorefError(
                "georef: one GPS marker fixes the position only; the heading needs a second marker along the pipe "
                "(or a surveyed azimuth of the first straight)"
            )
        if base_W < 1.0:
            raise GeorefError(
                f"georef: the GPS markers are {base_W:.2f} m apart along the trajectory; expected at least 1 m"
            )
        H = (w[:, None] * A).T @ B  # 2x2 cross-covariance
        yaw = math.atan2(H[0, 1] - H[1, 0], H[0, 0] + H[1, 1])
    else:
        yaw, source = float(yaw_rad), "given"
    c, s = math.cos(yaw), math.sin(yaw)
    R2 = np.array([[c, -s], [s, c]])
    t2 = b_bar - R2 @ a_bar
    wv = (1.0 / var_v) / np.sum(1.0 / var_v)
    tz = float(wv @ (enu[:, 2] - p_W[:, 2]))
    res = b - (a @ R2.T + t2)
    rms = float(np.sqrt(np.mean(np.sum(res * res, axis=1))))
    scale = (
        float(np.sqrt(np.sum(w * np.sum(B * B, axis=1)) / np.sum(w * np.sum(A * A, axis=1))))
        if K > 1 and base_W > 0
        else float("nan")
    )
    g = Georef(
        o.latitude_deg, o.longitude_deg, o.altitude_m, yaw, (float(t2[0]), float(t2[1]), tz), scale, rms, K, source
    )
    logger.info("georef: %d markers, yaw %.2f deg, scale check %.4f, rms %.2f m", K, math.degrees(yaw), scale, rms)
    return g


def georef_from_trajectory(
    traj: Trajectory,
    fixes: Sequence,
    yaw_rad: float | None = None,
    entry_chainage_m: float | None = None,
    start_chainage_m: float = 0.0,
) -> Georef:
    """Georeference with the trajectory's positions at the fix times (clamped to its time span).

    A fix labelled "entry" is surveyed at the pipe entry, which the crawler may not stand on when
    the fix is taken: with ``entry_chainage_m`` (e.g. 0) its W position is the path point at that
    chainage, extrapolated along the first metre of the path if the run starts further in
    (``start_chainage_m`` = chainage of the first pose)."""
    if not fixes:
        raise GeorefError("georef: no GPS fixes in the log (expected /gps/fix markers at the entry and along the pipe)")
    t = np.clip(np.array([f.t_ns for f in fixes], dtype=np.float64) * 1e-9, traj.t_s[0], traj.t_s[-1])
    p = np.stack([np.interp(t, traj.t_s, traj.p_WB[:, i]) for i in range(3)], axis=1)
    if entry_chainage_m is not None:
        from pipeodo.core.trajectory import distance_travelled

        s = start_chainage_m + distance_travelled(traj)
        for i, f in enumerate(fixes):
            if f.label.lower() != "entry":
                continue
            if entry_chainage_m >= s[0]:
                p[i] = point_at_chainage([entry_chainage_m], s, traj.p_WB)[0]
            else:  # before the first pose: straight back along the start of the path
                j = min(int(np.searchsorted(s, s[0] + 1.0)), len(s) - 1)
                d = traj.p_WB[j] - traj.p_WB[0]
                nd = float(np.linalg.norm(d))
                if nd > 0:
                    p[i] = traj.p_WB[0] - (s[0] - entry_chainage_m) * d / nd
    return fit_georef(p, list(fixes), yaw_rad)


# ------------------------------------------------------------------------------ exports
def point_at_chainage(s_query, path_s: np.ndarray, path_W: np.ndarray) -> np.ndarray:
    """W positions (M, 3) of the path at chainages ``s_query`` (clamped to the path)."""
    s = np.atleast_1d(np.asarray(s_query, dtype=np.float64))
    keep = np.concatenate([[True], np.diff(path_s) > 0])
    ps, pw = np.asarray(path_s)[keep], np.asarray(path_W)[keep]
    return np.stack([np.interp(s, ps, pw[:, i]) for i in range(3)], axis=1)


def _as_dict(item) -> dict:
    return dict(item) if isinstance(item, dict) else item.to_dict()  # Elbow, Defect (mapping.profile_types)


def _clean(v):
    if isinstance(v, (float, np.floating)):
        return None if not np.isfinite(v) else float(v)
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    return v


def to_geojson(
    georef: Georef,
    path_s: np.ndarray,
    path_W: np.ndarray,
    defects: Iterable = (),
    elbows: Iterable = (),
    max_vertex_spacing_m: float = 0.5,
    properties: dict | None = None,
) -> dict:
    """RFC 7946 FeatureCollection: the path (LineString, vertices every ``max_vertex_spacing_m``
    of chainage) and a Point per defect and elbow, positions ``[lon, lat, h]``."""
    path_s = np.asarray(path_s, dtype=np.float64)
    path_W = np.asarray(path_W, dtype=np.float64)

    def coords(p_W):
        lat, lon, h = georef.W_to_geodetic(p_W)
        return [
            [round(float(x), 9), round(float(y), 9), round(float(z), 3)]
            for x, y, z in zip(np.atleast_1d(lon), np.atleast_1d(lat), np.atleast_1d(h))
        ]

    feats = []
    if path_s.size >= 2:
        grid = np.arange(path_s[0], path_s[-1], max_vertex_spacing_m)
        grid = np.append(grid, path_s[-1])
        feats.append(
            {
                "type": "Feature",
                "geometry": {"type": "LineString", "coordinates": coords(point_at_chainage(grid, path_s, path_W))},
                "properties": {
                    "kind": "trajectory",
                    "start_chainage_m": float(path_s[0]),
                    "end_chainage_m": float(path_s[-1]),
                    "length_m": float(path_s[-1] - path_s[0]),
                    **(properties or {}),
                },
            }
        )
    for kind, items in (("defect", defects), ("elbow", elbows)):
        for it in items:
            d = _as_dict(it)
            s = float(d["chainage_m"])
            props = {k: _clean(v) for k, v in d.items()}
            props.setdefault("kind", kind)
            props["feature"] = kind
            props["chainage_ft"] = s / M_PER_FT
            feats.append(
                {
                    "type": "Feature",
                    "geometry": {"type": "Point", "coordinates": coords(point_at_chainage([s], path_s, path_W))[0]},
                    "properties": props,
                }
            )
    return {"type": "FeatureCollection", "features": feats}


def write_geojson(path, collection: dict) -> Path:
    path = Path(path)
    path.write_text(json.dumps(collection, indent=1), encoding="utf-8")
    return path


CSV_COLUMNS = (
    "time",
    "chainage_m",
    "chainage_ft",
    "oor_pct",
    "diameter_mm",
    "latitude",
    "longitude",
    "ovality_pct",
    "t_ns",
)


def write_frames_csv(
    path,
    t_ns,
    chainage_m,
    oor_pct,
    diameter_mm,
    latitude=None,
    longitude=None,
    ovality_pct=None,
) -> Path:
    """One row per profile frame: ``time`` (ISO 8601 UTC), chainage in m and ft, OOR (percent of the
    nominal radius, largest over the ring), mean diameter (mm), WGS84 latitude/longitude (degrees,
    empty without a georeference), ovality (percent), and the stamp in ns."""
    t_ns = np.asarray(t_ns, dtype=np.int64)
    n = t_ns.size
    cols = [np.asarray(chainage_m, float), np.asarray(oor_pct, float), np.asarray(diameter_mm, float)]
    for name, c in zip(("chainage_m", "oor_pct", "diameter_mm"), cols):
        if c.shape != (n,):
            raise GeorefError(f"frames CSV {path}: column {name} has shape {c.shape}, expected ({n},) like t_ns")
    lat = np.full(n, np.nan) if latitude is None else np.asarray(latitude, float)
    lon = np.full(n, np.nan) if longitude is None else np.asarray(longitude, float)
    ova = np.full(n, np.nan) if ovality_pct is None else np.asarray(ovality_pct, float)

    def f(x, nd):
        return "" if not np.isfinite(x) else f"{x:.{nd}f}"

    path = Path(path)
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(CSV_COLUMNS)
        for i in range(n):  # one row per frame; I/O bound, not a numeric hot path
            t = int(t_ns[i])
            iso = _dt.datetime.fromtimestamp(t // 1_000_000_000, tz=_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S")
            iso += f".{(t % 1_000_000_000) // 1000:06d}Z"
            s = cols[0][i]
            w.writerow(
                [
                    iso,
                    f(s, 4),
                    f(s / M_PER_FT, 4),
                    f(cols[1][i], 4),
                    f(cols[2][i], 3),
                    f(lat[i], 9),
                    f(lon[i], 9),
                    f(ova[i], 4),
                    t,
                ]
            )
    return path
