"""Sensor verdicts: from the log's stamps, from the estimator's intervals, from the log pass."""

from __future__ import annotations

from pipeodo.app.check.result import HealthInterval, SensorVerdict
from pipeodo.app.check.thresholds import (
    MAX_CAN_ERROR_FRAME_FRACTION,
    MAX_CAN_GARBLED_FRACTION,
    MAX_CAN_LOST_FRACTION,
    MAX_RING_LOST_FRACTION,
)
from pipeodo.app.check.watch import CanHealth, ImuHealth, TwistHealth
from pipeodo.core.health_config import SourceMonitorConfig
from pipeodo.services.io.stats import TopicTiming, log_timing


def stamp_health(log, robot) -> tuple[dict[str, SensorVerdict], list[str]]:
    """({sensor: verdict} in the order imu, camera, lidar, encoders, wheel_odometry, gps; the missing
    sensors) from the stamps of the open RunLog ``log``: rate against the configured rate, gaps, time
    jumps. The wheel-odometry row is there when its topic is, or when the log has no CAN topic either."""
    t = robot.topics
    plan = {
        "imu": ([t.imu], robot.imu.rate_hz),
        "camera": ([t.camera_visual, t.camera_profile], robot.camera.rate_hz),
        "lidar": ([t.lidar], robot.lidar.rate_hz),
        "encoders": ([t.can], None),
        "wheel_odometry": ([t.wheel_odometry], robot.wheel_odometry.rate_hz),
        "gps": ([t.gps], None),
    }
    if t.wheel_odometry not in log.topics and t.can in log.topics:
        del plan["wheel_odometry"]  # a robot on CAN encoders without wheel odometry: no row, not "missing"
    present = [tp for tps, _ in plan.values() for tp in tps if tp in log.topics]
    timing = log_timing(log, present) if present else {}
    sensors: dict[str, SensorVerdict] = {}
    missing: list[str] = []
    for name, (topics, expected) in plan.items():
        have = [tp for tp in topics if tp in log.topics]
        if not have:
            sensors[name] = SensorVerdict("missing", [f"no {', '.join(topics)} in the log"])
            missing.append(name)
        elif name == "gps":
            sensors[name] = _gps_verdict(sum(timing[tp].count for tp in have))
        else:
            sensors[name] = _stream_verdict(name, have, timing, expected, robot.health.check)
    return sensors, missing


def _gps_verdict(n: int) -> SensorVerdict:
    if n < 2:
        return SensorVerdict(
            "degraded", [f"{n} GPS marker(s); two (entry and one along the pipe) are needed to georeference"], count=n
        )
    return SensorVerdict("ok", [], count=n)


def _stream_verdict(
    name: str, have: list[str], timing: dict[str, TopicTiming], expected: float | None, cfg: SourceMonitorConfig
) -> SensorVerdict:
    """Thresholds: the robot's ``[health.check]`` (rate_min_fraction; gap_min_s: a stream is degraded
    only when its data stop for longer, a few lost frames are normal)."""
    tm = timing[have[0]]
    if tm.count < 2:
        return SensorVerdict("failed", [f"{tm.count} message(s) on {have[0]}"], count=tm.count)
    notes: list[str] = []
    verdict = "ok"
    if expected and tm.rate_hz is not None and tm.rate_hz < cfg.rate_min_fraction * expected:
        verdict = "degraded"
        notes.append(f"rate {tm.rate_hz:.1f} Hz, expected {expected:.1f} Hz")
    for tp in have:
        ti = timing[tp]
        if ti.n_gaps:  # a few lost frames are normal: degraded only when the data stop for gap_min_s
            if ti.max_gap_s is not None and ti.max_gap_s > cfg.gap_min_s:
                verdict = "degraded"
            notes.append(f"{ti.n_gaps} gap(s) on {tp}, longest {ti.max_gap_s:.2f} s")
        if ti.n_backwards:
            verdict = "degraded"
            notes.append(f"{ti.n_backwards} time jump(s) backwards on {tp}")
    if name == "camera" and len(have) < 2:
        verdict = "degraded"
        notes.append("only " + have[0] + " in the log")
    return SensorVerdict(verdict, notes, count=tm.count, timed=True, rate_hz=tm.rate_hz, expected_hz=expected)


def _sensor_of_source(src: str) -> str | None:
    """The check's sensor an estimator interval's source belongs to."""
    if src.startswith("wheel_odometry") or src.startswith("twist"):
        return "wheel_odometry"
    if src in ("encoder", "can", "wheel") or src.startswith("wheel"):
        return "encoders"
    return "imu" if src.startswith("imu") else None


