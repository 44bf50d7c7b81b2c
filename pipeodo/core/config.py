"""The robot description: one TOML file, validated by pydantic.

Defaults describe the reference crawler for 12-inch (304.8 mm) pipe. Every section forbids
unknown keys, so a typo is an error that names the key. Units are in the key names.

Frames (DESIGN.md): B the robot's body frame (x forward along the crawler, y left, z up), I the IMU,
O the frame whose velocity a wheel odometry reports (its child_frame_id), C camera and L LiDAR in the
optical convention (z along the optical axis, x right, y down), K laser. An extrinsic ``T_BC`` maps
C coordinates into B: ``p_B = R_BC @ p_C + t_BC``. The reference crawler has ``T_BI`` = identity;
a foreign bag's /tf_static supplies the extrinsics it carries by the frame names of ``[topics.frames]``
(an extrinsic written in the TOML wins over /tf_static).

Sub-sections named ``sim`` hold the *true* imperfections the simulator gives a sensor
(scale error, misalignment, slip); the estimator never reads them.

Use :func:`load_robot` for a file, :func:`robot_from_toml` for text (e.g. from a log),
:func:`robot_to_toml` to write one back, :func:`apply_overrides` for ``key=value``
command-line overrides.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from pipeodo.core import tomlio
from pipeodo.core.errors import ConfigError
from pipeodo.core.health_config import HealthConfig
from pipeodo.core.sim_truth import IMU_CHANNELS, ImuFreeze, ImuSimTruth, WheelOdometrySimTruth  # noqa: F401

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
Pos = Annotated[float, Field(gt=0)]
NonNeg = Annotated[float, Field(ge=0)]

# optical frame (z forward, x right, y down) mounted looking along +x_B:
# z_C -> x_B, x_C -> -y_B, y_C -> -z_B
_R_B_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
# quaternion (w, x, y, z) of _R_B_OPTICAL
QUAT_B_OPTICAL_WXYZ: Quat = (0.5, -0.5, 0.5, -0.5)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


class Extrinsic(_Strict):
    """T_parent_child: ``p_parent = R(quat_wxyz) @ p_child + translation_m``."""

    translation_m: Vec3 = (0.0, 0.0, 0.0)
    quat_wxyz: Quat = (1.0, 0.0, 0.0, 0.0)

    @field_validator("quat_wxyz")
    @classmethod
    def _unit(cls, q: Quat) -> Quat:
        n = math.sqrt(sum(x * x for x in q))
        if not (abs(n - 1.0) < 1e-3):
            raise ValueError(f"quaternion must have unit norm (got norm {n:.6f})")
        return tuple(x / n for x in q)  # type: ignore[return-value]

    def matrix(self) -> np.ndarray:
        from pipeodo.core.lie import quat_wxyz_to_R, se3_from_Rp

        return se3_from_Rp(quat_wxyz_to_R(np.array(self.quat_wxyz)), np.array(self.translation_m))


class ImuConfig(_Strict):
    """MEMS IMU (BMI088 class). Noise densities are continuous-time (per sqrt(Hz)).

    ``T_BI``: the IMU's mounting in the body frame (rotation and lever arm; ``p_B = R_BI p_I + t_BI``);
    samples are read in I. ``resolution_bits``: the ADC word over +-range (16 for a BMI088; 10 or 12
    for older parts): one LSB is ``range / 2**(bits-1)`` (:attr:`gyro_lsb_rad_s`), the quantisation
    that the health checks and the noise model take into account; 0 if the data are not quantised
    (or the step is unknown).
    """

    model: str = "bmi088"
    rate_hz: Annotated[float, Field(ge=10, le=2000)] = 200.0
    T_BI: Extrinsic = Extrinsic()
    resolution_bits: Annotated[int, Field(ge=0, le=32)] = 16
    gyro_noise_density_rad_s_sqrt_hz: Pos = 2.4e-4
    gyro_random_walk_rad_s2_sqrt_hz: Pos = 2.0e-5
    gyro_bias_instability_rad_s: NonNeg = 1.0e-5
    accel_noise_density_m_s2_sqrt_hz: Pos = 1.8e-3
    accel_random_walk_m_s3_sqrt_hz: Pos = 3.0e-4
    accel_bias_instability_m_s2: NonNeg = 4.0e-4
    gyro_range_rad_s: Pos = math.radians(1000.0)
    accel_range_m_s2: Pos = 6 * 9.80665
    sim: ImuSimTruth = ImuSimTruth()

    @property
    def gyro_lsb_rad_s(self) -> float:
        """One quantisation step of the gyro, rad/s (0 when not quantised)."""
        return 0.0 if self.resolution_bits == 0 else self.gyro_range_rad_s / 2.0 ** (self.resolution_bits - 1)

    @property
    def accel_lsb_m_s2(self) -> float:
        """One quantisation step of the accelerometer, m/s^2 (0 when not quantised)."""
        return 0.0 if self.resolution_bits == 0 else self.accel_range_m_s2 / 2.0 ** (self.resolution_bits - 1)

    @field_validator("resolution_bits")
    @classmethod
    def _bits(cls, b: int) -> int:
        if 0 < b < 6:
            raise ValueError(f"an IMU word of {b} bits is not a sensor; give 6-32 bits, or 0 for unquantised data")
        return b


class EncoderSimTruth(_Strict):
    """True behaviour of the simulated encoder wheel (ignored by the estimator)."""

    scale_error: float = 0.01  # true metres per tick = nominal * (1 + scale_error)
    slip_bursts_per_100m: NonNeg = 2.0
    slip_burst_duration_s: NonNeg = 1.0
    slip_fraction: Annotated[float, Field(ge=0, le=1)] = 0.3  # wheel turns this much more than travel
    frame_drop_probability: Annotated[float, Field(ge=0, le=1)] = 0.01
    initial_ticks: int = 4_294_000_000  # near the 32-bit wrap, so every run exercises it


class EncoderConfig(_Strict):
    """A wheel or tether encoder reporting over CAN.

    protocol:
      * ``cia406``: CANopen CiA 406 position PDO, COB-ID ``pdo_cob_id`` (default TPDO1 =
        0x180 + node_id), position as unsigned ``bits``-bit little-endian at ``byte_offset``;
      * ``odrive``: ODrive CAN "Get_Encoder_Estimates" (cmd 0x009, id = node_id << 5 | 0x009),
        float32 pos_estimate [turns] and vel_estimate [turns/s]; ticks = turns * counts_per_turn;
      * ``dbc``: message ``dbc_message`` and signal ``dbc_signal`` of ``dbc_file`` (cantools).
    """

    name: str = "wheel"
    kind: Literal["wheel", "tether"] = "wheel"
    protocol: Literal["cia406", "odrive", "dbc"] = "cia406"
    node_id: Annotated[int, Field(ge=1, le=127)] = 5
    pdo_cob_id: Annotated[int, Field(ge=0, le=0x7FF)] | None = None
    byte_offset: Annotated[int, Field(ge=0, le=7)] = 0
    bits: Literal[16, 24, 32] = 32
    counts_per_turn: Annotated[int, Field(gt=0)] = 4096
    wheel_radius_m: Pos = 0.03
    rate_hz: Annotated[float, Field(gt=0, le=1000)] = 50.0
    distance_noise_m: Pos = 5e-4  # per reading (quantisation, backlash)
    scale_prior_sigma: NonNeg = 0.02  # relative uncertainty of metres per tick
    direction: Literal[1, -1] = 1
    contact_point_B_m: Vec3 = (0.0, 0.0, 0.0)  # where the wheel (or tether) meets the wall, in B
    dbc_file: str | None = None
    dbc_message: str | None = None
    dbc_signal: str | None = None
    sim: EncoderSimTruth = EncoderSimTruth()

    @property
    def cob_id(self) -> int:
        if self.protocol == "odrive":
            return (self.node_id << 5) | 0x009
        return self.pdo_cob_id if self.pdo_cob_id is not None else 0x180 + self.node_id

    @property
    def metres_per_tick(self) -> float:
        return 2.0 * math.pi * self.wheel_radius_m / self.counts_per_turn

    @model_validator(mode="after")
    def _dbc_complete(self) -> "EncoderConfig":
        if self.protocol == "dbc" and not (self.dbc_file and self.dbc_message and self.dbc_signal):
            raise ValueError("protocol 'dbc' needs dbc_file, dbc_message and dbc_signal")
        return self


class WheelOdometryConfig(_Strict):
    """A wheel odometry published by the robot itself (nav_msgs/Odometry or TwistWithCovarianceStamped).

    The twist is the linear velocity of frame O's origin, in O (ROS: ``child_frame_id``); ``T_BO``
    is O in the body frame. The message covariance is used, floored at ``velocity_sigma_floor_m_s``
    (bags often carry zeros); ``scale_prior_sigma`` is the relative uncertainty of its speed scale.
    """

    rate_hz: Annotated[float, Field(gt=0, le=1000)] = 10.0
    T_BO: Extrinsic = Extrinsic()
    velocity_sigma_floor_m_s: Pos = 0.01
    scale_prior_sigma: NonNeg = 0.02
    sim: WheelOdometrySimTruth = WheelOdometrySimTruth()


class CameraSimTruth(_Strict):
    led_falloff_exponent: NonNeg = 2.0
    read_noise_dn: NonNeg = 2.0
    vignetting: Annotated[float, Field(ge=0, le=1)] = 0.3


class CameraConfig(_Strict):
    """Forward-looking fisheye camera; visual (LED) and profile (laser) frames alternate.

    rate_hz is the rate of frame *pairs* (one visual + one profile frame).
    model "equidistant" is OpenCV's fisheye: r = f * theta_d, theta_d = theta (1 + k1 t^2 + ...).
    """

    rate_hz: Annotated[float, Field(gt=0, le=120)] = 30.0
    width: Annotated[int, Field(ge=32, le=4096)] = 640
    height: Annotated[int, Field(ge=32, le=4096)] = 480
    fx: Pos = 190.0
    fy: Pos = 190.0
    cx: float = 319.5
    cy: float = 239.5
    model: Literal["equidistant", "plumb_bob"] = "equidistant"
    distortion: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    T_BC: Extrinsic = Extrinsic(translation_m=(0.10, 0.0, 0.0), quat_wxyz=QUAT_B_OPTICAL_WXYZ)
    jpeg_quality: Annotated[int, Field(ge=10, le=100)] = 85
    pixel_noise_px: Pos = 0.5  # feature / stripe localisation noise used by the estimator
    sim: CameraSimTruth = CameraSimTruth()

    @model_validator(mode="after")
    def _principal_point_inside(self) -> "CameraConfig":
        if not (0 <= self.cx < self.width and 0 <= self.cy < self.height):
            raise ValueError(
                f"principal point ({self.cx}, {self.cy}) lies outside the {self.width}x{self.height} image"
            )
        return self


class LaserConfig(_Strict):
    """Ring laser (conic mirror): a plane ``normal_C . p_C = offset_m`` in the camera frame."""

    normal_C: Vec3 = (0.0, 0.0, 1.0)
    offset_m: Pos = 0.15
    wavelength_nm: Pos = 650.0
    stripe_width_px: Pos = 2.5
    stripe_sigma_m: Pos = 2e-4  # triangulated point noise used by the estimator

    @field_validator("normal_C")
    @classmethod
    def _normalise(cls, n: Vec3) -> Vec3:
        norm = math.sqrt(sum(x * x for x in n))
        if norm < 1e-9:
            raise ValueError("laser plane normal must not be zero")
        return tuple(x / norm for x in n)  # type: ignore[return-value]


class LidarConfig(_Strict):
    """Forward-looking solid-state LiDAR / depth camera (L515 class), optical frame L."""

    rate_hz: Annotated[float, Field(gt=0, le=60)] = 10.0
    fov_h_deg: Annotated[float, Field(gt=0, lt=180)] = 70.0
    fov_v_deg: Annotated[float, Field(gt=0, lt=180)] = 55.0
    cols: Annotated[int, Field(ge=4, le=2048)] = 96
    rows: Annotated[int, Field(ge=4, le=2048)] = 72
    range_min_m: NonNeg = 0.25
    range_max_m: Pos = 9.0
    range_noise_m: Pos = 0.004
    crop_min_m: NonNeg = 0.4
    crop_max_m: Pos = 6.0
    T_BL: Extrinsic = Extrinsic(translation_m=(0.12, 0.0, 0.05), quat_wxyz=QUAT_B_OPTICAL_WXYZ)
    water_dropout_probability: Annotated[float, Field(ge=0, le=1)] = 0.8

    @model_validator(mode="after")
    def _ranges(self) -> "LidarConfig":
        if self.range_max_m <= self.range_min_m:
            raise ValueError(f"range_max_m ({self.range_max_m}) must exceed range_min_m ({self.range_min_m})")
        if self.crop_max_m <= self.crop_min_m:
            raise ValueError(f"crop_max_m ({self.crop_max_m}) must exceed crop_min_m ({self.crop_min_m})")
        return self


class GpsConfig(_Strict):
    horizontal_sigma_m: Pos = 0.5
    vertical_sigma_m: Pos = 1.0


class PipeRecords(_Strict):
    """What the owner's records say about the pipe (checked against the measurement)."""

    nominal_diameter_m: Pos = 0.3048
    material: str = "cast_iron"
    mismatch_tolerance_m: Pos = 0.0254  # 1 inch


