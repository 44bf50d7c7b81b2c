"""``pipeodo check LOG -o REPORT``: the field sanity check right after a run.

Wiring (this module may combine drivers, fusion and mapping):

1. sensor health from the log's stamps (rate against the configured rate, gaps, time jumps),
   per sensor verdict OK / DEGRADED / FAILED / MISSING;
2. the trajectory: the ES-UKF over the log (``pipeodo.app.pipeline.run_log`` fusing ``--sensors``,
   IMU + CAN by default, written to REPORT/estimate/), or ``--trajectory`` TUM, or
   ``--ground-truth`` for a simulated log;
3. one pass over IMU, camera, CAN and GPS messages: IMU -> saturation / NaN; CAN -> encoder
   distance, lost, garbled and error frames; GPS markers; visual frames -> image-quality monitor
   (fogged intervals, half-size decodes) and the colour source of the ring map; every
   ``--ring-stride``-th profiling frame -> laser ring (fast extraction scan, algebraic fit) ->
   :class:`mapping.profile.ProfileBuilder` and the streamed PLY (the coarse pass); then a
   full-rate pass over only the time windows around the defects the coarse profile shows
   (coarse-to-fine: :func:`mapping.defects.refinement_windows`, :func:`~mapping.defects.refine_defects`);
4. defects outside elbows and fogged stretches, elbows, georeference (GPS markers), exports,
   plots, report; ``summary["cpu_s"]`` has the CPU seconds per stage.

The log is opened once and every pass reads that RunLog (an open costs an index read, not a
scan). REPORT/ gets summary.json, report.html (+ PNGs), ring_map.ply, frames.csv and run.geojson
(with two GPS markers). Missing inputs are reported, never fatal, except a log without IMU and
without any trajectory source.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import typer

logger = logging.getLogger(__name__)

M_PER_FT = 0.3048
# what the ES-UKF fuses for the check's trajectory. On the 10-minute gas-main log (all sensors, one
# core here) the whole check takes 43 s of CPU with IMU + CAN (estimator ~6 s; dislocation at
# 102.69 m = 336.9 ft, truth 102.41 m = 336.0 ft; drift 0.56 %), 84 s with the camera and LiDAR
# front-ends as well (estimator ~50 s; 102.58 m, drift 0.33 %) and 56 s with IMU + CAN + LiDAR
# (102.94 m, drift 0.60 %): IMU + CAN is what meets "a 10-minute log in under 60 s" and the
# +-1 ft of the issue; --sensors imu,can,camera,lidar buys the better estimate with the time
ESTIMATOR_SENSORS = "imu,can"


def command(
    log_path: Path = typer.Argument(..., metavar="LOG", help="Run log: rosbag2 directory, .mcap file or ROS 1 .bag."),
    out: Path = typer.Option(..., "--out", "-o", help="Report directory to create (summary.json, report.html, PLY, CSV, GeoJSON)."),
    robot_path: Path = typer.Option(None, "--robot", "-c", help="Robot TOML for a foreign bag (topics, extrinsics, nominal diameter)."),
    trajectory: Path = typer.Option(None, "--trajectory", help="Use this TUM trajectory instead of running the estimator."),
    ground_truth: bool = typer.Option(False, "--ground-truth", help="Simulated logs: use /ground_truth/pose as the trajectory."),
    sensors: str = typer.Option(ESTIMATOR_SENSORS, "--sensors", help="Sensors the ES-UKF fuses for the trajectory (as pipeodo run --sensors). IMU + CAN by default: a 10-minute log is checked in ~45 s; imu,can,camera,lidar takes ~85 s for a better estimate (gas-main drift 0.33 % against 0.56 %)."),
    ring_stride: int = typer.Option(4, min=1, help="Coarse pass: every N-th profiling frame (4 = a ring every ~2.7 cm at 0.2 m/s and 30 Hz), sooner after D/12 of travel, every 8 N-th at a stop."),
    refine: bool = typer.Option(True, help="Full-rate second pass around the defects found by the coarse pass (coarse-to-fine)."),
    voxel_mm: float = typer.Option(5.0, help="Ring-map voxel edge, mm."),
    anchor_map: bool = typer.Option(True, help="Register the ring map's rings across the pipe on an axis fitted over +-10 m of ring centres (takes the trajectory's lateral wander out; joint steps and elbows kept)."),
    start_chainage_m: float = typer.Option(None, help="Chainage of the start of the run, m (default: the simulated scenario's, else 0)."),
    progress: bool = typer.Option(True, help="Show progress bars."),
) -> None:
    """Check a run: sensor verdicts, distance, diameter against records, elbows, defects, map."""
    from rich.console import Console

    from pipeodo.core.config import load_robot

    robot = load_robot(robot_path) if robot_path is not None else None
    summary = run_check(log_path, out, robot, trajectory, ground_truth, ring_stride, voxel_mm * 1e-3, start_chainage_m, progress, refine, sensors, anchor_map)
    _print_summary(Console(), summary)


# ------------------------------------------------------------------------------ the check
def run_check(log_path, out_dir, robot=None, trajectory=None, ground_truth=False, ring_stride=4, voxel_m=0.005, start_chainage_m=None, progress=True, refine=True,
              sensors: str | None = None, anchor_map: bool = True) -> dict:
    """Run the check and write REPORT/ (see the module docstring); returns the summary dict.

    ``sensors``: what the ES-UKF fuses when it gives the trajectory (``--sensors`` text of
    ``pipeodo run``), None = :data:`ESTIMATOR_SENSORS` (IMU + CAN). ``anchor_map``: register the
    ring map on the pipe axis (:mod:`mapping.axis_anchor`).

    ``start_chainage_m`` None: the ``[mission] start_chainage_m`` of a simulated log's scenario
    (``/sim/scenario``), else 0 (a real run starts at the entry)."""
    import time

    from pipeodo.services.io import open_log

    cpu = {}
    t0 = time.process_time()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    notes: list[str] = []
    # the log is opened once: every pass below (stamps, estimator, log pass) reads the same RunLog
    with open_log(log_path, robot) as log:
        summary = _run_check(log, log_path, out, trajectory, ground_truth, ring_stride, voxel_m, start_chainage_m, progress, refine, cpu, t0, notes,
                             ESTIMATOR_SENSORS if sensors is None else sensors, anchor_map)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=_json_default) + "\n", encoding="utf-8")
    return summary


def _run_check(log, log_path, out: Path, trajectory, ground_truth, ring_stride, voxel_m, start_chainage_m, progress, refine, cpu: dict, t0: float, notes: list,
               est_sensors: str, anchor_map: bool = True) -> dict:
    import time

    robot = log.robot
    sensors, missing = _sensor_health(log, robot)
    duration = float(log.duration_s)
    has_gt = robot.topics.ground_truth in log.topics
    if start_chainage_m is None:
        start_chainage_m = _scenario_start_chainage(log, notes)
    cpu["sensor_health"] = time.process_time() - t0
    t0 = time.process_time()
    traj, est_summary, traj_source = _trajectory(log, out, trajectory, ground_truth, has_gt, progress, notes, est_sensors)
    cpu["trajectory"] = time.process_time() - t0
    t0 = time.process_time()
    if est_summary:
        _merge_estimator_health(sensors, est_summary)
    elbows = None
    if traj is not None:
        from mapping.elbows import ElbowParams, detect_elbows

        elbows = detect_elbows(traj, start_chainage_m, ElbowParams(diameter_m=robot.pipe.nominal_diameter_m))
    map_traj, bridges = traj, []
    if anchor_map and traj_source == "ES-UKF estimate" and elbows and "encoders" not in missing and robot.encoders:
        map_traj, bridges = _bridge_bends(log, robot, traj, elbows, start_chainage_m)
    rings = _log_pass(log, robot, map_traj, out, ring_stride, voxel_m, start_chainage_m, progress, notes, missing, refine, elbows, traj_source == "ES-UKF estimate",
                      anchor_map)
    cpu["log_pass"] = time.process_time() - t0
    t0 = time.process_time()
    enc = rings["encoder_m"]
    fog = rings.get("fogged", []) + rings.get("ring_lost", []) + (rings.get("imu_health") or {}).get("saturated_intervals", [])
    _add_chainage(fog, traj, start_chainage_m, log.start_ns)
    blind = [{"start_m": iv["start_chainage_m"], "end_m": iv["end_chainage_m"]} for iv in fog if iv.get("source") == "camera" and "start_chainage_m" in iv]
    summary = _analyse(log_path, robot, traj, rings, out, start_chainage_m, notes, blind, estimated=traj_source == "ES-UKF estimate")
    cpu["analysis"] = time.process_time() - t0
    _pass_health(sensors, rings)
    summary.update(
        {
            "log": str(log_path),
            "duration_s": duration,
            "sensors": sensors,
            "missing": missing,
            "trajectory_source": traj_source,
            "estimator_sensors": (est_summary or {}).get("sensors"),
            "distance": {
                "encoder_m": enc,
                "estimate_m": float(summary.pop("_path_length_m")) if traj is not None else None,
            },
            "intervals": [*(summary.get("intervals") or []), *fog, *((est_summary or {}).get("_intervals") or [])],
            "notes": notes + summary.get("notes", []),
        }
    )
    t0 = time.process_time()
    _report(summary, out)
    cpu["report"] = time.process_time() - t0
    summary["cpu_s"] = cpu
    summary["ring_map_anchor"] = rings.get("axis_anchor")
    if summary["ring_map_anchor"] is not None:
        summary["ring_map_anchor"]["bends_bridged"] = bridges
    summary["ring_passes"] = {"coarse_rings": rings.get("n_rings", 0), "refined_rings": rings.get("n_refined", 0), "stride": ring_stride,
                              "profiling_frames": rings.get("n_profile", 0), "refine_windows_s": rings.get("refine_windows_s", [])}
    return summary


def _degrade(sensor: dict, note: str) -> None:
    if sensor["verdict"] == "ok":
        sensor["verdict"] = "degraded"
    sensor.setdefault("notes", []).append(note)


def _add_chainage(intervals: list, traj, start_chainage_m: float, start_ns: int) -> None:
    """Give each health interval (log seconds from ``start_ns``) the chainage of its start and end (m)."""
    import numpy as np

    from mapping.profile import chainage_at

    if traj is None or not intervals:
        return
    t0 = start_ns * 1e-9
    for iv in intervals:
        for key, ck in (("start_s", "start_chainage_m"), ("end_s", "end_chainage_m")):
            t = float(np.clip(t0 + iv[key], traj.t_s[0], traj.t_s[-1]))
            iv[ck] = float(chainage_at(traj, [t], start_chainage_m, 0.1)[0])


def _pass_health(sensors: dict, rings: dict) -> None:
    """Verdicts from the log pass: camera (fogged intervals, laser ring lost), encoders (lost,
    garbled and error frames), IMU (saturation, NaN/inf)."""
    cam = sensors.get("camera")
    if cam is not None and cam["verdict"] != "missing":
        if rings.get("ring_lost_fraction", 0.0) > 0.05:
            _degrade(cam, f"laser ring lost in {100 * rings['ring_lost_fraction']:.0f} % of profiling frames")
        if rings.get("fogged"):
            _degrade(cam, "fogged " + ", ".join(
                f"{iv['start_s']:.1f}-{iv['end_s']:.1f} s" + (f" ({iv['start_chainage_m']:.1f}-{iv['end_chainage_m']:.1f} m)" if "start_chainage_m" in iv else "")
                for iv in rings["fogged"]))
        cam["fogged_intervals"] = rings.get("fogged", [])
    enc, can = sensors.get("encoders"), rings.get("can_health")
    if enc is not None and can is not None:
        enc["decoders"] = can["decoders"]
        enc["error_frames"] = can["error_frames"]
        total = 0
        for name, st in can["decoders"].items():
            n_exp = int(st.get("decoded", 0)) + int(st.get("missing", 0)) + int(st.get("garbage", 0))
            total += n_exp
            lost, garb = int(st.get("missing", 0)), int(st.get("garbage", 0))
            frac = lost / max(n_exp, 1)
            note = f"{name}: {lost} of {n_exp} frames lost ({100 * frac:.1f} %), {garb} garbled"
            if frac > 0.05 or garb > 0.01 * max(n_exp, 1):
                _degrade(enc, note)
            else:
                enc.setdefault("notes", []).append(note)
        if can["error_frames"]:
            note = f"{can['error_frames']} CAN error frame(s)"
            if can["error_frames"] > 0.01 * max(total, 1):
                _degrade(enc, note)
            else:
                enc.setdefault("notes", []).append(note)
    imu, ih = sensors.get("imu"), rings.get("imu_health")
    if imu is not None and ih is not None:
        imu["saturated_samples"], imu["nonfinite_samples"] = ih["saturated"], ih["nonfinite"]
        if ih["saturated"]:
            _degrade(imu, f"{ih['saturated']} saturated sample(s) in {len(ih['saturated_intervals'])} interval(s)")
        if ih["nonfinite"]:
            _degrade(imu, f"{ih['nonfinite']} NaN/inf sample(s)")


def _scenario_start_chainage(log, notes: list) -> float:
    from pipeodo.core.errors import PipeodoError
    from pipeodo.core.tomlio import loads

    text = log.text("/sim/scenario") if "/sim/scenario" in log.topics else None
    if not text:
        return 0.0
    try:
        s0 = float(loads(text, "/sim/scenario").get("mission", {}).get("start_chainage_m", 0.0))
    except (PipeodoError, TypeError, ValueError):
        return 0.0
    if s0:
        notes.append(f"chainage starts at {s0:g} m (the simulated scenario's mission.start_chainage_m)")
    return s0


def _json_default(o):
    import numpy as np

    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


# ------------------------------------------------------------------------------ sensor health
def _sensor_health(log, robot) -> tuple[dict, list[str]]:
    from pipeodo.services.io.stats import log_timing

    t = robot.topics
    plan = {
        "imu": ([t.imu], robot.imu.rate_hz),
        "camera": ([t.camera_visual, t.camera_profile], robot.camera.rate_hz),
        "lidar": ([t.lidar], robot.lidar.rate_hz),
        "encoders": ([t.can], None),
        "gps": ([t.gps], None),
    }
    present = [tp for tps, _ in plan.values() for tp in tps if tp in log.topics]
    timing = log_timing(log, present) if present else {}
    sensors: dict[str, dict] = {}
    missing: list[str] = []
    for name, (topics, expected) in plan.items():
        have = [tp for tp in topics if tp in log.topics]
        if not have:
            sensors[name] = {"verdict": "missing", "notes": [f"no {', '.join(topics)} in the log"]}
            missing.append(name)
            continue
        tm = timing[have[0]]
        notes: list[str] = []
        verdict = "ok"
        if name == "gps":
            n = sum(timing[tp].count for tp in have)
            if n < 2:
                verdict = "degraded"
                notes.append(f"{n} GPS marker(s); two (entry and one along the pipe) are needed to georeference")
            sensors[name] = {"verdict": verdict, "count": n, "notes": notes}
            continue
        if tm.count < 2:
            sensors[name] = {"verdict": "failed", "count": tm.count, "notes": [f"{tm.count} message(s) on {have[0]}"]}
            continue
        if expected and tm.rate_hz is not None and tm.rate_hz < 0.8 * expected:
            verdict = "degraded"
            notes.append(f"rate {tm.rate_hz:.1f} Hz, expected {expected:.1f} Hz")
        for tp in have:
            ti = timing[tp]
            if ti.n_gaps:  # a few lost frames are normal: degraded only when the data stop for 0.5 s
                if ti.max_gap_s is not None and ti.max_gap_s > 0.5:
                    verdict = "degraded"
                notes.append(f"{ti.n_gaps} gap(s) on {tp}, longest {ti.max_gap_s:.2f} s")
            if ti.n_backwards:
                verdict = "degraded"
                notes.append(f"{ti.n_backwards} time jump(s) backwards on {tp}")
        if name == "camera" and len(have) < 2:
            verdict = "degraded"
            notes.append("only " + have[0] + " in the log")
        sensors[name] = {"verdict": verdict, "rate_hz": tm.rate_hz, "expected_hz": expected, "count": tm.count, "notes": notes}
    return sensors, missing


def _merge_estimator_health(sensors: dict, est: dict) -> None:
    ivs = est.get("intervals") or []
    by_src: dict[str, list] = {}
    for iv in ivs:
        by_src.setdefault(str(iv.get("source", "")), []).append(iv)
    est["_intervals"] = [{"source": iv.get("source"), "start_s": iv.get("t0_s"), "end_s": iv.get("t1_s"), "cause": iv.get("cause")} for iv in ivs]
    for src, items in by_src.items():
        name = "encoders" if src in ("encoder", "can", "wheel", "wheel_odometry") or src.startswith("wheel") else ("imu" if src.startswith("imu") else None)
        if name and name in sensors and sensors[name]["verdict"] == "ok":
            sensors[name]["verdict"] = "degraded"
        if name and name in sensors:
            causes = sorted({str(i.get("cause")) for i in items})
            sensors[name].setdefault("notes", []).append(f"{len(items)} estimator interval(s): {', '.join(causes)}")
    # CAN decoder losses come from the check's own pass over the log (_pass_health)


# ------------------------------------------------------------------------------ trajectory
def _trajectory(log, out: Path, trajectory, ground_truth: bool, has_gt: bool, progress: bool, notes: list, sensors: str = None):
    """(trajectory or None, estimator summary or None, source) from the open RunLog ``log``."""
    from pipeodo.core.errors import PipeodoError
    from pipeodo.core.trajectory import read_tum
    from pipeodo.services.io.ground_truth import ground_truth_from_log

    if trajectory is not None:
        return read_tum(trajectory), None, f"file {trajectory}"
    if ground_truth:
        if not has_gt:
            notes.append("--ground-truth: the log has no /ground_truth/pose; running the estimator instead")
        else:
            return ground_truth_from_log(log), None, "ground truth (simulated log)"
    try:
        from pipeodo.app.pipeline import run_log

        est = run_log(log, out / "estimate", sensors=ESTIMATOR_SENSORS if sensors is None else sensors, progress=progress, write_bag=False)
        return read_tum(out / "estimate" / "trajectory.tum"), est, "ES-UKF estimate"
    except PipeodoError as exc:
        notes.append(f"estimator: {exc}")
        logger.warning("check: estimator failed: %s", exc)
        if has_gt:
            notes.append("falling back to the simulated ground truth for the map")
            return ground_truth_from_log(log), None, "ground truth (estimator failed)"
        return None, None, "none"


class _EncoderDistance:
    """Distance by encoder (metres) from the CAN frames fed one at a time: the tether if there
    is one, else the mean of the wheels."""

    def __init__(self, robot):
        from drivers.can.decode import EncoderDecoder, unwrap_ticks

        self._unwrap = unwrap_ticks
        self.decs = [EncoderDecoder(e) for e in robot.encoders]
        self.first: dict[str, int] = {}
        self.last: dict[str, int] = {}
        self.error_frames = 0

    def feed(self, frame) -> None:
        if frame.is_error:
            self.error_frames += 1
            return
        for d in self.decs:
            r = d.decode(frame)
            if r is None:
                continue
            name = d.cfg.name
            self.last[name] = self._unwrap(self.last.get(name), int(r.ticks), int(r.bits))
            self.first.setdefault(name, self.last[name])

    def health(self) -> dict:
        """Per encoder: frames seen, decoded, garbled, estimated lost (gaps in the expected rate);
        and the bus's error frames."""
        per = {d.cfg.name: d.stats.as_dict() if hasattr(d.stats, "as_dict") else dict(vars(d.stats)) for d in self.decs}
        return {"decoders": per, "error_frames": self.error_frames}

    def result(self) -> float | None:
        dist = {d.cfg.name: abs(self.last[d.cfg.name] - self.first[d.cfg.name]) * d.cfg.metres_per_tick for d in self.decs if d.cfg.name in self.last}
        if not dist:
            return None
        tethers = [dist[d.cfg.name] for d in self.decs if d.cfg.kind == "tether" and d.cfg.name in dist]
        vals = tethers or list(dist.values())
        return float(sum(vals) / len(vals))


