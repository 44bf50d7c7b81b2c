"""Live CAN reader on python-can's virtual bus, and candump/ASC/BLF round trips."""

import struct
import threading

import can
import pytest

from drivers.can.decode import EncoderDecoder, TickUnwrapper
from drivers.can.logfiles import format_candump_line, frame_to_message, parse_candump_line, read_can_log, write_can_log
from drivers.can.source import CAN_ERR_BUSOFF, CAN_ERR_CRTL, CAN_ERR_CRTL_RX_PASSIVE, CAN_ERR_RESTARTED, CanSource
from pipeodo.core.config import EncoderConfig
from pipeodo.core.errors import LogError
from pipeodo.core.types import CanFrame


@pytest.fixture
def vbus(request):
    channel = f"pipeodo-test-{request.node.name}"
    tx = can.Bus(interface="virtual", channel=channel)
    src = CanSource(interface="virtual", channel=channel)
    yield tx, src
    src.close()
    tx.shutdown()


def test_live_frames_decode_across_wrap(vbus):
    tx, src = vbus
    start = 2**32 - 300
    for k in range(10):
        tx.send(
            can.Message(
                arbitration_id=0x185, data=((start + 100 * k) % 2**32).to_bytes(4, "little"), is_extended_id=False
            )
        )
    dec = EncoderDecoder(EncoderConfig(node_id=5))
    unw = TickUnwrapper()
    frames = [src.recv(1.0) for _ in range(10)]
    values = [unw.push(dec.decode(f)) for f in frames]
    assert values == [start + 100 * k for k in range(10)]
    assert all(isinstance(f.t_ns, int) and f.t_ns > 1.6e18 for f in frames)
    assert all(b.t_ns >= a.t_ns for a, b in zip(frames, frames[1:]))
    assert src.health.frames == 10 and src.health.error_frames == 0
    assert src.recv(0.01) is None


def test_error_frames_and_bus_off_reported(vbus):
    tx, src = vbus
    tx.send(
        can.Message(
            arbitration_id=CAN_ERR_CRTL, data=bytes([0, CAN_ERR_CRTL_RX_PASSIVE, 0, 0, 0, 0, 0, 0]), is_error_frame=True
        )
    )
    tx.send(can.Message(arbitration_id=CAN_ERR_BUSOFF, data=bytes(8), is_error_frame=True))
    tx.send(can.Message(arbitration_id=0x185, data=bytes(4)))
    tx.send(can.Message(arbitration_id=CAN_ERR_RESTARTED, data=bytes(8), is_error_frame=True))
    got = [src.recv(1.0) for _ in range(4)]
    assert [f.is_error for f in got] == [True, True, False, True]
    h = src.health
    assert h.error_frames == 3 and h.frames == 1
    assert h.error_passive_events == 1 and h.bus_off_events == 1 and h.restarts == 1
    assert [c[1:] for c in h.state_changes] == [("active", "passive"), ("passive", "bus_off"), ("bus_off", "active")]
    assert h.state == "active" and not h.bus_off


def test_bus_state_polled_where_interface_reports_it():
    class StatefulBus(can.interfaces.virtual.VirtualBus):
        _st = can.BusState.ACTIVE

        @property
        def state(self):
            return self._st

    bus = StatefulBus(channel="pipeodo-stateful")
    src = CanSource(bus=bus, state_poll_s=0.0)
    bus._st = can.BusState.ERROR
    assert src.recv(0.01) is None
    assert src.health.bus_off and src.health.bus_off_events == 1
    bus._st = can.BusState.ACTIVE
    src.recv(0.01)
    assert not src.health.bus_off and src.health.state == "active"
    bus.shutdown()


def test_frames_iterator_stops_on_event(vbus):
    tx, src = vbus
    stop = threading.Event()
    tx.send(can.Message(arbitration_id=0x1, data=b"\x01"))
    got = []
    for f in src.frames(stop=stop, timeout_s=0.01):
        got.append(f)
        stop.set()
    assert len(got) == 1 and got[0].data == b"\x01"


def _frames():
    t0 = 1_797_000_000_123_456_000  # absolute, microsecond-aligned
    out = []
    for k in range(50):
        out.append(
            CanFrame(
                t_ns=t0 + k * 20_000_000,
                arbitration_id=0x185,
                data=((2**32 - 1000 + 37 * k) % 2**32).to_bytes(4, "little"),
            )
        )
        out.append(
            CanFrame(
                t_ns=t0 + k * 20_000_000 + 5_000, arbitration_id=(3 << 5) | 9, data=struct.pack("<ff", 0.5 * k, 1.0)
            )
        )
    out.append(CanFrame(t_ns=t0 + 10**9, arbitration_id=0x18FF0102, data=b"\x01\x02\x03", is_extended=True))
    out.append(CanFrame(t_ns=t0 + 10**9 + 1000, arbitration_id=CAN_ERR_BUSOFF, data=bytes(8), is_error=True))
    return out


