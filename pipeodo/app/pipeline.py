"""Replay wiring: a run log -> :class:`pipeodo.app.session.EstimationSession` -> outputs.

``run_log(log_path, out_dir, robot=None, sensors=None, progress=True) -> summary dict`` writes

* ``OUT/trajectory.tum``: T_WB at every IMU sample time (TUM, seconds);
* ``OUT/odometry``: a rosbag2/MCAP log with nav_msgs/Odometry (pose and velocity covariance)
  on the robot's odometry topic at every fused encoder/twist time;
* ``OUT/summary.json``: path_length_m, duration_s, realtime_factor (log seconds per wall
  second of processing), per-sensor counts, fused and rejected measurements with reasons,
  NIS per model (mean, band fraction), health intervals, CAN decoder stats, final state;
  ``fusion`` (:func:`pipeodo.app.fusion_report.fusion_report`: configured against actually fused,
  the speed sensors the log had) and ``plausibility`` (:mod:`pipeodo.app.plausibility`).

Memory stays flat over any run length: the session hands the estimator's final rows to
:class:`pipeodo.app.session.StreamedOutputs` every ``FORGET_EVERY_S`` of log time.

``progress``: a factory ``total_s -> Progress`` (``update(done_s)``, ``close()``), e.g. the rich
bar of ``pipeodo run`` (:func:`pipeodo.app.commands.run.rich_progress`); False: none
(:class:`NullProgress`); True: that rich bar, for callers that still pass a flag (the check).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Protocol

import numpy as np

from pipeodo.app.fusion_report import fusion_report
from pipeodo.app.plausibility import PlausibilityInputs, SpeedSensorDistances, assess, peak_speed
from pipeodo.app.session import EstimationSession, SessionPlan, StreamedOutputs
from pipeodo.core.errors import LogError
from pipeodo.core.jsonio import write_json
from pipeodo.core.units import M_PER_IN
from pipeodo.core.types import CameraIntrinsics, CanFrame, ImageFrame, PointCloud, RingProfile, TwistMeasurement

log = logging.getLogger(__name__)

_FE_TYPES = (ImageFrame, PointCloud, CameraIntrinsics)


class Progress(Protocol):
    """Progress over log seconds."""

    def update(self, done_s: float) -> None: ...

    def close(self) -> None: ...


class NullProgress:
    """No progress display."""

    def update(self, done_s: float) -> None:
        pass

    def close(self) -> None:
        pass


ProgressFactory = Callable[[float], Progress]


def _progress(progress: bool | ProgressFactory, total_s: float) -> Progress:
    if progress is False:
        return NullProgress()
    if progress is True:
        from pipeodo.app.commands.run import rich_progress

        return rich_progress(total_s)
    return progress(total_s)


def run_log(log_path, out_dir, robot=None, sensors=None, progress: bool | ProgressFactory = True, *,
            write_bag: bool = True, odometry_rate_hz: float = 50.0, rates=None, image_filter=None,
            estimator_options: dict | None = None) -> dict:
    """Replay a log through an estimation session (see the module docstring). ``log_path``: a path,
    or an open :class:`pipeodo.services.io.reader.RunLog` (then its robot is used and it stays open).
    ``sensors``: text as ``--sensors`` or a set of fusion sensor names; perception models whose
    topics are missing from the log are dropped. ``rates``: :class:`pipeodo.app.frontends.FrontendRates`
    or its text form."""
    from pipeodo.app.extrinsics import robot_for_log
    from pipeodo.services.io import open_log
    from pipeodo.services.io.reader import RunLog

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    # an open RunLog (pipeodo check reads one log several times) is used as it is, with its robot,
    # and left open
    own = not isinstance(log_path, RunLog)
    runlog = open_log(log_path, robot) if own else log_path
    log_path = log_path if own else runlog.path
    try:
        if own and robot is None:
            robot_for_log(runlog)  # the extrinsics its /tf_static carries, where the log's TOML gives none
        robot = runlog.robot
        plan = SessionPlan.for_topics(robot, sensors, runlog.topics)
        if robot.topics.imu not in runlog.topics:
            raise LogError(f"{log_path}: no IMU topic {robot.topics.imu} (topics: {', '.join(sorted(runlog.topics))}); "
                           "set topics.imu with -c or --set")
        outputs = StreamedOutputs(out, robot, write_bag, odometry_rate_hz)
        speeds = SpeedSensorDistances(robot.encoders)
        session = EstimationSession(robot, plan, rates=rates, image_filter=image_filter,
                                    estimator_options=estimator_options, on_final_rows=outputs.add,
                                    start_ns=runlog.start_ns, observers=(speeds,))
        duration = runlog.duration_s
        wall, cpu = _replay(runlog, session, _progress(progress, duration), speeds)
        est = session.estimator
        if not est.initialised:
            outputs.close()
            raise LogError(f"{log_path}: the estimator never initialised (needs {robot.filter.static_init_s} s "
                           f"of usable IMU at the start; robot.filter.start = {robot.filter.start!r})")
        t_ns, p, q = est.trajectory_arrays()
        outputs.add(t_ns, p, q, est.odometry_arrays())
        bag_path = outputs.close()
        summary = _summary(log_path, robot, session, outputs, duration, wall, cpu)
        summary["fusion"] = fusion_report(robot, plan.sensors, summary["fused"], summary["counts"], runlog.topics,
                                          session.counts.readings, est.initialised)
        summary["plausibility"] = _plausibility(robot, est, summary, outputs, speeds, duration).to_dict()
        if summary["plausibility"]["status"] != "ok":  # the command prints the WARNING line
            log.info("%s: %s", log_path, "; ".join(r["message"] for r in summary["plausibility"]["reasons"]))
        summary["outputs"] = {"trajectory": str(out / "trajectory.tum"),
                              "odometry_bag": str(bag_path) if bag_path else None}
        write_json(out / "summary.json", summary)
        return summary
    finally:
        if own:
            runlog.close()


def _replay(runlog, session: EstimationSession, bar: Progress, speeds: SpeedSensorDistances) -> tuple[float, float]:
    """Feed the log into the session (the wheel twists to ``speeds`` too); (wall, cpu) seconds it took."""
    start_ns = runlog.start_ns
    wall0, cpu0 = time.perf_counter(), time.process_time()
    feed = session.feed
    fe_types = (*_FE_TYPES, CanFrame)
    next_tick = 0.0
    try:
        for m in runlog.messages(types=list(session.types)):
            feed(m)
            if type(m) is TwistMeasurement:
                speeds.on_twist(m)
            if type(m) not in fe_types:
                ts = (m.t_ns - start_ns) * 1e-9
                if ts >= next_tick:
                    bar.update(ts)
                    next_tick = ts + 1.0
        session.finish()
    finally:
        bar.update(runlog.duration_s)
        bar.close()
    return time.perf_counter() - wall0, time.process_time() - cpu0


def _summary(log_path, robot, session: EstimationSession, outputs: StreamedOutputs, duration: float,
             wall: float, cpu: float) -> dict:
    s = session.summary(duration)
    return {
        "log": str(log_path),
        "robot": robot.name,
        "sensors": s.pop("sensors"),
        "duration_s": float(duration),
        "wall_s": wall,
        "realtime_factor": float(duration / wall) if wall > 0 else None,
        "cpu_s": cpu,
        "cpu_realtime_factor": float(duration / cpu) if cpu > 0 else None,
        "path_length_m": float(outputs.length_m),
        "poses": int(outputs.n_poses),
        **s,
        "start": session.estimator.stats().get("start"),
        "ring_diameter": _ring_report(session.estimator, outputs, robot) if session.frontends is not None else None,
    }


def _plausibility(robot, est, summary: dict, outputs: StreamedOutputs, speeds: SpeedSensorDistances,
                  duration: float):
    """The verdict on the path (:func:`pipeodo.app.plausibility.assess`) from the summary's numbers,
    the speed sensors' distances and the final position covariance."""
    P_pp = est.P[est.layout.p, est.layout.p]
    ev = np.linalg.eigvalsh(0.5 * (P_pp + P_pp.T))
    sigma = float(np.sqrt(max(ev[-1], 0.0))) if np.all(np.isfinite(ev)) else float("inf")
    t_ns, d = outputs.distance_table()
    nis = {k: {"mean": v.get("mean"), "dim": v.get("dim")} for k, v in (summary.get("nis") or {}).items()}
    return assess(PlausibilityInputs(
        duration_s=float(duration), path_length_m=float(outputs.length_m),
        max_speed_m_s=float(robot.crawler.max_speed_m_s), speed_distance_m=speeds.distances(),
        fused=summary["fused"], nis=nis, position_sigma_m=sigma, peak_speed_m_s=peak_speed(t_ns * 1e-9, d)))


