"""Raw message sources behind :func:`pipeodo.services.io.reader.open_log` (one per container kind).

Every source offers ``topics`` ({topic: TopicInfo}), ``raw(topics, start_ns, stop_ns)``
yielding ``(topic, msgtype, log_time_ns, rawdata)`` ordered by log time, ``deserialize(raw,
msgtype)``, ``ros1`` (serialisation of the raw bytes) and ``close()``.

* :class:`AnyReaderSource`: rosbag2 directories (MCAP or sqlite3, with metadata.yaml) and
  ROS 1 ``.bag`` files through rosbags' AnyReader; per-topic first/last stamps from the
  MCAP chunk message indexes, the ROS 1 connection indexes or one SQL query.
* :class:`McapFileSource`: a bare ``.mcap`` file with its summary (rosbags' McapReader).
* :class:`RecoveredMcapSource`: an MCAP file without a (valid) footer, read by
  :mod:`pipeodo.services.io.mcap_scan`.
"""

from __future__ import annotations

import logging
import struct
from pathlib import Path
from typing import NamedTuple

import numpy as np

from pipeodo.core.errors import LogError
from pipeodo.services.io import ros_types as rt

log = logging.getLogger(__name__)


class TopicInfo(NamedTuple):
    """One topic of a log: ROS message type, message count, first and last log time (ns)."""

    msgtype: str
    count: int
    first_ns: int | None
    last_ns: int | None


def _typestore_with(defs: list[tuple[str, str, str]]):
    """pipeodo's base types plus the definitions a bag carries ((name, encoding, text))."""
    from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

    typs = dict(rt.typestore().fielddefs)
    for name, enc, text in defs:
        if not text:
            continue
        try:
            if enc == "ros2msg":
                typs.update(get_types_from_msg(text, name))
            elif enc in ("ros2idl", "omgidl"):
                sep = "=" * 80 + "\n"
                parts = text.split(sep)[1:] if text.startswith(sep + "IDL: ") else [text]
                for part in parts:
                    typs.update(get_types_from_idl(part.split("\n", 1)[1] if part.startswith("IDL: ") else part))
        except Exception as exc:  # noqa: BLE001 - a broken definition only matters if the type is read
            log.debug("cannot parse the definition of %s: %s", name, exc)
    store = get_typestore(Stores.EMPTY)
    store.register(typs)
    return store


def _mcap_first_last(path: Path) -> dict[str, tuple[int, int]]:
    """{topic: (first, last)} log time from the chunk message indexes of a complete MCAP."""
    from rosbags.rosbag2.storage_mcap import McapReader

    reader = McapReader(path)
    reader.open()
    try:
        return _mcap_reader_first_last(reader, path)
    finally:
        reader.close()


def _mcap_reader_first_last(reader, path: Path) -> dict[str, tuple[int, int]]:
    """{topic: (first, last)} from an open rosbags McapReader (its chunk indexes, parsed at open):
    per channel, the message index records of only the chunks that can hold its first or its
    last message, so the cost does not grow with the log (a scan of the messages would read it
    all: ~4 s per open on a 10-minute log with camera and LiDAR)."""
    out: dict[str, tuple[int, int]] = {}
    chunks = reader.chunks
    with Path(path).open("rb") as f:

        def index_times(offset: int) -> list[int]:
            f.seek(offset)
            hdr = f.read(15)
            if len(hdr) < 15 or hdr[0] != 0x07:
                return []
            (n,) = struct.unpack_from("<I", hdr, 11)
            data = f.read(n)
            return [t for t, _ in struct.iter_unpack("<QQ", data)]

        for cid, ch in reader.channels.items():
            cs = [c for c in chunks if cid in c.message_index_offsets]
            if not cs:
                continue
            first = 2**63 - 1
            for c in sorted(cs, key=lambda c: c.message_start_time):
                if c.message_start_time > first:
                    break
                first = min([first, *index_times(c.message_index_offsets[cid])])
            last = -1
            for c in sorted(cs, key=lambda c: -c.message_end_time):
                if c.message_end_time < last:
                    break
                last = max([last, *index_times(c.message_index_offsets[cid])])
            prev = out.get(ch.topic)
            if prev:
                first, last = min(first, prev[0]), max(last, prev[1])
            out[ch.topic] = (first, last)
    return out


