"""Bosch BMI088 driver: separate accelerometer and gyroscope devices, both FIFO-read.

Configuration written by :meth:`Bmi088.open` (datasheet BST-BMI088-DS001):

* identity: ACC_CHIP_ID (0x00 at the accelerometer address, 0x18/0x19) must read 0x1E,
  GYRO_CHIP_ID (0x00 at the gyro address, 0x68/0x69) must read 0x0F;
* accelerometer: ACC_SOFTRESET = 0xB6; ACC_PWR_CONF = 0x00 (active), ACC_PWR_CTRL = 0x04
  (on); ACC_CONF = 0xA0 | odr (normal filter) and ACC_ERR_REG checked; ACC_RANGE: the
  smallest of 3/6/12/24 g covering the request; FIFO_CONFIG_0 = 0x02 (stream mode),
  FIFO_CONFIG_1 = 0x50 (accelerometer into the FIFO);
* gyroscope: GYRO_SOFTRESET = 0xB6; GYRO_RANGE: the smallest of 125..2000 dps covering the
  request; GYRO_BANDWIDTH: the lowest ODR of 100/200/400/1000/2000 Hz at or above the
  requested rate, with the wider of its filters; GYRO_LPM1 = 0x00 (normal); FIFO_CONFIG_1 =
  0x80 (stream mode, X/Y/Z). Every configuration register is read back.
* the accelerometer runs at the lowest ODR at or above the gyro's (12.5..1600 Hz).

Readout (:meth:`Bmi088.read`): gyro FIFO_STATUS (frame count, overrun) then the frames
from FIFO_DATA (0x3F) in 30-byte pieces; accelerometer FIFO_LENGTH then that many bytes from
FIFO_DATA (0x26), parsed as frames (0x84 data, 0x40 skip frame = frames lost, 0x44
sensortime, 0x48 configuration change, 0x50 drop, 0x80 empty). Each stream has its own
:class:`~drivers.i2c.timestamps.FifoTimestamper` (the two dies have separate oscillators);
the gyro stream is the master: each gyro sample gets the accelerometer interpolated
linearly at its time, so the output runs at the gyro ODR. Gyro samples wait (at most
``max_accel_wait_s``) until the accelerometer covers their time.

Overflow: the gyro FIFO (100 frames) says only that it overran: the lost count is
estimated from the host time and the overrun flag cleared by re-writing FIFO_CONFIG_1
(which also clears the FIFO: the frames that arrived during the readout are lost too, and
estimated at the next readout). The accelerometer's skip frame gives the exact count.
A frame header the parser does not know means the byte stream lost sync: the FIFO is
flushed (ACC_SOFTRESET = 0xB0) and counted in ``stats.fifo_resyncs``. A readout whose FIFO
read had to be retried may hold frames newer than its count, so it is not used to fit the
clock (``observe=False``); gyro bytes lost in such a read cannot be detected (the gyro
frames carry no header) and shift that readout's times by the lost frames until the
envelope window (1 s) has moved past it.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable

import numpy as np

from drivers.i2c.bus import I2CBus
from drivers.i2c.common import G, DriverStats, ImuBatch, check_identity, pick_range, verify_register
from drivers.i2c.timestamps import FifoTimestamper
from pipeodo.core.errors import DeviceError

log = logging.getLogger(__name__)

# accelerometer
ACC_CHIP_ID = 0x00
ACC_ERR_REG = 0x02
FIFO_LENGTH_0 = 0x24
ACC_FIFO_DATA = 0x26
ACC_CONF = 0x40
ACC_RANGE = 0x41
ACC_FIFO_CONFIG_0 = 0x48
ACC_FIFO_CONFIG_1 = 0x49
ACC_PWR_CONF = 0x7C
ACC_PWR_CTRL = 0x7D
ACC_SOFTRESET = 0x7E
ACC_ODR = {c: 12.5 * 2 ** (c - 5) for c in range(5, 13)}
ACC_RANGE_G = {0: 3.0, 1: 6.0, 2: 12.0, 3: 24.0}
# gyroscope
GYRO_CHIP_ID = 0x00
GYRO_FIFO_STATUS = 0x0E
GYRO_RANGE = 0x0F
GYRO_BANDWIDTH = 0x10
GYRO_LPM1 = 0x11
GYRO_SOFTRESET = 0x14
GYRO_FIFO_CONFIG_1 = 0x3E
GYRO_FIFO_DATA = 0x3F
GYRO_RANGE_DPS = {4: 125.0, 3: 250.0, 2: 500.0, 1: 1000.0, 0: 2000.0}
GYRO_ODR_CODE = {100.0: 0x07, 200.0: 0x06, 400.0: 0x03, 1000.0: 0x02, 2000.0: 0x01}  # wider filter per ODR
GYRO_FILTER_HZ = {0x07: 32.0, 0x06: 64.0, 0x03: 47.0, 0x02: 116.0, 0x01: 230.0}


class Bmi088:
    """BMI088 over I2C (see module docstring and :mod:`drivers.i2c.common`)."""

    def __init__(
        self,
        bus: I2CBus,
        accel_address: int = 0x18,
        gyro_address: int = 0x68,
        *,
        rate_hz: float = 200.0,
        gyro_range_rad_s: float = math.radians(1000.0),
        accel_range_m_s2: float = 6 * G,
        max_accel_wait_s: float = 0.5,
        now_ns: Callable[[], int] = time.time_ns,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.bus = bus
        self.accel_address = int(accel_address)
        self.gyro_address = int(gyro_address)
        self.address = self.gyro_address
        self.requested_rate_hz = float(rate_hz)
        self.requested_gyro_range = float(gyro_range_rad_s)
        self.requested_accel_range = float(accel_range_m_s2)
        self.max_accel_wait_ns = int(max_accel_wait_s * 1e9)
        self.now_ns = now_ns
        self.sleep = sleep
        self.stats = DriverStats(extra={"accel_lost": 0, "accel_stale": 0})
        self.part = "BMI088"
        self.is_open = False

    # -- set-up ---------------------------------------------------------------------------
    def open(self) -> None:
        b, aa, ga = self.bus, self.accel_address, self.gyro_address
        check_identity(
            b.name, aa, ACC_CHIP_ID, b.read_byte(aa, ACC_CHIP_ID), {0x1E: "BMI088 accelerometer"}, "BMI088 ACC_CHIP_ID"
        )
        check_identity(
            b.name, ga, GYRO_CHIP_ID, b.read_byte(ga, GYRO_CHIP_ID), {0x0F: "BMI088 gyroscope"}, "BMI088 GYRO_CHIP_ID"
        )
        # rates
        godr = next((r for r in sorted(GYRO_ODR_CODE) if r >= self.requested_rate_hz * (1 - 1e-9)), 2000.0)
        bw = GYRO_ODR_CODE[godr]
        acode = next((c for c in sorted(ACC_ODR) if ACC_ODR[c] >= godr * (1 - 1e-9)), 0x0C)
        self.odr_hz = godr
        self.accel_odr_hz = ACC_ODR[acode]
        self.bandwidth_hz = GYRO_FILTER_HZ[bw]
        # ranges
        grc, gfs = pick_range(math.degrees(self.requested_gyro_range), GYRO_RANGE_DPS, "gyro")
        arc, afs = pick_range(self.requested_accel_range / G, ACC_RANGE_G, "accel")
        self.gyro_range_rad_s = math.radians(gfs)
        self.accel_range_m_s2 = afs * G
        self.gyro_lsb = math.radians(gfs / 32768.0)
        self.accel_lsb = afs * G / 32768.0
        # accelerometer
        b.write_byte(aa, ACC_SOFTRESET, 0xB6)
        self.sleep(0.002)
        b.write_byte(aa, ACC_PWR_CONF, 0x00)
        self.sleep(0.001)
        b.write_byte(aa, ACC_PWR_CTRL, 0x04)
        self.sleep(0.005)
        verify_register(b, aa, ACC_PWR_CONF, 0x00, "ACC_PWR_CONF")
        verify_register(b, aa, ACC_PWR_CTRL, 0x04, "ACC_PWR_CTRL")
        b.write_byte(aa, ACC_CONF, 0xA0 | acode)
        err = b.read_byte(aa, ACC_ERR_REG)
        if err & 0x1D:
            raise DeviceError(
                f"I2C bus {b.name}, device 0x{aa:02X}: BMI088 ACC_ERR_REG reads "
                f"0x{err:02X} after ACC_CONF = 0x{0xA0 | acode:02X}"
            )
        for reg, val, name in (
            (ACC_CONF, 0xA0 | acode, "ACC_CONF"),
            (ACC_RANGE, arc, "ACC_RANGE"),
            (ACC_FIFO_CONFIG_0, 0x02, "ACC_FIFO_CONFIG_0"),
            (ACC_FIFO_CONFIG_1, 0x50, "ACC_FIFO_CONFIG_1"),
        ):
            if reg != ACC_CONF:
                b.write_byte(aa, reg, val)
            verify_register(b, aa, reg, val, name)
        # gyroscope
        b.write_byte(ga, GYRO_SOFTRESET, 0xB6)
        self.sleep(0.03)
        for reg, val, name, mask in (
            (GYRO_RANGE, grc, "GYRO_RANGE", 0xFF),
            (GYRO_BANDWIDTH, bw, "GYRO_BANDWIDTH", 0x7F),
            (GYRO_LPM1, 0x00, "GYRO_LPM1", 0xFF),
            (GYRO_FIFO_CONFIG_1, 0x80, "GYRO_FIFO_CONFIG_1", 0xFF),
        ):
            b.write_byte(ga, reg, val)
            verify_register(b, ga, reg, val, name, mask)
        # FIFO contents from before the last configuration write belong to no one
        b.write_byte(aa, ACC_FIFO_CONFIG_1, 0x50)
        b.write_byte(ga, GYRO_FIFO_CONFIG_1, 0x80)
        lat = b.wire_time_s(2)
        self.timestamper = FifoTimestamper(self.odr_hz, latency_s=lat)
        self.accel_timestamper = FifoTimestamper(self.accel_odr_hz, latency_s=lat)
        self._acc_t = np.empty(0, dtype=np.int64)
        self._acc_v = np.empty((0, 3))
        self._pend_t = np.empty(0, dtype=np.int64)
        self._pend_g = np.empty((0, 3))
        self._pend_lost = 0
        self._gyro_gap_unknown = False
        self._acc_gap_unknown = False
        self.is_open = True
        log.info("BMI088 acc 0x%02X / gyro 0x%02X on %s: gyro %g Hz (filter %g Hz) +-%g dps, acc %g Hz +-%g g",
                 aa, ga, b.name, godr, self.bandwidth_hz, gfs, self.accel_odr_hz, afs)

    def close(self) -> None:
        if self.is_open:
            try:
                self.bus.write_byte(self.accel_address, ACC_PWR_CTRL, 0x00)
                self.bus.write_byte(self.accel_address, ACC_PWR_CONF, 0x03)
                self.bus.write_byte(self.gyro_address, GYRO_LPM1, 0x80)
            except DeviceError as exc:
                log.warning("BMI088: could not suspend: %s", exc)
        self.is_open = False

    # -- readout --------------------------------------------------------------------------
    def _read_gyro(self) -> tuple[np.ndarray, np.ndarray, int, bool]:
        b, ga = self.bus, self.gyro_address
        st = b.read_byte(ga, GYRO_FIFO_STATUS)
        t_read = self.now_ns()
        n = st & 0x7F
        overrun = bool(st & 0x80)
        nacks0 = b.stats.nacks
        raw = b.read_fifo(ga, GYRO_FIFO_DATA, n * 6, chunk=30) if n else b""
        retried = b.stats.nacks != nacks0
        lost = None if (overrun or self._gyro_gap_unknown) else 0
        self._gyro_gap_unknown = False
        if overrun:
            b.write_byte(ga, GYRO_FIFO_CONFIG_1, 0x80)  # clears the overrun flag and the FIFO
            self._gyro_gap_unknown = True
            log.warning("BMI088 gyro 0x%02X: FIFO overrun", ga)
        ts = self.timestamper.stats
        before = ts.lost_estimated + ts.lost_reported
        t = self.timestamper.update(t_read, n, lost, observe=not retried)
        n_lost = ts.lost_estimated + ts.lost_reported - before
        v = np.frombuffer(raw, dtype="<i2").reshape(n, 3)
        self.stats.saturated_samples += int(np.count_nonzero(np.any((v == 32767) | (v == -32768), axis=1)))
        return t, v.astype(np.float64) * self.gyro_lsb, n_lost, overrun

    def _parse_accel(self, data: bytes) -> tuple[np.ndarray, int | None, bool]:
        """Frames -> (raw (N, 3) int16, lost frames or None if unknown, sync lost)."""
        vals = []
        lost: int | None = 0
        i, n = 0, len(data)
        while i < n:
            h = data[i]
            kind = h & 0xFC
            if kind == 0x84:
                if i + 7 > n:
                    break
                vals.append(data[i + 1 : i + 7])
                i += 7
            elif kind == 0x40:  # skip frame
                if i + 2 > n:
                    break
                k = data[i + 1]
                lost = None if (k == 0xFF or lost is None) else lost + k
                i += 2
            elif kind == 0x44:  # sensortime
                i += 4
            elif kind in (0x48, 0x50):  # configuration change / drop
                i += 2
            elif h == 0x80:  # empty
                break
            else:
                return self._frames_to_raw(vals), lost, True
        return self._frames_to_raw(vals), lost, False

    @staticmethod
    def _frames_to_raw(vals: list[bytes]) -> np.ndarray:
        if not vals:
            return np.empty((0, 3), dtype=np.int16)
        return np.frombuffer(b"".join(vals), dtype="<i2").reshape(-1, 3)

    def _read_accel(self) -> tuple[np.ndarray, np.ndarray, bool]:
        b, aa = self.bus, self.accel_address
        lo, hi = b.read_block(aa, FIFO_LENGTH_0, 2)
        t_read = self.now_ns()
        length = ((hi & 0x3F) << 8) | lo
        nacks0 = b.stats.nacks
        data = b.read_fifo(aa, ACC_FIFO_DATA, length) if length else b""
        retried = b.stats.nacks != nacks0
        raw, lost, desync = self._parse_accel(data)
        overflow = lost is None or lost > 0
        if self._acc_gap_unknown:
            lost = None
            self._acc_gap_unknown = False
        if desync:
            self.stats.fifo_resyncs += 1
            b.write_byte(aa, ACC_SOFTRESET, 0xB0)  # FIFO flush
            self._acc_gap_unknown = True
            log.warning("BMI088 accelerometer 0x%02X: FIFO frame sync lost, FIFO flushed", aa)
        ts = self.accel_timestamper.stats
        before = ts.lost_estimated + ts.lost_reported
        t = self.accel_timestamper.update(t_read, raw.shape[0], lost, observe=not retried)
        self.stats.extra["accel_lost"] += ts.lost_estimated + ts.lost_reported - before
        self.stats.saturated_samples += int(np.count_nonzero(np.any((raw == 32767) | (raw == -32768), axis=1)))
        return t, raw.astype(np.float64) * self.accel_lsb, overflow

    def read(self) -> ImuBatch:
        if not self.is_open:
            raise DeviceError(f"I2C bus {self.bus.name}, device 0x{self.gyro_address:02X}: read() before open()")
        self.stats.reads += 1
        tg, g, g_lost, g_over = self._read_gyro()
        ta, a, a_over = self._read_accel()
        self.stats.overflows += int(g_over) + int(a_over)
        self.stats.lost_samples += g_lost
        self._pend_lost += g_lost
        if ta.size:
            self._acc_t = np.concatenate([self._acc_t, ta])
            self._acc_v = np.concatenate([self._acc_v, a])
        if tg.size:
            self._pend_t = np.concatenate([self._pend_t, tg])
            self._pend_g = np.concatenate([self._pend_g, g])
        if self._acc_t.size == 0 and self._pend_t.size and self._pend_t[0] < self.now_ns() - 2 * self.max_accel_wait_ns:
            self._pend_t = self._pend_t[:0]
            self._pend_g = self._pend_g[:0]
            raise DeviceError(
                f"I2C bus {self.bus.name}, device 0x{self.accel_address:02X}: BMI088 accelerometer delivered no "
                f"FIFO data for {2 * self.max_accel_wait_ns / 1e9:g} s while the gyro did (suspended or FIFO disabled?)"
            )
        if self._pend_t.size == 0 or self._acc_t.size == 0:
            return ImuBatch.empty(lost=0, overflow=bool(g_over or a_over))
        # gyro samples the accelerometer covers, plus any that waited too long
        ready = self._pend_t <= self._acc_t[-1]
        stale = self._pend_t < self.now_ns() - self.max_accel_wait_ns
        take = ready | stale
        k = int(np.argmin(take)) if not take.all() else take.size  # take a prefix (times are ordered)
        if k == 0:
            return ImuBatch.empty(lost=0, overflow=bool(g_over or a_over))
        t_out = self._pend_t[:k]
        g_out = self._pend_g[:k]
        self.stats.extra["accel_stale"] += int(np.count_nonzero(~ready[:k]))
        at = (self._acc_t - self._acc_t[0]).astype(np.float64)
        q = (t_out - self._acc_t[0]).astype(np.float64)
        a_out = np.stack([np.interp(q, at, self._acc_v[:, i]) for i in range(3)], axis=1)
        self._pend_t = self._pend_t[k:]
        self._pend_g = self._pend_g[k:]
        # keep the accelerometer samples needed for the next interpolation
        keep_from = max(0, int(np.searchsorted(self._acc_t, t_out[-1], side="right")) - 1)
        self._acc_t = self._acc_t[keep_from:]
        self._acc_v = self._acc_v[keep_from:]
        lost = self._pend_lost
        self._pend_lost = 0
        self.stats.samples += k
        return ImuBatch(t_ns=t_out, gyro_B=g_out, accel_B=a_out, lost=lost, overflow=bool(lost or g_over or a_over))
