"""The estimator on analytic trajectories: accuracy, order independence, bad input, API, NEES."""

import numpy as np
import pytest
from scipy.stats import chi2

from fusion.estimator import Estimator, EstimatorError
from fusion.init import ACCEL_BIAS_PRIOR_M_S2, rotation_from_gravity
from fusion.synthetic import make_run
from pipeodo.core.config import RobotDescription, apply_overrides
from pipeodo.core.lie import quat_wxyz_to_R, so3_exp, so3_log
from pipeodo.core.types import EncoderReading, ImuSample, PoseWithCovariance


@pytest.fixture(scope="module")
def robot():
    r = RobotDescription()
    q = r.encoders[0].metres_per_tick / np.sqrt(12.0)
    return apply_overrides(r, [f"encoders.0.distance_noise_m={1.5 * q:.3e}", "filter.nonholonomic_sigma_m_s=0.005"])


# the analytic S-curve is never straight: the straight-pipe constraint does not apply to it
CURVED = ("imu", "encoder", "wheel_odometry", "zupt", "nonholonomic")


def _run_est(robot, ms, **kw):
    kw.setdefault("sensors", CURVED)
    est = Estimator(robot, **kw)
    for m in ms:
        est.feed(m)
    est.flush()
    return est


def _pos_err(est, run):
    t, p, q = est.trajectory_arrays()
    i = np.searchsorted(run.t_ns, t)
    return p - run.p_WB[i], q, i


def test_rotation_from_gravity():
    R = so3_exp(np.array([0.2, -0.3, 0.0]))
    f = R.T @ np.array([0, 0, 9.80665])
    Rh = rotation_from_gravity(f)
    np.testing.assert_allclose(Rh.T @ [0, 0, 9.80665], f, atol=1e-9)


def test_tracks_analytic_trajectory(robot):
    run = make_run(robot, 30.0, seed=3, encoder_scale_error=0.0)
    est = _run_est(robot, run.measurements())
    err, q, i = _pos_err(est, run)
    assert np.all(np.isfinite(err))
    assert np.max(np.linalg.norm(err, axis=1)) < 0.05 * run.s_m[-1] + 0.02
    assert est.health.summary()["fused"]["encoder:wheel"] > 1300


def _shuffle_check(robot, imu_too: bool):
    run = make_run(robot, 8.0, seed=4)
    ms = run.measurements()
    ref = _run_est(robot, ms)
    rng = np.random.default_rng(0)
    # displace every message by a random delay below the lag (0.25 s), then order by arrival
    delay = rng.uniform(0, 0.8 * robot.filter.max_lag_s, len(ms)) * 1e9
    if not imu_too:
        delay[[isinstance(m, ImuSample) for m in ms]] = 0.0
    arrival = np.array([m.t_ns for m in ms]) + delay
    shuffled = [ms[i] for i in np.argsort(arrival, kind="stable")]
    assert shuffled != ms
    est = _run_est(robot, shuffled)
    t0, p0, q0 = ref.trajectory_arrays()
    t1, p1, q1 = est.trajectory_arrays()
    np.testing.assert_array_equal(t0, t1)
    np.testing.assert_allclose(p1, p0, atol=1e-9)
    np.testing.assert_allclose(q1, q0, atol=1e-9)
    assert est.stats()["rewinds"] > 0


def test_shuffled_encoder_readings_within_lag_give_same_trajectory(robot):
    _shuffle_check(robot, imu_too=False)


def test_shuffled_imu_and_encoder_within_lag_give_same_trajectory(robot):
    _shuffle_check(robot, imu_too=True)


