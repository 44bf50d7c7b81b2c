"""The check as a library: :func:`run_check` runs the passes over one open log and returns a
:class:`~pipeodo.app.check.result.CheckResult`; REPORT/ gets summary.json, report.html (+ PNGs),
ring_map.ply, frames.csv and run.geojson (with two GPS markers).

1. sensor health from the log's stamps (:mod:`~pipeodo.app.check.health`);
2. the trajectory (:mod:`~pipeodo.app.check.trajectory`): the ES-UKF over the log, a TUM file or
   the simulated ground truth;
3. elbows of the trajectory (once), the estimate's elbows bridged by the encoder, the log pass
   (:mod:`~pipeodo.app.check.log_pass`: rings, colours, encoder distance, IMU and fog watch), the
   written map registered on the pipe axis (:mod:`~pipeodo.app.check.anchoring`);
4. the findings and exports (:mod:`~pipeodo.app.check.analysis`), the log pass's verdicts, the
   trajectory's plausibility (:mod:`pipeodo.app.plausibility`: the estimator's verdict, or one made
   here for a trajectory from a file); on an untrusted trajectory elbows are not detected and no
   chainage is given (defects, intervals), with the reason in the notes;
5. the report (:mod:`~pipeodo.app.check.report`) and summary.json (:func:`~pipeodo.app.check.result.summary_dict`).

The log is opened once and every pass reads that RunLog (an open costs an index read, not a
scan). Missing inputs are reported, never fatal, except a log without IMU and without any
trajectory source. ``cpu_s`` has the CPU seconds per stage.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from mapping.elbows import ElbowParams, detect_elbows
from mapping.profile_types import Elbow
from pipeodo.app.check.analysis import Analysis, add_chainage, analyse, path_length_m, write_exports
from pipeodo.app.check.anchoring import anchor_map, bridge_elbows
from pipeodo.app.check.health import apply_pass_health, estimator_intervals, stamp_health
from pipeodo.app.check.log_pass import LogPass, LogPassResult
from pipeodo.app.check.options import CheckOptions
from pipeodo.app.check.progress import NullProgress, PassProgress
from pipeodo.app.check.report import write_report
from pipeodo.app.check.result import (
    CheckResult,
    Distance,
    HealthInterval,
    MapAnchor,
    Outputs,
    RingPasses,
    geometry_trusted,
    summary_dict,
)
from pipeodo.app.check.trajectory import TrajectoryChoice, choose_trajectory, scenario_start_chainage
from pipeodo.app.extrinsics import robot_for_log
from pipeodo.app.plausibility import PlausibilityInputs, assess
from pipeodo.core.jsonio import write_json
from pipeodo.services.io import reader


class _Stages:
    """CPU seconds per stage, each from the end of the one before."""

    def __init__(self):
        self.cpu_s: dict[str, float] = {}
        self._t0 = time.process_time()

    def done(self, stage: str) -> None:
        t = time.process_time()
        self.cpu_s[stage] = t - self._t0
        self._t0 = t


@dataclass
class _MapPass:
    """The log pass, and what placing the rings found."""

    elbows: list[Elbow] | None
    rings: LogPassResult
    anchor: MapAnchor | None


def run_check(
    log_path, out_dir, options: CheckOptions | None = None, robot=None, progress: PassProgress | None = None
) -> CheckResult:
    """Check the run in ``log_path`` (see the module docstring) into the directory ``out_dir``.

    ``robot``: the robot description for a foreign bag (None: the log's own, with the extrinsics of its
    /tf_static where that gives none). ``progress``: told
    how far the log pass has got (None: nothing shown)."""
    options = options or CheckOptions()
    progress = progress or NullProgress()
    stages = _Stages()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    # the log is opened once: every pass below (stamps, estimator, log pass) reads the same RunLog
    with reader.open_log(log_path, robot) as log:  # looked up at the call: tools and tests wrap it
        if robot is None:
            robot_for_log(log)  # the extrinsics its /tf_static carries, where the log's TOML gives none
        result = _check(log, str(log_path), out, options, progress, stages)
    write_json(out / "summary.json", summary_dict(result))
    return result


def _check(log, log_name: str, out: Path, opts: CheckOptions, progress: PassProgress, stages: _Stages) -> CheckResult:
    robot = log.robot
    notes: list[str] = []
    sensors, missing = stamp_health(log, robot)
    s0 = opts.start_chainage_m if opts.start_chainage_m is not None else scenario_start_chainage(log, notes)
    stages.done("sensor_health")
    choice = choose_trajectory(log, out, opts, notes, progress.shown)
    stages.done("trajectory")
    est_intervals = estimator_intervals(sensors, choice.est_summary) if choice.est_summary else []
    plaus = (choice.est_summary or {}).get("plausibility") if choice.estimated else None
    mp = _map_pass(log, robot, choice, out, opts, s0, missing, notes, progress, geometry_trusted(plaus))
    stages.done("log_pass")
    lp = mp.rings
    if plaus is None and choice.traj is not None:
        plaus = _plausibility(log, robot, choice, lp)
    if not geometry_trusted(plaus):
        _suppress_geometry(mp, plaus, notes)
    fog = lp.fogged + lp.ring_lost + (lp.imu.saturated_intervals + lp.imu.stuck_intervals if lp.imu is not None else [])
    fog += lp.twist.stuck_intervals if lp.twist is not None else []
    if geometry_trusted(plaus):
        add_chainage(fog, choice.traj, s0, log.start_ns)
    blind = [iv for iv in fog if iv.source == "camera" and iv.start_chainage_m is not None]
    found = analyse(robot, choice.traj, mp.elbows, lp.profile, lp.defects, lp.fixes, s0, blind, choice.estimated, notes)
    write_exports(found, mp.elbows, out, log_name)
    stages.done("analysis")
    apply_pass_health(sensors, lp.fogged, lp.ring_lost_fraction, lp.can, lp.imu, lp.twist)
    result = _result(log, log_name, out, opts, sensors, missing, choice, mp, found, [*fog, *est_intervals], notes)
    result.plausibility = plaus
    write_report(summary_dict(result), found, out)
    stages.done("report")
    result.cpu_s = stages.cpu_s
    return result


def _map_pass(
    log,
    robot,
    choice: TrajectoryChoice,
    out: Path,
    opts: CheckOptions,
    s0: float,
    missing: list[str],
    notes: list[str],
    progress: PassProgress,
    trusted: bool = True,
) -> _MapPass:
    """Elbows of the trajectory (not on an untrusted one), the estimate's elbows bridged, the log
    pass, the map registered."""
    traj, D = choice.traj, robot.pipe.nominal_diameter_m
    elbows = detect_elbows(traj, s0, ElbowParams(diameter_m=D)) if (traj is not None and trusted) else None
    map_traj, bridges = traj, []
    if opts.anchor_map and choice.estimated and elbows:
        if "encoders" not in missing and robot.encoders:
            map_traj, bridges = bridge_elbows(log, robot, traj, elbows, s0)
        elif robot.topics.wheel_odometry in log.topics:
            map_traj, bridges = bridge_elbows(log, robot, traj, elbows, s0, use_twist=True)
    lp = LogPass(
        log,
        robot,
        map_traj,
        out,
        stride=opts.ring_stride,
        voxel_m=opts.voxel_m,
        start_chainage_m=s0,
        refine=opts.refine,
        missing=missing,
        notes=notes,
        elbows=elbows,
        estimated=choice.estimated,
        progress=progress,
    ).run()
    anchor = None
    if opts.anchor_map and lp.ply is not None and lp.coarse is not None:
        anchor = MapAnchor(anchor_map(lp.ply, lp.coarse, lp.coarse_defects, elbows, D), bridges)
    return _MapPass(elbows, lp, anchor)


def _plausibility(log, robot, choice: TrajectoryChoice, lp: LogPassResult) -> dict:
    """The verdict on a trajectory the estimator did not give (a file, the ground truth): its path
    against the speed sensors' distances and the robot's top speed."""
    dist = {k: v for k, v in (("encoder", lp.encoder_m), ("wheel_odometry", lp.wheel_odometry_m)) if v is not None}
    return assess(PlausibilityInputs(duration_s=float(log.duration_s), path_length_m=path_length_m(choice.traj),
                                     max_speed_m_s=float(robot.crawler.max_speed_m_s),
                                     speed_distance_m=dist)).to_dict()


def _suppress_geometry(mp: _MapPass, plaus: dict, notes: list[str]) -> None:
    """No elbows and no chainages from an untrusted trajectory; the reason goes into the notes."""
    codes = ", ".join(dict.fromkeys(r["code"] for r in plaus.get("reasons") or []))
    mp.elbows = None
    notes.append(f"elbows and chainages not reported: the trajectory is {plaus.get('status')}, position "
                 f"{plaus.get('position')} ({codes}; see plausibility)")


def _result(
    log,
    log_name: str,
    out: Path,
    opts: CheckOptions,
    sensors,
    missing,
    choice: TrajectoryChoice,
    mp: _MapPass,
    found: Analysis,
    intervals: list[HealthInterval],
    notes: list[str],
) -> CheckResult:
    lp = mp.rings
    est = choice.est_summary or {}
    return CheckResult(
        log=log_name,
        duration_s=float(log.duration_s),
        sensors=sensors,
        missing=missing,
        trajectory_source=choice.source,
        estimator_sensors=(est.get("fusion") or {}).get("fused", est.get("sensors")),
        distance=Distance(lp.encoder_m, found.path_length_m, lp.wheel_odometry_m),
        diameter=found.diameter,
        elbows=mp.elbows,
        defects=found.defects,
        not_assessed=found.not_assessed,
        georef=found.georef,
        intervals=intervals,
        notes=notes,
        outputs=Outputs(
            ply=str(lp.ply) if lp.ply is not None else None,
            geojson=found.geojson,
            csv=found.csv,
            report=str(out / "report.html"),
            summary=str(out / "summary.json"),
        ),
        ring_passes=RingPasses(lp.n_rings, lp.n_refined, opts.ring_stride, lp.n_profile, lp.refine_windows_s),
        ring_map_anchor=mp.anchor,
        fusion=est.get("fusion"),
    )
