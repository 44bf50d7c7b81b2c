"""MPU-6050/9250 driver against its register-level model."""

import math

import numpy as np
import pytest

from drivers.devicemodels import mpu6050 as M
from drivers.devicemodels import stimulus
from drivers.devicemodels.mpu6050 import Mpu6050Model
from drivers.i2c.mpu6050 import Mpu6050
from imu_rig import concat, match_truth, poll, rig
from pipeodo.core.errors import DeviceError

G = 9.80665


def make(variant="mpu6050", stim=None, ppm=0.0, rate_hz=200.0, nack_probability=0.0, **kw):
    clock, sim, bus = rig(nack_probability=nack_probability)
    model = sim.attach(Mpu6050Model(stim or stimulus.sinusoid(), clock, variant=variant, clock_ppm=ppm))
    drv = Mpu6050(bus, rate_hz=rate_hz, now_ns=clock.now_ns, sleep=clock.sleep, **kw)
    return clock, sim, bus, model, drv


@pytest.mark.parametrize("variant", ["mpu6050", "mpu9250", "mpu9255"])
def test_configuration_written(variant):
    clock, sim, bus, model, drv = make(variant, gyro_range_rad_s=math.radians(900), accel_range_m_s2=6 * G, rate_hz=250)
    drv.open()
    assert drv.part == {"mpu6050": "MPU-6050", "mpu9250": "MPU-9250", "mpu9255": "MPU-9255"}[variant]
    assert model.regs[M.SMPLRT_DIV] == 3 and model.sample_rate_hz == 250.0 and drv.odr_hz == 250.0
    assert (model.regs[M.GYRO_CONFIG] >> 3) & 3 == 2  # 1000 dps covers the 900 dps asked for
    assert (model.regs[M.ACCEL_CONFIG] >> 3) & 3 == 2  # 8 g covers 6 g
    assert model.regs[M.CONFIG] & 7 == 2  # 98 Hz DLPF below the 125 Hz Nyquist rate
    assert model.regs[M.FIFO_EN] == 0x78 and model.regs[M.USER_CTRL] & 0x40
    assert not model.regs[M.PWR_MGMT_1] & 0x40  # awake
    assert model.regs[0x1D] == (0 if variant == "mpu6050" else 2)  # ACCEL_CONFIG2: 9250 accel DLPF
    assert drv.gyro_range_rad_s == pytest.approx(math.radians(1000)) and drv.accel_range_m_s2 == pytest.approx(8 * G)


