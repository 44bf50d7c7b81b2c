"""RANSAC cylinder fit on synthetic LiDAR-like clouds with outliers; regularity in an elbow."""

import numpy as np
import pytest
from mapping_synth import cylinder_cloud, orthonormal, torus_cloud

from mapping.cylinder_fit import crop_range, estimate_normals, fit_cylinder, voxel_downsample
from pipeodo.core.errors import PipeodoError

R_PIPE = 0.1524


def _straight(rng, n=7000, outlier_frac=0.3, tilt_deg=3.0):
    t = np.radians(tilt_deg)
    d = np.array([np.sin(t), 0.3 * np.sin(t), np.cos(t)])
    d /= np.linalg.norm(d)
    c = np.array([0.02, -0.03, 0.0])
    n_out = int(n * outlier_frac)
    wall = cylinder_cloud(rng, n - n_out, c, d, R_PIPE, (0.4, 5.0), 0.004)
    # outliers: returns from dust, spray and fog inside the pipe (5/6) and multipath beyond the wall
    # (1/6), in the pipe's own coordinates, then placed around the true axis
    _, u, w = orthonormal(d)
    rho = np.where(
        rng.random(n_out) < 5 / 6,
        R_PIPE * np.sqrt(rng.random(n_out)) * 0.85,
        rng.uniform(R_PIPE + 0.03, R_PIPE + 0.3, n_out),
    )
    phi = rng.uniform(0, 2 * np.pi, n_out)
    s = rng.uniform(0.4, 5.0, n_out)
    out = c + s[:, None] * d + rho[:, None] * (np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * w)
    return np.vstack([wall, out]), c, d


def test_voxel_downsample_centroids():
    p = np.array([[0.01, 0.01, 0.01], [0.03, 0.01, 0.01], [0.51, 0.5, 0.5], [0.53, 0.52, 0.5]])
    v = voxel_downsample(p, 0.1)
    v = v[np.argsort(v[:, 0])]
    assert np.allclose(v, [[0.02, 0.01, 0.01], [0.52, 0.51, 0.5]])


def test_crop_and_normals():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(100, 3)) * [1, 1, 0.0]
    p[:, 2] = 1.0
    assert len(crop_range(p, 0.4, 1.2)) == np.sum(np.linalg.norm(p, axis=1) <= 1.2)
    n = estimate_normals(p, 10)
    assert np.allclose(np.abs(n[:, 2]), 1.0)
    with pytest.raises(PipeodoError, match=r"expected an \(N, 3\) point cloud"):
        crop_range(np.zeros((5, 2)))


@pytest.mark.parametrize("seed", [1, 2])
def test_cylinder_with_30pct_outliers(seed):
    rng = np.random.default_rng(seed)
    P, c, d = _straight(rng)
    fit = fit_cylinder(P, seed=seed)
    assert fit is not None
    ang = np.degrees(np.arccos(min(abs(fit.axis @ d), 1.0)))
    assert ang < 0.5
    assert abs(fit.radius - R_PIPE) < 2e-3
    # the fitted axis passes through the true axis: lateral offset of the sensor
    q = fit.point - c
    assert np.linalg.norm(q - (q @ d) * d) < 3e-3
    assert fit.axis @ np.array([0, 0, 1.0]) > 0
    assert 0.6 < fit.regularity < 0.8
    assert fit.axis_sigma_rad < np.radians(0.5)
    assert fit.origin_inside and fit.n_input == len(P)


def test_transformed_to_body_frame():
    from pipeodo.core.config import RobotDescription

    rng = np.random.default_rng(5)
    P, c, d = _straight(rng)
    T_BL = RobotDescription().lidar.T_BL.matrix()
    fit_L = fit_cylinder(P)
    fit_B = fit_L.transformed(T_BL)
    P_B = P @ T_BL[:3, :3].T + T_BL[:3, 3]
    fit_B2 = fit_cylinder(P_B, crop_min_m=0.0, crop_max_m=100.0)
    assert abs(abs(fit_B.axis @ fit_B2.axis) - 1) < 1e-6
    assert np.allclose(fit_B.axis, T_BL[:3, :3] @ fit_L.axis)
    assert np.isclose(fit_B.axis @ [1.0, 0, 0], fit_L.axis @ [0, 0, 1.0])  # L looks along x_B
    q = fit_B.point - fit_B2.point
    assert np.linalg.norm(q - (q @ fit_B.axis) * fit_B.axis) < 1e-3
    assert abs(fit_B.point @ fit_B.axis) < 1e-12


def test_covariance_is_consistent_over_many_clouds():
    """Monte Carlo: the tilt/offset errors match cov_tilt_offset (NEES near 4)."""
    d = np.array([0.03, -0.02, 1.0])
    d /= np.linalg.norm(d)
    c = np.array([0.02, -0.01, 0.0])
    B = np.stack(orthonormal(d)[1:], axis=1)
    nees = []
    for seed in range(30):
        rng = np.random.default_rng(100 + seed)
        P = cylinder_cloud(rng, 3000, c, d, R_PIPE, (0.4, 4.0), 0.004)
        fit = fit_cylinder(P, seed=seed)
        e_tilt = B.T @ (fit.axis - d)
        e_off = B.T @ (fit.offset_from_axis() - (-(c - (c @ d) * d)))
        e = np.concatenate([e_tilt, e_off])
        nees.append(e @ np.linalg.solve(fit.cov_tilt_offset(B), e))
    assert 2.0 < np.mean(nees) < 8.0


@pytest.mark.parametrize("bend_over_d", [3.0, 5.0])
def test_regularity_drops_in_an_elbow(bend_over_d):
    # 90 deg long-radius bends (3D, 5D); a tight 1.5D elbow alone gives R ~ 0.53 (see module doc)
    rng = np.random.default_rng(3)
    P = torus_cloud(rng, 7000, bend_radius=bend_over_d * 2 * R_PIPE, tube_radius=R_PIPE, angle=np.pi / 2, noise=0.004)
    P = P + [0, 0, 0.3]  # the elbow starts 0.3 m ahead of the sensor
    fit = fit_cylinder(P)
    assert fit is None or fit.regularity < 0.5
    rng = np.random.default_rng(4)
    P2, _, _ = _straight(rng, outlier_frac=0.0)
    assert fit_cylinder(P2).regularity > 0.9


def test_too_small_cloud_gives_none():
    assert fit_cylinder(np.random.default_rng(0).normal(size=(20, 3))) is None


def test_pipe_beyond_a_tight_bend_is_flagged_as_another_pipe():
    # inside a tight elbow the crop removes the near bend wall; what is left is the straight
    # after the bend, whose axis passes beside the sensor
    rng = np.random.default_rng(6)
    d = np.array([-0.9, 0.0, 0.42])
    d /= np.linalg.norm(d)
    P = cylinder_cloud(rng, 3000, np.array([-0.25, 0.0, 0.5]), d, R_PIPE, (0.0, 3.0), 0.004)
    fit = fit_cylinder(P)
    assert fit.regularity > 0.9 and not fit.origin_inside