def test_bad_input_rejected_reported_never_nan(robot):
    run = make_run(robot, 20.0, seed=5)
    ms = run.measurements()
    bad = []
    t_gap0, t_gap1 = run.t_ns[0] + int(9e9), run.t_ns[0] + int(11e9)
    stall_at = run.t_ns[0] + int(14e9)
    jump_at = run.t_ns[0] + int(6e9)
    for m in ms:
        if isinstance(m, ImuSample):
            if t_gap0 <= m.t_ns < t_gap1:
                continue  # a 2 s IMU gap
            if abs(m.t_ns - (run.t_ns[0] + int(4e9))) < 20_000_000:
                m = ImuSample(m.t_ns, np.array([np.nan, 0, 0]), np.array([0, np.inf, 9.8]))
            if stall_at <= m.t_ns < stall_at + int(0.1e9):
                m = ImuSample(stall_at, m.gyro_B, m.accel_B)  # stalled clock: the same stamp
        elif isinstance(m, EncoderReading) and abs(m.t_ns - jump_at) < 10_000_000:
            m = EncoderReading(m.t_ns, (m.ticks + 1_000_000) % (1 << 32), m.bits, None, m.source)
        bad.append(m)
    est = _run_est(robot, bad)
    t, p, q = est.trajectory_arrays()
    assert np.all(np.isfinite(p)) and np.all(np.isfinite(q))
    s = est.stats()
    rej = s["rejected"]
    assert rej.get("imu:nonfinite", 0) >= 4
    assert rej.get("imu:duplicate_stamp", 0) >= 10
    assert rej.get("encoder:wheel:jump", 0) >= 1
    causes = {(iv["source"], iv["cause"]) for iv in s["intervals"]}
    assert ("imu", "gap") in causes and ("imu", "stalled_clock") in causes
    gap = [iv for iv in s["intervals"] if iv["cause"] == "gap"][0]
    assert gap["t1_s"] - gap["t0_s"] == pytest.approx(2.0, abs=0.02)
    # it continued: poses after the gap, and a bounded error at the end
    err, _, _ = _pos_err(est, run)
    assert t[-1] >= run.t_ns[-1] - 10_000_000
    assert np.linalg.norm(err[-1]) < 1.0


def test_slip_bursts_detected_and_downweighted(robot):
    kw = dict(seed=6, slip_fraction=0.3, encoder_scale_error=0.0)
    run = make_run(robot, 30.0, slip_intervals_s=((10.0, 11.0), (20.0, 21.0)), **kw)
    est = _run_est(robot, run.measurements())
    s = est.stats()
    slips = [iv for iv in s["intervals"] if iv["cause"] == "slip"]
    assert len(slips) >= 2
    assert s["rejected"].get("encoder:wheel:gate", 0) > 0
    err, _, _ = _pos_err(est, run)
    clean = make_run(robot, 30.0, **kw)
    err0, _, _ = _pos_err(_run_est(robot, clean.measurements()), clean)
    along = err[-1] @ run.R_WB[-1][:, 0]
    along0 = err0[-1] @ clean.R_WB[-1][:, 0]
    # 2 x 1 s of 30% slip at ~0.3 m/s would put the estimate ~0.18 m ahead if fused blindly
    assert abs(along - along0) < 0.03


def test_straight_pipe_constraint_on_a_straight_run(robot):
    run = make_run(robot, 40.0, seed=10, A=0.0, B=0.0)
    est = _run_est(robot, run.measurements(), sensors=("imu", "encoder", "zupt", "nonholonomic", "straight_pipe"))
    s = est.stats()
    assert s["fused"].get("straight_pipe", 0) > 100
    err, q, i = _pos_err(est, run)
    R = quat_wxyz_to_R(q[-1])
    # heading held: the forward axes agree to well below the free-running gyro drift
    assert np.degrees(np.arccos(np.clip(R[:, 0] @ run.R_WB[i[-1]][:, 0], -1, 1))) < 0.1
    assert np.hypot(err[-1, 1], err[-1, 2]) < 0.02


