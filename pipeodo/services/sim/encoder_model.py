"""Encoder over CAN: true wheel (or tether) distance -> raw CAN frames.

The encoding is written here from the protocol specifications, independently of the decoders
in ``drivers/``, so that those are checked against it:

* **CANopen CiA 406 position PDO** (``protocol = "cia406"``): the encoder's TPDO (COB-ID
  ``cob_id``, default TPDO1 = 0x180 + node-ID) maps object 0x6004 "position value", an
  UNSIGNED32 (or ``bits``-wide) counter, transmitted little-endian (CANopen byte order) at
  ``byte_offset``. Unused bytes are zero; the DLC is ``max(4, byte_offset + bits/8)``.
* **ODrive "Get_Encoder_Estimates"** (``protocol = "odrive"``): arbitration ID
  ``node_id << 5 | 0x009``, 8 data bytes = two little-endian IEEE-754 float32,
  ``pos_estimate`` [turns] and ``vel_estimate`` [turns/s]; ticks = turns * counts_per_turn.
  An ODrive counts turns from its power-up position, so the run starts at
  ``(initial_ticks mod counts_per_turn) / counts_per_turn`` turns (a float32 near 2**32 / 4096
  turns would lose centimetres to rounding).
* **DBC** (``protocol = "dbc"``): ``dbc_signal`` of ``dbc_message`` in ``dbc_file``, encoded with
  cantools (imported lazily); the counter is the signal's raw (unscaled) value, wrapped to the
  signal's length.

Counting: the true metres per tick are ``metres_per_tick * (1 + sim.scale_error)`` (see
:class:`pipeodo.core.config.EncoderSimTruth`), so

    ticks = initial_ticks + direction * round(distance / (metres_per_tick * (1 + scale_error)))

wrapped to ``bits``. ``distance`` is the wheel's rolled distance (slip included) for a wheel
encoder and the paid-out path length for a tether. Frames come at ``rate_hz`` with Gaussian
timing jitter (sorted, so never reordered), each dropped with ``sim.frame_drop_probability``; now
and then a SocketCAN-style error frame (protocol error, bit-stuffing) appears on the bus.
"""

from __future__ import annotations

import logging
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeodo.core.config import EncoderConfig
from pipeodo.core.errors import ConfigError
from pipeodo.core.types import CanFrame

log = logging.getLogger(__name__)

# SocketCAN error-frame layout (linux/can/error.h): class in the ID, details in data[0..7]
CAN_ERR_PROT = 0x00000008  # protocol violation
CAN_ERR_PROT_STUFF = 0x04  # data[2]: bit stuffing error
CAN_ERR_PROT_LOC_DATA = 0x0A  # data[3]: in the data field
ODRIVE_CMD_GET_ENCODER_ESTIMATES = 0x009


@dataclass(frozen=True, slots=True)
class EncoderTruth:
    """What the encoder counted at each (transmitted or dropped) frame time."""

    t_ns: np.ndarray  # (M,) int64 frame times
    distance_m: np.ndarray  # (M,) true distance at those times
    ticks_unwrapped: np.ndarray  # (M,) int64 counter before the wrap
    dropped: np.ndarray  # (M,) bool


def encode_cia406(position: int, cfg: EncoderConfig) -> bytes:
    """Payload of a CiA 406 position PDO holding the ``cfg.bits``-bit counter ``position``."""
    nbytes = cfg.bits // 8
    value = int(position) % (1 << cfg.bits)
    dlc = max(4, cfg.byte_offset + nbytes)
    if dlc > 8:
        raise ConfigError(
            f"encoder '{cfg.name}': byte_offset {cfg.byte_offset} + {nbytes} "
            "position bytes exceed the 8-byte CAN payload"
        )
    payload = bytearray(dlc)
    payload[cfg.byte_offset : cfg.byte_offset + nbytes] = value.to_bytes(nbytes, "little", signed=False)
    return bytes(payload)


