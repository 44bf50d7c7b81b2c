"""Read the trigger controller over a serial port (pyserial) and stamp triggers on the host clock.

:class:`TriggerSource` is an iterable of :class:`TriggerEvent`; the camera source pairs
frames with these events (see :mod:`drivers.camera.opencv_source`). The controller's
microsecond clock is mapped onto the host clock by :class:`PassiveClockSync` from the
receive times of its messages. Garbage, CRC errors and sequence gaps are counted in
:attr:`TriggerSource.stats` (a :class:`~drivers.serial.trigger_protocol.ParserStats`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass

from drivers.serial import trigger_protocol as tp
from drivers.serial.clock_sync import PassiveClockSync
from drivers.serial.port import SerialPortReader, open_serial  # noqa: F401  (open_serial re-exported)

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class TriggerEvent:
    """A shutter trigger on the host clock: exposure starts at ``t_ns`` and lasts ``exposure_ns``."""

    t_ns: int
    kind: str  # "visual" | "profile"
    exposure_ns: int
    seq: int
    t_device_us: int

    @property
    def mid_exposure_ns(self) -> int:
        return self.t_ns + self.exposure_ns // 2


class TriggerSource(SerialPortReader):
    """Trigger events from the controller on ``port`` (or an already open serial object).

    pair_rate_hz / exposure_us: when given, a CONFIG message is sent on start.
    clock: host clock in ns (``time.time_ns`` by default); stamps the receive times.
    """

    name = "trigger"

    def __init__(
        self,
        port: str | object,
        *,
        baudrate: int = 921600,
        clock: Callable[[], int] | None = None,
        pair_rate_hz: float | None = None,
        exposure_us: int = 2000,
        max_skew: float = 200e-6,
        warmup_messages: int = 30,
    ) -> None:
        super().__init__(port, baudrate, 0.05, clock)
        self._parser = tp.StreamParser()
        self._sync = PassiveClockSync(max_skew)
        self._pair_rate_hz = pair_rate_hz
        self._exposure_us = exposure_us
        self.status: tp.StatusMessage | None = None
        self.count = 0
        # The passive sync's first offsets carry the first reads' latency (large on a loaded
        # host): a trigger stamped half a frame late pairs a frame with the wrong kind. Triggers
        # are published once the sync has seen ``warmup_messages`` messages since it (re)started;
        # frames before then stay unpaired (counted by the camera source), never mislabelled.
        self.warmup_messages = warmup_messages
        self.warmup_dropped = 0

    @property
    def stats(self) -> tp.ParserStats:
        return self._parser.stats

    def health(self) -> dict:
        d = self._parser.stats.as_dict()
        d["count"] = self.count
        d["clock_offset_ns"] = self._sync.offset_ns
        d["warmup_dropped"] = self.warmup_dropped
        d["controller_flags"] = self.status.flags if self.status else None
        return d

    def configure(self, pair_rate_hz: float, exposure_us: int) -> None:
        self._ser.write(tp.encode_config(0, pair_rate_hz, exposure_us))
        self._ser.flush()

    def poll(self) -> list[TriggerEvent]:
        """Read what is available (waits up to the port timeout) and return the new events."""
        chunk, t_rx = self._read_chunk()
        if not chunk:
            return []
        out = []
        msgs = self._parser.feed(chunk)
        for m in msgs:
            if isinstance(m, tp.TriggerMessage):
                # all messages of one chunk were received at t_rx at the latest; the passive
                # sync keeps the minimum delay, so the late ones do not bias it
                t_host = self._sync.update(m.t_us * 1000, t_rx)
                if self._sync.samples <= self.warmup_messages:
                    self.warmup_dropped += 1
                    continue
                out.append(TriggerEvent(t_host, m.kind, m.exposure_us * 1000, m.seq, m.t_us))
            elif isinstance(m, tp.StatusMessage):
                self._sync.update(m.t_us * 1000, t_rx)
                if self.status is None or m.flags != self.status.flags:
                    if m.flags:
                        log.warning("trigger controller on %s reports flags 0x%04x", self.port, m.flags)
                self.status = m
        self.count += len(out)
        return out

    def __iter__(self) -> Iterator[TriggerEvent]:
        if self._pair_rate_hz is not None:
            self.configure(self._pair_rate_hz, self._exposure_us)
        while not self._closed.is_set():
            yield from self.poll()
