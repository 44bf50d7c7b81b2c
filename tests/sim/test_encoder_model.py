"""CAN encoder model: frames decoded here straight from the protocol specs give back the distance."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from pipeodo.core.config import EncoderConfig, EncoderSimTruth
from pipeodo.core.errors import ConfigError
from pipeodo.services.sim.encoder_model import EncoderModel

RATE = 200.0


def _profile(duration_s=20.0, slip_fraction=0.3):
    """Crawler path s(t): accelerate, cruise at 0.2 m/s, stop; a slip burst 8-9 s."""
    t = np.arange(int(duration_s * RATE) + 1) / RATE
    v = np.clip(t / 2.0, 0, 1) * 0.2 * (t < 15) + 0 * t
    path = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) / RATE)])
    slip = ((t > 8) & (t < 9)) * slip_fraction
    wheel = np.concatenate([[0.0], np.cumsum(0.5 * ((v * (1 + slip))[1:] + (v * (1 + slip))[:-1]) / RATE)])
    return t, path, wheel


def _unwrap(raw: np.ndarray, bits: int) -> np.ndarray:
    d = np.diff(raw.astype(np.int64))
    m = 1 << bits
    d = (d + m // 2) % m - m // 2
    return np.concatenate([[raw[0]], raw[0] + np.cumsum(d)])


def _decode_cia406(frames, cob_id, offset, bits):
    """TPDO: COB-ID, position value UNSIGNED<bits> little-endian at byte offset (CiA 301/406)."""
    sel = [f for f in frames if not f.is_error and f.arbitration_id == cob_id]
    t = np.array([f.t_ns for f in sel])
    n = bits // 8
    raw = np.array([int.from_bytes(f.data[offset : offset + n], "little") for f in sel], dtype=np.int64)
    assert all(len(f.data) >= 4 for f in sel)
    return t, raw


@pytest.mark.parametrize("bits,offset,direction", [(32, 0, 1), (24, 2, -1), (16, 4, 1)])
def test_cia406_decoded_distance_matches_wheel_distance_and_path(bits, offset, direction):
    sim = EncoderSimTruth(initial_ticks=(1 << bits) - 3000, frame_drop_probability=0.05)
    cfg = EncoderConfig(bits=bits, byte_offset=offset, direction=direction, sim=sim)
    model = EncoderModel(cfg, np.random.default_rng(1), t0_ns=10**18)
    t, path, wheel = _profile()
    frames, truth = model.frames(t, wheel)
    t_ns, raw = _decode_cia406(frames, 0x185, offset, bits)
    assert np.all(raw < (1 << bits))
    ticks = _unwrap(raw, bits)
    assert ticks.max() > (1 << bits) if direction == 1 else True  # the counter really wrapped (upwards)
    d_meas = direction * (ticks - sim.initial_ticks) * cfg.metres_per_tick  # nominal scale
    ts = (t_ns - 10**18) * 1e-9
    # with the true scale, the wheel distance comes back to one tick
    wheel_at = np.interp(ts, t, wheel)
    assert (
        np.max(np.abs(d_meas * (1 + sim.scale_error) - wheel_at))
        <= 0.51 * cfg.metres_per_tick * (1 + sim.scale_error) + 1e-3 * 0.2 * 0.01
    )
    # against the true path: within the scale error plus the slip accumulated (1 s at 30 %)
    path_at = np.interp(ts, t, path)
    slip_m = 0.2 * 1.0 * 0.3
    err = np.abs(d_meas - path_at)
    assert err[-1] <= abs(sim.scale_error) * path[-1] + slip_m + 1e-3
    assert err[-1] >= slip_m * 0.5  # the slip is really in there
    # frame rate, drops and jitter
    n_nominal = truth.t_ns.size
    assert n_nominal == pytest.approx(20.0 * cfg.rate_hz, abs=2)
    assert 0.02 < 1 - len(t_ns) / n_nominal < 0.09
    dt = np.diff(truth.t_ns) * 1e-9
    assert np.all(dt > 0) and 0 < np.std(dt) < 1e-3


def test_frames_are_time_ordered_and_error_frames_are_flagged():
    cfg = EncoderConfig()
    model = EncoderModel(cfg, np.random.default_rng(2), error_frame_probability=0.05)
    t, _, wheel = _profile()
    frames, _ = model.frames(t, wheel)
    ts = [f.t_ns for f in frames]
    assert ts == sorted(ts)
    errs = [f for f in frames if f.is_error]
    assert 10 < len(errs) < 90
    assert all(f.arbitration_id == 0x008 and len(f.data) == 8 and f.data[2] == 0x04 for f in errs)
    assert all(f.arbitration_id == 0x185 and len(f.data) == 4 for f in frames if not f.is_error)


def test_chunked_frames_equal_one_window_in_count_and_order():
    cfg = EncoderConfig(sim=EncoderSimTruth(frame_drop_probability=0.0))
    t, _, wheel = _profile()
    m = EncoderModel(cfg, np.random.default_rng(3), error_frame_probability=0.0)
    out = []
    for a in np.arange(0.0, 20.0, 1.0):
        i0, i1 = int(a * RATE), min(int((a + 1) * RATE) + 1, t.size)
        f, _ = m.frames(t[i0:i1], wheel[i0:i1], a, a + 1.0)
        out += f
    ts = [f.t_ns for f in out]
    assert ts == sorted(ts)
    assert len(out) == 1000  # 20 s at 50 Hz, none twice, none lost at the chunk edges
    assert len(set(ts)) == 1000


def test_odrive_encoder_estimates_floats():
    cfg = EncoderConfig(protocol="odrive", node_id=3, counts_per_turn=8192,
                        sim=EncoderSimTruth(frame_drop_probability=0.0))
    model = EncoderModel(cfg, np.random.default_rng(4), error_frame_probability=0.0)
    t, _, wheel = _profile()
    frames, _ = model.frames(t, wheel)
    assert all(f.arbitration_id == (3 << 5 | 0x009) and len(f.data) == 8 for f in frames)
    pos, vel = np.array([struct.unpack("<ff", f.data) for f in frames]).T
    ts = np.array([f.t_ns for f in frames]) * 1e-9
    turns_true = np.interp(ts, t, wheel) / (2 * np.pi * cfg.wheel_radius_m * (1 + cfg.sim.scale_error))
    assert np.max(np.abs((pos - pos[0]) - (turns_true - turns_true[0]))) < 2.0 / 8192 + 1e-5
    assert 0 <= pos[0] < 1.0
    v_true = 0.2 / (2 * np.pi * cfg.wheel_radius_m * (1 + cfg.sim.scale_error))
    cruise = (ts > 3) & (ts < 7)
    assert np.allclose(vel[cruise], v_true, rtol=1e-3)


def test_dbc_encoding_round_trips_through_cantools(tmp_path):
    import cantools

    dbc = tmp_path / "enc.dbc"
    dbc.write_text(
        'VERSION ""\n\nBU_: ENC\n\nBO_ 400 WheelPos: 8 ENC\n'
        ' SG_ Counter : 0|32@1+ (1,0) [0|4294967295] "" Vector__XXX\n'
        ' SG_ Status : 32|8@1+ (1,0) [0|255] "" Vector__XXX\n'
    )
    cfg = EncoderConfig(protocol="dbc", dbc_file=str(dbc), dbc_message="WheelPos", dbc_signal="Counter",
                        sim=EncoderSimTruth(frame_drop_probability=0.0))
    model = EncoderModel(cfg, np.random.default_rng(5), error_frame_probability=0.0)
    t, _, wheel = _profile(5.0)
    frames, truth = model.frames(t, wheel)
    db = cantools.database.load_file(str(dbc))
    got = np.array([db.decode_message(f.arbitration_id, f.data)["Counter"] for f in frames], dtype=np.int64)
    assert np.array_equal(got, truth.ticks_unwrapped % (1 << 32))


def test_bad_dbc_names_are_reported(tmp_path):
    with pytest.raises(ConfigError, match="dbc_file '/nonexistent.dbc' not found"):
        EncoderModel(EncoderConfig(protocol="dbc", dbc_file="/nonexistent.dbc", dbc_message="M", dbc_signal="S"),
                     np.random.default_rng(0))


@pytest.mark.parametrize("protocol", ["cia406", "odrive"])
def test_drivers_decoder_agrees_with_the_independent_encoder(protocol):
    # cross-check: the decoder in drivers/ (another author) reads the ticks this model counted
    from drivers.can.decode import EncoderDecoder

    cfg = EncoderConfig(protocol=protocol, bits=32, byte_offset=0, sim=EncoderSimTruth(frame_drop_probability=0.0))
    model = EncoderModel(cfg, np.random.default_rng(6), error_frame_probability=0.01)
    t, _, wheel = _profile(10.0)
    frames, truth = model.frames(t, wheel)
    dec = EncoderDecoder(cfg)
    readings = [r for r in (dec.decode(f) for f in frames) if r is not None]
    assert len(readings) == truth.t_ns.size
    got = np.array([r.ticks for r in readings], dtype=np.int64)
    if protocol == "cia406":
        assert np.array_equal(got, truth.ticks_unwrapped % (1 << 32))
    else:  # float32 turns: the ODrive counts from its power-up turn
        expect = truth.ticks_unwrapped - cfg.sim.initial_ticks + cfg.sim.initial_ticks % cfg.counts_per_turn
        assert np.max(np.abs(got - expect)) <= 1
