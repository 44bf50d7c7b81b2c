"""Crawler truth: derivatives consistent with numerical differentiation, profile, slip."""

from __future__ import annotations

import numpy as np
import pytest

from pipeodo.core.lie import so3_log
from pipeodo.services.sim.motion import simulate_motion
from pipeodo.services.sim.scenario import load_scenario, scenario_from_toml
from pipeodo.services.sim.world import PipeWorld

CALM = """
name = "calm"
[mission]
cruise_speed_m_s = 0.2
accel_limit_m_s2 = 0.08
start_chainage_m = 0.5
distance_m = 8.0
stops = [{ at_m = 4.5, duration_s = 2.0 }]
[environment]
[[environment.segments]]
kind = "straight"
length_m = 5.0
[[environment.segments]]
kind = "elbow"
angle_deg = 90.0
[[environment.segments]]
kind = "straight"
length_m = 5.0
[crawler]
roll_wobble_deg = 0.0
vibration_m = 0.0
vibration_rad = 0.0
speed_ripple = 0.0
jerks_per_min = 0.0
[[robot.encoders]]
[robot.encoders.sim]
slip_bursts_per_100m = 0.0
"""


@pytest.fixture(scope="module")
def elbows():
    sc = load_scenario("elbows-12in")
    w = PipeWorld.from_scenario(sc)
    return sc, w, simulate_motion(sc, w, rng=np.random.default_rng(7), duration_s=160.0)


def test_samples_at_the_imu_rate(elbows):
    sc, _, tr = elbows
    assert np.allclose(np.diff(tr.t_s), 1.0 / sc.robot.imu.rate_hz)
    assert tr.t_s[0] == 0.0 and tr.duration_s == pytest.approx(160.0)
    n = tr.t_s.size
    assert tr.R_WB.shape == (n, 3, 3) and tr.w_B.shape == (n, 3) and tr.slipping.dtype == bool


def test_derivatives_agree_with_numerical_differentiation(elbows):
    _, _, tr = elbows
    h = 1e-4
    for t in (3.0, 47.3, 101.0, 110.55, 150.0):  # cruising, elbows, ramps
        ts = t + h * np.arange(-2, 3)
        R, p, v, a, w = tr.state_at(ts)
        v_fd = (p[3] - p[1]) / (2 * h)
        a_fd = (v[3] - v[1]) / (2 * h)
        w_fd = so3_log(R[1].T @ R[3]) / (2 * h)
        assert np.max(np.abs(v_fd - v[2])) < 1e-6 * max(1.0, np.abs(v[2]).max()) + 1e-7
        assert np.max(np.abs(a_fd - a[2])) < 1e-4
        assert np.max(np.abs(w_fd - w[2])) < 1e-5
        # the sampled arrays are the same splines
    i = 3000
    assert np.allclose(tr.state_at(tr.t_s[i])[4], tr.w_B[i]) and np.allclose(tr.pose_at(tr.t_s[i])[:3, 3], tr.p_WB[i])


def test_imu_rate_finite_differences_within_truncation(elbows):
    _, _, tr = elbows
    dt = tr.t_s[1] - tr.t_s[0]
    v_fd = (tr.p_WB[2:] - tr.p_WB[:-2]) / (2 * dt)
    assert np.sqrt(np.mean((v_fd - tr.v_W[1:-1]) ** 2)) < 2e-4
    w_fd = so3_log(np.swapaxes(tr.R_WB[:-1], 1, 2) @ tr.R_WB[1:]) / dt
    assert np.sqrt(np.mean((w_fd - 0.5 * (tr.w_B[1:] + tr.w_B[:-1])) ** 2)) < 5e-3


