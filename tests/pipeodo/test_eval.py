"""pipeodo.services.eval agrees with evo on the same inputs, and drift_pct gives the numbers geometry predicts."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeodo.services import eval as ev
from pipeodo.core import lie
from pipeodo.core.errors import TrajectoryError
from pipeodo.core.trajectory import Trajectory

evo_traj = pytest.importorskip("evo.core.trajectory")
from evo.core import geometry, metrics, sync  # noqa: E402


def to_evo(tr: Trajectory):
    return evo_traj.PoseTrajectory3D(
        positions_xyz=np.array(tr.p_WB), orientations_quat_wxyz=np.array(tr.quat_wxyz), timestamps=np.array(tr.t_s)
    )


def ground_truth(duration=60.0, rate=100.0, t0=1000.0):
    t = t0 + np.arange(0.0, duration, 1.0 / rate)
    u = t - t0
    p = np.column_stack([0.5 * u, 2.0 * np.sin(0.2 * u), 0.1 * u + 0.3 * np.cos(0.05 * u)])
    phi = np.column_stack([0.1 * np.sin(u), 0.05 * np.cos(0.3 * u), 0.3 * np.cos(0.1 * u)])
    return Trajectory(t, p, lie.R_to_quat_wxyz(lie.so3_exp(phi)), name="gt")


def estimate(gt: Trajectory, rate=30.0, jitter=0.004, lag=0.0, seed=1):
    """A noisy, drifting, rigidly moved estimate at another rate with jittered stamps, stamped
    ``lag`` seconds late (so associating needs offset = -lag)."""
    rng = np.random.default_rng(seed)
    t_true = np.arange(gt.t_s[0] + 0.003, gt.t_s[-1], 1.0 / rate)
    t_true = np.sort(t_true + rng.uniform(-jitter, jitter, t_true.size))
    t_true = t_true[(t_true >= gt.t_s[0]) & (t_true <= gt.t_s[-1])]
    truth = gt.interpolate(t_true)
    T_AW = lie.se3_exp(np.array([3.0, -1.0, 0.5, 0.02, -0.03, 0.8]))
    n = len(truth)
    dT = lie.se3_exp(np.column_stack([rng.normal(0, 0.03, (n, 3)) + 0.002 * np.arange(n)[:, None] * [1, 0, 0.3],
                                      rng.normal(0, 0.01, (n, 3))]))
    T = T_AW @ truth.T_WB @ dT
    return Trajectory.from_T(t_true + lag, T, name="est")


def evo_ape_rpe(gt: Trajectory, est: Trajectory, offset=0.0, delta=1.0):
    ref_e, est_e = sync.associate_trajectories(to_evo(gt), to_evo(est), max_diff=0.01, offset_2=offset)
    est_a = copy.deepcopy(est_e)
    est_a.align(ref_e)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref_e, est_a))
    rpe = metrics.RPE(metrics.PoseRelation.translation_part, delta, metrics.Unit.meters, all_pairs=False)
    rpe.process_data((ref_e, est_e))
    return ref_e, est_e, ape.get_all_statistics(), rpe.get_all_statistics(), len(rpe.error)


# ---------------------------------------------------------------------------------- association
@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.integers(0, 2000), min_size=1, max_size=60, unique=True),
    st.lists(st.integers(0, 2000), min_size=1, max_size=60, unique=True),
    st.sampled_from([0.0, 0.005, -0.013, 0.02]),
)
def test_matching_indices_equal_evo(a, b, offset):
    # stamps on a 5 ms grid: exact ties between neighbours and at max_diff happen often
    s1 = np.sort(np.array(a, dtype=float)) * 0.005
    s2 = np.sort(np.array(b, dtype=float)) * 0.005
    i1, i2 = ev.matching_time_indices(s1, s2, 0.01, offset)
    e1, e2 = sync.matching_time_indices(s1, s2, 0.01, offset)
    assert i1.tolist() == e1 and i2.tolist() == e2


@pytest.mark.parametrize("offset", [0.0, 0.25, -0.4])
def test_associate_equals_evo_both_ways(offset):
    gt = ground_truth(20.0)
    est = estimate(gt, rate=37.0, lag=-offset)
    for first, second in ((gt, est), (est, gt)):
        r1, r2 = ev.associate(first, second, offset_s=offset)
        e1, e2 = sync.associate_trajectories(to_evo(first), to_evo(second), max_diff=0.01, offset_2=offset)
        assert len(r1) == e1.num_poses > 100
        assert np.array_equal(r1.t_s, e1.timestamps) and np.array_equal(r2.t_s, e2.timestamps)
        assert np.array_equal(r2.p_WB, e2.positions_xyz)


# ---------------------------------------------------------------------------------- ATE / RPE vs evo
@pytest.mark.parametrize(
    ("rate", "lag", "jitter"),
    [(30.0, 0.0, 0.0), (30.0, 0.0, 0.004), (47.0, 0.35, 0.003), (200.0, -1.2, 0.002)],
)
def test_ate_and_rpe_equal_evo(rate, lag, jitter):
    gt = ground_truth()
    est = estimate(gt, rate=rate, lag=lag, jitter=jitter)
    offset = -lag
    _, _, ape, rpe, n_pairs = evo_ape_rpe(gt, est, offset)
    gt_m, est_m = ev.associate(gt, est, offset_s=offset)
    a = ev.ate(gt_m, est_m)
    r = ev.rpe(gt_m, est_m, 1.0)
    for k in ("rmse", "mean", "median", "std", "min", "max", "sse"):
        assert a[k] == pytest.approx(ape[k], rel=1e-6), k
        assert r[k] == pytest.approx(rpe[k], rel=1e-6), k
    assert r["pairs"] == n_pairs
    out = ev.evaluate(est, gt, offset_s=offset)
    assert out["ate_rmse_m"] == pytest.approx(ape["rmse"], rel=1e-6)
    assert out["ate_max_m"] == pytest.approx(ape["max"], rel=1e-6)
    assert out["rpe_rmse_m"] == pytest.approx(rpe["rmse"], rel=1e-6)
    assert out["matched_poses"] == len(gt_m)
    assert out["ate_rmse_m"] > 0.01  # the case is not trivial: noise and drift are there


def test_rpe_cuts_on_evenly_spaced_steps_like_evo():
    # 0.1 m steps: ten of them sum to 0.9999999999999999 < 1.0 in evo's accumulator
    n = 301
    t = np.arange(n) * 0.1
    p = np.column_stack([0.1 * np.arange(n), np.zeros(n), np.zeros(n)])
    q = np.tile([1.0, 0, 0, 0], (n, 1))
    gt = Trajectory(t, p, q, name="gt")
    est = Trajectory(t, p + np.column_stack([np.zeros(n), 0.001 * np.arange(n) ** 1.5, np.zeros(n)]), q, name="est")
    rpe = metrics.RPE(metrics.PoseRelation.translation_part, 1.0, metrics.Unit.meters, all_pairs=False)
    rpe.process_data((to_evo(gt), to_evo(est)))
    r = ev.rpe(gt, est, 1.0)
    assert r["pairs"] == len(rpe.error)
    assert r["rmse"] == pytest.approx(rpe.get_statistic(metrics.StatisticsType.rmse), rel=1e-9)


def test_umeyama_equals_evo_with_and_without_scale_and_on_first_n():
    rng = np.random.default_rng(5)
    x = rng.normal(size=(50, 3)) * [5, 2, 1]
    R = lie.so3_exp([0.3, -1.0, 2.0])
    y = 1.7 * x @ R.T + [1, 2, 3] + rng.normal(0, 0.01, x.shape)
    for with_scale in (False, True):
        a = ev.align_umeyama(x, y, with_scale)
        r, t, s = geometry.umeyama_alignment(x.T, y.T, with_scale)
        assert np.allclose(a.R, r, atol=1e-12) and np.allclose(a.t, t, atol=1e-10) and np.isclose(a.s, s)
    a = ev.align_umeyama(x, y, True)
    assert np.allclose(a.R, R, atol=1e-3) and abs(a.s - 1.7) < 1e-3
    # first N metres: the same as evo's align(n=...) on the first poses
    gt = ground_truth(30.0)
    est = estimate(gt, rate=100.0, jitter=0.0)
    gt_m, est_m = ev.associate(gt, est)
    n = ev.first_metres_count(gt_m, 5.0)
    d = np.linalg.norm(np.diff(gt_m.p_WB, axis=0), axis=1).cumsum()
    assert d[n - 2] <= 5.0 < d[n - 1]
    al = ev.align(est_m, gt_m, first_m=5.0)
    r, t, _ = geometry.umeyama_alignment(est_m.p_WB[:n].T, gt_m.p_WB[:n].T)
    assert np.allclose(al.R, r, atol=1e-12) and np.allclose(al.t, t, atol=1e-9)


# ---------------------------------------------------------------------------------- drift_pct from geometry
def _pipe_run(length=50.0, step=0.05):
    """A gently turning, climbing 2D-ish path (arc length sampled every ``step``)."""
    s = np.arange(0.0, length + 1e-9, step)
    heading = 0.02 * s
    dx, dy = np.cos(heading) * step, np.sin(heading) * step
    p = np.column_stack([np.concatenate([[0], np.cumsum(dx[1:])]), np.concatenate([[0], np.cumsum(dy[1:])]), 0.01 * s])
    q = lie.R_to_quat_wxyz(lie.so3_exp(np.column_stack([0 * s, 0 * s, heading])))
    return Trajectory(s / 0.5, p, q, name="gt")  # 0.5 m/s


@pytest.mark.parametrize("k", [0.0, 0.01, 0.05])
def test_drift_pct_known_yaw_translation_and_linear_drift(k):
    gt = _pipe_run()
    s = ev.distance_travelled(gt)
    L = ev.path_length_m(gt)
    # drift grows linearly with travel after the first 10 m, upward (no yaw can hide it)
    drift = k * np.maximum(s - 10.0, 0.0)[:, None] * np.array([0.0, 0.6, 0.8])
    yaw = 0.9
    Rz = lie.so3_exp([0, 0, yaw])
    T_AW = lie.se3_from_Rp(Rz, np.array([5.0, -3.0, 1.0]))
    est = Trajectory(gt.t_s, gt.p_WB + drift, gt.quat_wxyz, name="est").transformed(T_AW)
    expected = 100.0 * k * (s[-1] - 10.0) / L
    assert ev.drift_pct(gt, est, 10.0) == pytest.approx(expected, abs=1e-9)
    out = ev.evaluate(est, gt, align_first_m=10.0)
    assert out["drift_pct"] == pytest.approx(expected, abs=1e-9)
    assert out["path_length_m"] == pytest.approx(L, rel=1e-12)
    # the 4-DoF alignment recovers the applied yaw and translation exactly
    a = ev.align(est, gt, 10.0, "yaw")
    assert np.allclose(a.R, Rz.T, atol=1e-12)
    assert np.allclose(a.apply_points(T_AW[:3, :3] @ [1.0, 2.0, 3.0] + T_AW[:3, 3]), [1.0, 2.0, 3.0], atol=1e-9)


def test_drift_pct_of_a_scale_error_on_a_straight_pipe():
    # straight 40 m pipe along x, the estimate reads 2 % long: after aligning the first 10 m the
    # worst error is at the end; with a least-squares fit on [0, 10] m the fitted offset is
    # 2 % of the mean position (5 m), so the end error is 0.02 * (40 - 5) = 0.7 m -> 1.75 %
    n = 4001
    x = np.linspace(0.0, 40.0, n)
    p = np.column_stack([x, np.zeros(n), np.zeros(n)])
    q = np.tile([1.0, 0, 0, 0], (n, 1))
    gt = Trajectory(np.arange(n) * 0.01, p, q, name="gt")
    est = Trajectory(gt.t_s, p * 1.02, q, name="est")
    m = ev.first_metres_count(gt, 10.0)
    mean_first = x[:m].mean()
    expected = 100.0 * 0.02 * (40.0 - mean_first) / 40.0
    assert ev.drift_pct(gt, est, 10.0) == pytest.approx(expected, rel=1e-9)
    assert expected == pytest.approx(1.75, abs=1e-9)


# ---------------------------------------------------------------------------------- evaluate: keys and errors
def test_evaluate_keys_and_json():
    gt = ground_truth(40.0)
    est = estimate(gt)
    out = ev.evaluate(est, gt)
    for key in ("ate_rmse_m", "ate_max_m", "drift_pct", "path_length_m", "rpe_rmse_m", "rpe_max_m", "matched_poses"):
        assert key in out
    assert json.loads(json.dumps(out)) == out
    assert out["ate_max_m"] >= out["ate_rmse_m"] >= 0


def test_evaluate_errors():
    gt = ground_truth(20.0)
    est = estimate(gt)
    with pytest.raises(TrajectoryError, match=r"no matching stamps between gt \[1000\.000\.\.1019\.990 s\] and est .* "
                                               r"the trajectories do not overlap in time"):
        ev.evaluate(est.shifted(100.0), gt)
    few = est.subset(np.array([0, 1]))
    with pytest.raises(
        TrajectoryError, match=r"^only 2 poses of est match gt within 0\.01 s \(offset 0\.0 s\), need at least 3$"
    ):
        ev.evaluate(few, gt)
    with pytest.raises(TrajectoryError, match=r"^gt: matched ground-truth path is \d+\.\d{3} m, shorter than the 100 m "
                                               r"alignment length for drift_pct \(lower --align-first-m\)$"):
        ev.evaluate(est, gt, align_first_m=100.0)


def test_degenerate_umeyama_is_a_trajectory_error():
    x = np.column_stack([np.arange(10.0), np.zeros(10), np.zeros(10)])
    with pytest.raises(TrajectoryError, match="degenerate"):
        ev.align_umeyama(x, x + 1.0)


def test_sim3_ate_equals_evo_with_scale_correction():
    gt = ground_truth(30.0)
    est = estimate(gt, rate=50.0)
    est = Trajectory(est.t_s, 0.8 * est.p_WB, est.quat_wxyz, name="est")
    ref_e, est_e = sync.associate_trajectories(to_evo(gt), to_evo(est), max_diff=0.01)
    est_e.align(ref_e, correct_scale=True)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref_e, est_e))
    gt_m, est_m = ev.associate(gt, est)
    a = ev.ate(gt_m, est_m, "sim3")
    assert a["rmse"] == pytest.approx(ape.get_statistic(metrics.StatisticsType.rmse), rel=1e-6)
    assert a["max"] == pytest.approx(ape.get_statistic(metrics.StatisticsType.max), rel=1e-6)


@settings(max_examples=40, deadline=None)
@given(st.floats(-np.pi, np.pi), st.integers(0, 10_000))
def test_yaw_alignment_is_exact_and_least_squares(yaw, seed):
    rng = np.random.default_rng(seed)
    y = rng.normal(size=(20, 3)) * [10, 3, 1]
    Rz = lie.so3_exp([0.0, 0.0, yaw])
    t = rng.normal(size=3) * 5
    x = (y - t) @ Rz  # y = Rz x + t
    a = ev.align_yaw_translation(x, y)
    assert np.allclose(a.apply_points(x), y, atol=1e-9)
    # with noise, no nearby yaw or translation does better than the closed form
    yn = y + rng.normal(0, 0.3, y.shape)
    a = ev.align_yaw_translation(x, yn)
    cost = np.sum((a.apply_points(x) - yn) ** 2)
    for d in (1e-3, -1e-3):
        R = lie.so3_exp([0, 0, d]) @ a.R
        t2 = yn.mean(axis=0) - R @ x.mean(axis=0)
        assert np.sum((x @ R.T + t2 - yn) ** 2) > cost
        assert np.sum((a.apply_points(x) + [d, 0, d] - yn) ** 2) > cost


def test_straight_noise_free_run_has_no_ate_but_a_drift():
    n = 2001
    x = np.linspace(0.0, 20.0, n)
    p = np.column_stack([x, np.zeros(n), np.zeros(n)])
    q = np.tile([1.0, 0, 0, 0], (n, 1))
    gt = Trajectory(np.arange(n) * 0.01, p, q, name="gt")
    est = Trajectory(gt.t_s, p + [0.0, 0.0, 0.0] + np.outer(np.maximum(x - 10, 0), [0, 0, 0.01]), q, name="est")
    out = ev.evaluate(est, gt)
    # ATE: all positions lie in one plane through a line -> evo's Umeyama refuses; so do we
    with pytest.raises(ev.DegenerateAlignmentError, match="degenerate"):
        ev.ate(gt, Trajectory(gt.t_s, p, q))
    assert out["drift_pct"] == pytest.approx(100 * 0.01 * 10 / 20, abs=1e-9)
    assert json.loads(json.dumps(out)) == out
    whole = ev.evaluate(est, gt, align_first_m=0.0)
    assert whole["align_first_m"] == 0.0 and whole["drift_pct"] > 0
    perfect = ev.evaluate(Trajectory(gt.t_s, p, q, name="est"), gt)
    assert perfect["ate_rmse_m"] is None and "degenerate" in perfect["ate_note"]
    assert perfect["drift_pct"] == 0.0
