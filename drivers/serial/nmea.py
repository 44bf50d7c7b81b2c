"""NMEA 0183 parser for GGA and RMC sentences, with checksums, to :class:`pipeodo.core.types.GpsFix`.

A sentence is ``$TTSSS,field,...*HH\\r\\n``: talker (GP, GN, GL, GA, ...), sentence type,
comma-separated fields and the checksum ``HH``, the XOR of every byte between ``$`` and
``*`` in hexadecimal. Latitude is ``ddmm.mmmm,N|S`` and longitude ``dddmm.mmmm,E|W``.

GGA gives the position fix, its quality, the satellites used, HDOP, the altitude above
mean sea level and the geoid separation N; :class:`pipeodo.core.types.GpsFix` carries the
ellipsoidal height ``h = MSL + N``. RMC gives the date and validity (A/V), speed and course.
The position covariance is diagonal in ENU: horizontal sigma = HDOP x ``horizontal_sigma_m``
(the config's user-equivalent range error), vertical sigma = HDOP x ``vertical_sigma_m``.

:func:`parse_sentence` raises :class:`NmeaError` (a DeviceError) naming the sentence and
what was wrong; :class:`NmeaStream` is the tolerant byte-stream version that counts errors.
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass

import numpy as np

from pipeodo.core.errors import DeviceError
from pipeodo.core.types import GpsFix


class NmeaError(DeviceError):
    """A malformed NMEA sentence (checksum, field count, field value)."""


@dataclass(frozen=True, slots=True)
class GgaSentence:
    talker: str
    utc_time_s: float | None  # seconds since midnight UTC
    latitude_deg: float | None
    longitude_deg: float | None
    quality: int  # 0 invalid, 1 GPS, 2 DGPS, 4 RTK fixed, 5 RTK float, 6 dead reckoning
    satellites: int
    hdop: float | None
    altitude_msl_m: float | None
    geoid_separation_m: float | None


@dataclass(frozen=True, slots=True)
class RmcSentence:
    talker: str
    utc_time_s: float | None
    valid: bool
    latitude_deg: float | None
    longitude_deg: float | None
    speed_m_s: float | None
    course_deg: float | None
    date: _dt.date | None


KNOT_M_S = 1852.0 / 3600.0


def checksum(body: str) -> int:
    """XOR of the bytes between '$' and '*'."""
    c = 0
    for b in body.encode("ascii"):
        c ^= b
    return c


def with_checksum(body: str) -> str:
    """``$body*HH\\r\\n`` for a body without '$' (used by the device model and tests)."""
    return f"${body}*{checksum(body):02X}\r\n"


def _float(v: str, name: str, line: str) -> float | None:
    if v == "":
        return None
    try:
        return float(v)
    except ValueError:
        raise NmeaError(f"NMEA {line!r}: field {name} = {v!r} is not a number") from None


def _int(v: str, name: str, line: str) -> int:
    if v == "":
        return 0
    try:
        return int(v)
    except ValueError:
        raise NmeaError(f"NMEA {line!r}: field {name} = {v!r} is not an integer") from None


def _angle(v: str, hemi: str, deg_digits: int, name: str, line: str) -> float | None:
    if v == "" and hemi == "":
        return None
    if hemi not in (("N", "S") if deg_digits == 2 else ("E", "W")):
        raise NmeaError(f"NMEA {line!r}: {name} hemisphere {hemi!r} is not {'N/S' if deg_digits == 2 else 'E/W'}")
    try:
        deg = int(v[:deg_digits])
        minutes = float(v[deg_digits:])
    except ValueError:
        raise NmeaError(
            f"NMEA {line!r}: {name} {v!r} is not {'ddmm.mmmm' if deg_digits == 2 else 'dddmm.mmmm'}"
        ) from None
    if minutes >= 60.0 or deg > (90 if deg_digits == 2 else 180):
        raise NmeaError(f"NMEA {line!r}: {name} {v!r} out of range")
    out = deg + minutes / 60.0
    return -out if hemi in ("S", "W") else out


def _utc(v: str, line: str) -> float | None:
    if v == "":
        return None
    try:
        return int(v[0:2]) * 3600 + int(v[2:4]) * 60 + float(v[4:])
    except ValueError:
        raise NmeaError(f"NMEA {line!r}: UTC time {v!r} is not hhmmss.ss") from None


def split_sentence(line: str) -> tuple[str, list[str]]:
    """Check the framing and checksum; return (address e.g. 'GPGGA', fields)."""
    s = line.strip()
    if not s.startswith("$"):
        raise NmeaError(f"NMEA {line!r}: sentence must start with '$'")
    star = s.rfind("*")
    if star < 0 or len(s) - star != 3:
        raise NmeaError(f"NMEA {line!r}: missing '*HH' checksum")
    body = s[1:star]
    try:
        given = int(s[star + 1 :], 16)
    except ValueError:
        raise NmeaError(f"NMEA {line!r}: checksum {s[star + 1:]!r} is not hexadecimal") from None
    want = checksum(body)
    if given != want:
        raise NmeaError(f"NMEA {line!r}: checksum {given:02X} does not match computed {want:02X}")
    fields = body.split(",")
    return fields[0], fields[1:]


def parse_sentence(line: str) -> GgaSentence | RmcSentence | None:
    """Parse one sentence; None for valid sentences of other types (GSV, VTG, ...)."""
    addr, f = split_sentence(line)
    if len(addr) != 5:
        raise NmeaError(f"NMEA {line!r}: address {addr!r} is not talker + 3-letter type")
    talker, kind = addr[:2], addr[2:]
    if kind == "GGA":
        if len(f) < 14:
            raise NmeaError(f"NMEA {line!r}: GGA needs 14 fields, got {len(f)}")
        return GgaSentence(
            talker=talker,
            utc_time_s=_utc(f[0], line),
            latitude_deg=_angle(f[1], f[2], 2, "latitude", line),
            longitude_deg=_angle(f[3], f[4], 3, "longitude", line),
            quality=_int(f[5], "quality", line),
            satellites=_int(f[6], "satellites", line),
            hdop=_float(f[7], "hdop", line),
            altitude_msl_m=_float(f[8], "altitude", line),
            geoid_separation_m=_float(f[10], "geoid separation", line),
        )
    if kind == "RMC":
        if len(f) < 11:
            raise NmeaError(f"NMEA {line!r}: RMC needs at least 11 fields, got {len(f)}")
        if f[1] not in ("A", "V"):
            raise NmeaError(f"NMEA {line!r}: RMC status {f[1]!r} is not A or V")
        date = None
        if f[8]:
            try:
                yy = int(f[8][4:6])  # two-digit year: 80..99 -> 19yy, else 20yy (GPS epoch 1980)
                date = _dt.date((1900 if yy >= 80 else 2000) + yy, int(f[8][2:4]), int(f[8][0:2]))
            except ValueError:
                raise NmeaError(f"NMEA {line!r}: RMC date {f[8]!r} is not ddmmyy") from None
        speed = _float(f[6], "speed", line)
        return RmcSentence(
            talker=talker,
            utc_time_s=_utc(f[0], line),
            valid=f[1] == "A",
            latitude_deg=_angle(f[2], f[3], 2, "latitude", line),
            longitude_deg=_angle(f[4], f[5], 3, "longitude", line),
            speed_m_s=None if speed is None else speed * KNOT_M_S,
            course_deg=_float(f[7], "course", line),
            date=date,
        )
    return None


def gga_to_fix(
    gga: GgaSentence, t_ns: int, horizontal_sigma_m: float = 0.5, vertical_sigma_m: float = 1.0, label: str = ""
) -> GpsFix | None:
    """A GpsFix from a GGA with a fix (quality > 0 and a position), else None."""
    if gga.quality == 0 or gga.latitude_deg is None or gga.longitude_deg is None:
        return None
    hdop = gga.hdop if gga.hdop is not None else 1.0
    alt = (gga.altitude_msl_m or 0.0) + (gga.geoid_separation_m or 0.0)
    sh, sv = hdop * horizontal_sigma_m, hdop * vertical_sigma_m
    cov = np.diag([sh * sh, sh * sh, sv * sv])
    return GpsFix(t_ns, gga.latitude_deg, gga.longitude_deg, alt, cov, label)


def format_angle(value_deg: float, deg_digits: int) -> tuple[str, str]:
    """(ddmm.mmmmm, hemisphere) for latitude (deg_digits=2) or longitude (3)."""
    hemi = ("N" if value_deg >= 0 else "S") if deg_digits == 2 else ("E" if value_deg >= 0 else "W")
    a = abs(value_deg)
    deg = int(a)
    minutes = (a - deg) * 60.0
    if round(minutes, 5) >= 60.0:
        deg, minutes = deg + 1, 0.0
    return f"{deg:0{deg_digits}d}{minutes:08.5f}", hemi


class NmeaStream:
    """Split a serial byte stream into sentences and parse them, counting bad ones."""

    def __init__(self, max_line: int = 120) -> None:
        self._buf = bytearray()
        self.max_line = max_line
        self.sentences = 0
        self.checksum_errors = 0
        self.malformed = 0
        self.bytes_discarded = 0
        self.last_error: str | None = None

    def feed(self, chunk: bytes) -> list[GgaSentence | RmcSentence]:
        self._buf += chunk
        out: list[GgaSentence | RmcSentence] = []
        while True:
            nl = self._buf.find(b"\n")
            if nl < 0:
                if len(self._buf) > self.max_line:  # no line end: garbage, keep the tail
                    start = self._buf.rfind(b"$")
                    cut = start if start > 0 else len(self._buf)
                    self.bytes_discarded += cut
                    del self._buf[:cut]
                break
            raw = bytes(self._buf[:nl])
            del self._buf[: nl + 1]
            start = raw.find(b"$")
            if start < 0:
                self.bytes_discarded += len(raw) + 1
                continue
            self.bytes_discarded += start
            line = raw[start:].decode("ascii", errors="replace").strip()
            try:
                s = parse_sentence(line)
            except NmeaError as exc:
                self.last_error = str(exc)
                if "checksum" in str(exc) and "does not match" in str(exc):
                    self.checksum_errors += 1
                else:
                    self.malformed += 1
                continue
            self.sentences += 1
            if s is not None:
                out.append(s)
        return out
