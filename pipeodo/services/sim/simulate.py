"""Orchestration: scenario -> world -> true motion -> raw sensor data -> one run log.

``simulate(scenario, out)`` builds the pipe world and the crawler's true motion (at the IMU rate),
then walks through simulated time in chunks (``chunk_s``, default 1 s) so that memory stays bounded
on a 30-minute run: for each chunk it runs the sensor models (IMU, CAN encoders, GPS markers) and
the renderers (camera frame pairs, LiDAR scans), and writes every message of the chunk in time
order through :class:`pipeodo.services.io.LogWriter`.

What the log holds besides the sensor topics of DESIGN.md:

* ``/ground_truth/pose`` -- T_WB at every IMU sample (always, whatever ``sensors`` says);
* ``/sim/scenario`` -- the scenario TOML (the world, hence the true centreline and wall, is
  rebuilt from it);
* ``/ground_truth/imu`` -- JSON: the IMU's true constant imperfections (scale, misalignment matrix
  ``C`` with ``y = C x + b + n``, initial biases), once at the start;
* ``/ground_truth/imu_bias`` -- JSON, one message per chunk: ``{"t_ns": [...], "gyro_bias_B":
  [[x, y, z], ...], "accel_bias_B": [...]}``, the true additive biases sampled at 10 Hz;
* ``/ground_truth/gps`` -- JSON per GPS fix: the label and the true ENU (= world) position;
* ``/ground_truth/imu_faults`` -- JSON, once at the start when the IMU has freezes: which channels of
  which samples were frozen (:mod:`pipeodo.services.sim.imu_faults`).

The IMU: mounted at ``robot.imu.T_BI`` it measures in I at its own point (lever-arm terms from the
truth's analytic angular acceleration, :mod:`pipeodo.services.sim.imu_model`); its true biases are
written in B's axes (R_BI b_I). The truth is sampled at a multiple of the IMU rate of at least 200 Hz
(:func:`pipeodo.services.sim.motion.truth_oversampling`; 1 from 200 Hz up): a 30-Hz IMU point-samples
the 210-Hz truth, so vibration above its Nyquist frequency aliases as in a real MEMS part without an
anti-alias filter. ``/ground_truth/pose`` stays at the IMU's samples.

Time: the log starts at ``t0_ns`` (default 2026-01-01T00:00:00Z, so stamps have the size of real
ROS stamps); the estimator sees ``(t_ns - t0_ns) * 1e-9`` seconds inside.

Frames: the camera delivers a *pair* at ``robot.camera.rate_hz``: a visual (LED) frame at
``k / rate`` and a profile (laser) frame half a period later. Their poses come from the motion's
splines (``CrawlerTruth.pose_at``), the same that give the IMU-rate truth. The pipe world is built
from the scenario alone (its texture seed is the scenario's), so it can be rebuilt from the log's
``/sim/scenario``; ``seed`` changes the crawler's disturbances and the sensor noise.

Random streams: one ``numpy.random.SeedSequence(seed)`` spawns an independent generator per source
(motion, imu, can, camera, lidar, gps), so the same seed gives the same log, and leaving a sensor
out does not change what the others measure.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from pipeodo.core.errors import ConfigError
from pipeodo.core.lie import R_to_quat_wxyz

log = logging.getLogger(__name__)

ALL_SENSORS: tuple[str, ...] = ("imu", "can", "camera", "lidar", "gps", "wheel_odometry")
DEFAULT_SENSORS: tuple[str, ...] = ALL_SENSORS[:5]  # the reference crawler's; wheel odometry on request
DEFAULT_T0_NS = 1_767_225_600 * 1_000_000_000  # 2026-01-01T00:00:00Z
TOPIC_SCENARIO = "/sim/scenario"
TOPIC_IMU_TRUTH = "/ground_truth/imu"
TOPIC_IMU_BIAS = "/ground_truth/imu_bias"
TOPIC_GPS_TRUTH = "/ground_truth/gps"
IMU_BIAS_RATE_HZ = 10.0
_STREAMS = ("motion", "imu", "can", "camera", "lidar", "gps", "imu_faults", "wheel_odometry")  # append only


@dataclass
class SimulationResult:
    """What :func:`simulate` wrote."""

    path: Path
    scenario: str
    seed: int
    sensors: tuple[str, ...]
    t0_ns: int
    duration_s: float
    wall_s: float
    counts: dict[str, int] = field(default_factory=dict)  # messages per topic
    path_length_m: float = 0.0
    imu_truth: Any = None  # ImuTruthParameters, if the IMU was simulated
    gps_truth: list = field(default_factory=list)  # MarkerTruth per fix

    @property
    def real_time_factor(self) -> float:
        return self.duration_s / self.wall_s if self.wall_s > 0 else float("inf")


def parse_sensors(sensors: str | Iterable[str]) -> tuple[str, ...]:
    """Validate a sensor selection ("imu,can" or a sequence); unknown names -> ConfigError."""
    items = [s.strip() for s in (sensors.split(",") if isinstance(sensors, str) else sensors)]
    items = [s for s in items if s]
    unknown = [s for s in items if s not in ALL_SENSORS]
    if unknown:
        raise ConfigError(
            f"--sensors: unknown sensor(s) {', '.join(repr(u) for u in unknown)}; valid: {','.join(ALL_SENSORS)}"
        )
    return tuple(s for s in ALL_SENSORS if s in items)  # canonical order, no duplicates


def _times_in(rate_hz: float, t_begin: float, t_end: float, phase: float = 0.0) -> np.ndarray:
    """``(k + phase) / rate`` in [t_begin, t_end)."""
    k0 = int(np.ceil(t_begin * rate_hz - phase - 1e-9))
    k1 = int(np.ceil(t_end * rate_hz - phase - 1e-9))
    return (np.arange(k0, max(k0, k1)) + phase) / rate_hz


def _path_length(p_WB: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p_WB, axis=0), axis=1))])


def _progress_bar(enabled: bool):
    if not enabled:
        return None
    from rich.console import Console
    from rich.progress import BarColumn, Progress, ProgressColumn, TextColumn, TimeElapsedColumn
    from rich.text import Text

    class _Rtf(ProgressColumn):
        def render(self, task) -> Text:
            el = task.elapsed or 0.0
            return Text(f"{task.completed / el:5.1f}x real time" if el > 0 else "", style="cyan")

    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.completed:.0f}/{task.total:.0f} sim s"),
        TimeElapsedColumn(),
        _Rtf(),
        console=Console(stderr=True),
        transient=False,
    )


# --------------------------------------------------------------------------------------
# the run
# --------------------------------------------------------------------------------------
@dataclass
class _SensorModels:
    """The sensor models of one run; None (or empty) for a sensor not simulated."""

    imu: Any = None  # ImuModel
    imu_freezes: list = field(default_factory=list)  # imu_faults.Freeze
    wheel_odometry: Any = None  # WheelOdometryModel
    encoders: list | None = None  # [(EncoderModel, true distance per IMU sample)]
    camera: Any = None  # CameraRenderer
    jpeg_params: list[int] = field(default_factory=list)
    lidar: Any = None  # LidarRenderer
    gps: Any = None  # GpsModel
    gps_events: list[tuple[float, np.ndarray, str]] = field(default_factory=list)  # (t_s, p_W, label)


@dataclass(frozen=True)
class _TruthTimeline:
    """The true motion sampled at the IMU rate, and the times derived from it."""

    truth: Any  # CrawlerTruth
    rate_hz: float  # the IMU's
    t_s: np.ndarray  # the truth's samples: every imu_every-th is an IMU sample
    t_ns: np.ndarray  # t0_ns + t_s
    t_end: float  # every IMU sample falls in [0, t_end)
    duration_s: float
    path_length_m: np.ndarray  # along the true path, per sample
    imu_every: int = 1

    @property
    def imu_t_s(self) -> np.ndarray:
        return self.t_s[:: self.imu_every]


def simulate(
    scenario,
    out: str | Path,
    duration_s: float | None = None,
    sensors: str | Iterable[str] = DEFAULT_SENSORS,
    seed: int | None = None,
    progress: bool = True,
    *,
    chunk_s: float = 1.0,
    t0_ns: int = DEFAULT_T0_NS,
) -> SimulationResult:
    """Simulate ``scenario`` (a :class:`~pipeodo.services.sim.scenario.Scenario`, a shipped name or a TOML
    path) into a new run log at ``out``; ``duration_s`` None = the whole mission."""
    from pipeodo.services.sim.scenario import Scenario, load_scenario
    from pipeodo.services.sim.world import PipeWorld

    wall0 = time.perf_counter()
    sensors = parse_sensors(sensors)
    if duration_s is not None and not duration_s > 0:
        raise ConfigError(f"--duration must be > 0 s (got {duration_s})")
    if chunk_s <= 0:
        raise ConfigError(f"chunk_s must be > 0 (got {chunk_s})")
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    seed = int(sc.seed if seed is None else seed)
    rngs = dict(zip(_STREAMS, (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(len(_STREAMS)))))

    world = PipeWorld.from_scenario(sc)  # the world depends on the scenario only (rebuildable from the log)
    tl = _truth_timeline(sc, world, rngs["motion"], duration_s, t0_ns)
    models = _sensor_models(sc, world, tl, set(sensors), rngs, t0_ns)
    out = Path(out)
    result = SimulationResult(path=out, scenario=sc.name, seed=seed, sensors=sensors, t0_ns=t0_ns,
                              duration_s=tl.duration_s, wall_s=0.0, path_length_m=float(tl.path_length_m[-1]))
    result.counts = _write_log(out, sc, tl, models, rngs, chunk_s, t0_ns, progress)
    result.wall_s = time.perf_counter() - wall0
    result.imu_truth = models.imu.truth if models.imu is not None else None
    result.gps_truth = list(models.gps.truth) if models.gps is not None else []
    log.info("simulated %s: %.1f s in %.1f s wall (%.1fx real time) -> %s", sc.name, tl.duration_s, result.wall_s,
             result.real_time_factor, out)
    return result


def _truth_timeline(sc, world, rng, duration_s: float | None, t0_ns: int) -> _TruthTimeline:
    from pipeodo.services.sim.motion import simulate_motion, truth_oversampling

    rate = float(sc.robot.imu.rate_hz)
    k = truth_oversampling(rate)
    truth = simulate_motion(sc, world, rate, rng, duration_s, oversample=k)
    t_s = np.asarray(truth.t_s, dtype=np.float64)
    if t_s.size < 2:
        raise ConfigError(f"scenario {sc.name!r}: the motion has fewer than 2 samples (duration {duration_s})")
    return _TruthTimeline(
        truth=truth,
        rate_hz=rate,
        t_s=t_s,
        t_ns=t0_ns + np.round(t_s * 1e9).astype(np.int64),
        t_end=float(t_s[-1]) + 0.5 / rate,
        duration_s=float(t_s[-1] - t_s[0]) + 1.0 / rate,
        path_length_m=_path_length(truth.p_WB),
        imu_every=k,
    )


def _sensor_models(sc, world, tl: _TruthTimeline, sensors: set[str], rngs, t0_ns: int) -> _SensorModels:
    """Build the models of the selected sensors (each from its own random stream)."""
    robot = sc.robot
    models = _SensorModels()
    walls = {"camera", "lidar"} & sensors
    if sc.environment.kind == "ground" and walls:
        raise ConfigError(f"scenario {sc.name!r}: a ground environment has no walls to render for "
                          f"{', '.join(sorted(walls))}; simulate it with --sensors imu,can,wheel_odometry,gps")
    if "imu" in sensors:
        from pipeodo.services.sim.imu_faults import freeze_schedule
        from pipeodo.services.sim.imu_model import ImuModel

        models.imu = ImuModel(robot.imu, rngs["imu"])
        models.imu_freezes = freeze_schedule(robot.imu.sim, tl.duration_s, rngs["imu_faults"])
    if "wheel_odometry" in sensors:
        from pipeodo.services.sim.wheel_odometry_model import WheelOdometryModel

        models.wheel_odometry = WheelOdometryModel(robot, rngs["wheel_odometry"])
    if "can" in sensors:
        from pipeodo.services.sim.encoder_model import EncoderModel

        can_rng = rngs["can"]
        models.encoders = [
            (EncoderModel(e, np.random.default_rng(can_rng.integers(2**63)), t0_ns=t0_ns),
             tl.truth.wheel_distance_m if e.kind == "wheel" else tl.path_length_m)
            for e in robot.encoders
        ]
    if "camera" in sensors:
        import cv2

        from pipeodo.services.sim.camera_render import CameraRenderer

        models.camera = CameraRenderer(world, robot)
        models.jpeg_params = [int(cv2.IMWRITE_JPEG_QUALITY), int(robot.camera.jpeg_quality)]
    if "lidar" in sensors:
        from pipeodo.services.sim.lidar_render import LidarRenderer

        models.lidar = LidarRenderer(world, robot)
    if "gps" in sensors:
        models.gps, models.gps_events = _gps_setup(sc, world, tl.truth, robot, rngs["gps"])
    return models


def _write_log(out: Path, sc, tl: _TruthTimeline, models: _SensorModels, rngs, chunk_s: float, t0_ns: int,
               progress: bool) -> dict[str, int]:
    """Write the log chunk by chunk, each chunk's messages in time order; messages per topic."""
    from pipeodo.services.io import LogWriter

    bar = _progress_bar(progress)
    if bar is not None:
        bar.start()
        task = bar.add_task(f"simulate {sc.name}", total=tl.duration_s)
    try:
        # crash safety matters for a field recording, not for a re-runnable simulation: flush (fsync)
        # every 30 s of log time instead of every second (fsync was 40 % of an IMU+CAN run)
        with LogWriter(out, sc.robot, flush_interval_s=30.0, t0_ns=t0_ns) as w:
            w.write_text(TOPIC_SCENARIO, t0_ns, sc.source_toml)
            if models.imu is not None:
                w.write_text(TOPIC_IMU_TRUTH, t0_ns, json.dumps(models.imu.truth.to_dict()))
                _write_faults_truth(w, models.imu_freezes, tl, t0_ns)
            n_chunks = int(np.ceil(tl.t_end / chunk_s))
            for c in range(n_chunks):
                a, b = c * chunk_s, min((c + 1) * chunk_s, tl.t_end)
                msgs = _chunk_messages(sc.robot, tl, models, rngs, a, b, t0_ns)
                msgs.sort(key=lambda m: (m[0], m[1]))
                for t_msg, _, m in msgs:
                    if isinstance(m, tuple):
                        w.write_text(m[0], t_msg, m[1])
                    else:
                        w.write(m)
                if bar is not None:
                    bar.update(task, completed=min(b, tl.duration_s))
            return dict(w.counts)
    finally:
        if bar is not None:
            bar.stop()


