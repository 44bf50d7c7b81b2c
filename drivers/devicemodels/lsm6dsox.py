"""Register-level model of the ST LSM6DSOX (accelerometer + gyroscope, tagged FIFO).

Follows the LSM6DSOX datasheet (DS12814) and application note AN5272:

=====  =================  =====================================================
0x07   FIFO_CTRL1         WTM[7:0]
0x08   FIFO_CTRL2         WTM8 bit 0, STOP_ON_WTM bit 7
0x09   FIFO_CTRL3         BDR_GY[7:4], BDR_XL[3:0] (batch rates, ODR codes)
0x0A   FIFO_CTRL4         FIFO_MODE[2:0]: 000 bypass (FIFO cleared), 001 FIFO (stop when
                          full), 110 continuous (oldest word overwritten)
0x0F   WHO_AM_I           0x6C
0x10   CTRL1_XL           ODR_XL[7:4], FS_XL[3:2] (00 2 g, 01 16 g, 10 4 g, 11 8 g)
0x11   CTRL2_G            ODR_G[7:4], FS_G[3:2] (250/500/1000/2000 dps), FS_125 bit 1
0x12   CTRL3_C            BDU bit 6, IF_INC bit 2 (reset 1), SW_RESET bit 0
0x1E   STATUS_REG         GDA bit 1, XLDA bit 0
0x22   OUTX_L_G..         gyro X/Y/Z, accel X/Y/Z (0x28..), little-endian int16
0x3A   FIFO_STATUS1/2     DIFF_FIFO[9:0] unread words; STATUS2 bit 6 FIFO_OVR_IA, bit 5
                          FIFO_FULL_IA, bit 3 FIFO_OVR_LATCHED (cleared by reading STATUS2)
0x78   FIFO_DATA_OUT_TAG  TAG_SENSOR[7:3] (0x01 gyro, 0x02 accel), TAG_CNT[2:1], TAG_PARITY 0
0x79   FIFO_DATA_OUT_*    6 bytes X/Y/Z little-endian; reading 0x7E pops the word and
                          (IF_INC = 1) a burst rolls back to 0x78 for the next word
=====  =================  =====================================================

ODR codes: 1 12.5, 2 26, 3 52, 4 104, 5 208, 6 416, 7 833, 8 1666, 9 3332, 10 6664 Hz.
Sensitivities: 0.061/0.122/0.244/0.488 mg/LSB (2/4/8/16 g), 4.375/8.75/17.5/35/70 mdps/LSB
(125/250/500/1000/2000 dps). Time slots run at the highest batch rate; all words of one
slot share TAG_CNT, which counts slots modulo 4. The FIFO capacity is a parameter
(``fifo_words``, default 512 words): the datasheet gives the FIFO size in bytes of
compressed data, the uncompressed word count depends on the configuration.
"""

from __future__ import annotations

import math

import numpy as np

from drivers.devicemodels.base import SampledDevice, SimClock, Stimulus, quantise

G = 9.80665
FIFO_CTRL1, FIFO_CTRL2, FIFO_CTRL3, FIFO_CTRL4 = 0x07, 0x08, 0x09, 0x0A
WHO_AM_I = 0x0F
CTRL1_XL, CTRL2_G, CTRL3_C = 0x10, 0x11, 0x12
STATUS_REG = 0x1E
OUTX_L_G, OUTX_L_A = 0x22, 0x28
FIFO_STATUS1, FIFO_STATUS2 = 0x3A, 0x3B
FIFO_DATA_OUT_TAG = 0x78
FIFO_DATA_OUT_Z_H = 0x7E

ODR_HZ = {1: 12.5, 2: 26.0, 3: 52.0, 4: 104.0, 5: 208.0, 6: 416.0, 7: 833.0, 8: 1666.0, 9: 3332.0, 10: 6664.0}
XL_MG_PER_LSB = {0: 0.061, 1: 0.488, 2: 0.122, 3: 0.244}
G_MDPS_PER_LSB = {0: 8.75, 1: 17.5, 2: 35.0, 3: 70.0}
G_MDPS_PER_LSB_125 = 4.375
TAG_GYRO, TAG_ACCEL = 0x01, 0x02


def tag_byte(sensor: int, cnt: np.ndarray) -> np.ndarray:
    """Tag bytes (sensor << 3 | cnt << 1 | parity); parity makes the byte's bit count even."""
    b = ((sensor << 3) | ((np.asarray(cnt, dtype=np.int64) & 3) << 1)).astype(np.uint8)
    bits = np.unpackbits(b[:, None], axis=1).sum(axis=1).astype(np.uint8)
    return b | (bits & 1)


