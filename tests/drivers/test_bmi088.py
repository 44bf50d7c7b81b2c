"""BMI088 driver (two devices) against its register-level models."""

import math

import numpy as np
import pytest

from drivers.devicemodels import bmi088 as M
from drivers.devicemodels import stimulus
from drivers.devicemodels.bmi088 import Bmi088AccelModel, Bmi088GyroModel
from drivers.i2c.bmi088 import Bmi088
from imu_rig import concat, match_truth, poll, rig
from pipeodo.core.errors import DeviceError

G = 9.80665


def make(stim=None, acc_ppm=150.0, gyro_ppm=-250.0, nack_probability=0.0, **kw):
    stim = stim or stimulus.sinusoid()
    clock, sim, bus = rig(nack_probability=nack_probability)
    acc = sim.attach(Bmi088AccelModel(stim, clock, clock_ppm=acc_ppm))
    gyr = sim.attach(Bmi088GyroModel(stim, clock, clock_ppm=gyro_ppm))
    drv = Bmi088(bus, now_ns=clock.now_ns, sleep=clock.sleep, **kw)
    return clock, sim, bus, acc, gyr, drv, stim


def test_configuration_written():
    clock, sim, bus, acc, gyr, drv, _ = make(rate_hz=200, gyro_range_rad_s=math.radians(600), accel_range_m_s2=7 * G)
    drv.open()
    assert acc.regs[M.ACC_PWR_CTRL] == 0x04 and acc.regs[M.ACC_PWR_CONF] == 0x00 and acc.active
    assert acc.regs[M.ACC_CONF] == 0xA9 and acc.odr_hz == 200.0  # normal filter, 200 Hz
    assert acc.regs[M.ACC_RANGE] == 2  # 12 g covers 7 g
    assert acc.regs[M.ACC_FIFO_CONFIG_0] == 0x02 and acc.regs[M.ACC_FIFO_CONFIG_1] == 0x50
    assert gyr.regs[M.GYRO_RANGE] == 1  # 1000 dps covers 600 dps
    assert gyr.regs[M.GYRO_BANDWIDTH] & 0x7F == 0x06 and gyr.odr_hz == 200.0
    assert gyr.regs[M.GYRO_FIFO_CONFIG_1] == 0x80 and gyr.regs[M.GYRO_LPM1] == 0
    assert drv.odr_hz == 200.0 and drv.accel_odr_hz == 200.0
    assert drv.gyro_range_rad_s == pytest.approx(math.radians(1000)) and drv.accel_range_m_s2 == pytest.approx(12 * G)


def test_rates_above_common_odrs():
    clock, sim, bus, acc, gyr, drv, _ = make(rate_hz=1000)
    drv.open()
    assert drv.odr_hz == 1000.0 and gyr.regs[M.GYRO_BANDWIDTH] & 0x7F == 0x02
    assert drv.accel_odr_hz == 1600.0 and acc.regs[M.ACC_CONF] & 0x0F == 0x0C


