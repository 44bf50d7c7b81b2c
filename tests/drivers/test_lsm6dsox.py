"""LSM6DSOX driver against its register-level model (tagged FIFO)."""

import math

import numpy as np
import pytest

from drivers.devicemodels import lsm6dsox as M
from drivers.devicemodels import stimulus
from drivers.devicemodels.lsm6dsox import Lsm6dsoxModel, tag_byte
from drivers.i2c.lsm6dsox import Lsm6dsox
from imu_rig import concat, match_truth, poll, rig
from pipeodo.core.errors import DeviceError

G = 9.80665


def make(stim=None, ppm=-600.0, nack_probability=0.0, **kw):
    clock, sim, bus = rig(nack_probability=nack_probability)
    model = sim.attach(Lsm6dsoxModel(stim or stimulus.sinusoid(), clock, clock_ppm=ppm))
    drv = Lsm6dsox(bus, now_ns=clock.now_ns, sleep=clock.sleep, **kw)
    return clock, sim, bus, model, drv


@pytest.mark.parametrize(
    "rate,gdps,ag,odr_code,gbits,xl_bits",
    [(200, 1000, 8, 5, 0b1000, 0b1100), (100, 100, 3, 4, 0b0010, 0b1000), (400, 2000, 16, 6, 0b1100, 0b0100)],
)
def test_configuration_written(rate, gdps, ag, odr_code, gbits, xl_bits):
    clock, sim, bus, model, drv = make(rate_hz=rate, gyro_range_rad_s=math.radians(gdps), accel_range_m_s2=ag * G)
    drv.open()
    assert model.regs[M.CTRL1_XL] == (odr_code << 4) | xl_bits
    assert model.regs[M.CTRL2_G] == (odr_code << 4) | gbits
    assert model.regs[M.CTRL3_C] == 0x44
    assert model.regs[M.FIFO_CTRL3] == (odr_code << 4) | odr_code and model.fifo_mode == 6
    assert drv.odr_hz == M.ODR_HZ[odr_code]
    assert model.gyro_lsb_rad_s == pytest.approx(drv.gyro_lsb) and model.accel_lsb_m_s2 == pytest.approx(drv.accel_lsb)


