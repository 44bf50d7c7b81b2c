"""Simulator scenarios: one TOML file with [mission], [environment], [robot] and [crawler].

The format is documented in docs/scenarios.md (write new scenarios from there). Every table
forbids unknown keys, so a misspelt key is a :class:`~pipeodo.core.errors.ConfigError` that names
the file and the key. ``[robot]`` is a full or partial robot description merged over the
:mod:`pipeodo.core.config` defaults (it describes what the robot *believes*, e.g. the pipe records);
``[environment]`` is the true world.

Use :func:`load_scenario` with a shipped name (``list_scenarios()``) or a TOML path.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from pipeodo.core import tomlio
from pipeodo.core.config import RobotDescription, robot_from_dict
from pipeodo.core.errors import ConfigError
from pipeodo.services.sim.scenario_files import (  # noqa: F401 - list_* and the directories are public here too
    ROBOT_DIR,
    SCENARIO_DIR,
    scenario_path,
    list_robots,
    list_scenarios,
    load_robot_base,
    merge_base,
)


Pos = Annotated[float, Field(gt=0)]
NonNeg = Annotated[float, Field(ge=0)]
Fraction = Annotated[float, Field(ge=0, le=1)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


# --------------------------------------------------------------------------------------
# [mission]
# --------------------------------------------------------------------------------------
class Stop(_Strict):
    """The crawler stops when its chainage reaches ``at_m`` and waits ``duration_s``."""

    at_m: NonNeg
    duration_s: Pos


class Mission(_Strict):
    """Speed profile along the pipe. Chainage = centreline arc length from the entry."""

    distance_m: Pos | None = None  # None: drive to 1 m before the end of the network
    duration_s: Pos | None = None  # None: until the profile ends (incl. end_rest_s)
    start_chainage_m: NonNeg = 0.5
    cruise_speed_m_s: Annotated[float, Field(gt=0, le=3.0)] = 0.15
    accel_limit_m_s2: Annotated[float, Field(gt=0, le=5.0)] = 0.1
    start_rest_s: NonNeg = 2.0  # standing still at the start (static IMU initialisation)
    start_speed_m_s: Annotated[float, Field(ge=0, le=3.0)] = 0.0  # > 0: already moving at t = 0 (no start rest)
    end_rest_s: NonNeg = 1.0
    stops: list[Stop] = Field(default_factory=list)
    direction: Literal["forward", "reverse"] = "forward"  # reverse: drives toward the entry, backwards

    @model_validator(mode="after")
    def _moving_start(self) -> "Mission":
        if self.start_speed_m_s > 0:
            if "start_rest_s" in self.model_fields_set and self.start_rest_s > 0:
                raise ValueError(f"start_speed_m_s = {self.start_speed_m_s} is a moving start: start_rest_s must be 0")
            if self.start_speed_m_s > self.cruise_speed_m_s:
                raise ValueError(f"start_speed_m_s ({self.start_speed_m_s}) must not exceed cruise_speed_m_s "
                                 f"({self.cruise_speed_m_s})")
        return self


# --------------------------------------------------------------------------------------
# [environment]
# --------------------------------------------------------------------------------------
class Segment(_Strict):
    """One piece of the pipe network, in order from the entry.

    straight: ``length_m``. elbow: ``angle_deg``, ``bend_radius_D`` (bend radius in pipe
    diameters), ``plane_deg`` (direction of the bend about the tangent, measured from the
    pipe frame's column 1 toward column 2: 0 = toward +y (left at the entry), 90 = up,
    -90 = down). reducer: ``length_m`` and the outlet ``diameter_m`` (a straight cone).
    turn (ground paths only): ``angle_deg``, ``radius_m``, ``direction`` left / right; it becomes
    a level elbow of bend radius ``radius_m`` (see :func:`ground_segments`).
    """

    kind: Literal["straight", "elbow", "reducer", "turn"]
    length_m: Pos | None = None
    angle_deg: Annotated[float, Field(gt=0, le=180)] | None = None
    bend_radius_D: Annotated[float, Field(ge=1.0)] = 1.5
    plane_deg: float = 0.0
    diameter_m: Pos | None = None
    radius_m: Pos | None = None
    direction: Literal["left", "right"] = "left"

    @model_validator(mode="after")
    def _complete(self) -> "Segment":
        if self.kind in ("straight", "reducer") and self.length_m is None:
            raise ValueError(f"a {self.kind} segment needs length_m")
        if self.kind in ("elbow", "turn") and self.angle_deg is None:
            raise ValueError(f"an {self.kind} segment needs angle_deg")
        if (self.kind == "turn") != (self.radius_m is not None):
            raise ValueError("radius_m is for turns, and a turn needs it (its radius in metres)")
        if self.kind == "reducer" and self.diameter_m is None:
            raise ValueError("a reducer segment needs diameter_m (the outlet diameter)")
        if self.kind != "reducer" and self.diameter_m is not None:
            raise ValueError(f"diameter_m is only for reducers (a {self.kind} keeps the diameter)")
        return self


class Dislocation(_Strict):
    """Joint dislocation: from ``at_m`` on, over ``length_m`` (the displaced pipe section),
    the diameter is ``diameter_step_m`` larger and the section's axis is offset by
    ``offset_m`` toward ``offset_angle_deg`` (pipe angle phi). Edges are ``edge_m`` wide."""

    kind: Literal["dislocation"]
    at_m: NonNeg
    diameter_step_m: float = 0.0
    offset_m: NonNeg = 0.0
    offset_angle_deg: float = -90.0
    length_m: Pos = 3.66
    edge_m: Pos = 0.004


class Bump(_Strict):
    """Inward bump (e.g. a deposit or tuberculation): raised-cosine in chainage and angle,
    centred at (``at_m``, ``angle_deg``), peak ``height_m`` inward."""

    kind: Literal["bump"]
    at_m: NonNeg
    height_m: Pos
    angle_deg: float = -90.0
    angular_width_deg: Annotated[float, Field(gt=0, le=360)] = 60.0
    length_m: Pos = 0.1


class Dent(_Strict):
    """Dent: a broad, shallow inward deformation (same raised-cosine shape as a bump)."""

    kind: Literal["dent"]
    at_m: NonNeg
    depth_m: Pos
    angle_deg: float = 90.0
    angular_width_deg: Annotated[float, Field(gt=0, le=360)] = 90.0
    length_m: Pos = 0.3


class Crack(_Strict):
    """Crack: a groove ``width_m`` wide and ``depth_m`` deep (outward) with inward lips of
    ``lip_height_m`` beside it, dark in the texture. circumferential: at chainage ``at_m``
    over ``angular_extent_deg`` centred at ``angle_deg``; longitudinal: at ``angle_deg`` from
    ``at_m`` over ``length_m``."""

    kind: Literal["crack"]
    at_m: NonNeg
    orientation: Literal["circumferential", "longitudinal"] = "circumferential"
    angle_deg: float = 90.0
    angular_extent_deg: Annotated[float, Field(gt=0, le=360)] = 120.0
    length_m: Pos = 0.5
    width_m: Pos = 0.003
    depth_m: NonNeg = 0.002
    lip_height_m: NonNeg = 0.002


Defect = Annotated[Union[Dislocation, Bump, Dent, Crack], Field(discriminator="kind")]


class Ovality(_Strict):
    """Out-of-roundness ``percent`` = (Dmax - Dmin) / D * 100, major axis at
    ``orientation_deg`` (pipe angle phi), over chainage [start_m, end_m] (end None: to the end)."""

    percent: Annotated[float, Field(ge=0, le=30)] = 0.0
    orientation_deg: float = 0.0
    start_m: NonNeg = 0.0
    end_m: NonNeg | None = None


class WaterInterval(_Strict):
    start_m: NonNeg
    end_m: NonNeg
    depth_m: Pos  # at the invert

    @model_validator(mode="after")
    def _order(self) -> "WaterInterval":
        if self.end_m <= self.start_m:
            raise ValueError(f"end_m ({self.end_m}) must exceed start_m ({self.start_m})")
        return self


class Water(_Strict):
    """Standing water: depth above the invert over chainage intervals, ramped over ``ramp_m``."""

    intervals: list[WaterInterval] = Field(default_factory=list)
    ramp_m: Pos = 0.5


class Fog(_Strict):
    """Lens fogging / humid air: active over [t_start_s, t_end_s] or over the chainage
    interval [start_m, end_m] (give one pair), ramped over ``ramp_s`` / ``ramp_m``."""

    t_start_s: NonNeg | None = None
    t_end_s: NonNeg | None = None
    start_m: NonNeg | None = None
    end_m: NonNeg | None = None
    contrast_loss: Fraction = 0.6
    blur_px: NonNeg = 3.0
    ramp_s: NonNeg = 2.0
    ramp_m: NonNeg = 0.5

    @model_validator(mode="after")
    def _one_interval(self) -> "Fog":
        by_t = self.t_start_s is not None or self.t_end_s is not None
        by_s = self.start_m is not None or self.end_m is not None
        if by_t == by_s:
            raise ValueError("give either t_start_s and t_end_s, or start_m and end_m")
        lo, hi = (self.t_start_s, self.t_end_s) if by_t else (self.start_m, self.end_m)
        if lo is None or hi is None or hi <= lo:
            raise ValueError(f"fog interval needs start < end (got {lo}, {hi})")
        return self


class Lighting(_Strict):
    """LED power (1 = reference exposure at 0.15 m) and daylight at the open pipe ends."""

    led_power: Pos = 1.0
    ambient_at_ends: NonNeg = 0.3  # fraction of full scale on a white wall at the opening
    ambient_decay_m: Pos = 1.5


class Georef(_Strict):
    """World frame W = local ENU (x east, y north, z up) with its origin at the entry
    centreline point, which lies at (latitude_deg, longitude_deg, altitude_m).
    ``azimuth_deg`` (clockwise from north) is the direction of the first segment;
    the second GPS marker is taken above chainage ``marker_chainage_m``."""

    latitude_deg: Annotated[float, Field(ge=-90, le=90)] = 52.2297
    longitude_deg: Annotated[float, Field(ge=-180, le=180)] = 21.0122
    altitude_m: float = 100.0
    azimuth_deg: float = 90.0
    marker_chainage_m: NonNeg | None = None  # None: the mission's last chainage


Material = Literal["cast_iron", "steel", "concrete", "painted", "pvc"]


class Environment(_Strict):
    """The true world. ``kind = "ground"``: a robot driving on flat ground (no walls: no camera or
    LiDAR); ``segments`` are straights and turns, ``diameter_m`` only bounds the turn radius."""

    kind: Literal["pipe", "ground"] = "pipe"
    diameter_m: Pos = 0.3048  # true inner diameter at the entry
    material: Material = "cast_iron"
    slope_deg: Annotated[float, Field(ge=-60, le=60)] = 0.0  # pitch of the first segment, + up
    joint_spacing_m: Pos = 3.66  # pipe section length (joint rings, texture changes)
    texture_contrast: Annotated[float, Field(ge=0, le=3)] = 1.0
    segments: list[Segment] = Field(min_length=1)
    defects: list[Defect] = Field(default_factory=list)
    ovality: Ovality = Ovality()
    water: Water = Water()
    fog: list[Fog] = Field(default_factory=list)
    lighting: Lighting = Lighting()
    georef: Georef = Georef()

    @model_validator(mode="after")
    def _segment_kinds(self) -> "Environment":
        allowed = {"straight", "turn"} if self.kind == "ground" else {"straight", "elbow", "reducer"}
        for i, sg in enumerate(self.segments):
            if sg.kind not in allowed:
                raise ValueError(f"segments.{i}: a {self.kind} environment has {' / '.join(sorted(allowed))} "
                                 f"segments, not {sg.kind!r}")
            if sg.kind == "turn" and sg.radius_m < self.diameter_m:
                raise ValueError(f"segments.{i}: turn radius_m {sg.radius_m} must be at least diameter_m "
                                 f"({self.diameter_m}, the virtual corridor's width)")
        return self


# --------------------------------------------------------------------------------------
# [crawler]
# --------------------------------------------------------------------------------------
class Crawler(_Strict):
    """True motion disturbances. Wheel slip bursts are in the robot's encoders[*].sim."""

    axis_offset_m: NonNeg = 0.03  # body (IMU) below the pipe axis, toward the invert
    wheelbase_m: NonNeg = 0.2  # the body follows the centreline averaged over its wheelbase (smooth turns)
    roll_wander_deg: NonNeg = 4.0  # slow drift of the crawler around the pipe (and its roll)
    roll_wander_period_s: Pos = 40.0
    roll_wobble_deg: NonNeg = 0.6
    roll_wobble_hz: Pos = 1.3
    vibration_m: NonNeg = 1e-4  # vertical, RMS
    vibration_rad: NonNeg = 2e-3  # pitch/yaw, RMS
    vibration_hz: Annotated[float, Field(gt=0)] = 14.0
    speed_ripple: Annotated[float, Field(ge=0, lt=0.5)] = 0.04  # relative speed fluctuation
    speed_ripple_period_s: Pos = 3.0
    jerks_per_min: NonNeg = 2.0  # short speed surges/stalls while cruising
    jerk_speed_m_s: NonNeg = 0.03
    jerk_duration_s: Pos = 0.25
    motor_vibration_hz: Annotated[float, Field(ge=0, le=40)] = 0.0  # at cruise speed, scales with speed; 0 = off
    motor_vibration_rad: NonNeg = 2e-3  # pitch/yaw, RMS
    motor_vibration_m: NonNeg = 1e-4  # vertical, RMS
    shocks_per_100m: NonNeg = 0.0  # half-sine pitch/vertical pulses (joints, kerbs), Poisson in distance
    shock_rad: NonNeg = 0.02
    shock_m: NonNeg = 0.005
    shock_duration_s: Annotated[float, Field(ge=0.025)] = 0.08

    @model_validator(mode="after")
    def _nyquist(self) -> "Crawler":
        if self.vibration_hz > 40.0:
            raise ValueError(f"vibration_hz ({self.vibration_hz}) above 40 Hz is not resolved by the IMU-rate spline")
        return self


