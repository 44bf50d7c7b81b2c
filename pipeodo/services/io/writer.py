"""Write a run log: a rosbag2 directory (version 9) with MCAP storage, via ``rosbags``.

Crash safety. rosbags' MCAP writer keeps the current chunk in memory and writes it out
when it exceeds 1 MiB, so a slow topic alone could sit in memory for minutes. This
writer closes the pending chunk and flushes + fsyncs the file whenever ``flush_interval_s``
of *log time* has passed since the last flush, so a power cut loses at most that much
(plus the message index and summary, which the reader rebuilds, see
:mod:`pipeodo.services.io.mcap_scan`). It calls ``McapWriter.close_chunk()`` of rosbags 0.11, and
checks that it exists at open.

Header stamps are the measurement times and the bag log time equals the stamp. IMU messages carry
the IMU's frame (``topics.frames.imu``) as ``frame_id``: their values are in I, its mounting on /tf_static. The robot
description (/pipeodo/robot), the extrinsics (/tf_static) and the intrinsics
(/camera/camera_info) are written first, stamped with the time of the first message
(or ``t0_ns`` if given).

Fast path. IMU samples, ground-truth poses and CAN frames (about 90 % of a log's messages)
are serialised from CDR byte templates (:class:`pipeodo.services.io.convert.CdrTemplates`) and their
MCAP message records written the way rosbags' ``McapWriter.write`` does, updating the same
writer state; the bytes on disk are identical (tests/pipeodo/test_log_fastpath.py). It is
enabled only if the templates reproduce the typestore's bytes at open and the rosbags writer
has the expected attributes; otherwise every message goes through rosbags.
``write_imu_batch`` / ``write_pose_batch`` take arrays for callers that have them.

Throughput (tools/bench_log_io.py, x86_64 VM shared by 8 users, 2026-12-13, before the fast
path): IMU write 28 k msg/s (140x the 200 Hz real rate), read 42 k msg/s; 640x480 JPEG
(80 kB) write 2.5 k msg/s (40x the 60 frames/s real rate), read 5.3 k msg/s. With the fast
path, ``pipeodo simulate --sensors imu,can`` produces ~135 k messages per CPU second,
simulation included (tools/bench_simulate.py).
A Raspberry Pi 4 is roughly 3-5x slower per core, which still leaves the recorder a wide margin.
"""

from __future__ import annotations

import logging
import os
import struct
from pathlib import Path

from pipeodo.core import types as pt
from pipeodo.core.config import RobotDescription, robot_to_toml
from pipeodo.core.errors import LogError
from pipeodo.services.io import convert as cv
from pipeodo.services.io import ros_types as rt

log = logging.getLogger(__name__)

# MCAP message record: opcode 0x05, record length, channel id, sequence, log time, publish time
_MCAP_MSG = struct.Struct("<BQHIQQ")
_MCAP_MSG_FIXED = 2 + 4 + 8 + 8


def wheel_odometry_frame(robot: RobotDescription) -> str:
    """The child frame of the wheel odometry pipeodo writes (``topics.frames.wheel_odometry`` or a default)."""
    return robot.topics.frames.wheel_odometry or rt.FRAME_WHEEL_ODOMETRY


def robot_static_transforms(robot: RobotDescription, t_ns: int) -> list[pt.StaticTransform]:
    """The robot's extrinsics as /tf_static entries from the body frame: T_BC, T_BL, T_BI and T_BO
    (frame names from ``robot.topics.frames``)."""
    import numpy as np

    fr = robot.topics.frames
    out = []
    for child, ext in ((fr.camera, robot.camera.T_BC), (fr.lidar, robot.lidar.T_BL), (fr.imu, robot.imu.T_BI),
                       (wheel_odometry_frame(robot), robot.wheel_odometry.T_BO)):
        if not child or child == fr.body:
            continue
        out.append(
            pt.StaticTransform(
                t_ns=int(t_ns),
                parent=fr.body,
                child=child,
                translation=np.array(ext.translation_m, dtype=np.float64),
                quat_wxyz=np.array(ext.quat_wxyz, dtype=np.float64),
            )
        )
    return out


def robot_intrinsics(robot: RobotDescription, t_ns: int) -> pt.CameraIntrinsics:
    c = robot.camera
    return pt.CameraIntrinsics(
        t_ns=int(t_ns),
        width=c.width,
        height=c.height,
        fx=c.fx,
        fy=c.fy,
        cx=c.cx,
        cy=c.cy,
        model=c.model,
        distortion=tuple(c.distortion),
    )


