"""NMEA 0183: checksums, GGA/RMC fields, hemispheres, ellipsoidal height, stream errors."""

import datetime as dt

import numpy as np
import pytest

from drivers.serial import nmea
from drivers.serial.nmea import NmeaError

GGA = "$GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*47"
RMC = "$GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W*6A"


def test_reference_checksums():
    assert nmea.checksum(GGA[1:-3]) == 0x47
    assert nmea.checksum(RMC[1:-3]) == 0x6A


def test_gga_fields():
    g = nmea.parse_sentence(GGA)
    assert isinstance(g, nmea.GgaSentence)
    assert g.talker == "GP"
    assert g.utc_time_s == 12 * 3600 + 35 * 60 + 19
    assert g.latitude_deg == pytest.approx(48 + 7.038 / 60, abs=1e-12)
    assert g.longitude_deg == pytest.approx(11 + 31.0 / 60, abs=1e-12)
    assert (g.quality, g.satellites, g.hdop) == (1, 8, 0.9)
    assert g.altitude_msl_m == 545.4 and g.geoid_separation_m == 46.9


def test_rmc_fields():
    r = nmea.parse_sentence(RMC)
    assert isinstance(r, nmea.RmcSentence)
    assert r.valid and r.date == dt.date(1994, 3, 23)
    assert r.speed_m_s == pytest.approx(22.4 * 1852 / 3600)
    assert r.course_deg == 84.4


def test_southern_western_hemispheres_and_fix():
    body = "GNGGA,010203.50,3351.1234,S,15112.5678,W,4,12,0.6,10.0,M,20.0,M,,"
    g = nmea.parse_sentence(nmea.with_checksum(body))
    assert g.latitude_deg == pytest.approx(-(33 + 51.1234 / 60))
    assert g.longitude_deg == pytest.approx(-(151 + 12.5678 / 60))
    fix = nmea.gga_to_fix(g, 42, horizontal_sigma_m=0.5, vertical_sigma_m=1.0, label="entry")
    assert fix.t_ns == 42 and fix.label == "entry"
    assert fix.altitude_m == pytest.approx(30.0)  # MSL + geoid separation
    np.testing.assert_allclose(np.diag(fix.position_covariance), [0.09, 0.09, 0.36])


def test_no_fix_gives_none():
    g = nmea.parse_sentence(nmea.with_checksum("GPGGA,000000,,,,,0,00,99.9,,M,,M,,"))
    assert g.quality == 0 and g.latitude_deg is None
    assert nmea.gga_to_fix(g, 0) is None


def test_checksum_mismatch_message():
    bad = GGA[:-2] + "48"
    with pytest.raises(NmeaError, match=r"checksum 48 does not match computed 47"):
        nmea.parse_sentence(bad)


@pytest.mark.parametrize(
    "line, msg",
    [
        ("GPGGA,1*00", "must start with '\\$'"),
        ("$GPGGA,123519,4807.038,N", "missing '\\*HH' checksum"),
        (
            nmea.with_checksum("GPGGA,123519,4807.038,X,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"),
            "latitude hemisphere 'X'",
        ),
        (nmea.with_checksum("GPGGA,123519,4807.038,N,01131.000,E,1,08,abc,545.4,M,46.9,M,,"), "field hdop = 'abc'"),
        (nmea.with_checksum("GPGGA,123519,4807.038,N"), "GGA needs 14 fields, got 3"),
    ],
)
def test_malformed_messages(line, msg):
    with pytest.raises(NmeaError, match=msg):
        nmea.parse_sentence(line.strip())


def test_other_sentences_ignored():
    assert nmea.parse_sentence(nmea.with_checksum("GPGSV,1,1,00")) is None


def test_format_angle_round_trip():
    for lat in (-89.99999, -33.5, 0.0, 12.3456789, 51.0):
        v, h = nmea.format_angle(lat, 2)
        assert nmea._angle(v, h, 2, "latitude", "") == pytest.approx(lat, abs=1e-7)
    v, h = nmea.format_angle(-0.5, 3)
    assert (v, h) == ("00030.00000", "W")


def test_stream_counts_errors_and_resyncs():
    s = nmea.NmeaStream()
    data = (b"\x00\xffnoise" + GGA.encode() + b"\r\n" + b"$GPGGA,garbage*00\r\n" + RMC.encode()[:30])
    out = s.feed(data)
    out += s.feed(RMC.encode()[30:] + b"\r\n" + b"x" * 300)
    assert [type(o).__name__ for o in out] == ["GgaSentence", "RmcSentence"]
    assert s.checksum_errors == 1
    assert s.bytes_discarded >= 7 + 300
