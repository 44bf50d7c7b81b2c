"""Frames in the estimator: an IMU mounted rotated (R_BI) and off the body origin (t_BI), the wheel
odometry's frame O (T_BO) and the encoders' contact points.

Truth is geometry: a rigid body with an analytic attitude and path; the IMU samples are the
angular rate and the specific force *at the IMU point*, in I (the acceleration of that point by
finite differences of its position, not through the filter's lever-arm formula).
"""

from __future__ import annotations

import numpy as np
import pytest

from fusion import lever_arm
from fusion.estimator import Estimator
from fusion.models.encoder import EncoderModel
from fusion.models.wheel_odometry import WheelOdometryModel
from fusion.models.wheel_speed_scale import residual as wheel_residual
from fusion.propagator import Propagator
from fusion.state import EBG, EP, ETH, EV, Layout, plus, state_minus
from pipeodo.core.config import EncoderConfig, Extrinsic, RobotDescription, WheelOdometryConfig
from pipeodo.core.lie import R_to_quat_wxyz, so3_exp, quat_wxyz_to_R, vee
from pipeodo.core.types import ImuSample, PoseWithCovariance, TwistMeasurement

G_W = np.array([0.0, 0.0, -9.80665])
T0_NS = 1_700_000_000_000_000_000
# the mounting of issue #13's wheeled robot: yaw -90 deg, roll +90 deg
R_BI_ROBOT = so3_exp(np.array([0.0, 0.0, -np.pi / 2])) @ so3_exp(np.array([np.pi / 2, 0.0, 0.0]))


def _attitude(t):
    """R_WB(t): yawing at ~0.6 rad/s with a rocking pitch and roll (a rotating body)."""
    t = np.asarray(t, dtype=float)
    yaw = 0.6 * t + 0.3 * np.sin(0.7 * t)
    pitch = 0.15 * np.sin(1.1 * t)
    roll = 0.2 * np.sin(0.9 * t + 0.4)
    return (so3_exp(np.stack([0 * t, 0 * t, yaw], -1)) @ so3_exp(np.stack([0 * t, pitch, 0 * t], -1))
            @ so3_exp(np.stack([roll, 0 * t, 0 * t], -1)))


def _position(t):
    t = np.asarray(t, dtype=float)
    return np.stack([0.4 * t + 0.5 * np.sin(0.5 * t), 1.2 * (1 - np.cos(0.4 * t)), 0.1 * np.sin(0.3 * t)], -1)


def _rate_B(t, h=1e-6):
    R0, R1 = _attitude(t - h), _attitude(t + h)
    Rm = _attitude(t)
    return vee(np.swapaxes(Rm, -1, -2) @ (R1 - R0) / (2 * h))


def _velocity(t, h=1e-5):
    return (_position(t + h) - _position(t - h)) / (2 * h)


def imu_at(t, R_BI, t_BI, h=1e-3):
    """(gyro_I, accel_I) of an IMU at t_BI with axes R_BI, from the geometry of its point."""
    t_BI = np.asarray(t_BI, dtype=float)

    def p_I(tt):
        return _position(tt) + _attitude(tt) @ t_BI

    a_I = (p_I(t + h) - 2 * p_I(t) + p_I(t - h)) / (h * h)
    R = _attitude(t)
    f_B = np.einsum("nji,nj->ni", R, a_I - G_W)
    return _rate_B(t) @ R_BI, f_B @ R_BI  # rows: R_BI^T v


def _robot(R_BI=np.eye(3), t_BI=(0.0, 0.0, 0.0), **imu):
    return RobotDescription.model_validate({"imu": {"T_BI": {"translation_m": tuple(t_BI),
                                                             "quat_wxyz": tuple(R_to_quat_wxyz(R_BI))}, **imu}})


