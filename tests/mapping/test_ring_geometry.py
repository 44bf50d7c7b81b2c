"""Ring triangulation and circle/ellipse fits against exact cylinder-plane geometry."""

import numpy as np
import pytest
from mapping_synth import default_camera, dist_to_cylinder, ring_on_cylinder

from mapping.circle_fit import FitError, fit_circle_kasa, fit_circle_taubin, fit_ring
from mapping.ellipse_fit import conic_to_ellipse, fit_ellipse_direct
from mapping.ring_triangulate import LaserPlane, triangulate_ring
from pipeodo.core.config import LaserConfig, RobotDescription

R_PIPE = 0.1524  # 12-inch pipe


def _plane():
    return LaserPlane.from_config(LaserConfig())


def _tilted_ring(tilt_deg, lean_deg=30.0, offset=(0.004, -0.006), n=720):
    """Ring of a cylinder whose axis is tilted by tilt_deg from the plane normal (z_C)."""
    t, a = np.radians(tilt_deg), np.radians(lean_deg)
    d = np.array([np.sin(t) * np.cos(a), np.sin(t) * np.sin(a), np.cos(t)])
    c = np.array([offset[0], offset[1], 0.15])
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    pl = _plane()
    return ring_on_cylinder(c, d, R_PIPE, pl.normal_C, pl.offset_m, phi), c, d


def test_plane_basis_and_round_trip():
    pl = LaserPlane.make((0.1, -0.2, 1.0), 0.2)
    E = pl.basis_C
    assert np.allclose(E @ E.T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(E), 1.0)
    xy = np.random.default_rng(0).normal(size=(50, 2))
    p = pl.from_plane(xy)
    assert np.allclose(p @ pl.normal_C, 0.2)
    assert np.allclose(pl.to_plane(p), xy)


def test_triangulation_lands_on_cylinder_within_0p3mm():
    robot = RobotDescription()
    cam = default_camera(k=(0.02, -0.01, 0.003, -0.0005))
    pts, c, d = _tilted_ring(4.0)
    uv, valid = cam.project(pts)
    assert valid.all()
    rng = np.random.default_rng(1)
    uv_noisy = uv + rng.normal(0, 0.15, uv.shape)  # sub-pixel stripe localisation noise
    ring = triangulate_ring(uv_noisy, cam, _plane(), robot.camera.T_BC.matrix())
    assert len(ring.index) == len(uv)
    rms = np.sqrt(np.mean(dist_to_cylinder(ring.points_C, c, d, R_PIPE) ** 2))
    assert rms < 3e-4
    # noiseless pixels reproduce the points exactly
    exact = triangulate_ring(uv, cam, _plane())
    assert np.abs(exact.points_C - pts).max() < 1e-9
    # B frame: the camera looks along +x_B, so the ring lies ~0.15 m + 0.10 m ahead of B
    assert np.allclose(ring.points_B[:, 0].mean(), 0.25, atol=0.02)


def test_ray_parallel_to_plane_is_rejected():
    cam = default_camera()
    pl = LaserPlane.make((1.0, 0.0, 0.0), 0.1)  # plane x_C = 0.1: rays with x <= 0 never hit it
    ring = triangulate_ring(np.array([[100.0, 240.0], [500.0, 240.0]]), cam, pl)
    assert ring.index.tolist() == [1]
    assert np.isclose(ring.points_C[0, 0], 0.1)


def test_plane_rejects_zero_normal():
    from pipeodo.core.errors import ConfigError

    with pytest.raises(ConfigError, match="laser.normal_C"):
        LaserPlane.make((0, 0, 0), 0.1)


def test_algebraic_circles_exact_on_noiseless():
    phi = np.linspace(0, 2 * np.pi, 100, endpoint=False)
    xy = np.column_stack([0.01 + 0.15 * np.cos(phi), -0.02 + 0.15 * np.sin(phi)])
    for f in (fit_circle_kasa, fit_circle_taubin):
        c, r = f(xy)
        assert np.allclose(c, [0.01, -0.02], atol=1e-12) and np.isclose(r, 0.15, atol=1e-12)


def test_direct_ellipse_exact_on_noiseless():
    t = np.linspace(0, 2 * np.pi, 60, endpoint=False)
    a, b, th = 0.2, 0.15, 0.4
    x = a * np.cos(t) * np.cos(th) - b * np.sin(t) * np.sin(th) + 0.03
    y = a * np.cos(t) * np.sin(th) + b * np.sin(t) * np.cos(th) - 0.01
    c, a2, b2, th2 = conic_to_ellipse(fit_ellipse_direct(np.column_stack([x, y])))
    assert np.allclose(c, [0.03, -0.01], atol=1e-10)
    assert np.isclose(a2, a, atol=1e-10) and np.isclose(b2, b, atol=1e-10) and np.isclose(th2, th, atol=1e-9)


