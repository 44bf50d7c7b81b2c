"""InvenSense MPU-6050 / MPU-9250 / MPU-9255 driver: FIFO burst reads of accel + gyro.

Configuration written by :meth:`Mpu6050.open` (register map RM-MPU-6000A / RM-MPU-9250A):

1. WHO_AM_I (0x75) must read 0x68 (MPU-6050), 0x71 (MPU-9250) or 0x73 (MPU-9255).
2. PWR_MGMT_1 = 0x80 (device reset), wait 100 ms; PWR_MGMT_1 = 0x01 (awake, PLL on gyro X).
3. CONFIG = DLPF_CFG (default: the widest DLPF below the Nyquist rate; DLPF on gives a
   1 kHz gyro output rate) with FIFO_MODE = 0 (stream; overflow is detected and handled);
   SMPLRT_DIV = 1000 / rate - 1 (rate 1000/(1+div) Hz, 4..1000 Hz).
4. GYRO_CONFIG FS_SEL / ACCEL_CONFIG AFS_SEL: the smallest full scale covering the
   requested range; on the MPU-9250/9255 ACCEL_CONFIG2 = the same DLPF code (its accel
   DLPF table has about the same bandwidths); each register is read back.
5. FIFO_EN = 0x78 (accel + gyro XYZ: 12-byte frames), USER_CTRL = FIFO_EN | FIFO_RESET.

Readout (:meth:`Mpu6050.read`): INT_STATUS (overflow bit, clears on read), FIFO_COUNTH/L
in one burst, host time taken right after the count; then ``count // 12`` frames from
FIFO_R_W in 32-byte pieces. After an overflow the FIFO ring has overwritten its oldest
*bytes* and the frame boundary is lost: the driver then resets the FIFO, drops its
contents and lets the timestamper estimate the gap at the next readout from the host time.
A FIFO read that had to be retried may have lost bytes after its data phase (the FIFO
popped, the host got an error): the driver then re-reads FIFO_COUNT, and if the count is
no longer on a frame boundary the readout is dropped and the FIFO reset the same way.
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

SMPLRT_DIV = 0x19
CONFIG = 0x1A
GYRO_CONFIG = 0x1B
ACCEL_CONFIG = 0x1C
ACCEL_CONFIG2 = 0x1D  # MPU-9250/9255 only: A_DLPFCFG[2:0], ACCEL_FCHOICE_B bit 3
FIFO_EN = 0x23
INT_STATUS = 0x3A
USER_CTRL = 0x6A
PWR_MGMT_1 = 0x6B
FIFO_COUNTH = 0x72
FIFO_R_W = 0x74
WHO_AM_I = 0x75

IDENTITIES = {0x68: "MPU-6050", 0x71: "MPU-9250", 0x73: "MPU-9255"}
FIFO_SIZE = {0x68: 1024, 0x71: 512, 0x73: 512}
GYRO_FS = {0: 250.0, 1: 500.0, 2: 1000.0, 3: 2000.0}  # dps
GYRO_LSB_PER_DPS = {0: 131.0, 1: 65.5, 2: 32.8, 3: 16.4}
ACCEL_FS = {0: 2.0, 1: 4.0, 2: 8.0, 3: 16.0}  # g
ACCEL_LSB_PER_G = {0: 16384.0, 1: 8192.0, 2: 4096.0, 3: 2048.0}
# DLPF_CFG -> gyro bandwidth, Hz (MPU-6050 table; the 9250's is close)
DLPF_BW = {1: 188.0, 2: 98.0, 3: 42.0, 4: 20.0, 5: 10.0, 6: 5.0}
FRAME = 12
INT_FIFO_OFLOW = 0x10


class Mpu6050:
    """MPU-6050 family over I2C (see module docstring and :mod:`drivers.i2c.common`)."""

    def __init__(
        self,
        bus: I2CBus,
        address: int = 0x68,
        *,
        rate_hz: float = 200.0,
        gyro_range_rad_s: float = math.radians(1000.0),
        accel_range_m_s2: float = 8 * G,
        dlpf_cfg: int | None = None,
        now_ns: Callable[[], int] = time.time_ns,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if not 4.0 <= rate_hz <= 1000.0:
            raise DeviceError(
                f"I2C bus {bus.name}, device 0x{address:02X}: MPU-6050 rate {rate_hz} Hz outside 4..1000 Hz"
            )
        self.bus = bus
        self.address = int(address)
        self.requested_rate_hz = float(rate_hz)
        self.requested_gyro_range = float(gyro_range_rad_s)
        self.requested_accel_range = float(accel_range_m_s2)
        self.dlpf_cfg = dlpf_cfg
        self.now_ns = now_ns
        self.sleep = sleep
        self.stats = DriverStats()
        self.part = ""
        self.is_open = False
        self._gap_unknown = False

    # -- set-up ---------------------------------------------------------------------------
    def open(self) -> None:
        b, a = self.bus, self.address
        who = b.read_byte(a, WHO_AM_I)
        self.part = check_identity(b.name, a, WHO_AM_I, who, IDENTITIES, "MPU-6050/9250 WHO_AM_I")
        self.fifo_size = FIFO_SIZE[who]
        b.write_byte(a, PWR_MGMT_1, 0x80)
        self.sleep(0.1)
        b.write_byte(a, PWR_MGMT_1, 0x01)
        self.sleep(0.01)
        div = int(round(1000.0 / self.requested_rate_hz)) - 1
        div = min(max(div, 0), 255)
        self.odr_hz = 1000.0 / (1 + div)
        dlpf = self.dlpf_cfg
        if dlpf is None:  # widest bandwidth below Nyquist
            dlpf = next((c for c in sorted(DLPF_BW) if DLPF_BW[c] < self.odr_hz / 2), 6)
        if not 1 <= dlpf <= 6:
            raise DeviceError(f"I2C bus {b.name}, device 0x{a:02X}: DLPF_CFG {dlpf} must be 1..6 (1 kHz gyro output)")
        self.bandwidth_hz = DLPF_BW[dlpf]
        gcode, gfs = pick_range(math.degrees(self.requested_gyro_range), GYRO_FS, "gyro")
        acode, afs = pick_range(self.requested_accel_range / G, ACCEL_FS, "accel")
        self.gyro_range_rad_s = math.radians(gfs)
        self.accel_range_m_s2 = afs * G
        self.gyro_lsb = math.radians(1.0 / GYRO_LSB_PER_DPS[gcode])
        self.accel_lsb = G / ACCEL_LSB_PER_G[acode]
        for reg, val, name in (
            (CONFIG, dlpf, "CONFIG"),
            (SMPLRT_DIV, div, "SMPLRT_DIV"),
            (GYRO_CONFIG, gcode << 3, "GYRO_CONFIG"),
            (ACCEL_CONFIG, acode << 3, "ACCEL_CONFIG"),
            (FIFO_EN, 0x78, "FIFO_EN"),
        ) + (((ACCEL_CONFIG2, dlpf, "ACCEL_CONFIG2"),) if who != 0x68 else ()):
            b.write_byte(a, reg, val)
            verify_register(b, a, reg, val, name)
        # bus time of the count read: the latency between the newest sample and our stamp
        latency = b.wire_time_s(2)
        self.timestamper = FifoTimestamper(self.odr_hz, latency_s=latency)
        self._reset_fifo()
        b.read_byte(a, INT_STATUS)  # clear stale flags
        self._gap_unknown = False
        self.is_open = True
        log.info(
            "%s at 0x%02X on %s: %.1f Hz, DLPF %g Hz, +-%g dps, +-%g g",
            self.part, a, b.name, self.odr_hz, self.bandwidth_hz, gfs, afs,
        )

    def _reset_fifo(self) -> None:
        self.bus.write_byte(self.address, USER_CTRL, 0x04)  # FIFO_RESET with the FIFO disabled
        self.bus.write_byte(self.address, USER_CTRL, 0x40)  # FIFO_EN

    def _bytes_lost(self, leftover: int, read_s: float) -> bool:
        """After a retried FIFO read: is the FIFO count off its frame boundary, or did the read
        run the FIFO empty although frames kept coming (an empty FIFO repeats its last byte, so
        the tail of what was read is filler)? Either way bytes were lost."""
        hi, lo = self.bus.read_block(self.address, FIFO_COUNTH, 2)
        count = ((hi & 0x1F) << 8) | lo
        expected_new = read_s * self.odr_hz
        return (count - leftover) % FRAME != 0 or (count <= leftover and expected_new >= 2.0)

    def close(self) -> None:
        if self.is_open:
            try:
                self.bus.write_byte(self.address, PWR_MGMT_1, 0x40)  # sleep
            except DeviceError as exc:
                log.warning("%s: could not put the device to sleep: %s", self.part, exc)
        self.is_open = False

    # -- readout ----------------------------------------------------------------------------
    def read(self) -> ImuBatch:
        if not self.is_open:
            raise DeviceError(f"I2C bus {self.bus.name}, device 0x{self.address:02X}: read() before open()")
        b, a = self.bus, self.address
        status = b.read_byte(a, INT_STATUS)
        hi, lo = b.read_block(a, FIFO_COUNTH, 2)
        t_read = self.now_ns()
        count = ((hi & 0x1F) << 8) | lo
        self.stats.reads += 1
        if status & INT_FIFO_OFLOW or count >= self.fifo_size:
            # the ring overwrote bytes: frame alignment is gone, so drop everything
            self.stats.overflows += 1
            self.stats.fifo_resyncs += 1
            self._reset_fifo()
            self._gap_unknown = True
            log.warning("%s at 0x%02X: FIFO overflow (%d bytes), FIFO reset", self.part, a, count)
            return ImuBatch.empty(overflow=True)
        n = count // FRAME
        lost = None if self._gap_unknown else 0
        nacks0 = b.stats.nacks
        raw = b.read_fifo(a, FIFO_R_W, n * FRAME) if n else b""
        read_s = (self.now_ns() - t_read) * 1e-9
        if n and b.stats.nacks != nacks0 and self._bytes_lost(count - n * FRAME, read_s):
            # a retried FIFO read lost bytes on the way: the frames are shifted
            self.stats.fifo_resyncs += 1
            self._reset_fifo()
            self._gap_unknown = True
            log.warning("%s at 0x%02X: FIFO bytes lost in a failed read, FIFO reset", self.part, a)
            return ImuBatch.empty()
        ts = self.timestamper.stats
        before = ts.lost_estimated + ts.lost_reported
        # a retried read may have fetched frames newer than the count: do not fit the clock on it
        t_ns = self.timestamper.update(t_read, n, lost, observe=b.stats.nacks == nacks0)
        lost = ts.lost_estimated + ts.lost_reported - before
        self.stats.lost_samples += lost
        self._gap_unknown = False
        if n == 0:
            return ImuBatch.empty(lost=lost, overflow=lost > 0)
        v = np.frombuffer(raw, dtype=">i2").reshape(n, 6)
        self.stats.saturated_samples += int(np.count_nonzero(np.any((v == 32767) | (v == -32768), axis=1)))
        accel = v[:, :3].astype(np.float64) * self.accel_lsb
        gyro = v[:, 3:].astype(np.float64) * self.gyro_lsb
        self.stats.samples += n
        return ImuBatch(t_ns=t_ns, gyro_B=gyro, accel_B=accel, lost=lost, overflow=lost > 0)
