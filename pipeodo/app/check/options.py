"""How to check a run: :class:`CheckOptions` (the ``pipeodo check`` options)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

# what the ES-UKF fuses for the check's trajectory. On the 10-minute gas-main log (all sensors, one
# core here) the whole check takes 43 s of CPU with IMU + CAN (estimator ~6 s; dislocation at
# 102.69 m = 336.9 ft, truth 102.41 m = 336.0 ft; drift 0.56 %), 84 s with the camera and LiDAR
# front-ends as well (estimator ~50 s; 102.58 m, drift 0.33 %) and 56 s with IMU + CAN + LiDAR
# (102.94 m, drift 0.60 %): IMU + CAN is what meets "a 10-minute log in under 60 s" and the
# +-1 ft of the issue; --sensors imu,can,camera,lidar buys the better estimate with the time
# ... on the logs that have CAN encoders. The default (``sensors=None``) is the IMU and the speed
# sensors the log has (:func:`pipeodo.app.check.trajectory.sensors_in_log`: CAN when its frames
# decode, wheel odometry when its topic has messages); ESTIMATOR_SENSORS is that choice on a crawler log
ESTIMATOR_SENSORS = "imu,can"


@dataclass(frozen=True)
class CheckOptions:
    """Options of :func:`pipeodo.app.check.run_check`.

    trajectory: a TUM trajectory to use instead of running the estimator.
    ground_truth: simulated logs: /ground_truth/pose as the trajectory.
    sensors: what the ES-UKF fuses when it gives the trajectory (``--sensors`` text of ``pipeodo run``);
        None: the IMU and the speed sensors the log has (CAN encoders, wheel odometry).
    ring_stride: coarse pass: every N-th profiling frame (sooner after D/12 of travel, every 8 N-th at a stop).
    refine: full-rate second pass around the defects the coarse pass found (coarse-to-fine).
    voxel_m: ring-map voxel edge, m.
    anchor_map: register the ring map on the pipe axis (:mod:`mapping.axis_anchor`).
    start_chainage_m: chainage of the start of the run, m; None: the ``[mission] start_chainage_m``
        of a simulated log's scenario (``/sim/scenario``), else 0 (a real run starts at the entry).
    """

    trajectory: Path | None = None
    ground_truth: bool = False
    sensors: str | None = None
    ring_stride: int = 4
    refine: bool = True
    voxel_m: float = 0.005
    anchor_map: bool = True
    start_chainage_m: float | None = None
