"""DecoderBank (the arbitration-id table) and EncoderOdometer (distance from readings)."""

import struct

import pytest

from drivers.can.bank import DecoderBank, EncoderOdometer
from drivers.can.decode import EncoderDecoder, unwrap_ticks
from pipeodo.core.config import EncoderConfig
from pipeodo.core.types import CanFrame, EncoderReading


def cia406(t_ns, ticks, cob_id):
    return CanFrame(t_ns=t_ns, arbitration_id=cob_id, data=(ticks % (1 << 32)).to_bytes(4, "little"))


def odrive(t_ns, pos_turns, node_id):
    return CanFrame(t_ns=t_ns, arbitration_id=node_id << 5 | 0x009, data=struct.pack("<ff", pos_turns, 0.5))


def _encoders():
    return [EncoderConfig(name="wheel", node_id=5),
            EncoderConfig(name="tether", kind="tether", protocol="odrive", node_id=3, counts_per_turn=4096)]


def test_bank_routes_each_frame_to_its_encoder_only():
    bank = DecoderBank(_encoders())
    assert [r.source for r in bank.decode(cia406(1, 10, 0x185))] == ["wheel"]
    assert [r.source for r in bank.decode(odrive(2, 1.0, 3))] == ["tether"]
    assert bank.decode(cia406(3, 10, 0x199)) == []  # nobody's id: offered to no decoder
    st = bank.stats()
    assert st["wheel"]["seen"] == 1 and st["wheel"]["decoded"] == 1 and st["wheel"]["ignored"] == 0
    assert st["tether"]["seen"] == 1 and st["tether"]["decoded"] == 1


def test_bank_skips_error_frames_and_counts_them_ignored():
    bank = DecoderBank(_encoders()[:1])
    f = CanFrame(t_ns=1, arbitration_id=0x185, data=b"\0\0\0\0", is_error=True)
    assert bank.decode(f) == []
    assert bank.stats()["wheel"]["ignored"] == 1


def test_odometer_signed_distance_through_the_wrap_and_path_length():
    wheel = EncoderConfig(name="wheel", node_id=5, direction=-1)
    bank, odo = DecoderBank([wheel]), EncoderOdometer([wheel])
    ticks = [(1 << 32) - 5 + k for k in range(0, 40, 4)]  # wraps through 0
    d = [odo.push(r) for k, t in enumerate(ticks) for r in bank.decode(cia406(k, t, 0x185))]
    assert d[0] == 0.0
    assert d[-1] == pytest.approx(-36 * wheel.metres_per_tick)
    assert odo.path_length_m() == pytest.approx(36 * wheel.metres_per_tick)


def test_path_length_prefers_the_tether_else_the_mean_of_wheels():
    encs = [EncoderConfig(name="left", node_id=5), EncoderConfig(name="right", node_id=6)]
    bank, odo = DecoderBank(encs), EncoderOdometer(encs)
    assert odo.path_length_m() is None
    for t, (a, b) in enumerate([(0, 0), (100, 300)]):
        for f in (cia406(t, a, 0x185), cia406(t, b, 0x186)):
            for r in bank.decode(f):
                odo.push(r)
    mpt = encs[0].metres_per_tick
    assert odo.path_length_m() == pytest.approx(200 * mpt)
    both = _encoders()
    bank, odo = DecoderBank(both), EncoderOdometer(both)
    for f in (cia406(0, 0, 0x185), cia406(1, 1000, 0x185), odrive(0, 0.0, 3), odrive(1, 2.0, 3)):
        for r in bank.decode(f):
            odo.push(r)
    assert odo.path_length_m() == pytest.approx(2 * 4096 * both[1].metres_per_tick)


def test_odometer_matches_the_checks_per_decoder_unwrap():
    """The same numbers as the field check's distance (one decoder each, unwrap, |last - first|)."""
    wheel = EncoderConfig(name="wheel", node_id=5)
    frames = [cia406(k, 7 * k * k - 300 * k, 0x185) for k in range(50)]
    dec, first, last = EncoderDecoder(wheel), None, None
    for f in frames:
        r = dec.decode(f)
        last = unwrap_ticks(last, r.ticks, r.bits)
        first = last if first is None else first
    bank, odo = DecoderBank([wheel]), EncoderOdometer([wheel])
    for f in frames:
        for r in bank.decode(f):
            odo.push(r)
    assert odo.path_length_m() == abs(last - first) * wheel.metres_per_tick
    assert odo.distance_m("wheel") == (last - first) * wheel.direction * wheel.metres_per_tick
    assert odo.push(EncoderReading(t_ns=99, ticks=0, bits=32, velocity_ticks_s=None, source="other")) is None