def test_pose_at_relative_motion_reanchor(robot):
    run = make_run(robot, 10.0, seed=7)
    est = _run_est(robot, run.measurements())
    t_a, t_b = int(run.t_ns[1000]), int(run.t_ns[1800])
    pa, pb = est.pose_at(t_a), est.pose_at(t_b)
    assert np.all(np.linalg.eigvalsh(pb.covariance) > 0)
    T, cov = est.relative_motion(t_a, t_b)
    Ra, Rb = quat_wxyz_to_R(pa.quat_wxyz), quat_wxyz_to_R(pb.quat_wxyz)
    np.testing.assert_allclose(T[:3, :3], Ra.T @ Rb, atol=1e-9)
    np.testing.assert_allclose(T[:3, 3], Ra.T @ (pb.p_WB - pa.p_WB), atol=1e-9)
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    # the relative covariance is smaller than the absolute one at t_b (no initial uncertainty)
    assert np.trace(cov[3:, 3:]) <= np.trace(pb.covariance[3:, 3:]) + 1e-12
    # reanchor moves the pose, keeps going from there
    t_end = est.state_time_ns()
    new = PoseWithCovariance(t_end, np.array([1.0, 0, 0, 0]), np.array([5.0, 6.0, 7.0]), np.eye(6) * 1e-4)
    est.reanchor(new)
    got = est.pose_at(t_end)
    np.testing.assert_allclose(got.p_WB, [5, 6, 7], atol=1e-12)
    np.testing.assert_allclose(got.covariance, np.eye(6) * 1e-4, atol=1e-15)
    with pytest.raises(EstimatorError, match="precedes the start"):
        est.pose_at(int(run.t_ns[0]) - 10**9)


def test_no_state_before_initialisation(robot):
    est = Estimator(robot)
    with pytest.raises(EstimatorError, match="static_init_s"):
        est.pose_at(0)


def test_init_from_external_pose(robot):
    run = make_run(robot, 6.0, seed=8, t_static_s=0.5)
    from pipeodo.core.lie import R_to_quat_wxyz

    p0 = PoseWithCovariance(int(run.t_ns[0]), R_to_quat_wxyz(run.R_WB[0]), run.p_WB[0], np.eye(6) * 1e-8)
    est = _run_est(robot, run.measurements(), init_pose=p0)
    err, _, _ = _pos_err(est, run)
    assert est.trajectory_arrays()[0][0] == run.t_ns[0]
    assert np.linalg.norm(err[-1]) < 0.2


def test_nees_small_monte_carlo(robot):
    """Pose NEES averaged over 8 runs stays in the chi-square band (most of the time)."""
    M, dur = 8, 15.0
    vals = []
    for s in range(M):
        rng = np.random.default_rng(100 + s)
        run = make_run(
            robot,
            dur,
            seed=200 + s,
            accel_bias_B=rng.normal(0, ACCEL_BIAS_PRIOR_M_S2, 3),
            encoder_scale_error=rng.normal(0, 0.02),
        )
        est = _run_est(robot, run.measurements(), sensors=("imu", "encoder", "zupt", "nonholonomic"))
        o = est.odometry_arrays()
        j = np.searchsorted(run.t_ns, o["t_ns"])
        tt = (run.t_ns - run.t_ns[0]) * 1e-9
        to = (o["t_ns"] - run.t_ns[0]) * 1e-9
        p_true = np.stack([np.interp(to, tt, run.p_WB[:, a]) for a in range(3)], -1)
        dth = so3_log(np.swapaxes(quat_wxyz_to_R(o["quat_wxyz"]), -1, -2) @ run.R_WB[np.clip(j, 0, tt.size - 1)])
        e = np.concatenate([dth, p_true - o["p_WB"]], -1)
        vals.append(np.einsum("ni,nij,nj->n", e, np.linalg.inv(o["cov6"]), e)[:600])
    mean = np.mean(vals, axis=0)[100:]  # after the static interval
    lo, hi = chi2.ppf(0.025, 6 * M) / M, chi2.ppf(0.975, 6 * M) / M
    assert 0.7 * lo < mean.mean() < hi
    assert np.mean(mean < hi) > 0.9


def test_model_with_nis_out_of_band_is_switched_off_and_back_on(robot):
    """A wheel-odometry source that is biased (and claims to be precise) is switched off by itself."""
    from pipeodo.core.types import TwistMeasurement

    run = make_run(robot, 20.0, seed=9)
    ms = run.measurements()
    for k in range(0, run.t_ns.size, 20):  # 10 Hz twists, 5 cm/s too fast sideways, sigma 2 mm/s
        v_B = run.R_WB[k].T @ run.v_W[k] + np.array([0.0, 0.05, 0.0])
        ms.append(TwistMeasurement(int(run.t_ns[k]) + 1, v_B, np.zeros(3), np.eye(6) * 4e-6))
    ms.sort(key=lambda m: m.t_ns)
    est = _run_est(robot, ms)
    s = est.stats()
    offs = [iv for iv in s["intervals"] if iv["source"] == "wheel_odometry" and iv["cause"] == "nis_out_of_band"]
    assert s["rejected"].get("wheel_odometry:switched_off", 0) > 0
    # back on after each off interval (tried again, still out of band, off again)
    assert len(offs) >= 2 and all(b["t0_s"] >= a["t1_s"] for a, b in zip(offs, offs[1:]))
    assert s["rejected"].get("wheel_odometry:gate", 0) > 0
    t, p, q = est.trajectory_arrays()
    assert np.all(np.isfinite(p))


