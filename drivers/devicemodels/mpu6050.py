"""Register-level model of the InvenSense MPU-6050 / MPU-9250 / MPU-9255 (accel + gyro part).

Follows the register map (RM-MPU-6000A-00 rev 4.2, RM-MPU-9250A-00 rev 1.4):

=====  ==============  =========================================================
0x19   SMPLRT_DIV      sample rate = gyro output rate / (1 + SMPLRT_DIV)
0x1A   CONFIG          DLPF_CFG[2:0] (0 or 7: gyro output 8 kHz, else 1 kHz);
                       FIFO_MODE bit 6 (MPU-9250 only: 1 = stop writing when full)
0x1B   GYRO_CONFIG     FS_SEL[4:3]: 250/500/1000/2000 dps = 131/65.5/32.8/16.4 LSB/(deg/s)
0x1C   ACCEL_CONFIG    AFS_SEL[4:3]: 2/4/8/16 g = 16384/8192/4096/2048 LSB/g
0x23   FIFO_EN         TEMP 0x80, XG 0x40, YG 0x20, ZG 0x10, ACCEL 0x08
0x3A   INT_STATUS      FIFO_OFLOW_INT bit 4, DATA_RDY_INT bit 0; cleared on read
0x3B.. ACCEL/TEMP/GYRO OUT, big-endian, latest sample
0x6A   USER_CTRL       FIFO_EN bit 6, FIFO_RESET bit 2 (self-clearing)
0x6B   PWR_MGMT_1      DEVICE_RESET bit 7, SLEEP bit 6 (reset value 0x40)
0x72   FIFO_COUNTH/L   byte count, big-endian (COUNTH latches the count for COUNTL)
0x74   FIFO_R_W        FIFO data; a burst read stays on 0x74; empty FIFO repeats the last byte
0x75   WHO_AM_I        0x68 (MPU-6050), 0x71 (MPU-9250), 0x73 (MPU-9255)
=====  ==============  =========================================================

FIFO frames hold the enabled sensors in register order (accel XYZ, temperature, gyro XYZ),
big-endian. Overflow: the MPU-6050 FIFO (1024 bytes) is a ring that overwrites its oldest
*bytes*, so after an overflow the next read no longer starts on a frame boundary; the
MPU-9250 (512 bytes) does the same with FIFO_MODE = 0 and stops writing with FIFO_MODE = 1.
Either way INT_STATUS.FIFO_OFLOW_INT is set. Model simplifications: the accelerometer is
sampled at the sample rate (the real one updates at 1 kHz and repeats at 8 kHz), temperature
is a constant 25 degC, the magnetometer (AK8963 behind the 9250) is not modelled.
"""

from __future__ import annotations

import math

import numpy as np

from drivers.devicemodels.base import SampledDevice, SimClock, Stimulus, quantise

SMPLRT_DIV = 0x19
CONFIG = 0x1A
GYRO_CONFIG = 0x1B
ACCEL_CONFIG = 0x1C
FIFO_EN = 0x23
INT_STATUS = 0x3A
ACCEL_XOUT_H = 0x3B
TEMP_OUT_H = 0x41
GYRO_XOUT_H = 0x43
USER_CTRL = 0x6A
PWR_MGMT_1 = 0x6B
PWR_MGMT_2 = 0x6C
FIFO_COUNTH = 0x72
FIFO_COUNTL = 0x73
FIFO_R_W = 0x74
WHO_AM_I = 0x75

VARIANTS = {"mpu6050": (0x68, 1024), "mpu9250": (0x71, 512), "mpu9255": (0x73, 512)}
G = 9.80665
GYRO_LSB_PER_DPS = (131.0, 65.5, 32.8, 16.4)
ACCEL_LSB_PER_G = (16384.0, 8192.0, 4096.0, 2048.0)


