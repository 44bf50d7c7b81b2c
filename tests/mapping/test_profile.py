"""Profile along chainage: diameter, ovality, OOR and chainage from geometry (test_profile_synth)."""

import numpy as np
import pytest
from test_profile_synth import PipeSpec, make_pipe_run, wall_radius

from mapping.profile import (
    ProfileBuilder,
    chainage_at,
    compute_profile,
    diameter_function,
    harmonic_design,
    robust_harmonic_fit,
    ring_points_W,
    sector_medians,
)
from mapping.profile_types import ProfileError, RingObservation
from pipeodo.core.trajectory import Trajectory

D = 0.3048


@pytest.fixture(scope="module")
def run():
    return make_pipe_run(PipeSpec(start_m=98.0, end_m=108.0, stop_at_m=100.0, elbow_at_m=None))


@pytest.fixture(scope="module")
def profile(run):
    return compute_profile(run.rings, run.traj, D, start_chainage_m=98.0)


def test_ring_chainage_is_the_cross_section_ahead_of_the_body(run, profile):
    assert len(profile) == len(run.rings)
    assert np.abs(profile.chainage_m - run.ring_chainage_m).max() < 0.01


def test_mean_diameter_and_ovality_from_geometry(run, profile):
    s = profile.chainage_m
    outside = (s < 102.3) | (s > 106.2)  # dislocated section: 102.41 .. 106.07 m, bump at 105.47 m
    inside = (s > 102.5) & (s < 106.0) & ~((s > 105.4) & (s < 105.55))
    assert np.abs(profile.diameter_m[outside] - D).max() < 1e-3
    assert np.abs(profile.diameter_m[inside] - (D + 0.018)).max() < 1e-3
    # (Dmax - Dmin) / D_nom of the synthetic wall is 2 % outside the dislocated section
    assert np.abs(np.median(profile.ovality_pct[outside]) - 2.0) < 0.05
    assert np.abs(profile.ovality_pct[outside] - 2.0).max() < 0.3
    # the diameter with the largest value lies along the ovality angle (30 deg clockwise from crown)
    i = np.flatnonzero(outside)[10]
    theta, Dth = diameter_function(robust_harmonic_fit(profile.sector_angle_rad, profile.radius_grid_m[i : i + 1])[0])
    assert abs(np.degrees(theta[np.argmax(Dth[0])]) - 30.0) < 3.0


def test_bump_stays_in_the_residual_and_out_of_the_fit(profile):
    i = int(np.argmin(np.abs(profile.chainage_m - 105.47)))
    k = int(np.argmin(np.abs(profile.sector_angle_rad - np.radians(300.0 - 2.5))))
    assert profile.residual_grid_m[i].min() < -0.015
    assert np.argmin(profile.residual_grid_m[i]) in (k - 1, k, k + 1)
    assert abs(profile.diameter_m[i] - (D + 0.018)) < 1.5e-3  # the biweight left the bump out of r0


def test_oor_grid_is_the_percentage_deviation_from_nominal_radius(profile):
    r_nom = D / 2
    assert np.allclose(profile.oor_grid_pct, (profile.radius_grid_m - r_nom) / r_nom * 100, equal_nan=True)
    assert np.nanmax(np.abs(profile.oor_grid_pct)) == pytest.approx(np.nanmax(profile.oor_max_pct))


def test_ring_points_angle_is_clockwise_from_crown_looking_forward():
    # body at origin looking +x (W), left = +y, up = +z; a point on the right (-y) is 3 o'clock = 90 deg
    pts = np.array([[0.1, 0.0, 0.15], [0.1, -0.15, 0.0], [0.1, 0.0, -0.15], [0.1, 0.15, 0.0]])
    ring = RingObservation(1, pts, [0.1, 0.0, 0.0], 0.3)
    rp = ring_points_W(ring, np.eye(4), 0.16)
    assert np.allclose(np.degrees(rp.angle_rad), [0.0, 90.0, 180.0, 270.0])
    assert np.allclose(rp.radius_m, 0.15)
    assert np.allclose(rp.deviation_m, -0.01)
    assert np.allclose(rp.oor_pct(0.16), -0.01 / 0.16 * 100)


def test_sector_medians_and_harmonic_fit_recover_a_shifted_circle():
    theta = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    # circle of radius 0.15 whose centre is 2 mm up and 1 mm right of the assumed centre
    x = 0.15 * np.stack([np.cos(theta), np.sin(theta)], 1) + [0.002, 0.001]
    ang = np.mod(np.arctan2(x[:, 1], x[:, 0]), 2 * np.pi)
    r = np.linalg.norm(x, axis=1)
    grid = sector_medians(ang, r, 72)[None]
    coef, scale = robust_harmonic_fit((np.arange(72) + 0.5) * 2 * np.pi / 72, grid)
    assert coef[0, 0] == pytest.approx(0.15, abs=2e-5)
    assert coef[0, 1] == pytest.approx(0.002, abs=5e-5)  # cos term: the up shift
    assert coef[0, 2] == pytest.approx(0.001, abs=5e-5)  # sin term: the right shift
    assert harmonic_design(theta, 3).shape == (720, 7)


def test_chainage_thinning_ignores_jitter_at_a_stop():
    rng = np.random.default_rng(1)
    t = np.arange(0, 20, 0.01)
    x = np.clip(0.2 * t, 0, 1.0) + np.where(t > 10, 0.2 * (t - 10), 0)
    p = np.stack([x, np.zeros_like(x), np.zeros_like(x)], 1) + 5e-4 * rng.standard_normal((t.size, 3))
    q = np.tile([1.0, 0, 0, 0], (t.size, 1))
    traj = Trajectory(t, p, q)
    true_end = x[-1]
    raw = chainage_at(traj, [t[-1]])[0]
    thin = chainage_at(traj, [t[-1]], start_chainage_m=10.0, min_step_m=0.1)[0] - 10.0
    assert raw - true_end > 0.3  # jitter accumulates
    assert abs(thin - true_end) < 0.01


def test_errors_name_what_was_expected(run):
    with pytest.raises(ProfileError, match="no laser rings"):
        compute_profile([], run.traj, D)
    with pytest.raises(ProfileError, match="no ring time lies within the trajectory"):
        compute_profile([RingObservation(10**15, np.zeros((5, 3)), np.zeros(3), 0.3)], run.traj, D)
    with pytest.raises(ProfileError, match=r"points_B at t_ns=5: expected \(N, 3\)"):
        RingObservation(5, np.zeros((5, 2)), np.zeros(3), 0.3)
    with pytest.raises(ProfileError, match="nominal diameter"):
        ProfileBuilder(0.0)


def test_ovality_of_exact_ellipse():
    # ellipse semi-axes a, b: (Dmax - Dmin) / D = 2 (a - b) / D exactly
    a, b = 0.155, 0.150
    theta = (np.arange(72) + 0.5) * 2 * np.pi / 72
    r = a * b / np.sqrt((b * np.cos(theta)) ** 2 + (a * np.sin(theta)) ** 2)
    coef, _ = robust_harmonic_fit(theta, r[None], order=6)
    _, Dth = diameter_function(coef, 3600)
    assert Dth.max() == pytest.approx(2 * a, abs=2e-5)
    assert Dth.min() == pytest.approx(2 * b, abs=2e-5)
    assert wall_radius(PipeSpec(step_at_m=None, bump_at_m=None, ovality_pct=0.0), 1.0, 0.0) == pytest.approx(D / 2)
