"""IMU preintegration: deltas against the analytic trajectory, bias Jacobians against finite
differences, and the 9x9 covariance against a Monte Carlo of noisy IMU."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2
from test_window_synthetic import Truth, imu_samples, true_deltas

from fusion.window.preintegration import PreintegrationError, preintegrate
from pipeodo.core.lie import so3_log


def ZERO(t):
    return np.zeros((np.size(t), 3))


@pytest.mark.parametrize("kind", ["curve", "straight"])
def test_deltas_equal_the_integration_of_the_analytic_trajectory(kind):
    tr = Truth(kind=kind, phase=0.4, G=0.3, Gw=3.0)
    t, g, a = imu_samples(tr, 0.0, 4.0, 1000.0, ZERO, ZERO)
    pre = preintegrate(t, g, a, 1.0, 3.0, np.zeros(3), np.zeros(3), 1e-4, 1e-3)
    dR, dv, dp = true_deltas(tr, 1.0, 3.0)
    assert np.linalg.norm(so3_log(dR.T @ pre.dR)) < 1e-6
    # |dv| ~ 20 m/s, |dp| ~ 20 m over 2 s: the midpoint scheme at 1 kHz is good to ~1e-7 relative
    assert np.max(np.abs(pre.dv - dv)) < 1e-5
    assert np.max(np.abs(pre.dp - dp)) < 1e-5
    # keyframes between samples (interpolated ends) and at 200 Hz: second order, still small
    t2, g2, a2 = imu_samples(tr, 0.0, 4.0, 200.0, ZERO, ZERO)
    pre2 = preintegrate(t2, g2, a2, 1.0013, 2.9971, np.zeros(3), np.zeros(3), 1e-4, 1e-3)
    dR, dv, dp = true_deltas(tr, 1.0013, 2.9971)
    assert np.linalg.norm(so3_log(dR.T @ pre2.dR)) < 2e-5
    assert np.max(np.abs(pre2.dv - dv)) < 2e-4
    assert np.max(np.abs(pre2.dp - dp)) < 2e-4


def test_biases_are_removed():
    tr = Truth(kind="curve", phase=1.0)
    bg = np.array([2e-3, -1e-3, 3e-3])
    ba = np.array([0.05, -0.02, 0.03])
    t, g, a = imu_samples(tr, 0.0, 3.0, 1000.0, lambda t: np.tile(bg, (np.size(t), 1)),
                          lambda t: np.tile(ba, (np.size(t), 1)))
    pre = preintegrate(t, g, a, 0.5, 2.5, bg, ba, 1e-4, 1e-3)
    dR, _dv, dp = true_deltas(tr, 0.5, 2.5)
    assert np.linalg.norm(so3_log(dR.T @ pre.dR)) < 1e-6
    assert np.max(np.abs(pre.dp - dp)) < 1e-5


def test_bias_jacobians_match_finite_differences():
    tr = Truth(kind="curve", phase=0.2, G=0.3, Gw=3.0)
    t, g, a = imu_samples(tr, 0.0, 3.0, 200.0, ZERO, ZERO)
    bg0 = np.array([1e-3, -2e-3, 5e-4])
    ba0 = np.array([0.02, 0.01, -0.03])
    pre = preintegrate(t, g, a, 0.3, 2.3, bg0, ba0, 1e-4, 1e-3)
    eps = 1e-6
    for c in range(3):
        d = np.zeros(3)
        d[c] = eps
        pg = preintegrate(t, g, a, 0.3, 2.3, bg0 + d, ba0, 1e-4, 1e-3)
        pa = preintegrate(t, g, a, 0.3, 2.3, bg0, ba0 + d, 1e-4, 1e-3)
        np.testing.assert_allclose(so3_log(pre.dR.T @ pg.dR) / eps, pre.J_R_bg[:, c], atol=1e-5, rtol=1e-4)
        np.testing.assert_allclose((pg.dv - pre.dv) / eps, pre.J_v_bg[:, c], atol=1e-4, rtol=1e-4)
        np.testing.assert_allclose((pg.dp - pre.dp) / eps, pre.J_p_bg[:, c], atol=1e-4, rtol=1e-4)
        np.testing.assert_allclose((pa.dv - pre.dv) / eps, pre.J_v_ba[:, c], atol=1e-5, rtol=1e-5)
        np.testing.assert_allclose((pa.dp - pre.dp) / eps, pre.J_p_ba[:, c], atol=1e-5, rtol=1e-5)
    # first-order correction is close to re-integration for a realistic bias change
    dbg = np.array([3e-4, -2e-4, 1e-4])
    dba = np.array([0.01, -0.005, 0.004])
    re = preintegrate(t, g, a, 0.3, 2.3, bg0 + dbg, ba0 + dba, 1e-4, 1e-3)
    dR, _dv, dp = pre.corrected(bg0 + dbg, ba0 + dba)
    assert np.linalg.norm(so3_log(re.dR.T @ dR)) < 1e-7
    assert np.max(np.abs(re.dp - dp)) < 1e-6


def test_covariance_is_consistent_with_noisy_imu():
    """NEES of the deltas from noisy IMU (robot noise densities) over 300 runs lies in its band."""
    rng = np.random.default_rng(7)
    tr = Truth(kind="curve", phase=0.9)
    sg, sa = 2.4e-4, 1.8e-3
    t, g, a = imu_samples(tr, 0.0, 1.2, 200.0, ZERO, ZERO)
    ref = preintegrate(t, g, a, 0.1, 1.1, np.zeros(3), np.zeros(3), sg, sa)
    Pi = np.linalg.inv(ref.cov)
    n = 300
    nees = np.empty(n)
    for i in range(n):
        tn, gn, an = imu_samples(tr, 0.0, 1.2, 200.0, ZERO, ZERO, sg, sa, rng)
        pre = preintegrate(tn, gn, an, 0.1, 1.1, np.zeros(3), np.zeros(3), sg, sa)
        e = np.concatenate([so3_log(ref.dR.T @ pre.dR), pre.dv - ref.dv, pre.dp - ref.dp])
        nees[i] = e @ Pi @ e
    lo, hi = chi2.ppf([0.005, 0.995], 9 * n) / n
    assert lo < nees.mean() < hi, (nees.mean(), lo, hi)


def test_bad_input_names_the_problem():
    with pytest.raises(PreintegrationError, match="expected t1 > t0"):
        preintegrate(np.arange(3.0), np.zeros((3, 3)), np.zeros((3, 3)), 2.0, 1.0, np.zeros(3), np.zeros(3), 1e-4, 1e-3)
    with pytest.raises(PreintegrationError, match="expected matching non-empty"):
        preintegrate(np.arange(3.0), np.zeros((2, 3)), np.zeros((3, 3)), 0.0, 1.0, np.zeros(3), np.zeros(3), 1e-4, 1e-3)
