"""The IMU polling loop: owns a FIFO driver, reads bursts, yields :class:`ImuSample`.

Interface::

    drv = driver_from_config(robot.imu, open_i2c_bus(1))      # or any driver of drivers.i2c
    with ImuSource(drv, poll_interval_s=0.01) as src:          # opens the driver
        for sample in src.samples(stop=event):                 # ImuSample, time-ordered
            queue.put(sample)
        src.health                                             # ImuHealth
    src.poll() -> list[ImuSample]                              # one readout, for a caller's own loop

A driver does not know the filter; this loop does not know the queue. The loop runs on a
fixed schedule (``poll_interval_s``; deadlines advance by the interval, a late poll does
not shift the following ones, and a loop that falls more than one interval behind skips
ahead instead of bursting), dithered by +-``dither`` of the interval so that readouts
sample every phase of the sensor's clock (see :mod:`drivers.i2c.timestamps`). Pick the interval so
that the FIFO never fills: the default is
a quarter of the time the smallest FIFO of the supported parts (BMI088 gyro, 100 frames)
takes to fill at the configured rate, at most 20 ms.

Errors: a :class:`pipeodo.core.errors.DeviceError` from a readout (a NACK storm, a bus gone)
is counted; the driver is re-opened (identity check and configuration again) once, and if
``max_consecutive_errors`` readouts in a row fail the error propagates to the caller.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

from drivers.i2c.common import ImuDriver
from pipeodo.core.errors import ConfigError, DeviceError
from pipeodo.core.types import ImuSample

log = logging.getLogger(__name__)

DEFAULT_ADDRESSES = {"mpu6050": 0x68, "mpu9250": 0x68, "mpu9255": 0x68, "lsm6dsox": 0x6A, "bmi088": (0x18, 0x68)}


@dataclass
class ImuHealth:
    polls: int = 0
    samples: int = 0
    overflows: int = 0
    lost_samples: int = 0
    errors: int = 0
    reopens: int = 0
    late_polls: int = 0  # polls that started more than one interval late
    last_error: str = ""
    last_sample_ns: int | None = None
    rate_hz: float = 0.0  # the device's true rate as the timestamper estimates it

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def make_imu_driver(model: str, bus: Any, *, address: int | tuple[int, int] | None = None, **kwargs: Any) -> Any:
    """A driver object for ``model`` ("mpu6050", "mpu9250", "mpu9255", "bmi088", "lsm6dsox") on ``bus``.

    ``kwargs`` go to the driver (rate_hz, gyro_range_rad_s, accel_range_m_s2, now_ns, sleep).
    """
    key = model.lower().replace("-", "").replace("_", "")
    if key not in DEFAULT_ADDRESSES:
        raise ConfigError(f"imu.model = {model!r}: no driver (expected one of {sorted(DEFAULT_ADDRESSES)})")
    addr = DEFAULT_ADDRESSES[key] if address is None else address
    if key.startswith("mpu"):
        from drivers.i2c.mpu6050 import Mpu6050

        return Mpu6050(bus, addr, **kwargs)
    if key == "bmi088":
        from drivers.i2c.bmi088 import Bmi088

        acc, gyr = addr if isinstance(addr, tuple) else (addr, DEFAULT_ADDRESSES["bmi088"][1])
        return Bmi088(bus, accel_address=acc, gyro_address=gyr, **kwargs)
    from drivers.i2c.lsm6dsox import Lsm6dsox

    return Lsm6dsox(bus, addr, **kwargs)


def driver_from_config(imu_cfg: Any, bus: Any, **kwargs: Any) -> Any:
    """A driver for a :class:`pipeodo.core.config.ImuConfig` (model, rate_hz, ranges)."""
    return make_imu_driver(
        imu_cfg.model,
        bus,
        rate_hz=imu_cfg.rate_hz,
        gyro_range_rad_s=imu_cfg.gyro_range_rad_s,
        accel_range_m_s2=imu_cfg.accel_range_m_s2,
        **kwargs,
    )


class ImuSource:
    """Poll an IMU driver on a fixed schedule and yield its samples (see module docstring)."""

    def __init__(
        self,
        driver: ImuDriver,
        *,
        poll_interval_s: float | None = None,
        max_consecutive_errors: int = 3,
        dither: float = 0.25,
        sleep: Callable[[float], None] | None = None,
        monotonic: Callable[[], float] | None = None,
        seed: int | None = None,
    ) -> None:
        import random

        self.driver = driver
        self._interval = poll_interval_s
        self.dither = float(dither)
        self._rng = random.Random(seed)
        self.max_consecutive_errors = int(max_consecutive_errors)
        self.sleep = sleep or driver.sleep
        now_ns = driver.now_ns
        # schedule on the monotonic clock unless the driver runs on a simulated one
        self.monotonic = monotonic or (time.monotonic if now_ns is time.time_ns else (lambda: now_ns() * 1e-9))
        self.health = ImuHealth()
        self._consecutive = 0
        self._open = False

    @property
    def poll_interval_s(self) -> float:
        if self._interval is not None:
            return self._interval
        odr = self.driver.odr_hz or 200.0
        return min(0.02, 0.25 * 100.0 / odr)

    def open(self) -> "ImuSource":
        if not self._open:
            self.driver.open()
            self._open = True
        return self

    def close(self) -> None:
        if self._open:
            self.driver.close()
        self._open = False

    def __enter__(self) -> "ImuSource":
        return self.open()

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def poll(self) -> list[ImuSample]:
        """One FIFO readout as samples (empty if nothing new)."""
        if not self._open:
            self.open()
        h = self.health
        h.polls += 1
        try:
            batch = self.driver.read()
        except DeviceError as exc:
            h.errors += 1
            h.last_error = str(exc)
            self._consecutive += 1
            log.warning("IMU readout failed (%d in a row): %s", self._consecutive, exc)
            if self._consecutive >= self.max_consecutive_errors:
                raise
            if self._consecutive == 1:
                try:
                    self.driver.open()
                    h.reopens += 1
                except DeviceError as exc2:
                    h.last_error = str(exc2)
                    log.warning("IMU re-open failed: %s", exc2)
            return []
        self._consecutive = 0
        h.overflows += int(bool(batch.overflow))
        h.lost_samples += int(batch.lost)
        out = batch.samples()
        if out:
            h.samples += len(out)
            h.last_sample_ns = out[-1].t_ns
        h.rate_hz = float(self.driver.timestamper.rate_hz)
        return out

    def frames(self, stop: Any | None = None) -> Iterator[ImuSample]:
        """The live runner's source protocol: :meth:`samples` until ``stop`` is set."""
        return self.samples(stop=stop)

    def health_dict(self) -> dict[str, Any]:
        """Loop, driver, bus and timestamper counters in one flat dict (for status displays)."""
        d = self.health.as_dict()
        d.update({f"driver_{k}": v for k, v in self.driver.stats.as_dict().items()})
        d.update({f"i2c_{k}": v for k, v in self.driver.bus.stats.as_dict().items()})
        d["timestamp_residual_median_s"] = self.driver.timestamper.stats.residual_median_s
        return d

    def samples(self, stop: Any | None = None, duration_s: float | None = None) -> Iterator[ImuSample]:
        """Yield samples until ``stop.is_set()`` or for ``duration_s`` (clock of the driver)."""
        self.open()
        interval = self.poll_interval_s
        start = self.monotonic()
        deadline = start + interval
        while not (stop is not None and stop.is_set()):
            now = self.monotonic()
            if duration_s is not None and now - start >= duration_s:
                return
            if now < deadline:
                self.sleep(deadline - now)
            elif now - deadline > interval:
                self.health.late_polls += 1
                deadline = now  # skip ahead rather than burst
            # dithered schedule: reads fall at every phase of the sample clock, so the
            # timestamper's lower envelope converges (a poll period locked to a multiple
            # of the sample period would leave a constant phase bias of up to one period)
            deadline += interval * (1.0 + self.dither * (2.0 * self._rng.random() - 1.0))
            yield from self.poll()


