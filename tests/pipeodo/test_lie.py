"""Property tests for pipeodo.core.lie: round trips, Jacobians against finite differences, adjoint, batches."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from pipeodo.core import lie

settings.register_profile("pipeodo", max_examples=60, deadline=None)
settings.load_profile("pipeodo")

finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
unit_vec = arrays(np.float64, 3, elements=finite).filter(lambda v: np.linalg.norm(v) > 1e-3).map(
    lambda v: v / np.linalg.norm(v)
)
# angles over [0, pi], with extra weight at the two ends where the formulas switch branches
angle = st.one_of(
    st.floats(0.0, np.pi),
    st.floats(0.0, 1e-3),
    st.floats(np.pi - 1e-3, np.pi),
    st.sampled_from([0.0, 1e-12, 1e-8, 1e-5, 1e-4, np.pi - 1e-6, np.pi - 1e-9, np.pi]),
)
rotvec = st.builds(lambda a, th: a * th, unit_vec, angle)
# strictly inside the ball of radius pi for Jacobian tests (Jr is singular at 2 pi only, but
# finite differences need Exp(phi + d) to stay on the same log branch)
rotvec_inner = st.builds(lambda a, th: a * th, unit_vec, st.one_of(st.floats(0.0, 3.0), st.floats(0.0, 1e-4)))
translation = arrays(np.float64, 3, elements=st.floats(-10.0, 10.0))
twist = st.builds(lambda rho, phi: np.concatenate([rho, phi]), translation, rotvec)


def rot_close(R1, R2, tol=1e-9):
    return np.max(np.abs(np.asarray(R1) - np.asarray(R2))) < tol


# ---------------------------------------------------------------------------------- so(3)
@given(arrays(np.float64, 3, elements=st.floats(-5, 5)), arrays(np.float64, 3, elements=st.floats(-5, 5)))
def test_hat_is_cross_product_and_vee_inverts_it(a, b):
    K = lie.hat(a)
    assert np.allclose(K @ b, np.cross(a, b), atol=1e-12)
    assert np.allclose(K, -K.T)
    assert np.array_equal(lie.vee(K), a)


@given(rotvec)
def test_so3_exp_is_a_rotation(phi):
    R = lie.so3_exp(phi)
    assert lie.is_rotation(R, 1e-12)


@given(rotvec)
def test_so3_log_exp_round_trip(phi):
    R = lie.so3_exp(phi)
    phi2 = lie.so3_log(R)
    assert np.linalg.norm(phi2) <= np.pi + 1e-12
    assert rot_close(lie.so3_exp(phi2), R, 1e-12)
    th = np.linalg.norm(phi)
    if th < np.pi - 1e-6:  # unique log away from pi
        assert np.allclose(phi2, phi, atol=1e-10)
    else:  # at pi the axis may flip sign: phi2 = +-phi
        assert min(np.linalg.norm(phi2 - phi), np.linalg.norm(phi2 + phi)) < 1e-6


@pytest.mark.parametrize("eps", [0.0, 1e-12, 1e-9, 1e-7, 1e-5, 1e-4, 1e-3, 2e-3])
def test_so3_log_near_pi_recovers_the_angle(eps):
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    th = np.pi - eps
    R = lie.so3_exp(axis * th)
    phi = lie.so3_log(R)
    assert abs(np.linalg.norm(phi) - th) < 1e-12
    assert rot_close(lie.so3_exp(phi), R, 1e-12)
    if eps > 0:
        assert np.allclose(phi, axis * th, atol=1e-9)


@given(rotvec, rotvec)
def test_so3_plus_minus_round_trip(phi1, phi2):
    R1, R2 = lie.so3_exp(phi1), lie.so3_exp(phi2)
    d = lie.so3_minus(R1, R2)
    assert rot_close(lie.so3_plus(R2, d), R1, 1e-9)
    assert rot_close(lie.so3_between(R2, R1), lie.so3_exp(d), 1e-9)


@given(rotvec_inner, arrays(np.float64, 3, elements=finite))
def test_right_jacobian_against_finite_differences(phi, u):
    d = 1e-6 * u
    lhs = lie.so3_exp(phi + d)
    rhs = lie.so3_exp(phi) @ lie.so3_exp(lie.so3_right_jacobian(phi) @ d)
    assert rot_close(lhs, rhs, 1e-10)  # second order: |d|^2 ~ 1e-12
    # and the perturbation that a first-order change really produces
    got = lie.so3_minus(lhs, lie.so3_exp(phi))
    assert np.allclose(got, lie.so3_right_jacobian(phi) @ d, atol=1e-11)


@given(rotvec_inner, arrays(np.float64, 3, elements=finite))
def test_left_jacobian_against_finite_differences(phi, u):
    d = 1e-6 * u
    lhs = lie.so3_exp(phi + d)
    rhs = lie.so3_exp(lie.so3_left_jacobian(phi) @ d) @ lie.so3_exp(phi)
    assert rot_close(lhs, rhs, 1e-10)
    assert np.allclose(lie.so3_left_jacobian(phi), lie.so3_right_jacobian(-phi))
    assert np.allclose(lie.so3_left_jacobian(phi), lie.so3_exp(phi) @ lie.so3_right_jacobian(phi))


@given(rotvec_inner)
def test_jacobian_inverses(phi):
    Jr = lie.so3_right_jacobian(phi)
    Jl = lie.so3_left_jacobian(phi)
    assert np.allclose(Jr @ lie.so3_right_jacobian_inv(phi), np.eye(3), atol=1e-9)
    assert np.allclose(Jl @ lie.so3_left_jacobian_inv(phi), np.eye(3), atol=1e-9)


@given(rotvec_inner, arrays(np.float64, 3, elements=finite))
def test_right_jacobian_inverse_is_the_derivative_of_log(phi, u):
    # Log(Exp(phi) Exp(d)) ~= phi + Jr^-1(phi) d
    d = 1e-6 * u
    got = lie.so3_log(lie.so3_exp(phi) @ lie.so3_exp(d))
    assert np.allclose(got, phi + lie.so3_right_jacobian_inv(phi) @ d, atol=1e-10)


def test_jacobians_at_zero_are_identity():
    for f in (lie.so3_right_jacobian, lie.so3_left_jacobian, lie.so3_right_jacobian_inv, lie.so3_left_jacobian_inv):
        assert np.allclose(f(np.zeros(3)), np.eye(3), atol=1e-15)


def test_jacobian_series_branch_is_continuous():
    axis = np.array([1.0, 2.0, -2.0]) / 3.0
    for f in (lie.so3_right_jacobian, lie.so3_right_jacobian_inv):
        below = f(axis * (1e-4 * (1 - 1e-9)))
        above = f(axis * (1e-4 * (1 + 1e-9)))
        assert np.max(np.abs(below - above)) < 1e-12


# ---------------------------------------------------------------------------------- quaternions
@given(rotvec)
def test_quaternion_matrix_round_trip_and_sign(phi):
    R = lie.so3_exp(phi)
    q = lie.R_to_quat_wxyz(R)
    assert abs(np.linalg.norm(q) - 1.0) < 1e-12
    assert q[0] >= 0.0
    assert rot_close(lie.quat_wxyz_to_R(q), R, 1e-12)
    # q and -q are the same rotation
    assert rot_close(lie.quat_wxyz_to_R(-q), R, 1e-12)
    # wxyz order: w = cos(theta/2), (x, y, z) = sin(theta/2) axis
    th = np.linalg.norm(phi)
    if 1e-6 < th < np.pi - 1e-6:
        assert np.allclose(q, np.concatenate([[np.cos(th / 2)], np.sin(th / 2) * phi / th]), atol=1e-12)


@given(rotvec, rotvec)
def test_quaternion_product_matches_matrix_product(phi1, phi2):
    q1 = lie.R_to_quat_wxyz(lie.so3_exp(phi1))
    q2 = lie.R_to_quat_wxyz(lie.so3_exp(phi2))
    assert rot_close(lie.quat_wxyz_to_R(lie.quat_wxyz_multiply(q1, q2)), lie.so3_exp(phi1) @ lie.so3_exp(phi2), 1e-12)


def test_quaternion_order_conversions():
    q = np.array([0.1, 0.2, 0.3, 0.4])
    assert np.array_equal(lie.quat_wxyz_to_xyzw(q), [0.2, 0.3, 0.4, 0.1])
    assert np.array_equal(lie.quat_xyzw_to_wxyz(lie.quat_wxyz_to_xyzw(q)), q)
    # 90 deg about z
    R = lie.quat_wxyz_to_R([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    assert np.allclose(R @ [1, 0, 0], [0, 1, 0])


# ---------------------------------------------------------------------------------- SE(3)
@given(twist)
def test_se3_exp_log_round_trip(xi):
    T = lie.se3_exp(xi)
    assert lie.is_rotation(T[:3, :3], 1e-12)
    assert np.array_equal(T[3], [0, 0, 0, 1])
    xi2 = lie.se3_log(T)
    assert np.allclose(lie.se3_exp(xi2), T, atol=1e-8)
    if np.linalg.norm(xi[3:]) < np.pi - 1e-6:
        assert np.allclose(xi2, xi, atol=1e-8)


@given(twist)
def test_se3_hat_vee_and_matrix_exponential(xi):
    from scipy.linalg import expm

    Xi = lie.se3_hat(xi)
    assert np.array_equal(lie.se3_vee(Xi), xi)
    assert np.allclose(lie.se3_exp(xi), expm(Xi), atol=1e-8)


@given(twist, twist)
def test_se3_plus_minus_inverse(xi1, xi2):
    T1, T2 = lie.se3_exp(xi1), lie.se3_exp(xi2)
    assert np.allclose(lie.se3_inverse(T1) @ T1, np.eye(4), atol=1e-12)
    d = lie.se3_minus(T1, T2)
    assert np.allclose(lie.se3_plus(T2, d), T1, atol=1e-7)
    assert np.allclose(lie.se3_between(T2, T1), lie.se3_inverse(T2) @ T1)


@given(twist, twist)
def test_adjoint_identity(xi_T, xi):
    T = lie.se3_exp(xi_T)
    xi = xi * 0.1
    lhs = T @ lie.se3_exp(xi) @ lie.se3_inverse(T)
    rhs = lie.se3_exp(lie.se3_adjoint(T) @ xi)
    assert np.allclose(lhs, rhs, atol=1e-8)


def test_se3_pose_arrays_round_trip():
    xi = np.array([1.0, -2.0, 0.5, 0.3, -0.2, 0.1])
    T = lie.se3_exp(xi)
    q, p = lie.se3_to_pose_arrays(T)
    assert np.allclose(lie.se3_from_Rp(lie.quat_wxyz_to_R(q), p), T)


# ---------------------------------------------------------------------------------- batches
def test_batch_shapes_and_agreement_with_single_calls():
    rng = np.random.default_rng(3)
    phi = rng.normal(size=(4, 5, 3))
    phi[0, 0] = 0.0
    phi[0, 1] = [np.pi, 0, 0]
    phi[0, 2] = [1e-9, 0, 0]
    R = lie.so3_exp(phi)
    assert R.shape == (4, 5, 3, 3)
    assert lie.so3_log(R).shape == (4, 5, 3)
    assert lie.hat(phi).shape == (4, 5, 3, 3)
    assert lie.so3_right_jacobian(phi).shape == (4, 5, 3, 3)
    assert lie.so3_right_jacobian_inv(phi).shape == (4, 5, 3, 3)
    q = lie.R_to_quat_wxyz(R)
    assert q.shape == (4, 5, 4)
    assert lie.quat_wxyz_to_R(q).shape == (4, 5, 3, 3)
    assert lie.is_rotation(R).shape == (4, 5) and lie.is_rotation(R).all()
    for idx in [(0, 0), (0, 1), (0, 2), (2, 3), (3, 4)]:
        assert np.allclose(R[idx], lie.so3_exp(phi[idx]), atol=1e-14)
        assert np.allclose(lie.so3_log(R)[idx], lie.so3_log(R[idx]), atol=1e-14)
        assert np.allclose(q[idx], lie.R_to_quat_wxyz(R[idx]), atol=1e-14)
        assert np.allclose(lie.so3_right_jacobian(phi)[idx], lie.so3_right_jacobian(phi[idx]))
    xi = rng.normal(size=(7, 6))
    T = lie.se3_exp(xi)
    assert T.shape == (7, 4, 4)
    assert lie.se3_log(T).shape == (7, 6)
    assert lie.se3_adjoint(T).shape == (7, 6, 6)
    assert lie.se3_inverse(T).shape == (7, 4, 4)
    assert np.allclose(lie.se3_log(T)[5], lie.se3_log(T[5]))
    # broadcasting in plus: one rotation, many perturbations
    Rb = lie.so3_plus(R[0, 3], phi[1])
    assert Rb.shape == (5, 3, 3)


def test_normalize_projects_onto_so3():
    rng = np.random.default_rng(4)
    R = lie.so3_exp(rng.normal(size=(10, 3)))
    noisy = R + 1e-4 * rng.normal(size=R.shape)
    Rn = lie.so3_normalize(noisy)
    assert lie.is_rotation(Rn, 1e-12).all()
    assert np.max(np.abs(Rn - R)) < 1e-3
