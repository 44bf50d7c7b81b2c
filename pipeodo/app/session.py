"""One estimation session: messages (:mod:`pipeodo.core.types`) in, estimates out.

The same object serves the replay (:func:`pipeodo.app.pipeline.run_log`), the live runner
(:mod:`pipeodo.app.live`) and, once it is switched over, the field check::

    plan = SessionPlan.for_topics(robot, sensors, topics)      # what to fuse, which front-ends, which types
    session = EstimationSession(robot, plan, rates=FrontendRates(), on_final_rows=outputs.add)
    for m in messages:                                          # time-ordered
        session.feed(m)
    session.finish()

What a message goes through:

* CAN frames: :class:`drivers.can.bank.DecoderBank` (the arbitration-id table) -> encoder readings
  -> :class:`drivers.can.bank.EncoderOdometer` (distance) and the estimator;
* camera frames, LiDAR scans, camera info: :class:`pipeodo.app.frontends.FrontEnds` (decimated by
  the compute-aware :class:`~pipeodo.app.frontends.FrontendRates`) once the filter is initialised
  -> measurements -> the estimator;
* everything else (IMU, wheel twist): the estimator.

Every ``forget_every_s`` of log time the estimator's rows older than ``keep_history_s`` (and its
rewind horizon) go to ``on_final_rows(t_ns, p_WB, quat_wxyz, odometry)`` and out of memory.

Observers (:class:`SessionObserver`) see what the check needs without a loop of their own: each
IMU sample, each encoder reading with the odometer's distance, and each front-end output (laser
rings from profile frames among them).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from pipeodo.core.config import RobotDescription
from pipeodo.core.errors import ConfigError
from pipeodo.core.types import (
    CameraIntrinsics,
    CanFrame,
    EncoderReading,
    ImageFrame,
    ImuSample,
    PointCloud,
    TwistMeasurement,
)

log = logging.getLogger(__name__)

SENSORS = ("imu", "can", "wheel_odometry", "camera", "lidar")
CONSTRAINTS = ("zupt", "nonholonomic", "straight_pipe", "gravity")
# models a sensor brings (each can be dropped with a minus, e.g. imu,can,lidar,-icp)
PERCEPTION = {"camera": ("visual_velocity",), "lidar": ("cylinder_axis", "icp")}
PERCEPTION_MODELS = ("visual_velocity", "cylinder_axis", "icp")
FRONTEND_TYPES = (ImageFrame, PointCloud, CameraIntrinsics)

FORGET_EVERY_S = 10.0  # the session hands final rows on this often (log time) ...
KEEP_HISTORY_S = 30.0  # ... keeping this much history for the front-ends' motion queries and rewinds


def parse_sensors(text: str | None) -> set[str]:
    """'imu,can' -> fusion sensor names. The crawler constraints (ZUPT, non-holonomic) stay on
    unless named with a minus (``imu,can,-zupt``)."""
    if text is None:
        chosen = set(SENSORS)
        minus: set[str] = set()
    else:
        items = [s.strip() for s in text.split(",") if s.strip()]
        minus = {s[1:] for s in items if s.startswith("-")}
        chosen = {s for s in items if not s.startswith("-")}
        bad = sorted((chosen | minus) - set(SENSORS) - set(CONSTRAINTS) - {"encoder", *PERCEPTION_MODELS})
        if bad:
            raise ConfigError(f"--sensors: unknown sensor(s) {', '.join(map(repr, bad))}; "
                              f"valid: {','.join(SENSORS + CONSTRAINTS)} (prefix '-' to drop a constraint)")
        if "imu" not in chosen:
            raise ConfigError("--sensors: the filter propagates with the IMU; 'imu' must be in the list")
    out = {"imu"} if "imu" in chosen else set()
    if "can" in chosen or "encoder" in chosen:
        out.add("encoder")
    if "wheel_odometry" in chosen:
        out.add("wheel_odometry")
    for sensor, models in PERCEPTION.items():
        if sensor in chosen:
            out |= set(models)
    out |= {m for m in PERCEPTION_MODELS if m in chosen}
    out |= set(CONSTRAINTS)
    return out - minus


@dataclass(frozen=True)
class SessionPlan:
    """What a session fuses: the estimator's sensor names, the front-ends to run and the message
    types it takes (:attr:`types`; anything else is not fed)."""

    sensors: frozenset[str]
    frontends: tuple[str, ...] = ()
    wheel_twist: bool = False

    @classmethod
    def for_topics(cls, robot: RobotDescription, sensors: str | Iterable[str] | None,
                   topics: Iterable[str]) -> SessionPlan:
        """The plan for a source with these topics (a log's, or the topics a live rig records):
        perception models whose topics are missing are dropped; ``sensors`` as ``--sensors``
        (None: every sensor there is) or a set of fusion sensor names."""
        topics = set(topics)
        chosen = parse_sensors(sensors) if (sensors is None or isinstance(sensors, str)) else set(sensors)
        if robot.topics.camera_visual not in topics:
            chosen.discard("visual_velocity")
        if robot.topics.lidar not in topics:
            chosen -= {"cylinder_axis", "icp"}
        want_ring = robot.topics.camera_profile in topics and (
            sensors is None or "camera" in str(sensors) or "visual_velocity" in chosen)
        fe = [n for n in PERCEPTION_MODELS if n in chosen] + (["ring"] if want_ring else [])
        twist = "wheel_odometry" in chosen and robot.topics.wheel_odometry in topics
        if robot.topics.wheel_odometry not in topics:
            chosen.discard("wheel_odometry")  # no twist to fuse: no wheel-scale state, not listed as fused
        return cls(frozenset(chosen), tuple(fe), twist)

    @property
    def types(self) -> tuple[type, ...]:
        out: list[type] = [ImuSample]
        if "encoder" in self.sensors or "zupt" in self.sensors:
            out.append(CanFrame)
        if self.wheel_twist:
            out.append(TwistMeasurement)
        if self.frontends:
            out.append(CameraIntrinsics)
            if {"visual_velocity", "ring"} & set(self.frontends):
                out.append(ImageFrame)
            if {"cylinder_axis", "icp"} & set(self.frontends):
                out.append(PointCloud)
        return tuple(out)


class SessionObserver(Protocol):
    """What a session shows of its inputs (the field check's needs); every method may do nothing."""

    def on_imu(self, sample: ImuSample) -> None: ...

    def on_reading(self, reading: EncoderReading, distance_m: float | None) -> None: ...

    def on_frontend_output(self, output: object) -> None: ...


RowSink = Callable[..., None]  # (t_ns, p_WB, quat_wxyz, odometry dict) as Estimator.forget_history's on_drop


@dataclass
class SessionCounts:
    can_frames: int = 0  # CAN frames fed (every id)
    readings: int = 0  # encoder readings decoded from them


class EstimationSession:
    """Decoder bank, odometer, front-ends and estimator behind one :meth:`feed` (module docstring).

    ``rates``: :class:`~pipeodo.app.frontends.FrontendRates` or its text form; ``estimator_options``:
    keywords of :class:`fusion.estimator.Estimator`; ``on_final_rows``: where forgotten rows go
    (None: dropped, e.g. live, whose recording holds them); ``start_ns``: the source's start (the
    first forgetting is due ``forget_every_s`` after it; None: after the first message)."""

    def __init__(self, robot: RobotDescription, plan: SessionPlan, *, rates=None, image_filter=None,
                 estimator_options: dict | None = None, on_final_rows: RowSink | None = None,
                 forget_every_s: float | None = None, keep_history_s: float = KEEP_HISTORY_S,
                 observers: Sequence[SessionObserver] = (), start_ns: int | None = None) -> None:
        from drivers.can.bank import DecoderBank, EncoderOdometer
        from fusion.estimator import Estimator

        self.robot, self.plan = robot, plan
        self.bank = DecoderBank(robot.encoders)
        self.odometer = EncoderOdometer(robot.encoders)
        opts = dict(estimator_options or {})
        if opts.get("refine_window"):
            # keyframe window refinement on a small budget (>= 10x real time overall); off by
            # default: the window lacks the straight-pipe and ZUPT constraints, so replacing the
            # filter's state with its refinement loses them (docs/perception.md)
            opts.setdefault("refine_budget_fraction", 0.02)
        self.estimator = Estimator(robot, sensors=set(plan.sensors), **opts)
        self.frontends = None
        if plan.frontends:
            from pipeodo.app.frontend_rates import FrontendRates
            from pipeodo.app.frontends import FrontEnds

            fr = rates if isinstance(rates, FrontendRates) else FrontendRates.parse(rates)
            est = self.estimator
            self.frontends = FrontEnds(robot, rates=fr, enabled=list(plan.frontends),
                                       motion=lambda t0, t1: est.relative_motion(t0, t1)[0], image_filter=image_filter)
        self.types = plan.types
        self.on_final_rows = on_final_rows
        self.forget_every_ns = int((FORGET_EVERY_S if forget_every_s is None else forget_every_s) * 1e9)
        self.keep_history_s = keep_history_s
        self.observers = tuple(observers)
        self.counts = SessionCounts()
        # the first forgetting is due forget_every_s after the source's start (a log's first stamp)
        self._next_forget: int | None = None if start_ns is None else start_ns + self.forget_every_ns

    def accepts(self, msg) -> bool:
        """Whether :meth:`feed` uses messages of this type (a live runner sends nothing else)."""
        return type(msg) in self.types

    def feed(self, m) -> None:
        """One message, in time order."""
        est = self.estimator
        if self._next_forget is None:
            self._next_forget = m.t_ns + self.forget_every_ns
        if m.t_ns >= self._next_forget and est.initialised:
            # rows older than the rewind horizon are final: handed on, out of memory (flat over any run length)
            est.forget_history(self.keep_history_s, on_drop=self.on_final_rows)
            self._next_forget = m.t_ns + self.forget_every_ns
        kind = type(m)
        if kind is CanFrame:
            self._can(m)
        elif kind in FRONTEND_TYPES:
            if self.frontends is not None and est.initialised:
                for o in self.frontends.process(m):
                    for ob in self.observers:
                        ob.on_frontend_output(o)
                    est.feed(o)
        else:
            if kind is ImuSample:
                for ob in self.observers:
                    ob.on_imu(m)
            est.feed(m)

    def _can(self, frame: CanFrame) -> None:
        self.counts.can_frames += 1
        for r in self.bank.decode(frame):
            self.counts.readings += 1
            d = self.odometer.push(r)
            for ob in self.observers:
                ob.on_reading(r, d)
            self.estimator.feed(r)

    def finish(self) -> None:
        """Process what the estimator still holds back (its lag queue)."""
        self.estimator.flush()

    def summary(self, duration_s: float) -> dict:
        """The estimator's statistics, the CAN decoders' and the front-ends' (summary.json fields)."""
        stats = self.estimator.stats()
        fe = self.frontends
        return {
            "sensors": sorted(self.plan.sensors),
            "counts": {**stats["received"], "can_frames": self.counts.can_frames},
            "fused": stats["fused"],
            "rejected": stats["rejected"],
            "rejected_total": stats["rejected_total"],
            "nis": stats["nis"],
            "intervals": stats["intervals"],
            "events": stats["events"],
            "rewinds": stats["rewinds"],
            "covariance_repairs": stats["covariance_repairs"],
            "can_decoders": self.bank.stats(),
            "state": stats.get("state"),
            "refinement": stats.get("refinement"),
            "frontends": fe.summary(duration_s) if fe is not None else None,
        }


class StreamedOutputs:
    """trajectory.tum, the odometry bag and the path length, written as rows become final.

    Rows come in time order in chunks (:meth:`fusion.estimator.Estimator.forget_history`'s
    ``on_drop``, then the rest at the end); repeated stamps are dropped as before, the odometry is
    decimated to ``rate_hz``; a table of the distance travelled at 10 Hz is kept for the ring report.
    """

    def __init__(self, out: Path, robot, write_bag: bool, rate_hz: float):
        self.out, self.robot, self.write_bag = out, robot, write_bag
        self.min_dt = int(1e9 / rate_hz * 0.9)
        from pipeodo.core.trajectory import TUM_HEADER

        self.tum = open(out / "trajectory.tum", "w", encoding="utf-8")  # noqa: SIM115 - closed by close()
        self.tum.write(TUM_HEADER)
        self.writer = None
        self.last_t: int | None = None
        self.last_p: np.ndarray | None = None
        self.last_odo: int | None = None
        self.length_m = 0.0
        self.n_poses = 0
        self._dist_t: list[int] = []
        self._dist_d: list[float] = []

    def add(self, t_ns, p, q, odo: dict) -> None:
        from pipeodo.core.trajectory import write_tum_rows

        t_ns = np.asarray(t_ns, np.int64)
        if t_ns.size:
            prev = self.last_t if self.last_t is not None else int(t_ns[0]) - 1
            keep = np.diff(np.r_[prev, t_ns]) > 0
            t_ns, p, q = t_ns[keep], p[keep], q[keep]
        if t_ns.size:
            write_tum_rows(self.tum, t_ns * 1e-9, p, q)
            if self.last_p is None:  # the first pose starts the path
                steps = np.r_[0.0, np.linalg.norm(np.diff(p, axis=0), axis=1)]
            else:  # continue from the last pose of the previous chunk
                steps = np.linalg.norm(np.diff(np.vstack([self.last_p, p]), axis=0), axis=1)
            d = self.length_m + np.cumsum(steps)
            for i in range(0, t_ns.size, 20):  # 10 Hz at the 200-Hz IMU rate
                self._dist_t.append(int(t_ns[i]))
                self._dist_d.append(float(d[i]))
            self.length_m = float(d[-1])
            self.n_poses += int(t_ns.size)
            self.last_t, self.last_p = int(t_ns[-1]), p[-1].copy()
        if self.write_bag and odo["t_ns"].size:
            self._odometry(odo)

    def _odometry(self, odo: dict) -> None:
        import shutil

        from pipeodo.core.types import Odometry
        from pipeodo.services.io import LogWriter

        if self.writer is None:
            path = self.out / "odometry"
            if path.exists():
                shutil.rmtree(path)
            self.writer = LogWriter(path, self.robot).__enter__()
        t = odo["t_ns"]
        for i in range(t.size):
            if self.last_odo is not None and t[i] - self.last_odo < self.min_dt:
                continue
            self.last_odo = int(t[i])
            self.writer.write(Odometry(t_ns=int(t[i]), quat_wxyz=odo["quat_wxyz"][i], p_WB=odo["p_WB"][i],
                                       covariance=odo["cov6"][i], v_W=odo["v_W"][i], v_covariance=odo["v_cov"][i]))

    def distance_table(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self._dist_t, np.int64), np.asarray(self._dist_d)

    def close(self) -> Path | None:
        """Close the files; the odometry bag's path (None when none was written)."""
        self.tum.close()
        if self.writer is None:
            return None
        self.writer.__exit__(None, None, None)
        self.writer = None
        return self.out / "odometry"
