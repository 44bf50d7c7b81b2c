"""Stillness without CAN encoders: wheel-odometry twists as the speed witness, and the IMU alone (with
its stricter test), on a planar ground run with a 10-s stop (tests/fusion/ground_run.py)."""

import numpy as np
import pytest

from fusion.estimator import Estimator
from fusion.updaters.stillness import twist_noise
from pipeodo.core.config import RobotDescription, apply_overrides
from ground_run import make_ground_run  # tests/fusion/ground_run.py (pytest puts this directory on sys.path)

SEEDS = (1, 2, 3)
STOP = (18.0, 28.0)


@pytest.fixture(scope="module")
def robot():
    # a gyro bias that wanders enough in 30 s for a stop to matter (and the filter knows it does)
    return apply_overrides(RobotDescription(), ["imu.gyro_random_walk_rad_s2_sqrt_hz=2e-4"])


def _feed(est, ms, t_probe=None):
    """Feed everything; the state (b_g z, its sigma, filter time) when the filter first passes t_probe."""
    probe = None
    for m in ms:
        est.feed(m)
        if probe is None and t_probe is not None and est.initialised and est.t_s >= t_probe:
            L = est.layout
            probe = (float(est.x[L.nominal_b_g][2]), float(np.sqrt(est.P[L.b_g, L.b_g][2, 2])), est.t_s)
    est.flush()
    return probe


def _spy(est, model="zupt"):
    """Record (filter time, measurement) of every update of this model the stillness detector asks for."""
    st = est.kinematics.stillness
    seen, update = [], st.update

    def spy(name, m):
        if name == model:
            seen.append((est.t_s, m))
        return update(name, m)

    st.update = spy
    return seen


def test_zaru_from_wheel_odometry_stop_corrects_yaw_rate_bias(robot):
    errs = {True: [], False: []}
    for seed in SEEDS:
        run = make_ground_run(robot, seed=seed, stops=(STOP,))
        for zupt in (True, False):
            sensors = ("imu", "wheel_odometry", "nonholonomic") + (("zupt",) if zupt else ())
            est = Estimator(robot, sensors=sensors)
            bz, sig, t = _feed(est, run.measurements(), t_probe=STOP[1] + 0.3)
            err = bz - run.b_g[run.index(t), 2]
            errs[zupt].append(err)
            s = est.stats()
            if zupt:
                assert s["stillness"]["twist"] > 20 and s["stillness"]["imu"] == 0
                assert s["fused"]["zaru"] >= 20 and "zaru" in s["fused_models"]
                assert abs(err) < 3.0 * sig, (seed, err, sig)
            else:
                assert "zaru" not in s["fused_models"] and "zupt" not in s["fused_models"]
    rms = {k: float(np.sqrt(np.mean(np.square(v)))) for k, v in errs.items()}
    assert rms[True] < 0.25 * rms[False], rms


def test_imu_only_stillness_fires_at_rest_and_not_while_driving_with_vibration(robot):
    for seed in SEEDS:
        run = make_ground_run(robot, seed=seed, stops=(STOP,), vibration=0.3)
        est = Estimator(robot, sensors=("imu", "zupt"))
        times = _spy(est)
        _feed(est, run.measurements(twists=False))
        t = np.asarray([x[0] for x in times])
        assert np.sum((t > STOP[0]) & (t < STOP[1])) > 15  # 10 s at rest: most ticks (0.32 s apart) detect
        assert est.stats()["stillness"]["imu"] == len(times) and est.stats()["fused"]["zaru"] > 5
        # never while moving faster than the ZUPT's own noise (a detector has some latency at a smooth start)
        moving = run.speed[[run.index(x) for x in t]] > robot.filter.zupt_velocity_sigma_m_s
        assert not np.any(moving), t[moving]


def test_imu_only_stillness_refuses_a_steady_quiet_turn(robot):
    """No vibration and a steady 0.1 rad/s turn: the spread test is fooled, the rate-mean test is not."""
    run = make_ground_run(robot, seed=1, stops=(), turns="steady", turn_rate=0.1)
    est = Estimator(robot, sensors=("imu", "zupt"))
    times = [x[0] for x in _spy(est)]
    _feed(est, run.measurements(twists=False))
    assert not np.any(np.asarray(times) > 2.5), times[-5:]


def test_imu_only_stillness_with_a_10_bit_imu_at_rest(robot):
    """A 10-bit IMU at rest repeats one level: quiet (no motion seen), and each ZARU's noise covers the
    offset of its quantised mean from the true bias (a 16-bit part keeps today's noise exactly)."""
    r10 = apply_overrides(robot, ["imu.resolution_bits=10"])
    for seed in SEEDS:
        run = make_ground_run(r10, 20.0, seed=seed, stops=((2.0, 1e9),), gyro_bias=(0.004, -0.003, 0.006))
        est = Estimator(r10, sensors=("imu", "zupt"))
        zaru = _spy(est, "zaru")
        _feed(est, run.measurements(twists=False))
        s = est.stats()
        assert s["stillness"]["imu"] > 40 and s["fused"]["zaru"] > 20
        for t, m in zaru:
            err = m.z - run.b_g[run.index(t)]
            assert np.all(np.abs(err) < 3.0 * np.sqrt(np.diag(m.R))), (t, err, np.sqrt(np.diag(m.R)))
    zu = Estimator(robot, sensors=("imu", "zupt")).kinematics.zupt
    assert zu.quant_bias_g == 0.0 and zu.rate_measurement(np.zeros((50, 3))).R[0, 0] == zu.sigma_g ** 2 / 50 + 4e-10


def test_twist_witness_needs_the_window_and_restarts_after_a_silence(robot):
    est = Estimator(robot, sensors=("imu", "wheel_odometry", "zupt"))
    st = est.kinematics.stillness
    sig = twist_noise(np.zeros((6, 6)), 0.01)
    np.testing.assert_allclose(sig, 0.01)  # no stated covariance: the floor
    np.testing.assert_allclose(twist_noise(np.diag([4e-6] * 6), 0.01), 0.002)
    st.twist_witness(10.0, np.zeros(3), sig)
    assert st.twist_still_for(10.0) == 0.0  # a first twist shows no stillness yet
    for k in range(1, 4):
        st.twist_witness(10.0 + 0.1 * k, np.array([0.01, 0.0, 0.0]), sig)
    assert st.twist_still_for(10.3) == pytest.approx(0.3)
    st.twist_witness(10.4, np.array([0.05, 0.0, 0.0]), sig)  # 5 sigma: moving
    assert st.twist_still_for(10.4) == 0.0
    st.twist_witness(13.0, np.zeros(3), sig)  # after a 2.6-s silence: start again
    assert st.twist_still_for(13.0) == 0.0 and st.twist_still_for(20.0) == 0.0  # and gone when silent