def _dead_reckon(robot, R_BI, t_BI, duration=20.0):
    """IMU-only estimator from the true pose and velocity of B; (t, estimated p_WB, R_WB) at 10 Hz."""
    rate = robot.imu.rate_hz
    t = np.arange(0.0, duration, 1.0 / rate)
    g, a = imu_at(t, R_BI, t_BI)
    p0 = PoseWithCovariance(T0_NS, R_to_quat_wxyz(_attitude(0.0)), _position(0.0), np.eye(6) * 1e-10)
    est = Estimator(robot, sensors={"imu"}, init_pose=p0, init_velocity_W=_velocity(np.array([0.0]))[0])
    for i in range(t.size):
        est.feed(ImuSample(T0_NS + int(round(t[i] * 1e9)), g[i], a[i]))
    est.flush()
    tq = np.arange(1.0, duration - 0.5, 0.1)
    poses = [est.pose_at(T0_NS + int(round(x * 1e9))) for x in tq]
    return tq, np.array([q.p_WB for q in poses]), quat_wxyz_to_R(np.array([q.quat_wxyz for q in poses]))


def _errors(tq, p, R):
    dp = np.linalg.norm(p - _position(tq), axis=1)
    dth = np.linalg.norm(vee(np.swapaxes(_attitude(tq), -1, -2) @ R - np.eye(3)), axis=1)
    return dp.max(), dth.max()


# ------------------------------------------------------------------ Jacobians of the shifts
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_shift_jacobian_matches_finite_differences(sign):
    rng = np.random.default_rng(3)
    layout = Layout(n_encoders=1)
    x = plus(np.r_[np.eye(3).ravel(), np.zeros(layout.nominal_dim - 9)], rng.normal(0, 0.5, layout.dim), layout)
    x[21] = 1.0
    t_BI = np.array([0.2, -0.3, 0.52])
    w_m = np.array([0.4, -0.7, 1.1])  # measured rate; w_B = w_m - b_g depends on the state

    def shifted(xx):
        y = xx.copy()
        (lever_arm.to_imu_point if sign > 0 else lever_arm.to_body)(y, np.eye(layout.dim), t_BI, w_m - xx[15:18])
        return y

    y0 = shifted(x)
    J = lever_arm.shift_jacobian(x[:9].reshape(3, 3), t_BI, w_m - x[15:18], layout.dim, sign)
    eps = 1e-6
    Jn = np.empty((layout.dim, layout.dim))
    for j in range(layout.dim):
        d = np.zeros(layout.dim)
        d[j] = eps
        Jn[:, j] = (state_minus(shifted(plus(x, d, layout)), y0, layout)
                    - state_minus(shifted(plus(x, -d, layout)), y0, layout)) / (2 * eps)
    np.testing.assert_allclose(J, Jn, atol=1e-6)
    assert np.abs(J[EP:EP + 3, ETH:ETH + 3]).max() > 0.1 and np.abs(J[EV:EV + 3, EBG:EBG + 3]).max() > 0.1


def test_shift_round_trip_and_rows():
    rng = np.random.default_rng(5)
    layout = Layout(n_encoders=1)
    x = plus(np.r_[np.eye(3).ravel(), np.zeros(18), 1.0], rng.normal(0, 0.5, layout.dim), layout)
    A = rng.normal(size=(layout.dim, layout.dim))
    P = A @ A.T + np.eye(layout.dim)
    t_BI, w = np.array([0.0, 0.3, 0.52]), np.array([0.1, 0.2, -0.3])
    x1, P1 = x.copy(), P.copy()
    lever_arm.to_imu_point(x1, P1, t_BI, w)
    R = x[:9].reshape(3, 3)
    np.testing.assert_allclose(x1[9:12], x[9:12] + R @ t_BI, atol=1e-12)
    lever_arm.to_body(x1, P1, t_BI, w)
    np.testing.assert_allclose(x1, x, atol=1e-12)
    np.testing.assert_allclose(P1, P, atol=1e-9)
    rows = np.r_[x[9:12] + R @ t_BI, R_to_quat_wxyz(R)][None, :].copy()
    lever_arm.rows_to_body(rows, t_BI)
    np.testing.assert_allclose(rows[0, :3], x[9:12], atol=1e-12)


