"""Georeferencing against independent geodesy (Vincenty's inverse, Vermeille's closed form)."""

import csv
import json
import math

import numpy as np
import pytest

from mapping.georef import (
    CSV_COLUMNS,
    GeorefError,
    ecef_to_geodetic,
    enu_to_geodetic,
    fit_georef,
    geodetic_to_ecef,
    geodetic_to_enu,
    georef_from_trajectory,
    to_geojson,
    write_frames_csv,
    write_geojson,
)
from pipeodo.core.trajectory import Trajectory
from pipeodo.core.types import GpsFix

LAT0, LON0, H0 = 40.7128, -74.0060, 8.0


def vincenty_inverse(lat1, lon1, lat2, lon2, a=6378137.0, f=1 / 298.257223563):
    """Geodesic distance (m) and initial azimuth (deg from north) on the ellipsoid (Vincenty 1975)."""
    b = a * (1 - f)
    L = math.radians(lon2 - lon1)
    U1 = math.atan((1 - f) * math.tan(math.radians(lat1)))
    U2 = math.atan((1 - f) * math.tan(math.radians(lat2)))
    sU1, cU1, sU2, cU2 = math.sin(U1), math.cos(U1), math.sin(U2), math.cos(U2)
    lam = L
    for _ in range(200):
        sl, cl = math.sin(lam), math.cos(lam)
        ss = math.hypot(cU2 * sl, cU1 * sU2 - sU1 * cU2 * cl)
        cs = sU1 * sU2 + cU1 * cU2 * cl
        sig = math.atan2(ss, cs)
        sa = cU1 * cU2 * sl / ss
        c2a = 1 - sa * sa
        c2sm = cs - 2 * sU1 * sU2 / c2a
        C = f / 16 * c2a * (4 + f * (4 - 3 * c2a))
        lam_new = L + (1 - C) * f * sa * (sig + C * ss * (c2sm + C * cs * (-1 + 2 * c2sm * c2sm)))
        if abs(lam_new - lam) < 1e-14:
            lam = lam_new
            break
        lam = lam_new
    u2 = c2a * (a * a - b * b) / (b * b)
    A = 1 + u2 / 16384 * (4096 + u2 * (-768 + u2 * (320 - 175 * u2)))
    B = u2 / 1024 * (256 + u2 * (-128 + u2 * (74 - 47 * u2)))
    ds = B * ss * (c2sm + B / 4 * (cs * (-1 + 2 * c2sm**2) - B / 6 * c2sm * (-3 + 4 * ss**2) * (-3 + 4 * c2sm**2)))
    s = b * A * (sig - ds)
    az = math.degrees(math.atan2(cU2 * math.sin(lam), cU1 * sU2 - sU1 * cU2 * math.cos(lam)))
    return s, az


def _fix(t_ns, p_ENU, label, sigma=0.5):
    lat, lon, h = enu_to_geodetic(np.asarray(p_ENU, float), LAT0, LON0, H0)
    return GpsFix(t_ns, float(lat), float(lon), float(h), np.diag([sigma**2, sigma**2, 1.0]), label)


def test_geodesy_round_trip_and_against_vermeille():
    from pipeodo.services.sim.gps_model import ecef_to_geodetic as vermeille

    rng = np.random.default_rng(0)
    lat = rng.uniform(-89, 89, 200)
    lon = rng.uniform(-180, 180, 200)
    h = rng.uniform(-500, 9000, 200)
    x = geodetic_to_ecef(lat, lon, h)
    la, lo, hh = ecef_to_geodetic(x)
    assert np.abs(la - lat).max() < 1e-10 and np.abs(lo - lon).max() < 1e-10 and np.abs(hh - h).max() < 1e-6
    la2, lo2, hh2 = vermeille(x)
    assert np.abs(la - la2).max() < 1e-10 and np.abs(hh - hh2).max() < 1e-5
    p = geodetic_to_enu(la[:5], lo[:5], hh[:5], LAT0, LON0, H0)
    back = enu_to_geodetic(p, LAT0, LON0, H0)
    assert np.abs(back[0] - la[:5]).max() < 1e-9


