"""State plus/minus, compiled SO(3) kernels, sigma points against filterpy, the shared update."""

import numpy as np
import pytest
from filterpy.kalman import MerweScaledSigmaPoints

from fusion._so3 import exp3, log3, mat_to_quat_wxyz
from fusion.sigma_points import merwe_weights, sigma_points
from fusion.state import Layout, new_nominal, plus, state_minus
from fusion.update import gate_threshold, ukf_correct
from pipeodo.core.lie import R_to_quat_wxyz, so3_exp, so3_log


def test_so3_kernels_match_lie():
    rng = np.random.default_rng(0)
    for phi in list(rng.normal(0, 1.0, (20, 3))) + [np.array([1e-9, 0, 0]), np.array([0, np.pi - 1e-4, 0])]:
        E = np.empty((3, 3))
        exp3(phi[0], phi[1], phi[2], E)
        np.testing.assert_allclose(E, so3_exp(phi), atol=1e-12)
        out = np.empty(3)
        log3(E, out)
        np.testing.assert_allclose(out, so3_log(E), atol=1e-7)
        q = np.empty(4)
        mat_to_quat_wxyz(E, q)
        np.testing.assert_allclose(q, R_to_quat_wxyz(E), atol=1e-12)


def test_plus_minus_round_trip():
    lay = Layout(n_encoders=2, n_clones=1)
    rng = np.random.default_rng(1)
    x = plus(new_nominal(lay), rng.normal(0, 0.5, lay.dim), lay)
    dx = rng.normal(0, 0.3, lay.dim)
    y = plus(x, dx, lay)
    np.testing.assert_allclose(state_minus(y, x, lay), dx, atol=1e-10)
    assert lay.dim == 15 + 2 + 6 and len(lay.names()) == lay.dim


def test_sigma_points_and_weights_match_filterpy():
    n = 16
    rng = np.random.default_rng(2)
    A = rng.normal(size=(n, n))
    P = A @ A.T + n * np.eye(n)
    for alpha, beta, kappa in ((1.0, 2.0, 0.0), (0.5, 2.0, 1.0)):
        w = merwe_weights(n, alpha, beta, kappa)
        ref = MerweScaledSigmaPoints(n, alpha=alpha, beta=beta, kappa=kappa)
        np.testing.assert_allclose(w.Wm, ref.Wm, atol=1e-12)
        np.testing.assert_allclose(w.Wc, ref.Wc, atol=1e-12)
        X = sigma_points(P, w)
        np.testing.assert_allclose(X, ref.sigma_points(np.zeros(n), P), atol=1e-9)
        # the weighted sample covariance reproduces P
        np.testing.assert_allclose((X.T * w.Wc) @ X, P, atol=1e-9)


def test_sigma_points_repair_non_spd():
    w = merwe_weights(3)
    P = np.diag([1.0, 1e-30, 1.0])
    P[0, 1] = P[1, 0] = 1e-3  # indefinite
    X = sigma_points(P, w)
    assert np.all(np.isfinite(X))


def _linear_residual_factory(H):
    def fn(x, X, z, params):
        return z[None, :] - X @ H.T  # h(x (+) dx) = H dx for a linear test model (x = 0)
    return fn


def test_unscented_update_equals_kalman_for_linear_model():
    """With a linear measurement, the unscented update is exactly the Kalman update."""
    from fusion.update import unscented_update

    lay = Layout(n_encoders=1)
    n = lay.dim
    rng = np.random.default_rng(3)
    A = rng.normal(size=(n, n)) * 0.1
    P = A @ A.T + 0.01 * np.eye(n)
    H = np.zeros((3, n))
    H[:, 6:9] = np.eye(3)  # observe velocity: plus() is additive there
    R = np.eye(3) * 0.02
    z = np.array([0.1, -0.05, 0.02])
    x = new_nominal(lay)
    P1 = P.copy()
    res = unscented_update(x, P1, merwe_weights(n), 1, 0, _linear_residual_factory(H), z, R, 1e9, np.zeros(1))
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    np.testing.assert_allclose(x[12:15], (K @ z)[6:9], atol=1e-12)
    P_kf = P - K @ S @ K.T
    # the reset Jacobian acts on the rotation block; compare the rest
    np.testing.assert_allclose(P1[3:, 3:], P_kf[3:, 3:], atol=1e-12)
    assert res.accepted and res.nis == pytest.approx(float(z @ np.linalg.solve(S, z)), rel=1e-10)


def test_gate_rejects_outlier_and_leaves_state():
    n = 4
    X = np.zeros((2 * n + 1, n))
    Y = np.full((2 * n + 1, 1), 100.0)
    P = np.eye(n)
    x = np.zeros(22)
    x[0:9] = np.eye(3).ravel()
    w = merwe_weights(n)
    dx = np.zeros(n)
    nis, ok, _ = ukf_correct(x, P, X, Y, w.Wm, w.Wc, np.eye(1), gate_threshold(1, 0.999), False, 1, 0, dx)
    assert not ok and nis == pytest.approx(1e4)
    np.testing.assert_array_equal(P, np.eye(n))
