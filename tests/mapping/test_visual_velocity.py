"""Visual velocity: exact synthetic correspondences, and KLT on ray-cast textured-pipe frames."""

import cv2
import numpy as np
import pytest
from mapping_synth import default_camera

from mapping.klt import KltParams, KltTracker, to_gray
from mapping.visual_velocity import WallCylinder, estimate_body_velocity, estimate_translation
from pipeodo.core.config import RobotDescription
from pipeodo.core.errors import PipeodoError
from pipeodo.core.lie import se3_from_Rp, se3_inverse, so3_exp

R_PIPE = 0.1524
TEX_RES = 1e-3  # texture pixel on the wall, m
AXIS_W = np.array([1.0, 0.0, 0.0])  # world: pipe axis along x_W through the origin


def _texture(rng, length_m=3.0):
    h, w = int(length_m / TEX_RES), int(round(2 * np.pi * R_PIPE / TEX_RES))
    fine = cv2.GaussianBlur(rng.normal(0, 1, (h, w)).astype(np.float32), (0, 0), 1.5)
    coarse = cv2.GaussianBlur(rng.normal(0, 1, (h, w)).astype(np.float32), (0, 0), 6.0)
    t = fine / fine.std() + 0.7 * coarse / coarse.std()
    return np.clip(128 + 45 * t, 0, 255).astype(np.float32)


def render_visual(cam, tex, T_WC):
    """Ray-cast an LED-lit frame of the textured straight pipe, 2x2 supersampled."""
    v, u = np.mgrid[0 : cam.height, 0 : cam.width].astype(np.float64)
    R, o = T_WC[:3, :3], T_WC[:3, 3]
    acc = np.zeros((cam.height, cam.width), np.float64)
    for du, dv in ((-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25)):
        rays = cam.unproject(np.stack([u + du, v + dv], axis=-1)) @ R.T
        rp = rays - (rays @ AXIS_W)[..., None] * AXIS_W
        op = o - (o @ AXIS_W) * AXIS_W
        A = (rp * rp).sum(-1)
        B = 2 * (rp @ op)
        C = op @ op - R_PIPE**2
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (-B + np.sqrt(np.maximum(B * B - 4 * A * C, 0))) / (2 * A)
        t = np.where(A > 1e-9, t, np.inf)
        hit = o + np.where(np.isfinite(t), t, 0)[..., None] * rays
        s = hit[..., 0]
        arc = R_PIPE * (np.arctan2(hit[..., 2], hit[..., 1]) + np.pi)
        val = cv2.remap(
            tex,
            (arc / TEX_RES).astype(np.float32),
            (s / TEX_RES).astype(np.float32),
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_WRAP,
        )
        led = np.clip((0.25 / np.where(np.isfinite(t), t, 1e9)) ** 2, 0, 1.0)
        acc += np.where(np.isfinite(t) & (s < tex.shape[0] * TEX_RES), val * led, 0.0)
    return np.clip(acc / 4, 0, 255).astype(np.uint8)


def _motion():
    robot = RobotDescription()
    T_BC = robot.camera.T_BC.matrix()
    T_WB0 = se3_from_Rp(so3_exp([0.02, -0.015, 0.01]), [0.0, 0.012, -0.008])
    dt = 1 / 30
    T_B0B1 = se3_from_Rp(so3_exp([0.004, -0.003, 0.006]), [0.010, 0.0008, -0.0005])  # 0.3 m/s
    return T_BC, T_WB0, T_B0B1, dt


def _wall_B(T_WB0):
    T_BW = se3_inverse(T_WB0)
    return WallCylinder.make(T_BW[:3, 3], T_BW[:3, :3] @ AXIS_W, R_PIPE)


def test_exact_correspondences_with_outliers():
    cam = default_camera(k=(0.02, -0.01, 0.003, -0.0005))
    rng = np.random.default_rng(2)
    wall = WallCylinder.make([0.01, -0.02, 0.0], [0.02, 0.0, 1.0], R_PIPE)
    R = so3_exp([0.01, -0.02, 0.005])
    t = np.array([0.002, -0.001, 0.012])
    uv0 = rng.uniform([20, 20], [620, 460], (300, 2))
    r0 = cam.unproject(uv0)
    X = wall.range_along(r0)[:, None] * r0
    X1 = (X - t) @ R  # R^T (X - t)
    uv1, ok = cam.project(X1)
    uv0, uv1 = uv0[ok], uv1[ok]
    bad = rng.random(len(uv1)) < 0.2
    uv1[bad] += rng.choice([-1, 1], (bad.sum(), 2)) * rng.uniform(5, 15, (bad.sum(), 2))
    est = estimate_translation(uv0, uv1, cam, wall, R, max_depth_m=10.0, rng=rng)
    assert np.allclose(est.t_C0, t, atol=1e-7)
    assert est.inliers[bad].mean() < 0.1 and est.inliers[~bad].mean() > 0.9


