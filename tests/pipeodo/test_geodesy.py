"""pipeodo.core.geodesy against published values, the ellipsoid's geometry and an independent inverse."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeodo.core.geodesy import (
    WGS84_A,
    WGS84_B,
    R_ecef_enu,
    ecef_to_geodetic,
    enu_to_geodetic,
    geodetic_to_ecef,
    geodetic_to_enu,
)

A, F = 6378137.0, 1 / 298.257223563
B = A * (1 - F)
E2 = F * (2 - F)
# float64 resolution of an ECEF coordinate is 0.93 nm (ulp of 6.4e6 m); a round trip through the
# closed forms stays within a few ulps
ROUND_TRIP_M = 1e-8


def _bowring(x):
    """ECEF -> geodetic by Bowring's parametric-latitude iteration: an inverse written separately."""
    X, Y, Z = x[..., 0], x[..., 1], x[..., 2]
    ep2 = E2 / (1 - E2)
    p = np.hypot(X, Y)
    beta = np.arctan2(Z, (1 - F) * p)
    for _ in range(8):
        lat = np.arctan2(Z + ep2 * B * np.sin(beta) ** 3, p - E2 * A * np.cos(beta) ** 3)
        beta = np.arctan2((1 - F) * np.sin(lat), np.cos(lat))
    N = A / np.sqrt(1 - E2 * np.sin(lat) ** 2)
    h = p * np.cos(lat) + (Z + E2 * N * np.sin(lat)) * np.sin(lat) - N
    return np.degrees(lat), np.degrees(np.arctan2(Y, X)), h


def test_constants_and_published_reference_point():
    assert WGS84_A == A and abs(WGS84_B - 6356752.314245) < 1e-6
    # EPSG Guidance Note 7-2, method 9602 worked example (WGS84): 53d48'33.82"N 2d07'46.38"E, h 73 m
    lat = 53 + 48 / 60 + 33.82 / 3600
    lon = 2 + 7 / 60 + 46.38 / 3600
    x = geodetic_to_ecef(lat, lon, 73.0)
    np.testing.assert_allclose(x, [3771793.968, 140253.342, 5124304.349], atol=1e-3)
    la, lo, h = ecef_to_geodetic(np.array([3771793.968, 140253.342, 5124304.349]))
    assert abs(la - lat) < 1e-8 and abs(lo - lon) < 1e-8 and abs(h - 73.0) < 1e-3


def test_axes_poles_and_the_ellipsoid_surface():
    np.testing.assert_allclose(geodetic_to_ecef(0.0, 0.0, 0.0), [A, 0, 0], atol=1e-9)
    np.testing.assert_allclose(geodetic_to_ecef(0.0, 90.0, 100.0), [0, A + 100, 0], atol=1e-8)
    np.testing.assert_allclose(geodetic_to_ecef(-90.0, 0.0, 0.0), [0, 0, -B], atol=1e-8)
    for z in (B, -B - 250.0):  # on the polar axis
        la, lo, h = ecef_to_geodetic(np.array([0.0, 0.0, z]))
        assert la == math.copysign(90.0, z) and abs(h - (abs(z) - B)) < 1e-8
    la, lo, h = ecef_to_geodetic(np.array([0.0, -(A + 5.0), 0.0]))  # on the equator
    assert la == 0.0 and lo == -90.0 and abs(h - 5.0) < 1e-8
    # height 0 lies on the ellipsoid; the latitude is the angle of the normal (x/a^2, z/b^2);
    # height moves the point along that normal
    for lat in (10.0, 47.3769, 80.0):
        x0 = geodetic_to_ecef(lat, 0.0, 0.0)
        assert abs(x0[0] ** 2 / A**2 + x0[2] ** 2 / B**2 - 1) < 1e-14
        assert abs(math.degrees(math.atan2(x0[2] / B**2, x0[0] / A**2)) - lat) < 1e-12
        n = np.array([math.cos(math.radians(lat)), 0.0, math.sin(math.radians(lat))])
        np.testing.assert_allclose(geodetic_to_ecef(lat, 0.0, 408.0) - x0, 408.0 * n, atol=1e-8)


