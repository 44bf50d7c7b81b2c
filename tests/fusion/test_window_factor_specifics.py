"""What is particular to single window factors (the battery common to all is test_window_factors.py):
the encoder's chord against the true arc, the geometry of the cylinder axis, the IMU factor as the
kinematics, the estimated axis's manifold, the square-root information of a singular covariance,
and the messages of bad input."""

from __future__ import annotations

import numpy as np
import pytest
from test_window_factors import T_KF, imu_pre, jacobian_errors, random_state, truth_state

from fusion.state import GRAVITY_W
from fusion.window.factors import (
    KF_DIM,
    BodyVelocityAtFactor,
    CylinderAxisFactor,
    CylinderAxisVariableFactor,
    EncoderFactor,
    FactorError,
    ImuFactor,
    PriorFactor,
    RelativePoseFactor,
    WindowState,
    axis_key,
    sqrt_information,
)
from pipeodo.core.lie import so3_exp


def test_encoder_chord_against_the_arc_of_a_rolling_helix():
    tr, st = truth_state()
    f = EncoderFactor(0, 2, tr.arc(T_KF[0], T_KF[2]) / st.s[0], 7e-4, 0, 1)
    r, _ = f.evaluate(st)
    # the chord along the bisector of the body x axes vs the arc of a rolling helix
    # (0.2 m at curvature 0.5 /m: ~1e-4 m, a seventh of the increment's sigma)
    assert np.max(np.abs(r)) < 1.5e-4, r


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
    assert abs(np.linalg.norm(f.evaluate(st.plus(d))[0][0, 2:]) - 0.01) < 1e-12
    # a tilt of 2 mrad about a perpendicular axis shows as 2 mrad
    d[:] = 0
    d[KF_DIM * k:KF_DIM * k + 3] = 2e-3 * (st.R[k].T @ n)
    assert abs(np.linalg.norm(f.evaluate(st.plus(d))[0][0, :2]) - 2e-3) < 1e-8
    jacobian_errors(f, st)
    jacobian_errors(f, random_state(st, np.random.default_rng(5), 0.02))


def test_imu_factor_is_the_kinematics():
    """Residual of the IMU factor is zero exactly when R_j, v_j, p_j follow from the deltas."""
    tr, st = truth_state()
    pre = imu_pre(tr, st, T_KF[1])
    imu = ImuFactor(0, 1, pre)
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
    # in a factor: padded with a zero row to the residual size
    f = RelativePoseFactor(0, 1, np.eye(3), np.zeros(3), np.diag([0, 4e-6, 4e-6, 0, 1e-5, 1e-5]))
    assert f.W.shape == (1, 6, 6) and np.all(f.W[0, 4:] == 0) and np.all(np.any(f.W[0, :4] != 0, axis=1))


@pytest.mark.parametrize(
    "make, msg",
    [
        (lambda: sqrt_information(np.zeros((3, 3)), "icp covariance"),
         "icp covariance: expected a positive semi-definite matrix with at least one positive eigenvalue"),
        (lambda: sqrt_information(-np.eye(2) + np.diag([2.0, 0.0]), "vel"),
         "vel: expected positive semi-definite, got eigenvalue -1"),
        (lambda: sqrt_information(np.full((2, 2), np.nan), "vel"), "vel: expected finite values"),
        (lambda: RelativePoseFactor(0, 1, np.eye(3), np.zeros(3), np.eye(3)),
         r"relative pose 0->1: expected a \(6, 6\) covariance over \[dtheta, dp\], got \(3, 3\)"),
        (lambda: PriorFactor(0, np.zeros(22), np.eye(3), 1),
         r"prior covariance: expected shape \(16, 16\), got \(3, 3\)"),
        (lambda: EncoderFactor(0, 1, 0.1, 0.0, 0, 1), "encoder increment 0->1: expected sigma > 0 m, got 0.0"),
        (lambda: EncoderFactor(0, 1, np.nan, 1e-3, 0, 1), r"encoder increment 0->1 \(m\): expected finite values"),
        (lambda: RelativePoseFactor(0, 1, np.eye(3), [0.0, 1.0], np.eye(6)),
         r"relative pose 0->1 translation \(m\): expected 3 values, got shape \(2,\)"),
        (lambda: CylinderAxisFactor(2, [np.nan, 0, 1], np.zeros(3), np.eye(4), [1, 0, 0], np.zeros(3)),
         "cylinder axis at keyframe 2: axis_B: expected finite values"),
    ],
)
def test_bad_input_names_the_field(make, msg):
    with pytest.raises(FactorError, match=msg):
        make()


def test_estimated_axis_factor_and_its_manifold():
    tr, st = truth_state("straight")
    aW = tr.axis_W
    st = WindowState(st.R, st.p, st.v, st.b_g, st.b_a, st.s, aW[None, :].copy(), tr.c_W[None, :] + 0.7 * aW)
    k = 2
    f = CylinderAxisVariableFactor(k, st.R[k].T @ aW, st.R[k].T @ tr.o_W, np.diag([1e-6, 1e-6, 4e-6, 4e-6]), 0)
    r, blocks = f.evaluate(st)
    assert [int(keys[0]) for keys, _ in blocks] == [k, axis_key(0)]
    assert np.max(np.abs(r)) < 1e-12  # any point on the axis will do
    rng = np.random.default_rng(12)
    jacobian_errors(f, st)
    jacobian_errors(f, random_state(st, rng, 0.02))
    # plus / minus round trip including the axis block
    d = rng.normal(size=st.dim) * 0.05
    st2 = st.plus(d)
    assert abs(np.linalg.norm(st2.axis_a[0]) - 1) < 1e-12
    np.testing.assert_allclose(st2.minus(st), d, atol=1e-12)


def test_body_velocity_between_keyframes_adds_the_preintegration_noise():
    tr, st = truth_state()
    tm = T_KF[0] + 0.237
    pre = imu_pre(tr, st, tm, dbg=(2e-4, -1e-4, 0.0), dba=(0.003, 0.0, -0.002))
    R, _p, v, _, _ = tr.at(np.array([tm]))
    f = BodyVelocityAtFactor(0, pre, R[0].T @ v[0], np.eye(3) * 1e-4)
    assert np.max(np.abs(f.evaluate(st)[0])) < 1e-6
    W0 = f.W.copy()
    f.set_noise(st)
    assert f.W.shape == (1, 3, 3)
    # the added noise only lowers the information
    assert np.all(np.linalg.eigvalsh(W0[0].T @ W0[0] - f.W[0].T @ f.W[0]) > -1e-9)
    jacobian_errors(f, st)
    jacobian_errors(f, random_state(st, np.random.default_rng(13)))