class Mpu6050Model(SampledDevice):
    def __init__(
        self,
        stimulus: Stimulus,
        clock: SimClock,
        *,
        address: int = 0x68,
        variant: str = "mpu6050",
        clock_ppm: float = 0.0,
        who_am_i: int | None = None,
        record: bool = True,
    ) -> None:
        if variant not in VARIANTS:
            raise ValueError(f"unknown variant {variant!r}; one of {sorted(VARIANTS)}")
        super().__init__(address, clock, stimulus, clock_ppm=clock_ppm, fifo_bytes=VARIANTS[variant][1],
                         fifo_policy="overwrite_bytes", record=record)
        self.variant = variant
        self.who_am_i = VARIANTS[variant][0] if who_am_i is None else who_am_i
        self._count_latch = 0
        self._last_fifo_byte = 0
        self._power_on_reset()

    def _power_on_reset(self) -> None:
        self.regs[:] = bytes(256)
        self.regs[PWR_MGMT_1] = 0x40
        self.regs[WHO_AM_I] = self.who_am_i
        self.fifo.clear()
        self.sampler.stop()

    # -- derived configuration ----------------------------------------------------------
    @property
    def sample_rate_hz(self) -> float:
        dlpf = self.regs[CONFIG] & 0x07
        base = 8000.0 if dlpf in (0, 7) else 1000.0
        return base / (1 + self.regs[SMPLRT_DIV])

    @property
    def gyro_lsb_rad_s(self) -> float:
        return math.radians(1.0 / GYRO_LSB_PER_DPS[(self.regs[GYRO_CONFIG] >> 3) & 3])

    @property
    def accel_lsb_m_s2(self) -> float:
        return G / ACCEL_LSB_PER_G[(self.regs[ACCEL_CONFIG] >> 3) & 3]

    def _frame_layout(self) -> list[str]:
        en = self.regs[FIFO_EN]
        parts = []
        if en & 0x08:
            parts += ["ax", "ay", "az"]
        if en & 0x80:
            parts += ["t"]
        parts += [n for bit, n in ((0x40, "gx"), (0x20, "gy"), (0x10, "gz")) if en & bit]
        return parts

    def _restart_sampling(self) -> None:
        if self.regs[PWR_MGMT_1] & 0x40:
            self.sampler.stop()
        else:
            self.sampler.start(self.clock.now_ns(), self.sample_rate_hz)

    # -- time ---------------------------------------------------------------------------
    def catch_up(self, t_ns: int) -> None:
        t, gyro, accel = self.due_samples(t_ns)
        if t.size == 0:
            return
        graw = quantise(gyro, self.gyro_lsb_rad_s)
        araw = quantise(accel, self.accel_lsb_m_s2)
        traw = np.full(
            (t.size, 1),
            int(round((25.0 - 36.53) * 340.0)) if self.variant == "mpu6050" else int(round((25.0 - 21.0) * 333.87)),
        )
        cols = {
            "ax": araw[:, 0],
            "ay": araw[:, 1],
            "az": araw[:, 2],
            "t": traw[:, 0],
            "gx": graw[:, 0],
            "gy": graw[:, 1],
            "gz": graw[:, 2],
        }
        # output registers: the latest sample
        last = np.concatenate([araw[-1], traw[-1], graw[-1]]).astype(">i2").tobytes()
        self.regs[ACCEL_XOUT_H : ACCEL_XOUT_H + 14] = last
        self.regs[INT_STATUS] |= 0x01
        layout = self._frame_layout()
        if (self.regs[USER_CTRL] & 0x40) and layout:
            if self.truth is not None:  # truth = every sample that entered the FIFO
                self.truth.add(t, gyro, accel)
            frames = np.stack([cols[c] for c in layout], axis=1).astype(">i2").tobytes()
            size = 2 * len(layout)
            if self.variant != "mpu6050" and (self.regs[CONFIG] & 0x40):
                self.fifo.policy = "stop"
            else:
                self.fifo.policy = "overwrite_bytes"
            self.fifo.push(frames, size)
            if self.fifo.overflowed:
                self.regs[INT_STATUS] |= 0x10

    # -- registers ----------------------------------------------------------------------
    def next_reg(self, reg: int) -> int:
        return reg if reg == FIFO_R_W else (reg + 1) & 0xFF

    def read(self, reg: int, n: int) -> list[int]:
        if reg != FIFO_R_W:
            return super().read(reg, n)
        data = list(self.fifo.pop(n))  # a burst on FIFO_R_W pops n bytes
        if data:
            self._last_fifo_byte = data[-1]
        return data + [self._last_fifo_byte] * (n - len(data))

    def read_reg(self, reg: int) -> int:
        if reg == INT_STATUS:
            v = self.regs[INT_STATUS]
            self.regs[INT_STATUS] = 0
            self.fifo.overflowed = False
            return v
        if reg == FIFO_COUNTH:
            self._count_latch = len(self.fifo)
            return (self._count_latch >> 8) & 0x1F
        if reg == FIFO_COUNTL:
            return self._count_latch & 0xFF
        if reg == FIFO_R_W:
            if len(self.fifo):
                self._last_fifo_byte = self.fifo.pop(1)[0]
            return self._last_fifo_byte
        return self.regs[reg]

    def write_reg(self, reg: int, value: int) -> None:
        value &= 0xFF
        if reg == WHO_AM_I or (ACCEL_XOUT_H <= reg <= GYRO_XOUT_H + 5) or reg in (INT_STATUS, FIFO_COUNTH, FIFO_COUNTL):
            return  # read-only
        if reg == PWR_MGMT_1:
            if value & 0x80:
                self._power_on_reset()
                return
            self.regs[reg] = value
            self._restart_sampling()
            return
        if reg == FIFO_R_W:
            return
        if reg == USER_CTRL:
            if value & 0x04:
                self.fifo.clear()
                self._count_latch = 0
            self.regs[reg] = value & ~0x07  # reset bits self-clear
            return
        self.regs[reg] = value
        if reg in (SMPLRT_DIV, CONFIG) and self.sampler.running:
            self._restart_sampling()