def test_accelerometer_scale_states(robot):
    """With k_a in the state, an accelerometer scale error is absorbed (not by the encoder scale)."""
    run = make_run(robot, 40.0, seed=11, B=0.6, k2=0.5, accel_scale_error=(0.004, -0.003, 0.0), encoder_scale_error=0.0)
    est = _run_est(robot, run.measurements(), estimate_accel_scale=True)
    ka = est.x[est.layout.nominal_k_a:est.layout.nominal_k_a + 3]
    sig = np.sqrt(np.diag(est.P)[est.layout.k_a])
    assert np.all(np.isfinite(ka)) and np.all(sig <= 3e-3 + 1e-12)
    assert np.all(np.abs(ka - [0.004, -0.003, 0.0]) < 3 * 3e-3)
    err, _, _ = _pos_err(est, run)
    assert np.linalg.norm(err[-1]) < 0.05 * run.s_m[-1] + 0.02
    # 15 core + encoder scale + wheel-odometry scale ("wheel_odometry" is among the sensors) + k_a
    assert est.layout.dim == 16 + 1 + 3 and len(est.layout.names()) == est.layout.dim


def test_stuck_and_saturated_imu_reported(robot):
    run = make_run(robot, 12.0, seed=12)
    ms = []
    frozen = None
    for m in run.measurements():
        if isinstance(m, ImuSample):
            t = (m.t_ns - run.t_ns[0]) * 1e-9
            if 6.0 <= t < 6.5:  # all axes frozen at one reading for 0.5 s
                frozen = frozen or (m.gyro_B.copy(), m.accel_B.copy())
                m = ImuSample(m.t_ns, frozen[0], frozen[1])
            elif 8.0 <= t < 8.05:
                m = ImuSample(m.t_ns, np.array([0, 0, robot.imu.gyro_range_rad_s]), m.accel_B)
        ms.append(m)
    est = _run_est(robot, ms)
    s = est.stats()
    assert s["rejected"].get("imu:stuck", 0) >= 90
    assert s["rejected"].get("imu:saturated", 0) >= 9
    causes = {iv["cause"] for iv in s["intervals"] if iv["source"] == "imu"}
    assert {"stuck", "saturated"} <= causes
    t, p, q = est.trajectory_arrays()
    assert np.all(np.isfinite(p)) and np.all(np.isfinite(q))


def test_clock_jump_is_skipped_not_integrated(robot):
    run = make_run(robot, 16.0, seed=13)
    J = 3600 * 10**9  # every stamp after t = 8 s jumps by one hour
    cut = run.t_ns[0] + 8 * 10**9
    ms = []
    for m in run.measurements():
        if m.t_ns >= cut:
            m = (
                ImuSample(m.t_ns + J, m.gyro_B, m.accel_B)
                if isinstance(m, ImuSample)
                else EncoderReading(m.t_ns + J, m.ticks, m.bits, None, m.source)
            )
        ms.append(m)
    est = _run_est(robot, ms)
    s = est.stats()
    assert s["rejected"].get("imu:time_jump", 0) == 1
    assert any(iv["cause"] == "time_jump" for iv in s["intervals"])
    t, p, q = est.trajectory_arrays()
    assert np.all(np.isfinite(p))
    i = int(np.searchsorted(t, cut + J))
    assert np.linalg.norm(p[i] - p[i - 1]) < 0.05  # no hour of constant-velocity travel
    # and it goes on tracking afterwards: the final error stays bounded
    true_end = run.p_WB[-1]
    assert np.linalg.norm(p[-1] - true_end) < 0.5
