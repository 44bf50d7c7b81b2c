"""Window refinement on synthetic windows: lower error than the filter-like guesses, a
consistent marginal (NEES in its chi-square band over a Monte Carlo), a degenerate ICP
covariance in a straight pipe, the Schur-complement marginal, and the hand-back to the filter."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2
from test_window_synthetic import core_error, make_problem

from fusion.state import Layout, new_nominal, plus
from fusion.window import KeyframeWindow, Refinement, apply_to_filter
from fusion.window.solver import marginal_covariance_last, solve
from fusion.window.variables import KF_DIM
from fusion.window.window import WindowError
from pipeodo.core.config import RobotDescription
from pipeodo.core.lie import so3_exp, so3_log

ROBOT = RobotDescription()
N_MC = 30


@pytest.fixture(scope="module")
def monte_carlo():
    rng = np.random.default_rng(2026)
    rows = []
    for _ in range(N_MC):
        pr = make_problem(ROBOT, np.random.default_rng(int(rng.integers(1 << 30))))
        x_dr = pr.window.keyframes[-1].x.copy()
        ref = pr.window.refine()
        e = core_error(ref.x, pr.truth_last)
        rows.append((e @ np.linalg.solve(ref.P, e), core_error(x_dr, pr.truth_last), e, ref))
    return rows


def test_refinement_lowers_the_error_of_the_last_keyframe(monte_carlo):
    e_dr = np.array([np.linalg.norm(r[1][3:6]) for r in monte_carlo])
    e_ref = np.array([np.linalg.norm(r[2][3:6]) for r in monte_carlo])
    v_dr = np.array([np.linalg.norm(r[1][6:9]) for r in monte_carlo])
    v_ref = np.array([np.linalg.norm(r[2][6:9]) for r in monte_carlo])
    assert e_ref.mean() < 0.2 * e_dr.mean(), (e_ref.mean(), e_dr.mean())
    assert v_ref.mean() < 0.2 * v_dr.mean()
    assert np.mean(e_ref < e_dr) > 0.9
    for *_, ref in monte_carlo:
        assert ref.cost_after < ref.cost_before
        assert ref.converged


def test_nees_of_the_refined_last_keyframe_is_in_its_chi_square_band(monte_carlo):
    d = KF_DIM + len(ROBOT.encoders)
    nees = np.array([r[0] for r in monte_carlo])
    lo, hi = chi2.ppf([0.025, 0.975], d * N_MC) / N_MC
    assert lo < nees.mean() < hi, (nees.mean(), lo, hi)
    # the pose block alone as well (6 dof)
    pose = []
    for _, _, e, ref in monte_carlo:
        pose.append(e[:6] @ np.linalg.solve(ref.P[:6, :6], e[:6]))
    lo6, hi6 = chi2.ppf([0.025, 0.975], 6 * N_MC) / N_MC
    assert lo6 < np.mean(pose) < hi6, (np.mean(pose), lo6, hi6)


def test_iterating_beats_the_linearised_filter_like_solution():
    """One Gauss-Newton step about the prediction is what a linearised (EKF-like) smoother gives."""
    errs, errs1 = [], []
    for seed in range(6):
        pr = make_problem(ROBOT, np.random.default_rng(100 + seed))
        pr1 = make_problem(ROBOT, np.random.default_rng(100 + seed), max_iterations=1)
        ref, ref1 = pr.window.refine(), pr1.window.refine()
        assert ref.cost_after <= ref1.cost_after
        errs.append(np.linalg.norm(core_error(ref.x, pr.truth_last)[3:6]))
        errs1.append(np.linalg.norm(core_error(ref1.x, pr.truth_last)[3:6]))
    assert np.mean(errs) < np.mean(errs1)


@pytest.mark.parametrize("encoder", [False, True])
def test_straight_pipe_with_an_axially_degenerate_icp_covariance(encoder):
    rng = np.random.default_rng(11)
    pr = make_problem(ROBOT, rng, kind="straight", icp_degenerate=True, encoder=encoder, velocity=False, cylinder=True)
    x_dr = pr.window.keyframes[-1].x.copy()
    ref = pr.window.refine()
    assert ref.converged and np.all(np.isfinite(ref.x)) and np.all(np.isfinite(ref.P))
    assert np.all(np.linalg.eigvalsh(ref.P) > 0)
    e = core_error(ref.x, pr.truth_last)
    assert np.linalg.norm(e[3:6]) < np.linalg.norm(core_error(x_dr, pr.truth_last)[3:6])
    # lateral position is known to mm from the cylinder factor; along the axis much less
    R = pr.truth_last[0:9].reshape(3, 3)
    Pp = R.T @ ref.P[3:6, 3:6] @ R
    assert np.sqrt(Pp[1, 1]) < 0.005 and np.sqrt(Pp[2, 2]) < 0.005
    assert Pp[0, 0] > 4 * max(Pp[1, 1], Pp[2, 2])


def test_marginal_equals_the_block_of_the_dense_inverse():
    pr = make_problem(ROBOT, np.random.default_rng(5), K=5)
    fs = pr.window.factors()
    res = solve(fs, pr.window.initial_state(), max_iterations=5)
    d = KF_DIM + 1
    S = marginal_covariance_last(res.H, d)
    np.testing.assert_allclose(S, np.linalg.inv(res.H.toarray())[-d:, -d:], rtol=1e-6, atol=1e-14)


def test_apply_to_filter_equals_the_joint_kalman_update():
    """A refinement that moved the core like a measurement of the core would: the clones follow."""
    rng = np.random.default_rng(8)
    layout = Layout(n_encoders=1, n_clones=1)
    n = layout.dim
    A = rng.normal(size=(n, n)) * 0.05
    P = A @ A.T + np.eye(n) * 1e-4
    x = new_nominal(layout)
    x = plus(x, rng.normal(size=n) * 0.1, layout)
    c = KF_DIM + 1
    H = np.zeros((c, n))
    H[:, :c] = np.eye(c)
    Rm = np.eye(c) * 1e-3
    z = rng.normal(size=c) * 0.03
    S = H @ P @ H.T + Rm
    K = P @ H.T @ np.linalg.inv(S)
    dx = K @ z
    P_kf = (np.eye(n) - K @ H) @ P
    x_core = plus(x, np.r_[dx[:c], np.zeros(n - c)], layout)
    ref = Refinement(0, x_core[: 21 + 1], P_kf[:c, :c], 1.0, 0.5, 3, True, 10, 50)
    x_new, P_new = apply_to_filter(x, P, ref, layout)
    np.testing.assert_allclose(x_new, plus(x, dx, layout), atol=1e-12)
    np.testing.assert_allclose(P_new, 0.5 * (P_kf + P_kf.T), atol=1e-12)


def test_window_bookkeeping_and_errors():
    win = KeyframeWindow(ROBOT, keyframe_every_s=0.5, keyframe_every_m=0.05, max_keyframes=3)
    x = new_nominal(Layout())
    P = np.eye(16) * 1e-2
    assert win.refine() is None
    assert win.offer_keyframe(1_000_000_000, x, P)
    assert not win.offer_keyframe(1_100_000_000, x, P)  # not due: 0.1 s, no travel
    x2 = x.copy()
    x2[9] = 0.06
    assert win.offer_keyframe(1_200_000_000, x2, P)  # due by distance
    assert win.offer_keyframe(1_700_000_000, x2, P)  # due by time
    assert win.offer_keyframe(2_200_000_000, x2, P)
    assert [k.t_ns for k in win.keyframes] == [1_200_000_000, 1_700_000_000, 2_200_000_000]
    assert not win.offer_keyframe(2_100_000_000, x2, P, force=True)  # older than the last one
    with pytest.raises(WindowError, match="expected samples covering keyframes 1200000000..1700000000 ns"):
        win.refine()
    with pytest.raises(WindowError, match=r"keyframe at 5 ns: expected a nominal state of >= 22 values "
                                          r"and a square covariance of >= 16"):
        win.offer_keyframe(5, x[:10], P)
    with pytest.raises(WindowError, match="encoder 'tether': expected one of \\['wheel'\\]"):
        win.add_encoder(0, "tether", 1.0)
    with pytest.raises(WindowError, match="relative pose: expected t1 > t0"):
        win.add_relative_pose(2, 1, np.eye(3), np.zeros(3), np.eye(6))
    with pytest.raises(WindowError, match="max_keyframes: expected >= 2, got 1"):
        KeyframeWindow(ROBOT, max_keyframes=1)


def test_unassociated_measurements_are_counted_not_used():
    pr = make_problem(ROBOT, np.random.default_rng(3), K=4)
    n0 = len(pr.window.factors())
    pr.window.add_body_velocity(int(pr.t_kf[-1] * 1e9) + 100_000_000, np.zeros(3), np.eye(3))  # after the last keyframe
    assert len(pr.window.factors()) == n0
    assert pr.window.unassociated == 1


def test_a_wheel_slip_is_down_weighted_by_the_huber_loss():
    """5 cm of slip in one encoder increment: the robust window keeps the last keyframe, plain LS is pulled."""
    e_rob, e_ls = [], []
    for seed in range(4):
        kw = {"icp": False, "velocity": False, "slip": (5, 0.05)}
        pr = make_problem(ROBOT, np.random.default_rng(300 + seed), **kw)
        pl = make_problem(ROBOT, np.random.default_rng(300 + seed), encoder_huber=None, **kw)
        ref, rel = pr.window.refine(), pl.window.refine()
        e_rob.append(np.linalg.norm(core_error(ref.x, pr.truth_last)[3:6]))
        e_ls.append(np.linalg.norm(core_error(rel.x, pl.truth_last)[3:6]))
    assert np.mean(e_rob) < 0.6 * np.mean(e_ls), (np.mean(e_rob), np.mean(e_ls))


def test_imu_buffer_grows_and_compacts_without_losing_samples():
    win = KeyframeWindow(ROBOT, keyframe_every_s=0.5, max_keyframes=2)
    t = np.arange(20000, dtype=np.int64) * 5_000_000  # 100 s at 200 Hz, one sample at a time for the first
    g = np.tile([0.0, 0.0, 0.01], (t.size, 1))
    a = np.tile([0.0, 0.0, 9.80665], (t.size, 1))
    for k in range(10):
        win.add_imu(t[k], g[k], a[k])
    win.add_imu(t[10:], g[10:], a[10:])
    x = new_nominal(Layout())
    for tk in (98_000_000_000, 98_500_000_000, 99_000_000_000):
        assert win.offer_keyframe(tk, x, np.eye(16) * 1e-2)
    assert win._imu_t.size < 1000 and win._imu_t[0] <= 98_500_000_000 - 200_000_000
    assert np.all(np.diff(win._imu_t) == 5_000_000) and win._imu_t[-1] == t[-1]
    imu = win.factors()[1]  # IMU factor between the two keyframes: 0.5 s of 0.01 rad/s yaw
    np.testing.assert_allclose(imu.dR[0], so3_exp(np.array([0, 0, 0.005])), atol=1e-12)


@pytest.mark.parametrize("encoders", [[], [{"name": "left"}, {"name": "right", "node_id": 6}]])
def test_any_number_of_encoders(encoders):
    robot = RobotDescription(encoders=encoders)
    pr = make_problem(robot, np.random.default_rng(21))
    x_dr = pr.window.keyframes[-1].x.copy()
    ref = pr.window.refine()
    E = len(encoders)
    assert ref.P.shape == (KF_DIM + E, KF_DIM + E) and ref.x.shape == (21 + E,)
    assert ref.converged
    assert np.linalg.norm(core_error(ref.x, pr.truth_last)[3:6]) < np.linalg.norm(core_error(x_dr, pr.truth_last)[3:6])


def test_estimated_pipe_axis_ties_the_keyframes_together():
    """Straight pipe, axis unknown: the cylinder fits still cut the relative tilt drift of the window."""
    tilt, tilt_none = [], []
    for seed in range(8):
        kw = {"kind": "straight", "icp": False, "velocity": False}
        pc = make_problem(ROBOT, np.random.default_rng(400 + seed), cylinder=True, cylinder_axis="estimated", **kw)
        pn = make_problem(ROBOT, np.random.default_rng(400 + seed), cylinder=False, **kw)
        assert [f.name for f in pc.window.factors()].count("cylinder_axis_variable") == 10
        rc, rn = pc.window.refine(), pn.window.refine()
        assert rc.converged and np.all(np.linalg.eigvalsh(rc.P) > 0)
        # tilt of the last keyframe relative to the first (pitch/yaw drift within the window)
        for pr, _ref, out in ((pc, rc, tilt), (pn, rn, tilt_none)):
            st = pr.window.initial_state()  # linearisation points = refined states now
            R0t, R1t = pr.truth_states.R[0], pr.truth_states.R[-1]
            rel = (st.R[0].T @ st.R[-1]) @ (R0t.T @ R1t).T
            out.append(np.linalg.norm(so3_log_(rel)[1:]))
    # gyro noise + bias over 5 s vs 1 mrad fits at every keyframe: measured 0.9 vs 1.8 mrad
    assert np.mean(tilt) < 0.7 * np.mean(tilt_none), (np.mean(tilt), np.mean(tilt_none))


def so3_log_(R):

    return so3_log(R)


def test_an_imu_gap_inside_the_window_is_reported_not_integrated():
    pr = make_problem(ROBOT, np.random.default_rng(31), K=4)
    win = pr.window
    t = win._imu_t
    keep = (t < int(pr.t_kf[1] * 1e9) + 100_000_000) | (t > int(pr.t_kf[2] * 1e9) - 50_000_000)
    n = int(keep.sum())
    win._it[:n], win._ig[:n], win._ia[:n] = win._it[: win._n][keep], win._ig[: win._n][keep], win._ia[: win._n][keep]
    win._n = n
    win._pre.clear()
    with pytest.raises(WindowError, match=r"IMU samples: expected no gap longer than 0.050 s between keyframes "
                                          r"\d+..\d+ ns, got 0.3\d\d s"):
        win.refine()


def test_velocity_between_keyframes_is_as_consistent_as_at_keyframes():
    """Visual velocity 0.23 s after keyframes (through the preintegration) vs at keyframes: same NEES."""
    n_at, n_between, e_between, e_none = [], [], [], []
    for seed in range(10):
        for off, out in ((0.0, n_at), (0.23, n_between)):
            pr = make_problem(ROBOT, np.random.default_rng(500 + seed), velocity_offset_s=off)
            if off:
                # the 5th is after the last keyframe
                assert [f.name for f in pr.window.factors()].count("body_velocity_at") == 4
            ref = pr.window.refine()
            e = core_error(ref.x, pr.truth_last)
            out.append(e @ np.linalg.solve(ref.P, e))
            if off:
                e_between.append(np.linalg.norm(e[6:9]))
        pn = make_problem(ROBOT, np.random.default_rng(500 + seed), velocity=False, icp=False)
        pv = make_problem(ROBOT, np.random.default_rng(500 + seed), velocity_offset_s=0.23, icp=False)
        e_none.append(np.linalg.norm(core_error(pn.window.refine().x, pn.truth_last)[6:9]))
        e_between[-1] = np.linalg.norm(core_error(pv.window.refine().x, pv.truth_last)[6:9])
    assert abs(np.mean(n_between) / np.mean(n_at) - 1.0) < 0.1, (np.mean(n_between), np.mean(n_at))
    assert np.mean(e_between) < np.mean(e_none), (np.mean(e_between), np.mean(e_none))


def test_cylinder_fits_associate_within_their_own_tolerance():
    pr = make_problem(ROBOT, np.random.default_rng(41), kind="straight", K=4, icp=False, velocity=False)
    win = pr.window
    t1 = int(pr.t_kf[1] * 1e9)
    win.add_cylinder(t1 + 60_000_000, [1.0, 0.0, 0.0], np.zeros(3), np.eye(4) * 1e-4, axis_id=0)  # 60 ms off: used
    win.add_cylinder(t1 + 240_000_000, [1.0, 0.0, 0.0], np.zeros(3), np.eye(4) * 1e-4, axis_id=0)  # 240 ms: not
    names = [f.name for f in win.factors()]
    assert names.count("cylinder_axis_variable") == 1 and win.unassociated == 1
    with pytest.raises(WindowError, match="cylinder axis: expected both axis_W and point_W"):
        win.add_cylinder(t1, [1.0, 0.0, 0.0], np.zeros(3), np.eye(4), axis_W=[1.0, 0.0, 0.0])