def test_samples_scaled_and_timestamped():
    clock, sim, bus, model, drv = make(ppm=400.0)
    drv.open()
    t, g, a = concat(poll(drv, clock, 6.0))
    truth = model.truth
    assert len(t) >= len(truth.t_ns) - 60 and len(t) <= len(truth.t_ns)
    # no loss: the driver's k-th sample is the model's k-th sample
    n = len(t)
    np.testing.assert_allclose(g, truth.gyro[:n], atol=drv.gyro_lsb / 2 + 1e-12)
    np.testing.assert_allclose(a, truth.accel[:n], atol=drv.accel_lsb / 2 + 1e-12)
    dt_err = (t - truth.t_ns[:n]) * 1e-9
    late = dt_err[n // 2 :]
    assert np.abs(late).max() < 0.5 / drv.odr_hz
    assert np.all(np.diff(t) > 0)
    assert drv.timestamper.rate_hz == pytest.approx(200.0 * (1 + 400e-6), rel=50e-6)
    assert drv.stats.overflows == 0 and drv.stats.lost_samples == 0


def test_saturation_at_configured_range():
    stim = stimulus.constant(gyro_B=(math.radians(3000), 0.0, -1.0), accel_B=(0.0, 0.0, 20 * G))
    clock, sim, bus, model, drv = make(stim=stim, gyro_range_rad_s=math.radians(2000), accel_range_m_s2=16 * G)
    drv.open()
    t, g, a = concat(poll(drv, clock, 0.5))
    assert np.allclose(g[:, 0], 32767 * drv.gyro_lsb) and np.allclose(g[:, 2], -1.0, atol=drv.gyro_lsb)
    assert np.allclose(a[:, 2], 32767 * drv.accel_lsb)
    assert drv.stats.saturated_samples == len(t)


@pytest.mark.parametrize("variant", ["mpu6050", "mpu9250"])
def test_fifo_overflow_detected_and_gap_in_timestamps(variant):
    clock, sim, bus, model, drv = make(variant)
    drv.open()
    batches = poll(drv, clock, 14.0, stall=(3.0, 7.0))  # 7 s without reads: the FIFO overflows
    assert drv.stats.overflows == 1 and any(b.overflow for b in batches)
    t, g, a = concat(batches)
    truth = model.truth
    idx = match_truth(t, truth.t_ns)
    # every sample the driver kept is a true sample, values included, at its true time
    settled = t > t[0] + 1e9
    np.testing.assert_allclose(g[settled], truth.gyro[idx[settled]], atol=drv.gyro_lsb / 2 + 1e-12)
    assert np.abs(t - truth.t_ns[idx])[settled].max() < 0.5e9 / drv.odr_hz
    gap = np.diff(t).max() * 1e-9
    assert gap > 6.0
    # the gap is accounted for: lost samples = true samples missing between kept ones
    kept = np.zeros(len(truth.t_ns), bool)
    kept[idx] = True
    missing_true = int((~kept[: idx[-1] + 1]).sum())
    assert drv.stats.lost_samples == missing_true


def test_wrong_who_am_i_names_address_expected_and_found():
    clock, sim, bus, model, drv = make()
    model.regs[M.WHO_AM_I] = 0x12
    model.who_am_i = 0x12
    with pytest.raises(DeviceError) as e:
        drv.open()
    assert str(e.value) == (
        "I2C bus sim-i2c, device 0x68: MPU-6050/9250 WHO_AM_I identity register 0x75 reads 0x12, "
        "expected 0x68 (MPU-6050), 0x71 (MPU-9250), 0x73 (MPU-9255); wrong address or another chip"
    )


def test_absent_device_is_a_nack_storm():
    clock, sim, bus, model, drv = make()
    drv.address = 0x69
    with pytest.raises(
        DeviceError, match=r"device 0x69: NACK storm, read register 0x75 failed 5 times in a row \(EREMOTEIO\)"
    ):
        drv.open()
    assert bus.stats.nacks == 5 and bus.stats.failures == 1


def test_isolated_nacks_recovered_and_counted():
    clock, sim, bus, model, drv = make(nack_probability=0.05)
    drv.open()
    t, g, a = concat(poll(drv, clock, 3.0))
    assert bus.stats.nacks > 5 and bus.stats.recovered > 0 and bus.stats.failures == 0
    n = len(t)
    np.testing.assert_allclose(g, model.truth.gyro[:n], atol=drv.gyro_lsb / 2 + 1e-12)
    assert drv.stats.lost_samples == 0


def test_nack_storm_mid_run_raises():
    clock, sim, bus, model, drv = make()
    drv.open()
    poll(drv, clock, 0.2)
    sim.nack_next(50, address=0x68)
    with pytest.raises(DeviceError, match="NACK storm"):
        drv.read()


def test_bytes_lost_in_a_failed_fifo_read_resync():
    clock, sim, bus, model, drv = make()
    drv.open()
    poll(drv, clock, 3.0)  # past the first seconds, where the period fit is still young
    clock.sleep(0.2)  # 40 frames waiting: a multi-chunk read
    sim.lose_next_read(1, address=0x68, register=M.FIFO_R_W)  # the first 32-byte chunk is popped and lost
    b = drv.read()
    assert len(b) == 0 and drv.stats.fifo_resyncs == 1
    batches = poll(drv, clock, 2.0)
    truth = model.truth
    # the first readout after the reset: the gap is estimated from the host time (+-1 sample
    # under 2 ms latency jitter), so its samples are the true ones within one period
    first = next(x for x in batches if len(x))
    k = np.array([np.argmin(np.abs(truth.gyro - gg).sum(axis=1)) for gg in first.gyro_B])
    np.testing.assert_allclose(first.gyro_B, truth.gyro[k], atol=drv.gyro_lsb / 2 + 1e-12)
    assert np.abs(first.t_ns - truth.t_ns[k]).max() < 1.0e9 / drv.odr_hz
    # from the next readout on, the gap estimate is settled: every sample exact
    t, g, a = concat(batches[batches.index(first) + 2 :])
    idx = match_truth(t, truth.t_ns)
    np.testing.assert_allclose(g, truth.gyro[idx], atol=drv.gyro_lsb / 2 + 1e-12)
    np.testing.assert_allclose(a, truth.accel[idx], atol=drv.accel_lsb / 2 + 1e-12)
