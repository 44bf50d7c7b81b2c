"""Trigger protocol: CRC, round trip, garbage/resync, CRC errors, sequence gaps and wrap."""

import struct

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.serial import trigger_protocol as tp


def _frames(n, start_seq=0):
    return [
        tp.TriggerMessage(
            (start_seq + i) & 0xFFFF, 10_000_000 + 16_667 * i, "visual" if i % 2 == 0 else "profile", 2000
        )
        for i in range(n)
    ]


def test_crc_check_value():
    assert tp.crc16_ccitt_false(b"123456789") == 0x29B1


def test_frame_layout():
    f = tp.encode_trigger(0x1234, 1_000_000, "profile", 1500)
    assert f[:2] == b"\xa5\x5a"
    assert f[2] == tp.VERSION
    assert struct.unpack_from("<H", f, 3)[0] == 0x1234
    assert f[5] == tp.MSG_TRIGGER and f[6] == 13
    assert len(f) == 7 + 13 + 2
    assert struct.unpack_from("<H", f, len(f) - 2)[0] == tp.crc16_ccitt_false(f[2:-2])


def test_round_trip_all_types():
    msgs = [
        tp.TriggerMessage(1, 123, "visual", 900),
        tp.StatusMessage(2, 456, 77, tp.STATUS_FLAG_LASER_FAULT),
        tp.ConfigMessage(3, 30.0, 2000),
    ]
    p = tp.StreamParser()
    out = p.feed(b"".join(tp.encode(m) for m in msgs))
    assert out == msgs
    assert p.stats.frames_ok == 3 and p.stats.bytes_discarded == 0 and p.stats.seq_gaps == 0


@settings(max_examples=50, deadline=None)
@given(st.lists(st.binary(max_size=40), min_size=11, max_size=11), st.integers(1, 7))
def test_resync_after_garbage_any_chunking(garbage, chunk):
    """Garbage between frames (even containing the sync word) never loses a frame."""
    msgs = _frames(10)
    stream = b""
    for g, m in zip(garbage, msgs + [None]):
        stream += g.replace(b"\xa5", b"\xa4")  # garbage without a sync start byte ...
        if m is not None:
            stream += tp.encode(m)
    stream = b"\xa5\x5a\x01" + stream  # ... plus a false sync at the very start
    p = tp.StreamParser()
    out = []
    for i in range(0, len(stream), chunk):
        out += p.feed(stream[i : i + chunk])
    assert out == msgs
    assert p.stats.seq_gaps == 0


def test_false_sync_inside_garbage_does_not_swallow_next_frame():
    real = tp.encode(_frames(1)[0])
    # a fake header announcing a trigger payload whose bytes overlap the real frame
    fake = b"\xa5\x5a" + bytes([tp.VERSION, 0, 0, tp.MSG_TRIGGER, 13]) + b"\x00\x11"
    p = tp.StreamParser()
    out = p.feed(fake + real)
    assert out == _frames(1)
    assert p.stats.crc_errors >= 1


def test_crc_error_is_counted_and_frame_dropped():
    msgs = _frames(3)
    bad = bytearray(tp.encode(msgs[1]))
    bad[10] ^= 0x04
    p = tp.StreamParser()
    out = p.feed(tp.encode(msgs[0]) + bytes(bad) + tp.encode(msgs[2]))
    assert out == [msgs[0], msgs[2]]
    assert p.stats.crc_errors >= 1
    assert p.stats.seq_gaps == 1 and p.stats.frames_lost == 1 and p.stats.last_gap == (1, 2)


def test_sequence_gap_across_wrap():
    msgs = _frames(6, start_seq=65533)  # 65533, 65534, 65535, 0, 1, 2
    assert [m.seq for m in msgs][3] == 0
    p = tp.StreamParser()
    out = p.feed(b"".join(tp.encode(m) for i, m in enumerate(msgs) if i not in (3, 4)))
    assert [m.seq for m in out] == [65533, 65534, 65535, 2]
    assert p.stats.seq_gaps == 1 and p.stats.frames_lost == 2
    p2 = tp.StreamParser()
    p2.feed(b"".join(tp.encode(m) for m in msgs))
    assert p2.stats.seq_gaps == 0


def test_wrong_version_and_length_rejected():
    good = tp.encode(_frames(1)[0])
    v2 = tp.encode_frame(tp.MSG_TRIGGER, 0, tp.TRIGGER_PAYLOAD.pack(1, 0, 1), version=2)
    badlen = tp.encode_frame(tp.MSG_TRIGGER, 0, b"\x00" * 5)
    p = tp.StreamParser()
    assert p.feed(v2 + badlen + good) == _frames(1)
    assert p.stats.bad_headers >= 2


def test_random_bit_flips_never_yield_wrong_messages():
    rng = np.random.default_rng(3)
    msgs = _frames(300)
    stream = bytearray(b"".join(tp.encode(m) for m in msgs))
    flips = rng.choice(len(stream) * 8, 40, replace=False)
    for f in flips:
        stream[f // 8] ^= 1 << (f % 8)
    p = tp.StreamParser()
    out = p.feed(bytes(stream))
    assert set(out) <= set(msgs)  # every decoded message is a real one
    assert len(out) >= 300 - 40
    # frames missing between the first and the last decoded one are all counted as lost
    assert p.stats.frames_lost == (out[-1].seq - out[0].seq + 1) - len(out)