def test_velocity_from_rendered_frames_within_3pct():
    cam = default_camera()
    rng = np.random.default_rng(11)
    tex = _texture(rng)
    T_BC, T_WB0, T_B0B1, dt = _motion()
    img0 = render_visual(cam, tex, T_WB0 @ T_BC)
    img1 = render_visual(cam, tex, T_WB0 @ T_B0B1 @ T_BC)
    trk = KltTracker(KltParams(max_corners=400))
    assert trk.step(img0) is None
    pair = trk.step(img1)
    assert len(pair.uv0) > 100
    vv = estimate_body_velocity(pair.uv0, pair.uv1, dt, cam, _wall_B(T_WB0), T_BC, T_B0B1[:3, :3])
    v_true = T_B0B1[:3, 3] / dt
    err = np.linalg.norm(vv.v_B - v_true)
    assert err < 0.03 * np.linalg.norm(v_true)
    # the covariance is of the right size: the error is within ~4 sigma along every axis
    z = np.linalg.solve(np.linalg.cholesky(vv.cov), vv.v_B - v_true)
    assert np.linalg.norm(z) < 4 * np.sqrt(3)
    assert vv.translation.n_used > 50
    # a 1 % wall-scale uncertainty adds (0.01 v)^2 along the motion
    vv2 = estimate_body_velocity(
        pair.uv0, pair.uv1, dt, cam, _wall_B(T_WB0), T_BC, T_B0B1[:3, :3], depth_scale_sigma=0.01
    )
    v_cam_B = T_BC[:3, :3] @ vv.translation.t_C0 / dt  # the part of v_B that scales with depth
    assert np.allclose(vv2.cov - vv.cov, 1e-4 * np.outer(v_cam_B, v_cam_B), atol=1e-12)


def test_wrong_rotation_is_not_silently_absorbed():
    """Without gyro compensation the fit residual grows: the rotation must be handed in."""
    cam = default_camera()
    rng = np.random.default_rng(11)
    tex = _texture(rng)
    T_BC, T_WB0, T_B0B1, dt = _motion()
    img0 = render_visual(cam, tex, T_WB0 @ T_BC)
    img1 = render_visual(cam, tex, T_WB0 @ T_B0B1 @ T_BC)
    trk = KltTracker()
    trk.step(img0)
    pair = trk.step(img1)
    good = estimate_body_velocity(pair.uv0, pair.uv1, dt, cam, _wall_B(T_WB0), T_BC, T_B0B1[:3, :3])
    bad = estimate_body_velocity(pair.uv0, pair.uv1, dt, cam, _wall_B(T_WB0), T_BC, np.eye(3), ransac_threshold_px=20)
    assert bad.translation.rms_rad > 3 * good.translation.rms_rad


def test_errors():
    cam = default_camera()
    wall = WallCylinder.make([0, 0, 0], [0, 0, 1], R_PIPE)
    with pytest.raises(PipeodoError, match="must have the same shape"):
        estimate_translation(np.zeros((5, 2)), np.zeros((4, 2)), cam, wall, np.eye(3))
    with pytest.raises(PipeodoError, match="positive radius"):
        WallCylinder.make([0, 0, 0], [0, 0, 0], R_PIPE)
    with pytest.raises(PipeodoError, match="time between frames must be positive"):
        estimate_body_velocity(np.zeros((5, 2)), np.zeros((5, 2)), 0.0, cam, wall, np.eye(4), np.eye(3))
    with pytest.raises(PipeodoError, match="expected an"):
        to_gray(np.zeros((4, 4, 2)))
    assert estimate_translation(np.zeros((3, 2)), np.zeros((3, 2)), cam, wall, np.eye(3)) is None