def encode_odrive(pos_turns: float, vel_turns_s: float) -> bytes:
    """Payload of ODrive Get_Encoder_Estimates: float32 pos [turns], float32 vel [turns/s], little-endian."""
    return struct.pack("<ff", pos_turns, vel_turns_s)


def odrive_arbitration_id(node_id: int, cmd: int = ODRIVE_CMD_GET_ENCODER_ESTIMATES) -> int:
    return (node_id << 5) | cmd


def error_frame(t_ns: int) -> CanFrame:
    data = bytes([0, 0, CAN_ERR_PROT_STUFF, CAN_ERR_PROT_LOC_DATA, 0, 0, 0, 0])
    return CanFrame(t_ns=int(t_ns), arbitration_id=CAN_ERR_PROT, data=data, is_error=True)


class _DbcEncoder:
    def __init__(self, cfg: EncoderConfig):
        import cantools

        path = Path(cfg.dbc_file or "")
        if not path.is_file():
            raise ConfigError(f"encoder '{cfg.name}': dbc_file {str(path)!r} not found")
        db = cantools.database.load_file(str(path))
        try:
            self.msg = db.get_message_by_name(cfg.dbc_message)
        except KeyError:
            names = sorted(m.name for m in db.messages)
            raise ConfigError(f"{path}: no message {cfg.dbc_message!r} (messages: {', '.join(names)})") from None
        sig_names = [s.name for s in self.msg.signals]
        if cfg.dbc_signal not in sig_names:
            raise ConfigError(
                f"{path}: message {cfg.dbc_message!r} has no signal {cfg.dbc_signal!r} "
                f"(signals: {', '.join(sig_names)})"
            )
        self.signal = cfg.dbc_signal
        self.bits = next(s.length for s in self.msg.signals if s.name == cfg.dbc_signal)
        self.others = {s.name: 0 for s in self.msg.signals if s.name != cfg.dbc_signal}

    def encode(self, ticks: int) -> bytes:
        # the counter is the raw (unscaled) signal value, wrapped to the signal's length
        raw = int(ticks) % (1 << self.bits)
        return self.msg.encode({self.signal: raw, **self.others}, scaling=False, strict=False)


