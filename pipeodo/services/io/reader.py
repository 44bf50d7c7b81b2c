"""Read a run log (or any ROS 1 / ROS 2 bag) as a time-ordered stream of pipeodo.core.types.

``open_log(path, robot=None)`` accepts a rosbag2 directory (MCAP or sqlite3 storage), a
bare ``.mcap`` file or a ROS 1 ``.bag``. The topic map comes from the robot description:
the one given, else the TOML the log carries on /pipeodo/robot, else the reference
defaults with a warning (a foreign bag should come with ``-c ROBOT.toml``).

Behaviour on bad input (each is tested):

* missing path, or a file that is no bag: :class:`~pipeodo.core.errors.LogError` naming it;
* an MCAP file cut off mid-write (no footer): read up to its last complete chunk, with a
  warning saying how many messages/seconds were lost (when metadata.yaml still knows the
  totals) or how many bytes of the incomplete tail were dropped; ``log.lost`` keeps the text;
* a mapped topic whose type in the bag differs from the expected one: LogError naming
  the topic, the type found and the type(s) expected (wheel odometry: nav_msgs/Odometry or
  geometry_msgs/TwistWithCovarianceStamped, :data:`pipeodo.services.io.ros_types.ACCEPTED_TYPES`);
* a mapped topic absent from the bag: reported (logged at info, ``log.missing``), an error
  only through :meth:`RunLog.require`;
* NaN/inf in a message: the message **is yielded** (the health monitor must see the
  fault, and dropping would hide a stuck or failing sensor) and counted in
  ``log.health.nonfinite[topic]``, with one warning per topic. Point clouds are the
  exception: non-finite points mean "no return" in ROS and are dropped from the cloud;
* a message that does not deserialise: skipped, counted in ``log.health.undecodable``,
  one warning per topic.

Messages stream: the reader holds at most the chunks that overlap in time (MCAP chunks
are 1 MiB or one flush interval), never the whole log. Ordering is by bag log time; ``t_ns``
of each yielded object is its header stamp (equal to the log time in pipeodo's logs).

Cost (a 10-minute log with camera, LiDAR and ground truth: 312 k messages, 1.3 GB). Opening
reads the summary and the message indexes only (0.1 s; it was a scan of the whole log per
topic, ~4.8 s, before rosbags 0.11 moved ``Reader.paths``). A complete MCAP file is read
through its message index (:mod:`pipeodo.services.io.mcap_index`): only the records of the selected
topics are touched, in rosbags' order; ``stamps`` is vectorised from the same index. The
high-rate types (IMU, CAN, poses, compressed images) decode with :mod:`pipeodo.services.io.cdr_read`
instead of rosbags' generic deserialiser: IMU + CAN as pipeodo types 2.8 -> 0.9 CPU s. Either
falls back to rosbags for anything it does not handle (ROS 1, sqlite3, big-endian CDR, a chunk
without index); ``fast_decode = False`` forces the generic deserialiser.
"""

from __future__ import annotations

import logging
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeodo.core import types as pt
from pipeodo.core.config import RobotDescription, robot_from_toml
from pipeodo.core.errors import LogError
from pipeodo.services.io import cdr_read
from pipeodo.services.io import convert as cv
from pipeodo.services.io import ros_types as rt
from pipeodo.services.io.sources import AnyReaderSource, McapFileSource, RecoveredMcapSource, TopicInfo

log = logging.getLogger(__name__)

__all__ = ["open_log", "RunLog", "TopicInfo", "LogHealth"]

_ROS1_MAGIC = b"#ROSBAG V2.0"
_SQLITE_MAGIC = b"SQLite format 3\x00"
_MCAP_MAGIC = b"\x89MCAP0\r\n"

# pipeodo type -> topic-map keys it comes from
TYPE_KEYS: dict[type, tuple[str, ...]] = {
    pt.ImuSample: ("imu",),
    pt.ImageFrame: ("camera_visual", "camera_profile"),
    pt.CameraIntrinsics: ("camera_info",),
    pt.PointCloud: ("lidar",),
    pt.CanFrame: ("can",),
    pt.GpsFix: ("gps",),
    pt.StaticTransform: ("tf_static",),
    pt.RobotDescriptionMessage: ("robot",),
    pt.Pose: ("ground_truth",),
    pt.Odometry: ("odometry",),
    pt.TwistMeasurement: ("wheel_odometry",),
}


