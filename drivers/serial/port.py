"""The serial-port side shared by the serial sources: open a port, read what has arrived, close.

:class:`SerialPortReader` is the base of :class:`~drivers.serial.trigger_source.TriggerSource`
and :class:`~drivers.serial.gps_source.GpsSource`; each parses its own protocol from the chunks.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from pipeodo.core.errors import DeviceError


def open_serial(port: str, baudrate: int = 921600, timeout_s: float = 0.05):
    """Open ``port`` with pyserial; a missing port is a DeviceError naming it."""
    import serial

    try:
        return serial.Serial(port, baudrate=baudrate, timeout=timeout_s)
    except (serial.SerialException, OSError) as exc:
        raise DeviceError(f"serial port {port}: cannot open ({exc})") from None


class SerialPortReader:
    """A serial port (a path, opened here, or an already open pyserial-like object) read in chunks
    stamped on the host ``clock`` (ns, ``time.time_ns`` by default)."""

    def __init__(self, port: str | object, baudrate: int, timeout_s: float, clock: Callable[[], int] | None) -> None:
        self._ser = open_serial(port, baudrate, timeout_s) if isinstance(port, str) else port
        self.port = port if isinstance(port, str) else getattr(port, "port", "serial")
        self._clock = clock or time.time_ns
        self._closed = threading.Event()

    def close(self) -> None:
        self._closed.set()
        try:
            self._ser.close()
        except Exception:  # closing a pty whose other end is gone
            pass

    def _read_chunk(self) -> tuple[bytes, int]:
        """What has arrived (waits up to the port timeout for one byte) and its host receive time;
        ``b""`` on timeout or once closed. A read error on an open port is a DeviceError naming it."""
        import serial

        try:
            chunk = self._ser.read(max(1, self._ser.in_waiting))
        except (serial.SerialException, OSError, TypeError) as exc:
            if self._closed.is_set():
                return b"", 0
            raise DeviceError(f"serial port {self.port}: read failed ({exc})") from None
        if not chunk:
            return b"", 0
        return chunk, self._clock()