def _w_path(yaw_W_deg=37.0, length=150.0, azimuth_deg=15.0):
    """A straight pipe along azimuth 15 deg (from north) in ENU, seen in a W frame yawed by 37 deg."""
    s = np.arange(0.0, length + 0.01, 0.25)
    d_ENU = np.array([math.sin(math.radians(azimuth_deg)), math.cos(math.radians(azimuth_deg)), -0.005])
    p_ENU = s[:, None] * d_ENU / np.linalg.norm(d_ENU[:2])
    yaw = math.radians(yaw_W_deg)  # p_W = Rz(-yaw) (p_ENU - t)
    t = np.array([3.0, -2.0, 1.0])
    c, sn = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, -sn, 0], [sn, c, 0], [0, 0, 1]])
    p_W = (p_ENU - t) @ R  # row-wise R.T @ (p - t)
    return s, p_W, p_ENU, R, t


def test_two_markers_give_yaw_translation_and_a_unit_scale():
    s, p_W, p_ENU, R, t = _w_path()
    fixes = [_fix(0, p_ENU[0], "entry", 1e-3), _fix(10, p_ENU[400], "marker", 1e-3)]
    g = fit_georef(p_W[[0, 400]], fixes)
    assert math.degrees(g.yaw_rad) == pytest.approx(37.0, abs=1e-6)
    assert np.abs(g.W_to_ENU(p_W) - p_ENU).max() < 1e-6
    assert g.scale_check == pytest.approx(1.0, abs=1e-9)
    assert g.residual_m < 1e-6 and g.n_markers == 2


def test_geojson_point_lon_lat_within_0_1_m_of_vincenty(tmp_path):
    s, p_W, p_ENU, R, t = _w_path()
    fixes = [_fix(0, p_ENU[0], "entry"), _fix(10, p_ENU[400], "marker")]
    g = fit_georef(p_W[[0, 400]], fixes)
    defects = [{"kind": "dislocation", "chainage_m": 102.41, "size_mm": 18.0, "confidence": 0.99}]
    elbows = [{"chainage_m": 117.04, "angle_deg": 45.0}]
    gj = to_geojson(g, s, p_W, defects, elbows)
    text = json.dumps(gj)
    gj = json.loads(text)
    assert gj["type"] == "FeatureCollection"
    line = gj["features"][0]
    assert line["geometry"]["type"] == "LineString"
    pt = [f for f in gj["features"] if f["properties"].get("feature") == "defect"][0]
    lon, lat, h = pt["geometry"]["coordinates"]
    assert -75 < lon < -73 and 40 < lat < 41  # RFC 7946 order: longitude first
    # independent truth: geodesic distance/azimuth from the entry to the point 102.41 m along the axis
    dist, az = vincenty_inverse(LAT0, LON0, lat, lon)
    horiz = 102.41  # p_ENU's horizontal distance along the path = chainage
    assert abs(dist - horiz) < 0.1
    assert abs(math.radians(az - 15.0) * horiz) < 0.1
    assert pt["properties"]["chainage_ft"] == pytest.approx(102.41 / 0.3048)
    assert pt["properties"]["size_mm"] == 18.0
    out = write_geojson(tmp_path / "run.geojson", gj)
    assert json.loads(out.read_text())["features"][1]["properties"]["kind"] == "dislocation"


def test_noisy_markers_and_the_trajectory_times():
    s, p_W, p_ENU, R, t = _w_path()
    t_s = s / 0.2
    traj = Trajectory(t_s, p_W, np.tile([1.0, 0, 0, 0], (s.size, 1)))
    rng = np.random.default_rng(3)
    fixes = [
        _fix(int(t_s[0] * 1e9), p_ENU[0] + [0.3, -0.2, 0.5] * rng.standard_normal(3), "entry"),
        _fix(int(t_s[468] * 1e9), p_ENU[468] + [0.3, 0.2, 0.5] * rng.standard_normal(3), "marker"),
    ]
    g = georef_from_trajectory(traj, fixes)
    err = np.linalg.norm((g.W_to_ENU(p_W) - p_ENU)[:, :2], axis=1)
    assert err.max() < 1.5  # GPS noise, not a wrong transform
    assert abs(math.degrees(g.yaw_rad) - 37.0) < 0.5
    assert abs(g.scale_check - 1.0) < 0.01


