"""Conversions between :mod:`pipeodo.core.types` and ROS messages (pure functions, no I/O).

Writing builds rosbags message objects of the ROS 2 typestore (:func:`ros_types.typestore`);
reading is duck-typed on field names, so it accepts the message objects rosbags
deserialises from ROS 1 and ROS 2 bags alike.

Conventions at the ROS boundary:

* quaternions are (x, y, z, w) in ROS, ``quat_wxyz`` inside pipeodo;
* ``nav_msgs/Odometry`` pose covariance is ordered [p, theta] in ROS; pipeodo's pose
  covariance is [dtheta, dp] (right perturbation), so the 3x3 blocks are swapped; the
  twist is expressed in the child frame (base_link), pipeodo's ``Odometry.v_W`` in W, so
  ``v_B = R_WB^T v_W`` (and the covariance rotated the same way);
* a ``GpsFix.label`` travels in ``header.frame_id`` as ``gps/<label>`` (NavSatFix has no
  free-text field);
* ``PointCloud2`` may have any point_step/offsets/row padding/endianness; x, y, z must be
  FLOAT32 or FLOAT64 fields. Points with a non-finite coordinate are dropped: in ROS that
  marks "no return" in organised clouds (``is_dense = false``), not a sensor fault.
"""

from __future__ import annotations

import struct

import numpy as np

from pipeodo.core import types as pt
from pipeodo.core.errors import LogError
from pipeodo.services.io import ros_types as rt
from pipeodo.services.io.cdr_read import image_format

_NS = 1_000_000_000


# ---------------------------------------------------------------- stamps
def stamp_ns(stamp) -> int:
    return int(stamp.sec) * _NS + int(stamp.nanosec)


def _time(t_ns: int):
    T = rt.typestore().types["builtin_interfaces/msg/Time"]
    sec, nsec = divmod(int(t_ns), _NS)
    return T(sec=sec, nanosec=nsec)


def _header(t_ns: int, frame_id: str):
    H = rt.typestore().types["std_msgs/msg/Header"]
    return H(stamp=_time(t_ns), frame_id=frame_id)


def _types():
    return rt.typestore().types