def test_samples_scaled_and_timestamped():
    clock, sim, bus, model, drv = make()
    drv.open()
    t, g, a = concat(poll(drv, clock, 6.0))
    n = len(t)
    truth = model.truth
    assert n > 1150
    np.testing.assert_allclose(g, truth.gyro[:n], atol=drv.gyro_lsb / 2 + 1e-12)
    np.testing.assert_allclose(a, truth.accel[:n], atol=drv.accel_lsb / 2 + 1e-12)
    late = slice(n // 2, None)
    assert np.abs((t - truth.t_ns[:n])[late]).max() < 0.5e9 / drv.odr_hz
    assert drv.timestamper.rate_hz == pytest.approx(208 * (1 - 600e-6), rel=50e-6)
    assert drv.stats.overflows == 0 and drv.stats.lost_samples == 0 and drv.stats.extra["dropped_words"] == 0


def test_overflow_detected_torn_slot_dropped_gap_accounted():
    clock, sim, bus, model, drv = make()
    drv.open()
    batches = poll(drv, clock, 6.0, stall=(2.0, 2.0))  # 2 s at 208 Hz = 832 words > 512
    assert drv.stats.overflows >= 1 and any(b.overflow for b in batches)
    t, g, a = concat(batches)
    truth = model.truth
    idx = match_truth(t, truth.t_ns)
    settled = t > t[0] + 1e9
    np.testing.assert_allclose(g[settled], truth.gyro[idx[settled]], atol=drv.gyro_lsb / 2 + 1e-12)
    np.testing.assert_allclose(a[settled], truth.accel[idx[settled]], atol=drv.accel_lsb / 2 + 1e-12)
    assert np.abs(t - truth.t_ns[idx])[settled].max() < 0.5e9 / drv.odr_hz
    kept = np.zeros(len(truth.t_ns), bool)
    kept[idx] = True
    assert drv.stats.lost_samples == int((~kept[: idx[-1] + 1]).sum())
    assert np.all(np.diff(t) > 0)


def test_pairing_by_tag_counter():
    clock, sim, bus, model, drv = make()

    def word(sensor, cnt, xyz):
        return bytes(tag_byte(sensor, np.array([cnt]))) + np.array(xyz, "<i2").tobytes()

    words = (
        word(2, 0, [9, 9, 9])  # accel of a slot whose gyro word was overwritten
        + word(1, 1, [1, 2, 3]) + word(2, 1, [4, 5, 6])
        + word(1, 2, [7, 8, 9]) + word(3, 2, [0, 0, 0]) + word(2, 2, [10, 11, 12])  # temperature word ignored
        + word(1, 3, [13, 14, 15])  # newest slot: accel not yet read
    )
    g, a, dropped, pending = drv._pair(words)
    assert g.tolist() == [[1, 2, 3], [7, 8, 9]] and a.tolist() == [[4, 5, 6], [10, 11, 12]]
    assert dropped == 1 and len(pending) == 7
    g2, a2, d2, p2 = drv._pair(pending + word(2, 3, [16, 17, 18]))
    assert g2.tolist() == [[13, 14, 15]] and a2.tolist() == [[16, 17, 18]] and d2 == 0 and p2 == b""


def test_wrong_who_am_i():
    clock, sim, bus, model, drv = make()
    model.regs[M.WHO_AM_I] = 0x69
    with pytest.raises(DeviceError) as e:
        drv.open()
    assert str(e.value) == (
        "I2C bus sim-i2c, device 0x6A: LSM6DSOX WHO_AM_I identity register 0x0F reads 0x69, "
        "expected 0x6C (LSM6DSOX); wrong address or another chip"
    )


def test_nacks_recovered_and_storm_raises():
    clock, sim, bus, model, drv = make(nack_probability=0.05)
    drv.open()
    t, g, a = concat(poll(drv, clock, 2.0))
    assert bus.stats.nacks > 0 and bus.stats.recovered > 0
    np.testing.assert_allclose(g, model.truth.gyro[: len(t)], atol=drv.gyro_lsb / 2 + 1e-12)
    sim.nack_next(100)
    with pytest.raises(DeviceError, match=r"device 0x6A: NACK storm"):
        drv.read()


def test_words_lost_in_a_failed_fifo_read():
    """A 28-byte chunk (4 whole words) popped and lost: the stream stays aligned, the torn slot
    is dropped and the loss is accounted; every sample delivered is a true one at its time."""
    clock, sim, bus, model, drv = make()
    drv.open()
    poll(drv, clock, 3.0)  # past the first seconds, where the period fit is still young
    clock.sleep(0.1)
    sim.lose_next_read(1, address=0x6A, register=M.FIFO_DATA_OUT_TAG)
    t, g, a = concat([drv.read()] + poll(drv, clock, 2.0))
    truth = model.truth
    idx = match_truth(t, truth.t_ns)
    np.testing.assert_allclose(g, truth.gyro[idx], atol=drv.gyro_lsb / 2 + 1e-12)
    np.testing.assert_allclose(a, truth.accel[idx], atol=drv.accel_lsb / 2 + 1e-12)
    assert np.abs(t - truth.t_ns[idx]).max() < 0.5e9 / drv.odr_hz
    assert drv.stats.lost_samples == 2  # 4 words = 2 slots


def test_shifted_words_detected():
    clock, sim, bus, model, drv = make()

    rng = np.random.default_rng(3)

    def word(sensor, cnt):  # samples of a moving sensor: the data bytes vary word to word
        return bytes(tag_byte(sensor, np.array([cnt]))) + rng.integers(-3000, 3000, 3).astype("<i2").tobytes()

    stream = b"".join(word(1, c % 4) + word(2, c % 4) for c in range(6))
    assert drv._words_plausible(stream)
    assert not drv._words_plausible(stream[3:-4])  # shifted by 3 bytes: tags are data bytes
    assert not drv._words_plausible(word(1, 0) + word(2, 2))  # TAG_CNT jumped inside a readout
