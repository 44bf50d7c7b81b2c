"""Pure CAN encoder decoders: the same code for live buses and logged frames.

Interface (docs/architecture.md)::

    dec = EncoderDecoder(encoder_cfg)            # pipeodo.core.config.EncoderConfig
    reading = dec.decode(frame)                  # pipeodo.core.types.CanFrame -> EncoderReading | None
    dec.stats                                    # DecoderStats: counters, see below
    unwrapped = unwrap_ticks(prev_unwrapped, raw, bits)

``decode`` returns ``None`` for a frame not addressed to this encoder (other id, error or
remote frame) and for a frame with the right id whose payload cannot be decoded (too
short, NaN/inf float); the latter is counted in ``stats.garbage`` and logged once per
kind, never raised, because one bad frame on a field bus must not stop a run.

Protocols (``encoder_cfg.protocol``):

* ``cia406`` -- CANopen CiA 406 position PDO on COB-ID ``encoder_cfg.cob_id`` (TPDO1 =
  0x180 + node_id unless ``pdo_cob_id`` is set): position value as an *unsigned*
  ``bits``-bit little-endian integer at ``byte_offset``. ``ticks`` is that raw value
  (it wraps at ``2**bits``); ``velocity_ticks_s`` is None.
* ``odrive`` -- ODrive "Get_Encoder_Estimates" (cmd 0x009, standard id
  ``node_id << 5 | 0x009``): little-endian float32 ``pos_estimate`` [turns] at byte 0 and
  ``vel_estimate`` [turns/s] at byte 4. ``ticks = round(pos * counts_per_turn) mod 2**32``
  (bits = 32, so the same unwrapping applies), ``velocity_ticks_s = vel * counts_per_turn``.
  float32 carries 24 significant bits: once ``|pos| * counts_per_turn`` exceeds 2**24 ticks
  (4096 turns at 4096 counts, ~770 m on a 3 cm wheel) the position resolution coarsens
  to 2, 4, ... ticks; the decoder reports what was sent, the noise model must allow for it.
* ``dbc`` -- signal ``dbc_signal`` of message ``dbc_message`` in ``dbc_file`` (cantools,
  imported lazily). ``ticks`` is the *raw* (unscaled) signal value modulo ``2**length``,
  ``bits`` the signal length; a relative ``dbc_file`` is resolved against ``base_dir``.

Ticks are reported as transmitted: ``encoder_cfg.direction`` and ``metres_per_tick`` are
applied by the consumer (the estimator), not here.

Missing frames: frames are expected at ``encoder_cfg.rate_hz``; a gap longer than 1.5
periods counts ``round(gap * rate) - 1`` frames in ``stats.missing``. A time that goes
backwards counts in ``stats.reordered``.
"""

from __future__ import annotations

import logging
import math
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeodo.core.config import EncoderConfig
from pipeodo.core.errors import ConfigError
from pipeodo.core.types import CanFrame, EncoderReading

log = logging.getLogger(__name__)

ODRIVE_GET_ENCODER_ESTIMATES = 0x009


def unwrap_ticks(prev_unwrapped: int | None, raw: int, bits: int) -> int:
    """Continue an unwrapped counter with a new raw reading of a ``bits``-bit counter.

    The step from ``prev_unwrapped`` to the returned value is the shortest one modulo
    ``2**bits`` (in ``[-2**(bits-1), 2**(bits-1))``), so a counter that wraps from
    ``2**bits - 1`` to 0 continues at ``2**bits``, and one that runs backwards through 0
    goes negative. ``prev_unwrapped=None`` starts the count at ``raw``.
    Python ints are unbounded: the result never overflows.
    """
    if prev_unwrapped is None:
        return int(raw)
    mod = 1 << bits
    half = mod >> 1
    delta = (int(raw) - int(prev_unwrapped) + half) % mod - half
    return int(prev_unwrapped) + delta


class TickUnwrapper:
    """Stateful :func:`unwrap_ticks` for one encoder: ``push(reading) -> unwrapped ticks``."""

    def __init__(self) -> None:
        self.value: int | None = None

    def push(self, reading: EncoderReading) -> int:
        self.value = unwrap_ticks(self.value, reading.ticks, reading.bits)
        return self.value


@dataclass
class DecoderStats:
    """Counters of one decoder (read them, do not write them)."""

    seen: int = 0  # frames offered to decode()
    decoded: int = 0  # EncoderReadings returned
    ignored: int = 0  # other id / error / remote frames (not addressed to this encoder)
    garbage: int = 0  # right id, undecodable payload
    missing: int = 0  # frames estimated lost from gaps in the expected rate
    reordered: int = 0  # frames whose time went backwards
    last_t_ns: int | None = None

    def as_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in ("seen", "decoded", "ignored", "garbage", "missing", "reordered")}