class Lsm6dsoxModel(SampledDevice):
    def __init__(self, stimulus: Stimulus, clock: SimClock, *, address: int = 0x6A, clock_ppm: float = 0.0,
                 who_am_i: int = 0x6C, fifo_words: int = 512, record: bool = True) -> None:
        super().__init__(address, clock, stimulus, clock_ppm=clock_ppm, fifo_bytes=7 * fifo_words,
                         fifo_policy="overwrite_frames", record=record)
        self.who_am_i = who_am_i
        self._reset()

    def _reset(self) -> None:
        self.regs[:] = bytes(256)
        self.regs[WHO_AM_I] = self.who_am_i
        self.regs[CTRL3_C] = 0x04
        self.fifo.clear()
        self.sampler.stop()
        self._slot = 0
        self._ovr_latched = False
        self._diff_latch = 0

    # -- configuration ------------------------------------------------------------------
    def _odr(self, reg: int) -> float:
        return ODR_HZ.get(self.regs[reg] >> 4, 0.0)

    @property
    def bdr_xl(self) -> float:
        return min(ODR_HZ.get(self.regs[FIFO_CTRL3] & 0x0F, 0.0), self._odr(CTRL1_XL)) if self._odr(CTRL1_XL) else 0.0

    @property
    def bdr_g(self) -> float:
        return min(ODR_HZ.get(self.regs[FIFO_CTRL3] >> 4, 0.0), self._odr(CTRL2_G)) if self._odr(CTRL2_G) else 0.0

    @property
    def fifo_mode(self) -> int:
        return self.regs[FIFO_CTRL4] & 0x07

    @property
    def accel_lsb_m_s2(self) -> float:
        return XL_MG_PER_LSB[(self.regs[CTRL1_XL] >> 2) & 3] * 1e-3 * G

    @property
    def gyro_lsb_rad_s(self) -> float:
        v = self.regs[CTRL2_G]
        mdps = G_MDPS_PER_LSB_125 if v & 0x02 else G_MDPS_PER_LSB[(v >> 2) & 3]
        return math.radians(mdps * 1e-3)

    def _restart(self) -> None:
        rate = max(self._odr(CTRL1_XL), self._odr(CTRL2_G))
        if rate > 0:
            self.sampler.start(self.clock.now_ns(), rate)
        else:
            self.sampler.stop()
        self._slot = 0

    # -- sampling -----------------------------------------------------------------------
    def catch_up(self, t_ns: int) -> None:
        t, gyro, accel = self.due_samples(t_ns)
        if t.size == 0:
            return
        graw = quantise(gyro, self.gyro_lsb_rad_s)
        araw = quantise(accel, self.accel_lsb_m_s2)
        if self._odr(CTRL2_G):
            self.regs[OUTX_L_G : OUTX_L_G + 6] = graw[-1].astype("<i2").tobytes()
            self.regs[STATUS_REG] |= 0x02
        if self._odr(CTRL1_XL):
            self.regs[OUTX_L_A : OUTX_L_A + 6] = araw[-1].astype("<i2").tobytes()
            self.regs[STATUS_REG] |= 0x01
        mode = self.fifo_mode
        slot_rate = self.sampler.odr_hz
        slots = self._slot + np.arange(t.size)
        self._slot += t.size
        if mode == 0:
            return
        words = []
        for sensor, bdr, raw in ((TAG_GYRO, self.bdr_g, graw), (TAG_ACCEL, self.bdr_xl, araw)):
            if bdr <= 0:
                words.append(None)
                continue
            every = max(1, int(round(slot_rate / bdr)))
            words.append((slots % every == 0, tag_byte(sensor, slots), raw.astype("<i2").view(np.uint8).reshape(-1, 6)))
        # interleave per slot: gyro word, then accel word
        recs = []
        for w in words:
            if w is None:
                recs.append(np.zeros((t.size, 7), np.uint8))
                continue
            recs.append(np.concatenate([w[1][:, None], w[2]], axis=1))
        stacked = np.stack(recs, axis=1)  # (N, 2, 7)
        present = np.stack([w[0] if w is not None else np.zeros(t.size, bool) for w in words], axis=1)
        data = stacked[present].tobytes()
        if self.truth is not None and present.any():
            both = present.all(axis=1)
            self.truth.add(t[both], gyro[both], accel[both])
        self.fifo.policy = "stop" if mode == 1 else "overwrite_frames"
        self.fifo.push(data, 7)
        if self.fifo.overflowed:
            self._ovr_latched = True

    # -- registers ----------------------------------------------------------------------
    def next_reg(self, reg: int) -> int:
        if reg == FIFO_DATA_OUT_Z_H and (self.regs[CTRL3_C] & 0x04):
            return FIFO_DATA_OUT_TAG
        if not (self.regs[CTRL3_C] & 0x04):
            return reg
        return (reg + 1) & 0xFF

    def read_reg(self, reg: int) -> int:
        if FIFO_DATA_OUT_TAG <= reg <= FIFO_DATA_OUT_Z_H:
            if len(self.fifo) < 7:
                return 0
            v = self.fifo.buf[reg - FIFO_DATA_OUT_TAG]
            if reg == FIFO_DATA_OUT_Z_H:
                self.fifo.pop(7)
            return v
        if reg == FIFO_STATUS1:
            self._diff_latch = len(self.fifo) // 7
            return self._diff_latch & 0xFF
        if reg == FIFO_STATUS2:
            full = len(self.fifo) + 7 > self.fifo.capacity
            ovr = full and self.fifo.overflowed
            v = (
                (0x40 if ovr else 0)
                | (0x20 if full else 0)
                | (0x08 if self._ovr_latched else 0)
                | ((self._diff_latch >> 8) & 0x03)
            )
            self._ovr_latched = False
            if not full:
                self.fifo.overflowed = False
            return v
        if reg == STATUS_REG:
            v = self.regs[reg]
            self.regs[reg] = 0
            return v
        return self.regs[reg]

    def write_reg(self, reg: int, value: int) -> None:
        value &= 0xFF
        if (
            reg in (WHO_AM_I, STATUS_REG, FIFO_STATUS1, FIFO_STATUS2)
            or OUTX_L_G <= reg < OUTX_L_A + 6
            or reg >= FIFO_DATA_OUT_TAG
        ):
            return
        if reg == CTRL3_C and value & 0x01:
            self._reset()
            return
        self.regs[reg] = value
        if reg == FIFO_CTRL4 and (value & 0x07) == 0:
            self.fifo.clear()
            self._ovr_latched = False
        if reg in (CTRL1_XL, CTRL2_G):
            self._restart()