def _ring_report(est, outputs: StreamedOutputs, robot) -> dict:
    t_ns, d = outputs.distance_table()
    return ring_diameter_report(est.rings, lambda t: np.interp(t, t_ns, d), robot.pipe.nominal_diameter_m)


def ring_diameter_report(rings: list[RingProfile], chainage_fn=None, nominal_m: float | None = None, bin_m: float = 5.0,
                         t0_ns: int = 0) -> dict:
    """Laser-ring diameter: median over the run and per chainage bin, against the records.

    chainage_fn(t_ns array) -> (N,) metres travelled (the estimate's path length); nominal_m:
    the robot's pipe records (``robot.pipe.nominal_diameter_m``).
    """
    if not rings:
        return {"n_rings": 0}
    t = np.array([r.t_ns for r in rings], dtype=np.int64)
    D = np.array([r.diameter_m for r in rings])
    med = float(np.median(D))
    out = {"n_rings": int(D.size), "median_m": med, "median_in": med / M_PER_IN, "p05_m": float(np.percentile(D, 5)),
           "p95_m": float(np.percentile(D, 95))}
    # nominal pipe sizes in inches: the reported size is the nearest
    sizes = np.array([4, 6, 8, 10, 12, 15, 18, 21, 24, 27, 30, 36, 42, 48])
    out["nominal_size_in"] = int(sizes[np.argmin(np.abs(sizes - med / M_PER_IN))])
    if nominal_m is not None:
        out["records_m"] = float(nominal_m)
        out["records_in"] = float(nominal_m) / M_PER_IN
        out["mismatch_m"] = med - float(nominal_m)
    if chainage_fn is not None:
        s = np.asarray(chainage_fn(t), dtype=np.float64)
        bins = np.floor(s / bin_m).astype(int)
        rows = []
        for b in np.unique(bins):
            sel = bins == b
            rows.append({"from_m": float(b * bin_m), "to_m": float((b + 1) * bin_m), "n": int(sel.sum()),
                         "median_m": float(np.median(D[sel]))})
        out["per_chainage"] = rows
    return out


