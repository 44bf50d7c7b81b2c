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

A *source* is any iterable of :mod:`pipeodo.core.types` measurements with ``close()``; optional
``start()`` and ``health() -> dict``. A *sink* is anything with ``write(msg)``.
"""

from __future__ import annotations

import heapq
import itertools
import json
import logging
import math
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeodo.core import types as pt
from pipeodo.core.config import RobotDescription

log = logging.getLogger(__name__)

DROPPABLE_TYPES = (pt.ImageFrame, pt.PointCloud)


@dataclass
class SourceSpec:
    """A source and how the runner treats it.

    droppable: may lose messages when the consumers fall behind (camera, LiDAR).
    cap: maximum waiting messages of a droppable source per queue.
    rate_hz: expected rate for the health report (None: not checked).
    """

    name: str
    source: Any
    droppable: bool = False
    cap: int = 8
    rate_hz: float | None = None


# ---------------------------------------------------------------------------------- queues
class TimeOrderedQueue:
    """Merge the sources into one time-ordered stream.

    A message is released once the host clock has passed its stamp by ``max_lag_ns``
    (every source has delivered what it measured before then). A message stamped before
    the last released one arrives too late: it is still released (never lost) and counted
    in ``late``; droppable sources' late messages are dropped instead.
    """

    def __init__(self, max_lag_ns: int, clock: Callable[[], int], caps: dict[str, int | None]) -> None:
        self.max_lag_ns = int(max_lag_ns)
        self.clock = clock
        self.caps = dict(caps)
        self._heap: list = []
        self._seq = itertools.count()
        self._cond = threading.Condition()
        self.pending = {k: 0 for k in caps}
        self.dropped = {k: 0 for k in caps}
        self.late = {k: 0 for k in caps}
        self.received = {k: 0 for k in caps}
        self.last_released_ns = -(2**62)
        self.closed = False

    def put(self, name: str, msg) -> bool:
        with self._cond:
            self.received[name] = self.received.get(name, 0) + 1
            cap = self.caps.get(name)
            if msg.t_ns < self.last_released_ns:
                self.late[name] = self.late.get(name, 0) + 1
                if cap is not None:
                    self.dropped[name] = self.dropped.get(name, 0) + 1
                    return False
            if cap is not None and self.pending.get(name, 0) >= cap:
                self.dropped[name] = self.dropped.get(name, 0) + 1
                return False
            heapq.heappush(self._heap, (msg.t_ns, next(self._seq), name, msg))
            self.pending[name] = self.pending.get(name, 0) + 1
            self._cond.notify()
            return True

    def __len__(self) -> int:
        return len(self._heap)

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify_all()

    def pop_ready(self, timeout_s: float = 0.05) -> list[tuple[str, Any]]:
        """Messages whose release time has come (everything once closed), in time order."""
        with self._cond:
            deadline = time.monotonic() + timeout_s
            while True:
                watermark = (2**63 - 1) if self.closed else self.clock() - self.max_lag_ns
                if self._heap and self._heap[0][0] <= watermark:
                    break
                left = deadline - time.monotonic()
                if left <= 0 or (self.closed and not self._heap):
                    return []
                self._cond.wait(min(left, 0.01))
            out = []
            heap = self._heap
            while heap and heap[0][0] <= watermark:
                t, _, name, msg = heapq.heappop(heap)
                self.pending[name] -= 1
                out.append((name, msg))
                if t > self.last_released_ns:
                    self.last_released_ns = t
            return out


class Inbox:
    """FIFO into the estimator thread; droppable sources are capped (drop newest, counted)."""

    def __init__(self, caps: dict[str, int | None]) -> None:
        self.caps = dict(caps)
        self._q: deque = deque()
        self._cond = threading.Condition()
        self.pending = {k: 0 for k in caps}
        self.dropped = {k: 0 for k in caps}
        self.closed = False

    def put(self, name: str, msg) -> bool:
        with self._cond:
            cap = self.caps.get(name)
            if cap is not None and self.pending.get(name, 0) >= cap:
                self.dropped[name] = self.dropped.get(name, 0) + 1
                return False
            self._q.append((name, msg))
            self.pending[name] = self.pending.get(name, 0) + 1
            self._cond.notify()
            return True

    def backlog(self) -> int:
        """Messages waiting (the consumer's lag, in messages)."""
        with self._cond:
            return len(self._q)

    def get_all(self, timeout_s: float = 0.05) -> list[tuple[str, Any]]:
        with self._cond:
            if not self._q and not self.closed:
                self._cond.wait(timeout_s)
            out = list(self._q)
            self._q.clear()
            for name, _ in out:
                self.pending[name] -= 1
            return out

    def drain(self, timeout_s: float = 0.05):
        """The consumer thread's loop: yield every message in order, in batches of what is
        queued, until the inbox is closed and empty."""
        while True:
            batch = self.get_all(timeout_s)
            if not batch:
                if self.closed:
                    return
                continue
            for _, msg in batch:
                yield msg

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify_all()


# ---------------------------------------------------------------------------------- health
@dataclass
class SensorHealth:
    """What the runner sees of one source (the driver adds its own counters via ``health()``)."""

    rate_hz_expected: float | None = None
    count: int = 0
    last_t_ns: int | None = None
    first_t_ns: int | None = None
    gaps: int = 0
    reordered: int = 0
    non_finite: int = 0
    stuck_run: int = 0  # consecutive identical IMU readings
    stuck_events: int = 0
    _recent: deque = field(default_factory=lambda: deque(maxlen=256), repr=False)
    _last_val: tuple | None = field(default=None, repr=False)

    def observe(self, msg, t_host_ns: int) -> None:
        t = msg.t_ns
        if self.last_t_ns is not None:
            if t < self.last_t_ns:
                self.reordered += 1
            elif self.rate_hz_expected and (t - self.last_t_ns) > 3e9 / self.rate_hz_expected:
                self.gaps += 1
        if self.first_t_ns is None:
            self.first_t_ns = t
        self.last_t_ns = max(t, self.last_t_ns or t)
        self.count += 1
        self._recent.append(t_host_ns)
        if isinstance(msg, pt.ImuSample):
            g, a = msg.gyro_B, msg.accel_B
            if not (np.all(np.isfinite(g)) and np.all(np.isfinite(a))):
                self.non_finite += 1
            val = (*np.asarray(g).tolist(), *np.asarray(a).tolist())
            if val == self._last_val:
                self.stuck_run += 1
                if self.stuck_run == 50:
                    self.stuck_events += 1
            else:
                self.stuck_run = 0
            self._last_val = val

    def rate_hz(self, now_ns: int, window_s: float = 2.0) -> float:
        # a copy (one C call under the GIL): the dispatcher appends while the status thread reads
        r = tuple(self._recent)
        lo = now_ns - int(window_s * 1e9)
        n = sum(1 for t in r if t >= lo)
        if n == len(r) and len(r) >= 2:  # the deque is shorter than the window
            span = (r[-1] - r[0]) / 1e9
            return (len(r) - 1) / span if span > 0 else 0.0
        return n / window_s

    def as_dict(self, now_ns: int) -> dict:
        rate = self.rate_hz(now_ns)
        age_s = None if self.last_t_ns is None else (now_ns - self.last_t_ns) / 1e9
        ok = self.count > 0 and self.non_finite == 0 and self.stuck_run < 50
        if self.rate_hz_expected:
            ok = ok and rate > 0.5 * self.rate_hz_expected and (age_s is not None and age_s < 1.0 + 5.0 / self.rate_hz_expected)
        return {
            "healthy": bool(ok),
            "count": self.count,
            "rate_hz": round(rate, 2),
            "rate_hz_expected": self.rate_hz_expected,
            "age_s": None if age_s is None else round(age_s, 3),
            "span_s": None if self.first_t_ns is None else round((self.last_t_ns - self.first_t_ns) / 1e9, 3),
            "gaps": self.gaps,
            "reordered": self.reordered,
            "non_finite": self.non_finite,
            "stuck": self.stuck_run >= 50,
        }


# ---------------------------------------------------------------------------------- outputs
def quat_wxyz_to_rpy_deg(q: np.ndarray) -> tuple[float, float, float]:
    """Roll, pitch, yaw (ZYX Tait-Bryan, degrees) of R_WB: for the operator display only."""
    w, x, y, z = (float(v) for v in q)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return math.degrees(roll), math.degrees(pitch), math.degrees(yaw)


class TumWriter:
    """Append poses to a TUM file (``t tx ty tz qx qy qz qw``), flushed in small batches."""

    def __init__(self, path: str | Path, flush_every: int = 10) -> None:
        self.path = Path(path)
        self._f = open(self.path, "w", encoding="utf-8")  # noqa: SIM115
        self._n = 0
        self.flush_every = flush_every
        self.count = 0

    def write(self, t_ns: int, p_WB, quat_wxyz) -> None:
        w, x, y, z = (float(v) for v in quat_wxyz)
        px, py, pz = (float(v) for v in p_WB)
        self._f.write(f"{t_ns / 1e9:.9f} {px:.6f} {py:.6f} {pz:.6f} {x:.9f} {y:.9f} {z:.9f} {w:.9f}\n")
        self._n += 1
        self.count += 1
        if self._n >= self.flush_every:
            self._f.flush()
            self._n = 0

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()


class JsonlWriter:
    """One JSON object per line, appended; the file is created at the first record (a session
    that never needs it has none). Used for the estimator's intervals once they are retired
    from memory (:class:`fusion.health.Health` keeps a bounded number)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._f = None
        self.count = 0

    def __call__(self, record: dict) -> None:
        if self._f is None or self._f.closed:
            self._f = open(self.path, "a", encoding="utf-8")  # noqa: SIM115
        self._f.write(json.dumps(_finite(record), default=_json_default, allow_nan=False) + "\n")
        self.count += 1

    @property
    def opened(self) -> bool:
        return self._f is not None

    def close(self) -> None:
        if self._f is not None and not self._f.closed:
            self._f.close()


class StatusPublisher:
    """UDP/JSON datagrams for the operator display (one JSON object per datagram)."""

    def __init__(self, address: tuple[str, int]) -> None:
        self.address = address
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sent = 0
        self.errors = 0

    def send(self, status: dict) -> None:
        data = json.dumps(status, separators=(",", ":"), allow_nan=False, default=_json_default).encode()
        try:
            self._sock.sendto(data, self.address)
            self.sent += 1
        except OSError:
            self.errors += 1  # no listener / network down: the display is optional

    def close(self) -> None:
        self._sock.close()


def _json_default(o):
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o) if math.isfinite(o) else None
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (set, tuple)):
        return list(o)
    return str(o)


def _finite(d):
    """Replace NaN/inf (not valid JSON) by None, recursively."""
    if isinstance(d, dict):
        return {k: _finite(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_finite(v) for v in d]
    if isinstance(d, float) and not math.isfinite(d):
        return None
    return d


def parse_address(text: str) -> tuple[str, int]:
    from pipeodo.core.errors import ConfigError

    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not (0 < int(port) < 65536):
        raise ConfigError(f"--udp {text!r}: expected HOST:PORT, e.g. 127.0.0.1:9870")
    return host or "127.0.0.1", int(port)


# ---------------------------------------------------------------------------------- chainage
class EncoderChainage:
    """Distance along the pipe from the first wheel encoder's CAN frames (record mode, display)."""

    def __init__(self, robot: RobotDescription) -> None:
        self.decoder = None
        self.cfg = None
        self._unwrapper = None
        self._ticks0: int | None = None
        wheels = [e for e in robot.encoders if e.kind == "wheel"] or list(robot.encoders)
        if not wheels:
            return
        try:
            from drivers.can.decode import EncoderDecoder, TickUnwrapper

            self.cfg = wheels[0]
            self.decoder = EncoderDecoder(self.cfg)
            self._unwrapper = TickUnwrapper()
        except Exception as exc:  # a DBC that cannot be loaded: no display chainage
            log.warning("chainage from encoder %s unavailable: %s", wheels[0].name, exc)
            self.decoder = None

    def update(self, frame: pt.CanFrame) -> float | None:
        if self.decoder is None:
            return None
        r = self.decoder.decode(frame)
        if r is None:
            return None
        ticks = self._unwrapper.push(r)
        if self._ticks0 is None:
            self._ticks0 = ticks
        return (ticks - self._ticks0) * self.cfg.direction * self.cfg.metres_per_tick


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

    estimator: an object with ``feed(msg) -> iterable of pipeodo.core.types.Odometry`` (see
        :func:`make_estimator`), or None (``pipeodo record``).
    recorder: a :class:`pipeodo.app.recorder.Recorder` (or any sink with ``write``), or None.
    """

    def __init__(
        self,
        robot: RobotDescription,
        sources: list[SourceSpec],
        *,
        clock: Callable[[], int] = time.time_ns,
        recorder=None,
        estimator=None,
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
        self.inbox = Inbox(caps)
        # the recorder has its own inbox and thread: an fsync on a slow SD card must not hold
        # up the estimator (IMU never dropped; a camera backlog beyond 4x cap is dropped, counted)
        self.rec_inbox = Inbox({k: (None if v is None else 4 * v) for k, v in caps.items()})
        self.health = {s.name: SensorHealth(s.rate_hz) for s in sources}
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

    # -- threads -------------------------------------------------------------------------
    def _source_loop(self, spec: SourceSpec) -> None:
        put = self.queue.put
        try:
            it = spec.source.frames(self._stop) if hasattr(spec.source, "frames") else iter(spec.source)
            for msg in it:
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
        est = self.estimator is not None
        # an estimator that names what it uses gets only that (ground truth at the IMU rate,
        # camera frames, triggers would only wait in its inbox to be thrown away)
        accepts = getattr(self.estimator, "accepts", None)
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
                if est and (accepts is None or accepts(msg)):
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
        fin = getattr(est, "finish", None)
        if fin is not None:
            try:
                for odo in fin() or ():
                    self._publish_odometry(odo)
            except Exception as exc:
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
            h = getattr(s.source, "health", None)
            if callable(h):
                try:
                    d["driver"] = h()
                except Exception:  # a driver's counters must not stop the status stream
                    pass
            elif h is not None:
                d["driver"] = h.as_dict() if hasattr(h, "as_dict") else str(h)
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
        if self.recorder is not None and hasattr(self.recorder, "health"):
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

    @property
    def stopped(self) -> bool:
        return self._stop.is_set()

    def run(self, duration_s: float | None = None, stop: threading.Event | None = None) -> LiveSummary:
        """Run until ``duration_s`` (host-clock seconds), ``stop`` is set, or every source ended."""
        self.source_errors: dict[str, str] = {}
        self._t_start = time.monotonic()
        t0 = self.clock()
        for s in self.sources:
            start = getattr(s.source, "start", None)
            if callable(start):
                start()
        # joined in this order at the end: dispatcher, estimator, then (its inbox closed) recorder
        workers = [threading.Thread(target=self._dispatch_loop, name="live-dispatch", daemon=True)]
        if self.estimator is not None:
            workers.append(threading.Thread(target=self._estimator_loop, name="live-estimator", daemon=True))
        rec_thread = threading.Thread(target=self._record_loop, name="live-record", daemon=True)
        if self.recorder is not None:
            workers.append(rec_thread)
        status_t = threading.Thread(target=self._status_loop, name="live-status", daemon=True)
        src_threads = [
            threading.Thread(target=self._source_loop, args=(s,), name=f"src-{s.name}", daemon=True) for s in self.sources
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
                                "recording; `pipeodo run` on it gives the whole trajectory)", self.estimator_backlog_at_stop)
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
            recorded=self.recorder.counts if self.recorder is not None and hasattr(self.recorder, "counts") else {},
            dropped={k: self._dropped(k) for k in self.queue.caps},
            late=dict(self.queue.late),
            sensors=final["sensors"],
            drivers={},
            poses=self.poses,
            status_datagrams=self.status_pub.sent if self.status_pub is not None else 0,
            log_path=str(self.recorder.path) if self.recorder is not None and hasattr(self.recorder, "path") else None,
            trajectory_path=str(self.tum.path) if self.tum is not None else None,
        )


# ---------------------------------------------------------------------------------- estimator
class OnlineEstimator:
    """The estimator of ``pipeodo run`` fed live: the same CAN decoders and the same
    :class:`fusion.estimator.Estimator` as :func:`pipeodo.app.pipeline.run_log` with
    ``--sensors imu,can`` (IMU, CAN encoders and the crawler constraints), so a recording
    replays to the same trajectory with those sensors. The perception front-ends are not run
    live yet: naming their models here would only switch the straight-pipe constraint over to
    a cylinder model that never receives a measurement.

    ``feed(msg)`` returns the new :class:`pipeodo.core.types.Odometry` rows (the filter writes one
    at every fused encoder/constraint time); rows revised by a rewind of the filter are not
    re-emitted (the stream stays time-ordered).
    """

    def __init__(self, robot: RobotDescription, sensors: str = "imu,can") -> None:
        from drivers.can.decode import EncoderDecoder
        from fusion.estimator import Estimator

        from pipeodo.app.pipeline import parse_sensors

        self.est = Estimator(robot, sensors=parse_sensors(sensors))
        if hasattr(self.est.health, "max_intervals"):
            from fusion.health import MAX_INTERVALS

            # bounded for a run of hours; the older intervals go to run_session's intervals.jsonl
            self.est.health.max_intervals = MAX_INTERVALS
        self.decoders = [EncoderDecoder(e) for e in robot.encoders]
        self._by_id: dict[tuple[int, bool], list] = {}
        for d in self.decoders:
            if hasattr(d, "arbitration_id"):
                self._by_id.setdefault((d.arbitration_id, d.is_extended), []).append(d)
        self._k = 0
        self._last_ns = -(2**62)
        self.keep_history_s = 30.0  # estimator rows kept for pose queries (the rest is in the recording)

    @staticmethod
    def accepts(msg) -> bool:
        """What :meth:`feed` uses (the runner sends it nothing else)."""
        return type(msg) is pt.ImuSample or type(msg) is pt.CanFrame

    def feed(self, msg) -> list[pt.Odometry]:
        est = self.est
        if type(msg) is pt.ImuSample:
            est.feed(msg)
        elif type(msg) is pt.CanFrame:
            for d in self._by_id.get((msg.arbitration_id, bool(msg.is_extended)), ()):
                r = d.decode(msg)
                if r is not None:
                    est.feed(r)
        else:
            return []
        return self._new_rows()

    def finish(self) -> list[pt.Odometry]:
        self.est.flush()
        return self._new_rows()

    def _new_rows(self) -> list[pt.Odometry]:
        est = self.est
        n = est.odo_base + est.n_odo  # absolute row numbers (the estimator forgets old rows)
        if n < self._k:  # the filter rewound: continue from where it is now
            self._k = n
        if n == self._k:
            return []
        rows = est.odo[self._k - est.odo_base : est.n_odo].copy()
        self._k = n
        est.forget_history(self.keep_history_s)  # flat memory over a long run
        out = []
        t0 = est.t0_ns or 0
        for r in rows:
            t_ns = t0 + int(round(r[0] * 1e9))
            if t_ns <= self._last_ns:
                continue
            self._last_ns = t_ns
            out.append(pt.Odometry(t_ns, r[4:8].copy(), r[1:4].copy(), r[8:44].reshape(6, 6).copy(),
                                   r[44:47].copy(), r[47:56].reshape(3, 3).copy()))
        return out

    def trajectory_arrays(self):
        return self.est.trajectory_arrays()


def make_estimator(robot: RobotDescription):
    """The online estimator (:class:`OnlineEstimator`: IMU + CAN encoders, as ``pipeodo run
    --sensors imu,can``), or None when the estimator cannot be imported (record only)."""
    try:
        return OnlineEstimator(robot)
    except ImportError as exc:
        log.warning("estimator not available (%s): recording only", exc)
        return None


def run_session(
    robot: RobotDescription,
    sources: list[SourceSpec] | Callable[[], list[SourceSpec]],
    outdir: str | Path,
    *,
    clock: Callable[[], int] = time.time_ns,
    estimate: bool = True,
    duration_s: float | None = None,
    status_address: tuple[str, int] | None = None,
    texts: Iterable[tuple[str, str]] = (),
    stop: threading.Event | None = None,
    flush_interval_s: float = 0.5,
    on_start: Callable[[LiveRunner], None] | None = None,
) -> LiveSummary:
    """Record (and estimate) one session into ``outdir``: ``log/`` (run log), ``trajectory.tum``,
    ``summary.json``, and ``intervals.jsonl`` when the estimator produced more health intervals
    than it keeps in memory (:data:`fusion.health.MAX_INTERVALS`): then that file lists every
    interval of the session, one JSON object per line, and the summary says so."""
    from pipeodo.core.errors import ConfigError
    from pipeodo.app.recorder import Recorder

    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    log_path = out / "log"
    if log_path.exists():
        raise ConfigError(f"{log_path}: exists already; choose a new -o OUTDIR")
    estimator = make_estimator(robot) if estimate else None
    health = getattr(getattr(estimator, "est", None), "health", None)
    iv_sink = None
    if health is not None and hasattr(health, "interval_sink"):
        # intervals beyond the in-memory bound go to disk (and the summary says where)
        iv_sink = JsonlWriter(out / "intervals.jsonl")
        health.interval_sink = iv_sink
        health.intervals_file = str(iv_sink.path)
    t0 = clock()
    recorder = Recorder(log_path, robot, flush_interval_s=flush_interval_s, t0_ns=t0)
    for topic, text in texts:
        recorder.write_text(topic, t0, text)
    recorder.flush()
    if callable(sources):  # built (and the device models started) only now that the log is open
        sources = sources()
    runner = LiveRunner(
        robot,
        sources,
        clock=clock,
        recorder=recorder,
        estimator=estimator,
        tum_path=(out / "trajectory.tum") if estimator is not None else None,
        status_address=status_address,
        mode="live" if estimate else "record",
    )
    if on_start is not None:
        on_start(runner)
    try:
        summary = runner.run(duration_s=duration_s, stop=stop)
    finally:
        recorder.close()
    summary.recorded = recorder.counts
    summary.drivers = {s.name: runner.status()["sensors"][s.name].get("driver") for s in sources}
    summary.drivers["estimator_errors"] = runner.estimator_errors
    summary.drivers["estimator_backlog_at_stop"] = runner.estimator_backlog_at_stop
    inner = getattr(estimator, "est", None)
    if inner is not None and hasattr(inner, "stats"):
        try:
            st = inner.stats()
            summary.drivers["estimator"] = {k: st.get(k) for k in ("received", "fused", "rejected", "rewinds", "nis", "intervals")}
            if iv_sink is not None and iv_sink.opened:
                # the file then gets the intervals still in memory: it holds every one, in order
                for iv in st.get("intervals") or ():
                    iv_sink(iv)
                ret = dict(st["intervals_retired"])
                ret["note"] += f"; {iv_sink.path.name} lists all {iv_sink.count} intervals of the session"
                summary.drivers["estimator"]["intervals_retired"] = ret
        except Exception as exc:  # stats are diagnostics only
            log.debug("estimator stats: %s", exc)
        finally:
            if iv_sink is not None:
                iv_sink.close()
    summary.drivers["source_errors"] = getattr(runner, "source_errors", {})
    (out / "summary.json").write_text(
        json.dumps(summary.as_dict(), indent=2, default=_json_default, allow_nan=False) + "\n", encoding="utf-8"
    )
    return summary


# ---------------------------------------------------------------------------------- hardware
@dataclass
class HardwarePorts:
    """Where the crawler's devices are attached (command-line options of ``pipeodo live``).

    A value of ``"none"`` (or None) leaves that device out.
    """

    i2c_bus: int | None = 1
    imu_address: int | None = None  # None: the driver's default for robot.imu.model
    can_channel: str | None = "can0"
    can_interface: str = "socketcan"
    trigger_port: str | None = "/dev/ttyACM0"
    gps_port: str | None = "/dev/ttyUSB0"
    camera: str | None = "0"
    lidar: bool = False


def build_hardware_sources(robot: RobotDescription, ports: HardwarePorts, clock: Callable[[], int] = time.time_ns):
    """Open the real devices; returns (sources, closeables). Each missing device is a DeviceError
    naming it, raised before anything starts."""
    from pipeodo.core.errors import DeviceError

    sources: list[SourceSpec] = []
    if ports.i2c_bus is not None:
        sources.append(SourceSpec("imu", _open_imu(robot, ports, clock), rate_hz=robot.imu.rate_hz))
    if ports.can_channel:
        from drivers.can.source import CanSource

        from pipeodo.app.live_sim import _CanAdapter

        src = CanSource(ports.can_interface, ports.can_channel, timestamps="bus", now_ns=clock)
        sources.append(SourceSpec("can", _CanAdapter(src), rate_hz=sum(e.rate_hz for e in robot.encoders) or None))
    if ports.gps_port:
        from drivers.serial.gps_source import GpsSource

        sources.append(SourceSpec("gps", GpsSource(ports.gps_port, clock=clock,
                                                   horizontal_sigma_m=robot.gps.horizontal_sigma_m,
                                                   vertical_sigma_m=robot.gps.vertical_sigma_m)))
    if ports.camera:
        from drivers.camera.opencv_source import CameraSource, TriggerBuffer, open_capture

        from pipeodo.app.live_sim import TriggerFeed

        buf = None
        if ports.trigger_port:
            from drivers.serial.trigger_source import TriggerSource

            buf = TriggerBuffer()
            trig = TriggerSource(ports.trigger_port, clock=clock, pair_rate_hz=robot.camera.rate_hz)
            sources.append(SourceSpec("trigger", TriggerFeed(trig, buf)))
        cap = open_capture(ports.camera, robot.camera.width, robot.camera.height, 2 * robot.camera.rate_hz)
        sources.append(SourceSpec("camera", CameraSource(cap, buf, clock=clock, jpeg_quality=robot.camera.jpeg_quality),
                                  droppable=True, cap=8, rate_hz=2 * robot.camera.rate_hz))
    if ports.lidar:
        from drivers.camera.realsense_source import RealSenseSource

        lid = robot.lidar
        sources.append(SourceSpec("lidar", RealSenseSource(rate_hz=30, range_min_m=lid.range_min_m,
                                                           range_max_m=lid.range_max_m, clock=clock),
                                  droppable=True, cap=2, rate_hz=None))
    if not sources:
        raise DeviceError("pipeodo live: no device selected (every port is 'none')")
    return sources


def _open_imu(robot: RobotDescription, ports: HardwarePorts, clock):
    """The I2C IMU (``robot.imu.model``) on ``/dev/i2c-<bus>`` through smbus2, polled by
    :class:`drivers.imu_source.ImuSource`; identity check and configuration happen here, so a
    wrong or absent device fails before the session starts."""
    from drivers.i2c.bus import open_i2c_bus
    from drivers.imu_source import ImuSource, make_imu_driver

    bus = open_i2c_bus(ports.i2c_bus)
    imu = robot.imu
    driver = make_imu_driver(imu.model, bus, address=ports.imu_address, rate_hz=imu.rate_hz,
                             gyro_range_rad_s=imu.gyro_range_rad_s, accel_range_m_s2=imu.accel_range_m_s2, now_ns=clock)
    src = ImuSource(driver)
    src.open()
    return ImuSourceAdapter(src)


class ImuSourceAdapter:
    """:class:`drivers.imu_source.ImuSource` as a runner source (frames(stop), close, health)."""

    name = "imu"

    def __init__(self, src) -> None:
        self.src = src
        self._stop = threading.Event()

    def frames(self, stop: threading.Event | None = None):
        try:
            yield from self.src.samples(stop=stop or self._stop)
        finally:
            self.src.close()

    def __iter__(self):
        return self.frames(self._stop)

    def close(self) -> None:
        self._stop.set()

    def health(self) -> dict:
        d = self.src.health.as_dict()
        d["count"] = d.get("samples", 0)
        return d
