"""The tolerant MCAP scanner on hand-built files: chunk compressions, unchunked records, cuts."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from pipeodo.core import types as pt
from pipeodo.services.io import convert, open_log
from pipeodo.services.io.mcap_scan import MAGIC, McapScan
from pipeodo.services.io.ros_types import typestore


def _rec(op: int, payload: bytes) -> bytes:
    return bytes([op]) + struct.pack("<Q", len(payload)) + payload


def _s(text: str) -> bytes:
    b = text.encode()
    return struct.pack("<I", len(b)) + b


def _schema_channel() -> bytes:
    store = typestore()
    msgdef, _ = store.generate_msgdef("sensor_msgs/msg/Imu", ros_version=2)
    schema = _rec(0x03, struct.pack("<H", 1) + _s("sensor_msgs/msg/Imu") + _s("ros2msg") + _s(msgdef))
    channel = _rec(0x04, struct.pack("<HH", 1, 1) + _s("/imu/data") + _s("cdr") + struct.pack("<I", 0))
    return schema + channel


def _messages(n: int, t0: int = 0) -> list[bytes]:
    store = typestore()
    out = []
    for i in range(n):
        t = t0 + i * 5_000_000
        cdr = store.serialize_cdr(
            convert.imu_to_ros(pt.ImuSample(t, np.full(3, float(i)), np.zeros(3))), "sensor_msgs/msg/Imu"
        )
        out.append(_rec(0x05, struct.pack("<HIQQ", 1, i, t, t) + cdr))
    return out


def _chunk(records: bytes, t0: int, t1: int, compression: str) -> bytes:
    if compression == "zstd":
        try:
            from compression import zstd
        except ImportError:
            from backports import zstd
        data = zstd.compress(records)
    elif compression == "lz4":
        from lz4.frame import compress

        data = compress(records)
    else:
        data = records
    from binascii import crc32

    body = (
        struct.pack("<QQQI", t0, t1, len(records), crc32(records))
        + _s(compression)
        + struct.pack("<Q", len(data))
        + data
    )
    return _rec(0x06, body)


def _header() -> bytes:
    return MAGIC + _rec(0x01, _s("ros2") + _s("handmade"))


def _footer() -> bytes:
    return _rec(0x0F, struct.pack("<I", 0)) + _rec(0x02, struct.pack("<QQI", 0, 0, 0)) + MAGIC


@pytest.mark.parametrize("compression", ["", "lz4", "zstd"])
def test_chunked_compressions(tmp_path, compression):
    msgs = _messages(30)
    body = _header()
    body += _chunk(_schema_channel() + b"".join(msgs[:10]), 0, 45_000_000, compression)
    body += _chunk(b"".join(msgs[10:20]), 50_000_000, 95_000_000, compression)
    third = _chunk(b"".join(msgs[20:]), 100_000_000, 145_000_000, compression)
    full = body + third + _footer()
    p = tmp_path / "full.mcap"
    p.write_bytes(full)
    scan = McapScan(p)
    assert scan.complete and scan.lost_bytes == 0 and len(scan.chunks) == 3
    assert [t for _, t, _ in scan.messages()] == [i * 5_000_000 for i in range(30)]
    # cut inside the third chunk: the first two survive, the lost tail is counted in bytes
    q = tmp_path / "cut.mcap"
    q.write_bytes(body + third[: len(third) // 2])
    scan = McapScan(q)
    assert not scan.complete and scan.lost_bytes == len(third) // 2
    with open_log(q) as log:
        assert log.recovered
        assert [m.gyro_B[0] for m in log.messages()] == [float(i) for i in range(20)]


def test_unchunked_records_and_out_of_order_chunks(tmp_path):
    msgs = _messages(12)
    # unchunked: schema/channel/messages as top-level records, no summary
    p = tmp_path / "loose.mcap"
    p.write_bytes(_header() + _schema_channel() + b"".join(msgs) + _footer())
    with open_log(p) as log:
        assert [m.t_ns for m in log.messages()] == [i * 5_000_000 for i in range(12)]
    cut = tmp_path / "loose_cut.mcap"
    cut.write_bytes(_header() + _schema_channel() + b"".join(msgs) + msgs[0][:20])
    with open_log(cut) as log:
        assert log.recovered and log.topics["/imu/data"].count == 12
        assert [m.t_ns for m in log.messages()] == [i * 5_000_000 for i in range(12)]
    # chunks written out of time order are merged back in order
    q = tmp_path / "ooo.mcap"
    q.write_bytes(
        _header()
        + _chunk(_schema_channel() + b"".join(msgs[6:]), 30_000_000, 55_000_000, "")
        + _chunk(b"".join(msgs[:6]), 0, 25_000_000, "")
    )
    scan = McapScan(q)
    assert [t for _, t, _ in scan.messages()] == [i * 5_000_000 for i in range(12)]
    assert [t for _, t, _ in scan.messages(start_ns=20_000_000, stop_ns=40_000_000)] == [
        20_000_000,
        25_000_000,
        30_000_000,
        35_000_000,
    ]


def test_crc_mismatch_marks_chunk_damaged(tmp_path):
    msgs = _messages(10)
    good = _chunk(_schema_channel() + b"".join(msgs[:5]), 0, 20_000_000, "")
    bad = bytearray(_chunk(b"".join(msgs[5:]), 25_000_000, 45_000_000, ""))
    bad[-5] ^= 0xFF  # flip a payload byte: CRC no longer matches
    p = tmp_path / "crc.mcap"
    p.write_bytes(_header() + good + bytes(bad) + _footer())
    scan = McapScan(p)
    assert scan.complete and len(scan.damaged) == 1
    assert scan.stats[1].count == 5
    assert [t for _, t, _ in scan.messages()] == [i * 5_000_000 for i in range(5)]


def test_not_mcap(tmp_path):
    from pipeodo.core.errors import LogError

    p = tmp_path / "x.mcap"
    p.write_bytes(b"#ROSBAG V2.0\n")
    with pytest.raises(LogError, match=r"x.mcap: not an MCAP file \(starts with b'#ROSBAG "):
        McapScan(p)
