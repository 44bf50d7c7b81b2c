"""Register-level models of the Bosch BMI088: accelerometer and gyroscope are two I2C devices.

Follows the BMI088 datasheet (BST-BMI088-DS001) register maps.

Accelerometer (address 0x18 with SDO1 low, 0x19 high):

=====  ===============  ========================================================
0x00   ACC_CHIP_ID      0x1E
0x02   ACC_ERR_REG      error_code[4:2] = 1 after an invalid ACC_CONF
0x12   ACC_X_LSB..      X/Y/Z, little-endian int16, latest sample
0x24   FIFO_LENGTH_0/1  bytes in the FIFO (14 bits)
0x26   FIFO_DATA        frames; a burst stays on 0x26
0x40   ACC_CONF         acc_bwp[7:4] (0x8 OSR4, 0x9 OSR2, 0xA normal), acc_odr[3:0]
                        (0x5 12.5 Hz ... 0xC 1600 Hz, doubling)
0x41   ACC_RANGE        0 +-3 g, 1 +-6 g, 2 +-12 g, 3 +-24 g (LSB = range / 32768)
0x48   FIFO_CONFIG_0    bit 0 mode (0 stream, 1 FIFO: stop when full), bit 1 = 1
0x49   FIFO_CONFIG_1    bit 6 acc_en, bit 4 = 1
0x7C   ACC_PWR_CONF     0x03 suspend (reset), 0x00 active
0x7D   ACC_PWR_CTRL     0x00 off (reset), 0x04 on
0x7E   ACC_SOFTRESET    0xB6 soft reset, 0xB0 FIFO flush
=====  ===============  ========================================================

Accelerometer FIFO (1024 bytes) frames: 0x84 + 6 data bytes (X, Y, Z LSB first);
0x40 + 1 byte skip frame (frames dropped since the last readout, saturating at 0xFF, put in
front of the next readout after an overflow); 0x44 + 3 bytes sensortime frame (after the
last frame when the FIFO is read empty); 0x80 when reading an empty FIFO. Writing a FIFO
configuration register clears the FIFO. The accelerometer samples only in active mode
(ACC_PWR_CTRL = 0x04 and ACC_PWR_CONF = 0x00).

Gyroscope (address 0x68 with SDO2 low, 0x69 high):

=====  ===============  ========================================================
0x00   GYRO_CHIP_ID     0x0F
0x02   RATE_X_LSB..     X/Y/Z, little-endian int16
0x0E   FIFO_STATUS      bit 7 fifo_overrun, bits 6:0 frame count
0x0F   GYRO_RANGE       0 2000, 1 1000, 2 500, 3 250, 4 125 dps (16.384 LSB/dps at 2000)
0x10   GYRO_BANDWIDTH   0 2000/532, 1 2000/230, 2 1000/116, 3 400/47, 4 200/23,
                        5 100/12, 6 200/64, 7 100/32 (ODR Hz / filter Hz); bit 7 reads 1
0x11   GYRO_LPM1        0x00 normal, 0x80 suspend, 0x20 deep suspend
0x14   GYRO_SOFTRESET   0xB6
0x3E   FIFO_CONFIG_1    mode[7:6]: 0b01 FIFO (stop when full), 0b10 stream; writing clears
                        the FIFO and the overrun flag
0x3F   FIFO_DATA        6-byte frames (X, Y, Z LSB first); a burst stays on 0x3F
=====  ===============  ========================================================

The gyroscope FIFO holds 100 frames; in stream mode the oldest frame is overwritten and
fifo_overrun set (no count of the lost frames is given).
"""

from __future__ import annotations

import math

import numpy as np

from drivers.devicemodels.base import SampledDevice, SimClock, Stimulus, quantise

G = 9.80665

# accelerometer registers
ACC_CHIP_ID = 0x00
ACC_ERR_REG = 0x02
ACC_STATUS = 0x03
ACC_X_LSB = 0x12
SENSORTIME_0 = 0x18
FIFO_LENGTH_0 = 0x24
FIFO_LENGTH_1 = 0x25
ACC_FIFO_DATA = 0x26
ACC_CONF = 0x40
ACC_RANGE = 0x41
ACC_FIFO_DOWNS = 0x45
ACC_FIFO_CONFIG_0 = 0x48
ACC_FIFO_CONFIG_1 = 0x49
ACC_PWR_CONF = 0x7C
ACC_PWR_CTRL = 0x7D
ACC_SOFTRESET = 0x7E
ACC_ODR_HZ = {c: 12.5 * 2 ** (c - 5) for c in range(5, 13)}
ACC_RANGE_G = {0: 3.0, 1: 6.0, 2: 12.0, 3: 24.0}