class _ImuWatch:
    """IMU samples fed one at a time, checked in vectorised blocks: samples with an axis at
    its range (saturated: ``>= 0.999`` of ``gyro_range_rad_s`` / ``accel_range_m_s2``) and
    non-finite samples, with the log seconds of the saturated ones."""

    def __init__(self, cfg, start_ns: int, block: int = 4096):
        self.g_rng, self.a_rng = 0.999 * float(cfg.gyro_range_rad_s), 0.999 * float(cfg.accel_range_m_s2)
        self.start_ns, self.block = start_ns, block
        self._t: list[int] = []
        self._v: list = []
        self.n = self.n_saturated = self.n_nonfinite = 0
        self.saturated_t: list[float] = []

    def feed(self, m) -> None:
        self._t.append(m.t_ns)
        self._v.append((m.gyro_B, m.accel_B))
        if len(self._t) >= self.block:
            self.flush()

    def flush(self) -> None:
        import numpy as np

        if not self._t:
            return
        g = np.array([v[0] for v in self._v], dtype=np.float64)
        a = np.array([v[1] for v in self._v], dtype=np.float64)
        t = np.array(self._t, dtype=np.int64)
        bad = ~(np.isfinite(g).all(axis=1) & np.isfinite(a).all(axis=1))
        with np.errstate(invalid="ignore"):
            sat = (np.abs(g) >= self.g_rng).any(axis=1) | (np.abs(a) >= self.a_rng).any(axis=1)
        self.n += t.size
        self.n_nonfinite += int(bad.sum())
        self.n_saturated += int(sat.sum())
        self.saturated_t.extend(((t[sat] - self.start_ns) * 1e-9).tolist())
        self._t, self._v = [], []


