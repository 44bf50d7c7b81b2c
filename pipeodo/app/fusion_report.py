"""What a run fused, honestly: configured models against those with accepted updates.

A model counts as fused when it had at least one accepted update (the estimator's ``fused``
counts per model); one that was configured but never fused is listed with the reason. The speed
sensors are listed as the log has them (CAN encoders: frames that decode into readings; wheel
odometry: messages on its topic) and as fused. summary.json ``fusion`` (docs/plausibility.md).
"""

from __future__ import annotations

from pipeodo.app.plausibility import fused_speed_models


def speed_sensors_in_log(robot, topics: dict, can_readings: int | None = None) -> list[str]:
    """The speed sensors a log has: ``encoder`` when its CAN topic has messages (and, when
    ``can_readings`` is given, some decoded into readings), ``wheel_odometry`` when its topic has messages."""
    t = robot.topics
    out = []
    can = topics.get(t.can)
    if can is not None and getattr(can, "count", 1) > 0 and robot.encoders and (can_readings is None or can_readings):
        out.append("encoder")
    wo = topics.get(t.wheel_odometry)
    if wo is not None and getattr(wo, "count", 1) > 0:
        out.append("wheel_odometry")
    return out


def fusion_report(robot, configured, fused_counts: dict[str, int], received: dict[str, int], topics: dict,
                  can_readings: int, initialised: bool) -> dict:
    """``{"configured", "fused", "not_fused": {model: reason}, "speed_sensors": {"in_log", "fused"}}``.

    ``configured``: the session plan's sensor names; ``fused_counts``: accepted updates per model
    (``encoder:wheel``, ``zupt``, ...); ``received``: messages per source the estimator took in."""
    fused = sorted(k for k, n in fused_counts.items() if n > 0)
    if initialised:
        fused = ["imu", *fused]
    base = {k.split(":")[0] for k in fused}
    in_log = speed_sensors_in_log(robot, topics, can_readings)
    not_fused = {}
    for name in sorted(set(configured) - {"imu"} - base):
        not_fused[name] = _why_not(name, robot, topics, can_readings, received)
    return {
        "configured": sorted(configured),
        "fused": fused,
        "not_fused": not_fused,
        "speed_sensors": {"in_log": in_log, "fused": fused_speed_models(fused_counts)},
    }


def _why_not(name: str, robot, topics: dict, can_readings: int, received: dict[str, int]) -> str:
    t = robot.topics
    if name == "encoder":
        if t.can not in topics:
            return f"no {t.can} in the log"
        if not can_readings:
            return f"no CAN frame on {t.can} decoded into an encoder reading (check [[encoders]])"
    if name == "wheel_odometry":
        if t.wheel_odometry not in topics:
            return f"no {t.wheel_odometry} in the log"
        if not received.get("wheel_odometry"):
            return f"no message of {t.wheel_odometry} reached the estimator"
    return "no accepted update"


def fusion_line(fusion: dict) -> str:
    """One printout line: fused, and what was configured but not fused with why."""
    line = "fused: " + (", ".join(fusion["fused"]) or "nothing")
    sp = fusion["speed_sensors"]
    line += f"; speed sensors in the log: {', '.join(sp['in_log']) or 'none'}"
    if fusion["not_fused"]:
        line += "; not fused: " + ", ".join(f"{k} ({v})" for k, v in fusion["not_fused"].items())
    return line
