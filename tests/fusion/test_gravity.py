"""The accelerometer tilt update ("gravity"): model battery and IMU-only attitude on synthetic hand-held
motion (truth generated here, measured through the simulator's ImuModel with 10-bit quantisation)."""

from __future__ import annotations

import numpy as np
import pytest

from fusion.estimator import Estimator
from fusion.init import initial_covariance
from fusion.models import gravity
from fusion.models.measurement import Measurement, Rejection
from fusion.sigma_points import merwe_weights
from fusion.state import EBA, ETH, EV, NBA, NR, NV, Layout, new_nominal
from fusion.update import unscented_update
from pipeodo.core.config import ImuConfig, RobotDescription
from pipeodo.core.lie import hat, quat_wxyz_to_R, so3_exp
from pipeodo.core.types import ImuSample
from pipeodo.services.sim.imu_model import ImuModel

LAYOUT = Layout(n_encoders=1)


def _state(rng, v_W=(0.0, 0.0, 0.0)):
    x = new_nominal(LAYOUT)
    x[NR:NR + 9] = so3_exp(rng.normal(0, 0.5, 3)).ravel()
    x[NBA:NBA + 3] = rng.normal(0, 0.05, 3)
    x[NV:NV + 3] = v_W
    return x


def _model(**kw):
    return gravity.GravityModel(0.02, 0.05, 1.5, 3.0, **kw)


def test_residual_is_zero_at_the_true_state():
    rng = np.random.default_rng(1)
    x = _state(rng, v_W=(0.3, -0.1, 0.05))
    w = np.array([0.1, -0.3, 0.5])
    z = gravity.predicted(x, w)
    params = np.array([gravity.G_M_S2, -1.0, -1.0, *w])
    Y = gravity.residual(x, np.zeros((1, LAYOUT.dim)), z, params)
    np.testing.assert_allclose(Y, 0.0, atol=1e-12)


def test_jacobian_matches_finite_differences():
    """dh/dtheta = [R^T g_up]x (right perturbation), dh/db_a = I, dh/dv = [w]x R^T."""
    rng = np.random.default_rng(2)
    x = _state(rng, v_W=(0.4, 0.2, -0.1))
    w = np.array([0.2, -0.1, 0.3])
    params = np.array([gravity.G_M_S2, -1.0, -1.0, *w])
    z = np.zeros(3)
    R = x[NR:NR + 9].reshape(3, 3)
    u = R.T @ np.array([0.0, 0.0, gravity.G_M_S2])
    v_B = R.T @ x[NV:NV + 3]
    H = np.zeros((3, LAYOUT.dim))
    H[:, ETH:ETH + 3] = hat(u) + hat(w) @ hat(v_B)
    H[:, EV:EV + 3] = hat(w) @ R.T
    H[:, EBA:EBA + 3] = np.eye(3)
    eps = 1e-6
    X = np.zeros((2 * LAYOUT.dim, LAYOUT.dim))
    for j in range(LAYOUT.dim):
        X[2 * j, j], X[2 * j + 1, j] = eps, -eps
    Y = gravity.residual(x, X, z, params)
    H_fd = -(Y[0::2] - Y[1::2]).T / (2 * eps)  # Y = z - h
    np.testing.assert_allclose(H_fd, H, atol=1e-6)


def test_nis_is_chi_square_on_synthetic_data():
    """True states drawn from P, z = h(x_true) + noise(R): the mean NIS of the unscented update is m."""
    rng = np.random.default_rng(3)
    W = merwe_weights(LAYOUT.dim)
    P0 = initial_covariance(LAYOUT, [0.02], theta_sigma=(0.03, 0.03, 0.1), vel_sigma=0.05)
    L = np.linalg.cholesky(P0)
    model = _model()
    nis = []
    for _ in range(400):
        x_hat = _state(rng)
        dx = L @ rng.standard_normal(LAYOUT.dim)
        x_true = x_hat.copy()
        x_true[NR:NR + 9] = (x_hat[NR:NR + 9].reshape(3, 3) @ so3_exp(dx[ETH:ETH + 3])).ravel()
        x_true[NV:NV + 3] += dx[EV:EV + 3]
        x_true[NBA:NBA + 3] += dx[EBA:EBA + 3]
        w = rng.normal(0, 0.2, 3)
        # a window of 20 samples of the true force with white noise, no rotation within it
        f = gravity.predicted(x_true, w) + model.sigma_w * rng.standard_normal((20, 3))
        m = model.measurement(np.arange(20) * 0.005, np.tile(w, (20, 1)), f, np.zeros(3))
        assert isinstance(m, Measurement)
        # the data are white here: take the noise the model states for white data only
        R = np.eye(3) * (model.sigma_w ** 2 / 20)
        res = unscented_update(x_hat.copy(), P0.copy(), W, 1, 0, m.residual, m.z, R, 1e9, m.params, False)
        nis.append(res.nis)
    assert 3.0 * 0.85 < np.mean(nis) < 3.0 * 1.15


def test_noise_grows_with_acceleration_and_rate():
    model = _model()
    t = np.arange(20) * 0.005
    still = model.measurement(t, np.zeros((20, 3)), np.tile([0, 0, 9.80665], (20, 1)), np.zeros(3))
    moving = model.measurement(t, np.tile([0, 0, 1.0], (20, 1)), np.tile([0, 0.5, 10.5], (20, 1)), np.zeros(3))
    assert still.R[0, 0] == pytest.approx(0.05 ** 2 + 0.02 ** 2 / 20)
    assert moving.R[0, 0] > 10 * still.R[0, 0]


