"""Binary protocol of the trigger controller (laser/LED alternation, camera shutter).

The controller fires the camera shutter at twice the frame-pair rate and alternates the
LED (visual frames) and the ring laser (profile frames). For every trigger it reports the
trigger time on its own microsecond clock. The wire format is specified in
``docs/trigger-protocol.md``; in short, every frame is::

    A5 5A | ver u8 | seq u16 | type u8 | len u8 | payload[len] | crc u16

little-endian integers, CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection,
xorout 0) over ``ver .. payload`` (everything after the sync word), sent little-endian.

:class:`StreamParser` is a streaming decoder: feed it arbitrary byte chunks, it returns the
decoded messages and counts discarded bytes, CRC errors and sequence gaps. It resyncs after
garbage by searching for the sync word and, when a candidate frame fails its CRC, retrying
one byte after the false sync (so a sync pattern inside garbage never swallows a real frame).
"""

from __future__ import annotations

import binascii
import struct
from dataclasses import dataclass

SYNC = b"\xa5\x5a"
VERSION = 1
HEADER = struct.Struct("<BHBB")  # version, seq, type, payload length
HEADER_LEN = len(SYNC) + HEADER.size  # 7
CRC_LEN = 2
MAX_PAYLOAD = 64

MSG_TRIGGER = 0x01  # controller -> host: one shutter trigger
MSG_STATUS = 0x02  # controller -> host: periodic heartbeat with counters
MSG_CONFIG = 0x10  # host -> controller: pair rate and exposure

KIND_VISUAL = 0
KIND_PROFILE = 1
KIND_NAMES = {KIND_VISUAL: "visual", KIND_PROFILE: "profile"}
KIND_CODES = {v: k for k, v in KIND_NAMES.items()}

TRIGGER_PAYLOAD = struct.Struct("<QBI")  # t_us u64, kind u8, exposure_us u32
STATUS_PAYLOAD = struct.Struct("<QIH")  # t_us u64, triggers fired u32, flags u16
CONFIG_PAYLOAD = struct.Struct("<II")  # pair rate in milli-hertz u32, exposure_us u32

STATUS_FLAG_LASER_FAULT = 0x0001
STATUS_FLAG_LED_FAULT = 0x0002
STATUS_FLAG_OVERRUN = 0x0004