# ------------------------------------------------------------------ propagation
def test_rotated_offset_imu_gives_the_body_trajectory_of_an_imu_at_b():
    """IMU 0.5 m off and rotated (issue #13's mounting) on a rotating body: the same body trajectory
    as an IMU at B, both close to the truth; without the lever arm the error is metres."""
    t_BI = (0.1, 0.3, 0.35)  # |t_BI| = 0.47 m
    base = _errors(*_dead_reckon(_robot(), np.eye(3), (0, 0, 0)))
    mounted = _dead_reckon(_robot(R_BI_ROBOT, t_BI), R_BI_ROBOT, t_BI)
    err = _errors(*mounted)
    assert base[0] < 0.02 and base[1] < 2e-3, base
    assert err[0] < 0.02 and err[1] < 2e-3, err
    same = _dead_reckon(_robot(), np.eye(3), (0, 0, 0))
    assert np.abs(mounted[1] - same[1]).max() < 0.02
    # ignoring the lever arm (rotation only) integrates the centripetal terms as motion
    ignored = _errors(*_dead_reckon(_robot(R_BI_ROBOT), R_BI_ROBOT, t_BI))
    assert ignored[0] > 1.0, ignored


def test_rotation_alone_is_exact_and_identity_costs_nothing():
    """A rotated IMU at B gives the same trajectory as an unrotated one (to rounding); identity T_BI
    takes the unshifted path (no rotation matrix, no lever arm)."""
    a = _dead_reckon(_robot(R_BI_ROBOT), R_BI_ROBOT, (0, 0, 0), duration=8.0)
    b = _dead_reckon(_robot(), np.eye(3), (0, 0, 0), duration=8.0)
    np.testing.assert_allclose(a[1], b[1], atol=1e-6)
    est = Estimator(RobotDescription())
    assert est.R_BI is None and est.propagator.t_BI is None


def test_predict_with_lever_arm_matches_propagate():
    robot = _robot(R_BI_ROBOT, (0.0, 0.3, 0.52))
    t = np.arange(0.0, 2.0, 1.0 / robot.imu.rate_hz)
    g, a = imu_at(t, np.eye(3), (0.0, 0.3, 0.52))
    layout = Layout(n_encoders=1)
    pr = Propagator(robot.imu, layout, per_sample=False)
    for i in range(t.size):
        pr.append(t[i], tuple(g[i]) + tuple(a[i]), lambda: 0.0)
    x = np.r_[_attitude(0.0).ravel(), _position(0.0), _velocity(np.array([0.0]))[0], np.zeros(6), 1.0]
    P = np.eye(layout.dim) * 1e-6
    xp, Pp = pr.predict(x, P, 0.0, 1.5)
    k = pr.k
    x2, P2 = x.copy(), P.copy()
    pr.propagate(x2, P2, 0.0, 1.5)
    assert pr.k > k
    np.testing.assert_allclose(xp, x2, atol=1e-12)
    np.testing.assert_allclose(Pp, P2, atol=1e-15)
    np.testing.assert_allclose(x2[9:12], _position(1.5), atol=5e-3)
    np.testing.assert_allclose(x2[12:15], _velocity(np.array([1.5]))[0], atol=5e-3)
    assert np.all(np.linalg.eigvalsh(P2) > 0)


def test_refine_window_with_a_lever_arm_is_refused():
    from fusion.errors import EstimatorError

    with pytest.raises(EstimatorError, match="lever arm.*T_BI.translation_m"):
        Estimator(_robot(t_BI=(0.0, 0.3, 0.52)), refine_window=True)


# ------------------------------------------------------------------ wheel odometry and encoder frames
def _state_at(t, b_g=(0.0, 0.0, 0.0)):
    layout = Layout(n_encoders=1)
    x = np.r_[_attitude(t).ravel(), _position(t), _velocity(np.array([t]))[0], np.asarray(b_g), np.zeros(3), 1.0]
    return x, layout


