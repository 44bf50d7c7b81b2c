"""ST LSM6DSOX driver: accelerometer + gyroscope through the tagged FIFO.

Configuration written by :meth:`Lsm6dsox.open` (datasheet DS12814, AN5272):

1. WHO_AM_I (0x0F) must read 0x6C (the LSM6DSO answers the same: both work).
2. CTRL3_C = 0x01 (SW_RESET), wait until the bit clears; CTRL3_C = 0x44 (BDU, IF_INC).
3. CTRL1_XL = ODR_XL << 4 | FS_XL << 2, CTRL2_G = ODR_G << 4 | FS_G << 2 (| FS_125): the
   lowest ODR of 12.5..6664 Hz at or above the requested rate, the smallest full scales
   covering the requested ranges.
4. FIFO_CTRL3 = BDR_GY << 4 | BDR_XL (both batched at the ODR), FIFO_CTRL4 = 0 (bypass:
   clears the FIFO) then 6 (continuous). Every register is read back.

Readout (:meth:`Lsm6dsox.read`): FIFO_STATUS1/2 in one burst (DIFF_FIFO words, overrun
flags), host time right after; then ``7 * DIFF_FIFO`` bytes from FIFO_DATA_OUT_TAG in
28-byte pieces (4 words; the address rolls back from 0x7E to 0x78). Words are grouped
into time slots by TAG_CNT (consecutive words with the same counter); a slot with one gyro
and one accel word is a sample. The newest slot, if incomplete, waits for the next
readout; an incomplete slot inside the readout is a word the FIFO overwrote: dropped and
counted. On overrun (FIFO_OVR_IA / FIFO_OVR_LATCHED) the lost count is estimated from the
host time by the timestamper and snapped to the count that TAG_CNT (slots modulo 4) allows,
which makes it exact while the host-time estimate is within two samples. A FIFO read that
had to be retried may have lost bytes after its data phase: its tags are then checked
(known sensor, TAG_CNT stepping by 0 or +1) and a shifted readout is dropped and the FIFO
cleared.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable

import numpy as np

from drivers.i2c.bus import I2CBus
from drivers.i2c.common import G, DriverStats, ImuBatch, check_identity, pick_range, pick_rate, verify_register
from drivers.i2c.timestamps import FifoTimestamper
from pipeodo.core.errors import DeviceError

log = logging.getLogger(__name__)

FIFO_CTRL3, FIFO_CTRL4 = 0x09, 0x0A
WHO_AM_I = 0x0F
CTRL1_XL, CTRL2_G, CTRL3_C = 0x10, 0x11, 0x12
FIFO_STATUS1 = 0x3A
FIFO_DATA_OUT_TAG = 0x78
ODR_HZ = {1: 12.5, 2: 26.0, 3: 52.0, 4: 104.0, 5: 208.0, 6: 416.0, 7: 833.0, 8: 1666.0, 9: 3332.0, 10: 6664.0}
XL_FS_G = {0: 2.0, 2: 4.0, 3: 8.0, 1: 16.0}
XL_MG_PER_LSB = {0: 0.061, 2: 0.122, 3: 0.244, 1: 0.488}
G_FS_DPS = {-1: 125.0, 0: 250.0, 1: 500.0, 2: 1000.0, 3: 2000.0}  # -1: FS_125
G_MDPS_PER_LSB = {-1: 4.375, 0: 8.75, 1: 17.5, 2: 35.0, 3: 70.0}
TAG_GYRO, TAG_ACCEL = 0x01, 0x02
WORD = 7


class Lsm6dsox:
    """LSM6DSOX over I2C (see module docstring and :mod:`drivers.i2c.common`)."""

    def __init__(
        self,
        bus: I2CBus,
        address: int = 0x6A,
        *,
        rate_hz: float = 208.0,
        gyro_range_rad_s: float = math.radians(1000.0),
        accel_range_m_s2: float = 8 * G,
        now_ns: Callable[[], int] = time.time_ns,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.bus = bus
        self.address = int(address)
        self.requested_rate_hz = float(rate_hz)
        self.requested_gyro_range = float(gyro_range_rad_s)
        self.requested_accel_range = float(accel_range_m_s2)
        self.now_ns = now_ns
        self.sleep = sleep
        self.stats = DriverStats(extra={"dropped_words": 0})
        self.part = "LSM6DSOX"
        self.is_open = False

    def open(self) -> None:
        b, a = self.bus, self.address
        check_identity(b.name, a, WHO_AM_I, b.read_byte(a, WHO_AM_I), {0x6C: "LSM6DSOX"}, "LSM6DSOX WHO_AM_I")
        b.write_byte(a, CTRL3_C, 0x01)
        for _ in range(10):
            self.sleep(0.001)
            if not b.read_byte(a, CTRL3_C) & 0x01:
                break
        else:
            raise DeviceError(f"I2C bus {b.name}, device 0x{a:02X}: LSM6DSOX SW_RESET (CTRL3_C bit 0) did not clear")
        odr_code, odr = pick_rate(self.requested_rate_hz, ODR_HZ)
        self.odr_hz = odr
        xl_code, xl_fs = pick_range(self.requested_accel_range / G, XL_FS_G, "accel")
        g_code, g_fs = pick_range(math.degrees(self.requested_gyro_range), G_FS_DPS, "gyro")
        self.accel_range_m_s2 = xl_fs * G
        self.gyro_range_rad_s = math.radians(g_fs)
        self.accel_lsb = XL_MG_PER_LSB[xl_code] * 1e-3 * G
        self.gyro_lsb = math.radians(G_MDPS_PER_LSB[g_code] * 1e-3)
        ctrl2 = (odr_code << 4) | (0x02 if g_code == -1 else (g_code << 2))
        for reg, val, name in (
            (CTRL3_C, 0x44, "CTRL3_C"),
            (CTRL1_XL, (odr_code << 4) | (xl_code << 2), "CTRL1_XL"),
            (CTRL2_G, ctrl2, "CTRL2_G"),
            (FIFO_CTRL3, (odr_code << 4) | odr_code, "FIFO_CTRL3"),
            (FIFO_CTRL4, 0x00, "FIFO_CTRL4"),
            (FIFO_CTRL4, 0x06, "FIFO_CTRL4"),
        ):
            b.write_byte(a, reg, val)
            verify_register(b, a, reg, val, name)
        self.timestamper = FifoTimestamper(self.odr_hz, latency_s=b.wire_time_s(2))
        self._pending = b""
        self._gap_unknown = False
        self._last_cnt: int | None = None
        self.is_open = True
        log.info("LSM6DSOX at 0x%02X on %s: %g Hz, +-%g dps, +-%g g", a, b.name, odr, g_fs, xl_fs)

    def close(self) -> None:
        if self.is_open:
            try:
                self.bus.write_byte(self.address, CTRL1_XL, 0x00)
                self.bus.write_byte(self.address, CTRL2_G, 0x00)
            except DeviceError as exc:
                log.warning("LSM6DSOX: could not power down: %s", exc)
        self.is_open = False

    @staticmethod
    def _words_plausible(words: bytes) -> bool:
        """Tags of a readout look like a FIFO stream: known sensors, TAG_CNT stepping by 0 or +1."""
        w = np.frombuffer(words, dtype=np.uint8).reshape(-1, WORD)
        sensor = w[:, 0] >> 3
        cnt = ((w[:, 0] >> 1) & 3).astype(np.int64)
        if np.any((sensor < 0x01) | (sensor > 0x19)):
            return False
        step = (cnt[1:] - cnt[:-1]) % 4
        return bool(np.all(step <= 1))

    def _pair(self, words: bytes) -> tuple[np.ndarray, np.ndarray, int, bytes]:
        """Tagged words -> (gyro raw (N,3), accel raw (N,3), dropped incomplete slots, pending tail).

        ``self._slot_cnt`` is set to the TAG_CNT of each complete slot.
        """
        w = np.frombuffer(words, dtype=np.uint8).reshape(-1, WORD)
        self._slot_cnt = np.empty(0, dtype=np.int64)
        if w.shape[0] == 0:
            return np.empty((0, 3)), np.empty((0, 3)), 0, b""
        sensor = w[:, 0] >> 3
        cnt = (w[:, 0] >> 1) & 3
        gid = np.concatenate([[0], np.cumsum(cnt[1:] != cnt[:-1])])
        ng = int(gid[-1]) + 1
        vals = w[:, 1:].copy().view("<i2").reshape(-1, 3)
        gi = np.full(ng, -1)
        ai = np.full(ng, -1)
        ig = np.nonzero(sensor == TAG_GYRO)[0]
        ia = np.nonzero(sensor == TAG_ACCEL)[0]
        gi[gid[ig]] = ig
        ai[gid[ia]] = ia
        complete = (gi >= 0) & (ai >= 0)
        pending = b""
        if not complete[-1]:
            pending = w[gid == ng - 1].tobytes()
            complete = complete[:-1]
            gi, ai = gi[:-1], ai[:-1]
        dropped = int(np.count_nonzero(~complete))
        self._slot_cnt = cnt[gi[complete]].astype(np.int64)
        return vals[gi[complete]], vals[ai[complete]], dropped, pending

    def read(self) -> ImuBatch:
        if not self.is_open:
            raise DeviceError(f"I2C bus {self.bus.name}, device 0x{self.address:02X}: read() before open()")
        b, a = self.bus, self.address
        s1, s2 = b.read_block(a, FIFO_STATUS1, 2)
        t_read = self.now_ns()
        self.stats.reads += 1
        n_words = ((s2 & 0x03) << 8) | s1
        overrun = bool(s2 & 0x48)
        nacks0 = b.stats.nacks
        data = b.read_fifo(a, FIFO_DATA_OUT_TAG, n_words * WORD, chunk=4 * WORD) if n_words else b""
        if data and b.stats.nacks != nacks0 and not self._words_plausible(self._pending + data):
            # a retried read lost bytes after its data phase: the words are shifted
            self.stats.fifo_resyncs += 1
            b.write_byte(a, FIFO_CTRL4, 0x00)  # bypass: clears the FIFO
            b.write_byte(a, FIFO_CTRL4, 0x06)
            self._pending = b""
            self._gap_unknown = True
            self._last_cnt = None
            log.warning("LSM6DSOX at 0x%02X: FIFO words lost in a failed read, FIFO cleared", a)
            return ImuBatch.empty()
        g_raw, a_raw, dropped, pending = self._pair(self._pending + data)
        self._pending = pending
        self.stats.extra["dropped_words"] += dropped
        n = g_raw.shape[0]
        retried = b.stats.nacks != nacks0  # a retried data read may have lost whole words
        lost = None if (overrun or dropped or retried or self._gap_unknown) else 0
        modulo = None
        if n and self._last_cnt is not None:
            # TAG_CNT counts slots modulo 4: the loss is known modulo 4, and a step other
            # than +1 from the previous readout is a loss even without an overrun flag
            step = (int(self._slot_cnt[0]) - self._last_cnt - 1) % 4
            if step:
                lost = None
            if lost is None:
                modulo = (step, 4)
        if n:
            self._last_cnt = int(self._slot_cnt[-1])
        self._gap_unknown = lost is None and n == 0
        if overrun:
            self.stats.overflows += 1
            log.warning("LSM6DSOX at 0x%02X: FIFO overrun", a)
        ts = self.timestamper.stats
        before = ts.lost_estimated + ts.lost_reported
        t_ns = self.timestamper.update(t_read, n, lost, lost_modulo=modulo, observe=not retried)
        n_lost = ts.lost_estimated + ts.lost_reported - before
        self.stats.lost_samples += n_lost
        if n == 0:
            return ImuBatch.empty(lost=n_lost, overflow=overrun)
        sat = np.any((g_raw == 32767) | (g_raw == -32768), axis=1) | np.any(
            (a_raw == 32767) | (a_raw == -32768), axis=1
        )
        self.stats.saturated_samples += int(np.count_nonzero(sat))
        self.stats.samples += n
        return ImuBatch(
            t_ns=t_ns,
            gyro_B=g_raw.astype(np.float64) * self.gyro_lsb,
            accel_B=a_raw.astype(np.float64) * self.accel_lsb,
            lost=n_lost,
            overflow=overrun or n_lost > 0,
        )
