"""Indexed reading of a complete MCAP file: only the records of the selected channels.

rosbags' MCAP reader walks every record of every chunk that holds a selected channel (a Python
``BytesIO`` and ``struct`` call per record), so reading the IMU and CAN of a log with camera,
LiDAR and ground truth costs as much as reading all of it. MCAP chunks carry a *message index*
per channel (``MessageIndex`` records, 0x07: the log time and the offset in the uncompressed
chunk of each message) and the summary lists them per chunk (rosbags parses it at open into
``ChunkInfo.message_index_offsets``). :class:`IndexedMcap` reads those indexes for the wanted
channels and slices the wanted records out of the chunk: unselected messages cost nothing.

Order is rosbags': chunks are merged by log time (a lazy k-way merge, ties to the chunk earlier
in the file), a chunk's messages sorted stably by log time (ties in file order). The order is
checked against rosbags in tests/pipeodo/test_log_mcap_index.py. :meth:`stamps` gives per
channel the log times and the header stamps (CDR bytes 4..12 of each message) vectorised with
numpy, without a Python step per message.

Used only when every chunk that counts a channel also indexes it (``IndexedMcap.usable``);
otherwise the caller stays with rosbags.
"""

from __future__ import annotations

import heapq
import struct
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np


class DamagedMcap(Exception):
    """The indexes and the records disagree (the caller names the file: "damaged log, reading stopped")."""

_REC = 1 + 8  # opcode + record length
_MSG_FIXED = 2 + 4 + 8 + 8  # channel id, sequence, log time, publish time
_IDX_HDR = struct.Struct("<BQHI")  # opcode 0x07, record length, channel id, records byte length
_MSG_HDR = struct.Struct("<BQHIQ")  # opcode 0x05, record length, channel id, sequence, log time