def _chunk_messages(robot, tl: _TruthTimeline, models: _SensorModels, rngs, a: float, b: float,
                    t0_ns: int) -> list[tuple[int, int, Any]]:
    """Every message of [a, b) s: (t_ns, order, message or (topic, text)), unsorted."""
    i0 = int(np.searchsorted(tl.t_s, a - 1e-12))
    i1 = int(np.searchsorted(tl.t_s, b - 1e-12))
    msgs = _truth_and_imu_messages(tl, models, i0, i1)
    if models.encoders is not None:
        j1 = min(i1 + 1, tl.t_s.size)
        for model, dist in models.encoders:
            frames, _ = model.frames(tl.t_s[i0:j1], dist[i0:j1], a, b)
            msgs += [(f.t_ns, 2, f) for f in frames]
    if models.camera is not None:
        msgs += _camera_chunk(models.camera, robot, tl.truth, tl.t_s, a, b, t0_ns, models.jpeg_params, rngs["camera"])
    if models.lidar is not None:
        msgs += _lidar_chunk(models.lidar, robot, tl.truth, tl.t_s, a, b, t0_ns, rngs["lidar"])
    if models.gps is not None:
        msgs += _gps_messages(models.gps, models.gps_events, a, b, t0_ns)
    if models.wheel_odometry is not None:
        tq = _times_in(float(robot.wheel_odometry.rate_hz), a, b, 0.0)
        tq = tq[tq <= tl.t_s[-1]]
        msgs += [(m.t_ns, 6, m) for m in models.wheel_odometry.measure(tl.truth, tq, t0_ns)]
    return msgs


