"""Each model's residual is zero at the true state, and its noise model is consistent."""

import numpy as np
import pytest

from fusion.models import encoder, nonholonomic, wheel_odometry, zupt
from fusion.models.encoder import EncoderModel
from fusion.models.measurement import Measurement, Rejection
from fusion.models.wheel_speed_scale import twist_params
from fusion.sigma_points import merwe_weights, sigma_points
from fusion.state import Layout, new_nominal
from pipeodo.core.config import RobotDescription
from pipeodo.core.lie import so3_exp
from pipeodo.core.types import TwistMeasurement


# the twist residual's params for O = B, no speed-scale state, no rotation (fusion.models.wheel_speed_scale)
_TWIST_AT_B = twist_params(-1, np.eye(4), np.zeros(3))

def _state(v_B, scale=1.01):
    lay = Layout(1)
    x = new_nominal(lay)
    R = so3_exp(np.array([0.1, -0.2, 0.7]))
    x[0:9] = R.ravel()
    x[12:15] = R @ v_B
    x[21] = scale
    return lay, x


def _X(lay, sigma=1e-3):
    return sigma_points(np.eye(lay.dim) * sigma ** 2, merwe_weights(lay.dim))


def test_residuals_zero_at_true_state():
    v_B = np.array([0.25, 0.0, 0.0])
    lay, x = _state(v_B)
    X0 = np.zeros((2 * lay.dim + 1, lay.dim))
    Y = encoder.residual(x, X0, np.array([0.25 / 1.01]), np.array([0.0]))
    np.testing.assert_allclose(Y, 0.0, atol=1e-15)
    np.testing.assert_allclose(nonholonomic.residual(x, X0, np.zeros(2), np.zeros(1)), 0.0, atol=1e-15)
    np.testing.assert_allclose(wheel_odometry.residual(x, X0, v_B, _TWIST_AT_B), 0.0, atol=1e-15)
    lay, xs = _state(np.zeros(3))
    np.testing.assert_allclose(zupt.residual(xs, X0, np.zeros(3), np.zeros(1)), 0.0, atol=1e-15)


def test_residual_spread_follows_the_error():
    """A velocity error dv moves the NHC residual by -R^T dv (lateral components)."""
    lay, x = _state(np.array([0.3, 0, 0]))
    X = np.zeros((3, lay.dim))
    X[1, 7] = 0.01  # dv_W along y
    R = x[0:9].reshape(3, 3)
    Y = nonholonomic.residual(x, X, np.zeros(2), np.zeros(1))
    np.testing.assert_allclose(Y[1], -(R.T @ np.array([0, 0.01, 0]))[1:], atol=1e-12)


def test_encoder_noise_model_consistent():
    """Readings simulated with the configured per-reading noise give NIS with mean 1 at the truth."""
    robot = RobotDescription()
    cfg = robot.encoders[0]
    rng = np.random.default_rng(0)
    m = EncoderModel(cfg, 0)
    v = 0.3
    t = np.arange(2000) * 0.02
    dist = v * t + rng.normal(0, cfg.distance_noise_m, t.size)
    ticks = np.round(dist / cfg.metres_per_tick).astype(np.int64) + cfg.sim.initial_ticks
    lay, x = _state(np.array([v, 0, 0]), scale=1.0)
    X0 = np.zeros((2 * lay.dim + 1, lay.dim))
    nis = []
    for ti, k in zip(t, ticks % (1 << 32)):
        out = m.measurement(float(ti), int(k), 32)
        if isinstance(out, Rejection):
            assert out.reason == "first"
            continue
        assert out.dim == 1 and out.residual is encoder.residual
        z, R, params = out.z, out.R, out.params
        r = out.residual(x, X0, z, params)[0, 0]
        nis.append(r * r / R[0, 0])
    # consecutive increments share a reading (correlated), but each has the stated variance
    assert 0.8 < np.mean(nis) < 1.1


