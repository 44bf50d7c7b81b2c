"""Each window factor: zero residual at the true state (noise-free measurements from the
analytic trajectory) and Jacobians equal to finite differences on the manifold."""

from __future__ import annotations

import numpy as np
import pytest

from fusion.state import GRAVITY_W
from fusion.window.factors import (
    KF_DIM,
    BiasWalkFactor,
    BodyVelocityFactor,
    CylinderAxisFactor,
    EncoderFactor,
    FactorError,
    ImuFactor,
    NonholonomicFactor,
    PriorFactor,
    RelativePoseFactor,
    WindowState,
    sqrt_information,
)
from fusion.window.preintegration import preintegrate
from pipeodo.core.lie import so3_exp

from test_window_synthetic import Truth, imu_samples

T_KF = np.array([1.0, 1.5, 2.0])


def truth_state(kind="curve", scale=1.03):
    tr = Truth(kind=kind, phase=0.3, G=0.2, Gw=2.5)
    R, p, v, _, _ = tr.at(T_KF)
    bg = np.array([[1e-3, -2e-3, 5e-4]] * 3)
    ba = np.array([[0.02, 0.01, -0.03]] * 3)
    return tr, WindowState(R, p, v, bg, ba, np.array([scale]))


def random_state(st: WindowState, rng, size=0.05):
    return st.plus(rng.normal(size=st.dim) * size)


def check_jacobians(f, st: WindowState, eps=1e-6, tol=1e-5):
    r0, blocks = f.evaluate(st)
    K = st.n_keyframes
    for key, J in blocks:
        off = int(st.offsets(key))
        for c in range(J.shape[1]):
            d = np.zeros(st.dim)
            d[off + c] = eps
            rp, _ = f.evaluate(st.plus(d))
            d[off + c] = -eps
            rm, _ = f.evaluate(st.plus(d))
            fd = (rp - rm) / (2 * eps)
            np.testing.assert_allclose(J[:, c], fd, atol=tol, rtol=tol, err_msg=f"{f.name} key {key} column {c}")
    # keys without a block have no effect
    listed = {k for k, _ in blocks}
    for key in range(K):
        if key not in listed:
            d = np.zeros(st.dim)
            d[KF_DIM * key:KF_DIM * (key + 1)] = 0.01
            np.testing.assert_allclose(f.evaluate(st.plus(d))[0], r0, atol=1e-12)


def factors_at_truth():
    tr, st = truth_state()
    E = 1
    t, g, a = imu_samples(tr, 0.5, 2.5, 1000.0, lambda t: np.tile(st.b_g[0], (np.size(t), 1)), lambda t: np.tile(st.b_a[0], (np.size(t), 1)))
    pre = preintegrate(t, g, a, T_KF[0], T_KF[1], st.b_g[0] + [1e-4, 0, -1e-4], st.b_a[0] + [0.002, -0.001, 0.0], 2.4e-4, 1.8e-3)
    x0 = st.keyframe_vector(0)
    d_true = tr.arc(T_KF[0], T_KF[2])
    R, p, v = st.R, st.p, st.v
    out = [
        ImuFactor(0, 1, pre),
        BiasWalkFactor(0, 1, 0.5, 2e-5, 3e-4),
        PriorFactor(0, x0, np.eye(KF_DIM + E) * 1e-4, E),
        EncoderFactor(0, 2, d_true / st.s[0], 7e-4, 0, E),
        BodyVelocityFactor(1, R[1].T @ v[1], np.eye(3) * 1e-4),
        NonholonomicFactor(2, 0.02),
        RelativePoseFactor(0, 2, R[0].T @ R[2], R[0].T @ (p[2] - p[0]), np.diag([0, 4e-6, 4e-6, 0, 1e-5, 1e-5])),
    ]
    return tr, st, out