# ------------------------------------------------------------------------------ camera pass
class _RingMaker:
    """One profiling frame -> laser ring (fast path: coarse scan at 2 px / 4 bins, algebraic
    fit; the ring pixels and the fit agree with the full path to ~0.02 mm on simulator frames)."""

    def __init__(self, robot, cam):
        import numpy as np

        from mapping.ring_triangulate import LaserPlane

        self.robot, self.cam = robot, cam
        self.plane = LaserPlane.from_config(robot.laser)
        self.T_BC = robot.camera.T_BC.matrix()
        self.rng = np.random.default_rng(0)

    def __call__(self, m):
        """(RingObservation, triangulated ring) or None when the frame has no usable ring."""
        from mapping.circle_fit import fit_ring_fast
        from mapping.profile_types import RingObservation
        from mapping.ring_extract import extract_ring
        from mapping.ring_triangulate import triangulate_ring
        from pipeodo.core.errors import PipeodoError

        try:
            px = extract_ring(m.decode(), (self.robot.camera.cx, self.robot.camera.cy), coarse_bin_step=4, coarse_step_px=2.0)
            if px.uv.shape[0] < 30:
                return None
            rp = triangulate_ring(px.uv, self.cam, self.plane, self.T_BC)
            fit = fit_ring_fast(rp.plane_xy, rng=self.rng)
        except PipeodoError:
            return None
        if fit is None:
            return None
        T = self.T_BC
        c_B = T[:3, :3] @ self.plane.from_plane(fit.centre_xy) + T[:3, 3]
        ring = RingObservation(m.t_ns, rp.points_B, c_B, fit.diameter_m, fit.ellipse.semi_major, fit.ellipse.semi_minor, fit.inlier_fraction)
        return ring, rp


