"""IMU model against an analytic trajectory (helix with roll wobble, derivatives in closed form)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from pipeodo.core.config import ImuConfig, ImuSimTruth
from pipeodo.services.sim.imu_model import G_W, ImuModel, ar1, specific_force_B

RATE = 200.0


def _Rz(a):
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
    return R


def _Rx(a):
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    R[..., 0, 0], R[..., 1, 1], R[..., 1, 2], R[..., 2, 1], R[..., 2, 2] = 1.0, c, -s, s, c
    return R


def helix(n: int, rate: float = RATE, radius=2.0, omega=0.3, climb=0.05, roll_amp=0.2, roll_freq=1.3):
    """Body moving on a helix, x_B along the horizontal tangent, rolling sinusoidally.

    R_WB = Rz(psi) Rx(phi), psi = omega t + pi/2, phi = A sin(W t)
    w_B = Rx(phi)^T (0, 0, psi') + (phi', 0, 0)
    """
    t = np.arange(n) / rate
    p = np.stack([radius * np.cos(omega * t), radius * np.sin(omega * t), climb * t], axis=1)
    a = np.stack([-radius * omega**2 * np.cos(omega * t), -radius * omega**2 * np.sin(omega * t), 0 * t], axis=1)
    psi = omega * t + np.pi / 2
    W = 2 * np.pi * roll_freq
    phi = roll_amp * np.sin(W * t)
    dphi = roll_amp * W * np.cos(W * t)
    R = _Rz(psi) @ _Rx(phi)
    w = np.einsum("nji,j->ni", _Rx(phi), np.array([0.0, 0.0, omega])) + np.stack([dphi, 0 * t, 0 * t], axis=1)
    return t, p, R, a, w


def test_helix_fixture_is_self_consistent():
    # the analytic w_B matches the finite-difference rotation rate, a_W the second difference
    t, p, R, a, w = helix(2001, rate=2000.0)
    dR = np.swapaxes(R[1:-1], 1, 2) @ (R[2:] - R[:-2]) * (2000.0 / 2)
    w_fd = np.stack([dR[:, 2, 1], dR[:, 0, 2], dR[:, 1, 0]], axis=1)
    assert np.max(np.abs(w_fd - w[1:-1])) < 2e-3
    a_fd = (p[2:] - 2 * p[1:-1] + p[:-2]) * 2000.0**2
    assert np.max(np.abs(a_fd - a[1:-1])) < 1e-4


def test_specific_force_at_rest_level_reads_plus_g():
    R = np.repeat(np.eye(3)[None], 4, axis=0)
    f = specific_force_B(R, np.zeros((4, 3)))
    assert np.allclose(f, [0, 0, 9.80665])
    # upside down: gravity reaction along -z_B
    Rflip = np.repeat(np.diag([1.0, -1.0, -1.0])[None], 4, axis=0)
    assert np.allclose(specific_force_B(Rflip, np.zeros((4, 3))), [0, 0, -9.80665])


def _chi2_ok(resid: np.ndarray, sigma: float, p: float = 1e-4) -> bool:
    """Two-sided chi-square test of resid ~ N(0, sigma^2) i.i.d."""
    k = resid.size
    x = float(np.sum((resid / sigma) ** 2))
    lo, hi = stats.chi2.ppf(p / 2, k), stats.chi2.ppf(1 - p / 2, k)
    return lo < x < hi


def test_noise_is_white_with_configured_density():
    cfg = ImuConfig()
    model = ImuModel(cfg, np.random.default_rng(1), quantisation_bits=None)
    n = 20000
    t, _, R, a, w = helix(n)
    out = model.measure(np.round(t * 1e9).astype(np.int64), R, a, w)
    f = specific_force_B(R, a)
    C_g, C_a = model.truth.gyro_C, model.truth.accel_C
    r_g = out.gyro_B - w @ C_g.T - out.gyro_bias_B
    r_a = out.accel_B - f @ C_a.T - out.accel_bias_B
    sg = cfg.gyro_noise_density_rad_s_sqrt_hz * np.sqrt(RATE)
    sa = cfg.accel_noise_density_m_s2_sqrt_hz * np.sqrt(RATE)
    assert _chi2_ok(r_g, sg)
    assert _chi2_ok(r_a, sa)
    assert not _chi2_ok(r_g, 1.1 * sg)  # the test has power: 10 % off is rejected
    # white: lag-1 autocorrelation ~ 0 (|rho| < 4 / sqrt(N))
    for r in (r_g, r_a):
        rho = np.sum(r[1:] * r[:-1], axis=0) / np.sum(r * r, axis=0)
        assert np.all(np.abs(rho) < 4 / np.sqrt(n))


def test_biases_random_walk_and_gauss_markov_statistics():
    # random walk only: increments are N(0, (density * sqrt(dt))^2)
    cfg = ImuConfig(gyro_bias_instability_rad_s=0.0, accel_bias_instability_m_s2=0.0)
    n = 20000
    t, _, R, a, w = helix(n)
    out = ImuModel(cfg, np.random.default_rng(2)).measure(np.round(t * 1e9).astype(np.int64), R, a, w)
    dt = 1 / RATE
    assert _chi2_ok(np.diff(out.gyro_bias_B, axis=0), cfg.gyro_random_walk_rad_s2_sqrt_hz * np.sqrt(dt))
    assert _chi2_ok(np.diff(out.accel_bias_B, axis=0), cfg.accel_random_walk_m_s3_sqrt_hz * np.sqrt(dt))

    # Gauss-Markov only (random walk made negligible): stationary sigma and e^(-dt/tau) correlation
    cfg = ImuConfig(gyro_random_walk_rad_s2_sqrt_hz=1e-12, gyro_bias_instability_rad_s=1e-3,
                    sim=ImuSimTruth(gyro_initial_bias_rad_s=0.0))
    tau = 0.05
    n = 40000
    t, _, R, a, w = helix(n)
    out = ImuModel(cfg, np.random.default_rng(3), bias_correlation_time_s=tau).measure(
        np.round(t * 1e9).astype(np.int64), R, a, w)
    b = out.gyro_bias_B
    assert np.allclose(np.std(b, axis=0), 1e-3, rtol=0.1)
    rho = np.sum(b[1:] * b[:-1], axis=0) / np.sum(b * b, axis=0)
    assert np.allclose(rho, np.exp(-dt / tau), atol=0.01)


def test_scale_misalignment_and_initial_bias_follow_the_drawn_truth():
    cfg = ImuConfig(sim=ImuSimTruth(gyro_scale_error_ppm=20000, accel_scale_error_ppm=20000, misalignment_rad=0.01,
                                    gyro_initial_bias_rad_s=0.05, accel_initial_bias_m_s2=0.3))
    model = ImuModel(cfg, np.random.default_rng(4), quantisation_bits=None)
    n = 4000
    t, _, R, a, w = helix(n, roll_amp=0.8, roll_freq=0.7, omega=0.8)
    out = model.measure(np.round(t * 1e9).astype(np.int64), R, a, w)
    # recover y = C x + b0 by least squares from the measurements: the drawn truth comes back
    X = np.hstack([w, np.ones((n, 1))])
    sol, *_ = np.linalg.lstsq(X, out.gyro_B, rcond=None)
    assert np.allclose(sol[:3].T, model.truth.gyro_C, atol=2e-3)
    assert np.allclose(sol[3], model.truth.gyro_initial_bias_B, atol=1e-3)
    assert np.max(np.abs(model.truth.gyro_C - np.eye(3))) > 0.005  # the imperfection is really there
    # the helix never accelerates along x_B; excite every axis (the model needs no consistent p here)
    a = a + 3.0 * np.stack([np.sin(1.1 * t), np.cos(0.7 * t), np.sin(0.4 * t + 1)], axis=1)
    out = model.measure(np.round(t * 1e9).astype(np.int64), R, a, w)
    f = specific_force_B(R, a)
    X = np.hstack([f, np.ones((n, 1))])
    sol, *_ = np.linalg.lstsq(X, out.accel_B, rcond=None)
    assert np.allclose(sol[:3].T, model.truth.accel_C, atol=5e-3)
    assert np.allclose(sol[3], model.truth.accel_initial_bias_B, atol=0.05)


def test_saturation_and_quantisation():
    cfg = ImuConfig(gyro_range_rad_s=0.5, accel_range_m_s2=12.0)
    model = ImuModel(cfg, np.random.default_rng(5), quantisation_bits=12)
    n = 2000
    t, _, R, a, w = helix(n, roll_amp=0.3, roll_freq=2.0)  # roll rate up to 3.8 rad/s > 0.5
    out = model.measure(np.round(t * 1e9).astype(np.int64), R, a, w)
    assert np.max(np.abs(out.gyro_B)) == pytest.approx(0.5)
    assert np.all(np.abs(out.gyro_B) <= 0.5)
    assert out.saturated.any() and not out.saturated.all()
    lsb = 0.5 / 2**11
    assert np.allclose(out.gyro_B / lsb, np.round(out.gyro_B / lsb), atol=1e-6)
    assert len(np.unique(out.gyro_B[:, 1])) > 5


def test_chunks_continue_the_bias_and_same_seed_repeats():
    cfg = ImuConfig()
    t, _, R, a, w = helix(1000)
    t_ns = np.round(t * 1e9).astype(np.int64)
    m = ImuModel(cfg, np.random.default_rng(6))
    o1 = m.measure(t_ns[:500], R[:500], a[:500], w[:500])
    o2 = m.measure(t_ns[500:], R[500:], a[500:], w[500:])
    step = cfg.gyro_random_walk_rad_s2_sqrt_hz / np.sqrt(RATE)
    jump = np.abs(o2.gyro_bias_B[0] - o1.gyro_bias_B[-1])
    assert np.all(jump < 6 * step + 1e-6)  # no restart at the chunk boundary
    m2 = ImuModel(cfg, np.random.default_rng(6))
    o1b = m2.measure(t_ns[:500], R[:500], a[:500], w[:500])
    assert np.array_equal(o1.gyro_B, o1b.gyro_B) and np.array_equal(o1.accel_B, o1b.accel_B)


def test_gravity_constant_is_designs():
    assert np.array_equal(G_W, [0.0, 0.0, -9.80665])


@pytest.mark.parametrize("phi", [0.0, 0.5, 0.999, 1 - 1e-7])
def test_ar1_equals_the_recursion(phi):
    rng = np.random.default_rng(7)
    d = rng.standard_normal((5000, 3))
    x0 = rng.standard_normal(3)
    ref = np.empty_like(d)
    x = x0
    for k in range(d.shape[0]):  # the definition, sample by sample
        x = phi * x + d[k]
        ref[k] = x
    assert np.allclose(ar1(d, phi, x0), ref, rtol=1e-9, atol=1e-9)