@dataclass
class LogHealth:
    """Counts of flagged messages per topic, filled while messages are read."""

    nonfinite: dict[str, int] = field(default_factory=dict)
    undecodable: dict[str, int] = field(default_factory=dict)


def _converter(key: str, topic: str):
    if key == "imu":
        return lambda m, t: cv.imu_from_ros(m)
    if key == "camera_visual":
        return lambda m, t: cv.image_from_ros(m, "visual")
    if key == "camera_profile":
        return lambda m, t: cv.image_from_ros(m, "profile")
    if key == "camera_info":
        return lambda m, t: cv.camera_info_from_ros(m)
    if key == "lidar":
        return lambda m, t: cv.pointcloud_from_ros(m, topic)
    if key == "can":
        return lambda m, t: cv.can_from_ros(m)
    if key == "gps":
        return lambda m, t: cv.gps_from_ros(m)
    if key == "tf_static":
        return lambda m, t: cv.transforms_from_ros(m)
    if key == "robot":
        return lambda m, t: cv.robot_from_ros(m, t)
    if key == "ground_truth":
        return lambda m, t: cv.pose_from_ros(m)
    if key == "odometry":
        return lambda m, t: cv.odometry_from_ros(m)
    if key == "wheel_odometry":
        return lambda m, t: cv.twist_from_ros(m)
    raise KeyError(key)


def _read_metadata(d: Path) -> dict | None:
    meta = d / "metadata.yaml"
    if not meta.is_file():
        return None
    try:
        from ruamel.yaml import YAML

        data = YAML(typ="safe").load(meta.read_text(encoding="utf-8"))
        return data["rosbag2_bagfile_information"]
    except Exception as exc:  # noqa: BLE001
        raise LogError(f"{meta}: not a valid rosbag2 metadata file: {exc}") from None


def _not_a_log(path: Path, head: bytes) -> LogError:
    try:
        text = head.decode("utf-8")
        looks = " (it looks like a text file)" if text.isprintable() or "\n" in text else ""
    except UnicodeDecodeError:
        looks = ""
    return LogError(
        f"{path}: not a run log{looks}: expected a rosbag2 directory (metadata.yaml + .mcap/.db3), "
        f"an .mcap file or a ROS 1 .bag; the file starts with {head[:16]!r}"
    )


def _open_mcap(path: Path):
    """(source, recovered?) for an MCAP file: indexed read, else recovery."""
    from rosbags.rosbag2.errors import ReaderError

    try:
        return McapFileSource(path), False
    except ReaderError as exc:
        log.debug("%s: indexed read failed (%s); recovering", path, exc)
    except LogError:
        raise
    except Exception as exc:  # noqa: BLE001 - damaged summary: recover from the records
        log.debug("%s: indexed read failed (%s); recovering", path, exc)
    src = RecoveredMcapSource(path)
    return src, not (src.scan.complete and not src.scan.damaged)


def _open_source(path: Path):
    """(source, recovered, metadata or None)."""
    if not path.exists():
        raise LogError(f"{path}: run log not found")
    if path.is_dir():
        meta = _read_metadata(path)
        mcaps = sorted(path.glob("*.mcap"))
        if meta is not None:
            try:
                return AnyReaderSource(path), False, meta
            except LogError:
                if meta.get("storage_identifier") != "mcap" or len(mcaps) != 1:
                    raise
                src = RecoveredMcapSource(mcaps[0])
                if src.scan.complete and not src.scan.damaged:
                    raise  # the MCAP file is intact: the error is elsewhere (metadata, types)
                return src, True, meta
        if len(mcaps) == 1:
            src, rec = _open_mcap(mcaps[0])
            return src, rec, None
        if len(mcaps) > 1:
            raise LogError(f"{path}: {len(mcaps)} .mcap files but no metadata.yaml; open one .mcap file at a time")
        raise LogError(f"{path}: not a run log: the directory has neither metadata.yaml nor an .mcap file")
    with path.open("rb") as f:
        head = f.read(16)
    if not head:
        raise LogError(f"{path}: empty file, not a run log")
    if len(head) < len(_MCAP_MAGIC) and _MCAP_MAGIC.startswith(head):
        raise LogError(f"{path}: MCAP file cut off within its first {len(_MCAP_MAGIC)} bytes; it holds no data")
    if head.startswith(_MCAP_MAGIC):
        src, rec = _open_mcap(path)
        return src, rec, None
    if head.startswith(_ROS1_MAGIC):
        if path.suffix != ".bag":
            raise LogError(f"{path}: a ROS 1 bag must be named *.bag to be read")
        return AnyReaderSource(path), False, None
    if head.startswith(_SQLITE_MAGIC):
        raise LogError(f"{path}: an sqlite3 rosbag2 file; open its directory (with metadata.yaml) instead")
    raise _not_a_log(path, head)