def _vec3(v):
    return _types()["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _quat(q_wxyz):
    return _types()["geometry_msgs/msg/Quaternion"](
        x=float(q_wxyz[1]), y=float(q_wxyz[2]), z=float(q_wxyz[3]), w=float(q_wxyz[0])
    )


def _point(p):
    return _types()["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _xyz(v) -> np.ndarray:
    return np.array([v.x, v.y, v.z], dtype=np.float64)


def _wxyz(q) -> np.ndarray:
    return np.array([q.w, q.x, q.y, q.z], dtype=np.float64)


def _swap_pose_cov(c: np.ndarray) -> np.ndarray:
    """[a, b] block order <-> [b, a] for a 6x6 covariance (self-inverse)."""
    perm = np.r_[3:6, 0:3]
    return c[np.ix_(perm, perm)]


# ---------------------------------------------------------------- pipeodo -> ROS
def imu_to_ros(m: pt.ImuSample, frame_id: str = rt.FRAME_BODY):
    ocov = np.zeros(9)
    ocov[0] = -1.0  # ROS: orientation not provided
    return _types()["sensor_msgs/msg/Imu"](
        header=_header(m.t_ns, frame_id),
        orientation=_quat((1.0, 0.0, 0.0, 0.0)),
        orientation_covariance=ocov,
        angular_velocity=_vec3(m.gyro_B),
        angular_velocity_covariance=np.zeros(9),
        linear_acceleration=_vec3(m.accel_B),
        linear_acceleration_covariance=np.zeros(9),
    )


def image_to_ros(m: pt.ImageFrame, frame_id: str = rt.FRAME_CAMERA):
    return _types()["sensor_msgs/msg/CompressedImage"](
        header=_header(m.t_ns, frame_id),
        format=m.format,
        data=np.frombuffer(m.data, dtype=np.uint8),
    )


def camera_info_to_ros(m: pt.CameraIntrinsics, frame_id: str = rt.FRAME_CAMERA):
    k = np.array([m.fx, 0.0, m.cx, 0.0, m.fy, m.cy, 0.0, 0.0, 1.0])
    p = np.array([m.fx, 0.0, m.cx, 0.0, 0.0, m.fy, m.cy, 0.0, 0.0, 0.0, 1.0, 0.0])
    roi = _types()["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return _types()["sensor_msgs/msg/CameraInfo"](
        header=_header(m.t_ns, frame_id),
        height=int(m.height),
        width=int(m.width),
        distortion_model=m.model,
        d=np.asarray(m.distortion, dtype=np.float64),
        k=k,
        r=np.eye(3).ravel(),
        p=p,
        binning_x=0,
        binning_y=0,
        roi=roi,
    )


def pointcloud_to_ros(m: pt.PointCloud, frame_id: str = rt.FRAME_LIDAR):
    T = _types()
    PF = T["sensor_msgs/msg/PointField"]
    pts = np.ascontiguousarray(m.points_L, dtype="<f4").reshape(-1, 3)
    fields = [PF(name=n, offset=4 * i, datatype=PF.FLOAT32, count=1) for i, n in enumerate("xyz")]
    return T["sensor_msgs/msg/PointCloud2"](
        header=_header(m.t_ns, frame_id),
        height=1,
        width=len(pts),
        fields=fields,
        is_bigendian=False,
        point_step=12,
        row_step=12 * len(pts),
        data=pts.view(np.uint8).ravel(),
        is_dense=bool(np.isfinite(pts).all()),
    )


def can_to_ros(m: pt.CanFrame, frame_id: str = "can"):
    data = np.zeros(8, dtype=np.uint8)
    payload = np.frombuffer(bytes(m.data), dtype=np.uint8)
    if len(payload) > 8:
        raise LogError(
            f"CAN frame at t={m.t_ns} ns id=0x{m.arbitration_id:X}: {len(payload)} data bytes, expected at most 8"
        )
    data[: len(payload)] = payload
    return _types()["can_msgs/msg/Frame"](
        header=_header(m.t_ns, frame_id),
        id=int(m.arbitration_id),
        is_rtr=bool(m.is_remote),
        is_extended=bool(m.is_extended),
        is_error=bool(m.is_error),
        dlc=len(payload),
        data=data,
    )


def gps_to_ros(m: pt.GpsFix):
    T = _types()
    NSF = T["sensor_msgs/msg/NavSatFix"]
    NSS = T["sensor_msgs/msg/NavSatStatus"]
    frame = f"{rt.FRAME_GPS}/{m.label}" if m.label else rt.FRAME_GPS
    return NSF(
        header=_header(m.t_ns, frame),
        status=NSS(status=NSS.STATUS_FIX, service=NSS.SERVICE_GPS),
        latitude=float(m.latitude_deg),
        longitude=float(m.longitude_deg),
        altitude=float(m.altitude_m),
        position_covariance=np.asarray(m.position_covariance, dtype=np.float64).reshape(9),
        position_covariance_type=NSF.COVARIANCE_TYPE_KNOWN,
    )


def _pose_msg(q_wxyz, p):
    return _types()["geometry_msgs/msg/Pose"](position=_point(p), orientation=_quat(q_wxyz))


def pose_to_ros(m: pt.Pose, frame_id: str = rt.FRAME_WORLD):
    return _types()["geometry_msgs/msg/PoseStamped"](
        header=_header(m.t_ns, frame_id), pose=_pose_msg(m.quat_wxyz, m.p_WB)
    )


def odometry_to_ros(m: pt.Odometry, frame_id: str = rt.FRAME_WORLD, child_frame_id: str = rt.FRAME_BODY):
    from pipeodo.core.lie import quat_wxyz_to_R

    T = _types()
    R_WB = quat_wxyz_to_R(np.asarray(m.quat_wxyz, dtype=np.float64))
    v_B = R_WB.T @ np.asarray(m.v_W, dtype=np.float64)
    tcov = np.zeros((6, 6))
    tcov[:3, :3] = R_WB.T @ np.asarray(m.v_covariance, dtype=np.float64) @ R_WB
    twist = T["geometry_msgs/msg/Twist"](linear=_vec3(v_B), angular=_vec3((0.0, 0.0, 0.0)))
    return T["nav_msgs/msg/Odometry"](
        header=_header(m.t_ns, frame_id),
        child_frame_id=child_frame_id,
        pose=T["geometry_msgs/msg/PoseWithCovariance"](
            pose=_pose_msg(m.quat_wxyz, m.p_WB),
            covariance=_swap_pose_cov(np.asarray(m.covariance, dtype=np.float64)).ravel(),
        ),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=tcov.ravel()),
    )


def twist_to_ros(m: pt.TwistMeasurement, frame_id: str = "odom", child_frame_id: str = rt.FRAME_BODY):
    T = _types()
    twist = T["geometry_msgs/msg/Twist"](linear=_vec3(m.v_B), angular=_vec3(m.w_B))
    return T["nav_msgs/msg/Odometry"](
        header=_header(m.t_ns, frame_id),
        child_frame_id=child_frame_id,
        pose=T["geometry_msgs/msg/PoseWithCovariance"](
            pose=_pose_msg((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), covariance=np.zeros(36)
        ),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](
            twist=twist, covariance=np.asarray(m.covariance, dtype=np.float64).reshape(36)
        ),
    )


def transforms_to_ros(ms: list[pt.StaticTransform]):
    T = _types()
    TS = T["geometry_msgs/msg/TransformStamped"]
    TR = T["geometry_msgs/msg/Transform"]
    return T["tf2_msgs/msg/TFMessage"](
        transforms=[
            TS(
                header=_header(m.t_ns, m.parent),
                child_frame_id=m.child,
                transform=TR(translation=_vec3(m.translation), rotation=_quat(m.quat_wxyz)),
            )
            for m in ms
        ]
    )


def string_to_ros(text: str):
    return _types()["std_msgs/msg/String"](data=text)


# ---------------------------------------------------------------- ROS -> pipeodo
def imu_from_ros(msg) -> pt.ImuSample:
    return pt.ImuSample(stamp_ns(msg.header.stamp), _xyz(msg.angular_velocity), _xyz(msg.linear_acceleration))


def image_from_ros(msg, kind: pt.ImageKind) -> pt.ImageFrame:
    return pt.ImageFrame(
        stamp_ns(msg.header.stamp), kind, bytes(np.asarray(msg.data, dtype=np.uint8)), image_format(msg.format)
    )


def camera_info_from_ros(msg) -> pt.CameraIntrinsics:
    k = np.asarray(msg.K if hasattr(msg, "K") else msg.k, dtype=np.float64)
    d = msg.D if hasattr(msg, "D") else msg.d
    return pt.CameraIntrinsics(
        t_ns=stamp_ns(msg.header.stamp),
        width=int(msg.width),
        height=int(msg.height),
        fx=float(k[0]),
        fy=float(k[4]),
        cx=float(k[2]),
        cy=float(k[5]),
        model=msg.distortion_model,
        distortion=tuple(float(x) for x in np.asarray(d, dtype=np.float64)),
    )


# sensor_msgs/PointField datatypes
_PF_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def pointcloud_xyz(msg, topic: str = "point cloud") -> np.ndarray:
    """(N, 3) float32 x, y, z of a PointCloud2 with any layout; non-finite points dropped."""
    fields = {f.name: f for f in msg.fields}
    missing = [n for n in "xyz" if n not in fields]
    if missing:
        raise LogError(
            f"{topic}: PointCloud2 lacks field(s) {', '.join(missing)} (has "
            f"{', '.join(fields) or 'none'}); expected x, y, z"
        )
    bo = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for n in "xyz":
        f = fields[n]
        if f.datatype not in (7, 8):
            raise LogError(
                f"{topic}: PointCloud2 field {n} has datatype {f.datatype}, expected FLOAT32 (7) or FLOAT64 (8)"
            )
        names.append(n)
        formats.append(bo + _PF_DTYPES[f.datatype])
        offsets.append(int(f.offset))
    step = int(msg.point_step)
    dt = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    height, width, row_step = int(msg.height), int(msg.width), int(msg.row_step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if height * width == 0:
        return np.zeros((0, 3), dtype=np.float32)
    if row_step < width * step or len(data) < (height - 1) * row_step + width * step:
        raise LogError(
            f"{topic}: PointCloud2 data has {len(data)} bytes, too few for "
            f"{height}x{width} points of {step} bytes (row_step {row_step})"
        )
    rows = np.lib.stride_tricks.as_strided(data, shape=(height, width * step), strides=(row_step, 1))
    rec = np.ascontiguousarray(rows).reshape(-1).view(dt)
    pts = np.empty((len(rec), 3), dtype=np.float32)
    pts[:, 0], pts[:, 1], pts[:, 2] = rec["x"], rec["y"], rec["z"]
    good = np.isfinite(pts).all(axis=1)
    return pts if good.all() else pts[good]


def pointcloud_from_ros(msg, topic: str = "point cloud") -> pt.PointCloud:
    return pt.PointCloud(stamp_ns(msg.header.stamp), pointcloud_xyz(msg, topic))


def can_from_ros(msg) -> pt.CanFrame:
    dlc = min(int(msg.dlc), 8)
    return pt.CanFrame(
        t_ns=stamp_ns(msg.header.stamp),
        arbitration_id=int(msg.id),
        data=bytes(np.asarray(msg.data, dtype=np.uint8)[:dlc]),
        is_extended=bool(msg.is_extended),
        is_error=bool(msg.is_error),
        is_remote=bool(msg.is_rtr),
    )


def gps_from_ros(msg) -> pt.GpsFix:
    frame = msg.header.frame_id or ""
    label = frame.split("/", 1)[1] if frame.startswith(rt.FRAME_GPS + "/") else ""
    return pt.GpsFix(
        t_ns=stamp_ns(msg.header.stamp),
        latitude_deg=float(msg.latitude),
        longitude_deg=float(msg.longitude),
        altitude_m=float(msg.altitude),
        position_covariance=np.asarray(msg.position_covariance, dtype=np.float64).reshape(3, 3),
        label=label,
    )


def pose_from_ros(msg) -> pt.Pose:
    return pt.Pose(stamp_ns(msg.header.stamp), _wxyz(msg.pose.orientation), _xyz(msg.pose.position))


def odometry_from_ros(msg) -> pt.Odometry:
    from pipeodo.core.lie import quat_wxyz_to_R

    q = _wxyz(msg.pose.pose.orientation)
    R_WB = quat_wxyz_to_R(q)
    tcov = np.asarray(msg.twist.covariance, dtype=np.float64).reshape(6, 6)
    return pt.Odometry(
        t_ns=stamp_ns(msg.header.stamp),
        quat_wxyz=q,
        p_WB=_xyz(msg.pose.pose.position),
        covariance=_swap_pose_cov(np.asarray(msg.pose.covariance, dtype=np.float64).reshape(6, 6)),
        v_W=R_WB @ _xyz(msg.twist.twist.linear),
        v_covariance=R_WB @ tcov[:3, :3] @ R_WB.T,
    )


def twist_from_ros(msg) -> pt.TwistMeasurement:
    return pt.TwistMeasurement(
        t_ns=stamp_ns(msg.header.stamp),
        v_B=_xyz(msg.twist.twist.linear),
        w_B=_xyz(msg.twist.twist.angular),
        covariance=np.asarray(msg.twist.covariance, dtype=np.float64).reshape(6, 6),
    )


def transforms_from_ros(msg) -> list[pt.StaticTransform]:
    return [
        pt.StaticTransform(
            t_ns=stamp_ns(tf.header.stamp),
            parent=tf.header.frame_id,
            child=tf.child_frame_id,
            translation=_xyz(tf.transform.translation),
            quat_wxyz=_wxyz(tf.transform.rotation),
        )
        for tf in msg.transforms
    ]


def robot_from_ros(msg, t_ns: int) -> pt.RobotDescriptionMessage:
    return pt.RobotDescriptionMessage(t_ns, msg.data)


def nonfinite(obj) -> bool:
    """True if any float field or float array of a pipeodo measurement is NaN or inf."""
    for name in type(obj).__slots__:
        v = getattr(obj, name)
        if isinstance(v, np.ndarray):
            if v.dtype.kind == "f" and not np.isfinite(v).all():
                return True
        elif isinstance(v, float):
            if not np.isfinite(v):
                return True
        elif isinstance(v, tuple) and v and isinstance(v[0], float):
            if not np.isfinite(np.asarray(v)).all():
                return True
    return False


# ---------------------------------------------------------------- fast CDR of the high-rate messages
class CdrTemplates:
    """Byte-exact CDR encodings of sensor_msgs/Imu, geometry_msgs/PoseStamped and can_msgs/Frame
    without building message objects: each is a template serialised once by the typestore, with
    the stamp (bytes 4..12 after the encapsulation header) and the varying fields (a fixed tail,
    as no variable-length field follows them) patched in with struct. :meth:`self_check` compares
    them with the typestore on sample values; the writer uses them only if it passes."""

    _STAMP = struct.Struct("<iI")
    _VEC3 = struct.Struct("<3d")
    _POSE = struct.Struct("<7d")
    _CAN = struct.Struct("<I4B8s")

    def __init__(self, store, imu_frame: str = rt.FRAME_BODY) -> None:
        self.store = store
        self.imu_frame = imu_frame  # header.frame_id of the IMU messages (the IMU's tf2 frame)
        self.imu = bytes(store.serialize_cdr(imu_to_ros(pt.ImuSample(0, np.zeros(3), np.zeros(3)), imu_frame),
                                             "sensor_msgs/msg/Imu"))
        self.pose = bytes(store.serialize_cdr(pose_to_ros(pt.Pose(0, np.array([1.0, 0, 0, 0]), np.zeros(3))),
                                              "geometry_msgs/msg/PoseStamped"))
        self.can = bytes(store.serialize_cdr(can_to_ros(pt.CanFrame(0, 0, b"")), "can_msgs/msg/Frame"))
        n = len(self.imu)
        self._imu_gyro = n - 8 * (
            3 + 9 + 3 + 9
        )  # angular_velocity, its covariance, linear_acceleration, its covariance
        self._imu_acc = n - 8 * (3 + 9)
        self._pose_off = len(self.pose) - 8 * 7
        self._can_off = len(self.can) - 16

    def _stamp(self, buf: bytearray, t_ns: int) -> None:
        sec, nsec = divmod(int(t_ns), _NS)
        self._STAMP.pack_into(buf, 4, sec, nsec)

    def imu_cdr(self, t_ns: int, gyro_B, accel_B) -> bytearray:
        buf = bytearray(self.imu)
        self._stamp(buf, t_ns)
        self._VEC3.pack_into(buf, self._imu_gyro, float(gyro_B[0]), float(gyro_B[1]), float(gyro_B[2]))
        self._VEC3.pack_into(buf, self._imu_acc, float(accel_B[0]), float(accel_B[1]), float(accel_B[2]))
        return buf

    def pose_cdr(self, t_ns: int, quat_wxyz, p_WB) -> bytearray:
        buf = bytearray(self.pose)
        self._stamp(buf, t_ns)
        self._POSE.pack_into(buf, self._pose_off, float(p_WB[0]), float(p_WB[1]), float(p_WB[2]),
                             float(quat_wxyz[1]), float(quat_wxyz[2]), float(quat_wxyz[3]), float(quat_wxyz[0]))
        return buf

    def can_cdr(self, m: pt.CanFrame) -> bytearray:
        payload = bytes(m.data)
        if len(payload) > 8:
            raise LogError(
                f"CAN frame at t={m.t_ns} ns id=0x{m.arbitration_id:X}: {len(payload)} data bytes, expected at most 8"
            )
        buf = bytearray(self.can)
        self._stamp(buf, m.t_ns)
        self._CAN.pack_into(buf, self._can_off, int(m.arbitration_id), bool(m.is_remote), bool(m.is_extended),
                            bool(m.is_error), len(payload), payload.ljust(8, b"\0"))
        return buf

    def self_check(self) -> bool:
        """True if the templates reproduce the typestore's bytes on sample values."""
        rng = np.random.default_rng(0)
        ser = self.store.serialize_cdr
        try:
            for t in (0, 1_700_000_000_123_456_789, 2**31 * _NS - 1):
                g, a, q, p = (
                    rng.standard_normal(3),
                    rng.standard_normal(3),
                    rng.standard_normal(4),
                    rng.standard_normal(3),
                )
                imu = ser(imu_to_ros(pt.ImuSample(t, g, a), self.imu_frame), "sensor_msgs/msg/Imu")
                if bytes(self.imu_cdr(t, g, a)) != bytes(imu):
                    return False
                if bytes(self.pose_cdr(t, q, p)) != bytes(
                    ser(pose_to_ros(pt.Pose(t, q, p)), "geometry_msgs/msg/PoseStamped")
                ):
                    return False
                for f in (
                    pt.CanFrame(t, 0x1A5, b"\x01\x02\x03"),
                    pt.CanFrame(t, 0x1ABCDEF, bytes(range(8)), True, False, True),
                    pt.CanFrame(t, 0x80, b""),
                ):
                    if bytes(self.can_cdr(f)) != bytes(ser(can_to_ros(f), "can_msgs/msg/Frame")):
                        return False
        except (struct.error, ValueError, OverflowError):
            return False
        return True
