"""What a rewind returns to: the filter and every part with a state, at one time."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class Snapshot:
    """Saved in :class:`fusion.queue.MeasurementQueue` after each applied step (copies of x, P)."""

    t_s: float  # filter time, s since the first measurement
    x: np.ndarray
    P: np.ndarray
    k: int  # index of the last IMU sample integrated
    n_rec: int  # trajectory rows written
    n_odo: int  # odometry rows written
    health: tuple  # :meth:`fusion.health.Health.snapshot`
    kinematics: tuple  # :meth:`fusion.updaters.kinematics.KinematicUpdater.snapshot`
    straight_pipe: tuple | None  # the straight-pipe model's, None without it
    perception: tuple  # :meth:`fusion.updaters.perception.PerceptionUpdater.snapshot`
    gravity: int = 0  # :meth:`fusion.updaters.gravity.GravityUpdater.snapshot` (0 without it)