class CrawlerGeometry(_Strict):
    """How the crawler sits in the pipe.

    ``axis_offset_m``: distance from the body origin B (the IMU) to the pipe axis along +z_B,
    metres. The crawler's z axis points from the wall it rides on to the axis, so when it rolls
    around the pipe B moves on a circle of this radius about the axis while the point
    ``p_WB + R_WB (0, 0, axis_offset_m)`` stays on the axis: that point is what the straight-pipe
    constraint holds on a line (0 holds B itself). For a crawler on the invert: the pipe radius
    minus the height of B above the wheel contacts.

    ``max_speed_m_s``: the fastest the robot can travel, m/s; a path longer than this times the
    run's duration is flagged implausible (:mod:`pipeodo.app.plausibility`). 1 m/s for the
    reference crawler (5x the cruise of the shipped scenarios); set a ground robot's top speed.
    """

    axis_offset_m: NonNeg = 0.03
    max_speed_m_s: Pos = 1.0


class FilterConfig(_Strict):
    """Estimator tuning that is not a sensor noise figure.

    ``start``: how the filter starts (docs/estimator.md "Start-up"): ``auto`` decides from the IMU
    statistics of the first ``static_init_s`` whether the robot stands still (then the static
    initialisation) or moves (attitude from the gyro-de-rotated specific force, zero biases with their
    full priors, velocity 0 with ``moving_start_velocity_sigma_m_s``); ``still`` waits for a still
    window (sliding); ``moving`` always starts moving. ``gravity_*``: the accelerometer tilt update
    (fusion/models/gravity.py), at ``gravity_rate_hz`` on the mean specific force of the last
    1 / rate s, used while ``| |f| - g |`` and ``|w|`` stay below their maxima, sigma per axis at least
    ``gravity_sigma_floor_m_s2``; it stands aside while the velocity's sigma is below
    ``gravity_velocity_sigma_m_s`` (a speed sensor then carries the accelerometer's tilt information
    through the velocity, and the same samples must not count twice). ``*_bias_walk_floor_*``: the
    least bias random walk the propagation assumes, whatever the IMU's noise figures say (so the filter
    never claims a bias it cannot know).
    """

    max_lag_s: NonNeg = 0.25
    chi2_gate_probability: Annotated[float, Field(gt=0.5, lt=1)] = 0.999
    static_init_s: Pos = 1.0
    start: Literal["auto", "still", "moving"] = "auto"
    moving_start_velocity_sigma_m_s: Pos = 1.0
    gravity_rate_hz: Annotated[float, Field(gt=0, le=200)] = 10.0
    gravity_sigma_floor_m_s2: Pos = 0.05
    gravity_max_deviation_m_s2: Pos = 1.5
    gravity_max_rate_rad_s: Pos = 3.0
    gravity_velocity_sigma_m_s: NonNeg = 0.05
    gyro_bias_walk_floor_rad_s2_sqrt_hz: NonNeg = 2.0e-5
    accel_bias_walk_floor_m_s3_sqrt_hz: NonNeg = 3.0e-4
    zupt_velocity_sigma_m_s: Pos = 0.005
    nonholonomic_sigma_m_s: Pos = 0.02
    straight_pipe_lateral_sigma_m: Pos = 0.01
    covariance_propagation: Literal["per_sample", "at_update"] = "at_update"
    keyframe_window_s: Pos = 5.0
    refine_every_s: Pos = 2.0