def _write_with_python_can(path, frames):
    writer = {".log": can.io.CanutilsLogWriter, ".asc": can.io.ASCWriter, ".blf": can.io.BLFWriter}[path.suffix]
    w = writer(path)
    for f in frames:
        w.on_message_received(frame_to_message(f, channel=1))
    w.stop()


@pytest.mark.parametrize("writer", ["pipeodo", "python-can"])
@pytest.mark.parametrize("suffix,tol_ns", [(".log", 1000), (".asc", 1_000_000), (".blf", 10_000)])
def test_log_round_trip(tmp_path, suffix, tol_ns, writer):
    frames = _frames()
    path = tmp_path / f"run{suffix}"
    if writer == "pipeodo":
        assert write_can_log(path, frames) == len(frames)
    else:
        _write_with_python_can(path, frames)
    back = list(read_can_log(path))
    assert len(back) == len(frames)
    spacing_err = [abs((b.t_ns - back[0].t_ns) - (a.t_ns - frames[0].t_ns)) for a, b in zip(frames, back)]
    assert max(spacing_err) <= min(tol_ns, 10_000)
    for a, b in zip(frames, back):
        assert abs(a.t_ns - b.t_ns) <= tol_ns, (a.t_ns, b.t_ns)
        assert b.is_error == a.is_error
        if not a.is_error:
            assert (b.arbitration_id, b.is_extended, b.data) == (a.arbitration_id, a.is_extended, a.data)
        elif suffix == ".log" and writer == "pipeodo":
            assert b.arbitration_id == CAN_ERR_BUSOFF  # the error class survives
    dec = EncoderDecoder(EncoderConfig(node_id=5))
    unw = TickUnwrapper()
    ticks = [unw.push(r) for r in (dec.decode(f) for f in back) if r is not None]
    assert ticks == [2**32 - 1000 + 37 * k for k in range(50)]


def test_log_errors_name_the_file(tmp_path):
    with pytest.raises(LogError, match=r"run.trc: unknown CAN log format '.trc'"):
        list(read_can_log(tmp_path / "run.trc"))
    with pytest.raises(LogError, match=r"missing.log: CAN log not found"):
        list(read_can_log(tmp_path / "missing.log"))
    bad = tmp_path / "bad.blf"
    bad.write_bytes(b"not a blf file at all" * 10)
    with pytest.raises(LogError, match=r"bad.blf: "):
        list(read_can_log(bad))


def test_candump_lines_as_can_utils_writes_them():
    f = parse_candump_line("(1436509052.249713) vcan0 044#2A366C2BBA")
    assert (f.t_ns, f.arbitration_id, f.data, f.is_extended, f.is_error) == (
        1436509052_249713000,
        0x44,
        bytes.fromhex("2A366C2BBA"),
        False,
        False,
    )
    e = parse_candump_line("(1436509052.300000) can0 20000040#0000000000000000")
    assert e.is_error and e.arbitration_id == CAN_ERR_BUSOFF and not e.is_extended
    x = parse_candump_line("(1.5) can0 18FF0102#R")
    assert x.is_remote and x.is_extended and x.t_ns == 1_500_000_000
    assert parse_candump_line("") is None
    assert format_candump_line(f, "vcan0") == "(1436509052.249713) vcan0 044#2A366C2BBA"
    assert format_candump_line(e) == "(1436509052.300000) can0 20000040#0000000000000000"


def test_candump_garbage_line_names_file_and_line(tmp_path):
    p = tmp_path / "bad.log"
    p.write_text("(1.0) can0 123#00\n(2.0) can0 12G#00\n")
    with pytest.raises(LogError, match=r"bad.log:2: not a candump -L line"):
        list(read_can_log(p))


def test_bus_that_cannot_open_is_a_device_error():
    from pipeodo.core.errors import DeviceError

    with pytest.raises(DeviceError, match=r"CAN bus socketcan:pipeodo-nonexistent0: cannot be opened"):
        CanSource(interface="socketcan", channel="pipeodo-nonexistent0")


def test_close_from_another_thread_ends_the_iterator(vbus):
    tx, src = vbus
    got = []

    def reader():
        for f in src.frames(timeout_s=0.01):
            got.append(f)

    th = threading.Thread(target=reader)
    th.start()
    tx.send(can.Message(arbitration_id=0x2, data=b"\x02"))
    for _ in range(100):
        if got:
            break
        threading.Event().wait(0.01)
    src.close()
    th.join(2.0)
    assert not th.is_alive() and len(got) == 1