def _log_pass(log, robot, traj, out: Path, stride: int, voxel_m: float, start_chainage_m: float, progress: bool, notes: list, missing: list, refine: bool = True, elbows=None, estimated: bool = False,
              anchor: bool = True) -> dict:
    """Pass over the log: CAN frames -> encoder distance; GPS fixes; visual frames -> fog
    monitor (every third, half-size grey decode) and ring-map colours; every ``stride``-th
    profiling frame -> laser ring -> profile + PLY (the coarse pass). Then, with ``refine``,
    defects are detected on the coarse profile and a second, full-rate pass reads only the
    time windows around them (:func:`mapping.defects.refinement_windows`) to size them
    (:func:`mapping.defects.refine_defects`): coarse-to-fine, so a short bump keeps its height.

    A visual frame is decoded in colour only when a ring needs its colours (half size).
    With ``anchor`` the written ring map is then registered on the pipe axis
    (:mod:`mapping.axis_anchor`, :func:`_anchor_map`)."""
    import numpy as np

    from mapping.defects import detect_defects, outside_elbows, refine_defects, refinement_windows
    from mapping.image_quality import HALF_SIZE_THRESHOLDS, ImageQualityMonitor, measure_jpeg_half
    from mapping.profile import ProfileBuilder, chainage_at, poses_at
    from mapping.ring_map import RingMapWriter
    from pipeodo.core import lie
    from pipeodo.core.camera import FisheyeCamera
    from pipeodo.core.types import CanFrame, GpsFix, ImageFrame, ImuSample

    res: dict = {"builder": None, "profile": None, "defects": None, "fogged": [], "n_profile": 0, "n_rings": 0, "n_refined": 0, "fixes": [], "encoder_m": None}
    enc = _EncoderDistance(robot) if "encoders" not in missing and robot.encoders else None
    types = set()
    if enc is not None:
        types.add(CanFrame)
    if "gps" not in missing:
        types.add(GpsFix)
    if "imu" not in missing:
        types.add(ImuSample)
    imu = None
    camera = "camera" not in missing
    if camera:
        types.add(ImageFrame)
    else:
        notes.append("no camera: no laser rings, so no diameter, OOR, defects or ring map")
    if not types:
        return res
    cam = FisheyeCamera.from_config(robot.camera) if camera else None
    make = _RingMaker(robot, cam) if camera else None
    T_BC = robot.camera.T_BC.matrix()
    R_CB, t_CB = T_BC[:3, :3].T, -T_BC[:3, :3].T @ T_BC[:3, 3]
    builder = ProfileBuilder(robot.pipe.nominal_diameter_m)
    monitor = ImageQualityMonitor(HALF_SIZE_THRESHOLDS)
    last_visual = None  # [frame, decoded image or None, scale]
    n_visual = 0
    n_fail = 0
    fail_t: list[float] = []  # log seconds of profiling frames without a usable ring
    n_tried = 0
    done: set[int] = set()
    writer = RingMapWriter(out / "ring_map.ply", voxel_m=voxel_m) if (traj is not None and camera) else None
    t_lo, t_hi = (traj.t_s[0], traj.t_s[-1]) if traj is not None else (0.0, -1.0)
    chain_pose = chainage_at(traj, traj.t_s, start_chainage_m, 0.1) if traj is not None else None

    def place(ring):
        t_s = ring.t_ns * 1e-9
        R, p = poses_at(traj, [t_s])
        return lie.se3_from_Rp(R[0], p[0]), float(np.interp(t_s, traj.t_s, chain_pose))

    bar = _bar(progress, "camera, CAN and GPS")
    k = 0
    k_last, s_last = -(10**9), -np.inf
    enc_last_map = None  # encoder distance at the last ring written to the map
    spacing_m = robot.pipe.nominal_diameter_m / 12.0
    start_ns, end_ns, dur = log.start_ns, log.end_ns, max(log.duration_s, 1e-9)
    if ImuSample in types:
        imu = _ImuWatch(robot.imu, start_ns)
    for m in log.messages(types=types):
        if isinstance(m, ImuSample):
            imu.feed(m)
            continue
        if isinstance(m, CanFrame):
            enc.feed(m)
            continue
        if isinstance(m, GpsFix):
            res["fixes"].append(m)
            continue
        if not isinstance(m, ImageFrame):
            continue
        if m.kind == "visual":
            if n_visual % 3 == 0:
                q = measure_jpeg_half(m.data)
                if q is not None:
                    monitor.update(m.t_ns, q)
            n_visual += 1
            last_visual = [m, None, 1.0]
            continue
        res["n_profile"] += 1
        k += 1
        if traj is None or not (t_lo <= m.t_ns * 1e-9 <= t_hi):
            continue
        # coarse rings by distance as well as by frame count: every ``stride``-th frame, or
        # sooner once the crawler has moved D/12 (a fast crawler keeps its ring spacing), and
        # at a stop (under D/48 moved) only every 8 ``stride``-th frame
        s_now = float(np.interp(m.t_ns * 1e-9, traj.t_s, chain_pose))
        moved, since = s_now - s_last, k - k_last
        if not (moved >= spacing_m or (since >= stride and moved >= 0.25 * spacing_m) or since >= 8 * stride):
            continue
        k_last, s_last = k, s_now
        if bar is not None:
            bar[0].update(bar[1], completed=100.0 * (m.t_ns - start_ns) * 1e-9 / dur)
        n_tried += 1
        done.add(m.t_ns)
        got = make(m)
        if got is None:
            n_fail += 1
            fail_t.append((m.t_ns - start_ns) * 1e-9)
            continue
        ring, rp = got
        T, s_body = place(ring)
        pts = builder.add(ring, T, s_body)
        res["n_rings"] += 1
        enc_now = enc.result() if enc is not None else None
        if writer is not None and (enc_now is None or enc_last_map is None or abs(enc_now - enc_last_map) >= 0.25 * spacing_m):
            # the map takes a ring only once the wheels have turned since the last one: at a stop
            # the rings repeat the same wall while the filter's pose may still move (a stop's
            # correction: 0.4 m back and 0.25 m up on the gas main), and the profile keeps them
            enc_last_map = enc_now
            rgb = None
            if last_visual is not None:
                if last_visual[1] is None:  # colours only: half-size JPEG decode (DCT scaling, ~3x faster)
                    last_visual[1], last_visual[2] = _decode_half(last_visual[0]), 0.5
                rgb = _colours(last_visual[1], cam, rp.points_B @ R_CB.T + t_CB, last_visual[2])
            writer.add(pts.points_W, pts.chainage_m, rgb, pts.deviation_m)
    if res["n_rings"] >= 3:
        coarse = builder.finish()
        defects = detect_defects(coarse)
        defects_all = defects
        if elbows:  # not refined: dropped from the report (mapping.defects.outside_elbows)
            defects = outside_elbows(defects, elbows, robot.pipe.nominal_diameter_m)[0]
        # lateral-only steps on an estimated trajectory are not reported (see _analyse): not refined
        floor = 0.005 * robot.pipe.nominal_diameter_m * 1e3
        to_refine = [d for d in defects if not (estimated and d.kind == "dislocation" and abs(d.diameter_step_mm or 0.0) < floor)]
        windows = refinement_windows(coarse, to_refine) if (refine and stride > 1) else []
        for a, b in windows:  # the fine pass: every profiling frame in the windows
            for m in log.messages(types={ImageFrame}, start_ns=a, end_ns=b):
                if m.kind != "profile" or m.t_ns in done or not (t_lo <= m.t_ns * 1e-9 <= t_hi):
                    continue
                got = make(m)
                if got is not None:
                    T, s_body = place(got[0])
                    builder.add(got[0], T, s_body)
                    res["n_refined"] += 1
        res["profile"] = builder.finish() if res["n_refined"] else coarse
        res["defects"] = refine_defects(res["profile"], defects, windows) if windows else defects
        res["refine_windows_s"] = [((a - start_ns) * 1e-9, (b - start_ns) * 1e-9) for a, b in windows]
    if writer is not None:
        res["ply_vertices"] = writer.close()
        res["ply"] = str(out / "ring_map.ply")
        if anchor and res.get("profile") is not None:
            res["axis_anchor"] = _anchor_map(out / "ring_map.ply", coarse, defects_all, elbows, robot.pipe.nominal_diameter_m)
    if bar is not None:
        bar[0].update(bar[1], completed=100.0)
        bar[0].stop()
    end_s = (end_ns - start_ns) * 1e-9
    for iv in monitor.intervals:
        a = (iv.start_ns - start_ns) * 1e-9
        b = ((iv.end_ns if iv.end_ns is not None else end_ns) - start_ns) * 1e-9
        res["fogged"].append({"source": "camera", "start_s": a, "end_s": min(b, end_s), "cause": f"fogged ({iv.cause})"})
    if enc is not None:
        res["encoder_m"] = enc.result()
        res["can_health"] = enc.health()
    if imu is not None:
        imu.flush()
        res["imu_health"] = {"samples": imu.n, "saturated": imu.n_saturated, "nonfinite": imu.n_nonfinite,
                             "saturated_intervals": _runs(imu.saturated_t, gap_s=0.5, min_len=1, source="imu", cause="IMU saturated")}
    if n_fail:
        notes.append(f"{n_fail} of {n_tried} profiling frame(s) without a usable laser ring")
        res["ring_lost"] = _runs(fail_t, gap_s=max(0.5, 3.0 * stride / robot.camera.rate_hz))
        res["ring_lost_fraction"] = n_fail / max(n_tried, 1)
    if res["n_rings"]:
        res["builder"] = builder
    elif traj is None and camera:
        notes.append("no trajectory: laser rings cannot be placed along the pipe")
    return res