@pytest.mark.parametrize("tilt_deg", [0.0, 3.0, 8.0, 15.0])
def test_ring_fit_noiseless(tilt_deg):
    pts, c, d = _tilted_ring(tilt_deg)
    xy = _plane().to_plane(pts)
    fit = fit_ring(xy)
    assert fit is not None
    assert abs(fit.min_diameter_m - 2 * R_PIPE) < 1e-4  # exact at any tilt
    assert abs(fit.max_diameter_m - 2 * R_PIPE / np.cos(np.radians(tilt_deg))) < 1e-4
    assert np.isclose(fit.diameter_m, R_PIPE * (1 + 1 / np.cos(np.radians(tilt_deg))), atol=1e-4)
    assert np.allclose(fit.centre_xy, c[:2], atol=1e-5)
    if tilt_deg > 0:
        assert abs(np.degrees(fit.tilt_rad) - tilt_deg) < 0.2
        cand = _plane().directions_to_C(fit.axis_candidates())
        assert max(abs(cand @ d)) > np.cos(np.radians(0.2))
        assert np.allclose(_plane().from_plane(fit.centre_xy)[:2], c[:2], atol=1e-5)


def test_ring_fit_realistic_noise_and_outliers():
    rng = np.random.default_rng(3)
    tilt = 10.0
    pts, c, d = _tilted_ring(tilt)
    xy = _plane().to_plane(pts) + rng.normal(0, 2e-4, (len(pts), 2))
    # standing water: the bottom 15 % of the ring replaced by a water-line chord (y_C down = +e2)
    water = xy[:, 1] > 0.11
    xy[water, 1] = 0.11 + rng.normal(0, 2e-4, water.sum())
    # reflections: 5 % random points inside the pipe
    k = rng.choice(len(xy), len(xy) // 20, replace=False)
    xy[k] = rng.uniform(-0.12, 0.12, (len(k), 2))
    fit = fit_ring(xy, sigma_m=2e-4, rng=rng)
    assert fit is not None
    assert abs(fit.min_diameter_m - 2 * R_PIPE) < 1e-3
    assert abs(np.degrees(fit.tilt_rad) - tilt) < 0.2
    assert np.linalg.norm(fit.centre_xy - c[:2]) < 1e-3
    assert fit.inliers[water].mean() < 0.3 and fit.inliers[k].mean() < 0.2
    # covariance consistent with the error (within a loose factor, 1 ring)
    assert 0 < fit.diameter_sigma_m < 5e-4
    assert 0 < fit.tilt_sigma_rad < np.radians(0.5)


def test_diameter_sigma_is_consistent_over_many_rings():
    rng = np.random.default_rng(5)
    pts, _, _ = _tilted_ring(2.0)
    xy0 = _plane().to_plane(pts)
    true_mean = R_PIPE * (1 + 1 / np.cos(np.radians(2.0)))
    errs, sig = [], []
    for _ in range(40):
        fit = fit_ring(xy0 + rng.normal(0, 2e-4, xy0.shape), rng=rng)
        errs.append(fit.diameter_m - true_mean)
        sig.append(fit.diameter_sigma_m)
    z = np.array(errs) / np.array(sig)
    assert 0.5 < np.sqrt(np.mean(z**2)) < 2.0


def test_oval_pipe_mean_diameter_and_apparent_tilt():
    """An oval pipe seen square-on: a + b is its mean diameter; the ellipse 'tilt' is ovality."""
    phi = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    a, b = 0.1535, 0.1513  # 1.4 % ovality
    xy = np.column_stack([a * np.cos(phi) + 0.003, b * np.sin(phi)])
    fit = fit_ring(xy)
    assert abs(fit.diameter_m - (a + b)) < 1e-5
    assert abs(fit.min_diameter_m - 2 * b) < 1e-5 and abs(fit.max_diameter_m - 2 * a) < 1e-5
    assert np.degrees(fit.tilt_rad) > 9.0  # why the ellipse tilt is a round-pipe reading only


def test_ring_fit_errors_and_too_few_points():
    with pytest.raises(FitError, match=r"expected \(N, 2\)"):
        fit_ring(np.zeros((10, 3)))
    assert fit_ring(np.random.default_rng(0).normal(size=(10, 2))) is None
    assert fit_ring(np.zeros((0, 2))) is None  # no laser seen (fog, open pipe end)
    assert fit_ring(np.random.default_rng(0).normal(size=(200, 2))) is None  # no ring in noise