# gyroscope registers
GYRO_CHIP_ID = 0x00
RATE_X_LSB = 0x02
GYRO_FIFO_STATUS = 0x0E
GYRO_RANGE = 0x0F
GYRO_BANDWIDTH = 0x10
GYRO_LPM1 = 0x11
GYRO_SOFTRESET = 0x14
GYRO_FIFO_CONFIG_0 = 0x3D
GYRO_FIFO_CONFIG_1 = 0x3E
GYRO_FIFO_DATA = 0x3F
GYRO_RANGE_DPS = {0: 2000.0, 1: 1000.0, 2: 500.0, 3: 250.0, 4: 125.0}
GYRO_BW = {
    0: (2000.0, 532.0),
    1: (2000.0, 230.0),
    2: (1000.0, 116.0),
    3: (400.0, 47.0),
    4: (200.0, 23.0),
    5: (100.0, 12.0),
    6: (200.0, 64.0),
    7: (100.0, 32.0),
}

ACC_FRAME_HEADER = 0x84
SKIP_FRAME_HEADER = 0x40
SENSORTIME_HEADER = 0x44
EMPTY_HEADER = 0x80


class Bmi088AccelModel(SampledDevice):
    def __init__(self, stimulus: Stimulus, clock: SimClock, *, address: int = 0x18, clock_ppm: float = 0.0,
                 chip_id: int = 0x1E, record: bool = True) -> None:
        super().__init__(address, clock, stimulus, clock_ppm=clock_ppm, fifo_bytes=1024,
                         fifo_policy="overwrite_frames", record=record)
        self.chip_id = chip_id
        self._skipped = 0
        self._reset()

    def _reset(self) -> None:
        self.regs[:] = bytes(256)
        self.regs[ACC_CHIP_ID] = self.chip_id
        self.regs[ACC_CONF] = 0xA8
        self.regs[ACC_RANGE] = 0x01
        self.regs[ACC_FIFO_DOWNS] = 0x80
        self.regs[ACC_FIFO_CONFIG_0] = 0x02
        self.regs[ACC_FIFO_CONFIG_1] = 0x10
        self.regs[ACC_PWR_CONF] = 0x03
        self.regs[ACC_PWR_CTRL] = 0x00
        self.fifo.clear()
        self._skipped = 0
        self.sampler.stop()
        self._sensortime = 0

    @property
    def active(self) -> bool:
        return self.regs[ACC_PWR_CTRL] == 0x04 and self.regs[ACC_PWR_CONF] == 0x00

    @property
    def odr_hz(self) -> float:
        return ACC_ODR_HZ.get(self.regs[ACC_CONF] & 0x0F, 0.0)

    @property
    def lsb_m_s2(self) -> float:
        return ACC_RANGE_G[self.regs[ACC_RANGE] & 3] * G / 32768.0

    def _restart(self) -> None:
        if self.active and self.odr_hz > 0:
            self.sampler.start(self.clock.now_ns(), self.odr_hz)
        else:
            self.sampler.stop()

    def catch_up(self, t_ns: int) -> None:
        t, _, accel = self.due_samples(t_ns)
        if t.size == 0:
            return
        raw = quantise(accel, self.lsb_m_s2)
        self.regs[ACC_X_LSB : ACC_X_LSB + 6] = raw[-1].astype("<i2").tobytes()
        self.regs[ACC_STATUS] = 0x80
        self._sensortime = (self._sensortime + t.size) & 0xFFFFFF
        if self.regs[ACC_FIFO_CONFIG_1] & 0x40:
            if self.truth is not None:
                self.truth.add(t, np.zeros_like(accel), accel)
            frames = np.concatenate(
                [
                    np.full((t.size, 1), ACC_FRAME_HEADER, dtype=np.uint8),
                    raw.astype("<i2").view(np.uint8).reshape(t.size, 6),
                ],
                axis=1,
            ).tobytes()
            self.fifo.policy = "stop" if self.regs[ACC_FIFO_CONFIG_0] & 0x01 else "overwrite_frames"
            lost0 = self.fifo.frames_lost
            self.fifo.push(frames, 7)
            self._skipped += self.fifo.frames_lost - lost0

    def _fifo_bytes(self) -> int:
        return len(self.fifo) + (2 if self._skipped else 0)

    def next_reg(self, reg: int) -> int:
        return reg if reg == ACC_FIFO_DATA else (reg + 1) & 0xFF

    def read(self, reg: int, n: int) -> list[int]:
        if reg != ACC_FIFO_DATA:
            return super().read(reg, n)
        out = bytearray()
        if self._skipped:
            out += bytes([SKIP_FRAME_HEADER, min(self._skipped, 0xFF)])
            self._skipped = 0
            self.fifo.frames_lost = 0
        out += self.fifo.pop(n - len(out))
        if len(out) < n:  # read past the end: a sensortime frame, then empty-frame markers
            st = self._sensortime.to_bytes(3, "little")
            out += bytes([SENSORTIME_HEADER]) + st
            while len(out) < n:
                out += bytes([EMPTY_HEADER, 0x00])
        return list(out[:n])

    def read_reg(self, reg: int) -> int:
        if reg == FIFO_LENGTH_0:
            self._len_latch = self._fifo_bytes()
            return self._len_latch & 0xFF
        if reg == FIFO_LENGTH_1:
            return (getattr(self, "_len_latch", self._fifo_bytes()) >> 8) & 0x3F
        return self.regs[reg]

    def write_reg(self, reg: int, value: int) -> None:
        value &= 0xFF
        if (
            reg in (ACC_CHIP_ID, ACC_STATUS, FIFO_LENGTH_0, FIFO_LENGTH_1, ACC_FIFO_DATA)
            or ACC_X_LSB <= reg < ACC_X_LSB + 6
        ):
            return
        if reg == ACC_SOFTRESET:
            if value == 0xB6:
                self._reset()
            elif value == 0xB0:
                self.fifo.clear()
                self._skipped = 0
            return
        if reg == ACC_CONF:
            if (value & 0x0F) not in ACC_ODR_HZ or (value >> 4) not in (0x8, 0x9, 0xA):
                self.regs[ACC_ERR_REG] = 1 << 2
                return
            self.regs[ACC_ERR_REG] = 0
        self.regs[reg] = value
        if reg in (ACC_FIFO_CONFIG_0, ACC_FIFO_CONFIG_1):
            self.fifo.clear()
            self._skipped = 0
        if reg in (ACC_CONF, ACC_PWR_CONF, ACC_PWR_CTRL):
            self._restart()