def _bridge_bends(log, robot, traj, elbows, start_chainage_m: float):
    """The trajectory the rings are placed with: the estimate, with each elbow (its span widened
    by D + 0.3 m) bridged by dead reckoning on the encoder (:func:`mapping.bend_bridge.bridge_bends`:
    the filter corrects its vertical drift there in a second or two). Returns (trajectory,
    bridges as dicts for summary.json)."""
    import numpy as np

    from drivers.can.decode import EncoderDecoder, unwrap_ticks
    from mapping.bend_bridge import bridge_bends
    from mapping.profile import chainage_at
    from pipeodo.core.types import CanFrame

    enc = next((e for e in robot.encoders if e.kind == "tether"), robot.encoders[0])
    dec = EncoderDecoder(enc)
    t, d, last = [], [], None
    for m in log.messages(types={CanFrame}):
        if m.is_error:
            continue
        r = dec.decode(m)
        if r is None:
            continue
        last = unwrap_ticks(last, int(r.ticks), int(r.bits))
        if t and m.t_ns * 1e-9 <= t[-1]:
            continue
        t.append(m.t_ns * 1e-9)
        d.append(last * enc.metres_per_tick * enc.direction)
    if len(t) < 2:
        return traj, []
    ch = chainage_at(traj, traj.t_s, start_chainage_m, 0.1)
    D = robot.pipe.nominal_diameter_m
    spans = []
    for e in elbows:
        a, b = np.searchsorted(ch, [e.start_m - D - 0.3, e.end_m + D + 0.3])
        spans.append((traj.t_s[min(a, len(ch) - 1)], traj.t_s[min(b, len(ch) - 1)]))
    bridged, bridges = bridge_bends(traj, spans, np.asarray(t), np.asarray(d))
    out = []
    for br in bridges:
        e = min(elbows, key=lambda e: abs(float(np.interp(0.5 * (br.t0_s + br.t1_s), traj.t_s, ch)) - e.chainage_m))
        out.append({"elbow_chainage_m": e.chainage_m, "jump_mm": [1e3 * v for v in br.jump_W], "distance_m": br.distance_m})
    return bridged, out