class RunLog:
    """An open run log; see :func:`open_log`."""

    def __init__(self, path: Path, source, robot: RobotDescription | None, recovered: bool, meta: dict | None) -> None:
        self.path = path
        self._src = source
        self.kind: str = source.kind
        self.topics: dict[str, TopicInfo] = dict(sorted(source.topics.items()))
        self.health = LogHealth()
        self.recovered = recovered
        self.lost: str | None = None
        firsts = [i.first_ns for i in self.topics.values() if i.first_ns is not None]
        lasts = [i.last_ns for i in self.topics.values() if i.last_ns is not None]
        self.start_ns: int | None = min(firsts) if firsts else None
        self.end_ns: int | None = max(lasts) if lasts else None
        if recovered:
            self._report_loss(meta)
        self.robot = self._resolve_robot(robot)
        self._check_types()
        self._conv: dict[str, tuple[str, object]] = {}
        # fast CDR decoders of the high-rate types (pipeodo.services.io.cdr_read): ROS 2 bags only, and
        # only where the topic has the expected type; None -> the generic deserialiser
        self._fast: dict[str, object] = {}
        for key, topic in self.robot.topics.topic_names().items():
            if topic in self.topics and topic not in self._conv:
                self._conv[topic] = (key, _converter(key, topic))
                fast = None if source.ros1 else cdr_read.decoder_for(key)
                if fast is not None:
                    self._fast[topic] = fast
        self.missing: list[tuple[str, str]] = [
            (k, t) for k, t in self.robot.topics.topic_names().items() if t not in self.topics
        ]
        if self.missing:
            log.info(
                "%s: topics of the topic map not in the log: %s", path, ", ".join(f"{k}={t}" for k, t in self.missing)
            )
        self._warned: set[tuple[str, str]] = set()
        # extrinsics taken from /tf_static (pipeodo.app.extrinsics.robot_for_log fills robot and this)
        self.extrinsics_from_tf: list = []
        self.fast_decode = True  # False: every message through the generic deserialiser (tests, benchmarks)

    # ------------------------------------------------------------ set-up
    @property
    def duration_s(self) -> float:
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) * 1e-9

    @property
    def message_count(self) -> int:
        return sum(i.count for i in self.topics.values())

    def _report_loss(self, meta: dict | None) -> None:
        n = self.message_count
        scan = getattr(self._src, "scan", None)
        if scan is not None and scan.complete:  # footer present: damaged chunks, not a cut
            self.lost = (
                f"{self.path}: {len(scan.damaged)} damaged MCAP chunk(s) skipped (first at byte {scan.damaged[0]}); "
                f"read {n} messages from the intact chunks"
            )
            log.warning("%s", self.lost)
            return
        damaged = f"; {len(scan.damaged)} damaged chunk(s) skipped as well" if scan is not None and scan.damaged else ""
        tail = f"up to t={self.end_ns * 1e-9:.3f} s" if self.end_ns is not None else "(no message survived)"
        if meta is not None and "message_count" in meta:
            expected = int(meta["message_count"])
            end = int(meta["starting_time"]["nanoseconds_since_epoch"]) + int(meta["duration"]["nanoseconds"])
            lost_s = (
                (end - self.end_ns) * 1e-9 if self.end_ns is not None else int(meta["duration"]["nanoseconds"]) * 1e-9
            )
            self.lost = (
                f"{self.path}: log is cut off (MCAP file without footer); read {n} of {expected} messages {tail}: "
                f"lost {expected - n} messages ({lost_s:.3f} s) after the last complete chunk{damaged}"
            )
        else:
            lost_bytes = scan.lost_bytes if scan is not None else 0
            self.lost = (
                f"{self.path}: log is cut off mid-write (MCAP file without footer, e.g. "
                f"a power cut); read {n} messages "
                f"{tail}, up to the last complete chunk; lost the incomplete tail of {lost_bytes} bytes "
                f"(at most one flush interval of data){damaged}"
            )
        log.warning("%s", self.lost)

    def _resolve_robot(self, robot: RobotDescription | None) -> RobotDescription:
        if robot is not None:
            return robot
        topic = RobotDescription().topics.robot
        text = self.text(topic) if topic in self.topics else None
        if text is None:
            log.warning(
                "%s: foreign bag without a robot description on %s; using the reference robot's defaults "
                "(topic map, extrinsics, noise); pass -c ROBOT.toml",
                self.path,
                topic,
            )
            return RobotDescription()
        return robot_from_toml(text, f"{self.path} ({topic})")

    def _check_types(self) -> None:
        for key, topic in self.robot.topics.topic_names().items():
            info = self.topics.get(topic)
            if info is None:
                continue
            found = rt.normalize_msgtype(info.msgtype)
            expected = rt.accepted_types(key)
            if found not in expected:
                raise LogError(
                    f"{self.path}: topic {topic} (topic map '{key}') has type {found}, expected {' or '.join(expected)}"
                )

    # ------------------------------------------------------------ queries
    def require(self, keys: Iterable[str]) -> None:
        """Raise LogError unless every topic-map key (e.g. "imu", "lidar") has messages."""
        tm = self.robot.topics.topic_names()
        lacking = []
        for key in keys:
            if key not in tm:
                raise LogError(f"unknown topic-map key {key!r}; expected one of {', '.join(tm)}")
            info = self.topics.get(tm[key])
            if info is None or info.count == 0:
                lacking.append(f"{tm[key]} ({key}, {rt.TOPIC_TYPES[key]})")
        if lacking:
            raise LogError(
                f"{self.path}: required topic(s) missing or empty: {', '.join(lacking)}; "
                f"the log has: {', '.join(self.topics) or 'no topics'}"
            )

    def text(self, topic: str) -> str | None:
        """The first std_msgs/String on ``topic``, or None."""
        info = self.topics.get(topic)
        if info is None or info.count == 0:
            return None
        if rt.normalize_msgtype(info.msgtype) != rt.STRING_TYPE:
            raise LogError(f"{self.path}: topic {topic} has type {info.msgtype}, expected {rt.STRING_TYPE}")
        for _, msgtype, _, data in self._src.raw([topic]):
            return self._src.deserialize(data, msgtype).data
        return None

    def raw(self, topics: Iterable[str] | None = None, start_ns: int | None = None, end_ns: int | None = None):
        """(topic, msgtype, log_time_ns, rawdata) in log-time order, undecoded; end inclusive."""
        ts = list(self.topics) if topics is None else [t for t in topics if t in self.topics]
        stop = None if end_ns is None else int(end_ns) + 1
        return self._src.raw(ts, start_ns, stop)

    def header_stamp_offsets(self) -> dict[str, bool]:
        """{topic: True if its messages start with a std_msgs/Header} (raw stamp parsing)."""
        defs = self._src.fielddefs()
        out = {}
        for topic, info in self.topics.items():
            d = defs.get(info.msgtype) or defs.get(rt.normalize_msgtype(info.msgtype))
            first = d[1][0] if d and d[1] else None
            out[topic] = bool(first and first[0] == "header" and str(first[1][1]).endswith("Header"))
        return out

    def stamps(self, topics: Iterable[str] | None = None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """{topic: (log_ns, header_ns)} int64 arrays in log order, without deserialising.

        header_ns equals log_ns for types without a header. Reads the log once (16 bytes
        kept per message).
        """
        from array import array

        has_header = self.header_stamp_offsets()
        ts = list(self.topics) if topics is None else list(topics)
        fast = getattr(self._src, "stamps", None)
        got = fast([t for t in ts if t in self.topics], has_header) if fast is not None else None
        if got is not None:  # from the MCAP message indexes, vectorised (pipeodo.services.io.mcap_index)
            empty = np.zeros(0, dtype=np.int64)
            return {t: got.get(t, (empty, empty)) for t in ts}
        logt = {t: array("q") for t in ts}
        hdrt = {t: array("q") for t in ts}
        unpack_le = struct.Struct("<iI").unpack_from
        unpack_be = struct.Struct(">iI").unpack_from
        ros1 = self._src.ros1
        for topic, _, t, data in self.raw(ts):
            logt[topic].append(t)
            if has_header.get(topic) and len(data) >= 12:
                if ros1:
                    sec, nsec = unpack_le(data, 4)
                else:
                    sec, nsec = (unpack_le if data[1] == 1 else unpack_be)(data, 4)
                hdrt[topic].append(sec * 1_000_000_000 + nsec)
            else:
                hdrt[topic].append(t)
        return {
            t: (np.frombuffer(logt[t], dtype=np.int64).copy(), np.frombuffer(hdrt[t], dtype=np.int64).copy())
            for t in ts
        }

    def _warn_once(self, topic: str, what: str, msg: str) -> None:
        if (topic, what) not in self._warned:
            self._warned.add((topic, what))
            log.warning("%s", msg)

    def messages(self, types: Iterable[type] | None = None, start_ns: int | None = None,
                 end_ns: int | None = None) -> Iterator[pt.Measurement]:
        """pipeodo.core.types objects from the mapped topics, in log-time order; ``end_ns`` inclusive.

        ``types``: pipeodo classes to yield (e.g. ``{ImuSample, PointCloud}``), None = all.
        """
        if types is None:
            topics = list(self._conv)
        else:
            tm = self.robot.topics.topic_names()
            keys = set()
            for ty in types:
                if ty not in TYPE_KEYS:
                    raise LogError(f"no log topic carries {getattr(ty, '__name__', ty)}; expected one of "
                                   + ", ".join(k.__name__ for k in TYPE_KEYS))
                keys.update(TYPE_KEYS[ty])
            topics = [t for t in dict.fromkeys(tm[k] for k in keys) if t in self._conv]
        src = self._src
        health = self.health
        fast = self._fast if self.fast_decode else {}
        for topic, msgtype, t, data in self.raw(topics, start_ns, end_ns):
            f = fast.get(topic)
            if f is not None:
                got = f(data)
                if got is not None:
                    m, bad = got
                    if bad:
                        health.nonfinite[topic] = health.nonfinite.get(topic, 0) + 1
                        self._warn_once(topic, "nonfinite", f"{self.path}: {topic}: message at t={m.t_ns * 1e-9:.6f} s "
                                        f"holds NaN/inf; yielded and counted in log.health.nonfinite")
                    yield m
                    continue
            key, conv = self._conv[topic]
            try:
                out = conv(src.deserialize(data, msgtype), t)
            except LogError:
                raise
            except Exception as exc:  # noqa: BLE001 - one bad message must not end a replay
                health.undecodable[topic] = health.undecodable.get(topic, 0) + 1
                self._warn_once(topic, "undecodable", f"{self.path}: {topic}: message at log time {t * 1e-9:.6f} s "
                                f"does not decode as {msgtype} ({exc}); skipped, counted in log.health.undecodable")
                continue
            for m in out if isinstance(out, list) else (out,):
                if cv.nonfinite(m):
                    health.nonfinite[topic] = health.nonfinite.get(topic, 0) + 1
                    self._warn_once(topic, "nonfinite", f"{self.path}: {topic}: message at t={m.t_ns * 1e-9:.6f} s "
                                    f"holds NaN/inf; yielded and counted in log.health.nonfinite")
                yield m

    # ------------------------------------------------------------ lifetime
    def close(self) -> None:
        self._src.close()

    def __enter__(self) -> "RunLog":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"RunLog({str(self.path)!r}, {self.kind}, {len(self.topics)} topics, {self.duration_s:.1f} s)"


def open_log(path: str | Path, robot: RobotDescription | None = None) -> RunLog:
    """Open a run log or a foreign bag; see the module docstring."""
    p = Path(path)
    src, recovered, meta = _open_source(p)
    try:
        return RunLog(p, src, robot, recovered, meta)
    except BaseException:
        src.close()
        raise