class EncoderDecoder:
    """Decode the CAN frames of one encoder of the robot description (see module docstring)."""

    def __init__(self, encoder_cfg: EncoderConfig, base_dir: str | Path | None = None) -> None:
        self.cfg = encoder_cfg
        self.stats = DecoderStats()
        self._warned: set[str] = set()
        self._period_ns = 1e9 / encoder_cfg.rate_hz
        proto = encoder_cfg.protocol
        if proto == "cia406":
            self.arbitration_id = encoder_cfg.cob_id
            self.is_extended = False
            self.bits = encoder_cfg.bits
            self._nbytes = encoder_cfg.bits // 8
            self._end = encoder_cfg.byte_offset + self._nbytes
            if self._end > 8:
                raise ConfigError(
                    f"encoder '{encoder_cfg.name}': byte_offset {encoder_cfg.byte_offset} + {self._nbytes} bytes "
                    f"of a {encoder_cfg.bits}-bit position exceeds the 8-byte CAN payload"
                )
            self._decode = self._decode_cia406
        elif proto == "odrive":
            self.arbitration_id = encoder_cfg.cob_id
            self.is_extended = False
            self.bits = 32
            self._decode = self._decode_odrive
        elif proto == "dbc":
            self._setup_dbc(base_dir)
            self._decode = self._decode_dbc
        else:  # pragma: no cover - pydantic restricts the literal
            raise ConfigError(f"encoder '{encoder_cfg.name}': unknown protocol {proto!r}")

    # -- public -----------------------------------------------------------------------
    def accepts(self, frame: CanFrame) -> bool:
        """True if the frame is addressed to this encoder (id and frame type)."""
        return (
            frame.arbitration_id == self.arbitration_id
            and bool(frame.is_extended) == self.is_extended
            and not frame.is_error
            and not frame.is_remote
        )

    def decode(self, frame: CanFrame) -> EncoderReading | None:
        self.stats.seen += 1
        if not self.accepts(frame):
            self.stats.ignored += 1
            return None
        try:
            out = self._decode(frame)
        except Exception as exc:  # garbage payload must never stop a run
            out = None
            self._garbage("undecodable", f"{type(exc).__name__}: {exc}", frame)
        if out is None:
            return None
        self._track_time(frame.t_ns)
        self.stats.decoded += 1
        return out

    # -- protocol decoders ------------------------------------------------------------
    def _decode_cia406(self, frame: CanFrame) -> EncoderReading | None:
        data = frame.data
        if len(data) < self._end:
            self._garbage("short", f"payload of {len(data)} bytes, expected at least {self._end}", frame)
            return None
        raw = int.from_bytes(data[self.cfg.byte_offset : self._end], "little", signed=False)
        return EncoderReading(
            t_ns=int(frame.t_ns), ticks=raw, bits=self.bits, velocity_ticks_s=None, source=self.cfg.name
        )

    def _decode_odrive(self, frame: CanFrame) -> EncoderReading | None:
        data = frame.data
        if len(data) < 8:
            self._garbage("short", f"payload of {len(data)} bytes, expected 8 (2 x float32)", frame)
            return None
        pos_turns, vel_turns_s = struct.unpack_from("<ff", data, 0)
        if not (math.isfinite(pos_turns) and math.isfinite(vel_turns_s)):
            self._garbage("nonfinite", f"pos={pos_turns!r} vel={vel_turns_s!r}", frame)
            return None
        cpt = self.cfg.counts_per_turn
        ticks = int(round(pos_turns * cpt)) % (1 << 32)
        return EncoderReading(
            t_ns=int(frame.t_ns), ticks=ticks, bits=32, velocity_ticks_s=float(vel_turns_s) * cpt, source=self.cfg.name
        )

    def _setup_dbc(self, base_dir: str | Path | None) -> None:
        cfg = self.cfg
        path = Path(cfg.dbc_file)  # type: ignore[arg-type]
        if not path.is_absolute() and base_dir is not None:
            path = Path(base_dir) / path
        if not path.is_file():
            raise ConfigError(f"encoder '{cfg.name}': dbc_file {str(path)!r} not found")
        import cantools  # lazy: only DBC encoders need it

        try:
            db = cantools.database.load_file(str(path))
        except Exception as exc:
            raise ConfigError(f"encoder '{cfg.name}': dbc_file {str(path)!r} cannot be parsed: {exc}") from None
        try:
            msg = db.get_message_by_name(cfg.dbc_message)
        except KeyError:
            names = sorted(m.name for m in db.messages)
            raise ConfigError(
                f"encoder '{cfg.name}': message {cfg.dbc_message!r} not in {path} (has {names})"
            ) from None
        try:
            sig = msg.get_signal_by_name(cfg.dbc_signal)
        except KeyError:
            names = sorted(s.name for s in msg.signals)
            raise ConfigError(
                f"encoder '{cfg.name}': signal {cfg.dbc_signal!r} not in message "
                f"{cfg.dbc_message!r} of {path} (has {names})"
            ) from None
        self._dbc_msg = msg
        self._dbc_sig = sig
        self.arbitration_id = msg.frame_id
        self.is_extended = bool(msg.is_extended_frame)
        self.bits = int(sig.length)

    def _decode_dbc(self, frame: CanFrame) -> EncoderReading | None:
        if len(frame.data) < self._dbc_msg.length:
            self._garbage("short", f"payload of {len(frame.data)} bytes, expected {self._dbc_msg.length}", frame)
            return None
        values = self._dbc_msg.decode(frame.data, decode_choices=False, scaling=False)
        raw = int(values[self.cfg.dbc_signal]) % (1 << self.bits)
        return EncoderReading(
            t_ns=int(frame.t_ns), ticks=raw, bits=self.bits, velocity_ticks_s=None, source=self.cfg.name
        )

    # -- bookkeeping --------------------------------------------------------------------
    def _garbage(self, kind: str, detail: str, frame: CanFrame) -> None:
        self.stats.garbage += 1
        if kind not in self._warned:
            self._warned.add(kind)
            log.warning(
                "encoder '%s' (CAN id 0x%X): garbage frame at t=%d ns: %s (further '%s' frames counted silently)",
                self.cfg.name, frame.arbitration_id, frame.t_ns, detail, kind,
            )

    def _track_time(self, t_ns: int) -> None:
        last = self.stats.last_t_ns
        if last is not None:
            dt = t_ns - last
            if dt < 0:
                self.stats.reordered += 1
                return
            if dt > 1.5 * self._period_ns:
                self.stats.missing += max(0, int(round(dt / self._period_ns)) - 1)
        self.stats.last_t_ns = int(t_ns)
