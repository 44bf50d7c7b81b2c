"""Replay wiring: run log -> CAN decoding (drivers.can.decode) -> ES-UKF (fusion) -> outputs.

``run_log(log_path, out_dir, robot=None, sensors=None, progress=True) -> summary dict`` writes

* ``OUT/trajectory.tum``: T_WB at every IMU sample time (TUM, seconds);
* ``OUT/odometry``: a rosbag2/MCAP log with nav_msgs/Odometry (pose and velocity covariance)
  on the robot's odometry topic at every fused encoder/twist time;
* ``OUT/summary.json``: path_length_m, duration_s, realtime_factor (log seconds per wall
  second of processing), per-sensor counts, fused and rejected measurements with reasons,
  NIS per model (mean, band fraction), health intervals, CAN decoder stats, final state.

Memory stays flat over any run length: every ``FORGET_EVERY_S`` of log time the estimator's rows
older than ``KEEP_HISTORY_S`` (and its rewind horizon) are written to the TUM file and the
odometry bag and dropped (:class:`_StreamedOutputs`).

This module and pipeodo/app/cli.py are the only places where drivers and fusion meet.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np

from pipeodo.core.errors import ConfigError, LogError

log = logging.getLogger(__name__)

SENSORS = ("imu", "can", "wheel_odometry", "camera", "lidar")
CONSTRAINTS = ("zupt", "nonholonomic", "straight_pipe")
# models a sensor brings (each can be dropped with a minus, e.g. imu,can,lidar,-icp)
PERCEPTION = {"camera": ("visual_velocity",), "lidar": ("cylinder_axis", "icp")}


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
        bad = sorted((chosen | minus) - set(SENSORS) - set(CONSTRAINTS) - {"encoder", "visual_velocity", "cylinder_axis", "icp"})
        if bad:
            raise ConfigError(f"--sensors: unknown sensor(s) {', '.join(map(repr, bad))}; valid: {','.join(SENSORS + CONSTRAINTS)} (prefix '-' to drop a constraint)")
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
    out |= {m for m in ("visual_velocity", "cylinder_axis", "icp") if m in chosen}
    out |= set(CONSTRAINTS)
    return out - minus


def run_log(log_path, out_dir, robot=None, sensors=None, progress: bool = True, *, write_bag: bool = True, odometry_rate_hz: float = 50.0,
            rates=None, image_filter=None, estimator_options: dict | None = None) -> dict:
    """Replay a log through the estimator (see the module docstring). ``log_path``: a path, or an
    open :class:`pipeodo.services.io.reader.RunLog` (then its robot is used and it stays open). ``sensors``: text as
    ``--sensors`` or a set of fusion sensor names; perception models whose topics are missing
    from the log are dropped. ``rates``: :class:`pipeodo.app.frontends.FrontendRates` or its text form."""
    from drivers.can.decode import EncoderDecoder
    from fusion.estimator import Estimator
    from pipeodo.services.io import open_log
    from pipeodo.services.io.reader import RunLog
    from pipeodo.core.types import CameraIntrinsics, CanFrame, ImageFrame, ImuSample, PointCloud, TwistMeasurement

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fusion_sensors = parse_sensors(sensors) if (sensors is None or isinstance(sensors, str)) else set(sensors)
    # an open RunLog (pipeodo check reads one log several times) is used as it is, with its robot,
    # and left open
    own = not isinstance(log_path, RunLog)
    runlog = open_log(log_path, robot) if own else log_path
    log_path = log_path if own else runlog.path
    try:
        robot = runlog.robot
        decoders = [EncoderDecoder(e) for e in robot.encoders]
        by_id: dict[tuple[int, bool], list] = {}
        for d in decoders:
            if hasattr(d, "arbitration_id"):
                by_id.setdefault((d.arbitration_id, d.is_extended), []).append(d)
        if robot.topics.camera_visual not in runlog.topics:
            fusion_sensors.discard("visual_velocity")
        if robot.topics.lidar not in runlog.topics:
            fusion_sensors -= {"cylinder_axis", "icp"}
        opts = dict(estimator_options or {})
        if opts.get("refine_window"):
            # keyframe window refinement on a small budget (>= 10x real time overall); off by
            # default: the window lacks the straight-pipe and ZUPT constraints, so replacing the
            # filter's state with its refinement loses them (docs/perception.md)
            opts.setdefault("refine_budget_fraction", 0.02)
        est = Estimator(robot, sensors=fusion_sensors, **opts)
        fe = None
        want_ring = robot.topics.camera_profile in runlog.topics and (sensors is None or "camera" in str(sensors) or "visual_velocity" in fusion_sensors)
        fe_names = [n for n in ("visual_velocity", "cylinder_axis", "icp") if n in fusion_sensors] + (["ring"] if want_ring else [])
        if fe_names:
            from pipeodo.app.frontends import FrontEnds, FrontendRates

            fr = rates if isinstance(rates, FrontendRates) else FrontendRates.parse(rates)
            fe = FrontEnds(robot, rates=fr, enabled=fe_names, motion=lambda t0, t1: est.relative_motion(t0, t1)[0],
                           image_filter=image_filter)
        types = [ImuSample]
        if "encoder" in fusion_sensors or "zupt" in fusion_sensors:
            types.append(CanFrame)
        if "wheel_odometry" in fusion_sensors and robot.topics.wheel_odometry in runlog.topics:
            types.append(TwistMeasurement)
        if fe is not None:
            types += [CameraIntrinsics]
            if {"visual_velocity", "ring"} & set(fe_names):
                types.append(ImageFrame)
            if {"cylinder_axis", "icp"} & set(fe_names):
                types.append(PointCloud)
        fe_types = (ImageFrame, PointCloud, CameraIntrinsics)
        if robot.topics.imu not in runlog.topics:
            raise LogError(f"{log_path}: no IMU topic {robot.topics.imu} (topics: {', '.join(sorted(runlog.topics))}); set topics.imu with -c or --set")
        duration = runlog.duration_s
        start_ns = runlog.start_ns
        bar = _progress(progress, duration)
        wall0 = time.perf_counter()
        cpu0 = time.process_time()
        feed = est.feed
        next_tick = 0.0
        n_can = 0
        outputs = _StreamedOutputs(out, robot, write_bag, odometry_rate_hz)
        next_forget = start_ns + int(FORGET_EVERY_S * 1e9)
        for m in runlog.messages(types=types):
            if m.t_ns >= next_forget and est.initialised:
                # rows older than the rewind horizon are final: to disk, out of memory (flat over any run length)
                est.forget_history(KEEP_HISTORY_S, on_drop=outputs.add)
                next_forget = m.t_ns + int(FORGET_EVERY_S * 1e9)
            if type(m) is CanFrame:
                n_can += 1
                ds = by_id.get((m.arbitration_id, bool(m.is_extended)))
                if ds is None:
                    continue
                for d in ds:
                    r = d.decode(m)
                    if r is not None:
                        feed(r)
                continue
            if type(m) in fe_types:
                if fe is not None and est.initialised:
                    for o in fe.process(m):
                        feed(o)
                continue
            feed(m)
            if bar is not None:
                ts = (m.t_ns - start_ns) * 1e-9
                if ts >= next_tick:
                    bar[0].update(bar[1], completed=ts)
                    next_tick = ts + 1.0
        est.flush()
        wall = time.perf_counter() - wall0
        cpu = time.process_time() - cpu0
        if bar is not None:
            bar[0].update(bar[1], completed=duration)
            bar[0].stop()
        if not est.initialised:
            outputs.close()
            raise LogError(f"{log_path}: the estimator never initialised (needs {robot.filter.static_init_s} s of IMU at rest at the start)")
        t_ns, p, q = est.trajectory_arrays()
        outputs.add(t_ns, p, q, est.odometry_arrays())
        bag_path = outputs.close()
        stats = est.stats()
        summary = {
            "log": str(log_path),
            "robot": robot.name,
            "sensors": sorted(fusion_sensors),
            "duration_s": float(duration),
            "wall_s": wall,
            "realtime_factor": float(duration / wall) if wall > 0 else None,
            "cpu_s": cpu,
            "cpu_realtime_factor": float(duration / cpu) if cpu > 0 else None,
            "path_length_m": float(outputs.length_m),
            "poses": int(outputs.n_poses),
            "counts": {**stats["received"], "can_frames": n_can},
            "fused": stats["fused"],
            "rejected": stats["rejected"],
            "rejected_total": stats["rejected_total"],
            "nis": stats["nis"],
            "intervals": stats["intervals"],
            "events": stats["events"],
            "rewinds": stats["rewinds"],
            "covariance_repairs": stats["covariance_repairs"],
            "can_decoders": {d.cfg.name: d.stats.as_dict() for d in decoders},
            "state": stats.get("state"),
            "refinement": stats.get("refinement"),
            "frontends": fe.summary(duration) if fe is not None else None,
            "ring_diameter": _ring_report(est, outputs, robot) if fe is not None else None,
            "outputs": {"trajectory": str(out / "trajectory.tum"), "odometry_bag": str(bag_path) if bag_path else None},
        }
        (out / "summary.json").write_text(json.dumps(summary, indent=2, default=_json_default) + "\n", encoding="utf-8")
        return summary
    finally:
        if own:
            runlog.close()


def _ring_report(est, outputs, robot) -> dict:
    from pipeodo.app.frontends import ring_diameter_report

    t_ns, d = outputs.distance_table()
    return ring_diameter_report(est.rings, lambda t: np.interp(t, t_ns, d), robot.pipe.nominal_diameter_m)


FORGET_EVERY_S = 10.0  # run_log hands final rows to disk this often (log time) ...
KEEP_HISTORY_S = 30.0  # ... keeping this much history for the front-ends' motion queries and rewinds


class _StreamedOutputs:
    """trajectory.tum, the odometry bag and the path length, written as rows become final.

    Rows come in time order in chunks (:meth:`fusion.estimator.Estimator.forget_history`'s
    ``on_drop``, then the rest at the end); repeated stamps are dropped as before, the odometry is
    decimated to ``rate_hz``; a table of the distance travelled at 10 Hz is kept for the ring report.
    """

    def __init__(self, out: Path, robot, write_bag: bool, rate_hz: float):
        self.out, self.robot, self.write_bag = out, robot, write_bag
        self.min_dt = int(1e9 / rate_hz * 0.9)
        from pipeodo.core.trajectory import TUM_HEADER

        self.tum = open(out / "trajectory.tum", "w", encoding="utf-8")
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

        from pipeodo.services.io import LogWriter
        from pipeodo.core.types import Odometry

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
            self.writer.write(Odometry(t_ns=int(t[i]), quat_wxyz=odo["quat_wxyz"][i], p_WB=odo["p_WB"][i], covariance=odo["cov6"][i],
                                       v_W=odo["v_W"][i], v_covariance=odo["v_cov"][i]))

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


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _progress(enabled: bool, total: float):
    if not enabled:
        return None
    try:
        from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
    except ImportError:  # pragma: no cover
        return None
    p = Progress(TextColumn("estimating"), BarColumn(), TextColumn("{task.completed:.0f}/{task.total:.0f} s"), TimeRemainingColumn(), transient=True)
    p.start()
    return p, p.add_task("run", total=max(total, 1e-9))