def _sqlite_first_last(paths: list[Path]) -> dict[str, tuple[int, int]]:
    import sqlite3

    out: dict[str, tuple[int, int]] = {}
    for p in paths:
        con = sqlite3.connect(f"file:{p}?mode=ro", uri=True)
        try:
            rows = con.execute(
                "SELECT t.name, MIN(m.timestamp), MAX(m.timestamp) FROM messages m "
                "JOIN topics t ON m.topic_id = t.id GROUP BY t.name"
            ).fetchall()
        finally:
            con.close()
        for name, a, b in rows:
            prev = out.get(name)
            out[name] = (min(a, prev[0]), max(b, prev[1])) if prev else (a, b)
    return out


def _indexed(storage, topics: dict[str, list]):
    """(IndexedMcap, {topic: [(channel id, msgtype)]}) for an open rosbags McapReader whose chunks
    index every channel, else None (then rosbags reads). ``topics``: the source's connections per
    topic; a channel is used only if its type is the one those connections name."""
    from pipeodo.services.io.mcap_index import IndexedMcap

    if not getattr(storage, "chunks", None) or not hasattr(storage, "channels"):
        return None
    try:
        idx = IndexedMcap(storage, storage.path)
    except Exception as exc:  # noqa: BLE001 - an unexpected rosbags layout: rosbags reads
        log.debug("%s: no indexed reading (%s)", getattr(storage, "path", "?"), exc)
        return None
    if not idx.usable:
        return None
    by_topic: dict[str, list] = {}
    for conn in storage.connections:
        want = {c.msgtype for c in topics.get(conn.topic, [])}
        if conn.msgtype not in want:
            return None
        by_topic.setdefault(conn.topic, []).append((conn.id, conn.msgtype))
    return idx, by_topic


def _indexed_raw(path, indexed, topics, start_ns, stop_ns):
    idx, by_topic = indexed
    meta = {cid: (t, mt) for t in topics for cid, mt in by_topic.get(t, ())}
    if not meta:
        return
    try:
        for cid, t, data in idx.messages(meta, start_ns, stop_ns):
            topic, mt = meta[cid]
            yield topic, mt, t, data
    except Exception as exc:  # noqa: BLE001 - DamagedMcap, struct/IO errors on a damaged file
        raise LogError(f"{path}: damaged log, reading stopped: {exc}") from None


def _indexed_stamps(path, indexed, topics, has_header: dict[str, bool]):
    idx, by_topic = indexed
    cids = {cid: t for t in topics for cid, _ in by_topic.get(t, ())}
    try:
        got = idx.stamps(cids, {cid: bool(has_header.get(t)) for cid, t in cids.items()})
    except Exception as exc:  # noqa: BLE001 - DamagedMcap, IO errors
        raise LogError(f"{path}: damaged log, reading stopped: {exc}") from None
    out = {}
    for t in topics:
        parts = [got[cid] for cid, _ in by_topic.get(t, ()) if cid in got]
        if not parts:
            out[t] = (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64))
            continue
        lt = np.concatenate([p[0] for p in parts])
        ht = np.concatenate([p[1] for p in parts])
        order = np.argsort(lt, kind="stable")
        out[t] = (lt[order], ht[order])
    return out


