"""The device models themselves behave as the datasheets say (so a driver test means something)."""

import errno

import numpy as np
import pytest
from hypothesis import given, strategies as st

from drivers.can.logfiles import format_candump_line, parse_candump_line
from drivers.devicemodels import mpu6050 as M
from drivers.devicemodels import stimulus
from drivers.devicemodels.base import ByteFifo, SimClock, SimI2CBus
from drivers.devicemodels.mpu6050 import Mpu6050Model
from drivers.i2c.bus import I2CBus, open_i2c_bus
from pipeodo.core.errors import DeviceError
from pipeodo.core.types import CanFrame


def mpu(variant="mpu6050"):
    clock = SimClock()
    sim = SimI2CBus(clock)
    model = sim.attach(Mpu6050Model(stimulus.sinusoid(), clock, variant=variant))
    sim.write_byte_data(0x68, M.PWR_MGMT_1, 0x01)
    sim.write_byte_data(0x68, M.CONFIG, 0x01)
    sim.write_byte_data(0x68, M.SMPLRT_DIV, 4)  # 200 Hz
    sim.write_byte_data(0x68, M.FIFO_EN, 0x78)
    sim.write_byte_data(0x68, M.USER_CTRL, 0x44)
    return clock, sim, model


def count(sim):
    hi, lo = sim.read_i2c_block_data(0x68, M.FIFO_COUNTH, 2)
    return (hi << 8) | lo


def test_mpu6050_ring_overwrites_bytes_and_loses_frame_alignment():
    clock, sim, model = mpu()
    clock.sleep(1.0)  # 200 frames x 12 bytes > 1024
    assert count(sim) == 1024
    assert sim.read_byte_data(0x68, M.INT_STATUS) & 0x10
    assert sim.read_byte_data(0x68, M.INT_STATUS) == 0  # cleared on read
    data = bytes(sim.read_i2c_block_data(0x68, M.FIFO_R_W, 24))
    # the newest 1024 bytes start 1024 mod 12 = 4 bytes into a frame: no frame boundary at 0
    last = model.truth.gyro[-85:]  # 85 frames + 4 bytes are in the FIFO
    first_frame = np.frombuffer(data[4:16], ">i2")
    np.testing.assert_allclose(first_frame[3:] * model.gyro_lsb_rad_s, last[0], atol=model.gyro_lsb_rad_s)


def test_mpu9250_fifo_mode_stops_when_full():
    clock, sim, model = mpu("mpu9250")
    sim.write_byte_data(0x68, M.CONFIG, 0x41)  # FIFO_MODE = 1
    sim.write_byte_data(0x68, M.USER_CTRL, 0x44)
    clock.sleep(1.0)
    assert count(sim) == 504  # 42 whole frames of 12 bytes fit in 512
    data = bytes(sim.read_i2c_block_data(0x68, M.FIFO_R_W, 12))
    first = np.frombuffer(data, ">i2")
    # the oldest frame is kept (not overwritten)
    np.testing.assert_allclose(first[3:] * model.gyro_lsb_rad_s, model.truth.gyro[0], atol=model.gyro_lsb_rad_s)


def test_burst_read_auto_increments_except_on_fifo_register():
    clock, sim, model = mpu()
    clock.sleep(0.1)
    regs = sim.read_i2c_block_data(0x68, M.ACCEL_XOUT_H, 14)
    assert bytes(regs) == bytes(model.regs[M.ACCEL_XOUT_H : M.ACCEL_XOUT_H + 14])
    assert sim.read_i2c_block_data(0x68, M.WHO_AM_I, 1) == [0x68]


def test_wire_time_and_nack_injection():
    clock, sim, model = mpu()
    t0 = clock.now_ns()
    sim.read_i2c_block_data(0x68, M.FIFO_R_W, 32)
    assert clock.now_ns() - t0 == round((4 + 32) * 9 / 400e3 * 1e9)
    sim.nack_next(1)
    with pytest.raises(OSError) as e:
        sim.read_byte_data(0x68, M.WHO_AM_I)
    assert e.value.errno == errno.EREMOTEIO
    assert sim.read_byte_data(0x68, M.WHO_AM_I) == 0x68
    with pytest.raises(OSError):
        sim.read_byte_data(0x42, 0x00)  # nobody there


def test_byte_fifo_policies():
    for policy, kept_first in (("overwrite_frames", 2), ("stop", 0), ("overwrite_bytes", None)):
        f = ByteFifo(20, policy)
        f.push(bytes(np.repeat(np.arange(8, dtype=np.uint8), 3)), 3)  # 8 frames of 3 bytes = 24 > 20
        assert f.overflowed and f.frames_lost == 2
        if kept_first is not None:
            assert f.buf[0] == kept_first and len(f) % 3 == 0
        else:
            assert len(f) == 20 and f.buf[0] == 1  # 4 bytes gone: mid-frame


def test_bus_retry_backoff_and_non_retryable_errors():
    class Flaky:
        def __init__(self, errs):
            self.errs = list(errs)

        def read_byte_data(self, a, r):
            if self.errs:
                raise OSError(self.errs.pop(0), "x")
            return 0x5A

    sleeps = []
    bus = I2CBus(Flaky([errno.EREMOTEIO, errno.EREMOTEIO]), name="flaky", sleep=sleeps.append, backoff_s=1e-3)
    assert bus.read_byte(0x10, 0x01) == 0x5A
    assert sleeps == [1e-3, 2e-3] and bus.stats.nacks == 2 and bus.stats.recovered == 1
    bus = I2CBus(Flaky([errno.ENODEV]), name="flaky", sleep=sleeps.append)
    with pytest.raises(DeviceError, match=r"I2C bus flaky, device 0x10: read register 0x01 failed: ENODEV"):
        bus.read_byte(0x10, 0x01)


