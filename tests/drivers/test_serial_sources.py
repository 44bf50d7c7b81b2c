"""TriggerSource and GpsSource read their device models through a real pty with pyserial."""

import time

import pytest

from drivers.devicemodels.nmea_gps import NmeaGpsModel
from drivers.devicemodels.trigger_controller import TriggerControllerModel
from drivers.serial.clock_sync import HostClock, PassiveClockSync
from drivers.serial.gps_source import GpsSource
from drivers.serial.trigger_source import TriggerSource
from pipeodo.core.errors import DeviceError


def _collect(source, n, timeout_s=5.0):
    out = []
    t_end = time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < t_end:
        out += source.poll()
    return out


def test_trigger_source_over_pty_alternates_and_maps_clock():
    clock = HostClock(speed=4.0)
    with TriggerControllerModel(30.0, 2000, clock=clock, device_offset_us=987_654_321, drift_ppm=50) as model:
        src = TriggerSource(model.port, clock=clock.now_ns)
        src.configure(30.0, 1500)
        ev = _collect(src, 60)
        src.close()
    assert len(ev) >= 60
    kinds = [e.kind for e in ev]
    assert all(a != b for a, b in zip(kinds, kinds[1:]))  # strict alternation
    assert src.stats.crc_errors == 0 and src.stats.frames_lost == 0
    fired = dict(model.fired)
    # host stamps recover the model's trigger times to within the pty latency (scaled x4)
    errs = [abs(e.t_ns - min(fired, key=lambda t: abs(t - e.t_ns))) for e in ev]
    assert max(errs) < 20e6
    assert model.configs and model.configs[0].exposure_us == 1500


def test_trigger_source_counts_garbage_crc_and_gaps():
    clock = HostClock(speed=8.0)
    with TriggerControllerModel(
        60.0, clock=clock, garbage_probability=0.3, corrupt_probability=0.1, drop_probability=0.1, seed=5
    ) as model:
        src = TriggerSource(model.port, clock=clock.now_ns)
        ev = _collect(src, 200)
        src.close()
    st = src.stats
    assert st.bytes_discarded > 0 and st.crc_errors > 0 and st.seq_gaps > 0
    fired = {t for t, _ in model.fired}
    assert len(ev) >= 150
    # every decoded event is a trigger that was really fired (no corrupted value passed CRC)
    assert all(min(abs(e.t_ns - t) for t in fired) < 40e6 for e in ev[::10])


def test_clock_sync_follows_lower_envelope():
    sync = PassiveClockSync(max_skew=100e-6)
    offset = 5_000_000
    delays = [3e6, 1e6, 8e6, 1e6, 2e6]
    for i, d in enumerate(delays * 10):
        t_dev = i * 10_000_000
        sync.update(t_dev, t_dev + offset + int(d))
    assert abs(sync.offset_ns - (offset + 1e6)) < 0.2e6


def test_missing_port_is_device_error():
    with pytest.raises(DeviceError, match="serial port /dev/does-not-exist: cannot open"):
        TriggerSource("/dev/does-not-exist")


def test_gps_source_over_pty():
    clock = HostClock(speed=10.0)
    pos = (47.3769, 8.5417, 450.0)
    with NmeaGpsModel(lambda t: pos, rate_hz=2.0, clock=clock, corrupt_probability=0.3, seed=1) as model:
        src = GpsSource(model.port, clock=clock.now_ns, horizontal_sigma_m=0.5)
        fixes = _collect(src, 4, timeout_s=6.0)
        src.close()
    assert len(fixes) >= 4
    f = fixes[0]
    assert f.latitude_deg == pytest.approx(pos[0], abs=1e-7)
    assert f.longitude_deg == pytest.approx(pos[1], abs=1e-7)
    assert f.altitude_m == pytest.approx(pos[2], abs=1e-3)
    assert f.position_covariance[0, 0] == pytest.approx((0.9 * 0.5) ** 2)
    assert src.health()["checksum_errors"] > 0


def test_gps_no_fix_reports_nothing():
    clock = HostClock(speed=10.0)
    with NmeaGpsModel(lambda t: (0, 0, 0), rate_hz=2.0, clock=clock, fix_quality=0) as model:
        src = GpsSource(model.port, clock=clock.now_ns)
        t_end = time.monotonic() + 1.0
        fixes = []
        while time.monotonic() < t_end:
            fixes += src.poll()
        src.close()
    assert fixes == [] and src.no_fix >= 2


def test_sequence_wrap_over_pty_is_not_a_gap():
    clock = HostClock(speed=4.0)
    with TriggerControllerModel(60.0, clock=clock, start_seq=65525) as model:
        # no clock-sync warm-up here: the wrap lies in the first messages
        src = TriggerSource(model.port, clock=clock.now_ns, warmup_messages=0)
        ev = _collect(src, 30)
        src.close()
    seqs = [e.seq for e in ev]
    assert 65535 in seqs and 0 in seqs
    assert src.stats.seq_gaps == 0 and src.stats.frames_lost == 0


def test_triggers_wait_for_the_clock_sync_to_settle():
    """The first messages' receive latency is in the passive offset: their stamps are held back."""
    clock = HostClock(speed=4.0)
    with TriggerControllerModel(60.0, clock=clock) as model:
        src = TriggerSource(model.port, clock=clock.now_ns, warmup_messages=10)
        ev = _collect(src, 5)
        src.close()
    assert src.warmup_dropped == 10 and src.health()["warmup_dropped"] == 10
    assert ev[0].seq >= 10  # nothing from the warm-up is published


class _BrokenPort:
    """A port whose reads fail, as a USB-serial adapter that was unplugged."""

    port = "/dev/ttyFAKE"
    in_waiting = 0

    def read(self, n):
        raise OSError(5, "Input/output error")

    def close(self):
        raise OSError(9, "Bad file descriptor")


@pytest.mark.parametrize("make", [lambda p: GpsSource(p), lambda p: TriggerSource(p)])
def test_a_failed_read_names_the_port_and_is_quiet_once_closed(make):
    src = make(_BrokenPort())
    assert src.port == "/dev/ttyFAKE"
    with pytest.raises(
        DeviceError, match=r"^serial port /dev/ttyFAKE: read failed \(\[Errno 5\] Input/output error\)$"
    ):
        src.poll()
    src.close()  # a close that fails is swallowed
    assert src.poll() == [] and list(src) == []