def test_samples_scaled_timestamped_and_accel_interpolated():
    clock, sim, bus, acc, gyr, drv, stim = make()
    drv.open()
    t, g, a = concat(poll(drv, clock, 6.0))
    gt = gyr.truth
    n = len(t)
    assert n > 1100
    # gyro is the master stream: k-th sample = model's k-th sample
    np.testing.assert_allclose(g, gt.gyro[:n], atol=drv.gyro_lsb / 2 + 1e-12)
    late = slice(n // 2, None)
    assert np.abs((t - gt.t_ns[:n])[late]).max() < 0.5e9 / drv.odr_hz
    assert drv.timestamper.rate_hz == pytest.approx(200 * (1 - 250e-6), rel=50e-6)
    assert drv.accel_timestamper.rate_hz == pytest.approx(200 * (1 + 150e-6), rel=50e-6)
    # the accelerometer interpolated to the gyro's true time matches the true specific force
    _, a_true = stim(clock.seconds(gt.t_ns[:n]))
    assert np.abs(a[late] - a_true[late]).max() < 0.02
    assert np.abs(a[late] - a_true[late]).mean() < 0.005
    assert np.all(np.diff(t) > 0)
    assert drv.stats.overflows == 0 and drv.stats.lost_samples == 0 and drv.stats.extra["accel_lost"] == 0


def test_static_gravity_in_si():
    clock, sim, bus, acc, gyr, drv, _ = make(stim=stimulus.constant(gyro_B=(0.01, -0.02, 0.5), accel_B=(0.3, -0.2, G)))
    drv.open()
    t, g, a = concat(poll(drv, clock, 1.0))
    np.testing.assert_allclose(g, np.tile([0.01, -0.02, 0.5], (len(t), 1)), atol=drv.gyro_lsb / 2 + 1e-12)
    np.testing.assert_allclose(a, np.tile([0.3, -0.2, G], (len(t), 1)), atol=drv.accel_lsb / 2 + 1e-12)


def test_overflow_of_both_fifos_detected_and_gap_accounted():
    clock, sim, bus, acc, gyr, drv, _ = make()
    drv.open()
    batches = poll(drv, clock, 6.0, stall=(2.0, 1.0))  # 1 s without reads: both FIFOs overflow
    assert any(b.overflow for b in batches) and drv.stats.overflows >= 2
    t, g, a = concat(batches)
    gt = gyr.truth
    idx = match_truth(t, gt.t_ns)
    settled = t > t[0] + 1e9
    np.testing.assert_allclose(g[settled], gt.gyro[idx[settled]], atol=drv.gyro_lsb / 2 + 1e-12)
    assert np.abs(t - gt.t_ns[idx])[settled].max() < 0.5e9 / drv.odr_hz
    kept = np.zeros(len(gt.t_ns), bool)
    kept[idx] = True
    assert drv.stats.lost_samples == int((~kept[: idx[-1] + 1]).sum())
    # the accelerometer's skip frame reported its loss exactly
    at = acc.truth.t_ns
    assert drv.stats.extra["accel_lost"] == pytest.approx(1.0 * 200 - 1024 // 7, abs=8)
    assert drv.accel_timestamper.stats.lost_reported == drv.stats.extra["accel_lost"]
    assert len(at) > 0


@pytest.mark.parametrize(
    "which,reg,expected", [("acc", 0x18, "0x1E (BMI088 accelerometer)"), ("gyr", 0x68, "0x0F (BMI088 gyroscope)")]
)
def test_wrong_chip_id_names_address_expected_and_found(which, reg, expected):
    clock, sim, bus, acc, gyr, drv, _ = make()
    dev = acc if which == "acc" else gyr
    dev.regs[0x00] = 0x55
    dev.chip_id = 0x55
    with pytest.raises(DeviceError) as e:
        drv.open()
    assert f"device 0x{reg:02X}" in str(e.value)
    assert f"reads 0x55, expected {expected}" in str(e.value)


def test_nacks_recovered_and_storm_raises():
    clock, sim, bus, acc, gyr, drv, _ = make(nack_probability=0.03)
    drv.open()
    t, g, a = concat(poll(drv, clock, 2.0))
    assert bus.stats.nacks > 0 and bus.stats.recovered > 0 and drv.stats.lost_samples == 0
    np.testing.assert_allclose(g, gyr.truth.gyro[: len(t)], atol=drv.gyro_lsb / 2 + 1e-12)
    sim.nack_next(100, address=0x18)
    with pytest.raises(DeviceError, match=r"device 0x18: NACK storm"):
        drv.read()


def test_accel_frame_parser_handles_skip_sensortime_and_garbage():
    clock, sim, bus, acc, gyr, drv, _ = make()
    frame = bytes([0x84]) + np.array([1, -2, 3], "<i2").tobytes()
    raw, lost, desync = drv._parse_accel(bytes([0x40, 7]) + frame + frame + bytes([0x44, 1, 2, 3, 0x80, 0]))
    assert raw.tolist() == [[1, -2, 3], [1, -2, 3]] and lost == 7 and not desync
    raw, lost, desync = drv._parse_accel(frame + bytes([0x13, 0, 0]))
    assert raw.shape == (1, 3) and desync
    raw, lost, desync = drv._parse_accel(bytes([0x40, 0xFF]) + frame)
    assert lost is None


@pytest.mark.parametrize("stall_s", [1.0, 3.0])  # skip count exact (< 255) / saturated (0xFF: estimated)
def test_accel_loss_accounted(stall_s):
    clock, sim, bus, acc, gyr, drv, _ = make()
    drv.open()
    flushed_in_open = len(acc.truth.t_ns)  # open() clears the FIFO after configuring
    poll(drv, clock, 6.0, stall=(2.0, stall_s))
    ts = drv.accel_timestamper.stats
    true_lost = len(acc.truth.t_ns) - flushed_in_open - ts.samples - len(acc.fifo) // 7
    assert true_lost > 0
    assert ts.lost_reported + ts.lost_estimated == true_lost
    assert (ts.lost_reported > 0) == (stall_s == 1.0)


def test_silent_accelerometer_is_a_device_error():
    clock, sim, bus, acc, gyr, drv, _ = make()
    drv.open()
    acc.regs[M.ACC_PWR_CTRL] = 0x00  # the accelerometer falls into suspend behind the driver's back
    acc._restart()
    acc.fifo.clear()
    with pytest.raises(DeviceError, match=r"device 0x18: BMI088 accelerometer delivered no FIFO data for 1 s"):
        poll(drv, clock, 3.0)