def _write_faults_truth(w, freezes: list, tl: _TruthTimeline, t0_ns: int) -> None:
    from pipeodo.services.sim.imu_faults import TOPIC_IMU_FAULTS, faults_truth_json

    text = faults_truth_json(freezes, tl.imu_t_s, t0_ns) if freezes else None
    if text is not None:
        w.write_text(TOPIC_IMU_FAULTS, t0_ns, text)


def _truth_and_imu_messages(tl: _TruthTimeline, models: _SensorModels, i0: int, i1: int) -> list[tuple[int, int, Any]]:
    """Ground-truth poses and IMU samples among truth samples i0..i1-1 (every ``imu_every``-th), and the
    chunk's true biases (in B's axes)."""
    from pipeodo.core import types as pt

    truth = tl.truth
    k = tl.imu_every
    sl = slice(i0, i1) if k == 1 else np.arange(i0 + (-i0) % k, i1, k)
    tn = tl.t_ns[sl]
    q = R_to_quat_wxyz(truth.R_WB[sl])
    p = truth.p_WB[sl]
    msgs: list[tuple[int, int, Any]] = [(int(tn[j]), 0, pt.Pose(int(tn[j]), q[j], p[j])) for j in range(tn.size)]
    imu = models.imu
    if imu is not None and tn.size:
        t_s = tl.t_s[sl]
        alpha = truth.angular_acceleration_at(t_s) if imu.mounted else None
        frozen = None
        if models.imu_freezes:
            from pipeodo.services.sim.imu_faults import frozen_mask

            frozen = frozen_mask(models.imu_freezes, t_s)
        batch = imu.measure(tn, truth.R_WB[sl], truth.a_W[sl], truth.w_B[sl], alpha, frozen)
        g, acc = batch.gyro_B, batch.accel_B
        msgs += [(int(tn[j]), 1, pt.ImuSample(int(tn[j]), g[j], acc[j])) for j in range(tn.size)]
        sub = np.arange(0, tn.size, max(1, int(round(tl.rate_hz / IMU_BIAS_RATE_HZ))))
        b_g, b_a = batch.gyro_bias_B[sub], batch.accel_bias_B[sub]
        if imu.mounted:  # the sensor's biases (axes I) in B's axes: R_BI b_I
            b_g, b_a = b_g @ imu.T_BI[:3, :3].T, b_a @ imu.T_BI[:3, :3].T
        bias = {"t_ns": tn[sub].tolist(), "gyro_bias_B": b_g.tolist(), "accel_bias_B": b_a.tolist()}
        msgs.append((int(tn[0]), 9, (TOPIC_IMU_BIAS, json.dumps(bias))))
    return msgs