class LiveImuSource:
    """An :class:`ImuSource` as the live runner wants a source: ``frames(stop)``, ``close()``, ``health()``."""

    name = "imu"

    def __init__(self, source: ImuSource, owned_bus: Any | None = None) -> None:
        self.source = source
        self._owned_bus = owned_bus  # closed when the source ends (open_imu_source opened it)
        self._stop: Any = None

    def frames(self, stop: Any | None = None) -> Iterator[ImuSample]:
        import threading

        self._stop = stop or threading.Event()
        try:
            yield from self.source.samples(stop=self._stop)
        finally:
            self.source.close()
            if self._owned_bus is not None:
                self._owned_bus.close()
                self._owned_bus = None

    def __iter__(self) -> Iterator[ImuSample]:
        return self.frames()

    def close(self) -> None:
        if self._stop is not None:
            self._stop.set()

    def health(self) -> dict[str, Any]:
        d = self.source.health_dict()
        d["count"] = d.get("samples", 0)
        return d


def open_imu_source(
    robot: Any,
    bus: int | str | Any = 1,
    address: int | tuple[int, int] | None = None,
    clock: Callable[[], int] = time.time_ns,
    poll_interval_s: float | None = None,
) -> LiveImuSource:
    """Open the robot's IMU (``robot.imu.model``) on I2C adapter ``bus`` for ``pipeodo live``.

    ``bus`` is the adapter number (``/dev/i2c-<bus>``, opened with smbus2) or an SMBus-like
    object (a device model bus); ``address`` None takes the part's default (BMI088: a
    ``(accel, gyro)`` pair); ``clock`` is the host clock in ns every source stamps with.
    The device is identified and configured here, so a missing or wrong IMU is a
    DeviceError before the run starts.
    """
    from drivers.i2c.bus import I2CBus, open_i2c_bus

    owned = None
    if isinstance(bus, (int, str)):
        i2c = owned = open_i2c_bus(bus)
    elif isinstance(bus, I2CBus):
        i2c = bus
    else:
        i2c = I2CBus(bus, name=str(getattr(bus, "name", "i2c")))
    drv = driver_from_config(robot.imu, i2c, address=address, now_ns=clock)
    src = ImuSource(drv, poll_interval_s=poll_interval_s)
    try:
        src.open()
    except Exception:
        if owned is not None:
            owned.close()
        raise
    return LiveImuSource(src, owned_bus=owned)
