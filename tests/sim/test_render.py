"""Rendered camera frames and LiDAR scans, checked against the true wall geometry."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from pipeodo.core.camera import FisheyeCamera
from pipeodo.core.config import apply_overrides
from pipeodo.core.lie import se3_from_Rp, so3_exp
from pipeodo.services.sim.camera_render import CameraRenderer
from pipeodo.services.sim.lidar_render import LidarRenderer
from pipeodo.services.sim.scenario import load_scenario
from pipeodo.services.sim.world import PipeWorld


def _pose(world, s, dy=0.0, dz=-0.03, tilt=(0.0, 0.0, 0.0)):
    """T_WB at chainage s, offset (dy, dz) in the pipe frame, body = pipe frame rotated by tilt."""
    c, R = world.centreline(np.array([s]))
    R_WB = R[0] @ so3_exp(np.array(tilt))
    return se3_from_Rp(R_WB, c[0] + R[0] @ np.array([0.0, dy, dz]))


@pytest.fixture(scope="module")
def gas():
    sc = load_scenario("gas-main-500ft")
    return sc, PipeWorld.from_scenario(sc)


def _ring_points_from_image(img, robot, T_WB):
    """Find the stripe peak per angular ray (from the principal point), triangulate with the plane."""
    cam = FisheyeCamera.from_config(robot.camera)
    red = img[..., 2].astype(np.float64)
    angles = np.radians(np.arange(0.0, 360.0, 1.5))
    radii = np.arange(5.0, 400.0, 0.25)
    u = cam.cx + np.cos(angles)[:, None] * radii
    v = cam.cy + np.sin(angles)[:, None] * radii
    prof = map_coordinates(red, [v, u], order=1, mode="constant", cval=0.0)
    pts = []
    for k in range(len(angles)):
        i = int(np.argmax(prof[k]))
        if prof[k, i] < 80:
            continue
        lo, hi = max(i - 16, 0), min(i + 17, prof.shape[1])
        seg = prof[k, lo:hi]
        wgt = np.clip(seg - 0.2 * seg.max(), 0.0, None)
        r = np.sum(wgt * radii[lo:hi]) / np.sum(wgt)
        pts.append([cam.cx + np.cos(angles[k]) * r, cam.cy + np.sin(angles[k]) * r])
    uv = np.array(pts)
    rays = cam.unproject(uv)
    n = np.array(robot.laser.normal_C)
    p_C = rays * (robot.laser.offset_m / (rays @ n))[:, None]
    T_WC = T_WB @ robot.camera.T_BC.matrix()
    return p_C @ T_WC[:3, :3].T + T_WC[:3, 3]


@pytest.mark.parametrize(
    "name, s, tilt",
    [("straight-12in", 10.0, (0.02, -0.03, 0.05)), ("elbows-12in", 20.2, (0.0, 0.0, 0.0)),
     ("gas-main-500ft", 102.34, (0.0, 0.02, 0.0)), ("stormwater-18in", 8.1, (0.01, 0.0, 0.0))],
)
def test_laser_ring_triangulates_onto_the_true_wall(name, s, tilt):
    sc = load_scenario(name)
    w = PipeWorld.from_scenario(sc)
    T = _pose(w, s, dy=0.01, tilt=tilt)
    img = CameraRenderer(w, sc.robot).render(1.0, T, "profile")
    P = _ring_points_from_image(img, sc.robot, T)
    assert len(P) > 200
    s_h, rho, phi = w.pipe_coords(P)
    err = rho - w.radius(s_h, phi)
    assert np.sqrt(np.mean(err**2)) < 3e-4
    assert np.max(np.abs(err)) < 2e-3


def test_ring_meets_the_bump_where_the_wall_is_lower(gas):
    sc, w = gas
    cr = CameraRenderer(w, sc.robot)
    T = _pose(w, 102.47 - 0.25)  # laser plane 0.15 m ahead of a camera 0.10 m ahead of B: at the bump
    h, P = cr.ring_points_W(T)
    s_h, rho, phi = w.pipe_coords(P[h.surface == 1])
    assert np.max(np.abs(rho - w.radius(s_h, phi))) < 1e-5
    assert rho.min() < np.median(rho) - 0.015  # the 19 mm bump shows in the ring


def test_lidar_points_lie_on_the_wall_within_their_noise(gas):
    sc, w = gas
    lr = LidarRenderer(w, sc.robot)
    T = _pose(w, 100.0, dy=0.005, tilt=(0.01, 0.02, -0.01))
    pts = lr.render(T, np.random.default_rng(0))
    assert pts.dtype == np.float32 and pts.shape[1] == 3 and len(pts) > 0.9 * lr.rays_L.shape[0]
    T_WL = T @ sc.robot.lidar.T_BL.matrix()
    P = pts.astype(np.float64) @ T_WL[:3, :3].T + T_WL[:3, 3]
    s_h, rho, phi = w.pipe_coords(P)
    err = rho - w.radius(s_h, phi)
    sigma = sc.robot.lidar.range_noise_m
    # range noise is along the ray; the radial part is at most that (float32 rounding aside)
    assert np.sqrt(np.mean(err**2)) < sigma
    assert np.max(np.abs(err)) < 5 * sigma
    r = np.linalg.norm(pts, axis=1)
    assert r.min() >= sc.robot.lidar.range_min_m and r.max() <= sc.robot.lidar.range_max_m


def test_lidar_drops_returns_on_water():
    sc = load_scenario("stormwater-18in")
    w = PipeWorld.from_scenario(sc)
    T = _pose(w, 14.0, dz=-0.08)
    keep_all = apply_overrides(sc.robot, ["lidar.water_dropout_probability=0.0"])
    drop_all = apply_overrides(sc.robot, ["lidar.water_dropout_probability=1.0"])
    n_all = len(LidarRenderer(w, keep_all).render(T, np.random.default_rng(1)))
    n_dry = len(LidarRenderer(w, drop_all).render(T, np.random.default_rng(1)))
    lr = LidarRenderer(w, keep_all)
    T_WL = lr.T_WL(T)
    h = w.raycast(T_WL[:3, 3], lr.rays_L @ T_WL[:3, :3].T, t_max=10.0)
    in_range = (h.range_m > keep_all.lidar.range_min_m) & (h.range_m < keep_all.lidar.range_max_m)
    n_water = np.count_nonzero((h.surface == 2) & in_range)
    assert n_water > 100
    assert abs((n_all - n_dry) - n_water) <= 0.01 * n_water + 5


def test_visual_frames_fog_lowers_contrast(gas):
    sc, w = gas
    clear = PipeWorld.from_environment(sc.environment.model_copy(update={"fog": []}), seed=sc.seed)
    T = _pose(w, 66.0)
    foggy_img = CameraRenderer(w, sc.robot).render(1.0, T, "visual")
    clear_img = CameraRenderer(clear, sc.robot).render(1.0, T, "visual")
    assert foggy_img.shape == (480, 640, 3) and foggy_img.dtype == np.uint8
    g_f = cv2.cvtColor(foggy_img, cv2.COLOR_BGR2GRAY).astype(float)
    g_c = cv2.cvtColor(clear_img, cv2.COLOR_BGR2GRAY).astype(float)
    assert g_f.std() < 0.5 * g_c.std()
    lap = lambda g: np.abs(cv2.Laplacian(g, cv2.CV_64F)).mean()  # noqa: E731
    assert lap(g_f) < 0.5 * lap(g_c)


def test_rendering_is_deterministic_per_seed(gas):
    sc, w = gas
    T = _pose(w, 30.0)
    a = CameraRenderer(w, sc.robot).render(2.0, T, "visual")
    b = CameraRenderer(w, sc.robot).render(2.0, T, "visual")
    assert np.array_equal(a, b)
    other = PipeWorld.from_environment(sc.environment, seed=sc.seed + 1)
    c = CameraRenderer(other, sc.robot).render(2.0, T, "visual")
    assert not np.array_equal(a, c)
    p1 = CameraRenderer(w, sc.robot).render(2.0, T, "profile")
    p2 = CameraRenderer(w, sc.robot).render(2.0, T, "profile")
    assert np.array_equal(p1, p2)


def test_cast_iron_has_corners_and_the_painted_duct_few():
    strong = {}
    for name in ("gas-main-500ft", "duct-90"):
        sc = load_scenario(name)
        w = PipeWorld.from_scenario(sc)
        img = CameraRenderer(w, sc.robot).render(1.0, _pose(w, 4.0), "visual")
        gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        # Shi-Tomasi corner strength (what KLT tracks), absolute: pixels of clear corners
        strong[name] = int(np.count_nonzero(cv2.cornerMinEigenVal(gray, 5) > 1e-3))
    assert strong["gas-main-500ft"] > 500
    assert strong["duct-90"] < 0.1 * strong["gas-main-500ft"]


def test_visual_frame_is_lit_by_the_leds(gas):
    sc, w = gas
    img = CameraRenderer(w, sc.robot).render(1.0, _pose(w, 40.0), "visual")
    g = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(float)
    H, W = g.shape
    # the near wall (image periphery, inside the lens circle) is brighter than the far pipe (centre)
    centre = g[H // 2 - 20: H // 2 + 20, W // 2 - 20: W // 2 + 20].mean()
    ring = np.r_[g[H // 2 - 10: H // 2 + 10, 30:80].ravel(), g[H // 2 - 10: H // 2 + 10, W - 80: W - 30].ravel()]
    assert ring.mean() > 3 * centre + 10
    # beyond 90 deg from the optical axis (image corners) the LEDs light nothing; deep inside no daylight
    assert max(g[:8, :8].mean(), g[-8:, -8:].mean()) < 6


def _true_flow_residual(w, robot, cr, T0, T1):
    """Median |KLT - true flow| (px) of Shi-Tomasi features tracked from frame T0 to frame T1.

    The true flow comes from geometry: each feature's ray is cast onto the true wall at T0 and
    the wall point is projected with the fisheye model at T1."""
    a = cr.render(1.0, T0, "visual")
    b = cr.render(1.0 + 1 / 30, T1, "visual")
    ga, gb = (cv2.cvtColor(x, cv2.COLOR_BGR2GRAY) for x in (a, b))
    p0 = cv2.goodFeaturesToTrack(ga, 400, 0.01, 8)
    p1, st, _ = cv2.calcOpticalFlowPyrLK(ga, gb, p0, None, winSize=(21, 21), maxLevel=3,
                                         criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-3))
    cam = FisheyeCamera.from_config(robot.camera)
    uv0 = p0.reshape(-1, 2).astype(np.float64)
    T_WC0, T_WC1 = T0 @ robot.camera.T_BC.matrix(), T1 @ robot.camera.T_BC.matrix()
    D = cam.unproject(uv0) @ T_WC0[:3, :3].T
    h = w.raycast(T_WC0[:3, 3], D)
    ok = (st.ravel() == 1) & (h.surface == 1)
    P = T_WC0[:3, 3] + D[ok] * h.range_m[ok, None]
    uv1, vis = cam.project((P - T_WC1[:3, 3]) @ T_WC1[:3, :3])
    res = np.linalg.norm(p1.reshape(-1, 2)[ok][vis] - uv1[vis], axis=1)
    flow = np.linalg.norm(uv1[vis] - uv0[ok][vis], axis=1)
    return res, flow


@pytest.mark.parametrize("s", [40.0, 120.0])
def test_texture_stays_on_the_wall_klt_follows_the_true_flow(gas, s):
    sc, w = gas
    cr = CameraRenderer(w, sc.robot)
    T0 = _pose(w, s, dy=0.01)
    T1 = _pose(w, s + 0.004, dy=0.01, tilt=(0.002, 0.0, 0.0))  # 4 mm forward, 2 mrad roll
    res, flow = _true_flow_residual(w, sc.robot, cr, T0, T1)
    assert len(res) > 200
    assert np.median(flow) > 2.0  # a motion KLT has to follow, not a still image
    assert np.median(res) < 0.15


def test_coarse_wall_coordinates_interpolate_to_sub_005_px(gas):
    """(s, phi) bilinear from the coarse grid, mapped back to the image: < 0.05 px median, at
    wall pixels (the texture is sampled there, so this is how far it can slide)."""
    sc, w = gas
    cr = CameraRenderer(w, sc.robot)
    T = _pose(w, 40.0, dy=0.01)
    T_WC = cr.T_WC(T)
    hc, wc = cr.coarse_shape
    h = cr._coarse(T_WC)
    S = h.s.reshape(hc, wc)
    PH = np.unwrap(h.phi.reshape(hc, wc), axis=1)
    ok = (h.surface == 1).reshape(hc, wc)
    rng = np.random.default_rng(3)
    F = cr.F
    u = rng.uniform(F, cr.W - F - 1, 4000)
    v = rng.uniform(F, cr.H - F - 1, 4000)
    x = (u + 0.5) / F - 0.5
    y = (v + 0.5) / F - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    good = ok[y0, x0] & ok[y0 + 1, x0] & ok[y0, x0 + 1] & ok[y0 + 1, x0 + 1]
    ph4 = np.stack([PH[y0, x0], PH[y0, x0 + 1], PH[y0 + 1, x0], PH[y0 + 1, x0 + 1]])
    good &= np.ptp(ph4, axis=0) < 0.5  # not across the unwrap seam
    wx, wy = x - x0, y - y0
    bil = lambda A: (A[y0, x0] * (1 - wx) * (1 - wy) + A[y0, x0 + 1] * wx * (1 - wy)  # noqa: E731
                     + A[y0 + 1, x0] * (1 - wx) * wy + A[y0 + 1, x0 + 1] * wx * wy)
    s_i, ph_i = bil(S)[good], bil(PH)[good]
    P = w.wall_point(s_i, ph_i)
    uv, vis = cr.camera.project((P - T_WC[:3, 3]) @ T_WC[:3, :3])
    err = np.linalg.norm(uv[vis] - np.stack([u[good], v[good]], axis=1)[vis], axis=1)
    assert vis.sum() > 2000
    assert np.median(err) < 0.05