class IndexedMcap:
    """Selected-channel reading of one complete MCAP file, from an open rosbags ``McapReader``."""

    def __init__(self, reader, path: str | Path) -> None:
        self.path = Path(path)
        self.chunks = sorted(reader.chunks, key=lambda c: (c.message_start_time, c.chunk_start_offset))
        self.usable = all(
            cid in c.message_index_offsets for c in self.chunks for cid, n in c.channel_count.items() if n
        ) and all(c.compression in ("", "lz4", "zstd") for c in self.chunks)
        self._f = None
        self._mm = None

    # ------------------------------------------------------------ file access
    def _file(self):
        if self._f is None:
            self._f = self.path.open("rb")
        return self._f

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None
        self._mm = None

    def _index(self, chunk, cid: int) -> np.ndarray:
        """(n, 2) uint64 [log_time, offset] of channel ``cid`` in ``chunk`` (file order)."""
        off = chunk.message_index_offsets.get(cid)
        if off is None:
            return np.zeros((0, 2), dtype=np.uint64)
        f = self._file()
        f.seek(off)
        hdr = f.read(_IDX_HDR.size)
        if len(hdr) < _IDX_HDR.size or hdr[0] != 0x07:
            raise DamagedMcap(f"MCAP message index of channel {cid} at byte {off} is damaged")
        _, _, ch, n = _IDX_HDR.unpack(hdr)
        data = f.read(n)
        if ch != cid or len(data) != n or n % 16:
            raise DamagedMcap(f"MCAP message index of channel {cid} at byte {off} is damaged")
        return np.frombuffer(data, dtype="<u8").reshape(-1, 2)

    def _chunk_data(self, chunk) -> bytes:
        from pipeodo.services.io.mcap_scan import _decompress

        f = self._file()
        f.seek(chunk.chunk_start_offset + _REC + 8 + 8 + 8 + 4 + 4 + len(chunk.compression.encode()) + 8)
        data = f.read(chunk.compressed_size)
        if len(data) != chunk.compressed_size:
            raise DamagedMcap(f"MCAP chunk at byte {chunk.chunk_start_offset} is cut off")
        raw = _decompress(data, chunk.compression, chunk.uncompressed_size)
        if len(raw) != chunk.uncompressed_size:
            raise DamagedMcap(f"MCAP chunk at byte {chunk.chunk_start_offset} does not decompress to its size")
        return raw

    def _chunk_view(self, chunk) -> np.ndarray:
        """The uncompressed records of ``chunk`` as uint8: a view of the memory-mapped file for an
        uncompressed chunk (only the pages a gather touches are read), else the decompressed bytes."""
        if chunk.compression:
            return np.frombuffer(self._chunk_data(chunk), dtype=np.uint8)
        if self._mm is None:
            self._mm = np.memmap(self.path, dtype=np.uint8, mode="r")
        start = chunk.chunk_start_offset + _REC + 8 + 8 + 8 + 4 + 4 + 8
        if chunk.compressed_size != chunk.uncompressed_size or start + chunk.uncompressed_size > self._mm.size:
            raise DamagedMcap(f"MCAP chunk at byte {chunk.chunk_start_offset} is cut off")
        return self._mm[start : start + chunk.uncompressed_size]

    def _selected(self, chunk, cids: Iterable[int], start: int, stop: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(log_time, offset, channel) of the chunk's wanted messages in rosbags' order."""
        parts = [(self._index(chunk, c), c) for c in cids if chunk.channel_count.get(c, 0)]
        if not parts:
            e = np.zeros(0, dtype=np.int64)
            return e, e, e
        t = np.concatenate([p[:, 0] for p, _ in parts]).astype(np.int64)
        o = np.concatenate([p[:, 1] for p, _ in parts]).astype(np.int64)
        c = np.concatenate([np.full(len(p), cid, dtype=np.int64) for p, cid in parts])
        keep = (t >= start) & (t < stop)
        t, o, c = t[keep], o[keep], c[keep]
        order = np.lexsort((o, t))  # by time, ties in file order (rosbags: stable sort of the records)
        return t[order], o[order], c[order]

    # ------------------------------------------------------------ reading
    def messages(
        self, cids: Iterable[int], start: int | None = None, stop: int | None = None
    ) -> Iterator[tuple[int, int, bytes]]:
        """(channel id, log time, raw CDR) of the wanted channels in log-time order; ``stop`` exclusive."""
        cids = sorted(set(cids))
        lo = -(2**63) if start is None else int(start)
        hi = 2**63 - 1 if stop is None else int(stop)
        chunks = [c for c in self.chunks if c.message_end_time >= lo and c.message_start_time < hi
                  and any(c.channel_count.get(x, 0) for x in cids)]
        if not chunks:
            return
        heap: list = []
        nxt = 0

        def open_chunk(k: int):
            ch = chunks[k]
            t, o, c = self._selected(ch, cids, lo, hi)
            if t.size:
                data = self._chunk_data(ch)
                it = iter(zip(t.tolist(), o.tolist(), c.tolist()))
                first = next(it)
                heapq.heappush(heap, (first[0], ch.chunk_start_offset, k, first, it, data))

        while nxt < len(chunks) or heap:
            # open every chunk that starts before the earliest pending message (lazy k-way merge)
            while nxt < len(chunks) and (not heap or chunks[nxt].message_start_time <= heap[0][0]):
                open_chunk(nxt)
                nxt += 1
            if not heap:
                continue
            t, cso, k, (t_, off, cid), it, data = heap[0]
            if off + _REC + _MSG_FIXED > len(data):
                raise DamagedMcap(f"MCAP chunk at byte {cso}: message index points past the chunk")
            op, length, ch, _, lt = _MSG_HDR.unpack_from(data, off)
            if op != 0x05 or ch != cid or lt != t or length < _MSG_FIXED or off + _REC + length > len(data):
                raise DamagedMcap(
                    f"MCAP chunk at byte {cso}: the record at offset {off} is not the indexed message "
                    f"(opcode {op:#x}, channel {ch}, log time {lt}, length {length}; "
                    f"expected a message of channel {cid} at {t})"
                )
            yield cid, t, data[off + _REC + _MSG_FIXED : off + _REC + length]
            nx = next(it, None)
            if nx is None:
                heapq.heappop(heap)
            else:
                heapq.heapreplace(heap, (nx[0], cso, k, nx, it, data))

    def stamps(self, cids: Iterable[int], header: dict[int, bool]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """{channel: (log_ns, header_ns)} int64 in log-time order; header_ns = log_ns where
        ``header[cid]`` is False (the type has no std_msgs/Header) or the message is too short."""
        cids = sorted(set(cids))
        logs: dict[int, list] = {c: [] for c in cids}
        hdrs: dict[int, list] = {c: [] for c in cids}
        for ch in self.chunks:
            want = [c for c in cids if ch.channel_count.get(c, 0)]
            if not want:
                continue
            buf = self._chunk_view(ch)
            for c in want:
                idx = self._index(ch, c)
                t = idx[:, 0].astype(np.int64)
                o = idx[:, 1].astype(np.int64)
                h = t.copy()
                if t.size:  # the records must be the indexed messages (as messages() checks one by one)
                    inside = o + _REC + _MSG_FIXED <= buf.size
                    length = _gather_u64(buf, o + 1)
                    oc = np.where(inside, o, 0)
                    chan = buf[oc + 9].astype(np.int64) | (buf[oc + 10].astype(np.int64) << 8)
                    good = (
                        inside
                        & (buf[oc] == 0x05)
                        & (chan == c)
                        & (_gather_u64(buf, oc + 15) == t)
                        & (oc + _REC + length <= buf.size)
                    )
                    if not good.all():
                        k = int(np.argmin(good))
                        raise DamagedMcap(
                            f"MCAP chunk at byte {ch.chunk_start_offset}: the record at offset "
                            f"{int(o[k])} is not the indexed "
                            f"message of channel {c} at {int(t[k])}"
                        )
                if header.get(c) and t.size:
                    ok = length >= _MSG_FIXED + 12
                    d0 = o + _REC + _MSG_FIXED  # CDR start: encapsulation header, then stamp
                    little = buf[np.where(ok, d0 + 1, 0)] == 1
                    sec = _gather_i32(buf, d0 + 4, ok, little)
                    nsec = _gather_i32(buf, d0 + 8, ok, little).astype(np.int64) & 0xFFFFFFFF
                    h = np.where(ok, sec * 1_000_000_000 + nsec, t)
                logs[c].append(t)
                hdrs[c].append(h)
        out = {}
        for c in cids:
            t = np.concatenate(logs[c]) if logs[c] else np.zeros(0, dtype=np.int64)
            h = np.concatenate(hdrs[c]) if hdrs[c] else np.zeros(0, dtype=np.int64)
            order = np.argsort(t, kind="stable")  # chunks of one channel in time order; within a chunk, file order
            out[c] = (t[order], h[order])
        return out


def _gather_u64(buf: np.ndarray, pos: np.ndarray) -> np.ndarray:
    pos = np.clip(pos, 0, max(buf.size - 8, 0))
    b = buf[pos[:, None] + np.arange(8)].astype(np.uint64)
    return (b << (np.arange(8, dtype=np.uint64) * np.uint64(8))).sum(axis=1).astype(np.int64)


def _gather_i32(buf: np.ndarray, pos: np.ndarray, ok: np.ndarray, little: np.ndarray) -> np.ndarray:
    pos = np.where(ok, np.clip(pos, 0, max(buf.size - 4, 0)), 0)
    b = buf[pos[:, None] + np.arange(4)].astype(np.int64)
    le = b[:, 0] | (b[:, 1] << 8) | (b[:, 2] << 16) | (b[:, 3] << 24)
    be = b[:, 3] | (b[:, 2] << 8) | (b[:, 1] << 16) | (b[:, 0] << 24)
    v = np.where(little, le, be)
    return np.where(v >= 2**31, v - 2**32, v)