def test_residuals_are_zero_at_the_true_state():
    tr, st, fs = factors_at_truth()
    for f in fs:
        r, _ = f.evaluate(st)
        # encoder: the chord along the bisector of the body x axes vs the arc of a rolling helix
        # (0.2 m at curvature 0.5 /m: ~1e-4 m, a seventh of the increment's sigma)
        tol = 1.5e-4 if f.name == "encoder" else 1e-6
        assert np.max(np.abs(r)) < tol, (f.name, r)


def test_jacobians_match_finite_differences():
    rng = np.random.default_rng(3)
    _, st, fs = factors_at_truth()
    for f in fs:
        check_jacobians(f, st)
        check_jacobians(f, random_state(st, rng))


def test_cylinder_axis_factor():
    tr, st = truth_state("straight")
    aW = tr.axis_W
    k = 1
    aB = st.R[k].T @ aW
    oB = st.R[k].T @ tr.o_W
    f = CylinderAxisFactor(k, aB, oB, np.diag([1e-6, 1e-6, 4e-6, 4e-6]), -aW * 2.0 * -1, tr.c_W)
    r, _ = f.evaluate(st)
    assert np.max(np.abs(r)) < 1e-12
    # moving along the axis changes nothing; moving across it by 1 cm shows 1 cm of offset
    d = np.zeros(st.dim)
    d[KF_DIM * k + 3:KF_DIM * k + 6] = 0.3 * aW
    assert np.max(np.abs(f.evaluate(st.plus(d))[0])) < 1e-12
    n = np.cross(aW, [0.0, 0.0, 1.0])
    n /= np.linalg.norm(n)
    d[KF_DIM * k + 3:KF_DIM * k + 6] = 0.01 * n
    assert abs(np.linalg.norm(f.evaluate(st.plus(d))[0][2:]) - 0.01) < 1e-12
    # a tilt of 2 mrad about a perpendicular axis shows as 2 mrad
    d[:] = 0
    d[KF_DIM * k:KF_DIM * k + 3] = 2e-3 * (st.R[k].T @ n)
    assert abs(np.linalg.norm(f.evaluate(st.plus(d))[0][:2]) - 2e-3) < 1e-8
    check_jacobians(f, st)
    check_jacobians(f, random_state(st, np.random.default_rng(5), 0.02))


def test_imu_factor_is_the_kinematics():
    """Residual of the IMU factor is zero exactly when R_j, v_j, p_j follow from the deltas."""
    _, st, fs = factors_at_truth()
    imu = fs[0]
    pre = imu.pre
    dR, dv, dp = pre.corrected(st.b_g[0], st.b_a[0])
    dt = pre.dt
    st2 = st.copy()
    st2.R[1] = st.R[0] @ dR
    st2.v[1] = st.v[0] + GRAVITY_W * dt + st.R[0] @ dv
    st2.p[1] = st.p[0] + st.v[0] * dt + 0.5 * GRAVITY_W * dt * dt + st.R[0] @ dp
    assert np.max(np.abs(imu.evaluate(st2)[0])) < 1e-12


def test_sqrt_information_keeps_the_range_of_a_singular_covariance():
    U = so3_exp(np.array([0.3, -0.2, 0.5]))
    C = U @ np.diag([4.0, 1.0, 0.0]) @ U.T
    W = sqrt_information(C)
    assert W.shape == (2, 3)
    np.testing.assert_allclose(W.T @ W, np.linalg.pinv(C), atol=1e-10)
    np.testing.assert_allclose(W @ U[:, 2], 0.0, atol=1e-10)


