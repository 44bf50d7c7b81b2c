"""The live runner: drivers -> time-ordered queue -> recorder + estimator -> TUM poses + UDP status.

Threads (one per source; OpenCV's capture and JPEG encoding release the GIL, and the IMU
driver sleeps between FIFO bursts, so threads suffice on a Raspberry Pi 4/5; a source
that burns Python CPU can be wrapped in a process without changing this file, it only has to
be an iterable of measurements)::

    source threads --put--> TimeOrderedQueue --dispatcher--> recorder Inbox --> recorder thread (everything)
                                                        \\--> estimator Inbox --> estimator thread
                                                                                -> Odometry -> TUM, recorder, status
    status thread: UDP/JSON datagrams at ~5 Hz (position, chainage, attitude, per-sensor health)

Never blocking the IMU path: ``put`` never blocks and never refuses a non-droppable source
(IMU, CAN, GPS, truth). Droppable sources (camera, LiDAR) have a cap on the messages they
may have waiting, in the ordered queue and again in the estimator inbox; above it a message
is dropped and counted (``dropped`` in the status and the summary). So when the computer
falls behind, camera frames go first and the IMU stream stays complete.

A *source* is any iterable of :mod:`pipeodo.core.types` measurements with ``close()``
(:class:`~pipeodo.app.live.queues.Source`); its :class:`~pipeodo.app.live.queues.SourceSpec` names its
``start`` and ``health`` callables, if it has them. The estimator is a
:class:`~pipeodo.app.live.estimator.StreamEstimator`, the recorder a :class:`RecordSink`.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from pipeodo.core import types as pt
from pipeodo.core.config import RobotDescription


from pipeodo.app.live.estimator import StreamEstimator
from pipeodo.app.live.health import SensorHealth
from pipeodo.app.live.outputs import StatusPublisher, TumWriter, _finite, quat_wxyz_to_rpy_deg
from pipeodo.app.live.queues import Inbox, SourceSpec, TimeOrderedQueue

log = logging.getLogger(__name__)


class RecordSink(Protocol):
    """Where the runner records (:class:`pipeodo.app.recorder.Recorder`)."""

    path: Path | None

    @property
    def counts(self) -> dict[str, int]: ...

    def write(self, msg) -> bool: ...

    def health(self) -> dict: ...


# ---------------------------------------------------------------------------------- chainage
class EncoderChainage:
    """Distance along the pipe from the first wheel encoder's CAN frames (record mode, display):
    the robot's :class:`drivers.can.bank.DecoderBank` and :class:`~drivers.can.bank.EncoderOdometer`
    over that one encoder."""

    def __init__(self, robot: RobotDescription) -> None:
        from drivers.can.bank import DecoderBank, EncoderOdometer
        from pipeodo.core.errors import ConfigError

        self.bank: DecoderBank | None = None
        wheels = [e for e in robot.encoders if e.kind == "wheel"] or list(robot.encoders)
        if not wheels:
            return
        try:
            self.bank = DecoderBank(wheels[:1])
        except ConfigError as exc:  # a DBC that cannot be loaded: no display chainage
            log.warning("chainage from encoder %s unavailable: %s", wheels[0].name, exc)
            return
        self.odometer = EncoderOdometer(wheels[:1])

    def update(self, frame: pt.CanFrame) -> float | None:
        if self.bank is None:
            return None
        d = None
        for r in self.bank.decode(frame):
            d = self.odometer.push(r)
        return d


# ---------------------------------------------------------------------------------- runner
@dataclass
class LiveSummary:
    duration_s: float
    received: dict
    recorded: dict
    dropped: dict
    late: dict
    sensors: dict
    drivers: dict
    poses: int
    status_datagrams: int
    log_path: str | None
    trajectory_path: str | None

    def as_dict(self) -> dict:
        return _finite(self.__dict__.copy())


class LiveRunner:
    """Run sources into the recorder and (optionally) an estimator until stopped.

    estimator: a :class:`~pipeodo.app.live.estimator.StreamEstimator` (``accepts``, ``feed(msg) ->
        list of Odometry``, ``finish``; :class:`~pipeodo.app.live.estimator.LiveEstimator`), or None
        (``pipeodo record``).
    recorder: a :class:`RecordSink` (:class:`pipeodo.app.recorder.Recorder`), or None.
    """

    def __init__(
        self,
        robot: RobotDescription,
        sources: list[SourceSpec],
        *,
        clock: Callable[[], int] = time.time_ns,
        recorder: RecordSink | None = None,
        estimator: StreamEstimator | None = None,
        tum_path: str | Path | None = None,
        status_address: tuple[str, int] | None = None,
        status_rate_hz: float = 5.0,
        max_lag_s: float | None = None,
        mode: str = "live",
    ) -> None:
        self.robot = robot
        self.sources = sources
        self.clock = clock
        self.recorder = recorder
        self.estimator = estimator
        self.mode = mode
        caps = {s.name: (s.cap if s.droppable else None) for s in sources}
        lag = robot.filter.max_lag_s if max_lag_s is None else max_lag_s
        # the ordered queue holds every message for the lag: a droppable source may have
        # rate x lag messages waiting in normal operation, plus its cap of backlog
        qcaps = {
            s.name: (s.cap + math.ceil((s.rate_hz or 0.0) * lag) if s.droppable else None) for s in sources
        }
        self.queue = TimeOrderedQueue(int(lag * 1e9), clock, qcaps)
        # the estimator's inbox: frames the live estimator admitted (decimated, a few per second)
        # may wait longer than the raw stream's cap, so that a frame the replay fuses is not lost
        self.inbox = Inbox({s.name: (s.estimator_cap or s.cap) if s.droppable else None for s in sources})
        # the recorder has its own inbox and thread: an fsync on a slow SD card must not hold
        # up the estimator (IMU never dropped; a camera backlog beyond 4x cap is dropped, counted)
        self.rec_inbox = Inbox({k: (None if v is None else 4 * v) for k, v in caps.items()})
        self.health = {s.name: SensorHealth(s.rate_hz, robot.health.live, robot.imu) for s in sources}
        self.tum = TumWriter(tum_path) if tum_path is not None else None
        self.status_pub = StatusPublisher(status_address) if status_address else None
        self.status_period_s = 1.0 / status_rate_hz
        self.chainage = EncoderChainage(robot)
        self.chainage_m: float | None = None
        self._est_chainage_m = 0.0
        self._last_p: np.ndarray | None = None
        self.last_odometry: pt.Odometry | None = None
        self.poses = 0
        self.estimator_errors = 0
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._sources_done = 0
        self._lock = threading.Lock()
        self._t_start = None
        self.status_history: deque = deque(maxlen=16)
        self._tum_lock = threading.Lock()
        # set at shutdown when the estimator is still behind after its join timeout: it stops,
        # and what it had not processed is counted (estimator_backlog_at_stop) -- it is recorded
        self._est_abandoned = threading.Event()
        self.estimator_backlog_at_stop = 0
        self.status_errors = 0
        self.source_errors: dict[str, str] = {}

    # -- threads -------------------------------------------------------------------------
    def _source_loop(self, spec: SourceSpec) -> None:
        put = self.queue.put
        try:
            for msg in spec.source:
                put(spec.name, msg)
                if self._stop.is_set():
                    break
        except Exception as exc:
            if not self._stop.is_set():
                log.error("source %s stopped: %s", spec.name, exc)
                self.source_errors[spec.name] = str(exc)
        finally:
            with self._lock:
                self._sources_done += 1

    def _dispatch_loop(self) -> None:
        rec = self.recorder
        est = self.estimator
        # the estimator gets only what it uses (ground truth at the IMU rate, triggers, camera
        # frames without front-ends would only wait in its inbox to be thrown away)
        while True:
            batch = self.queue.pop_ready(0.05)
            if not batch:
                if self.queue.closed and len(self.queue) == 0:
                    break
                continue
            now = self.clock()
            for name, msg in batch:
                self.health[name].observe(msg, now)
                if rec is not None:
                    self.rec_inbox.put(name, msg)
                if isinstance(msg, pt.CanFrame):
                    d = self.chainage.update(msg)
                    if d is not None:
                        self.chainage_m = d
                if est is not None and est.accepts(msg):
                    self.inbox.put(name, msg)
        self.inbox.close()

    def _record_loop(self) -> None:
        rec = self.recorder
        for msg in self.rec_inbox.drain(0.05):
            rec.write(msg)

    def _estimator_loop(self) -> None:
        est = self.estimator
        for msg in self.inbox.drain(0.05):
            if self._est_abandoned.is_set():
                return
            try:
                outs = est.feed(msg)
            except Exception as exc:
                self.estimator_errors += 1
                if self.estimator_errors <= 3:
                    log.exception("estimator failed on %s at t=%d: %s", type(msg).__name__, msg.t_ns, exc)
                continue
            for odo in outs or ():
                self._publish_odometry(odo)
        try:
            for odo in est.finish():
                self._publish_odometry(odo)
        except Exception as exc:  # the session's end must still write its files
            log.error("estimator finish failed: %s", exc)

    def _publish_odometry(self, odo: pt.Odometry) -> None:
        self.last_odometry = odo
        self.poses += 1
        p = np.asarray(odo.p_WB, dtype=float)
        if self._last_p is not None:
            self._est_chainage_m += float(np.linalg.norm(p - self._last_p))
        self._last_p = p
        if self.tum is not None:
            with self._tum_lock:
                if self._est_abandoned.is_set():
                    return
                self.tum.write(odo.t_ns, odo.p_WB, odo.quat_wxyz)
        if self.recorder is not None:
            self.rec_inbox.put("odometry", odo)

    def _dropped(self, name: str) -> int:
        """Messages of ``name`` lost anywhere: ordered queue, estimator inbox, recorder inbox."""
        return self.queue.dropped.get(name, 0) + self.inbox.dropped.get(name, 0) + self.rec_inbox.dropped.get(name, 0)

    def status(self) -> dict:
        now = self.clock()
        sensors = {}
        for s in self.sources:
            d = self.health[s.name].as_dict(now)
            d["dropped"] = self._dropped(s.name)
            d["dropped_recorder"] = self.rec_inbox.dropped.get(s.name, 0)
            d["late"] = self.queue.late.get(s.name, 0)
            if s.health is not None:
                try:
                    d["driver"] = s.health()
                except Exception as exc:  # a driver's counters must not stop the status stream
                    log.debug("health of %s: %s", s.name, exc)
            if d["count"] == 0 and isinstance(d.get("driver"), dict) and d["driver"].get("count", 0) > 0:
                d["healthy"] = True  # an auxiliary source (trigger feed) that yields into its driver's buffer
            sensors[s.name] = d
        out: dict[str, Any] = {
            "t_ns": now,
            "mode": self.mode,
            "uptime_s": round((time.monotonic() - self._t_start) if self._t_start else 0.0, 3),
            "position_m": None,
            "velocity_m_s": None,
            "attitude_deg": None,
            "chainage_m": None if self.chainage_m is None else round(self.chainage_m, 4),
            "chainage_source": "encoder" if self.chainage_m is not None else None,
            "poses": self.poses,
            # messages waiting for the estimator / the recorder: growing means the computer falls behind
            "backlog": {"estimator": self.inbox.backlog() if self.estimator is not None else 0,
                        "recorder": self.rec_inbox.backlog() if self.recorder is not None else 0},
            "sensors": sensors,
        }
        odo = self.last_odometry
        if odo is not None:
            r, p, y = quat_wxyz_to_rpy_deg(odo.quat_wxyz)
            out["position_m"] = [round(float(v), 4) for v in odo.p_WB]
            out["velocity_m_s"] = [round(float(v), 4) for v in odo.v_W]
            out["attitude_deg"] = {"roll": round(r, 3), "pitch": round(p, 3), "yaw": round(y, 3)}
            out["pose_t_ns"] = odo.t_ns
            if self.chainage_m is None:
                out["chainage_m"] = round(self._est_chainage_m, 4)
                out["chainage_source"] = "estimate"
        if self.recorder is not None:
            out["recorder"] = self.recorder.health()
        return _finite(out)

    def _status_loop(self) -> None:
        while not self._stop.wait(self.status_period_s):
            try:
                st = self.status()
            except Exception as exc:  # the operator display must not stop for one bad reading
                self.status_errors += 1
                if self.status_errors <= 3:
                    log.exception("status failed: %s", exc)
                continue
            self.status_history.append(st)
            if self.status_pub is not None:
                self.status_pub.send(st)

    # -- control -------------------------------------------------------------------------
    def stop(self) -> None:
        self._stop.set()

    def run(self, duration_s: float | None = None, stop: threading.Event | None = None) -> LiveSummary:
        """Run until ``duration_s`` (host-clock seconds), ``stop`` is set, or every source ended."""
        self._t_start = time.monotonic()
        t0 = self.clock()
        for s in self.sources:
            if s.start is not None:
                s.start()
        # joined in this order at the end: dispatcher, estimator, then (its inbox closed) recorder
        workers = [threading.Thread(target=self._dispatch_loop, name="live-dispatch", daemon=True)]
        if self.estimator is not None:
            workers.append(threading.Thread(target=self._estimator_loop, name="live-estimator", daemon=True))
        rec_thread = threading.Thread(target=self._record_loop, name="live-record", daemon=True)
        if self.recorder is not None:
            workers.append(rec_thread)
        status_t = threading.Thread(target=self._status_loop, name="live-status", daemon=True)
        src_threads = [
            threading.Thread(target=self._source_loop, args=(s,), name=f"src-{s.name}", daemon=True)
            for s in self.sources
        ]
        for t in workers + src_threads + [status_t]:
            t.start()
        try:
            while not self._stop.is_set():
                if stop is not None and stop.is_set():
                    break
                if duration_s is not None and self.clock() - t0 >= duration_s * 1e9:
                    break
                with self._lock:
                    if self.sources and self._sources_done == len(self.sources):
                        break
                time.sleep(0.02)
        finally:
            self._stop.set()
            for s in self.sources:
                try:
                    s.source.close()
                except Exception as exc:
                    log.debug("closing %s: %s", s.name, exc)
            for t in src_threads:
                t.join(timeout=3.0)
            self.queue.close()
            for t in workers:
                if t is rec_thread:
                    self.rec_inbox.close()
                t.join(timeout=30.0)
                if t.is_alive() and t.name == "live-estimator":
                    self.estimator_backlog_at_stop = self.inbox.backlog()
                    log.warning("estimator still %d messages behind 30 s after the stop: abandoned (they are in the "
                                "recording; `pipeodo run` on it gives the whole trajectory)",
                                self.estimator_backlog_at_stop)
                    with self._tum_lock:
                        self._est_abandoned.set()
            status_t.join(timeout=2.0)
            final = self.status()
            if self.status_pub is not None:
                self.status_pub.send(final)
                self.status_pub.close()
            if self.tum is not None:
                self.tum.close()
        return LiveSummary(
            duration_s=(self.clock() - t0) / 1e9,
            received=dict(self.queue.received),
            recorded=self.recorder.counts if self.recorder is not None else {},
            dropped={k: self._dropped(k) for k in self.queue.caps},
            late=dict(self.queue.late),
            sensors=final["sensors"],
            drivers={},
            poses=self.poses,
            status_datagrams=self.status_pub.sent if self.status_pub is not None else 0,
            log_path=str(self.recorder.path) if self.recorder is not None and self.recorder.path is not None else None,
            trajectory_path=str(self.tum.path) if self.tum is not None else None,
        )
