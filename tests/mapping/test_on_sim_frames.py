"""The front-ends on the simulator's own frames and scans (pipeodo.services.sim), against its truth."""

import numpy as np
import pytest

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def sim():
    from pipeodo.services.sim.camera_render import CameraRenderer
    from pipeodo.services.sim.motion import simulate_motion
    from pipeodo.services.sim.scenario import load_scenario
    from pipeodo.services.sim.world import PipeWorld

    sc = load_scenario("straight-12in")
    world = PipeWorld.from_scenario(sc)
    truth = simulate_motion(sc, world, duration_s=10.0)
    return sc.robot, world, truth, CameraRenderer(world, sc.robot)


def test_ring_diameter_and_points_on_sim_profile_frame(sim):
    from mapping.circle_fit import fit_ring
    from mapping.ring_extract import extract_ring
    from mapping.ring_triangulate import LaserPlane, triangulate_ring
    from pipeodo.core.camera import FisheyeCamera

    robot, world, truth, rend = sim
    t = 8.0
    T_WB = truth.pose_at(t)
    cam = FisheyeCamera.from_config(robot.camera)
    plane = LaserPlane.from_config(robot.laser)
    T_BC = robot.camera.T_BC.matrix()
    px = extract_ring(rend.render(t, T_WB, "profile"), (cam.cx, cam.cy))
    ring = triangulate_ring(px.uv, cam, plane, T_BC)
    fit = fit_ring(ring.plane_xy, robot.laser.stripe_sigma_m)
    nominal = world.nominal_diameter(float(truth.chainage_at(t)))
    assert abs(fit.diameter_m - nominal) < 1e-3
    # every triangulated point lies on the true wall: distance from the centreline = true radius
    T_WC = T_WB @ T_BC
    p_W = ring.points_C @ T_WC[:3, :3].T + T_WC[:3, 3]
    s, rho, phi = world.pipe_coords(p_W)
    err = rho - world.radius(s, phi)
    assert np.sqrt(np.mean(err**2)) < 3e-4


def test_visual_speed_on_sim_visual_frames(sim):
    from mapping.klt import KltTracker
    from mapping.visual_velocity import WallCylinder, estimate_body_velocity
    from pipeodo.core.camera import FisheyeCamera
    from pipeodo.core.lie import se3_inverse

    robot, world, truth, rend = sim
    cam = FisheyeCamera.from_config(robot.camera)
    T_BC = robot.camera.T_BC.matrix()
    t, dt = 8.0, 1.0 / robot.camera.rate_hz
    T0, T1 = truth.pose_at(t), truth.pose_at(t + dt)
    trk = KltTracker()
    trk.step(rend.render(t, T0, "visual"))
    pair = trk.step(rend.render(t + dt, T1, "visual"))
    s = float(truth.chainage_at(t))
    p_c, R_WP = world.centreline(s)
    T_BW = se3_inverse(T0)
    wall = WallCylinder.make(T_BW[:3, :3] @ p_c + T_BW[:3, 3], T_BW[:3, :3] @ R_WP[:, 0], world.nominal_diameter(s) / 2)
    T01 = se3_inverse(T0) @ T1
    vv = estimate_body_velocity(pair.uv0, pair.uv1, dt, cam, wall, T_BC, T01[:3, :3])
    v_true = T01[:3, 3] / dt
    assert np.linalg.norm(vv.v_B - v_true) < 0.03 * np.linalg.norm(v_true)


def test_cylinder_on_sim_lidar_scan(sim):
    from mapping.cylinder_fit import fit_cylinder

    robot, world, truth, _ = sim
    L = robot.lidar
    az = np.radians(np.linspace(-L.fov_h_deg / 2, L.fov_h_deg / 2, L.cols))
    el = np.radians(np.linspace(-L.fov_v_deg / 2, L.fov_v_deg / 2, L.rows))
    A, E = np.meshgrid(az, el)
    rays = np.stack([np.tan(A), np.tan(E), np.ones_like(A)], -1).reshape(-1, 3)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    T_WL = truth.pose_at(8.0) @ L.T_BL.matrix()
    h = world.raycast(T_WL[:3, 3], rays @ T_WL[:3, :3].T)
    ok = h.surface > 0
    rng = np.random.default_rng(0)
    P = rays[ok] * (h.range_m[ok] + rng.normal(0, L.range_noise_m, ok.sum()))[:, None]
    fit = fit_cylinder(P)
    s = float(truth.chainage_at(8.0))
    assert abs(fit.radius - world.nominal_diameter(s) / 2) < 2e-3
    assert fit.regularity > 0.9 and fit.origin_inside
    _, R_WP = world.centreline(s)
    axis_W = T_WL[:3, :3] @ fit.axis
    assert np.degrees(np.arccos(abs(axis_W @ R_WP[:, 0]))) < 0.5


def test_visual_speed_unbiased_on_sim_elbows_frames():
    """Pipeline decoding (half-size JPEG) and tracking on elbows-12in's straight at 30-45 s, true
    wall: the forward speed's mean error over 6 pairs stays within 0.3 % (the gain + bias
    refinement read -0.9 % here, LK alone -9 %: tools/visual_speed_bias.py)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tools"))
    try:
        from visual_speed_bias import render_pairs, speed_errors
    finally:
        sys.path.pop(0)
    robot, pairs = render_pairs("elbows-12in", 30.0, 45.0, 6)
    err = speed_errors(robot, pairs)
    assert np.isfinite(err).all()
    assert abs(err.mean()) < 0.003
