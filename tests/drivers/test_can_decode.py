"""CAN encoder decoders against frames encoded here from the protocol specifications."""

import math
import struct

import numpy as np
import pytest
from hypothesis import given, strategies as st

from drivers.can.decode import EncoderDecoder, TickUnwrapper, unwrap_ticks
from pipeodo.core.config import EncoderConfig
from pipeodo.core.errors import ConfigError
from pipeodo.core.types import CanFrame


def cia406_frame(t_ns, ticks, cob_id=0x185, bits=32, offset=0, dlc=None):
    payload = bytearray(dlc if dlc is not None else offset + bits // 8)
    payload[offset : offset + bits // 8] = (ticks % (1 << bits)).to_bytes(bits // 8, "little")
    return CanFrame(t_ns=t_ns, arbitration_id=cob_id, data=bytes(payload))


def test_cia406_default_cob_id_and_value():
    dec = EncoderDecoder(EncoderConfig(node_id=5))
    r = dec.decode(cia406_frame(1000, 0xDEADBEEF))
    assert r is not None and r.ticks == 0xDEADBEEF and r.bits == 32 and r.t_ns == 1000 and r.source == "wheel"
    assert dec.decode(cia406_frame(2000, 1, cob_id=0x186)) is None
    assert dec.stats.ignored == 1 and dec.stats.decoded == 1


@pytest.mark.parametrize("bits,offset", [(16, 0), (24, 2), (32, 4)])
def test_cia406_widths_and_offsets(bits, offset):
    cfg = EncoderConfig(node_id=3, bits=bits, byte_offset=offset, pdo_cob_id=0x281)
    dec = EncoderDecoder(cfg)
    value = (1 << bits) - 3
    r = dec.decode(cia406_frame(5, value, cob_id=0x281, bits=bits, offset=offset, dlc=8))
    assert r.ticks == value and r.bits == bits


def test_cia406_wraparound_gives_continuous_distance():
    cfg = EncoderConfig(node_id=5)
    dec = EncoderDecoder(cfg)
    start = 2**32 - 5000
    true = start + np.arange(0, 200) * 97  # crosses 2^32 after ~52 frames
    unw = TickUnwrapper()
    out = []
    for i, t in enumerate(true):
        r = dec.decode(cia406_frame(i * 20_000_000, int(t)))
        assert 0 <= r.ticks < 2**32
        out.append(unw.push(r))
    assert out == [int(x) for x in true]
    dist = (np.array(out) - out[0]) * cfg.metres_per_tick
    assert np.all(np.diff(dist) > 0)
    assert dist[-1] == pytest.approx(199 * 97 * cfg.metres_per_tick)
    assert dec.stats.missing == 0


def test_unwrap_backwards_through_zero():
    assert unwrap_ticks(None, 3, 16) == 3
    assert unwrap_ticks(3, 65533, 16) == -3
    assert unwrap_ticks(65535, 2, 16) == 65538
    assert unwrap_ticks(2**32 + 10, 12, 32) == 2**32 + 12


@given(st.integers(-(2**40), 2**40), st.integers(-(2**31) + 1, 2**31 - 1))
def test_unwrap_recovers_any_step_below_half_range(prev, step):
    raw = (prev + step) % 2**32
    assert unwrap_ticks(prev, raw, 32) == prev + step


def test_garbage_is_counted_not_raised():
    dec = EncoderDecoder(EncoderConfig(node_id=5))
    assert dec.decode(CanFrame(t_ns=1, arbitration_id=0x185, data=b"\x01\x02")) is None
    assert dec.decode(CanFrame(t_ns=2, arbitration_id=0x185, data=b"", is_error=True)) is None
    assert dec.decode(CanFrame(t_ns=3, arbitration_id=0x185, data=b"", is_remote=True)) is None
    assert dec.decode(CanFrame(t_ns=4, arbitration_id=0x185, data=bytes(4), is_extended=True)) is None
    assert dec.stats.garbage == 1 and dec.stats.ignored == 3 and dec.stats.decoded == 0


def test_missing_and_reordered_frames_counted():
    dec = EncoderDecoder(EncoderConfig(node_id=5, rate_hz=50.0))
    period = 20_000_000
    times = [0, 1, 2, 5, 6, 4]  # frames 3 and 4 lost, then a late frame from the past
    for k in times:
        dec.decode(cia406_frame(k * period, k))
    assert dec.stats.missing == 2
    assert dec.stats.reordered == 1


def odrive_frame(t_ns, node_id, pos, vel):
    return CanFrame(t_ns=t_ns, arbitration_id=(node_id << 5) | 0x009, data=struct.pack("<ff", pos, vel))


def test_odrive_encoder_estimates():
    cfg = EncoderConfig(protocol="odrive", node_id=3, counts_per_turn=8192)
    dec = EncoderDecoder(cfg)
    assert dec.arbitration_id == 0x069
    r = dec.decode(odrive_frame(7, 3, 12.5, -0.25))
    assert r.ticks == 12.5 * 8192 and r.velocity_ticks_s == pytest.approx(-0.25 * 8192) and r.bits == 32
    neg = dec.decode(odrive_frame(8, 3, -1.0, 0.0))
    assert unwrap_ticks(r.ticks, neg.ticks, 32) == -8192
    assert dec.decode(odrive_frame(9, 3, math.nan, 0.0)) is None
    assert dec.decode(odrive_frame(9, 4, 1.0, 0.0)) is None
    assert dec.stats.garbage == 1 and dec.stats.ignored == 1


DBC = """VERSION ""

NS_ :

BS_:

BU_: WHEEL

BO_ 2566834709 WheelPos: 8 WHEEL
 SG_ Count : 8|24@1+ (1,0) [0|16777215] "" Vector__XXX
 SG_ Status : 0|8@1+ (1,0) [0|255] "" Vector__XXX

"""


def test_dbc_signal_through_cantools(tmp_path):
    (tmp_path / "wheel.dbc").write_text(DBC)
    cfg = EncoderConfig(protocol="dbc", dbc_file="wheel.dbc", dbc_message="WheelPos", dbc_signal="Count")
    dec = EncoderDecoder(cfg, base_dir=tmp_path)
    assert dec.is_extended and dec.arbitration_id == 2566834709 & 0x1FFFFFFF and dec.bits == 24
    data = bytes([0x07]) + (0xFFFFFE).to_bytes(3, "little") + bytes(4)
    r = dec.decode(CanFrame(t_ns=1, arbitration_id=dec.arbitration_id, data=data, is_extended=True))
    assert r.ticks == 0xFFFFFE and r.bits == 24
    data2 = bytes([0x07]) + (3).to_bytes(3, "little") + bytes(4)
    r2 = dec.decode(CanFrame(t_ns=2, arbitration_id=dec.arbitration_id, data=data2, is_extended=True))
    assert unwrap_ticks(r.ticks, r2.ticks, r2.bits) == 0xFFFFFE + 5
    assert dec.decode(CanFrame(t_ns=3, arbitration_id=dec.arbitration_id, data=b"\x00", is_extended=True)) is None
    assert dec.stats.garbage == 1


def test_dbc_errors_name_file_message_signal(tmp_path):
    (tmp_path / "wheel.dbc").write_text(DBC)
    with pytest.raises(ConfigError, match=r"dbc_file '.*nope.dbc' not found"):
        EncoderDecoder(
            EncoderConfig(protocol="dbc", dbc_file=str(tmp_path / "nope.dbc"), dbc_message="A", dbc_signal="B")
        )
    with pytest.raises(ConfigError, match=r"message 'Nope' not in .*wheel.dbc \(has \['WheelPos'\]\)"):
        EncoderDecoder(
            EncoderConfig(protocol="dbc", dbc_file="wheel.dbc", dbc_message="Nope", dbc_signal="Count"), tmp_path
        )
    with pytest.raises(ConfigError, match=r"signal 'Nope' not in message 'WheelPos'.*\(has \['Count', 'Status'\]\)"):
        EncoderDecoder(
            EncoderConfig(protocol="dbc", dbc_file="wheel.dbc", dbc_message="WheelPos", dbc_signal="Nope"), tmp_path
        )


def test_cia406_offset_beyond_payload_is_config_error():
    with pytest.raises(ConfigError, match="encoder 'wheel': byte_offset 6 \\+ 4 bytes"):
        EncoderDecoder(EncoderConfig(byte_offset=6, bits=32))


@pytest.mark.parametrize("protocol", ["cia406", "odrive"])
def test_decodes_the_simulators_independent_encoder(protocol):
    """pipeodo.services.sim encodes from the specifications on its own: decoded distance = its truth."""
    from pipeodo.services.sim.encoder_model import EncoderModel

    cfg = EncoderConfig(protocol=protocol, node_id=5, rate_hz=50.0)
    model = EncoderModel(cfg, np.random.default_rng(4), t0_ns=10**18)
    t_s = np.linspace(0.0, 60.0, 6001)
    distance = 1.0 * t_s  # 60 m: about 1.3 million ticks, across the 2^32 wrap from the initial value
    frames, truth = model.frames(t_s, distance)
    dec = EncoderDecoder(cfg)
    unw = TickUnwrapper()
    got = [(r.t_ns, unw.push(r)) for r in (dec.decode(f) for f in frames) if r is not None]
    t_got = np.array([g[0] for g in got])
    ticks = np.array([g[1] for g in got])
    kept = ~truth.dropped
    np.testing.assert_array_equal(t_got, truth.t_ns[kept])
    true_ticks = truth.ticks_unwrapped[kept]
    np.testing.assert_array_equal(ticks - ticks[0], true_ticks - true_ticks[0])
    assert true_ticks.max() > 2**32 > true_ticks.min() or protocol == "odrive"
    assert dec.stats.ignored == sum(f.is_error for f in frames)
    # every dropped frame is counted as missing, except runs the 1.5-period rule cannot see
    assert dec.stats.missing == pytest.approx(int(truth.dropped[1:].sum()), abs=1)