class FrameNames(_Strict):
    """tf2 frame names of a bag's /tf_static: extrinsics found there for a sensor whose extrinsic the
    TOML does not give are read from it (``T_BI`` from ``body`` -> ``imu``, and so on). An empty name
    means: not in /tf_static."""

    body: str = "base_link"
    imu: str = "imu_link"
    wheel_odometry: str = ""
    camera: str = "camera"
    lidar: str = "lidar"


class TopicMap(_Strict):
    """Log topic names (change them to read a foreign bag) and the tf2 frame names (``frames``)."""

    imu: str = "/imu/data"
    camera_visual: str = "/camera/visual/compressed"
    camera_profile: str = "/camera/profile/compressed"
    camera_info: str = "/camera/camera_info"
    lidar: str = "/lidar/points"
    can: str = "/can/rx"
    gps: str = "/gps/fix"
    tf_static: str = "/tf_static"
    robot: str = "/pipeodo/robot"
    ground_truth: str = "/ground_truth/pose"
    odometry: str = "/odometry/fallback"
    wheel_odometry: str = "/wheel/odometry"
    frames: FrameNames = FrameNames()

    @field_validator("*")
    @classmethod
    def _absolute(cls, v: Any) -> Any:
        if isinstance(v, FrameNames):
            return v
        if not v.startswith("/"):
            raise ValueError(f"topic names start with '/' (got {v!r})")
        return v

    def topic_names(self) -> dict[str, str]:
        """Topic-map key -> topic name (the frame names left out)."""
        return {k: v for k, v in self.model_dump().items() if k != "frames"}