def _anchor_map(ply: Path, coarse, defects, elbows, diameter_m: float) -> dict:
    """Move the written ring map's rings across the pipe onto a locally fitted pipe axis
    (:func:`mapping.axis_anchor.fit_axis_anchor` on the coarse rings' centres and body positions):
    dislocations with a diameter step and the axis steps the fit finds itself are kept as steps,
    elbows (widened by D) as registered, the trajectory's own jumps are taken out; returns the
    anchor's summary for summary.json."""
    from mapping.axis_anchor import fit_axis_anchor
    from mapping.ring_map import shift_ply

    floor_mm = 1e3 * 0.005 * diameter_m  # as _analyse: a diameter step confirms a dislocation
    breaks = [d.chainage_m for d in defects or () if d.kind == "dislocation" and abs(d.diameter_step_mm or 0.0) >= floor_mm]
    spans = [(e.start_m - diameter_m, e.end_m + diameter_m) for e in elbows or ()]
    anchor = fit_axis_anchor(coarse.chainage_m, coarse.centre_W, coarse.axis_W, coarse.p_WB, breaks, spans)
    if anchor.rings_moved:
        shift_ply(ply, anchor.at)
    return anchor.summary()


def _runs(t: list, gap_s: float, min_len: int = 3, source: str = "camera", cause: str = "laser ring lost") -> list[dict]:
    """Intervals of at least ``min_len`` times closer than ``gap_s`` to each other."""
    out, start, prev, n = [], None, None, 0
    for x in t:
        if prev is None or x - prev > gap_s:
            if start is not None and n >= min_len:
                out.append({"source": source, "start_s": start, "end_s": prev, "cause": cause})
            start, n = x, 0
        prev, n = x, n + 1
    if start is not None and n >= min_len:
        out.append({"source": source, "start_s": start, "end_s": prev, "cause": cause})
    return out