class EncoderModel:
    """One simulated CAN encoder (``robot.encoders[i]``); call :meth:`frames` on consecutive chunks.

    The caller passes the truth time grid ``t_s`` (float64 s after ``t0_ns``) and the true distance
    on it; frames fall at ``t0 + k / rate_hz + jitter`` and the distance is interpolated linearly
    onto them (the truth grid is the IMU rate, much finer than the frames). ``jitter_s`` is the
    standard deviation of the frame timing, ``error_frame_probability`` the chance of an error
    frame just before a frame slot.
    """

    def __init__(
        self,
        cfg: EncoderConfig,
        rng: np.random.Generator,
        *,
        t0_ns: int = 0,
        jitter_s: float = 2e-4,
        error_frame_probability: float = 1e-3,
    ):
        self.cfg = cfg
        self.rng = rng
        self.t0_ns = int(t0_ns)
        self.jitter_s = float(jitter_s)
        self.error_frame_probability = float(error_frame_probability)
        self.true_metres_per_tick = cfg.metres_per_tick * (1.0 + cfg.sim.scale_error)
        if self.true_metres_per_tick <= 0:
            raise ConfigError(
                f"encoder '{cfg.name}': sim.scale_error {cfg.sim.scale_error} gives a non-positive metres per tick"
            )
        self.period_s = 1.0 / cfg.rate_hz
        self._next_k = 0
        self._dbc = _DbcEncoder(cfg) if cfg.protocol == "dbc" else None
        self._odrive_turn0 = (cfg.sim.initial_ticks % cfg.counts_per_turn) / cfg.counts_per_turn

    def ticks_for_distance(self, distance_m: np.ndarray) -> np.ndarray:
        """Unwrapped counter values for true distances (the model's counting law)."""
        cfg = self.cfg
        counts = np.round(np.asarray(distance_m, dtype=np.float64) / self.true_metres_per_tick).astype(np.int64)
        return np.int64(cfg.sim.initial_ticks) + cfg.direction * counts

    def frames(
        self, t_s: np.ndarray, distance_m: np.ndarray, t_begin_s: float | None = None, t_end_s: float | None = None
    ) -> tuple[list[CanFrame], EncoderTruth]:
        """Frames whose nominal time ``k / rate_hz`` lies in ``[t_begin_s, t_end_s)``.

        t_s: (N,) float64 seconds after the log start ``t0_ns`` (monotonic), distance_m: (N,) the
        true distance on that grid; it should cover the window (a sample beyond ``t_end_s`` when
        streaming in chunks). The window defaults to ``[t_s[0], t_s[-1]]``; frames already emitted
        by an earlier call are not repeated. Jittered times are clipped into the window, so
        consecutive windows give a time-ordered stream.
        Returns the CAN frames in time order and what was counted at every nominal frame.
        """
        cfg = self.cfg
        t_s = np.asarray(t_s, dtype=np.float64)
        distance_m = np.asarray(distance_m, dtype=np.float64)
        t_begin = float(t_s[0]) if t_begin_s is None else float(t_begin_s)
        t_end = float(t_s[-1]) + 1e-9 if t_end_s is None else float(t_end_s)
        k_first = max(self._next_k, int(np.ceil(t_begin / self.period_s - 1e-9)))
        k_stop = int(np.ceil(t_end / self.period_s - 1e-9))
        k = np.arange(k_first, max(k_first, k_stop), dtype=np.int64)
        self._next_k = max(self._next_k, k_stop)
        m = k.size
        rng = self.rng
        jitter = self.jitter_s * rng.standard_normal(m) if self.jitter_s > 0 else np.zeros(m)
        tf = np.sort(np.clip(k * self.period_s + jitter, t_begin, t_end - 1e-9))
        d = np.interp(tf, t_s, distance_m)
        ticks = self.ticks_for_distance(d)
        dropped = rng.random(m) < cfg.sim.frame_drop_probability
        err = rng.random(m) < self.error_frame_probability
        t_ns = self.t0_ns + np.round(tf * 1e9).astype(np.int64)
        t_begin_ns = self.t0_ns + int(np.ceil(t_begin * 1e9))
        if cfg.protocol == "odrive":
            v = np.gradient(distance_m, t_s) if t_s.size > 1 else np.zeros_like(distance_m)
            vel = np.interp(tf, t_s, v) / self.true_metres_per_tick / cfg.counts_per_turn * cfg.direction
            turns = self._odrive_turn0 + (ticks - cfg.sim.initial_ticks) / cfg.counts_per_turn
        out: list[CanFrame] = []
        for i in np.flatnonzero(~dropped | err):
            ti = int(t_ns[i])
            if err[i]:
                out.append(error_frame(max(ti - 50_000, t_begin_ns)))  # just before the frame slot
            if dropped[i]:
                continue
            if cfg.protocol == "cia406":
                out.append(CanFrame(t_ns=ti, arbitration_id=cfg.cob_id, data=encode_cia406(int(ticks[i]), cfg)))
            elif cfg.protocol == "odrive":
                data = encode_odrive(float(turns[i]), float(vel[i]))
                out.append(CanFrame(t_ns=ti, arbitration_id=cfg.cob_id, data=data))
            else:
                dbc = self._dbc
                assert dbc is not None
                data = dbc.encode(int(ticks[i]))
                out.append(
                    CanFrame(t_ns=ti, arbitration_id=dbc.msg.frame_id, data=data, is_extended=dbc.msg.is_extended_frame)
                )
        return out, EncoderTruth(t_ns, d, ticks, dropped)