def _qos_transient_local():
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    z = QosTime(0, 0)
    return [
        Qos(QosHistory.KEEP_LAST, 1, QosReliability.RELIABLE, QosDurability.TRANSIENT_LOCAL, z, z,
            QosLiveliness.AUTOMATIC, z, False)
    ]


class LogWriter:
    """Write pipeodo measurements into a new rosbag2/MCAP run log at ``path``.

    ``with LogWriter(path, robot) as w: w.write(msg)``; ``write_text(topic, t_ns, text)``
    for std_msgs/String topics (e.g. /sim/scenario).
    """

    def __init__(self, path: str | Path, robot: RobotDescription, flush_interval_s: float = 1.0,
                 t0_ns: int | None = None) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.path = Path(path)
        self.robot = robot
        if flush_interval_s <= 0:
            raise LogError(f"{self.path}: flush_interval_s must be > 0 (got {flush_interval_s})")
        self.flush_interval_ns = int(round(flush_interval_s * 1e9))
        if self.path.exists():
            raise LogError(f"{self.path}: exists already; a run log is written into a new directory")
        self._store = rt.typestore()
        self._writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        try:
            self._writer.open()
        except Exception as exc:  # rosbags WriterError, OSError
            raise LogError(f"{self.path}: cannot create run log: {exc}") from None
        storage = self._writer.storage
        if not (hasattr(storage, "close_chunk") and hasattr(storage, "chunk") and hasattr(storage, "bio")):
            raise LogError(
                "rosbags' MCAP writer lacks close_chunk(); pipeodo needs rosbags 0.10-0.11 for crash-safe logs"
            )
        self._storage = storage
        # fast path (IMU, ground-truth poses, CAN: ~90 % of the messages): CDR from byte templates
        # and the MCAP message record written as rosbags' McapWriter.write does, without its
        # per-message BytesIO; used only if the templates reproduce the typestore's bytes and the
        # storage has the attributes McapWriter.write updates (rosbags 0.10-0.11).
        from rosbags.rosbag2.writer import CompressionMode

        self._cdr = cv.CdrTemplates(self._store, robot.topics.frames.imu or rt.FRAME_IMU)
        self._fast = (
            self._cdr.self_check()
            and getattr(self._writer, "compression_mode", None) != CompressionMode.MESSAGE
            and all(hasattr(storage, a) for a in ("message_start_time", "message_end_time", "channel_stats"))
            and all(hasattr(storage.chunk, a) for a in ("message_start_time", "message_end_time", "msgs", "bio"))
            and isinstance(getattr(self._writer, "counts", None), dict)
            and all(hasattr(self._writer, a) for a in ("min_timestamp", "max_timestamp"))
        )
        if not self._fast:
            log.info("%s: rosbags internals differ from 0.10-0.11; writing every message through rosbags", self.path)
        self._conns: dict[str, object] = {}
        self._topics = robot.topics
        self._started = False
        self._t0_ns = t0_ns
        self._last_flush_ns: int | None = None
        self._max_ns = 0
        self.counts: dict[str, int] = {}
        self._closed = False
        if t0_ns is not None:
            self._start(int(t0_ns))

    # ------------------------------------------------------------ internals
    def _conn(self, topic: str, msgtype: str):
        c = self._conns.get(topic)
        if c is None:
            qos = _qos_transient_local() if topic in (self._topics.tf_static, self._topics.robot) else ()
            c = self._writer.add_connection(topic, msgtype, typestore=self._store, offered_qos_profiles=qos)
            self._conns[topic] = c
        elif c.msgtype != msgtype:
            raise LogError(f"{self.path}: topic {topic} was written as {c.msgtype}, cannot also write {msgtype}")
        return c

    def _start(self, t_ns: int) -> None:
        self._started = True
        self._last_flush_ns = t_ns
        self._put(self._topics.robot, rt.STRING_TYPE, t_ns, cv.string_to_ros(robot_to_toml(self.robot)))
        self._put(self._topics.tf_static, "tf2_msgs/msg/TFMessage", t_ns,
                  cv.transforms_to_ros(robot_static_transforms(self.robot, t_ns)))
        self._put(self._topics.camera_info, "sensor_msgs/msg/CameraInfo", t_ns,
                  cv.camera_info_to_ros(robot_intrinsics(self.robot, t_ns)))
        self.flush()

    def _admit(self, topic: str, t_ns) -> int:
        """Check the log is open and the stamp valid; start the log at the first message."""
        if self._closed:
            raise LogError(f"{self.path}: run log is closed")
        t_ns = int(t_ns)
        if t_ns < 0:
            raise LogError(f"{self.path}: {topic}: negative stamp {t_ns} ns")
        if not self._started:
            self._start(t_ns if self._t0_ns is None else int(self._t0_ns))
        return t_ns

    def _put(self, topic: str, msgtype: str, t_ns: int, ros_msg) -> None:
        t_ns = self._admit(topic, t_ns)
        conn = self._conn(topic, msgtype)
        self._writer.write(conn, t_ns, self._store.serialize_cdr(ros_msg, msgtype))
        self.counts[topic] = self.counts.get(topic, 0) + 1
        if t_ns > self._max_ns:
            self._max_ns = t_ns
        if self._max_ns - self._last_flush_ns >= self.flush_interval_ns:
            self.flush()

    def _put_cdr(self, topic: str, msgtype: str, t_ns: int, data) -> None:
        """As :meth:`_put` for an already serialised message (fast path only)."""
        t_ns = self._admit(topic, t_ns)
        conn = self._conns.get(topic)
        if conn is None or conn.msgtype != msgtype:
            conn = self._conn(topic, msgtype)
        st = self._storage
        cid = conn.id
        if t_ns < st.message_start_time:
            st.message_start_time = t_ns
        if t_ns > st.message_end_time:
            st.message_end_time = t_ns
        st.channel_stats[cid] += 1
        ch = st.chunk
        if t_ns < ch.message_start_time:
            ch.message_start_time = t_ns
        if t_ns > ch.message_end_time:
            ch.message_end_time = t_ns
        bio = ch.bio
        ch.msgs[cid].append((t_ns, bio.tell()))
        bio.write(_MCAP_MSG.pack(0x05, _MCAP_MSG_FIXED + len(data), cid, 0, t_ns, t_ns))
        bio.write(data)
        if bio.tell() > 2**20:
            st.close_chunk()
        wr = self._writer
        wr.counts[cid] += 1
        if t_ns < wr.min_timestamp:
            wr.min_timestamp = t_ns
        if t_ns > wr.max_timestamp:
            wr.max_timestamp = t_ns
        self.counts[topic] = self.counts.get(topic, 0) + 1
        if t_ns > self._max_ns:
            self._max_ns = t_ns
        if self._max_ns - self._last_flush_ns >= self.flush_interval_ns:
            self.flush()

    # ------------------------------------------------------------ public
    def write_imu_batch(self, t_ns, gyro_B, accel_B) -> None:
        """N IMU samples at once: (N,) int64 stamps, (N, 3) rad/s, (N, 3) m/s^2 (same log as N
        :meth:`write` calls with :class:`~pipeodo.core.types.ImuSample`)."""
        t_ns, gyro_B, accel_B = self._batch("write_imu_batch", t_ns, gyro_B, accel_B)
        if not self._fast:
            for k in range(t_ns.size):
                self.write(pt.ImuSample(int(t_ns[k]), gyro_B[k], accel_B[k]))
            return
        topic, cdr = self._topics.imu, self._cdr
        for t, g, a in zip(t_ns.tolist(), gyro_B.tolist(), accel_B.tolist()):
            self._put_cdr(topic, "sensor_msgs/msg/Imu", t, cdr.imu_cdr(t, g, a))

    def write_pose_batch(self, t_ns, quat_wxyz, p_WB) -> None:
        """N ground-truth poses at once: (N,) int64 stamps, (N, 4) quat_wxyz of R_WB, (N, 3) p_WB."""
        t_ns, quat_wxyz, p_WB = self._batch("write_pose_batch", t_ns, quat_wxyz, p_WB, 4)
        if not self._fast:
            for k in range(t_ns.size):
                self.write(pt.Pose(int(t_ns[k]), quat_wxyz[k], p_WB[k]))
            return
        topic, cdr = self._topics.ground_truth, self._cdr
        for t, q, p in zip(t_ns.tolist(), quat_wxyz.tolist(), p_WB.tolist()):
            self._put_cdr(topic, "geometry_msgs/msg/PoseStamped", t, cdr.pose_cdr(t, q, p))

    def _batch(self, name, t_ns, a, b, na=3):
        import numpy as np

        t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
        A = np.asarray(a, dtype=np.float64)
        B = np.asarray(b, dtype=np.float64)
        if A.shape != (t.size, na) or B.shape != (t.size, 3):
            raise LogError(f"{self.path}: {name}: expected ({t.size},) stamps with ({t.size}, {na}) and ({t.size}, 3) "
                           f"arrays, got {A.shape} and {B.shape}")
        if t.size > 1 and np.any(np.diff(t) < 0):
            raise LogError(f"{self.path}: {name}: stamps must be non-decreasing")
        return t, A, B

    def flush(self) -> None:
        """Close the pending MCAP chunk and force it to disk (fsync)."""
        if self._storage.chunk.msgs:
            self._storage.close_chunk()
        self._storage.bio.flush()
        try:
            os.fsync(self._storage.bio.fileno())
        except OSError:  # pragma: no cover - e.g. a filesystem without fsync
            log.debug("fsync failed on %s", self.path)
        self._last_flush_ns = self._max_ns

    def write(self, msg: pt.Measurement) -> None:
        """Write one measurement on its topic (dispatch on type, see docs/architecture.md)."""
        T = self._topics
        if self._fast:
            if isinstance(msg, pt.ImuSample):
                self._put_cdr(
                    T.imu, "sensor_msgs/msg/Imu", msg.t_ns, self._cdr.imu_cdr(msg.t_ns, msg.gyro_B, msg.accel_B)
                )
                return
            if isinstance(msg, pt.Pose):
                self._put_cdr(T.ground_truth, "geometry_msgs/msg/PoseStamped", msg.t_ns,
                              self._cdr.pose_cdr(msg.t_ns, msg.quat_wxyz, msg.p_WB))
                return
            if isinstance(msg, pt.CanFrame):
                self._put_cdr(T.can, "can_msgs/msg/Frame", msg.t_ns, self._cdr.can_cdr(msg))
                return
        if isinstance(msg, pt.ImuSample):
            self._put(T.imu, "sensor_msgs/msg/Imu", msg.t_ns, cv.imu_to_ros(msg, self._cdr.imu_frame))
        elif isinstance(msg, pt.ImageFrame):
            if msg.kind == "visual":
                topic = T.camera_visual
            elif msg.kind == "profile":
                topic = T.camera_profile
            else:
                raise LogError(f"image at t={msg.t_ns} ns: kind {msg.kind!r}, expected 'visual' or 'profile'")
            self._put(topic, "sensor_msgs/msg/CompressedImage", msg.t_ns, cv.image_to_ros(msg))
        elif isinstance(msg, pt.PointCloud):
            self._put(T.lidar, "sensor_msgs/msg/PointCloud2", msg.t_ns, cv.pointcloud_to_ros(msg))
        elif isinstance(msg, pt.CanFrame):
            self._put(T.can, "can_msgs/msg/Frame", msg.t_ns, cv.can_to_ros(msg))
        elif isinstance(msg, pt.Pose):
            self._put(T.ground_truth, "geometry_msgs/msg/PoseStamped", msg.t_ns, cv.pose_to_ros(msg))
        elif isinstance(msg, pt.Odometry):
            self._put(T.odometry, "nav_msgs/msg/Odometry", msg.t_ns, cv.odometry_to_ros(msg))
        elif isinstance(msg, pt.TwistMeasurement):
            self._put(T.wheel_odometry, "nav_msgs/msg/Odometry", msg.t_ns,
                      cv.twist_to_ros(msg, child_frame_id=wheel_odometry_frame(self.robot)))
        elif isinstance(msg, pt.GpsFix):
            self._put(T.gps, "sensor_msgs/msg/NavSatFix", msg.t_ns, cv.gps_to_ros(msg))
        elif isinstance(msg, pt.CameraIntrinsics):
            self._put(T.camera_info, "sensor_msgs/msg/CameraInfo", msg.t_ns, cv.camera_info_to_ros(msg))
        elif isinstance(msg, pt.StaticTransform):
            self._put(T.tf_static, "tf2_msgs/msg/TFMessage", msg.t_ns, cv.transforms_to_ros([msg]))
        elif isinstance(msg, pt.RobotDescriptionMessage):
            self._put(T.robot, rt.STRING_TYPE, msg.t_ns, cv.string_to_ros(msg.toml))
        else:
            raise LogError(
                f"{self.path}: no run-log topic for {type(msg).__name__}"
                + (" (log the CanFrame it was decoded from)" if isinstance(msg, pt.EncoderReading) else "")
            )

    def write_text(self, topic: str, t_ns: int, text: str) -> None:
        """A std_msgs/String message on ``topic`` (e.g. the scenario TOML on /sim/scenario)."""
        if not topic.startswith("/"):
            raise LogError(f"{self.path}: topic names start with '/' (got {topic!r})")
        self._put(topic, rt.STRING_TYPE, t_ns, cv.string_to_ros(text))

    def close(self) -> None:
        if self._closed:
            return
        if not self._started:
            self._start(0 if self._t0_ns is None else int(self._t0_ns))
        self._closed = True
        self._writer.close()

    def __enter__(self) -> "LogWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        # close in every case: a crash of the caller must not cost the data already logged
        self.close()