def test_starts_at_rest_and_rides_near_the_invert(elbows):
    sc, w, tr = elbows
    rest = tr.t_s < sc.mission.start_rest_s - 0.05
    assert np.max(np.abs(tr.v_W[rest])) < 1e-9 and np.max(np.abs(tr.w_B[rest])) < 1e-9
    s, rho, phi = w.pipe_coords(tr.p_WB)
    off = sc.crawler.axis_offset_m
    assert np.max(np.abs(rho - off)) < 1e-3
    # toward the invert, within the roll wander
    dphi = np.angle(np.exp(1j * (phi - w.invert_angle(s))))
    assert np.max(np.abs(dphi)) < np.radians(3 * sc.crawler.roll_wander_deg)
    # body z points up toward the axis: roughly against gravity
    assert np.min(tr.R_WB[:, 2, 2]) > 0.6


def test_calm_profile_respects_limits_stops_and_distance():
    sc = scenario_from_toml(CALM, "calm")
    w = PipeWorld.from_scenario(sc)
    tr = simulate_motion(sc, w, rng=np.random.default_rng(1))
    s_dot = tr._s_spline(tr.t_s, 1)
    s_ddot = tr._s_spline(tr.t_s, 2)
    assert s_dot.max() <= 0.2 + 1e-3
    assert np.abs(s_ddot).max() <= 0.08 * (1 + 1e-2)
    assert tr.s_m[-1] == pytest.approx(8.5, abs=1e-6)
    # parked at the stop chainage for its duration
    at_stop = (np.abs(tr.s_m - 4.5) < 1e-4) & np.concatenate([[False], np.diff(tr.s_m) == 0.0])
    assert np.ptp(tr.t_s[at_stop]) == pytest.approx(2.0, abs=0.011)
    # wheel distance without slip = the body's travel along its forward axis
    path = np.sum(np.linalg.norm(np.diff(tr.p_WB, axis=0), axis=1))
    assert tr.wheel_distance_m[-1] == pytest.approx(path, rel=1e-4)
    assert not tr.slipping.any()


def test_slip_bursts_bound_the_wheel_excess():
    sc = scenario_from_toml(CALM.replace("slip_bursts_per_100m = 0.0", "slip_bursts_per_100m = 60.0"), "slip")
    w = PipeWorld.from_scenario(sc)
    tr = simulate_motion(sc, w, rng=np.random.default_rng(2))
    path = np.sum(np.linalg.norm(np.diff(tr.p_WB, axis=0), axis=1))
    es = sc.robot.encoders[0].sim
    excess = tr.wheel_distance_m[-1] - path
    assert tr.slipping.any()
    assert 0.0 < excess
    # each burst adds at most slip_fraction * speed * duration
    n_bursts = np.count_nonzero(np.diff(tr.slipping.astype(int)) == 1) + int(tr.slipping[0])
    assert excess <= n_bursts * es.slip_fraction * 0.2 * es.slip_burst_duration_s + 1e-6


def test_reverse_drives_backwards_toward_the_entry():
    text = CALM.replace("start_chainage_m = 0.5", 'start_chainage_m = 10.0\ndirection = "reverse"').replace(
        "stops = [{ at_m = 4.5, duration_s = 2.0 }]", ""
    )
    sc = scenario_from_toml(text, "rev")
    w = PipeWorld.from_scenario(sc)
    tr = simulate_motion(sc, w, rng=np.random.default_rng(3))
    assert tr.s_m[-1] == pytest.approx(2.0, abs=1e-6)
    _, R_WP = w.centreline(tr.s_m)
    assert np.all(np.einsum("ni,ni->n", tr.R_WB[:, :, 0], R_WP[:, :, 0]) < -0.99)
    assert tr.wheel_distance_m[-1] > 7.9  # the wheel counts forward travel of the body


def test_same_seed_same_truth():
    sc = load_scenario("straight-12in")
    w = PipeWorld.from_scenario(sc)
    a = simulate_motion(sc, w, rng=np.random.default_rng(5), duration_s=20)
    b = simulate_motion(sc, w, rng=np.random.default_rng(5), duration_s=20)
    c = simulate_motion(sc, w, rng=np.random.default_rng(6), duration_s=20)
    assert np.array_equal(a.p_WB, b.p_WB) and np.array_equal(a.w_B, b.w_B)
    assert not np.array_equal(a.p_WB, c.p_WB)


