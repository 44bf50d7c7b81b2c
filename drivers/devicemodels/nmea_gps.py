"""Model of an NMEA 0183 GPS receiver writing GGA + RMC once per epoch to the master end of a pty.

``position(t_host_ns) -> (lat_deg, lon_deg, h_ellipsoid_m) | None`` gives the antenna position
(None: no sky view, e.g. inside the pipe);
the model writes MSL altitude with a fixed geoid separation, so that parsers must add it
back. ``fix_quality`` 0 writes empty position fields (no fix); ``corrupt_probability``
damages the checksum of a sentence; ``garbage_probability`` inserts a line of noise.
"""

from __future__ import annotations

import datetime as _dt
import os
from collections import deque
from collections.abc import Callable

import numpy as np

from drivers.devicemodels.pty import PtyDeviceModel
from drivers.serial.clock_sync import HostClock
from drivers.serial.nmea import KNOT_M_S, format_angle, with_checksum


class NmeaGpsModel(PtyDeviceModel):
    thread_name = "gps-model"

    def __init__(
        self,
        position: Callable[[int], tuple[float, float, float]],
        *,
        rate_hz: float = 1.0,
        clock: HostClock | None = None,
        fix_quality: int = 1,
        satellites: int = 9,
        hdop: float = 0.9,
        geoid_separation_m: float = 47.3,
        talker: str = "GN",
        corrupt_probability: float = 0.0,
        garbage_probability: float = 0.0,
        seed: int = 0,
    ) -> None:
        super().__init__()
        self.position = position
        self.rate_hz = rate_hz
        self.clock = clock or HostClock()
        self.fix_quality = fix_quality
        self.satellites = satellites
        self.hdop = hdop
        self.geoid_separation_m = geoid_separation_m
        self.talker = talker
        self.p_corrupt = corrupt_probability
        self.p_garbage = garbage_probability
        self.rng = np.random.default_rng(seed)
        self.sent: deque[tuple[int, float, float, float]] = deque(maxlen=4096)  # recent epochs with a fix

    def sentences(self, t_ns: int) -> list[str]:
        """The GGA and RMC lines of the epoch at host time ``t_ns``."""
        utc = _dt.datetime.fromtimestamp(t_ns / 1e9, tz=_dt.timezone.utc)
        hms = utc.strftime("%H%M%S") + f".{utc.microsecond // 10000:02d}"
        date = utc.strftime("%d%m%y")
        pos = self.position(t_ns) if self.fix_quality > 0 else None
        if pos is not None:
            lat, lon, h = pos
            la, ns = format_angle(lat, 2)
            lo, ew = format_angle(lon, 3)
            msl = h - self.geoid_separation_m
            gga = (
                f"{self.talker}GGA,{hms},{la},{ns},{lo},{ew},{self.fix_quality},{self.satellites:02d},"
                f"{self.hdop:.1f},{msl:.3f},M,{self.geoid_separation_m:.1f},M,,"
            )
            rmc = f"{self.talker}RMC,{hms},A,{la},{ns},{lo},{ew},{0.1 / KNOT_M_S:.3f},45.0,{date},,,A"
            self.sent.append((t_ns, lat, lon, h))
        else:
            gga = f"{self.talker}GGA,{hms},,,,,0,00,99.9,,M,,M,,"
            rmc = f"{self.talker}RMC,{hms},V,,,,,,,{date},,,N"
        return [with_checksum(gga), with_checksum(rmc)]

    def _run(self) -> None:
        t_next = self.clock.now_ns() + 50_000_000
        period = int(1e9 / self.rate_hz)
        while not self._stop.is_set():
            self.clock.sleep_until(t_next, self._stop)
            if self._stop.is_set():
                break
            for line in self.sentences(t_next):
                if self.p_garbage and self.rng.random() < self.p_garbage:
                    self._write(bytes(self.rng.integers(32, 127, 30, dtype=np.uint8)) + b"\r\n")
                data = line.encode("ascii")
                if self.p_corrupt and self.rng.random() < self.p_corrupt:
                    data = data[:-4] + (b"00" if data[-4:-2] != b"00" else b"11") + b"\r\n"
                self._write(data)
            t_next += period

    def _write(self, data: bytes) -> None:
        try:
            os.write(self.master_fd, data)
        except OSError:
            pass  # host not reading: the UART buffer overflows, as on hardware