class RobotDescription(_Strict):
    """The whole robot: sensors, extrinsics, intrinsics, noise figures, CAN decoding, topics."""

    name: str = "reference-crawler-12in"
    imu: ImuConfig = ImuConfig()
    encoders: list[EncoderConfig] = Field(default_factory=lambda: [EncoderConfig()])
    wheel_odometry: WheelOdometryConfig = WheelOdometryConfig()
    camera: CameraConfig = CameraConfig()
    laser: LaserConfig = LaserConfig()
    lidar: LidarConfig = LidarConfig()
    gps: GpsConfig = GpsConfig()
    pipe: PipeRecords = PipeRecords()
    crawler: CrawlerGeometry = CrawlerGeometry()
    filter: FilterConfig = FilterConfig()
    health: HealthConfig = HealthConfig()
    topics: TopicMap = TopicMap()

    @model_validator(mode="after")
    def _unique_encoders(self) -> "RobotDescription":
        names = [e.name for e in self.encoders]
        if len(set(names)) != len(names):
            raise ValueError(f"encoder names must be unique (got {names})")
        return self


def _format_validation_error(exc: ValidationError, source: str) -> str:
    lines = [f"{source}: invalid robot description"]
    for err in exc.errors():
        key = ".".join(str(p) for p in err["loc"]) or "(top level)"
        if err["type"] == "extra_forbidden":
            lines.append(f"  - unknown key '{key}' (value {err.get('input')!r}); check its spelling")
        elif err["type"] == "missing":
            lines.append(f"  - missing key '{key}'")
        else:
            lines.append(f"  - '{key}' = {err.get('input')!r}: {err['msg']}")
    return "\n".join(lines)