@pytest.mark.parametrize("bad", ["gyro", "accel", "bias", "context"])
def test_nonfinite_input_is_rejected(bad):
    t = np.arange(5) * 0.01
    g, a, b = np.zeros((5, 3)), np.tile([0, 0, 9.8], (5, 1)), np.zeros(3)
    ctx = a.copy()
    {"gyro": g, "accel": a, "bias": b[None, :], "context": ctx}[bad][0, 1] = np.nan
    out = _model().measurement(t, g, a, b, ctx)
    assert isinstance(out, Rejection) and out.reason == "nonfinite"


def test_large_deviation_and_rate_are_rejected():
    t = np.arange(5) * 0.01
    m = _model()
    assert m.measurement(t, np.zeros((5, 3)), np.tile([0, 0, 12.0], (5, 1)), np.zeros(3)).reason == "accelerating"
    spin = m.measurement(t, np.tile([0, 0, 4.0], (5, 1)), np.tile([0, 0, 9.8], (5, 1)), np.zeros(3))
    assert spin.reason == "rotating"


def test_derotation_brings_the_force_into_the_last_samples_axes():
    """A constant world-fixed force seen from a body turning at 1 rad/s: all de-rotated samples agree."""
    n, dt = 21, 0.005
    t = np.arange(n) * dt
    w = np.tile([0.0, 1.0, 0.0], (n, 1))
    f_W = np.array([0.0, 0.0, 9.80665])
    R = [so3_exp(np.array([0.0, 1.0, 0.0]) * ti) for ti in t]  # R_WB(t)
    f = np.array([Ri.T @ f_W for Ri in R])
    out = gravity.derotate_to_end(t, w, f)
    np.testing.assert_allclose(out, np.tile(f[-1], (n, 1)), atol=1e-9)


# ---------------------------------------------------------------------------------- hand-held motion
def handheld_truth(seed: int, rate: float, T: float, wmax: float = 1.5, amp: float = 0.03):
    """Smooth random rotation (sum of sines per axis, peak wmax rad/s) and small linear accelerations
    (sines of amplitude <= amp m at 0.3-1.5 Hz): t (s), R_WB, a_W, w_B."""
    rng = np.random.default_rng(seed)
    n = int(T * rate)
    t = np.arange(n) / rate
    w = np.zeros((n, 3))
    a_W = np.zeros((n, 3))
    for a in range(3):
        for _ in range(4):
            w[:, a] += rng.uniform(0.2, 1.0) * np.sin(2 * np.pi * rng.uniform(0.05, 0.8) * t + rng.uniform(0, 6.3))
        for _ in range(3):
            f, A = rng.uniform(0.3, 1.5), amp * rng.uniform(0.3, 1.0)
            a_W[:, a] -= A * (2 * np.pi * f) ** 2 * np.sin(2 * np.pi * f * t + rng.uniform(0, 6.3))
    w *= wmax / np.abs(w).max()
    R = np.empty((n, 3, 3))
    R[0] = so3_exp(rng.normal(0, 0.3, 3))
    for i in range(1, n):
        R[i] = R[i - 1] @ so3_exp(0.5 * (w[i - 1] + w[i]) / rate)
    return t, R, a_W, w


def tilt_rms_deg(seed: int, sensors, rate: float = 100.0, bits: int = 10, T: float = 30.0) -> tuple[float, Estimator]:
    t, R, a_W, w = handheld_truth(seed, rate, T)
    robot = RobotDescription(imu=ImuConfig(rate_hz=rate, resolution_bits=bits))
    batch = ImuModel(robot.imu, np.random.default_rng(seed + 100), quantisation_bits=bits).measure(
        (t * 1e9).astype(np.int64) + 10**9, R, a_W, w)
    est = Estimator(robot, sensors=set(sensors))
    for i in range(t.size):
        est.feed(ImuSample(int(batch.t_ns[i]), batch.gyro_B[i], batch.accel_B[i]))
    est.flush()
    te, _, q = est.trajectory_arrays()
    idx = np.searchsorted(batch.t_ns, te)
    ok = (idx < t.size) & (batch.t_ns[np.minimum(idx, t.size - 1)] == te)
    up_est = np.array([quat_wxyz_to_R(qq)[2] for qq in q[ok]])  # rows: R^T e_z
    up_true = R[idx[ok], 2]
    tilt = np.arccos(np.clip(np.sum(up_est * up_true, axis=1), -1.0, 1.0))
    return float(np.degrees(np.sqrt(np.mean(tilt ** 2)))), est


@pytest.mark.parametrize("seed", [1, 2])
def test_imu_only_tilt_is_well_below_gyro_integration(seed):
    with_gravity, est = tilt_rms_deg(seed, ("imu", "gravity"))
    gyro_only, _ = tilt_rms_deg(seed, ("imu",))
    assert est.stats()["fused"]["gravity"] > 100
    assert with_gravity < 0.5 * gyro_only
    assert with_gravity < 2.5


def test_a_30_hz_imu_is_accepted_and_aided():
    with_gravity, est = tilt_rms_deg(3, ("imu", "gravity"), rate=30.0, T=20.0)
    gyro_only, _ = tilt_rms_deg(3, ("imu",), rate=30.0, T=20.0)
    st = est.stats()
    assert st["initialised"] and st["fused"]["gravity"] > 50  # ~10 Hz over 20 s, some gated
    assert with_gravity < 0.5 * gyro_only