class AnyReaderSource:
    """rosbag2 directory or ROS 1 bag through rosbags' AnyReader."""

    def __init__(self, path: Path) -> None:
        from rosbags.highlevel import AnyReader

        self.path = path
        self.ros1 = path.is_file()
        self.kind = "ROS 1 bag" if self.ros1 else "rosbag2"
        try:
            self._reader = AnyReader([path], default_typestore=rt.typestore())
            self._reader.open()
        except Exception as exc:  # AnyReaderError, ReaderError, yaml errors
            raise LogError(f"{path}: cannot read {self.kind}: {exc}") from None
        r = self._reader
        self._conns: dict[str, list] = {}
        for c in r.connections:
            self._conns.setdefault(c.topic, []).append(c)
        first_last = self._first_last()
        # one MCAP file (pipeodo's logs): the selected channels' records by their message index
        self._idx = None
        storages = [] if self.ros1 else list(getattr(getattr(r.readers[0], "storage", None), "storages", None) or [])
        if len(r.readers) == 1 and len(storages) == 1:
            self._idx = _indexed(storages[0], self._conns)
        self.topics: dict[str, TopicInfo] = {}
        for topic, conns in self._conns.items():
            fl = first_last.get(topic, (None, None))
            count = sum(c.msgcount for c in conns)
            self.topics[topic] = TopicInfo(
                rt.normalize_msgtype(conns[0].msgtype), count, fl[0] if count else None, fl[1] if count else None
            )

    def _first_last(self) -> dict[str, tuple[int, int]]:
        r = self._reader
        out: dict[str, tuple[int, int]] = {}
        try:
            if self.ros1:
                for sub in r.readers:
                    for c in sub.connections:
                        idx = sub.indexes.get(c.id)
                        if idx:
                            a, b = idx[0].time, idx[-1].time
                            prev = out.get(c.topic)
                            out[c.topic] = (min(a, prev[0]), max(b, prev[1])) if prev else (a, b)
                return out
            sub = r.readers[0]
            # the storage readers rosbags opened (rosbags 0.11: Reader.storage.storages), else the
            # file paths (older rosbags: Reader.paths)
            storages = list(getattr(getattr(sub, "storage", None), "storages", None) or [])
            files = [Path(x.path) for x in storages] if storages else [Path(p) for p in getattr(sub, "paths", [])]
            if files and all(p.suffix == ".mcap" for p in files):
                for k, p in enumerate(files):
                    st = storages[k] if storages else None
                    fl = (
                        _mcap_reader_first_last(st, p)
                        if st is not None and hasattr(st, "chunks")
                        else _mcap_first_last(p)
                    )
                    for topic, (a, b) in fl.items():
                        prev = out.get(topic)
                        out[topic] = (min(a, prev[0]), max(b, prev[1])) if prev else (a, b)
                return out
            if all(p.suffix == ".db3" for p in files):
                return _sqlite_first_last(files)
        except Exception as exc:  # noqa: BLE001 - fall back to a scan of the log times
            log.debug("%s: no index for first/last stamps (%s); scanning", self.path, exc)
        by_conn = {c.id: c.topic for c in r.connections}  # one pass over the log, not one per topic
        for c, t, _ in r.messages(connections=list(r.connections)):
            topic = by_conn.get(c.id, c.topic)
            a, b = out.get(topic, (t, t))
            out[topic] = (min(a, t), max(b, t))
        return out

    def raw(self, topics, start_ns=None, stop_ns=None):
        yield from _raw(
            self,
            topics,
            start_ns,
            stop_ns,
            lambda conns: self._reader.messages(connections=conns, start=start_ns, stop=stop_ns),
        )

    def stamps(self, topics, has_header):
        """{topic: (log_ns, header_ns)} from the message indexes (vectorised), or None: read the messages."""
        return None if self._idx is None else _indexed_stamps(self.path, self._idx, topics, has_header)

    def deserialize(self, data, msgtype):
        return self._reader.deserialize(data, msgtype)

    def fielddefs(self):
        return self._reader.typestore.fielddefs

    def close(self) -> None:
        if self._idx is not None:
            self._idx[0].close()
        self._reader.close()


