"""Measurement and estimate types shared by drivers, fusion, mapping and the log I/O.

Every type is a frozen, slotted dataclass. Conventions (DESIGN.md):

* ``t_ns`` is the measurement time, int64 nanoseconds (as a ROS header stamp).
* SI units: metres, seconds, radians, m/s^2.
* Frames are written into names: ``gyro_B`` is expressed in the body (IMU) frame B,
  ``points_L`` in the LiDAR frame L, ``p_WB`` is the position of B in the world W.
* Quaternions are Hamilton, ``quat_wxyz`` = (w, x, y, z), unit norm.
* Covariances of poses are 6x6 over the tangent vector ``[dtheta, dp]`` with the right
  perturbation ``R = R_hat @ Exp(dtheta)``, ``p = p_hat + dp`` (see :mod:`pipeodo.core.lie`).

Array fields are numpy arrays; the dataclasses are frozen (fields cannot be rebound) but
numpy arrays are not copied, so producers must not mutate arrays after handing them on.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

ImageKind = Literal["visual", "profile"]


@dataclass(frozen=True, slots=True)
class ImuSample:
    """One IMU sample in the body frame B (B is the IMU frame).

    gyro_B: (3,) float64 angular rate, rad/s.
    accel_B: (3,) float64 specific force (acceleration minus gravity), m/s^2; at rest
        with z up it reads about (0, 0, +9.81).
    """

    t_ns: int
    gyro_B: np.ndarray
    accel_B: np.ndarray


@dataclass(frozen=True, slots=True)
class CanFrame:
    """One raw CAN frame as received on the bus (or logged as can_msgs/msg/Frame).

    arbitration_id: 11-bit (standard) or 29-bit (extended) identifier.
    data: payload, 0-8 bytes (classic CAN).
    is_error: an error frame (payload then carries the error class, if any).
    """

    t_ns: int
    arbitration_id: int
    data: bytes
    is_extended: bool = False
    is_error: bool = False
    is_remote: bool = False

    @property
    def dlc(self) -> int:
        return len(self.data)


@dataclass(frozen=True, slots=True)
class EncoderReading:
    """A decoded encoder position, as the CAN decoder hands it to the estimator.

    ticks: raw counter value as transmitted (wraps at ``2**bits``).
    bits: width of the counter (32 for CiA 406 position PDOs).
    velocity_ticks_s: velocity if the device sends one, else None.
    source: the encoder's name in the robot description (e.g. "wheel_left", "tether").
    """

    t_ns: int
    ticks: int
    bits: int = 32
    velocity_ticks_s: float | None = None
    source: str = "encoder"


@dataclass(frozen=True, slots=True)
class ImageFrame:
    """A camera frame, compressed as it is logged.

    kind: "visual" (LED lit, for optical flow) or "profile" (laser ring, LED off).
    data: the compressed bytes (JPEG or PNG); ``format`` names which.
    Decode with :meth:`decode` (imports OpenCV lazily) to an (H, W, 3) uint8 BGR array.
    """

    t_ns: int
    kind: ImageKind
    data: bytes
    format: str = "jpeg"

    def decode(self) -> np.ndarray:
        import cv2

        img = cv2.imdecode(np.frombuffer(self.data, dtype=np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            from pipeodo.core.errors import LogError

            raise LogError(f"image at t={self.t_ns} ns ({self.kind}) could not be decoded as {self.format}")
        return img


@dataclass(frozen=True, slots=True)
class CameraIntrinsics:
    """Pinhole or equidistant-fisheye intrinsics (OpenCV conventions).

    model: "equidistant" (OpenCV fisheye, k1..k4 in ``distortion``) or "plumb_bob".
    fx, fy, cx, cy: pixels. width, height: pixels.
    """

    t_ns: int
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    model: str = "equidistant"
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True, slots=True)
class PointCloud:
    """A LiDAR / depth scan in the LiDAR frame L.

    points_L: (N, 3) float32 x, y, z in metres.
    """

    t_ns: int
    points_L: np.ndarray


@dataclass(frozen=True, slots=True)
class GpsFix:
    """A WGS84 fix, taken at the pipe entry or at a marker along the axis.

    latitude_deg, longitude_deg: degrees; altitude_m: ellipsoidal height, metres.
    position_covariance: (3, 3) ENU covariance, m^2.
    label: free text, e.g. "entry" or "marker".
    """

    t_ns: int
    latitude_deg: float
    longitude_deg: float
    altitude_m: float
    position_covariance: np.ndarray = field(default_factory=lambda: np.eye(3))
    label: str = ""


@dataclass(frozen=True, slots=True)
class Pose:
    """A stamped pose T_WB (ground truth or estimate without covariance).

    quat_wxyz: (4,) rotation R_WB. p_WB: (3,) position of B in W, metres.
    """

    t_ns: int
    quat_wxyz: np.ndarray
    p_WB: np.ndarray


@dataclass(frozen=True, slots=True)
class PoseWithCovariance:
    """A stamped pose T_WB with its 6x6 covariance over [dtheta, dp] (right perturbation)."""

    t_ns: int
    quat_wxyz: np.ndarray
    p_WB: np.ndarray
    covariance: np.ndarray


@dataclass(frozen=True, slots=True)
class TwistMeasurement:
    """A body-frame twist, e.g. wheel odometry from a nav_msgs/Odometry topic.

    v_B: (3,) linear velocity of B expressed in B, m/s. w_B: (3,) angular rate, rad/s.
    covariance: (6, 6) over [v_B, w_B] (ROS order is [v, w] too).
    """

    t_ns: int
    v_B: np.ndarray
    w_B: np.ndarray
    covariance: np.ndarray


@dataclass(frozen=True, slots=True)
class Odometry:
    """The estimator's output: pose T_WB with covariance, and the velocity v_W.

    covariance: (6, 6) over [dtheta, dp] (right perturbation).
    v_W: (3,) velocity of B in W, m/s. v_covariance: (3, 3).
    """

    t_ns: int
    quat_wxyz: np.ndarray
    p_WB: np.ndarray
    covariance: np.ndarray
    v_W: np.ndarray
    v_covariance: np.ndarray


@dataclass(frozen=True, slots=True)
class StaticTransform:
    """An extrinsic T_parent_child from /tf_static: ``p_parent = R @ p_child + t``."""

    t_ns: int
    parent: str
    child: str
    translation: np.ndarray
    quat_wxyz: np.ndarray


@dataclass(frozen=True, slots=True)
class RobotDescriptionMessage:
    """The robot description TOML carried in the log (topic /pipeodo/robot)."""

    t_ns: int
    toml: str


# -- perception measurements (front-end outputs the estimator takes; pipeodo.app.frontends) -----------


@dataclass(frozen=True, slots=True)
class BodyVelocity:
    """Mean body velocity over [t0_ns, t1_ns] from laser-scaled visual flow, stamped at the midpoint.

    v_B: (3,) velocity of B expressed in B, m/s (rotation over the interval compensated by the
    gyro, camera lever arm removed). covariance: (3, 3).
    """

    t_ns: int
    v_B: np.ndarray
    covariance: np.ndarray
    t0_ns: int = 0
    t1_ns: int = 0
    n_features: int = 0
    source: str = "camera"


@dataclass(frozen=True, slots=True)
class CylinderAxisObservation:
    """The pipe axis seen from the body at t_ns (LiDAR cylinder fit or laser-ring ellipse fit).

    axis_B: (3,) unit direction of the pipe axis in B, pointing forward (x_B . axis_B > 0).
    offset_B: (3,) position of the origin of B relative to the axis, orthogonal to it.
    basis_B: (3, 2) two unit vectors orthogonal to ``axis_B``; covariance: (4, 4) over
    [axis tilt (2, rad), offset (2, m)] in those columns. regularity: cylindrical regularity R
    (inliers / cropped points); origin_inside: the sensor lies inside the fitted cylinder.
    """

    t_ns: int
    axis_B: np.ndarray
    offset_B: np.ndarray
    basis_B: np.ndarray
    covariance: np.ndarray
    radius_m: float
    regularity: float = 1.0
    n_points: int = 0
    origin_inside: bool = True
    source: str = "lidar"


@dataclass(frozen=True, slots=True)
class RelativePose:
    """Relative motion T_B0B1 of the body between two scans at t0_ns and t_ns (e.g. KISS-ICP).

    information: (6, 6) over [dtheta, dp] of the increment (right perturbation, dp in B0); may be
    rank-deficient (an unobserved axial direction in a straight pipe). covariance: (6, 6) with a
    weak prior in those directions. converged: False for the first scan of a chain (no increment:
    the estimator only takes the clone of the pose at t_ns).
    """

    t_ns: int
    t0_ns: int
    T_B0B1: np.ndarray
    information: np.ndarray
    covariance: np.ndarray
    converged: bool = True
    source: str = "lidar"


@dataclass(frozen=True, slots=True)
class RingProfile:
    """One laser ring fit: the pipe's cross-section at the laser plane (t_ns).

    diameter_m: mean of the ring's largest and smallest diameter; centre_B: (3,) where the pipe
    axis crosses the laser plane, in B; tilt_rad: angle between the laser plane normal and the axis.
    """

    t_ns: int
    diameter_m: float
    diameter_sigma_m: float
    min_diameter_m: float
    max_diameter_m: float
    centre_B: np.ndarray
    tilt_rad: float
    n_points: int = 0


Measurement = (
    ImuSample
    | CanFrame
    | EncoderReading
    | ImageFrame
    | CameraIntrinsics
    | PointCloud
    | GpsFix
    | Pose
    | TwistMeasurement
    | Odometry
    | StaticTransform
    | RobotDescriptionMessage
    | BodyVelocity
    | CylinderAxisObservation
    | RelativePose
    | RingProfile
)