def _gps_messages(gps, events, a: float, b: float, t0_ns: int) -> list[tuple[int, int, Any]]:
    """The fixes of [a, b) s and their ground truth."""
    msgs: list[tuple[int, int, Any]] = []
    for te, p_enu, label in events:
        if a <= te < b:
            tf_ns = t0_ns + int(round(te * 1e9))
            msgs.append((tf_ns, 5, gps.fix(tf_ns, p_enu, label)))
            msgs.append((tf_ns, 9, (TOPIC_GPS_TRUTH, json.dumps({"label": label, "p_W": [float(x) for x in p_enu]}))))
    return msgs


def _camera_chunk(cam, robot, truth, t_s, a, b, t0_ns, jpeg_params, rng):
    import cv2

    from pipeodo.core.errors import PipeodoError
    from pipeodo.core.types import ImageFrame

    rate = float(robot.camera.rate_hz)
    out = []
    tv = _times_in(rate, a, b, 0.0)
    tp = _times_in(rate, a, b, 0.5)
    tq = np.concatenate([tv, tp])
    kinds = ["visual"] * tv.size + ["profile"] * tp.size
    keep = tq <= t_s[-1]
    tq = tq[keep]
    kinds = [k for k, ok in zip(kinds, keep) if ok]
    if tq.size == 0:
        return out
    T = truth.pose_at(tq)
    for j in range(tq.size):
        img = cam.render(float(tq[j]), T[j], kinds[j], rng)
        ok, buf = cv2.imencode(".jpg", img, jpeg_params)
        if not ok:
            raise PipeodoError(f"camera: JPEG encoding failed for the {kinds[j]} frame at t={tq[j]:.3f} s")
        t_ns = t0_ns + int(round(tq[j] * 1e9))
        out.append((t_ns, 3, ImageFrame(t_ns=t_ns, kind=kinds[j], data=buf.tobytes(), format="jpeg")))
    return out


