"""A retrying wrapper around an SMBus-like object (smbus2.SMBus or a device model bus).

Interface::

    bus = I2CBus(smbus, name="/dev/i2c-1", retries=4, backoff_s=2e-4)
    bus = open_i2c_bus(1)                    # opens smbus2.SMBus(1) (smbus2 imported here only)
    bus.read_byte(addr, reg) -> int
    bus.write_byte(addr, reg, value)
    bus.read_block(addr, reg, n) -> bytes    # n may exceed 32: split into SMBus-sized reads
    bus.read_fifo(addr, reg, n, chunk=32) -> bytes   # repeated reads *starting at* reg
    bus.write_block(addr, reg, data)
    bus.stats                                # BusStats: transactions, nacks, recovered, failures
    bus.close()                              # closes the SMBus-like object if it has close()

The SMBus-like object needs ``read_byte_data``, ``write_byte_data``, ``read_i2c_block_data``
and ``write_i2c_block_data`` with smbus2's signatures.

NACKs: Linux reports an address or data NACK as ``OSError(errno.EREMOTEIO)`` (121); some
adapters give ``EIO`` (5) or ``ETIMEDOUT`` (110) for a clock-stretch timeout or arbitration
loss. Each is retried up to ``retries`` times with exponential backoff (``backoff_s``,
doubling), and counted. A transaction that still fails is a NACK storm: a
:class:`pipeodo.core.errors.DeviceError` naming the bus, address and register. Isolated NACKs
are recovered silently except for the counters (``stats.nacks``, ``stats.recovered``).
Other OSErrors (ENODEV: adapter gone) raise DeviceError at once.

Block reads: SMBus block transfers carry at most 32 bytes; :meth:`read_block` reads
consecutive registers in 32-byte pieces (register address advanced), :meth:`read_fifo`
reads a FIFO data register repeatedly (the register address is *not* advanced, the device
pops the FIFO). A retried FIFO chunk may have lost bytes on the device (a NACK after the
data phase started): callers that care re-synchronise on frame boundaries.
"""

from __future__ import annotations

import errno
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pipeodo.core.errors import DeviceError

log = logging.getLogger(__name__)

RETRYABLE_ERRNOS = frozenset({errno.EREMOTEIO, errno.EIO, errno.ETIMEDOUT, errno.EAGAIN})
SMBUS_BLOCK_MAX = 32


