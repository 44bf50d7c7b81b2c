"""Wheel odometry as the speed sensor: the scaled, lever-armed twist residual, slip bursts, the speed
scale state, the NHC and straight-pipe steps at the twist rate, and an honest list of what was fused."""

import numpy as np
import pytest

from fusion.estimator import BASE_SENSORS, Estimator
from fusion.models.wheel_speed_scale import predicted_twist, residual, twist_params
from fusion.state import Layout, new_nominal
from pipeodo.core.config import RobotDescription, apply_overrides
from pipeodo.core.lie import so3_exp
from ground_run import T0_NS, make_ground_run  # tests/fusion/ground_run.py (pytest puts this directory on sys.path)

SEEDS = (1, 2, 3)


@pytest.fixture(scope="module")
def robot():
    return RobotDescription()


def _run(robot, run, sensors, twists=True):
    est = Estimator(robot, sensors=sensors)
    for m in run.measurements(twists=twists):
        est.feed(m)
    est.flush()
    return est


def test_twist_residual_is_zero_at_the_truth_with_lever_arm_and_scale():
    L = Layout(n_encoders=1, wheel_scale=True)
    x = new_nominal(L)
    R_WB = so3_exp(np.array([0.1, -0.2, 0.7]))
    v_W = np.array([0.3, -0.1, 0.05])
    b_g = np.array([0.01, -0.02, 0.005])
    x[L.nominal_R] = R_WB.ravel()
    x[L.nominal_v] = v_W
    x[L.nominal_b_g] = b_g
    x[L.nominal_wheel_scale] = 0.97
    T_BO = np.eye(4)
    T_BO[:3, :3] = so3_exp(np.array([0.0, 0.0, -np.pi / 2]))
    T_BO[:3, 3] = [0.3, -0.2, -0.52]
    w_B = np.array([0.05, 0.2, -0.4])  # bias-corrected rate
    v_O = T_BO[:3, :3].T @ (R_WB.T @ v_W + np.cross(w_B, T_BO[:3, 3])) / 0.97
    p = twist_params(L.nominal_wheel_scale, T_BO, w_B)
    X0 = np.zeros((3, L.dim))
    np.testing.assert_allclose(residual(x, X0, v_O, p), 0.0, atol=1e-14)
    np.testing.assert_allclose(predicted_twist(x, L.dim, p), v_O, atol=1e-14)
    # a bias error of a sigma point changes the lever-arm term; a scale error scales the twist
    X1 = np.zeros((1, L.dim))
    X1[0, L.b_g] = [0.0, 0.0, 0.1]
    w1 = w_B - np.array([0.0, 0.0, 0.1])
    v1 = T_BO[:3, :3].T @ (R_WB.T @ v_W + np.cross(w1, T_BO[:3, 3])) / 0.97
    np.testing.assert_allclose(residual(x, X1, v1, p), 0.0, atol=1e-14)
    X1[0] = 0.0
    X1[0, L.wheel_scale_index] = 0.03
    np.testing.assert_allclose(residual(x, X1, v_O * 0.97, p), 0.0, atol=1e-14)
    # without a scale state (params[0] = -1) h is v_O itself
    np.testing.assert_allclose(residual(x, X0, v_O * 0.97, twist_params(-1, T_BO, w_B)), 0.0, atol=1e-14)


def test_layout_with_the_wheel_scale_round_trips():
    from fusion.state import plus, state_minus

    L = Layout(n_encoders=2, n_clones=1, accel_scale=True, wheel_scale=True)
    assert L.dim == 15 + 3 + 6 + 3 and L.names()[17] == "scale_wheel_odometry" and L.names()[18] == "clone0_theta_x"
    x = new_nominal(L)
    assert x[L.nominal_wheel_scale] == 1.0
    dx = np.random.default_rng(0).normal(0, 0.01, L.dim)
    np.testing.assert_allclose(state_minus(plus(x, dx, L), x, L), dx, atol=1e-12)


def _final_error(est, run):
    t, p, _ = est.trajectory_arrays()
    i = run.index((t[-1] - T0_NS) * 1e-9 - 1e-6)
    return float(np.linalg.norm(p[-1, :2] - run.p_W[i, :2]))


def test_slip_bursts_are_flagged_and_not_fused(robot):
    sensors = ("imu", "wheel_odometry", "zupt", "nonholonomic")
    for seed in SEEDS:
        run = make_ground_run(robot, seed=seed, stops=(), slip=((12.0, 14.0),), slip_fraction=0.5)
        est = _run(robot, run, sensors)
        s = est.stats()
        slips = [iv for iv in s["intervals"] if iv["source"] == "wheel_odometry" and iv["cause"] == "slip"]
        assert slips and all(11.9 < iv["t0_s"] < 14.1 and iv["t1_s"] < 15.2 for iv in slips), slips
        assert s["rejected"]["wheel_odometry:slip"] >= 5
        # a 2-s burst of 50 % slip at 0.3 m/s is 0.3 m if fused; the IMU carries the speed through it
        clean = _run(robot, make_ground_run(robot, seed=seed, stops=()), sensors)
        assert _final_error(est, run) < _final_error(clean, run) + 0.05