class Bmi088GyroModel(SampledDevice):
    def __init__(self, stimulus: Stimulus, clock: SimClock, *, address: int = 0x68, clock_ppm: float = 0.0,
                 chip_id: int = 0x0F, record: bool = True) -> None:
        super().__init__(address, clock, stimulus, clock_ppm=clock_ppm, fifo_bytes=600,
                         fifo_policy="overwrite_frames", record=record)
        self.chip_id = chip_id
        self._reset()

    def _reset(self) -> None:
        self.regs[:] = bytes(256)
        self.regs[GYRO_CHIP_ID] = self.chip_id
        self.regs[GYRO_BANDWIDTH] = 0x80
        self.regs[GYRO_LPM1] = 0x00
        self.regs[GYRO_FIFO_CONFIG_1] = 0x00
        self.fifo.clear()
        self.overrun = False
        self.sampler.start(self.clock.now_ns(), self.odr_hz)  # normal mode after reset

    @property
    def odr_hz(self) -> float:
        return GYRO_BW[self.regs[GYRO_BANDWIDTH] & 0x07][0]

    @property
    def lsb_rad_s(self) -> float:
        return math.radians(GYRO_RANGE_DPS.get(self.regs[GYRO_RANGE] & 0x07, 2000.0) / 32768.0)

    def catch_up(self, t_ns: int) -> None:
        t, gyro, _ = self.due_samples(t_ns)
        if t.size == 0:
            return
        raw = quantise(gyro, self.lsb_rad_s)
        self.regs[RATE_X_LSB : RATE_X_LSB + 6] = raw[-1].astype("<i2").tobytes()
        mode = self.regs[GYRO_FIFO_CONFIG_1] >> 6
        if mode in (1, 2):
            if self.truth is not None:
                self.truth.add(t, gyro, np.zeros_like(gyro))
            self.fifo.policy = "stop" if mode == 1 else "overwrite_frames"
            self.fifo.push(raw.astype("<i2").tobytes(), 6)
            if self.fifo.overflowed:
                self.overrun = True

    def next_reg(self, reg: int) -> int:
        return reg if reg == GYRO_FIFO_DATA else (reg + 1) & 0xFF

    def read(self, reg: int, n: int) -> list[int]:
        if reg != GYRO_FIFO_DATA:
            return super().read(reg, n)
        out = self.fifo.pop(n)
        pad = n - len(out)
        return list(out) + [0x00, 0x80] * (pad // 2) + [0x00] * (pad % 2)  # empty FIFO reads 0x8000

    def read_reg(self, reg: int) -> int:
        if reg == GYRO_FIFO_STATUS:
            return (0x80 if self.overrun else 0) | min(len(self.fifo) // 6, 0x7F)
        if reg == GYRO_BANDWIDTH:
            return self.regs[reg] | 0x80
        return self.regs[reg]

    def write_reg(self, reg: int, value: int) -> None:
        value &= 0xFF
        if reg in (GYRO_CHIP_ID, GYRO_FIFO_STATUS, GYRO_FIFO_DATA) or RATE_X_LSB <= reg < RATE_X_LSB + 6:
            return
        if reg == GYRO_SOFTRESET:
            if value == 0xB6:
                self._reset()
            return
        self.regs[reg] = value
        if reg == GYRO_FIFO_CONFIG_1:
            self.fifo.clear()
            self.overrun = False
        if reg in (GYRO_BANDWIDTH, GYRO_LPM1):
            if self.regs[GYRO_LPM1] == 0x00:
                self.sampler.start(self.clock.now_ns(), self.odr_hz)
            else:
                self.sampler.stop()
