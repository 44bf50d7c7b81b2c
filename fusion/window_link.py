"""The filter's link to the keyframe window (:mod:`fusion.window`): what it hands the window (each
fused measurement once, also across rewinds), when it offers a keyframe, and when a refinement
flows back into the filter."""

from __future__ import annotations

import logging

import numpy as np

from pipeodo.core.errors import PipeodoError

log = logging.getLogger(__name__)

# window sizes and the floor on the window's cylinder covariance (tilt, tilt, offset, offset)
KEYFRAME_EVERY_S = 0.5
MAX_KEYFRAMES = 10
MAX_ITERATIONS = 10
CYLINDER_FLOOR = np.diag([1e-6, 1e-6, 4e-6, 4e-6])


class WindowLink:
    def __init__(self, robot, budget_fraction: float):
        from fusion.window import KeyframeWindow, RefinementScheduler

        fc = robot.filter
        self.window = KeyframeWindow(robot, keyframe_every_s=KEYFRAME_EVERY_S, max_keyframes=MAX_KEYFRAMES,
                                     max_iterations=MAX_ITERATIONS)
        self.scheduler = RefinementScheduler(budget_fraction=budget_fraction, every_s=fc.refine_every_s,
                                             max_lag_s=max(fc.max_lag_s, 0.5), min_realtime_factor=0.0)
        self.refinements_applied = 0
        self._last: dict[str, int] = {}

    def add(self, stream: str, t_ns: int, add) -> None:
        """Hand a fused measurement to the window once: a replay after a rewind does not repeat it."""
        if t_ns <= self._last.get(stream, -(1 << 62)):
            return
        self._last[stream] = t_ns
        try:
            add(t_ns)
        except PipeodoError as exc:
            log.debug("window: %s at %d not taken: %s", stream, t_ns, exc)

    def add_cylinder(self, t_ns: int, m, axis_id: int) -> None:
        """A cylinder fit, its covariance re-expressed in the window's basis for the axis."""
        from fusion.window.factors import perpendicular_basis

        a = np.asarray(m.axis_B, dtype=float)
        Bm = perpendicular_basis(a)
        M = Bm.T @ np.asarray(m.basis_B)
        J = np.zeros((4, 4))
        J[:2, :2] = M
        J[2:, 2:] = M
        self.window.add_cylinder(t_ns, a, np.asarray(m.offset_B), J @ np.asarray(m.covariance) @ J.T + CYLINDER_FLOOR,
                                 axis_id=axis_id)

    def step(self, t_s: float, t_ns: int, x: np.ndarray, P: np.ndarray, layout, latest_ns: int | None) -> bool:
        """Offer a keyframe at the filter's time; when the scheduler allows, refine and write the
        refinement into x, P. True if it did (the caller then saves a snapshot)."""
        from fusion.window import apply_to_filter

        if not self.window.offer_keyframe(t_ns, x, P):
            return False
        if len(self.window.keyframes) < self.window.max_keyframes:
            return False
        lag = (latest_ns - t_ns) * 1e-9 if latest_ns is not None else None
        ref = self.scheduler.run(t_s, self.window.refine, lag_s=lag)
        if ref is None or ref.t_ns != t_ns or not ref.converged:
            return False
        x_new, P_new = apply_to_filter(x, P, ref, layout)
        if not (np.isfinite(x_new).all() and np.isfinite(P_new).all()):
            return False
        x[:] = x_new
        P[:] = P_new
        self.refinements_applied += 1
        return True

    def stats(self) -> dict:
        return {**self.scheduler.stats(), "applied": self.refinements_applied, "unassociated": self.window.unassociated}