def test_speed_scale_state_is_estimated_and_in_the_summary(robot):
    for seed in SEEDS:
        run = make_ground_run(robot, seed=seed, stops=((18.0, 22.0),), wheel_scale_error=0.03)
        est = _run(robot, run, ("imu", "wheel_odometry", "zupt"))
        st = est.stats()["state"]
        truth = 1.0 / 1.03
        sig = st["sigma_wheel_odometry_scale"]
        assert sig < robot.wheel_odometry.scale_prior_sigma
        assert abs(st["wheel_odometry_scale"] - truth) < 3.0 * sig, (st["wheel_odometry_scale"], sig)
    # no state without the sensor fused, nor with a zero prior (the reported scale is then trusted)
    assert not Estimator(robot, sensors=("imu", "zupt")).layout.wheel_scale
    r0 = apply_overrides(robot, ["wheel_odometry.scale_prior_sigma=0"])
    assert not Estimator(r0, sensors=("imu", "wheel_odometry")).layout.wheel_scale


def test_stats_fused_lists_only_models_that_ran(robot):
    """Every base sensor allowed, but only IMU and twists in the log: no encoder, and no NHC (the fused
    twist's own lateral components carry it)."""
    run = make_ground_run(robot, seed=1, stops=((18.0, 28.0),))
    s = _run(robot, run, BASE_SENSORS).stats()
    assert {"wheel_odometry", "zupt", "zaru"} <= set(s["fused_models"])
    assert not any(m.startswith("encoder") for m in s["fused_models"]) and "nonholonomic" not in s["fused_models"]
    assert s["fused_models"] == sorted(s["fused"]) and all(v >= 1 for v in s["fused"].values())


def test_nhc_at_the_twist_rate_when_the_twist_does_not_carry_it(robot):
    run = make_ground_run(robot, seed=2, stops=((18.0, 28.0),))
    # the twist only as a witness: not fused, it triggers the NHC and the stillness updates
    s = _run(robot, run, ("imu", "zupt", "nonholonomic")).stats()
    assert "wheel_odometry" not in s["fused"] and s["fused"]["nonholonomic"] > 300 and s["stillness"]["twist"] > 20
    # a twist whose covariance says it does not measure sideways motion: fused, and the NHC too
    for k, m in enumerate(run.twists):
        run.twists[k] = type(m)(m.t_ns, m.v_B, m.w_B, np.diag([2.5e-5, 1e3, 1e3, 1e-4, 1e-4, 1e-4]))
    s = _run(robot, run, ("imu", "wheel_odometry", "zupt", "nonholonomic")).stats()
    assert s["fused"]["wheel_odometry"] > 300 and s["fused"]["nonholonomic"] > 300


def test_straight_pipe_steps_on_twists_without_encoders(robot):
    run = make_ground_run(robot, seed=3, stops=(), turns="none")
    s = _run(robot, run, ("imu", "wheel_odometry", "zupt", "nonholonomic", "straight_pipe")).stats()
    assert s["fused"].get("straight_pipe", 0) > 20


def test_late_twists_within_the_lag_give_the_same_trajectory(robot):
    """Twists arriving up to 0.2 s late rewind and replay: stillness, slip and scale states come back
    with the snapshots (the run has a stop and a slip burst)."""
    run = make_ground_run(robot, 34.0, seed=4, stops=((18.0, 26.0),), slip=((10.0, 11.0),))
    ms = run.measurements()
    sensors = ("imu", "wheel_odometry", "zupt", "nonholonomic")
    ref = Estimator(robot, sensors=sensors)
    for m in ms:
        ref.feed(m)
    ref.flush()
    rng = np.random.default_rng(0)
    delay = np.array([0.0 if isinstance(m, type(run.imu[0])) else rng.uniform(0, 0.8 * robot.filter.max_lag_s)
                      for m in ms]) * 1e9
    arrival = np.array([m.t_ns for m in ms]) + delay
    est = Estimator(robot, sensors=sensors)
    for i in np.argsort(arrival, kind="stable"):
        est.feed(ms[i])
    est.flush()
    t0, p0, q0 = ref.trajectory_arrays()
    t1, p1, q1 = est.trajectory_arrays()
    np.testing.assert_array_equal(t0, t1)
    np.testing.assert_allclose(p1, p0, atol=1e-9)
    np.testing.assert_allclose(q1, q0, atol=1e-9)
    s0, s1 = ref.stats(), est.stats()
    assert s1["rewinds"] > 0 and s1["fused"] == s0["fused"] and s1["stillness"] == s0["stillness"]
    assert s1["intervals"] == s0["intervals"]
    assert s0["rejected"].get("wheel_odometry:slip", 0) > 0 and s0["stillness"]["twist"] > 0


def test_twists_of_a_rotated_offset_frame_are_read_through_T_BO(robot):
    """Twists of a frame O yawed -90 deg, 0.3 m beside and 0.5 m above B: with T_BO in the robot the
    track is as good as with twists of B; ignoring T_BO is far worse (the lever arm in turns, the axes)."""
    from pipeodo.core.config import Extrinsic

    q = (np.cos(-np.pi / 4), 0.0, 0.0, np.sin(-np.pi / 4))
    ext = Extrinsic(translation_m=(0.0, 0.3, 0.5), quat_wxyz=q)
    r_o = robot.model_copy(update={"wheel_odometry": robot.wheel_odometry.model_copy(update={"T_BO": ext})})
    sensors = ("imu", "wheel_odometry", "zupt", "nonholonomic")
    for seed in SEEDS:
        kw = dict(seed=seed, stops=((18.0, 24.0),), turn_rate=0.3)
        run_b = make_ground_run(robot, **kw)
        run_o = make_ground_run(robot, **kw, T_BO=ext.matrix())
        e_b = _final_error(_run(robot, run_b, sensors), run_b)
        e_o = _final_error(_run(r_o, run_o, sensors), run_o)
        assert e_o < 1.2 * e_b + 0.02, (seed, e_o, e_b)
    assert _final_error(_run(robot, run_o, sensors), run_o) > 3.0 * e_b
