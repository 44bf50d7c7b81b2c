"""Start-up: still or moving, decided from the IMU statistics (robot.filter.start)."""

from __future__ import annotations

import numpy as np
import pytest

from fusion.estimator import Estimator
from fusion.health import Health
from fusion.imu_buffer import ImuBuffer
from fusion.init import GYRO_BIAS_PRIOR_RAD_S, Initialiser, static_init, still_window
from fusion.state import Layout
from pipeodo.core.config import FilterConfig, ImuConfig, RobotDescription
from pipeodo.core.lie import R_to_quat_wxyz, quat_wxyz_to_R
from pipeodo.core.types import ImuSample, TwistMeasurement
from pipeodo.services.sim.imu_model import ImuModel

RATE = 100.0
TURN_RAD_S = 0.24


def ground_truth(T: float, turn_s: float = 1.5, speed: float = 0.3):
    """A flat-ground robot driving at constant speed from t = 0, turning at 0.24 rad/s for the first
    turn_s seconds (smooth end), then straight: t, yaw, R_WB, a_W, w_B, v_B."""
    t = np.arange(int(T * RATE)) / RATE
    ramp = 0.5 * (1 - np.tanh((t - turn_s) / 0.1))
    rate = TURN_RAD_S * ramp
    yaw = np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) / RATE)])
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.zeros((t.size, 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    a_W = speed * rate[:, None] * np.stack([-s, c, np.zeros_like(s)], axis=1)
    w_B = np.stack([np.zeros_like(t), np.zeros_like(t), rate], axis=1)
    return t, yaw, R, a_W, w_B, speed


def run(start: str = "auto", T: float = 20.0, seed: int = 1, turn_s: float = 1.5, twist: bool = True):
    t, yaw, R, a_W, w_B, speed = ground_truth(T, turn_s)
    robot = RobotDescription(imu=ImuConfig(rate_hz=RATE), filter=FilterConfig(start=start))
    t_ns = (t * 1e9).astype(np.int64) + 10**9
    b = ImuModel(robot.imu, np.random.default_rng(seed)).measure(t_ns, R, a_W, w_B)
    rng = np.random.default_rng(seed + 50)
    cov = np.diag([0.01 ** 2] * 3 + [1e-2] * 3)
    est = Estimator(robot, sensors={"imu", "wheel_odometry", "gravity"})
    for i in range(t.size):
        est.feed(ImuSample(int(t_ns[i]), b.gyro_B[i], b.accel_B[i]))
        if twist and i % 10 == 5:  # 10 Hz twist
            v = np.array([speed, 0.0, 0.0]) + 0.005 * rng.standard_normal(3)
            est.feed(TwistMeasurement(int(t_ns[i]), v, w_B[i], cov))
    est.flush()
    return est, t_ns, yaw, b


def test_moving_start_with_a_turn_in_the_first_second():
    """The issue's case: a 0.24 rad/s turn at the start is not taken as gyro bias, the heading follows."""
    est, t_ns, yaw, b = run()
    st = est.stats()
    assert st["start"]["kind"] == "moving" and "turning" in st["start"]["reason"]
    assert st["start"]["t_s"] == pytest.approx(0.0)
    b_g = np.array(st["state"]["b_g"])
    assert np.all(np.abs(b_g) < 3 * GYRO_BIAS_PRIOR_RAD_S)
    te, _, q = est.trajectory_arrays()
    yaw_est = np.unwrap([np.arctan2(quat_wxyz_to_R(qq)[1, 0], quat_wxyz_to_R(qq)[0, 0]) for qq in q])
    yaw_true = np.interp(te, t_ns, yaw)
    # no heading reference: the error is the unknown yaw-rate bias times the time (20 s), far from
    # the 0.24 rad/s x 20 s a turn taken as bias would give
    assert np.max(np.abs(yaw_est - yaw_true)) < np.radians(5.0)


def test_wheel_odometry_witnesses_a_straight_moving_start():
    """Driving straight at constant speed looks still to an IMU; the turning wheels say otherwise."""
    est, *_ = run(T=3.0, turn_s=-1.0)
    st = est.stats()["start"]
    assert st["kind"] == "moving" and "wheel odometry" in st["reason"]
    imu_only, *_ = run(T=3.0, turn_s=-1.0, twist=False)
    assert imu_only.stats()["start"]["kind"] == "still"  # no speed sensor: the documented blind spot


def test_still_mode_waits_for_a_still_window():
    est, *_ = run(start="still", T=6.0)
    st = est.stats()
    assert st["start"]["kind"] == "still" and st["start"]["t_s"] > 1.5  # not before the turn ended
    assert st["rejected"].get("imu:init_not_static", 0) > 0


def _still_window(bits: int, n: int = 101, seed: int = 0):
    cfg = ImuConfig(rate_hz=RATE, resolution_bits=bits)
    t = np.arange(n) / RATE
    R = np.tile(np.eye(3), (n, 1, 1))
    m = ImuModel(cfg, np.random.default_rng(seed), quantisation_bits=bits)
    batch = m.measure((t * 1e9).astype(np.int64), R, np.zeros((n, 3)), np.zeros((n, 3)))
    return cfg, t, batch


@pytest.mark.parametrize("bits", [10, 12, 16])
def test_quantised_data_at_rest_is_still(bits):
    for seed in range(5):
        cfg, _, batch = _still_window(bits, seed=seed)
        still, why = still_window(batch.gyro_B, batch.accel_B, cfg)
        assert still, why


def test_a_turn_is_not_still():
    cfg = ImuConfig(rate_hz=RATE)
    g = np.tile([0.0, 0.0, TURN_RAD_S], (101, 1)) + 2e-3 * np.random.default_rng(0).standard_normal((101, 3))
    a = np.tile([0.0, 0.0, 9.80665], (101, 1))
    still, why = still_window(g, a, cfg)
    assert not still and "turning" in why


def test_still_start_gives_the_static_initialisation_bit_for_bit():
    """auto on a still window: exactly the numbers of static_init (today's start), at the window's end."""
    cfg, t, batch = _still_window(16)
    robot = RobotDescription(imu=cfg)
    layout = Layout(n_encoders=1)
    buf = ImuBuffer()
    for i in range(t.size):
        buf.append(t[i], *batch.gyro_B[i], *batch.accel_B[i])
    init = Initialiser(robot, layout)
    x, P, t_s = init.attempt(buf, 0, Health())
    x0, P0 = static_init(batch.gyro_B, batch.accel_B, layout, [e.scale_prior_sigma for e in robot.encoders],
                         cfg.gyro_noise_density_rad_s_sqrt_hz, cfg.rate_hz)
    assert np.array_equal(x, x0) and np.array_equal(P, P0)
    assert t_s == t[-1] and init.start["kind"] == "still"


def test_moving_mode_starts_moving_on_a_still_window():
    cfg, t, batch = _still_window(16)
    buf = ImuBuffer()
    for i in range(t.size):
        buf.append(t[i], *batch.gyro_B[i], *batch.accel_B[i])
    init = Initialiser(RobotDescription(imu=cfg, filter=FilterConfig(start="moving")), Layout(n_encoders=1))
    x, P, t_s = init.attempt(buf, 0, Health())
    assert init.start["kind"] == "moving" and t_s == t[0]
    # level IMU: roll and pitch ~ 0 within the stated tilt sigma (and the accelerometer-bias part)
    R = x[Layout.nominal_R].reshape(3, 3)
    tilt = np.arccos(np.clip(R[2, 2], -1, 1))
    assert tilt < 3 * np.sqrt(P[0, 0] + P[1, 1])
    assert np.allclose(x[Layout.nominal_b_g], 0.0) and np.sqrt(P[9, 9]) == pytest.approx(GYRO_BIAS_PRIOR_RAD_S)
    assert np.sqrt(P[6, 6]) == pytest.approx(1.0)
    assert R_to_quat_wxyz(R)[0] > 0.99