class _ScenarioFile(_Strict):
    base: str | None = None  # a shipped scenario or a TOML path this file is merged over (see merge_base)
    name: str
    description: str = ""
    seed: int = 0
    mission: Mission = Mission()
    environment: Environment
    robot_base: str | None = None  # a shipped robot (pipeodo/services/sim/robots/NAME.toml) or a TOML path
    robot: dict[str, Any] = Field(default_factory=dict)
    crawler: Crawler = Crawler()


@dataclass(frozen=True)
class Scenario:
    """A loaded scenario; ``robot`` is the merged robot description, ``source_toml`` the text."""

    name: str
    description: str
    seed: int
    mission: Mission
    environment: Environment
    robot: RobotDescription
    crawler: Crawler
    source_toml: str
    source: str


def _format(exc: ValidationError, source: str) -> str:
    lines = [f"{source}: invalid scenario"]
    for err in exc.errors():
        loc = [str(p) for p in err["loc"]]
        # drop pydantic's discriminator tags ("environment.defects.0.bump.height_m")
        key = ".".join(loc) or "(top level)"
        if err["type"] == "extra_forbidden":
            lines.append(f"  - unknown key '{key}' (value {err.get('input')!r}); check its spelling")
        elif err["type"] == "missing":
            lines.append(f"  - missing key '{key}'")
        else:
            lines.append(f"  - '{key}': {err['msg']}")
    return "\n".join(lines)


