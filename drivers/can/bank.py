"""The robot's CAN encoders as one bank, and the distance their readings give.

``DecoderBank(encoders)`` holds one :class:`~drivers.can.decode.EncoderDecoder` per encoder of the
robot description and the arbitration-id table that routes a frame to the decoders addressed by
it (several encoders may share one id, e.g. two signals of one DBC message)::

    bank = DecoderBank(robot.encoders)
    for reading in bank.decode(frame):       # CanFrame -> [EncoderReading, ...] (often none)
        ...
    bank.stats()                             # {encoder name: DecoderStats.as_dict()}

A frame whose id no encoder uses is not offered to any decoder (so it is not counted in their
``seen``/``ignored``), as the replay always did.

``EncoderOdometer(encoders)`` turns readings into distance: per encoder the unwrapped tick count
(:func:`~drivers.can.decode.unwrap_ticks`) since its first reading, in metres
(``metres_per_tick``, signed by ``direction``), and the path length of the run as the field check
reports it (the tether if there is one, else the mean of the wheels, each ``|last - first|``).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path

from drivers.can.decode import EncoderDecoder, unwrap_ticks
from pipeodo.core.config import EncoderConfig
from pipeodo.core.types import CanFrame, EncoderReading


class DecoderBank:
    """Every encoder decoder of a robot behind one arbitration-id table."""

    def __init__(self, encoders: Iterable[EncoderConfig], base_dir: str | Path | None = None) -> None:
        self.decoders = [EncoderDecoder(e, base_dir) for e in encoders]
        self._by_id: dict[tuple[int, bool], list[EncoderDecoder]] = {}
        for d in self.decoders:
            self._by_id.setdefault((d.arbitration_id, d.is_extended), []).append(d)

    def addressed(self, frame: CanFrame) -> Sequence[EncoderDecoder]:
        """The decoders the frame's (arbitration id, extended flag) belongs to (maybe none)."""
        return self._by_id.get((frame.arbitration_id, bool(frame.is_extended)), ())

    def decode(self, frame: CanFrame) -> list[EncoderReading]:
        """The readings in one frame, in the order of the robot's encoder list."""
        out = []
        for d in self.addressed(frame):
            r = d.decode(frame)
            if r is not None:
                out.append(r)
        return out

    def stats(self) -> dict[str, dict]:
        """Per encoder name: the decoder's counters (:class:`~drivers.can.decode.DecoderStats`)."""
        return {d.cfg.name: d.stats.as_dict() for d in self.decoders}


class EncoderOdometer:
    """Distance from encoder readings (see the module docstring); readings of encoders it does not
    know are ignored."""

    def __init__(self, encoders: Iterable[EncoderConfig]) -> None:
        self.encoders = {e.name: e for e in encoders}
        self.first: dict[str, int] = {}
        self.last: dict[str, int] = {}

    def push(self, reading: EncoderReading) -> float | None:
        """Take one reading; its encoder's signed distance (m) since that encoder's first reading,
        or None for a reading of an unknown encoder."""
        name = reading.source
        if name not in self.encoders:
            return None
        ticks = unwrap_ticks(self.last.get(name), int(reading.ticks), int(reading.bits))
        self.last[name] = ticks
        self.first.setdefault(name, ticks)
        return self.distance_m(name)

    def distance_m(self, name: str) -> float | None:
        """Signed distance (m, ``direction`` applied) of one encoder since its first reading."""
        if name not in self.last:
            return None
        cfg = self.encoders[name]
        return (self.last[name] - self.first[name]) * cfg.direction * cfg.metres_per_tick

    def path_length_m(self) -> float | None:
        """The run's distance: the tether's ``|last - first|`` if a tether reported, else the mean
        over the wheels that did (None before any reading)."""
        dist = {n: abs(self.last[n] - self.first[n]) * self.encoders[n].metres_per_tick for n in self.last}
        if not dist:
            return None
        tethers = [d for n, d in dist.items() if self.encoders[n].kind == "tether"]
        vals = tethers or list(dist.values())
        return float(sum(vals) / len(vals))