def test_wheel_odometry_residual_is_zero_at_the_true_state():
    """The twist of O's origin in O, from the geometry (finite differences of O's position)."""
    t, h = 3.3, 1e-5
    R_BO = so3_exp(np.array([0.2, -0.1, 0.9]))
    t_BO = np.array([-0.25, 0.1, 0.05])
    cfg = WheelOdometryConfig(T_BO=Extrinsic(translation_m=tuple(t_BO), quat_wxyz=tuple(R_to_quat_wxyz(R_BO))))
    p_O = lambda tt: _position(tt) + _attitude(tt) @ t_BO  # noqa: E731
    v_O_W = (p_O(t + h) - p_O(t - h)) / (2 * h)
    z = (_attitude(t) @ R_BO).T @ v_O_W
    b_g = np.array([0.01, -0.02, 0.005])
    x, layout = _state_at(t, b_g)
    m = WheelOdometryModel(cfg).measurement(TwistMeasurement(0, z, np.zeros(3), np.zeros((6, 6))),
                                            _rate_B(np.array([t]))[0])
    X = np.zeros((1, layout.dim))
    np.testing.assert_allclose(m.residual(x, X, m.z, m.params), 0.0, atol=1e-7)
    # the gyro-bias error of a sigma point enters through w_B = w_m - b_g
    X[0, EBG + 2] = 0.1
    y = wheel_residual(x, X, m.z, m.params)[0]
    np.testing.assert_allclose(y, -R_BO.T @ np.cross([0.0, 0.0, -0.1], t_BO), atol=1e-9)
    assert np.allclose(m.R, np.eye(3) * cfg.velocity_sigma_floor_m_s ** 2)


def test_wheel_odometry_identity_frame_is_the_body_velocity():
    x, layout = _state_at(1.0)
    v_B = _attitude(1.0).T @ _velocity(np.array([1.0]))[0]
    m = WheelOdometryModel(WheelOdometryConfig()).measurement(TwistMeasurement(0, v_B, np.zeros(3), np.zeros((6, 6))),
                                                              np.array([5.0, 5.0, 5.0]))
    np.testing.assert_allclose(m.residual(x, np.zeros((1, layout.dim)), m.z, m.params), 0.0, atol=1e-12)


def test_wheel_odometry_lever_arm_needs_the_rate():
    from fusion.errors import EstimatorError

    cfg = WheelOdometryConfig(T_BO=Extrinsic(translation_m=(0.0, 0.3, 0.0)))
    with pytest.raises(EstimatorError, match="T_BO has a lever arm"):
        WheelOdometryModel(cfg).measurement(TwistMeasurement(0, np.zeros(3), np.zeros(3), np.zeros((6, 6))))


def test_encoder_contact_point_speed():
    t = 2.2
    c_B = np.array([0.05, -0.12, -0.1])
    x, layout = _state_at(t)
    w = _rate_B(np.array([t]))[0]
    v_c_B = _attitude(t).T @ _velocity(np.array([t]))[0] + np.cross(w, c_B)
    enc = EncoderModel(EncoderConfig(contact_point_B_m=tuple(c_B)), 0)
    assert enc.predicted_speed(x, w) == pytest.approx(v_c_B[0], abs=1e-12)
    enc.set_reference(0.0, 1000)
    m = enc.measurement(0.02, 1000 + 7, 32, w_B=w)
    X = np.zeros((1, layout.dim))
    assert m.residual(x, X, m.z, m.params)[0, 0] == pytest.approx(m.z[0] - v_c_B[0], abs=1e-12)
    plain = EncoderModel(EncoderConfig(), 0)
    assert plain.params.shape == (1,) and not plain.has_contact_arm
    assert plain.predicted_speed(x) == pytest.approx((_attitude(t).T @ x[12:15])[0])