def _merge(base: Any, over: Any) -> Any:
    """Deep-merge ``over`` into ``base`` (dicts by key, lists of dicts item by item)."""
    if isinstance(base, dict) and isinstance(over, dict):
        out = dict(base)
        for k, v in over.items():
            out[k] = _merge(base[k], v) if k in base else copy.deepcopy(v)
        return out
    if isinstance(base, list) and isinstance(over, list) and over and all(isinstance(x, dict) for x in over):
        template = base[0] if base and isinstance(base[0], dict) else {}
        return [_merge(base[i] if i < len(base) else template, item) for i, item in enumerate(over)]
    return copy.deepcopy(over)


def scenario_from_toml(text: str, source: str = "scenario") -> Scenario:
    data = tomlio.loads(text, source)
    if "base" in data:  # the log must rebuild the world from its /sim/scenario alone: keep the merged text
        data = merge_base(data, source)
        text = f"# {source}: merged over its base scenario by pipeodo\n" + tomlio.dumps(data)
    try:
        f = _ScenarioFile.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format(exc, source)) from None
    env = f.environment
    for d in env.defects:
        if d.at_m > network_length_estimate(env) + 1e-9:
            raise ConfigError(
                f"{source}: defect '{d.kind}' at_m = {d.at_m} lies beyond the network "
                f"(length {network_length_estimate(env):.3f} m)"
            )
    base = RobotDescription() if f.robot_base is None else load_robot_base(f.robot_base, source)
    robot = robot_from_dict(_merge(base.model_dump(mode="python"), f.robot), f"{source} [robot]")
    if env.kind == "ground":
        env = env.model_copy(update={"segments": ground_segments(env)})
    return Scenario(f.name, f.description, f.seed, f.mission, env, robot, f.crawler, text, source)


