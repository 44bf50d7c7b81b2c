"""What every I2C IMU driver shares: the batch it returns, its counters, range/rate choice.

Driver interface (MPU-6050/9250, BMI088, LSM6DSOX all follow it)::

    drv = Mpu6050(bus, address=0x68, rate_hz=200, gyro_range_rad_s=..., accel_range_m_s2=...,
                  now_ns=time.time_ns, sleep=time.sleep)
    drv.open()                  # identity check, reset, configuration (read back), FIFO on
    batch = drv.read()          # ImuBatch: everything in the FIFO now, timestamped
    drv.odr_hz                  # output data rate configured on the device (nominal)
    drv.gyro_range_rad_s, drv.accel_range_m_s2   # full scales configured
    drv.stats                   # DriverStats (+ drv.bus.stats, drv.timestamper.stats)
    drv.close()                 # put the device to sleep / suspend

A driver does not know the filter: it returns batches; :mod:`drivers.imu_source` turns
them into :class:`pipeodo.core.types.ImuSample`. ``now_ns`` is the host clock the timestamps
are aligned to (default ``time.time_ns``, the clock of the other pipeodo sources).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from pipeodo.core.errors import DeviceError
from pipeodo.core.types import ImuSample

G = 9.80665


class ImuDriver(Protocol):
    """What :class:`drivers.imu_source.ImuSource` needs of a driver (the interface above)."""

    odr_hz: float
    stats: "DriverStats"
    bus: object  # drivers.i2c.bus.I2CBus: has .stats
    timestamper: object  # drivers.i2c.timestamps.FifoTimestamper: has .rate_hz and .stats
    now_ns: Callable[[], int]
    sleep: Callable[[float], None]

    def open(self) -> None: ...

    def read(self) -> "ImuBatch": ...

    def close(self) -> None: ...


@dataclass
class ImuBatch:
    """Samples read from one FIFO readout, oldest first.

    t_ns (N,) int64 host-clock sample times; gyro_B (N, 3) rad/s; accel_B (N, 3) m/s^2.
    lost: samples lost *before* this batch (overflow), estimated where the device does not say.
    overflow: the FIFO overflowed since the previous readout.
    """

    t_ns: np.ndarray
    gyro_B: np.ndarray
    accel_B: np.ndarray
    lost: int = 0
    overflow: bool = False

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    @classmethod
    def empty(cls, lost: int = 0, overflow: bool = False) -> "ImuBatch":
        return cls(np.empty(0, dtype=np.int64), np.empty((0, 3)), np.empty((0, 3)), lost, overflow)

    def samples(self) -> list[ImuSample]:
        return [
            ImuSample(t_ns=int(t), gyro_B=self.gyro_B[i].copy(), accel_B=self.accel_B[i].copy())
            for i, t in enumerate(self.t_ns.tolist())
        ]


@dataclass
class DriverStats:
    reads: int = 0
    samples: int = 0
    overflows: int = 0
    lost_samples: int = 0
    fifo_resyncs: int = 0  # FIFO resets after a misaligned / corrupt readout
    saturated_samples: int = 0  # a raw value at the end of the range
    extra: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        d = {k: v for k, v in self.__dict__.items() if k != "extra"}
        d.update(self.extra)
        return d


def pick_range(requested: float, table: dict[int, float], what: str) -> tuple[int, float]:
    """The code of the smallest full scale >= ``requested`` (the largest if none is)."""
    items = sorted(table.items(), key=lambda kv: kv[1])
    for code, fs in items:
        if fs >= requested * (1 - 1e-9):
            return code, fs
    return items[-1]


def pick_rate(requested: float, table: dict[int, float]) -> tuple[int, float]:
    """The code of the lowest ODR >= ``requested`` (the highest if none is)."""
    return pick_range(requested, table, "rate")


def check_identity(bus_name: str, address: int, register: int, found: int, expected: dict[int, str], what: str) -> str:
    """Raise DeviceError unless ``found`` is one of ``expected`` (id -> part name); return the part."""
    if found in expected:
        return expected[found]
    exp = ", ".join(f"0x{k:02X} ({v})" for k, v in expected.items())
    raise DeviceError(
        f"I2C bus {bus_name}, device 0x{address:02X}: {what} identity register 0x{register:02X} reads 0x{found:02X}, "
        f"expected {exp}; wrong address or another chip"
    )


def verify_register(bus, address: int, register: int, expected: int, name: str, mask: int = 0xFF) -> None:
    """Read a configuration register back; DeviceError if it does not hold what was written."""
    got = bus.read_byte(address, register)
    if (got & mask) != (expected & mask):
        raise DeviceError(
            f"I2C bus {bus.name}, device 0x{address:02X}: register {name} (0x{register:02X}) reads 0x{got:02X} "
            f"after writing 0x{expected:02X}"
        )
