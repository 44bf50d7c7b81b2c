"""The estimation session of ``pipeodo run`` fed live, as a stream of odometry rows.

:class:`LiveEstimator` wraps :class:`pipeodo.app.session.EstimationSession` with the plan a
replay of the recording makes (``SessionPlan.for_topics`` over the topics the live sources
record): the same CAN decoder bank, front-ends (decimated by the session's
:class:`~pipeodo.app.frontends.FrontendRates`), estimator and forgetting, so a recording replays
with ``pipeodo run`` to the same trajectory.

Frames are admitted ahead, in the runner's dispatcher thread (:class:`FrameAdmission`): only those
the session's front-ends will process enter the estimator's inbox, a few per second, so the
estimator thread neither falls behind on frames it would skip nor loses, to an inbox cap, a frame
the replay would process.

``feed(msg)`` returns the new :class:`pipeodo.core.types.Odometry` rows (the filter writes one at
every fused encoder/constraint time), polled every ``poll_s`` of log time and at :meth:`finish`
(``Estimator.odometry_arrays`` copies the rows in memory: a poll costs about a millisecond, so
it is not done per message);
rows revised by a rewind of the filter are not re-emitted (the stream stays time-ordered).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from typing import Protocol

from pipeodo.app.session import FRONTEND_TYPES, EstimationSession, SessionPlan
from pipeodo.core import types as pt
from pipeodo.core.config import RobotDescription

log = logging.getLogger(__name__)

KEEP_HISTORY_S = 30.0  # estimator rows kept for pose queries (the rest is in the recording)


class StreamEstimator(Protocol):
    """What the live runner needs of an estimator."""

    def accepts(self, msg) -> bool: ...

    def feed(self, msg) -> list[pt.Odometry]: ...

    def finish(self) -> list[pt.Odometry]: ...


def live_topics(robot: RobotDescription, source_names: Iterable[str]) -> set[str]:
    """The log topics that sources of these names record (the runner's names: imu, can, camera, lidar, ...)."""
    tp = robot.topics
    by_name = {"imu": (tp.imu,), "can": (tp.can,), "camera": (tp.camera_visual, tp.camera_profile),
               "lidar": (tp.lidar,)}
    return {t for n in source_names for t in by_name.get(n, ())}


class FrameAdmission:
    """The session's front-end decimation run ahead on the dispatcher thread.

    Until the estimator reports the first front-end message it processed (``start(t_ns)``, from
    its own thread) every frame is admitted and its stamp kept; then the decimators
    (:func:`pipeodo.app.frontends.make_decimators`, the front-ends' own) are run over the kept
    stamps from that time on, and from then on a frame is admitted only if the front-ends will
    take it: a profiling frame or LiDAR scan its decimator keeps, a visual frame that starts a pair
    or follows one that did. What is admitted is a superset of what the front-ends process, and a
    decimator sees a frame it would not keep without changing, so they keep the same frames as on
    the whole stream."""

    def __init__(self, robot: RobotDescription, plan: SessionPlan, rates) -> None:
        from pipeodo.app.frontend_rates import FrontendRates, make_decimators

        fr = rates if isinstance(rates, FrontendRates) else FrontendRates.parse(rates)
        self.ring, self.visual, self.lidar = make_decimators(robot, fr, plan.frontends)
        # a visual frame the decimator did not keep right after a kept one must be one it would
        # not keep on the whole stream either: pairs are 1/camera rate apart
        self.exact = self.visual.rate_hz <= 0 or 1.0 / self.visual.rate_hz > 1.5 / robot.camera.rate_hz
        self.start_ns: int | None = None  # set by the estimator thread
        self._pending: list = []
        self._started = False
        self._pair_open = False

    def start(self, t_ns: int) -> None:
        """The estimator's front-ends processed their first message, stamped ``t_ns``."""
        self.start_ns = int(t_ns)

    def admit(self, msg) -> bool:
        if not isinstance(msg, (pt.ImageFrame, pt.PointCloud)) or not self.exact:
            return True
        if not self._started:
            if self.start_ns is None:
                self._pending.append(msg)
                return True
            self._started = True
            for m in self._pending:
                if m.t_ns >= self.start_ns:
                    self._decide(m)
            self._pending = []
        return self._decide(msg)

    def _decide(self, msg) -> bool:
        if isinstance(msg, pt.PointCloud):
            return self.lidar.keep(msg.t_ns)
        if msg.kind == "profile":
            return self.ring.keep(msg.t_ns)
        if self._pair_open:
            self._pair_open = False
            return True
        self._pair_open = self.visual.keep(msg.t_ns)
        return self._pair_open


class LiveEstimator:
    """An :class:`~pipeodo.app.session.EstimationSession` whose odometry is streamed (module docstring).

    ``topics``: what the live sources record (:func:`live_topics`); ``sensors``: as ``--sensors``
    (None: every sensor those topics carry, as ``pipeodo run`` does on the recording)."""

    def __init__(self, robot: RobotDescription, topics: Iterable[str] | None = None, sensors: str | None = None, *,
                 rates=None, keep_history_s: float = KEEP_HISTORY_S, forget_every_s: float = 1.0,
                 poll_s: float = 0.25) -> None:
        from fusion.health import MAX_INTERVALS

        topics = live_topics(robot, ("imu", "can")) if topics is None else set(topics)
        self.plan = SessionPlan.for_topics(robot, sensors, topics)
        self.session = EstimationSession(robot, self.plan, rates=rates, keep_history_s=keep_history_s,
                                         forget_every_s=forget_every_s)
        self.estimator = self.session.estimator
        # bounded for a run of hours; the older intervals go to run_session's intervals.jsonl
        self.estimator.health.max_intervals = MAX_INTERVALS
        self.admission = FrameAdmission(robot, self.plan, rates) if self.plan.frontends else None
        self.poll_ns = int(poll_s * 1e9)
        self._next_poll = -(2**62)
        self._last_ns = -(2**62)

    def accepts(self, msg) -> bool:
        """What :meth:`feed` uses (the runner sends it nothing else); called on the dispatcher thread."""
        if not self.session.accepts(msg):
            return False
        return self.admission is None or self.admission.admit(msg)

    def feed(self, msg) -> list[pt.Odometry]:
        adm = self.admission
        if adm is not None and adm.start_ns is None and type(msg) in FRONTEND_TYPES and self.estimator.initialised:
            adm.start(msg.t_ns)  # the session's front-ends take this message: they start here
        self.session.feed(msg)
        if msg.t_ns < self._next_poll:
            return []
        self._next_poll = msg.t_ns + self.poll_ns
        return self._new_rows()

    def finish(self) -> list[pt.Odometry]:
        self.session.finish()
        return self._new_rows()

    def _new_rows(self) -> list[pt.Odometry]:
        est = self.estimator
        if not est.initialised:
            return []
        odo = est.odometry_arrays()
        t = odo["t_ns"]
        out = []
        for i in range(int((t > self._last_ns).argmax()) if t.size and t[-1] > self._last_ns else t.size, t.size):
            t_ns = int(t[i])
            if t_ns <= self._last_ns:
                continue
            self._last_ns = t_ns
            out.append(pt.Odometry(t_ns, odo["quat_wxyz"][i], odo["p_WB"][i], odo["cov6"][i], odo["v_W"][i],
                                   odo["v_cov"][i]))
        return out

    def trajectory_arrays(self):
        return self.estimator.trajectory_arrays()