def ground_segments(env: Environment) -> list[Segment]:
    """A ground path as the level pipe network the world builds: a turn of ``radius_m`` is an elbow of
    ``bend_radius_D = radius_m / diameter_m`` in plane 0 deg (left) or 180 deg (right)."""
    out = []
    for sg in env.segments:
        if sg.kind == "turn":
            sg = Segment(kind="elbow", angle_deg=sg.angle_deg, bend_radius_D=sg.radius_m / env.diameter_m,
                         plane_deg=0.0 if sg.direction == "left" else 180.0)
        out.append(sg)
    return out


def network_length_estimate(env: Environment) -> float:
    """Centreline length of the network (elbow arc length = angle * bend_radius_D * D)."""
    total, d = 0.0, env.diameter_m
    for seg in env.segments:
        if seg.kind == "elbow":
            total += math.radians(seg.angle_deg) * seg.bend_radius_D * d
        elif seg.kind == "turn":
            total += math.radians(seg.angle_deg) * seg.radius_m
        else:
            total += seg.length_m
            if seg.kind == "reducer":
                d = seg.diameter_m
    return total


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a shipped scenario by name (e.g. ``"elbows-12in"``) or a scenario TOML path."""
    p = scenario_path(name_or_path)
    return scenario_from_toml(p.read_text(encoding="utf-8"), str(p))
