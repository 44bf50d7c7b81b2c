"""Records and queries of the estimate, as the :class:`fusion.estimator.Estimator` answers them:
the trajectory and odometry arrays, the pose at a time (predicted ahead of the filter, from the
records behind it), the relative motion between two times, and the forgetting of old rows."""

from __future__ import annotations

from fusion.errors import EstimatorError
from fusion.records import relative_motion
from pipeodo.core.lie import R_to_quat_wxyz
from pipeodo.core.types import PoseWithCovariance


class EstimateQueries:
    """The query side of the estimator (a mixin over its ``records``, ``propagator``, ``queue``,
    ``x``, ``P``, ``t_s``, ``t0_ns`` and ``initialised``), with the clock conversions."""

    def _ts(self, t_ns: int) -> float:
        return (int(t_ns) - self.t0_ns) * 1e-9

    def _ns(self, t_s: float) -> int:
        return self.t0_ns + round(t_s * 1e9)

    def forget_history(self, keep_s: float, min_rows: int = 4096, on_drop=None) -> None:
        """Drop trajectory and odometry rows older than ``keep_s`` before the filter time, for flat
        memory in long live runs (``pipeodo live``), keeping those a rewind may return to: see
        :meth:`fusion.records.Records.forget`; ``pose_at`` / ``relative_motion`` then answer within
        the kept history only."""
        if self.records.enabled and self.records.n_rec:
            self.records.forget(self.t_s - keep_s, self.queue, min_rows, self.t0_ns, on_drop)

    def _require(self) -> None:
        if not self.initialised:
            raise EstimatorError("estimator has no state yet "
                                 "(static initialisation needs robot.filter.static_init_s of IMU samples)")

    def trajectory_arrays(self):
        """(t_ns (N,), p_WB (N, 3), quat_wxyz (N, 4)) of every IMU sample time since the start."""
        self._require()
        return self.records.trajectory_arrays(self.t0_ns)

    def odometry_arrays(self) -> dict:
        """Odometry rows at fused measurement times: t_ns, p_WB, quat_wxyz, cov6, v_W, v_cov."""
        return self.records.odometry_arrays(self.t0_ns or 0)

    def _pose_cov_at(self, t: float):
        """(R, p, cov6) at time t (s): predicted if t is ahead of the filter, else from the records."""
        if t >= self.t_s - 1e-12:
            return self.propagator.pose_ahead(self.x, self.P, self.t_s, t)
        return self.records.pose_cov_at(t, self.P)

    def pose_at(self, t_ns: int) -> PoseWithCovariance:
        """T_WB at t_ns with its 6x6 covariance over [dtheta, dp] (right perturbation)."""
        self._require()
        R, p, cov = self._pose_cov_at(self._ts(t_ns))
        return PoseWithCovariance(t_ns=int(t_ns), quat_wxyz=R_to_quat_wxyz(R), p_WB=p, covariance=cov)

    def relative_motion(self, t0_ns: int, t1_ns: int):
        """(T_B0B1 (4, 4), cov6 over [dtheta, dp] of the relative pose, dp in B0): see
        :func:`fusion.records.relative_motion` for the covariance."""
        self._require()
        return relative_motion(*self._pose_cov_at(self._ts(t0_ns)), *self._pose_cov_at(self._ts(t1_ns)))

    def state_time_ns(self) -> int:
        self._require()
        return self._ns(self.t_s)