def test_encoder_unwrap_jump_and_duplicate():
    cfg = RobotDescription().encoders[0]
    m = EncoderModel(cfg, 0)
    top = (1 << 32) - 10
    assert m.measurement(0.0, top, 32) == Rejection("first")
    out = m.measurement(0.02, 20, 32)  # wrapped: +30 ticks
    assert isinstance(out, Measurement) and np.isclose(out.z[0], 30 * cfg.metres_per_tick / 0.02)
    assert m.measurement(0.02, 25, 32) == Rejection("duplicate")
    assert m.measurement(0.04, 20 + 1_000_000, 32) == Rejection("jump")
    out = m.measurement(0.06, 20 + 1_000_010, 32)  # re-based after the jump
    assert isinstance(out, Measurement) and np.isclose(out.z[0], 10 * cfg.metres_per_tick / 0.02)


def test_wheel_odometry_zero_covariance_is_floored():
    m = wheel_odometry.WheelOdometryModel()
    out = m.measurement(TwistMeasurement(0, np.array([0.2, 0, 0]), np.zeros(3), np.zeros((6, 6))))
    assert out.dim == 3 and np.all(np.linalg.eigvalsh(out.R) > 0)
    bad = TwistMeasurement(0, np.array([np.nan, 0, 0]), np.zeros(3), np.eye(6))
    assert m.measurement(bad) == Rejection("nonfinite")


def test_zupt_detector_needs_both_witnesses():
    robot = RobotDescription()
    zm = zupt.ZuptModel(
        0.005, 200.0, robot.imu.gyro_noise_density_rad_s_sqrt_hz, robot.imu.accel_noise_density_m_s2_sqrt_hz
    )
    rng = np.random.default_rng(0)
    g = rng.normal(0, zm.sigma_g, (50, 3))
    a = rng.normal(0, zm.sigma_a, (50, 3)) + [0, 0, 9.81]
    assert zm.is_stationary(1.0, g, a)
    assert not zm.is_stationary(0.1, g, a)  # encoder moved recently
    a2 = a + np.sin(np.arange(50) / 3.0)[:, None] * 0.5
    assert not zm.is_stationary(1.0, g, a2)  # IMU shows motion


def test_velocity_models_noise_consistent():
    """z = h(x_true) + n, n ~ N(0, R): NIS at the true state has mean m (NHC, ZUPT, twist, ZARU)."""
    rng = np.random.default_rng(5)
    lay, x = _state(np.array([0.2, 0.0, 0.0]))
    x[15:18] = [1e-3, -2e-3, 5e-4]
    X0 = np.zeros((2 * lay.dim + 1, lay.dim))
    R_WB = x[0:9].reshape(3, 3)
    cases = [
        (nonholonomic.residual, np.zeros(2), np.eye(2) * 0.02 ** 2, np.zeros(1)),
        (wheel_odometry.residual, R_WB.T @ x[Layout.nominal_v], np.diag([1e-4, 4e-4, 9e-4]), _TWIST_AT_B),
        (zupt.residual_rate, x[Layout.nominal_b_g], np.eye(3) * 1e-8, np.zeros(1)),
    ]
    for fn, h_true, R, params in cases:
        L = np.linalg.cholesky(R)
        nis = []
        for _ in range(3000):
            z = h_true + L @ rng.standard_normal(h_true.size)
            r = fn(x, X0, z, params)[0]
            nis.append(r @ np.linalg.solve(R, r))
        assert abs(np.mean(nis) / h_true.size - 1.0) < 0.08, fn
    lay, xs = _state(np.zeros(3))
    R = np.eye(3) * 0.005 ** 2
    nis = [
        (r := zupt.residual(xs, X0, rng.normal(0, 0.005, 3), np.zeros(1))[0]) @ np.linalg.solve(R, r)
        for _ in range(3000)
    ]
    assert abs(np.mean(nis) / 3 - 1.0) < 0.08


