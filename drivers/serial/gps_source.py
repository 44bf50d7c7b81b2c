"""NMEA GPS over a serial port: an iterable of :class:`pipeodo.core.types.GpsFix`.

Fixes are stamped with the host receive time of the GGA sentence (an NMEA receiver
sends its sentences some tens of milliseconds after the epoch; for entry markers taken
at rest this is immaterial). RMC validity is tracked: a GGA is reported only while the
last RMC (if any) said 'A'.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

from drivers.serial.nmea import GgaSentence, NmeaStream, RmcSentence, gga_to_fix
from drivers.serial.port import SerialPortReader
from pipeodo.core.types import GpsFix


class GpsSource(SerialPortReader):
    name = "gps"

    def __init__(
        self,
        port: str | object,
        *,
        baudrate: int = 9600,
        clock: Callable[[], int] | None = None,
        horizontal_sigma_m: float = 0.5,
        vertical_sigma_m: float = 1.0,
        label: str = "marker",
    ) -> None:
        super().__init__(port, baudrate, 0.1, clock)
        self._stream = NmeaStream()
        self.sigma_h = horizontal_sigma_m
        self.sigma_v = vertical_sigma_m
        self.label = label
        self.rmc_valid: bool | None = None
        self.last_rmc: RmcSentence | None = None
        self.count = 0
        self.no_fix = 0

    def health(self) -> dict:
        s = self._stream
        return {
            "count": self.count,
            "no_fix": self.no_fix,
            "checksum_errors": s.checksum_errors,
            "malformed": s.malformed,
            "bytes_discarded": s.bytes_discarded,
            "rmc_valid": self.rmc_valid,
        }

    def poll(self) -> list[GpsFix]:
        chunk, t_rx = self._read_chunk()
        if not chunk:
            return []
        out = []
        for s in self._stream.feed(chunk):
            if isinstance(s, RmcSentence):
                self.rmc_valid = s.valid
                self.last_rmc = s
            elif isinstance(s, GgaSentence):
                fix = gga_to_fix(s, t_rx, self.sigma_h, self.sigma_v, self.label)
                if fix is None or self.rmc_valid is False:
                    self.no_fix += 1
                    continue
                out.append(fix)
        self.count += len(out)
        return out

    def __iter__(self) -> Iterator[GpsFix]:
        while not self._closed.is_set():
            yield from self.poll()
