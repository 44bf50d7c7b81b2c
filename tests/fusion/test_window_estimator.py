"""The window fed from the real ES-UKF (IMU + encoder + non-holonomic, fusion.synthetic run):
with the same information as the filter, the refined last keyframe agrees with the filter's
estimate and covariance (the premise of replacing rather than fusing, docs/window.md), and the
hand-back keeps the filter's state valid."""

from __future__ import annotations

import numpy as np

from fusion.estimator import Estimator
from fusion.synthetic import make_run
from fusion.window import KeyframeWindow, apply_to_filter
from pipeodo.core.config import RobotDescription
from pipeodo.core.lie import so3_log
from pipeodo.core.types import EncoderReading


def test_window_on_the_filter_agrees_with_the_filter():
    robot = RobotDescription()
    run = make_run(robot, 30.0, seed=3)
    est = Estimator(robot, sensors={"imu", "encoder", "nonholonomic"})
    win = KeyframeWindow(robot, keyframe_every_s=0.5, max_keyframes=10)
    win.add_imu(run.t_ns, run.gyro_B, run.accel_B)
    enc = robot.encoders[0]
    d = np.diff(run.enc_ticks.astype(np.int64))
    d = (d + 2 ** 31) % 2 ** 32 - 2 ** 31  # 32-bit counter unwrapped
    cum = np.r_[0, np.cumsum(d)] * enc.metres_per_tick * enc.direction
    for t, c in zip(run.enc_t_ns, cum):
        win.add_encoder(int(t), enc.name, float(c))
    last = None
    for m in run.measurements():
        est.feed(m)
        if isinstance(m, EncoderReading) and est.initialised and est.state_time_ns() != last:
            last = est.state_time_ns()
            win.offer_keyframe(last, est.x, est.P)
    # the last keyframe at the filter's current time, so that the refinement can replace its state
    win.offer_keyframe(est.state_time_ns(), est.x, est.P, force=True)
    assert len(win.keyframes) == 10 and win.keyframes[-1].t_ns == est.state_time_ns()
    x_f, P_f = win.keyframes[-1].x.copy(), win.keyframes[-1].P.copy()
    ref = win.refine()
    assert ref.t_ns == est.state_time_ns() and ref.converged and ref.cost_after < ref.cost_before
    i = int(np.argmin(np.abs(run.t_ns - ref.t_ns)))
    assert abs(int(run.t_ns[i]) - ref.t_ns) < 3_000_000
    R_t, p_t = run.R_WB[i], run.p_WB[i]
    err = {}
    for name, x, P in (("filter", x_f, P_f), ("window", ref.x, ref.P)):
        e = np.r_[so3_log(R_t.T @ x[:9].reshape(3, 3)), x[9:12] - p_t]
        err[name] = e
        # both consistent with the truth at the end (6 dof pose, generous single-run bound)
        assert e @ np.linalg.solve(P[:6, :6], e) < 22.5  # chi2(6) 0.999
    # the same information: the same estimate to a fraction of its sigma, and the same covariance
    sig = np.sqrt(np.diag(P_f)[:6])
    assert np.all(np.abs(err["window"] - err["filter"]) < 0.5 * sig)
    ratio = np.sqrt(np.diag(ref.P)[:6]) / sig
    assert np.all((ratio > 0.7) & (ratio < 1.4)), ratio
    # hand-back: the filter continues from the refined state
    x_new, P_new = apply_to_filter(est.x, est.P, ref, est.layout)
    np.testing.assert_allclose(x_new[:22], ref.x)
    assert np.all(np.linalg.eigvalsh(P_new) > 0)


def _run_filter(robot, run, refine: bool):
    from fusion.window import RefinementScheduler

    enc = robot.encoders[0]
    d = np.diff(run.enc_ticks.astype(np.int64))
    d = (d + 2 ** 31) % 2 ** 32 - 2 ** 31
    cum = np.r_[0, np.cumsum(d)] * enc.metres_per_tick * enc.direction
    est = Estimator(robot, sensors={"imu", "encoder", "nonholonomic"})
    win = KeyframeWindow(robot, keyframe_every_s=0.5, max_keyframes=10)
    win.add_imu(run.t_ns, run.gyro_B, run.accel_B)
    for t, c in zip(run.enc_t_ns, cum):
        win.add_encoder(int(t), enc.name, float(c))
    sched = RefinementScheduler(every_s=2.0, budget_fraction=1.0)
    last, applied = None, 0
    for m in run.measurements():
        est.feed(m)
        if refine and isinstance(m, EncoderReading) and est.initialised and est.state_time_ns() != last:
            last = est.state_time_ns()
            if win.offer_keyframe(last, est.x, est.P):
                ref = sched.run(last * 1e-9, win.refine)
                if ref is not None and ref.t_ns == est.state_time_ns():
                    est.x[:], est.P[:] = apply_to_filter(est.x, est.P, ref, est.layout)
                    applied += 1
    est.flush()
    i = int(np.argmin(np.abs(run.t_ns - est.state_time_ns())))
    e = np.r_[so3_log(run.R_WB[i].T @ est.x[:9].reshape(3, 3)), est.x[9:12] - run.p_WB[i]]
    return e, est.P[:6, :6].copy(), applied


def test_closed_loop_replacement_does_not_count_information_twice():
    """60 s with a refinement every 2 s replacing the filter's state: the covariance does not
    collapse below the filter's own (it would if the window's information were fused again),
    and the estimate stays consistent with the truth."""
    robot = RobotDescription()
    run = make_run(robot, 60.0, seed=5)
    e0, P0, _ = _run_filter(robot, run, False)
    e1, P1, applied = _run_filter(robot, run, True)
    assert applied >= 25
    ratio = np.sqrt(np.diag(P1) / np.diag(P0))
    # never overconfident against the filter; somewhat wider where the filter used more
    # (non-holonomic at 50 Hz, the window at its keyframes only)
    assert np.all((ratio > 0.7) & (ratio < 1.6)), ratio
    assert e1 @ np.linalg.solve(P1, e1) < 22.5  # chi2(6) 0.999
    assert np.linalg.norm(e1[3:]) < 1.5 * np.linalg.norm(e0[3:]) + 0.05