@pytest.mark.parametrize(
    "make, msg",
    [
        (lambda: sqrt_information(np.zeros((3, 3)), "icp covariance"), "icp covariance: expected a positive semi-definite matrix with at least one positive eigenvalue"),
        (lambda: sqrt_information(-np.eye(2) + np.diag([2.0, 0.0]), "vel"), "vel: expected positive semi-definite, got eigenvalue -1"),
        (lambda: sqrt_information(np.full((2, 2), np.nan), "vel"), "vel: expected finite values"),
        (lambda: RelativePoseFactor(0, 1, np.eye(3), np.zeros(3), np.eye(3)), r"relative pose 0->1: expected a \(6, 6\) covariance over \[dtheta, dp\], got \(3, 3\)"),
        (lambda: PriorFactor(0, np.zeros(22), np.eye(3), 1), r"prior covariance: expected shape \(16, 16\), got \(3, 3\)"),
        (lambda: EncoderFactor(0, 1, 0.1, 0.0, 0, 1), "encoder increment 0->1: expected sigma > 0 m, got 0.0"),
    ],
)
def test_bad_input_names_the_field(make, msg):
    with pytest.raises(FactorError, match=msg):
        make()


def test_batched_evaluation_equals_the_per_factor_one():
    from fusion.window.factors import _Loop, make_batches

    tr, st, fs = factors_at_truth()
    aW = tr.axis_W
    fs = fs + [
        CylinderAxisFactor(2, st.R[2].T @ aW, np.zeros(3), np.eye(4) * 1e-6, aW, st.p[2]),
        ImuFactor(1, 2, fs[0].pre),
        EncoderFactor(1, 2, 0.1, 7e-4, 0, 1),
        RelativePoseFactor(1, 2, np.eye(3), np.zeros(3), np.eye(6) * 1e-4),
    ]
    st = random_state(st, np.random.default_rng(9))
    for b in make_batches(fs) + [_Loop([fs[0], fs[-3]])]:
        members = b.fs if isinstance(b, _Loop) else [f for f in fs if f.sqrt_info.shape[1] == b.W.shape[1] and _matches(b, f)]
        r, blocks = b.evaluate(st)
        assert r.shape[0] == len(members)
        for a, f in enumerate(members):
            rf, bf = f.evaluate(st)
            np.testing.assert_allclose(r[a], rf, atol=1e-12)
            np.testing.assert_allclose(b.W[a][: f.sqrt_info.shape[0]], f.sqrt_info)
            for (keys, J), (kf, Jf) in zip(blocks, bf):
                assert keys[a] == kf
                np.testing.assert_allclose(J[a], Jf, atol=1e-12)


def _matches(batch, f):
    from fusion.window.factors import _BATCH

    return isinstance(batch, _BATCH[type(f)]) and (not hasattr(f, "rows") or tuple(f.rows) == tuple(batch.rows))