def _hann_cdf(y, L):
    y = np.clip(y, -L / 2, L / 2)
    return (y + L / 2) / L + np.sin(2 * np.pi * y / L) / (2 * np.pi)


def test_turn_rate_ramps_smoothly_over_the_wheelbase_at_elbow_ends():
    """The rate about the bend axis is v kappa W(s), W the Hann-smoothed elbow indicator (no jump
    at the elbow ends, no spline overshoot), and the heading at the elbow midpoint is the pipe's."""
    from pipeodo.services.sim.motion import WHEELBASE_DEFAULT_M

    sc = scenario_from_toml(CALM, "calm")
    w = PipeWorld.from_scenario(sc)
    tr = simulate_motion(sc, w, rng=np.random.default_rng(1))
    el = w.elbows[0]
    k = el["index"]
    b_W = w.seg[k, 30:33]
    kappa = 1.0 / el["bend_radius_m"]
    L = WHEELBASE_DEFAULT_M
    w_W = np.einsum("nij,nj->ni", tr.R_WB, tr.w_B)
    rate_b = w_W @ b_W
    s_dot = tr._s_spline(tr.t_s, 1)
    expect = s_dot * kappa * (_hann_cdf(el["end_m"] - tr.s_m, L) - _hann_cdf(el["start_m"] - tr.s_m, L))
    near = np.abs(tr.s_m - el["chainage_m"]) < 0.5 * (el["end_m"] - el["start_m"]) + L
    assert near.sum() > 100
    # the path is shorter than the chainage by the corner cut (< 1e-3 relative), roll wander is about the tangent
    assert np.max(np.abs(rate_b[near] - expect[near])) < 2e-3 * kappa * 0.2 + 2e-4
    assert rate_b.max() <= 0.2 * kappa * 1.005
    # the turn rate changes at most as fast as the smoothed curvature allows: v^2 kappa max(k) = v^2 kappa 2 / L
    dt = tr.t_s[1] - tr.t_s[0]
    jerk = np.abs(np.diff(rate_b)) / dt
    assert jerk.max() <= 0.2**2 * kappa * 2.0 / L * 1.05 + 0.08 * kappa
    # elbow midpoint: the body heads along the pipe there (symmetry of the average)
    i = int(np.argmin(np.abs(tr.s_m - el["chainage_m"])))
    _, R_mid = w.centreline(np.array([tr.s_m[i]]))
    assert tr.R_WB[i, :, 0] @ R_mid[0, :, 0] > np.cos(1e-6)


def test_wheelbase_average_is_the_centreline_on_straights_and_cuts_bends_by_sigma2_over_2rb():
    from pipeodo.services.sim.motion import wheelbase_centreline

    sc = scenario_from_toml(CALM, "calm")
    w = PipeWorld.from_scenario(sc)
    el = w.elbows[0]
    L = 0.2
    s = np.array([1.0, 3.0, el["chainage_m"], el["end_m"] + 1.0])
    c_avg, R_avg = wheelbase_centreline(w, s, L)
    c, R = w.centreline(s)
    for i in (0, 1, 3):
        assert np.allclose(c_avg[i], c[i], atol=1e-12) and np.allclose(R_avg[i], R[i], atol=1e-12)
    sigma2 = L**2 * (1 / 12 - 1 / (2 * np.pi**2))
    rb = el["bend_radius_m"]
    assert np.linalg.norm(c_avg[2] - c[2]) == pytest.approx(sigma2 / (2 * rb), rel=0.01)
    assert np.allclose(R_avg[2], R[2], atol=1e-12)
    assert np.allclose(R_avg[2].T @ R_avg[2], np.eye(3), atol=1e-12)