def _decode_half(frame):
    """A visual frame decoded at half size (JPEG DCT scaling); full size if that fails."""
    import cv2
    import numpy as np

    img = cv2.imdecode(np.frombuffer(frame.data, dtype=np.uint8), cv2.IMREAD_REDUCED_COLOR_2)
    return img if img is not None else frame.decode()


def _colours(img, cam, p_C, scale: float = 1.0):
    """BGR image -> (N, 3) RGB of the pixels where the points p_C (N, 3) project (grey outside);
    ``scale`` = image size / camera model size."""
    import numpy as np

    uv, ok = cam.project(p_C)
    uv = (uv + 0.5) * scale - 0.5
    h, w = img.shape[:2]
    u = np.clip(np.rint(uv[:, 0]).astype(np.int64), 0, w - 1)
    v = np.clip(np.rint(uv[:, 1]).astype(np.int64), 0, h - 1)
    inside = np.asarray(ok, dtype=bool) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    rgb = img[v, u, ::-1].copy()
    rgb[~inside] = 128
    return rgb


def _bar(enabled: bool, label: str):
    if not enabled:
        return None
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    p = Progress(TextColumn(f"check: {label}"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"), TimeElapsedColumn(), transient=True)
    p.start()
    return p, p.add_task(label, total=100.0)


# ------------------------------------------------------------------------------ analysis and exports
def _analyse(log_path, robot, traj, rings: dict, out: Path, start_chainage_m: float, notes: list, blind=(), estimated: bool = False) -> dict:
    import numpy as np

    from mapping.defects import detect_defects, outside_elbows
    from mapping.elbows import ElbowParams, detect_elbows, path_on_chainage
    from mapping.georef import GeorefError, georef_from_trajectory, to_geojson, write_frames_csv, write_geojson

    D = robot.pipe.nominal_diameter_m
    s: dict = {
        "nominal_diameter_mm": D * 1e3,
        "diameter_tolerance_mm": robot.pipe.mismatch_tolerance_m * 1e3,
        "diameter_mm": None,
        "elbows": None,
        "defects": None,
        "georef": None,
        "outputs": {},
        "_path_length_m": 0.0,
    }
    s["_arrays"] = {}
    path_s = path_p = None
    if traj is not None:
        from mapping.profile import chainage_at

        # measured as the chainage is (positions thinned to 0.1 m): summing every 200-Hz position
        # step counts the estimate's jitter as distance (gas main: 156.4 m for a 150.7 m run)
        ends = chainage_at(traj, traj.t_s[[0, -1]], 0.0, 0.1)
        s["_path_length_m"] = float(ends[1] - ends[0])
        elbows = detect_elbows(traj, start_chainage_m, ElbowParams(diameter_m=D))
        s["elbows"] = [e.to_dict() for e in elbows]
        path_s, path_p = path_on_chainage(traj, start_chainage_m, 0.05)
    prof = rings.get("profile")
    if prof is None and rings.get("builder") is not None:
        prof = rings["builder"].finish()
    if prof is not None:
        defects = rings.get("defects")
        if defects is None:
            defects = detect_defects(prof)
        defects, in_bends = outside_elbows(defects, s["elbows"] or [], D)
        if in_bends:
            notes.append(f"{len(in_bends)} ring anomal{'y' if len(in_bends) == 1 else 'ies'} inside elbows not assessed (the rings are not cross-sections there)")
        defects, in_fog = outside_elbows(defects, list(blind), D)  # same test: chainage spans widened by D
        if estimated:
            # a lateral step of the ring centres in W with no diameter step: on an estimated
            # trajectory the estimate's own lateral jumps look the same (seen on a clear 127 s
            # gas-main stretch: 3-7 mm "offsets" where the truth has none), so these are noted only
            floor_mm = 1e3 * 0.005 * D
            lateral = [d for d in defects if d.kind == "dislocation" and abs(d.diameter_step_mm or 0.0) < floor_mm]
            if lateral:
                defects = [d for d in defects if d not in lateral]
                notes.append(f"{len(lateral)} lateral axis step(s) without a diameter step not reported (unconfirmed on an estimated trajectory): "
                             + ", ".join(f"{d.lateral_offset_mm:.1f} mm at {d.chainage_m:.2f} m" for d in lateral if d.lateral_offset_mm is not None))
        if in_fog:
            notes.append(_not_assessed_note(in_fog, "in fogged / laser-lost stretches"))
            s["not_assessed"] = [d.to_dict() for d in in_fog]
        s["defects"] = [d.to_dict() for d in defects]
        s["diameter_mm"] = prof.median_diameter_m() * 1e3
        s["ovality_pct"] = float(np.nanmedian(prof.ovality_pct))
        s["oor_max_pct"] = float(np.nanmax(prof.oor_max_pct))
        s["rings"] = len(prof)
        mism = abs(s["diameter_mm"] - s["nominal_diameter_mm"]) > s["diameter_tolerance_mm"]
        s["diameter_mismatch"] = bool(mism)
        s["measured_diameter_in"] = s["diameter_mm"] / 25.4
        s["nominal_diameter_in"] = s["nominal_diameter_mm"] / 25.4
    if rings.get("ply"):
        s["outputs"]["ply"] = rings["ply"]
    # georeference from the GPS markers
    fixes = rings.get("fixes") or []
    geo = None
    if traj is not None and fixes:
        try:
            # the entry marker is surveyed at the pipe entry: chainage 0
            geo = georef_from_trajectory(traj, fixes, entry_chainage_m=0.0, start_chainage_m=start_chainage_m)
            s["georef"] = geo.to_dict()
        except GeorefError as exc:
            notes.append(str(exc))
    elif traj is not None:
        notes.append("no GPS markers: not georeferenced (GeoJSON not written; CSV without latitude/longitude)")
    if geo is not None and path_s is not None:
        gj = to_geojson(geo, path_s, path_p, s["defects"] or [], s["elbows"] or [], properties={"log": str(log_path)})
        s["outputs"]["geojson"] = str(write_geojson(out / "run.geojson", gj))
    if prof is not None:
        lat = lon = None
        if geo is not None:
            lat, lon, _ = geo.W_to_geodetic(prof.centre_W)
        s["outputs"]["csv"] = str(
            write_frames_csv(out / "frames.csv", prof.t_ns, prof.chainage_m, prof.oor_max_pct, prof.diameter_m * 1e3, lat, lon, prof.ovality_pct)
        )
    s["_arrays"] = {"profile": prof, "path_s": path_s, "path_p": path_p, "geo": geo}
    return s


def _not_assessed_note(items: list, where: str, listed: int = 3) -> str:
    """One line for the operator: up to ``listed`` anomalies by name, else their count, span and
    the largest (the whole list is in summary.json ``not_assessed``)."""
    n = len(items)
    head = f"{n} ring anomal{'y' if n == 1 else 'ies'} {where} not assessed"
    if n <= listed:
        return head + ": " + ", ".join(f"{d.kind} {d.size_mm:.1f} mm at {d.chainage_m:.2f} m" for d in items)
    big = max(items, key=lambda d: d.size_mm)
    lo, hi = min(d.chainage_m for d in items), max(d.chainage_m for d in items)
    return head + f" ({lo:.2f}-{hi:.2f} m; largest {big.kind} {big.size_mm:.1f} mm at {big.chainage_m:.2f} m; all in summary.json not_assessed)"


def _report(summary: dict, out: Path) -> None:
    import numpy as np

    from pipeodo.services.report.html import render_report
    from pipeodo.services.report.plots import plot_diameter_oor, plot_oor_heatmap, plot_plan_elevation

    arr = summary.pop("_arrays", {}) or {}
    prof, path_s, path_p, geo = arr.get("profile"), arr.get("path_s"), arr.get("path_p"), arr.get("geo")
    plots = {}
    if path_s is not None and len(path_s) >= 2:
        p = geo.W_to_ENU(path_p) if geo is not None else path_p
        plots["Plan and elevation of the path"] = plot_plan_elevation(
            out / "path.png", path_s, p, summary.get("elbows") or [], summary.get("defects") or [], frame="ENU at the entry" if geo is not None else "local frame W"
        )
    else:
        plots["Plan and elevation of the path"] = None
    if prof is not None:
        plots["Diameter and out-of-roundness along the pipe"] = plot_diameter_oor(
            out / "diameter.png", prof.chainage_m, prof.diameter_m * 1e3, summary["nominal_diameter_mm"], prof.ovality_pct, prof.oor_max_pct,
            summary.get("defects") or [], summary.get("diameter_tolerance_mm", 25.4),
            [(iv["start_chainage_m"], iv["end_chainage_m"], "camera fogged" if iv["cause"].startswith("fogged") else "laser ring lost")
             for iv in summary.get("intervals") or [] if iv.get("source") == "camera" and "start_chainage_m" in iv],
        )
        plots["Unrolled pipe: out-of-roundness map"] = plot_oor_heatmap(
            out / "oor_map.png", prof.chainage_m, np.degrees(prof.sector_angle_rad), prof.oor_grid_pct, summary.get("defects") or []
        )
    else:
        plots["Diameter and out-of-roundness along the pipe"] = None
        plots["Unrolled pipe: out-of-roundness map"] = None
    summary["outputs"]["report"] = str(out / "report.html")
    summary["outputs"]["summary"] = str(out / "summary.json")
    render_report(summary, plots, out / "report.html")


def _print_summary(console, s: dict) -> None:
    fused = f" fusing {', '.join(s['estimator_sensors'])}" if s.get("estimator_sensors") else ""
    console.print(f"[bold]pipeodo check[/] {s['log']}  ({s['duration_s']:.1f} s, trajectory: {s['trajectory_source']}{fused})")
    for name, v in s["sensors"].items():
        colour = {"ok": "green", "degraded": "yellow", "failed": "red", "missing": "bright_black"}.get(v["verdict"], "white")
        notes = "; ".join(v.get("notes") or [])
        console.print(f"  {name:9s} [{colour}]{v['verdict'].upper():9s}[/] {notes}")
    d = s["distance"]
    for label, key in (("encoder", "encoder_m"), ("estimate", "estimate_m")):
        if d.get(key) is not None:
            console.print(f"  distance by {label}: {d[key]:.2f} m ({d[key] / M_PER_FT:.1f} ft)")
    if s.get("diameter_mm") is not None:
        line = f"  diameter {s['diameter_mm']:.1f} mm ({s['diameter_mm'] / 25.4:.1f} in), records {s['nominal_diameter_mm']:.1f} mm ({s['nominal_diameter_mm'] / 25.4:.1f} in)"
        console.print(("[bold red]" + line + "  MISMATCH[/]") if s.get("diameter_mismatch") else line)
    for e in s.get("elbows") or []:
        console.print(f"  elbow {e['angle_deg']:.1f} deg at {e['chainage_m']:.2f} m ({e['chainage_m'] / M_PER_FT:.1f} ft)")
    for df in s.get("defects") or []:
        console.print(f"  {df['kind']} {df['size_mm']:.1f} mm at {df['chainage_m']:.2f} m ({df['chainage_m'] / M_PER_FT:.1f} ft)")
    for iv in s.get("intervals") or []:
        where = ""
        if iv.get("start_chainage_m") is not None:
            a, b = iv["start_chainage_m"], iv["end_chainage_m"]
            where = f", {a:.2f}-{b:.2f} m ({a / M_PER_FT:.1f}-{b / M_PER_FT:.1f} ft)"
        t = "-".join(f"{x:.1f}" if isinstance(x, (int, float)) else "?" for x in (iv.get("start_s"), iv.get("end_s")))
        console.print(f"  [yellow]{iv.get('source', '')}[/] {iv.get('cause', '')}: {t} s{where}")
    for n in s.get("notes") or []:
        console.print(f"  [bright_black]{n}[/]")
    console.print(f"  report: {s['outputs'].get('report')}")