def test_lidar_increment_to_body_frame():
    from fusion.window.factors import relative_pose_to_body

    rng = np.random.default_rng(4)
    R_BL = so3_exp(np.array([1.2, -1.1, 1.3]))
    p_BL = np.array([0.12, 0.0, 0.08])
    R_L = so3_exp(np.array([0.02, -0.05, 0.01]))
    p_L = np.array([0.01, -0.02, 0.3])
    T = lambda R, p: np.block([[R, p[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]])  # noqa: E731
    T_BL = T(R_BL, p_BL)
    C = np.diag([1e-6, 2e-6, 3e-6, 4e-6, 5e-6, 0.0])
    R_B, p_B, C_B = relative_pose_to_body(R_L, p_L, C, R_BL, p_BL)
    T_B = T_BL @ T(R_L, p_L) @ np.linalg.inv(T_BL)
    np.testing.assert_allclose(R_B, T_B[:3, :3], atol=1e-12)
    np.testing.assert_allclose(p_B, T_B[:3, 3], atol=1e-12)
    # the factor's residual of a perturbed LiDAR measurement, seen in B, is J xi to first order
    f0 = RelativePoseFactor(0, 1, R_B, p_B, np.eye(6))
    st = WindowState(np.stack([np.eye(3), R_B]), np.stack([np.zeros(3), p_B]), np.zeros((2, 3)), np.zeros((2, 3)), np.zeros((2, 3)), np.zeros(1))
    for _ in range(5):
        xi = rng.normal(size=6) * 1e-5
        Rz, pz, _ = relative_pose_to_body(R_L @ so3_exp(xi[:3]), p_L + xi[3:], C, R_BL, p_BL)
        r = RelativePoseFactor(0, 1, Rz, pz, np.eye(6)).evaluate(st)[0]
        # residual = -(measurement perturbation in B); the covariance maps the same way
        assert np.allclose(r, -(_J_lidar(R_L, R_BL, p_BL) @ xi), atol=1e-9)
    Jfd = _J_lidar(R_L, R_BL, p_BL)
    np.testing.assert_allclose(C_B, Jfd @ C @ Jfd.T, rtol=1e-5, atol=1e-14)
    assert f0.evaluate(st)[0] @ f0.evaluate(st)[0] < 1e-24


def _J_lidar(R_L, R_BL, p_BL):
    """Finite-difference Jacobian of the body-frame increment w.r.t. the LiDAR perturbation."""
    from fusion.window.factors import relative_pose_to_body
    from pipeodo.core.lie import so3_log

    p_L = np.array([0.01, -0.02, 0.3])
    R0, p0, _ = relative_pose_to_body(R_L, p_L, np.eye(6), R_BL, p_BL)
    J = np.zeros((6, 6))
    h = 1e-7
    for c in range(6):
        xi = np.zeros(6)
        xi[c] = h
        R1, p1, _ = relative_pose_to_body(R_L @ so3_exp(xi[:3]), p_L + xi[3:], np.eye(6), R_BL, p_BL)
        J[:, c] = np.r_[so3_log(R0.T @ R1), p1 - p0] / h
    return J


def test_estimated_axis_factor_and_its_manifold():
    from fusion.window.factors import CylinderAxisVariableFactor, axis_key

    tr, st = truth_state("straight")
    aW = tr.axis_W
    st = WindowState(st.R, st.p, st.v, st.b_g, st.b_a, st.s, aW[None, :].copy(), tr.c_W[None, :] + 0.7 * aW)
    k = 2
    f = CylinderAxisVariableFactor(k, st.R[k].T @ aW, st.R[k].T @ tr.o_W, np.diag([1e-6, 1e-6, 4e-6, 4e-6]), 0)
    assert f.keys == (k, axis_key(0))
    assert np.max(np.abs(f.evaluate(st)[0])) < 1e-12  # any point on the axis will do
    rng = np.random.default_rng(12)
    check_jacobians(f, st)
    check_jacobians(f, random_state(st, rng, 0.02))
    # plus / minus round trip including the axis block
    d = rng.normal(size=st.dim) * 0.05
    st2 = st.plus(d)
    assert abs(np.linalg.norm(st2.axis_a[0]) - 1) < 1e-12
    np.testing.assert_allclose(st2.minus(st), d, atol=1e-12)


def test_body_velocity_between_keyframes():
    from fusion.window.factors import BodyVelocityAtFactor

    tr, st = truth_state()
    bg, ba = st.b_g[0], st.b_a[0]
    t, g, a = imu_samples(tr, 0.5, 2.5, 1000.0, lambda t: np.tile(bg, (np.size(t), 1)), lambda t: np.tile(ba, (np.size(t), 1)))
    tm = T_KF[0] + 0.237
    pre = preintegrate(t, g, a, T_KF[0], tm, bg + [2e-4, -1e-4, 0.0], ba + [0.003, 0.0, -0.002], 2.4e-4, 1.8e-3)
    R, p, v, _, _ = tr.at(np.array([tm]))
    f = BodyVelocityAtFactor(0, pre, R[0].T @ v[0], np.eye(3) * 1e-4)
    assert np.max(np.abs(f.evaluate(st)[0])) < 1e-6
    f.set_noise(st)
    assert f.sqrt_info.shape == (3, 3)
    check_jacobians(f, st)
    check_jacobians(f, random_state(st, np.random.default_rng(13)))