@dataclass
class BusStats:
    transactions: int = 0
    nacks: int = 0  # every retryable failure seen
    recovered: int = 0  # transactions that succeeded after at least one retry
    failures: int = 0  # transactions that exhausted their retries (each raised DeviceError)
    bytes_read: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class I2CBus:
    """Retrying, counting access to one I2C bus (see module docstring)."""

    def __init__(
        self,
        smbus: Any,
        name: str = "i2c",
        *,
        retries: int = 4,
        backoff_s: float = 2e-4,
        sleep: Callable[[float], None] = time.sleep,
        bus_hz: float | None = None,
    ) -> None:
        self.smbus = smbus
        self.name = name
        # SCL rate: the drivers turn it into the latency between a FIFO count and its stamp.
        # Default: what the SMBus-like object says (device models do), else the Raspberry
        # Pi's default i2c_arm_baudrate of 100 kHz
        self.bus_hz = float(bus_hz or getattr(smbus, "bus_hz", 100_000.0))
        self.retries = int(retries)
        self.backoff_s = float(backoff_s)
        self.sleep = sleep
        self.stats = BusStats()

    # -- the retry core -----------------------------------------------------------------
    def _call(self, what: str, addr: int, reg: int, fn: Callable[[], Any]) -> Any:
        self.stats.transactions += 1
        delay = self.backoff_s
        last: OSError | None = None
        for attempt in range(self.retries + 1):
            try:
                out = fn()
            except OSError as exc:
                if exc.errno not in RETRYABLE_ERRNOS:
                    self.stats.failures += 1
                    raise DeviceError(
                        f"I2C bus {self.name}, device 0x{addr:02X}: {what} register 0x{reg:02X} failed: "
                        f"{errno.errorcode.get(exc.errno, exc.errno)} ({exc.strerror or exc})"
                    ) from None
                last = exc
                self.stats.nacks += 1
                if attempt < self.retries:
                    self.sleep(delay)
                    delay *= 2.0
                continue
            if attempt:
                self.stats.recovered += 1
                log.debug("I2C %s 0x%02X reg 0x%02X: recovered after %d NACK(s)", self.name, addr, reg, attempt)
            return out
        self.stats.failures += 1
        code = errno.errorcode.get(last.errno, last.errno) if last is not None else "?"
        raise DeviceError(
            f"I2C bus {self.name}, device 0x{addr:02X}: NACK storm, {what} register 0x{reg:02X} failed "
            f"{self.retries + 1} times in a row ({code}); check wiring, pull-ups and the address"
        )

    # -- transactions -------------------------------------------------------------------
    def read_byte(self, addr: int, reg: int) -> int:
        return int(self._call("read", addr, reg, lambda: self.smbus.read_byte_data(addr, reg))) & 0xFF

    def write_byte(self, addr: int, reg: int, value: int) -> None:
        self._call("write", addr, reg, lambda: self.smbus.write_byte_data(addr, reg, int(value) & 0xFF))

    def write_block(self, addr: int, reg: int, data: bytes | list[int]) -> None:
        payload = [int(b) & 0xFF for b in data]
        self._call("write", addr, reg, lambda: self.smbus.write_i2c_block_data(addr, reg, payload))

    def read_block(self, addr: int, reg: int, n: int) -> bytes:
        """``n`` bytes from consecutive registers starting at ``reg`` (auto-increment)."""
        out = bytearray()
        while len(out) < n:
            k = min(SMBUS_BLOCK_MAX, n - len(out))
            r = reg + len(out)
            out += bytes(self._call("read", addr, r, lambda r=r, k=k: self.smbus.read_i2c_block_data(addr, r, k)))
        self.stats.bytes_read += n
        return bytes(out)

    def read_fifo(self, addr: int, reg: int, n: int, chunk: int = SMBUS_BLOCK_MAX) -> bytes:
        """``n`` bytes read from the FIFO data register ``reg`` in pieces of ``chunk`` bytes."""
        if not 0 < chunk <= SMBUS_BLOCK_MAX:
            raise ValueError(f"chunk must be 1..{SMBUS_BLOCK_MAX}, got {chunk}")
        out = bytearray()
        while len(out) < n:
            k = min(chunk, n - len(out))
            out += bytes(self._call("FIFO read", addr, reg, lambda k=k: self.smbus.read_i2c_block_data(addr, reg, k)))
        self.stats.bytes_read += n
        return bytes(out)


    def wire_time_s(self, nbytes: int) -> float:
        """Duration of a register read of ``nbytes`` on the wire (start, address, register,
        restart, address, data; 9 clocks per byte)."""
        return (4 + nbytes) * 9 / self.bus_hz

    def close(self) -> None:
        """Close the underlying adapter (smbus2's ``close``), if it has one."""
        close = getattr(self.smbus, "close", None)
        if close is not None:
            close()


def open_i2c_bus(bus: int | str = 1, **kwargs: Any) -> I2CBus:
    """Open a real Linux I2C adapter (``/dev/i2c-<bus>``) through smbus2."""
    try:
        from smbus2 import SMBus  # lazy: hardware library
    except ImportError as exc:  # pragma: no cover - smbus2 is a dependency
        raise DeviceError(f"I2C bus {bus}: smbus2 is not installed ({exc})") from None
    try:
        smbus = SMBus(bus)
    except (OSError, FileNotFoundError) as exc:
        raise DeviceError(
            f"I2C bus {bus}: cannot open /dev/i2c-{bus}: {exc}; enable I2C (raspi-config / dtparam=i2c_arm=on) "
            "and add the user to the 'i2c' group"
        ) from None
    return I2CBus(smbus, name=f"/dev/i2c-{bus}", **kwargs)