def test_straight_pipe_residual_zero_for_pure_roll_and_along_axis_motion():
    from fusion.models import straight_pipe

    lay = Layout(1, 1)
    x = new_nominal(lay)
    Rc = so3_exp(np.array([0.0, 0.1, 0.8]))
    sp = straight_pipe.StraightPipeModel(lay)
    x[sp.xa:sp.xa + 9] = Rc.ravel()
    x[sp.xa + 9:sp.xa + 12] = [1.0, 2.0, 3.0]
    # later: rolled about the pipe axis (body x) and moved 2 m along it
    R = Rc @ so3_exp(np.array([0.7, 0.0, 0.0]))
    x[0:9] = R.ravel()
    x[9:12] = np.array([1.0, 2.0, 3.0]) + 2.0 * Rc[:, 0]
    X0 = np.zeros((2 * lay.dim + 1, lay.dim))
    np.testing.assert_allclose(straight_pipe.residual(x, X0, np.zeros(4), sp.params), 0.0, atol=1e-12)
    # a yaw of 10 mrad shows up in the direction residual
    x[0:9] = (R @ so3_exp(np.array([0.0, 0.0, 0.01]))).ravel()
    Y = straight_pipe.residual(x, X0, np.zeros(4), sp.params)[0]
    assert np.hypot(Y[0], Y[1]) == pytest.approx(0.01, rel=1e-3)


def test_straight_pipe_holds_the_axis_point_when_the_crawler_rolls_around_the_pipe():
    """A crawler riding d below the axis that rolls by phi about the pipe axis moves its body
    origin d sin(phi) sideways: with axis_offset_m = d the lateral residual stays zero, with 0
    it reads that sideways motion."""
    from fusion.models import straight_pipe

    d, phi = 0.03, 0.07
    lay = Layout(1, 1)
    x = new_nominal(lay)
    Rc = so3_exp(np.array([0.0, 0.05, 0.3]))
    axis_pt = np.array([1.0, 2.0, 3.0])
    x[9:12] = axis_pt - d * Rc[:, 2]
    X0 = np.zeros((2 * lay.dim + 1, lay.dim))
    for offset, expect_zero in ((d, True), (0.0, False)):
        sp = straight_pipe.StraightPipeModel(lay, axis_offset_m=offset)
        x[sp.xa:sp.xa + 9] = Rc.ravel()
        x[sp.xa + 9:sp.xa + 12] = axis_pt - d * Rc[:, 2]
        R = Rc @ so3_exp(np.array([phi, 0.0, 0.0]))  # rolled about the pipe axis through axis_pt
        x[0:9] = R.ravel()
        x[9:12] = axis_pt - d * R[:, 2] + 1.5 * Rc[:, 0]
        Y = straight_pipe.residual(x, X0, np.zeros(4), sp.params)[0]
        if expect_zero:
            np.testing.assert_allclose(Y, 0.0, atol=1e-12)
        else:
            assert np.hypot(Y[2], Y[3]) == pytest.approx(d * 2 * np.sin(phi / 2), rel=1e-6)
    with pytest.raises(ValueError, match="axis_offset_m"):
        straight_pipe.StraightPipeModel(lay, axis_offset_m=-0.01)


def test_nonholonomic_expects_the_sideways_speed_of_rolling_about_the_axis():
    """Rolling at w_x about the pipe axis, d above the body origin, moves the body at d w_x along
    its y axis: the model with that roll rate has zero residual there, and reads it without."""
    d, w_x = 0.03, 0.02
    v_B = np.array([0.2, d * w_x, 0.0])
    lay, x = _state(v_B)
    X0 = np.zeros((2 * lay.dim + 1, lay.dim))
    model = nonholonomic.NonholonomicModel(0.02, axis_offset_m=d)
    meas = model.measurement(w_x)
    assert meas.dim == 2
    z, params = meas.z, meas.params
    np.testing.assert_allclose(meas.residual(x, X0, z, params), 0.0, atol=1e-15)
    z0 = model.measurement(0.0).z
    assert nonholonomic.residual(x, X0, z0, params)[0, 0] == pytest.approx(-d * w_x, rel=1e-9)
    with pytest.raises(ValueError, match="axis_offset_m"):
        nonholonomic.NonholonomicModel(0.02, axis_offset_m=float("nan"))