def _raw(src, topics, start_ns, stop_ns, read):
    """(topic, msgtype, log_ns, cdr) of ``topics`` for a source with ``path``, ``_idx`` (the MCAP message
    index, or None) and ``_conns``; ``read(connections)`` is the rosbags reader's message iterator."""
    if src._idx is not None:
        yield from _indexed_raw(src.path, src._idx, topics, start_ns, stop_ns)
        return
    conns = [c for t in topics for c in src._conns.get(t, [])]
    if not conns:
        return
    try:
        for c, t, data in read(conns):
            yield c.topic, c.msgtype, t, data
    except Exception as exc:  # rosbags ReaderError on a damaged file
        raise LogError(f"{src.path}: damaged log, reading stopped: {exc}") from None


class McapFileSource:
    """A complete bare .mcap file (with summary) through rosbags' storage-level McapReader."""

    kind = "MCAP file"
    ros1 = False

    def __init__(self, path: Path) -> None:
        from rosbags.rosbag2.storage_mcap import McapReader

        self.path = path
        self._reader = McapReader(path)
        self._reader.open()  # ReaderError propagates: the caller falls back to recovery
        r = self._reader
        self._conns: dict[str, list] = {}
        for c in r.connections:
            self._conns.setdefault(c.topic, []).append(c)
        self._store = _typestore_with([(s.name, s.encoding, s.data) for s in r.schemas.values()])
        fl = _mcap_first_last(path) if r.chunks else {}
        self.topics = {}
        for topic, conns in self._conns.items():
            count = sum(c.msgcount for c in conns)
            a, b = fl.get(topic, (None, None))
            self.topics[topic] = TopicInfo(conns[0].msgtype, count, a if count else None, b if count else None)
        self._idx = _indexed(r, self._conns)

    def raw(self, topics, start_ns=None, stop_ns=None):
        yield from _raw(self, topics, start_ns, stop_ns, lambda conns: self._reader.messages(conns, start_ns, stop_ns))

    stamps = AnyReaderSource.stamps

    def deserialize(self, data, msgtype):
        return self._store.deserialize_cdr(data, msgtype)

    def fielddefs(self):
        return self._store.fielddefs

    def close(self) -> None:
        if self._idx is not None:
            self._idx[0].close()
        self._reader.close()


class RecoveredMcapSource:
    """An MCAP file cut off mid-write: everything up to its last complete chunk."""

    ros1 = False

    def __init__(self, path: Path) -> None:
        from pipeodo.services.io.mcap_scan import McapScan

        self.path = path
        self.scan = McapScan(path)
        s = self.scan
        self.kind = "MCAP file" if s.complete and not s.damaged else "MCAP file (recovered)"
        self._store = _typestore_with([(c.msgtype, c.schema_encoding, c.schema_data) for c in s.channels.values()])
        self._by_topic: dict[str, list[int]] = {}
        for cid, c in s.channels.items():
            if c.message_encoding != "cdr":
                log.warning(
                    "%s: topic %s has message encoding %r, expected 'cdr' (ROS 2); skipped",
                    path,
                    c.topic,
                    c.message_encoding,
                )
                continue
            self._by_topic.setdefault(c.topic, []).append(cid)
        self.topics = {}
        for topic, cids in self._by_topic.items():
            stats = [s.stats[c] for c in cids if c in s.stats]
            count = sum(x.count for x in stats)
            self.topics[topic] = TopicInfo(
                s.channels[cids[0]].msgtype,
                count,
                min(x.first_ns for x in stats) if count else None,
                max(x.last_ns for x in stats) if count else None,
            )

    def raw(self, topics, start_ns=None, stop_ns=None):
        cids = [c for t in topics for c in self._by_topic.get(t, [])]
        if not cids:
            return
        ch = self.scan.channels
        for cid, t, data in self.scan.messages(cids, start_ns, stop_ns):
            c = ch[cid]
            yield c.topic, c.msgtype, t, data

    def deserialize(self, data, msgtype):
        return self._store.deserialize_cdr(data, msgtype)

    def fielddefs(self):
        return self._store.fielddefs

    def close(self) -> None:
        pass