def test_too_few_markers_say_what_is_needed():
    s, p_W, p_ENU, R, t = _w_path()
    with pytest.raises(GeorefError, match="second marker along the pipe"):
        fit_georef(p_W[:1], [_fix(0, p_ENU[0], "entry")])
    g = fit_georef(p_W[:1], [_fix(0, p_ENU[0], "entry")], yaw_rad=math.radians(37.0))
    assert np.abs(g.W_to_ENU(p_W[200]) - p_ENU[200]).max() < 1e-6 and g.yaw_source == "given"
    with pytest.raises(GeorefError, match="0.00 m apart"):
        fit_georef(p_W[[0, 0]], [_fix(0, p_ENU[0], "entry"), _fix(1, p_ENU[0], "marker")])
    with pytest.raises(GeorefError, match="no GPS fixes"):
        georef_from_trajectory(
            Trajectory([0.0, 1.0], np.zeros((2, 3)) + [[0, 0, 0], [1, 0, 0]], np.tile([1.0, 0, 0, 0], (2, 1))), []
        )


def test_frames_csv_loads_with_units_and_blank_coordinates(tmp_path):
    t_ns = np.array([1_700_000_000_123_456_789, 1_700_000_000_223_456_789])
    path = write_frames_csv(
        tmp_path / "f.csv",
        t_ns,
        [102.41, 102.42],
        [1.5, 1.6],
        [304.8, 322.8],
        [40.7, 40.71],
        [-74.0, -74.01],
        [2.0, 2.1],
    )
    rows = list(csv.DictReader(open(path)))
    assert tuple(rows[0].keys()) == CSV_COLUMNS
    assert rows[0]["time"] == "2023-11-14T22:13:20.123456Z"
    assert float(rows[0]["chainage_ft"]) == pytest.approx(102.41 / 0.3048, abs=1e-4)
    assert float(rows[1]["diameter_mm"]) == 322.8 and int(rows[1]["t_ns"]) == t_ns[1]
    no_gps = write_frames_csv(tmp_path / "g.csv", t_ns, [1.0, 2.0], [0.1, 0.2], [300.0, 300.0])
    r = list(csv.DictReader(open(no_gps)))[0]
    assert r["latitude"] == "" and r["longitude"] == ""
    with pytest.raises(GeorefError, match="column oor_pct has shape"):
        write_frames_csv(tmp_path / "h.csv", t_ns, [1.0, 2.0], [0.1], [300.0, 300.0])


def test_entry_marker_is_placed_at_chainage_zero_before_the_run_starts():
    # the run starts 12 m into the pipe; the entry fix (surveyed at chainage 0) is taken at the start
    s, p_W, p_ENU, R, t = _w_path()
    first = 48  # 12 m at 0.25 m spacing
    t_s = np.arange(s.size - first) * 1.0
    traj = Trajectory(t_s, p_W[first:], np.tile([1.0, 0, 0, 0], (s.size - first, 1)))
    fixes = [_fix(0, p_ENU[0], "entry", 1e-3), _fix(int(t_s[400] * 1e9), p_ENU[first + 400], "marker", 1e-3)]
    naive = georef_from_trajectory(traj, fixes)
    placed = georef_from_trajectory(traj, fixes, entry_chainage_m=0.0, start_chainage_m=12.0)
    assert naive.residual_m > 1.0 and abs(naive.scale_check - 1.0) > 0.05  # 12 m off at the entry
    assert placed.residual_m < 1e-3 and placed.scale_check == pytest.approx(1.0, abs=1e-4)  # the path slopes 0.5 %
    assert np.abs(placed.W_to_ENU(p_W) - p_ENU).max() < 1e-3
