"""Tolerant MCAP reader for logs cut off mid-write (power loss) or lacking their summary.

MCAP (https://mcap.dev/spec): magic ``\\x89MCAP0\\r\\n``, then records ``opcode (u8) +
length (u64 LE) + payload``. This module reads Schema (0x03), Channel (0x04), Message
(0x05), Chunk (0x06, compression "", "lz4" or "zstd"), DataEnd (0x0F) and Footer (0x02)
records and skips the rest (message indexes, summary), so it needs neither the summary
nor the footer.

A first pass (:class:`McapScan` construction) walks the records up to the first one that is
cut off or does not decompress, collects schemas and channels (rosbags writes them inside
chunks), and per channel the message count and first/last log time. Messages are then
streamed time-ordered by a lazy k-way merge of chunks: a chunk is decompressed only when
the merge reaches its start time, so memory stays bounded by the chunks overlapping in time
(one or two for a log written in time order).
"""

from __future__ import annotations

import heapq
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from pipeodo.core.errors import LogError

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_DATA_END = (
    0x01,
    0x02,
    0x03,
    0x04,
    0x05,
    0x06,
    0x0F,
)

_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_MSG_HDR = struct.Struct("<HIQQ")  # channel_id, sequence, log_time, publish_time
_CHUNK_HDR = struct.Struct("<QQQI")  # start, end, uncompressed size, crc


class _Truncated(Exception):
    pass


def _string(buf: bytes | memoryview, pos: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, pos)
    end = pos + 4 + n
    if end > len(buf):
        raise _Truncated
    return bytes(buf[pos + 4 : end]).decode("utf-8", errors="replace"), end


def _decompress(data: bytes, compression: str, size: int) -> bytes:
    if compression == "":
        return data
    if compression == "zstd":
        try:
            from compression import zstd  # Python >= 3.14
        except ImportError:
            from backports import zstd
        return zstd.decompress(data)
    if compression == "lz4":
        from lz4.frame import decompress

        return decompress(data)
    raise LogError(f"unsupported MCAP chunk compression {compression!r}; expected '', 'lz4' or 'zstd'")


@dataclass
class Channel:
    id: int
    topic: str
    msgtype: str
    message_encoding: str
    schema_encoding: str
    schema_data: str


@dataclass
class ChunkRef:
    """A chunk (or a run of top-level message records: ``compression=None``)."""

    offset: int  # file offset of the payload to read
    size: int  # bytes to read at offset
    compression: str | None
    uncompressed_size: int
    start_ns: int
    end_ns: int
    channels: set[int] = field(default_factory=set)


@dataclass
class ChannelStats:
    count: int = 0
    first_ns: int = 2**63 - 1
    last_ns: int = -1