def crc16_ccitt_false(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (check value 0x29B1 for b"123456789")."""
    return binascii.crc_hqx(data, 0xFFFF)


@dataclass(frozen=True, slots=True)
class TriggerMessage:
    """One shutter trigger: controller time in microseconds, frame kind, exposure."""

    seq: int
    t_us: int
    kind: str  # "visual" | "profile"
    exposure_us: int


@dataclass(frozen=True, slots=True)
class StatusMessage:
    seq: int
    t_us: int
    triggers_fired: int
    flags: int


@dataclass(frozen=True, slots=True)
class ConfigMessage:
    seq: int
    pair_rate_hz: float
    exposure_us: int


Message = TriggerMessage | StatusMessage | ConfigMessage


def encode_frame(msg_type: int, seq: int, payload: bytes, version: int = VERSION) -> bytes:
    """One wire frame: sync, header, payload, CRC."""
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"trigger protocol: payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    body = HEADER.pack(version, seq & 0xFFFF, msg_type, len(payload)) + payload
    return SYNC + body + struct.pack("<H", crc16_ccitt_false(body))


def encode_trigger(seq: int, t_us: int, kind: str, exposure_us: int) -> bytes:
    return encode_frame(MSG_TRIGGER, seq, TRIGGER_PAYLOAD.pack(t_us, KIND_CODES[kind], exposure_us))


def encode_status(seq: int, t_us: int, triggers_fired: int, flags: int = 0) -> bytes:
    return encode_frame(MSG_STATUS, seq, STATUS_PAYLOAD.pack(t_us, triggers_fired & 0xFFFFFFFF, flags))


def encode_config(seq: int, pair_rate_hz: float, exposure_us: int) -> bytes:
    return encode_frame(MSG_CONFIG, seq, CONFIG_PAYLOAD.pack(round(pair_rate_hz * 1000.0), exposure_us))


def encode(msg: Message) -> bytes:
    if isinstance(msg, TriggerMessage):
        return encode_trigger(msg.seq, msg.t_us, msg.kind, msg.exposure_us)
    if isinstance(msg, StatusMessage):
        return encode_status(msg.seq, msg.t_us, msg.triggers_fired, msg.flags)
    return encode_config(msg.seq, msg.pair_rate_hz, msg.exposure_us)


@dataclass
class ParserStats:
    frames_ok: int = 0
    bytes_discarded: int = 0  # garbage skipped while searching for a sync word
    crc_errors: int = 0
    bad_headers: int = 0  # wrong version, unknown type or impossible length
    seq_gaps: int = 0  # number of gap events
    frames_lost: int = 0  # frames missing according to the sequence numbers
    unknown_types: int = 0
    last_gap: tuple[int, int] | None = None  # (expected seq, received seq)

    def as_dict(self) -> dict:
        return dict(self.__dict__)


_PAYLOAD_LEN = {MSG_TRIGGER: TRIGGER_PAYLOAD.size, MSG_STATUS: STATUS_PAYLOAD.size, MSG_CONFIG: CONFIG_PAYLOAD.size}


class StreamParser:
    """Incremental decoder of the trigger protocol.

    ``feed(chunk)`` returns the messages completed by ``chunk``. Sequence numbers are
    tracked per direction of the stream (one parser per direction); a gap of ``n`` frames
    adds ``n`` to ``stats.frames_lost`` (modulo 2**16). A repeated sequence number (the
    controller rebooted or the frame was duplicated) restarts the tracking without counting
    a gap of 65535.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._expected_seq: int | None = None
        self.stats = ParserStats()

    def feed(self, chunk: bytes) -> list[Message]:
        buf = self._buf
        buf += chunk
        out: list[Message] = []
        pos = 0
        n = len(buf)
        while True:
            i = buf.find(SYNC, pos)
            if i < 0:
                # keep a trailing 0xA5: it may be the first half of a sync word
                keep = 1 if n > pos and buf[n - 1] == SYNC[0] else 0
                self.stats.bytes_discarded += n - pos - keep
                pos = n - keep
                break
            self.stats.bytes_discarded += i - pos
            pos = i
            if n - pos < HEADER_LEN:
                break
            version, seq, mtype, length = HEADER.unpack_from(buf, pos + len(SYNC))
            expected_len = _PAYLOAD_LEN.get(mtype)
            if version != VERSION or length > MAX_PAYLOAD or (expected_len is not None and length != expected_len):
                self.stats.bad_headers += 1
                self.stats.bytes_discarded += 1
                pos += 1
                continue
            end = pos + HEADER_LEN + length + CRC_LEN
            if n < end:
                break
            body = bytes(buf[pos + len(SYNC) : end - CRC_LEN])
            (crc,) = struct.unpack_from("<H", buf, end - CRC_LEN)
            if crc != crc16_ccitt_false(body):
                self.stats.crc_errors += 1
                self.stats.bytes_discarded += 1
                pos += 1  # a false sync or a corrupted frame: resync one byte later
                continue
            pos = end
            self.stats.frames_ok += 1
            self._track_seq(seq)
            payload = body[HEADER.size :]
            if mtype == MSG_TRIGGER:
                t_us, kind, exposure = TRIGGER_PAYLOAD.unpack(payload)
                if kind not in KIND_NAMES:
                    self.stats.bad_headers += 1
                    continue
                out.append(TriggerMessage(seq, t_us, KIND_NAMES[kind], exposure))
            elif mtype == MSG_STATUS:
                out.append(StatusMessage(seq, *STATUS_PAYLOAD.unpack(payload)))
            elif mtype == MSG_CONFIG:
                rate_mhz, exposure = CONFIG_PAYLOAD.unpack(payload)
                out.append(ConfigMessage(seq, rate_mhz / 1000.0, exposure))
            else:
                self.stats.unknown_types += 1
        del buf[:pos]
        return out

    def _track_seq(self, seq: int) -> None:
        exp = self._expected_seq
        if exp is not None and seq != exp:
            lost = (seq - exp) & 0xFFFF
            if lost != 0xFFFF:  # 0xFFFF = repeat of the previous frame, not a gap
                self.stats.seq_gaps += 1
                self.stats.frames_lost += lost
                self.stats.last_gap = (exp, seq)
        self._expected_seq = (seq + 1) & 0xFFFF
