"""GPS markers: WGS84 conversions against independent geometry and published values."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeodo.core.config import GpsConfig
from pipeodo.services.sim.gps_model import GpsModel, ecef_to_geodetic, enu_to_geodetic, geodetic_to_ecef

A, F = 6378137.0, 1 / 298.257223563
B = A * (1 - F)


def test_ecef_of_known_points():
    assert np.allclose(geodetic_to_ecef(0.0, 0.0, 0.0), [A, 0, 0])
    assert np.allclose(geodetic_to_ecef(90.0, 0.0, 0.0), [0, 0, B], atol=1e-6)
    assert np.allclose(geodetic_to_ecef(0.0, 90.0, 100.0), [0, A + 100, 0], atol=1e-6)
    # geometry of the ellipsoid: a point at height 0 lies on it, and the geodetic latitude is the
    # angle of the surface normal (x/a^2, z/b^2); height moves the point along that normal
    for lat in (10.0, 47.3769, 80.0):
        x0 = geodetic_to_ecef(lat, 0.0, 0.0)
        assert abs(x0[0] ** 2 / A**2 + x0[2] ** 2 / B**2 - 1) < 1e-12
        assert abs(np.degrees(np.arctan2(x0[2] / B**2, x0[0] / A**2)) - lat) < 1e-10
        n = np.array([np.cos(np.radians(lat)), 0, np.sin(np.radians(lat))])
        assert np.allclose(geodetic_to_ecef(lat, 0.0, 408.0) - x0, 408.0 * n, atol=1e-6)
    assert np.allclose(geodetic_to_ecef(47.0, 8.5, 0.0)[:2] / np.linalg.norm(geodetic_to_ecef(47.0, 8.5, 0.0)[:2]),
                       [np.cos(np.radians(8.5)), np.sin(np.radians(8.5))])


@settings(max_examples=200, deadline=None)
@given(st.floats(-89.9, 89.9), st.floats(-180, 180), st.floats(-500, 9000))
def test_ecef_round_trip(lat, lon, h):
    la, lo, hh = ecef_to_geodetic(geodetic_to_ecef(lat, lon, h))
    assert abs(la - lat) < 1e-9 and abs(((lo - lon + 180) % 360) - 180) < 1e-9 and abs(hh - h) < 1e-6


def _independent_enu(lat, lon, h, lat0, lon0, h0):
    """ENU by the textbook formula, written separately: rotate the ECEF difference."""
    def ecef(la, lo, hh):
        la, lo = np.radians(la), np.radians(lo)
        e2 = F * (2 - F)
        N = A / np.sqrt(1 - e2 * np.sin(la) ** 2)
        return np.array(
            [(N + hh) * np.cos(la) * np.cos(lo), (N + hh) * np.cos(la) * np.sin(lo), (N * (1 - e2) + hh) * np.sin(la)]
        )

    d = ecef(lat, lon, h) - ecef(lat0, lon0, h0)
    la, lo = np.radians(lat0), np.radians(lon0)
    e = np.array([-np.sin(lo), np.cos(lo), 0])
    n = np.array([-np.sin(la) * np.cos(lo), -np.sin(la) * np.sin(lo), np.cos(la)])
    u = np.array([np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)])
    return np.array([d @ e, d @ n, d @ u])


def test_enu_to_geodetic_converts_back():
    origin = (40.4406, -79.9959, 230.0)
    for p in ([0, 0, 0], [152.0, 0.0, -2.0], [-30.0, 80.0, -1.5], [1000.0, -2000.0, 50.0]):
        lat, lon, h = enu_to_geodetic(np.array(p, float), *origin)
        assert np.allclose(_independent_enu(lat, lon, h, *origin), p, atol=1e-6)
    # 111.2 km per degree of latitude near 40 deg N (meridian arc), east is +longitude
    lat, lon, _ = enu_to_geodetic(np.array([0.0, 1000.0, 0.0]), *origin)
    assert abs((lat - origin[0]) * 111_030 - 1000) < 5
    lat, lon, _ = enu_to_geodetic(np.array([1000.0, 0.0, 0.0]), *origin)
    assert lon > origin[1] and abs(lat - origin[0]) < 1e-6


def test_fix_noise_matches_configured_sigmas():
    cfg = GpsConfig(horizontal_sigma_m=0.5, vertical_sigma_m=1.0)
    origin = (51.5, -0.12, 20.0)
    model = GpsModel(cfg, np.random.default_rng(0), *origin)
    true_p = np.array([100.0, 20.0, -3.0])
    fixes = [model.fix(i, true_p, "marker") for i in range(2000)]
    err = np.array([_independent_enu(f.latitude_deg, f.longitude_deg, f.altitude_m, *origin) for f in fixes]) - true_p
    assert np.allclose(np.std(err, axis=0), [0.5, 0.5, 1.0], rtol=0.06)
    assert np.all(np.abs(np.mean(err, axis=0)) < 0.06)
    assert np.allclose(fixes[0].position_covariance, np.diag([0.25, 0.25, 1.0]))
    assert fixes[0].label == "marker"