class McapScan:
    """Index an MCAP file record by record; ``complete`` tells whether it ended properly."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.schemas: dict[int, tuple[str, str, str]] = {}  # id -> (name, encoding, data)
        self.channels: dict[int, Channel] = {}
        self.chunks: list[ChunkRef] = []
        self.stats: dict[int, ChannelStats] = {}
        self.complete = False
        self.damaged: list[int] = []  # file offsets of complete chunk records whose content is damaged
        self.file_size = self.path.stat().st_size
        self.good_end = 0  # file offset after the last complete record
        self._scan()

    @property
    def lost_bytes(self) -> int:
        return self.file_size - self.good_end if not self.complete else 0

    # ---------------------------------------------------------------- pass 1
    def _records(self, buf: bytes | memoryview, pos: int, base: int, in_chunk: bool, chunk: ChunkRef | None):
        """Parse records of ``buf`` from ``pos``; messages update ``chunk`` and stats."""
        n = len(buf)
        while pos + 9 <= n:
            op = buf[pos]
            (length,) = _U64.unpack_from(buf, pos + 1)
            start = pos + 9
            end = start + length
            if end > n:
                raise _Truncated
            if op == OP_MESSAGE:
                if length < 22:
                    raise _Truncated
                cid, _, t, _ = _MSG_HDR.unpack_from(buf, start)
                st = self.stats.setdefault(cid, ChannelStats())
                st.count += 1
                st.first_ns = min(st.first_ns, t)
                st.last_ns = max(st.last_ns, t)
                if chunk is not None:
                    chunk.channels.add(cid)
                    chunk.start_ns = min(chunk.start_ns, t)
                    chunk.end_ns = max(chunk.end_ns, t)
            elif op == OP_SCHEMA:
                (sid,) = _U16.unpack_from(buf, start)
                name, p = _string(buf, start + 2)
                enc, p = _string(buf, p)
                data, p = _string(buf, p)
                self.schemas[sid] = (name, enc, data)
            elif op == OP_CHANNEL:
                cid, sid = struct.unpack_from("<HH", buf, start)
                topic, p = _string(buf, start + 4)
                menc, p = _string(buf, p)
                name, senc, sdata = self.schemas.get(sid, ("", "", ""))
                self.channels[cid] = Channel(cid, topic, name, menc, senc, sdata)
            elif not in_chunk and op == OP_CHUNK:
                return op, pos
            elif not in_chunk and op in (OP_FOOTER, OP_DATA_END):
                return op, pos
            pos = end
            if not in_chunk:
                self.good_end = base + pos
        if in_chunk and pos != n:
            raise _Truncated
        return None, pos

    def _scan(self) -> None:
        with self.path.open("rb") as f:
            head = f.read(8)
            if head != MAGIC:
                raise LogError(f"{self.path}: not an MCAP file (starts with {head[:8]!r}, expected {MAGIC!r})")
            self.good_end = 8
            pos = 8
            loose: ChunkRef | None = None  # run of top-level messages
            while True:
                f.seek(pos)
                hdr = f.read(9)
                if len(hdr) < 9:
                    break
                op = hdr[0]
                (length,) = _U64.unpack_from(hdr, 1)
                if pos + 9 + length > self.file_size:
                    break  # record cut off
                if op == OP_CHUNK:
                    loose = None
                    body = f.read(length)
                    ref = self._chunk(body, pos, length)
                    if ref is None:
                        self.damaged.append(pos)  # framing intact: skip this chunk, go on
                    elif ref.channels:
                        self.chunks.append(ref)
                elif op in (OP_FOOTER, OP_DATA_END):
                    self.good_end = pos + 9 + length
                    if op == OP_FOOTER:
                        self.complete = True
                        break
                    pos += 9 + length
                    continue
                elif op in (OP_SCHEMA, OP_CHANNEL, OP_MESSAGE):
                    body = f.read(length)
                    rec = hdr + body
                    if op == OP_MESSAGE:
                        if loose is None or loose.offset + loose.size != pos:
                            loose = ChunkRef(pos, 0, None, 0, 2**63 - 1, -1)
                            self.chunks.append(loose)
                        loose.size += 9 + length
                        loose.uncompressed_size = loose.size
                    try:
                        self._records(rec, 0, pos, True, loose if op == OP_MESSAGE else None)
                    except (_Truncated, struct.error):
                        break
                else:
                    loose = None
                pos += 9 + length
                self.good_end = pos
            if self.complete:
                # the summary after DataEnd may repeat schemas/channels; all were seen already
                pass

    def _chunk(self, body: bytes, pos: int, length: int) -> ChunkRef | None:
        """Index one complete chunk record; None if its content is damaged."""
        from binascii import crc32

        try:
            _t0, _t1, usize, crc = _CHUNK_HDR.unpack_from(body, 0)
            comp, p = _string(body, 28)
            (csize,) = _U64.unpack_from(body, p)
        except (_Truncated, struct.error):
            return None
        p += 8
        if p + csize > length:
            return None
        if comp not in ("", "lz4", "zstd"):
            raise LogError(
                f"{self.path}: unsupported MCAP chunk compression {comp!r} at byte {pos}; expected '', 'lz4' or 'zstd'"
            )
        ref = ChunkRef(pos + 9 + p, csize, comp, usize, 2**63 - 1, -1)
        try:
            raw = _decompress(body[p : p + csize], comp, usize)
        except Exception:  # noqa: BLE001 - zstd/lz4 raise their own error types
            return None
        if len(raw) != usize or (crc and crc32(raw) != crc):
            return None
        stats = {k: (v.count, v.first_ns, v.last_ns) for k, v in self.stats.items()}
        try:
            self._records(raw, 0, 0, True, ref)
        except (_Truncated, struct.error):
            # undo the partial statistics of this chunk
            self.stats = {k: ChannelStats(*v) for k, v in stats.items()}
            return None
        return ref

    # ---------------------------------------------------------------- pass 2
    def _chunk_messages(self, idx: int, ref: ChunkRef, wanted: set[int], start: int, stop: int):
        yield (ref.start_ns, idx, -1, 0, b"")  # placeholder: the chunk loads when the merge reaches it
        with self.path.open("rb") as f:
            f.seek(ref.offset)
            data = f.read(ref.size)
        raw = data if ref.compression is None else _decompress(data, ref.compression, ref.uncompressed_size)
        out = []
        pos, n = 0, len(raw)
        seq = 0
        while pos + 9 <= n:
            op = raw[pos]
            (length,) = _U64.unpack_from(raw, pos + 1)
            if op == OP_MESSAGE:
                cid, _, t, _ = _MSG_HDR.unpack_from(raw, pos + 9)
                if cid in wanted and start <= t < stop:
                    out.append((t, idx, seq, cid, raw[pos + 31 : pos + 9 + length]))
                    seq += 1
            pos += 9 + length
        out.sort(key=lambda m: (m[0], m[2]))
        yield from out

    def messages(
        self, channel_ids=None, start_ns: int | None = None, stop_ns: int | None = None
    ) -> Iterator[tuple[int, int, bytes]]:
        """(channel_id, log_time_ns, cdr_bytes), ordered by log time; stop is exclusive."""
        wanted = set(self.channels) if channel_ids is None else set(channel_ids)
        start = 0 if start_ns is None else start_ns
        stop = 2**63 - 1 if stop_ns is None else stop_ns
        gens = [
            self._chunk_messages(i, c, wanted, start, stop)
            for i, c in enumerate(self.chunks)
            if c.channels & wanted and c.end_ns >= start and c.start_ns < stop
        ]
        for t, _idx, seq, cid, data in heapq.merge(*gens):
            if seq >= 0:
                yield cid, t, data