def estimator_intervals(sensors: dict[str, SensorVerdict], est_summary: dict) -> list[HealthInterval]:
    """The estimator's health intervals (its summary's ``intervals``) as the check's; each
    sensor with one is degraded with a note of the causes. CAN decoder losses come from the
    check's own pass over the log (:func:`apply_pass_health`)."""
    ivs = est_summary.get("intervals") or []
    by_src: dict[str, list] = {}
    for iv in ivs:
        by_src.setdefault(str(iv.get("source", "")), []).append(iv)
    for src, items in by_src.items():
        name = _sensor_of_source(src)
        if name and name in sensors:
            sv = sensors[name]
            causes = sorted({str(i.get("cause")) for i in items})
            sv.degrade(f"{len(items)} estimator interval(s): {', '.join(causes)}")
    return [HealthInterval(iv.get("source"), iv.get("t0_s"), iv.get("t1_s"), iv.get("cause")) for iv in ivs]


def apply_pass_health(
    sensors: dict[str, SensorVerdict],
    fogged: list[HealthInterval],
    ring_lost_fraction: float,
    can: CanHealth | None,
    imu: ImuHealth | None,
    twist: TwistHealth | None = None,
) -> None:
    """Verdicts from the log pass: camera (fogged intervals, laser ring lost), encoders (lost,
    garbled and error frames), IMU (saturation, NaN/inf), wheel odometry (NaN/inf, stuck)."""
    cam = sensors.get("camera")
    if cam is not None and cam.verdict != "missing":
        _camera_health(cam, fogged, ring_lost_fraction)
    enc = sensors.get("encoders")
    if enc is not None and can is not None:
        _encoder_health(enc, can)
    sv = sensors.get("imu")
    if sv is not None and imu is not None:
        sv.saturated_samples, sv.nonfinite_samples = imu.saturated, imu.nonfinite
        if imu.saturated:
            sv.degrade(f"{imu.saturated} saturated sample(s) in {len(imu.saturated_intervals)} interval(s)")
        if imu.nonfinite:
            sv.degrade(f"{imu.nonfinite} NaN/inf sample(s)")
        if imu.stuck_intervals:
            sv.degrade(f"stuck {', '.join(f'{iv.source} {_span_text(iv)}' for iv in imu.stuck_intervals)}")
    wo = sensors.get("wheel_odometry")
    if wo is not None and twist is not None:
        wo.nonfinite_samples = twist.nonfinite
        if twist.nonfinite:
            wo.degrade(f"{twist.nonfinite} NaN/inf message(s)")
        if twist.stuck_intervals:
            wo.degrade(f"stuck (a non-zero twist repeated) {', '.join(_span_text(iv) for iv in twist.stuck_intervals)}")


def _camera_health(cam: SensorVerdict, fogged: list[HealthInterval], ring_lost_fraction: float) -> None:
    if ring_lost_fraction > MAX_RING_LOST_FRACTION:
        cam.degrade(f"laser ring lost in {100 * ring_lost_fraction:.0f} % of profiling frames")
    if fogged:
        cam.degrade("fogged " + ", ".join(_span_text(iv) for iv in fogged))
    cam.fogged_intervals = fogged


def _span_text(iv: HealthInterval) -> str:
    text = f"{iv.start_s:.1f}-{iv.end_s:.1f} s"
    if iv.start_chainage_m is not None:
        text += f" ({iv.start_chainage_m:.1f}-{iv.end_chainage_m:.1f} m)"
    return text


def _encoder_health(enc: SensorVerdict, can: CanHealth) -> None:
    enc.decoders, enc.error_frames = can.decoders, can.error_frames
    total = 0
    for name, st in can.decoders.items():
        lost, garb = int(st.get("missing", 0)), int(st.get("garbage", 0))
        n_exp = int(st.get("decoded", 0)) + lost + garb
        total += n_exp
        frac = lost / max(n_exp, 1)
        note = f"{name}: {lost} of {n_exp} frames lost ({100 * frac:.1f} %), {garb} garbled"
        if frac > MAX_CAN_LOST_FRACTION or garb > MAX_CAN_GARBLED_FRACTION * max(n_exp, 1):
            enc.degrade(note)
        else:
            enc.notes.append(note)
    if can.error_frames:
        note = f"{can.error_frames} CAN error frame(s)"
        if can.error_frames > MAX_CAN_ERROR_FRAME_FRACTION * max(total, 1):
            enc.degrade(note)
        else:
            enc.notes.append(note)
