"""pipeodo.services.io.mcap_index: selected-channel reading by the MCAP message index = rosbags' stream."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from pipeodo.core import types as pt
from pipeodo.core.config import RobotDescription
from pipeodo.services.io import LogWriter, open_log
from pipeodo.services.io.mcap_index import IndexedMcap

T0 = 1_700_000_000_000_000_000
MS = 1_000_000


@pytest.fixture(scope="module")
def messy_log(tmp_path_factory):
    """Topics written out of time order (chunks overlap in time), equal stamps across topics
    and within one topic, many small chunks, a large message."""
    rng = np.random.default_rng(5)
    path = tmp_path_factory.mktemp("idx") / "run"
    with LogWriter(path, RobotDescription(), t0_ns=T0, flush_interval_s=0.1) as w:
        for sec in range(4):
            base = T0 + sec * 1000 * MS
            for k in range(200):  # a second of IMU first ...
                w.write(pt.ImuSample(base + k * 5 * MS, rng.standard_normal(3), rng.standard_normal(3)))
            for k in range(30):  # ... then that second's images and CAN, back in time
                t = base + k * 33 * MS
                w.write(pt.ImageFrame(t, "visual", rng.bytes(int(rng.integers(10, 3000))), "jpeg"))
                w.write(pt.CanFrame(t, 0x181, bytes([k % 256, 1])))
                if k % 10 == 0:
                    w.write(pt.CanFrame(t, 0x182, b"\x09"))  # same stamp twice on one topic
            w.write(pt.PointCloud(base + 500 * MS, rng.standard_normal((5000, 3)).astype(np.float32)))
    return path


def _raw(log, topics, a=None, b=None):
    return [(tp, mt, t, bytes(d)) for tp, mt, t, d in log._src.raw(topics, a, b)]


def _both(log, topics, a=None, b=None):
    src = log._src
    assert src._idx is not None
    fast = _raw(log, topics, a, b)
    idx, src._idx = src._idx, None
    try:
        slow = _raw(log, topics, a, b)
    finally:
        src._idx = idx
    return fast, slow


@pytest.mark.parametrize("bare", [False, True])
def test_stream_equals_rosbags_for_any_selection_and_window(messy_log, bare):
    path = next(messy_log.glob("*.mcap")) if bare else messy_log
    with open_log(path) as log:
        tm = log.robot.topics
        for topics in (list(log.topics), [tm.imu], [tm.can, tm.camera_visual], [tm.lidar], [tm.robot, tm.imu]):
            for a, b in ((None, None), (T0 + 700 * MS, T0 + 2300 * MS), (T0 + 990 * MS, T0 + 1000 * MS + 1)):
                fast, slow = _both(log, topics, a, b)
                assert fast == slow, (topics, a, b)
        fast, _ = _both(log, list(log.topics))
        assert len(fast) == log.message_count
        t = [m[2] for m in fast]
        assert t == sorted(t)


def test_stamps_equal_the_scan(messy_log):
    with open_log(messy_log) as log:
        fast = log.stamps()
        src = log._src
        idx, src._idx = src._idx, None
        slow = log.stamps()
        src._idx = idx
        assert fast.keys() == slow.keys()
        for k in slow:
            np.testing.assert_array_equal(fast[k][0], slow[k][0])
            np.testing.assert_array_equal(fast[k][1], slow[k][1])
        assert fast["/imu/data"][0].size == 800


def test_a_chunk_without_an_index_leaves_the_reading_to_rosbags():
    c = SimpleNamespace(message_start_time=0, message_end_time=1, chunk_start_offset=8, message_index_offsets={1: 100},
                        channel_count={1: 3, 2: 1}, compression="")
    assert IndexedMcap(SimpleNamespace(chunks=[c]), "x.mcap").usable is False
    c.message_index_offsets[2] = 120
    assert IndexedMcap(SimpleNamespace(chunks=[c]), "x.mcap").usable is True
    c.compression = "bz2"
    assert IndexedMcap(SimpleNamespace(chunks=[c]), "x.mcap").usable is False


def test_messages_through_the_index_equal_the_written_ones(messy_log):
    with open_log(messy_log) as log:
        imu = list(log.messages(types=[pt.ImuSample]))
        src = log._src
        idx, src._idx = src._idx, None
        imu_slow = list(log.messages(types=[pt.ImuSample]))
        src._idx = idx
    assert len(imu) == 800
    assert all(
        a.t_ns == b.t_ns and np.array_equal(a.gyro_B, b.gyro_B) and np.array_equal(a.accel_B, b.accel_B)
        for a, b in zip(imu, imu_slow)
    )


def test_a_record_that_is_not_the_indexed_message_stops_reading_with_the_file_named(messy_log, tmp_path):
    from pipeodo.core.errors import LogError
    from pipeodo.services.io.mcap_scan import McapScan

    src = next(messy_log.glob("*.mcap"))
    data = bytearray(src.read_bytes())
    ref = McapScan(src).chunks[3]
    body = ref.offset  # McapScan: where the records of the (uncompressed) chunk start
    data[body + 20 : body + 40] = b"\xee" * 20  # garble the first record's header and start
    bad = tmp_path / "garbled.mcap"
    bad.write_bytes(bytes(data))
    with open_log(bad) as log:
        with pytest.raises(LogError, match=r"garbled.mcap: damaged log, reading stopped: MCAP chunk at byte \d+"):
            log.stamps()
        with pytest.raises(LogError, match=r"garbled.mcap: damaged log, reading stopped: "):
            list(log.raw())