def robot_from_dict(data: dict[str, Any], source: str = "robot description") -> RobotDescription:
    try:
        return RobotDescription.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format_validation_error(exc, source)) from None


def robot_from_toml(text: str, source: str = "robot description") -> RobotDescription:
    return robot_from_dict(tomlio.loads(text, source), source)


def load_robot(path: str | Path | None = None) -> RobotDescription:
    """Load a robot TOML file; ``None`` gives the reference 12-inch crawler."""
    if path is None:
        return RobotDescription()
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{p}: robot description not found")
    return robot_from_toml(p.read_text(encoding="utf-8"), str(p))


def robot_to_toml(robot: RobotDescription) -> str:
    return tomlio.dumps(robot.model_dump(mode="python"))


def _coerce(text: str) -> Any:
    try:
        return tomlio.loads(f"v = {text}", "override")["v"]
    except ConfigError:
        return text  # a bare string


def apply_overrides(robot: RobotDescription, overrides: list[str], source: str = "command line") -> RobotDescription:
    """Apply ``section.key=value`` overrides (value in TOML syntax, bare strings allowed).

    List items are addressed by index: ``encoders.0.wheel_radius_m=0.031``.
    """
    data = robot.model_dump(mode="python")
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"{source}: override {item!r} must look like section.key=value")
        key, value = item.split("=", 1)
        parts = key.strip().split(".")
        node: Any = data
        for i, part in enumerate(parts[:-1]):
            if isinstance(node, list):
                try:
                    node = node[int(part)]
                except (ValueError, IndexError):
                    raise ConfigError(
                        f"{source}: override {key!r}: no item {part!r} in '{'.'.join(parts[:i])}'"
                    ) from None
            elif isinstance(node, dict) and part in node:
                node = node[part]
            else:
                raise ConfigError(f"{source}: override {key!r}: unknown section '{part}'")
        if not isinstance(node, dict) or parts[-1] not in node:
            raise ConfigError(f"{source}: override {key!r}: unknown key '{parts[-1]}'")
        node[parts[-1]] = _coerce(value.strip())
    return robot_from_dict(data, source)