def test_block_reads_split_at_32_bytes():
    clock, sim, model = mpu()
    bus = I2CBus(sim, sleep=clock.sleep)
    n0 = sim.transactions
    regs = bus.read_block(0x68, 0x00, 70)
    assert len(regs) == 70 and sim.transactions - n0 == 3
    assert regs[M.CONFIG] == 0x01 and regs[M.SMPLRT_DIV] == 4 and regs[M.FIFO_EN] == 0x78
    assert bus.read_block(0x68, 0x40, 44)[M.PWR_MGMT_1 - 0x40] == 0x01


def test_open_missing_adapter_is_a_device_error():
    with pytest.raises(DeviceError, match=r"I2C bus 97: cannot open /dev/i2c-97"):
        open_i2c_bus(97)


@given(
    t_ns=st.integers(0, 2**62),
    ident=st.integers(0, 0x7FF),
    ext=st.booleans(),
    data=st.binary(max_size=8),
    kind=st.sampled_from(["data", "remote", "error"]),
)
def test_candump_line_round_trip(t_ns, ident, ext, data, kind):
    t_us = t_ns // 1000 * 1000
    if ext:
        ident |= 0x1000
    f = CanFrame(
        t_ns=t_us,
        arbitration_id=ident,
        data=b"" if kind == "remote" else (bytes(8) if kind == "error" else data),
        is_extended=ext and kind != "error",
        is_error=kind == "error",
        is_remote=kind == "remote",
    )
    assert parse_candump_line(format_candump_line(f)) == f


def test_from_arrays_matches_np_interp_and_holds_the_ends():
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.001, 0.01, 500))
    table = rng.normal(size=(500, 6))
    g_tab, a_tab = table[:, :3], table[:, 3:]  # strided views, as the simulator's columns are
    f = stimulus.from_arrays(t, g_tab, a_tab)
    q = np.concatenate([rng.uniform(t[0] - 0.5, t[-1] + 0.5, 300), t[[0, 17, -1]]])
    g, a = f(q)
    ref_g = np.stack([np.interp(q, t, g_tab[:, i]) for i in range(3)], axis=1)
    ref_a = np.stack([np.interp(q, t, a_tab[:, i]) for i in range(3)], axis=1)
    np.testing.assert_allclose(g, ref_g, rtol=0, atol=1e-12)
    np.testing.assert_allclose(a, ref_a, rtol=0, atol=1e-12)
    # at a sample time the sample itself, exactly; outside the table the end values
    np.testing.assert_array_equal(g[-3:], g_tab[[0, 17, -1]])
    g_out, a_out = f(np.array([t[0] - 10.0, t[-1] + 10.0]))
    np.testing.assert_array_equal(g_out, g_tab[[0, -1]])
    np.testing.assert_array_equal(a_out, a_tab[[0, -1]])


def test_from_arrays_is_exact_on_a_linear_signal_and_rejects_bad_tables():
    t = np.linspace(0.0, 10.0, 11)
    g_tab = np.stack([t, 2 * t, -t], axis=1)
    f = stimulus.from_arrays(t, g_tab, np.ones((11, 3)))
    g, a = f(np.array([0.25, 3.5, 9.99]))
    np.testing.assert_allclose(g, [[0.25, 0.5, -0.25], [3.5, 7.0, -3.5], [9.99, 19.98, -9.99]], atol=1e-12)
    np.testing.assert_array_equal(a, np.ones((3, 3)))
    g1, _ = stimulus.from_arrays(t[:1], g_tab[:1], np.ones((1, 3)))(np.array([-1.0, 5.0]))
    np.testing.assert_array_equal(g1, np.zeros((2, 3)))
    with pytest.raises(
        ValueError,
        match=r"from_arrays needs t \(N,\), gyro \(N, 3\), accel \(N, 3\); got \(11,\), \(11, 2\), \(11, 3\)",
    ):
        stimulus.from_arrays(t, g_tab[:, :2], np.ones((11, 3)))


def test_sampled_device_samples_the_stimulus_on_its_own_oscillator():
    from drivers.devicemodels.base import SampledDevice

    clock = SimClock()
    dev = SampledDevice(
        0x10, clock, stimulus.sinusoid(), clock_ppm=100.0, fifo_bytes=64, fifo_policy="stop", record=True
    )
    t, g, a = dev.due_samples(clock.now_ns() + 10**9)  # not started: nothing due
    assert t.size == 0 and g.shape == a.shape == (0, 3)
    t_start = clock.now_ns()
    dev.sampler.start(t_start, 100.0)
    t1, g1, a1 = dev.due_samples(t_start + 50_000_000)
    t2, _, _ = dev.due_samples(t_start + 50_000_000)  # each sample is produced once
    period = 1e9 / (100.0 * (1 + 100e-6))
    np.testing.assert_array_equal(t1, t_start + np.round(np.arange(1, 6) * period).astype(np.int64))
    assert t2.size == 0
    g_ref, a_ref = stimulus.sinusoid()(clock.seconds(t1))
    np.testing.assert_array_equal(g1, g_ref)
    np.testing.assert_array_equal(a1, a_ref)
    assert dev.fifo.policy == "stop" and dev.truth is not None
