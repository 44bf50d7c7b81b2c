"""The trajectory the check places everything with: a TUM file, the simulated ground truth, or
the ES-UKF over the log (``pipeodo.app.pipeline.run_log``)."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

from pipeodo.app.check.options import CheckOptions
from pipeodo.app.pipeline import run_log
from pipeodo.core.errors import PipeodoError
from pipeodo.core.tomlio import loads
from pipeodo.core.types import CanFrame
from pipeodo.core.trajectory import Trajectory, read_tum
from pipeodo.services.io.ground_truth import ground_truth_from_log

logger = logging.getLogger(__name__)

#: ``trajectory_source`` of the ES-UKF estimate
ESTIMATE = "ES-UKF estimate"
SCENARIO_TOPIC = "/sim/scenario"


@dataclass
class TrajectoryChoice:
    """The trajectory (None: none), where it came from, and the estimator's summary when it ran."""

    traj: Trajectory | None
    source: str
    est_summary: dict | None = None

    @property
    def estimated(self) -> bool:
        return self.source == ESTIMATE


def choose_trajectory(log, out: Path, opts: CheckOptions, notes: list[str], progress: bool) -> TrajectoryChoice:
    """From the open RunLog ``log``: ``opts.trajectory``, else the ground truth with
    ``opts.ground_truth``, else the estimator (into ``out``/estimate/; the ground truth if it fails)."""
    has_gt = log.robot.topics.ground_truth in log.topics
    if opts.trajectory is not None:
        return TrajectoryChoice(read_tum(opts.trajectory), f"file {opts.trajectory}")
    if opts.ground_truth:
        if not has_gt:
            notes.append("--ground-truth: the log has no /ground_truth/pose; running the estimator instead")
        else:
            return TrajectoryChoice(ground_truth_from_log(log), "ground truth (simulated log)")
    sensors = opts.sensors if opts.sensors is not None else sensors_in_log(log)
    try:
        est = run_log(log, out / "estimate", sensors=sensors, progress=progress, write_bag=False)
        return TrajectoryChoice(read_tum(out / "estimate" / "trajectory.tum"), ESTIMATE, est)
    except PipeodoError as exc:
        notes.append(f"estimator: {exc}")
        logger.warning("check: estimator failed: %s", exc)
        if has_gt:
            notes.append("falling back to the simulated ground truth for the map")
            return TrajectoryChoice(ground_truth_from_log(log), "ground truth (estimator failed)")
        return TrajectoryChoice(None, "none")


#: CAN frames read to decide whether the bus carries the robot's encoders
CAN_PROBE_FRAMES = 2000


def can_decodes(log, robot, max_frames: int = CAN_PROBE_FRAMES) -> bool:
    """Whether any of the first ``max_frames`` CAN frames of the log decode into an encoder reading
    (the robot's decoder bank, :mod:`drivers.can.bank`)."""
    from drivers.can.bank import DecoderBank

    if robot.topics.can not in log.topics or not robot.encoders:
        return False
    bank = DecoderBank(robot.encoders)
    for i, m in enumerate(log.messages(types={CanFrame})):
        if not m.is_error and bank.decode(m):
            return True
        if i + 1 >= max_frames:
            break
    return False


def sensors_in_log(log) -> str:
    """The check's default ``--sensors``: the IMU and the speed sensors the log has: ``can`` when
    CAN frames decode into encoder readings, ``wheel_odometry`` when its topic has messages (never
    an encoder that is not there)."""
    robot = log.robot
    out = ["imu"]
    if can_decodes(log, robot):
        out.append("can")
    wo = log.topics.get(robot.topics.wheel_odometry)
    if wo is not None and wo.count > 0:
        out.append("wheel_odometry")
    return ",".join(out)


def scenario_start_chainage(log, notes: list[str]) -> float:
    """The ``[mission] start_chainage_m`` of a simulated log's scenario, else 0."""
    text = log.text(SCENARIO_TOPIC) if SCENARIO_TOPIC in log.topics else None
    if not text:
        return 0.0
    try:
        s0 = float(loads(text, SCENARIO_TOPIC).get("mission", {}).get("start_chainage_m", 0.0))
    except (PipeodoError, TypeError, ValueError):
        return 0.0
    if s0:
        notes.append(f"chainage starts at {s0:g} m (the simulated scenario's mission.start_chainage_m)")
    return s0