def test_photometric_refinement_under_gain_change():
    """A shifted frame with a brightness ramp (LEDs, vignetting): refinement recovers the shift."""
    from mapping.klt import detect_corners, refine_photometric, track

    rng = np.random.default_rng(4)
    base = cv2.GaussianBlur(rng.normal(0, 1, (240, 320)).astype(np.float32), (0, 0), 2.0)
    base = 100 + 30 * base / base.std()
    shift = np.array([2.3, -1.7])
    M = np.float32([[1, 0, shift[0]], [0, 1, shift[1]]])
    moved = cv2.warpAffine(base, M, (320, 240), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    v, u = np.mgrid[0:240, 0:320]
    gain = 1.0 + 0.25 * (u / 320.0) + 0.1 * (v / 240.0)  # smooth illumination change
    g0 = np.clip(base, 0, 255).astype(np.uint8)
    g1 = np.clip(gain * moved + 5, 0, 255).astype(np.uint8)
    p0 = detect_corners(g0)
    p0 = p0[(p0[:, 0] > 20) & (p0[:, 0] < 300) & (p0[:, 1] > 20) & (p0[:, 1] < 220)]
    p1, ok = track(g0, g1, p0)
    lk_err = np.median(np.linalg.norm(p1[ok] - p0[ok] - shift, axis=1))
    q1, good = refine_photometric(g0, g1, p0[ok], p1[ok])
    ref_err = np.median(np.linalg.norm(q1[good] - p0[ok][good] - shift, axis=1))
    assert good.mean() > 0.9
    assert ref_err < 0.08 and ref_err < 0.5 * lk_err  # LK alone: ~0.22 px here


def test_wall_from_ring_matches_the_true_cylinder():
    from mapping_synth import dist_to_cylinder, ring_on_cylinder

    from mapping.circle_fit import fit_ring
    from mapping.ring_triangulate import LaserPlane
    from mapping.visual_velocity import wall_from_ring

    robot = RobotDescription()
    T_BC = robot.camera.T_BC.matrix()
    plane = LaserPlane.from_config(robot.laser)
    # pipe axis in B: forward, tilted 6 deg up and 2 deg left, passing 8 mm beside B
    d_B = np.array([np.cos(0.1047), 0.035, np.sin(0.1047)])
    d_B /= np.linalg.norm(d_B)
    c_B = np.array([0.0, 0.008, -0.004])
    R_CB, t_CB = T_BC[:3, :3].T, -T_BC[:3, :3].T @ T_BC[:3, 3]
    phi = np.linspace(0, 2 * np.pi, 360, endpoint=False)
    ring_C = ring_on_cylinder(R_CB @ c_B + t_CB, R_CB @ d_B, R_PIPE, plane.normal_C, plane.offset_m, phi)
    fit = fit_ring(plane.to_plane(ring_C))
    # one ring leaves the sign of the tilt open: the hint (the estimator's axis, 3 deg off) picks it
    hint = so3_exp([0.0, 0.0, np.radians(3.0)]) @ d_B
    wall = wall_from_ring(fit, plane, T_BC, axis_hint_B=hint)
    assert np.degrees(np.arccos(wall.axis @ d_B)) < 0.1
    mirror = wall_from_ring(fit, plane, T_BC, axis_hint_B=so3_exp([0.0, np.radians(12), 0.0]) @ d_B)
    assert np.degrees(np.arccos(mirror.axis @ d_B)) > 10.0  # the other candidate
    assert abs(wall.radius - R_PIPE * (1 + 1 / d_B[0]) / 2) < 1e-5  # half the mean diameter (+0.47 mm here)
    probe = np.array([[0.5, 0.0, 0.0], [1.0, 0.1, 0.0]])  # points on the true axis' neighbourhood
    q = probe - wall.point
    on_axis = wall.point + (q @ wall.axis)[:, None] * wall.axis
    assert np.abs(dist_to_cylinder(on_axis, c_B, d_B, 0.0)).max() < 1e-3


def test_patch_mean_correction_round_trip():
    """A tracker reports a patch's Gaussian-weighted mean motion: modelling it recovers t exactly.

    uv1 is made the way a window-matching tracker sees it (mean of the reprojected patch, by
    the same five-point rule); with ``patch_sigma_px`` the translation comes back to 1e-7 m,
    without it the speed reads short (the wall expands past the camera).
    """
    from mapping.visual_velocity import _patch_mean_offset

    cam = default_camera()
    rng = np.random.default_rng(5)
    wall = WallCylinder.make([0.0, 0.01, 0.0], [0.0, 0.0, 1.0], R_PIPE)
    R = so3_exp([0.003, -0.002, 0.004])
    t = np.array([0.0005, -0.0003, 0.008])
    uv0 = rng.uniform([20, 20], [620, 460], (400, 2))
    r0 = cam.unproject(uv0)
    d = wall.range_along(r0)
    keep = np.isfinite(d) & (d < 1.5)
    uv0, r0, d = uv0[keep], r0[keep], d[keep]
    uv1, ok = cam.project((d[:, None] * r0 - t) @ R)
    sigma = 8.0
    uv1 = uv1 + _patch_mean_offset(uv0, t, cam, wall, R, sigma)
    uv0, uv1 = uv0[ok], uv1[ok]
    with_model = estimate_translation(uv0, uv1, cam, wall, R, patch_sigma_px=sigma, ransac_threshold_px=3.0)
    without = estimate_translation(uv0, uv1, cam, wall, R, ransac_threshold_px=3.0)
    assert np.linalg.norm(with_model.t_C0 - t) < 1e-6
    assert abs(without.t_C0[2] / t[2] - 1) > 10 * abs(with_model.t_C0[2] / t[2] - 1)


def test_photometric_refinement_under_a_changing_gain_gradient():
    """The LEDs' brightness gradient across a patch changes between frames: the refined tracks
    land where they land on the same frames without any lighting change (gain + bias alone:
    0.056 px median, 0.13 px p90 apart here; LK alone 0.12 px off)."""
    from mapping.klt import detect_corners, refine_photometric, track

    def frames(amp0, amp1):
        rng = np.random.default_rng(7)
        base = cv2.GaussianBlur(rng.normal(0, 1, (240, 320)).astype(np.float32), (0, 0), 1.5)
        base = 110 + 35 * base / base.std()
        M = np.float32([[1, 0, 1.6], [0, 1, 0.9]])
        v, u = np.mgrid[0:240, 0:320].astype(np.float32)
        g0 = base * (1.0 + 0.5 * amp0 * np.sin(u / 25.0) * np.cos(v / 31.0))  # frame 0 lit one way
        g1 = cv2.warpAffine(base, M, (320, 240), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
        g1 = g1 * (1.0 + 0.5 * amp1 * np.cos(u / 19.0) * np.sin(v / 23.0)) + 4  # frame 1 another
        return [np.clip(g, 0, 255).astype(np.uint8) for g in (g0, g1)]

    a0, a1 = frames(0.0, 0.0)
    b0, b1 = frames(0.4, 0.6)
    p0 = detect_corners(a0)
    p0 = p0[(p0[:, 0] > 20) & (p0[:, 0] < 300) & (p0[:, 1] > 20) & (p0[:, 1] < 220)]
    pa, oka = track(a0, a1, p0)
    pb, okb = track(b0, b1, p0)
    ok = oka & okb
    qa, ga = refine_photometric(a0, a1, p0[ok], pa[ok])
    qb, gb = refine_photometric(b0, b1, p0[ok], pb[ok])
    good = ga & gb
    assert good.mean() > 0.9
    d = np.linalg.norm(qb[good] - qa[good], axis=1)
    assert np.median(d) < 0.02 and np.percentile(d, 90) < 0.04
    qa2, ga2 = refine_photometric(a0, a1, p0[ok], pa[ok], gradients=False)  # the gain + bias model moves them
    qb2, gb2 = refine_photometric(b0, b1, p0[ok], pb[ok], gradients=False)
    assert np.median(np.linalg.norm(qb2[ga2 & gb2] - qa2[ga2 & gb2], axis=1)) > 2 * np.median(d)


def test_axis_from_ring_chord():
    from mapping.visual_velocity import axis_from_ring_chord
    from pipeodo.core.lie import se3_from_Rp

    axis_W = np.array([1.0, 0.02, -0.01]) / np.linalg.norm([1.0, 0.02, -0.01])
    T_WB0 = se3_from_Rp(so3_exp([0.01, 0.02, -0.03]), [0.0, 0.004, -0.002])
    T_WB1 = se3_from_Rp(so3_exp([0.015, 0.018, -0.02]), 0.2 * axis_W + [0.0, 0.005, -0.001])
    c_W = [np.zeros(3) + 0.05 * axis_W, 0.25 * axis_W]  # where the axis crosses each laser plane
    c_B = [se3_inverse(T)[:3, :3] @ c + se3_inverse(T)[:3, 3] for T, c in zip((T_WB0, T_WB1), c_W)]
    T01 = se3_inverse(T_WB0) @ T_WB1
    a_B1 = axis_from_ring_chord(c_B[0], c_B[1], T01, [1.0, 0, 0], 0.05)
    assert np.allclose(a_B1, T_WB1[:3, :3].T @ axis_W, atol=1e-12)
    assert np.allclose(axis_from_ring_chord(c_B[0], c_B[1], T01, [-1.0, 0, 0], 0.05), -a_B1)
    assert axis_from_ring_chord(c_B[0], c_B[1], T01, [1.0, 0, 0], 0.5) is None  # a stop: chord too short
    assert axis_from_ring_chord(c_B[0], c_B[1], T01, [0.0, 1.0, 0], 0.05) is None  # 90 deg off the hint
