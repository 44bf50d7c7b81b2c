"""Ring extraction on ray-cast profiling frames: stripe -> pixels -> wall points on the true cylinder."""

import numpy as np
import pytest
from mapping_synth import default_camera, dist_to_cylinder, ray_cylinder

from mapping.circle_fit import fit_ring
from mapping.ring_extract import extract_ring, red_dominance
from mapping.ring_triangulate import LaserPlane, triangulate_ring
from pipeodo.core.errors import PipeodoError

R_PIPE = 0.1524


def render_profile(cam, c, d, plane, sheet_sigma_m=1.2e-3, peak=200.0, ambient=True, rng=None, water_y=None):
    """Ray-cast a profiling frame: laser sheet intensity from the wall point's distance to the plane."""
    rng = np.random.default_rng(0) if rng is None else rng
    rays = cam.pixel_rays()
    t = ray_cylinder(np.zeros(3), rays, c, d, R_PIPE)
    p = t[..., None] * rays
    if water_y is not None:  # flat water surface y_C = water_y (y down): hits before the wall
        tw = np.where(rays[..., 1] > 1e-6, water_y / np.maximum(rays[..., 1], 1e-6), np.inf)
        p = np.where((tw < t)[..., None], tw[..., None] * rays, p)
    dist = p @ plane.normal_C - plane.offset_m
    laser = peak * np.exp(-0.5 * (dist / sheet_sigma_m) ** 2)
    img = np.zeros(rays.shape[:2] + (3,))
    img[..., 2] += laser
    img[..., 1] += 0.15 * laser  # a real red laser bleeds a little into green
    img += 8.0  # dark wall
    if ambient:
        v, u = np.mgrid[0 : cam.height, 0 : cam.width]
        glow = 255.0 * np.exp(-((u - cam.cx) ** 2 + (v - cam.cy) ** 2) / (2 * 40.0**2))  # daylight at the pipe end
        img += glow[..., None]
        img[..., 2] += 12.0  # rust-coloured wall: mild red cast
    img += rng.normal(0, 2.0, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def _scene(tilt_deg=3.0):
    t = np.radians(tilt_deg)
    d = np.array([np.sin(t), 0.0, np.cos(t)])
    c = np.array([0.005, -0.008, 0.0])
    return c, d, LaserPlane.make((0, 0, 1), 0.15)


def test_red_dominance_ignores_white_light():
    img = np.zeros((4, 4, 3), np.uint8)
    img[0, 0] = (255, 255, 255)
    img[1, 1] = (10, 20, 200)
    D = red_dominance(img)
    assert D[0, 0] == 0 and D[1, 1] == 180 and D[2, 2] == 0 and D.dtype == np.uint8
    with pytest.raises(PipeodoError, match=r"expected an \(H, W, 3\) uint8 BGR profiling frame"):
        red_dominance(np.zeros((4, 4)))


@pytest.mark.parametrize("ambient", [False, True])
def test_extracted_ring_lands_on_true_cylinder(ambient):
    cam = default_camera()
    c, d, plane = _scene()
    img = render_profile(cam, c, d, plane, ambient=ambient)
    ring_px = extract_ring(img, (cam.cx, cam.cy))
    assert len(ring_px.uv) > 0.95 * 720
    ring = triangulate_ring(ring_px.uv, cam, plane)
    err = dist_to_cylinder(ring.points_C, c, d, R_PIPE)
    assert np.sqrt(np.mean(err**2)) < 3e-4
    fit = fit_ring(ring.plane_xy)
    assert abs(fit.diameter_m - 2 * R_PIPE) < 1e-3


def test_saturated_stripe_and_water_line():
    cam = default_camera()
    c, d, plane = _scene(0.0)
    img = render_profile(cam, c, d, plane, peak=600.0, water_y=0.12)  # clipped at 255: flat top
    ring_px = extract_ring(img, (cam.cx, cam.cy))
    ring = triangulate_ring(ring_px.uv, cam, plane)
    fit = fit_ring(ring.plane_xy)
    assert abs(fit.diameter_m - 2 * R_PIPE) < 1e-3
    on_water = ring.points_C[:, 1] > 0.119
    assert on_water.sum() > 20 and fit.inliers[on_water].mean() < 0.2


def test_no_laser_gives_no_points():
    cam = default_camera()
    c, d, plane = _scene()
    img = render_profile(cam, c, d, plane, peak=0.0)
    assert len(extract_ring(img, (cam.cx, cam.cy)).uv) == 0