@settings(max_examples=300, deadline=None)
@given(st.floats(-90, 90), st.floats(-180, 180), st.floats(-11000, 1e5))
def test_geodetic_ecef_round_trip(lat, lon, h):
    x = geodetic_to_ecef(lat, lon, h)
    la, lo, hh = ecef_to_geodetic(x)
    assert np.abs(geodetic_to_ecef(la, lo, hh) - x).max() < ROUND_TRIP_M
    assert abs(hh - h) < ROUND_TRIP_M and abs(la - lat) < 1e-12
    if abs(lat) < 89.999:  # longitude is undefined at the poles
        assert abs(((lo - lon + 180) % 360) - 180) < 1e-11


def test_vectorised_and_against_an_independent_inverse():
    rng = np.random.default_rng(0)
    lat = rng.uniform(-90, 90, (50, 40))
    lon = rng.uniform(-180, 180, (50, 40))
    h = rng.uniform(-500, 9000, (50, 40))
    x = geodetic_to_ecef(lat, lon, h)
    assert x.shape == (50, 40, 3)
    la, lo, hh = ecef_to_geodetic(x)
    assert la.shape == lo.shape == hh.shape == (50, 40)
    la2, lo2, hh2 = _bowring(x)
    assert np.abs(la - la2).max() < 1e-12 and np.abs(hh - hh2).max() < ROUND_TRIP_M
    np.testing.assert_array_equal(lo, lo2)
    # one point at a time gives the same as the batch
    for i, j in ((0, 0), (13, 27), (49, 39)):
        assert np.array_equal(geodetic_to_ecef(lat[i, j], lon[i, j], h[i, j]), x[i, j])
        assert ecef_to_geodetic(x[i, j])[2] == hh[i, j]


def test_enu_frame_is_east_north_up():
    for lat0, lon0 in ((40.4406, -79.9959), (-33.86, 151.21), (0.0, 0.0), (89.5, 10.0)):
        R = R_ecef_enu(lat0, lon0)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-15)
        assert abs(np.linalg.det(R) - 1.0) < 1e-15
        # up is the ellipsoid normal; north points to increasing latitude, east to increasing longitude
        x0 = geodetic_to_ecef(lat0, lon0, 0.0)
        np.testing.assert_allclose(geodetic_to_ecef(lat0, lon0, 1.0) - x0, R[:, 2], atol=1e-8)
        dn = geodetic_to_ecef(lat0 + 1e-6, lon0, 0.0) - x0
        de = geodetic_to_ecef(lat0, lon0 + 1e-6, 0.0) - x0
        assert dn @ R[:, 1] / np.linalg.norm(dn) > 1 - 1e-9 and de @ R[:, 0] / np.linalg.norm(de) > 1 - 1e-9


@settings(max_examples=100, deadline=None)
@given(
    st.floats(-89.0, 89.0), st.floats(-180, 180), st.floats(-400, 4000),
    st.lists(st.floats(-20000, 20000), min_size=3, max_size=3),
)
def test_enu_round_trip(lat0, lon0, h0, p):
    p = np.array(p)
    p[2] /= 20.0  # pipes run near the tangent plane
    lat, lon, h = enu_to_geodetic(p, lat0, lon0, h0)
    assert np.abs(geodetic_to_enu(lat, lon, h, lat0, lon0, h0) - p).max() < ROUND_TRIP_M


def test_enu_distances_match_the_meridian_arc_and_the_parallel():
    lat0, lon0, h0 = 45.0, 7.0, 0.0
    # 1 km north: the meridian arc length M(lat) dlat with M = a (1 - e2) / (1 - e2 sin^2)^1.5
    lat, lon, h = enu_to_geodetic(np.array([[0.0, 1000.0, 0.0], [1000.0, 0.0, 0.0]]), lat0, lon0, h0)
    s2 = math.sin(math.radians(lat0)) ** 2
    M = A * (1 - E2) / (1 - E2 * s2) ** 1.5
    N = A / math.sqrt(1 - E2 * s2)
    assert abs(math.radians(lat[0] - lat0) * M - 1000.0) < 1e-3 and abs(lon[0] - lon0) < 1e-12
    assert abs(math.radians(lon[1] - lon0) * N * math.cos(math.radians(lat0)) - 1000.0) < 1e-3
    # leaving the tangent plane: 1 km east rises above the curved ellipsoid by ~ d^2 / (2 N)
    assert abs(h[1] - 1000.0**2 / (2 * N)) < 1e-3
    np.testing.assert_allclose(geodetic_to_enu(lat0, lon0, h0, lat0, lon0, h0), 0.0, atol=1e-9)
