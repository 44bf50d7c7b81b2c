"""The straight-pipe constraint: its detector (pitch/yaw rate over two windows of the IMU buffer)
and its update, standing aside while the cylinder-axis model fuses."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from fusion.models.straight_pipe import StraightPipeModel
from fusion.state import Layout
from fusion.updaters.shared import FilterView, SharedUpdate


class StraightPipeUpdater:
    """replaced_by(t): True while another model measures what this one assumes (then skipped)."""

    def __init__(self, f: FilterView, update: SharedUpdate, robot, replaced_by: Callable[[float], bool]):
        self.f = f
        self.update = update
        self.model = StraightPipeModel(f.layout, axis_offset_m=robot.crawler.axis_offset_m,
                                       sigma_lat_m=robot.filter.straight_pipe_lateral_sigma_m)
        self.replaced_by = replaced_by

    def snapshot(self) -> tuple:
        return self.model.snapshot()

    def restore(self, s: tuple) -> None:
        self.model.restore(s)

    def step(self, t: float) -> None:
        """Run the detector at its period and update while in a straight."""
        sp = self.model
        if t - sp.last_check_t < sp.period_s:
            return
        sp.last_check_t = t
        f = self.f
        i1 = f.k + 1
        it = f.imu.t[:i1]
        i_long = int(np.searchsorted(it, t - sp.window_s))
        i_short = int(np.searchsorted(it, t - sp.short_window_s))
        bg = f.x[Layout.nominal_b_g]
        r_long = sp.turn_rate(f.imu.g[i_long:i1], bg)
        r_short = sp.turn_rate(f.imu.g[i_short:i1], bg)
        was = sp.active
        if sp.step(t, f.x, f.P, r_long, r_short):
            if self.replaced_by(t):
                # the cylinder-axis model measures what this constraint assumes: never both
                f.health.reject(sp.name, "cylinder_axis_active")
            else:
                self.update(sp.name, sp.measurement())
        if was and not sp.active:
            f.health.interval(sp.name, "straight", sp.t_begin, t)