def _lidar_chunk(lid, robot, truth, t_s, a, b, t0_ns, rng):
    from pipeodo.core.types import PointCloud

    tq = _times_in(float(robot.lidar.rate_hz), a, b, 0.0)
    tq = tq[tq <= t_s[-1]]
    if tq.size == 0:
        return []
    T = truth.pose_at(tq)
    out = []
    for j in range(tq.size):
        pts = np.ascontiguousarray(lid.render(T[j], rng), dtype=np.float32)
        t_ns = t0_ns + int(round(tq[j] * 1e9))
        out.append((t_ns, 4, PointCloud(t_ns=t_ns, points_L=pts)))
    return out


def _gps_setup(sc, world, truth, robot, rng):
    """GPS model at the entry's geodetic origin, and the (time, ENU position, label) of each fix.

    W is the local ENU frame at the entry centreline point (scenario ``[environment.georef]``), so a
    marker's ENU position is the true centreline point at its chainage. The entry fix is taken at
    the start of the log, the marker fix when the crawler's chainage first reaches the marker's
    (none if the run ends before).
    """
    from pipeodo.services.sim.gps_model import GpsModel

    geo = sc.environment.georef
    gps = GpsModel(robot.gps, rng, geo.latitude_deg, geo.longitude_deg, geo.altitude_m)
    t_s = np.asarray(truth.t_s)
    p0, _ = world.centreline(np.array([0.0]))
    events = [(float(t_s[0]), np.asarray(p0, dtype=np.float64).reshape(3), "entry")]
    s_marker = geo.marker_chainage_m
    if s_marker is None:
        s_marker = _mission_last_chainage(sc, world)
    s = np.asarray(truth.s_m)
    hit = np.flatnonzero(s >= s_marker) if sc.mission.direction == "forward" else np.flatnonzero(s <= s_marker)
    if hit.size:
        pm, _ = world.centreline(np.array([float(s_marker)]))
        events.append((float(t_s[hit[0]]), np.asarray(pm, dtype=np.float64).reshape(3), "marker"))
    else:
        log.info("gps: the run ends before the marker at chainage %.2f m", s_marker)
    return gps, events


def _mission_last_chainage(sc, world) -> float:
    """The chainage where the mission ends (scenario.Mission: distance_m None = 1 m before the end)."""
    m = sc.mission
    length = float(world.length_m)
    if m.direction == "forward":
        return min(length, m.start_chainage_m + m.distance_m) if m.distance_m is not None else max(0.0, length - 1.0)
    return max(0.0, m.start_chainage_m - m.distance_m) if m.distance_m is not None else min(length, 1.0)
