"""CAN log files (candump ``-L``, Vector ASC, Vector BLF) <-> :class:`pipeodo.core.types.CanFrame`.

Interface::

    for frame in read_can_log(path):          # format from the suffix: .log / .asc / .blf
        ...                                   # CanFrame, t_ns = absolute time in int64 ns
    n = write_can_log(path, frames)           # same suffixes; returns frames written

ASC and BLF go through python-can's readers and writers (imported lazily). ASC files are read with
absolute times (``relative_timestamp=False``: the ``date`` header plus the offsets), so a
log keeps its wall-clock stamps and lines up with the other sensors of a run. Error frames
are carried through as ``CanFrame(is_error=True)``. A missing file, an unknown suffix or a
corrupt file raise :class:`pipeodo.core.errors.LogError` naming the file.

candump files are parsed and written here (the format is one line per frame,
``(seconds.micros) channel ID#HEX`` / ``ID#R`` for remote frames, 3 hex digits for a standard
id, 8 for an extended one, error frames as an 8-digit id carrying ``CAN_ERR_FLAG`` 0x20000000
plus the error class, as can-utils' ``candump -L`` writes them); python-can's own candump reader
drops the error class (it keeps only frames with the bus-error bit as errors and masks the
flag off the others), which would turn a logged bus-off into a data frame with id 0x040.

Precision: candump stamps microseconds; ASC offsets are microseconds but the absolute start
in its ``Begin Triggerblock`` header is only milliseconds (and local time), so ASC frames keep
their spacing to 1 us and their absolute time to 1 ms;
BLF nanoseconds (python-can uses the 10 us flag on write; see ``write_can_log``).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from pipeodo.core.errors import LogError
from pipeodo.core.types import CanFrame

log = logging.getLogger(__name__)

FORMATS = {".log": "candump", ".asc": "asc", ".blf": "blf"}


def _format_of(path: Path) -> str:
    fmt = FORMATS.get(path.suffix.lower())
    if fmt is None:
        raise LogError(f"{path}: unknown CAN log format '{path.suffix}' (expected one of {sorted(FORMATS)})")
    return fmt


CAN_ERR_FLAG = 0x20000000
CAN_ERR_MASK = 0x1FFFFFFF


def parse_candump_line(line: str) -> CanFrame | None:
    """One ``candump -L`` line as a CanFrame; None for a blank or comment line.

    Raises ValueError for a malformed line (the reader turns it into a LogError with the line number).
    """
    line = line.strip()
    if not line or line.startswith("#"):
        return None
    parts = line.split()
    if len(parts) < 3 or not (parts[0].startswith("(") and parts[0].endswith(")")):
        raise ValueError(f"expected '(seconds) channel ID#DATA', got {line!r}")
    sec_s, _, frac_s = parts[0][1:-1].partition(".")
    t_ns = int(sec_s) * 1_000_000_000 + int((frac_s + "000000000")[:9] or 0)
    id_s, sep, data_s = parts[2].partition("#")
    if not sep:
        raise ValueError(f"no '#' between id and data in {parts[2]!r}")
    can_id = int(id_s, 16)
    if data_s.startswith("#"):  # CAN FD: '##<flags><data>'
        data_s = data_s[2:]
    is_remote = data_s[:1] in ("R", "r")
    data = b"" if is_remote else bytes.fromhex(data_s)
    is_error = len(id_s) == 8 and bool(can_id & CAN_ERR_FLAG)
    return CanFrame(
        t_ns=t_ns,
        arbitration_id=can_id & CAN_ERR_MASK,
        data=data,
        is_extended=len(id_s) > 3 and not is_error,
        is_error=is_error,
        is_remote=is_remote,
    )


def format_candump_line(frame: CanFrame, channel: str = "can0") -> str:
    """A CanFrame as one ``candump -L`` line (without newline)."""
    sec, ns = divmod(int(frame.t_ns), 1_000_000_000)
    stamp = f"({sec}.{ns // 1000:06d})"
    if frame.is_error:
        ident = f"{CAN_ERR_FLAG | (frame.arbitration_id & CAN_ERR_MASK):08X}"
    elif frame.is_extended:
        ident = f"{frame.arbitration_id:08X}"
    else:
        ident = f"{frame.arbitration_id:03X}"
    body = "R" if frame.is_remote else frame.data.hex().upper()
    return f"{stamp} {channel} {ident}#{body}"


def _read_candump(path: Path) -> Iterator[CanFrame]:
    with path.open("r", encoding="ascii", errors="replace") as fh:
        for lineno, line in enumerate(fh, 1):
            try:
                frame = parse_candump_line(line)
            except ValueError as exc:
                raise LogError(f"{path}:{lineno}: not a candump -L line: {exc}") from None
            if frame is not None:
                yield frame


def _open_reader(path: Path, fmt: str) -> Any:
    import can  # lazy: hardware library

    if fmt == "asc":
        return can.io.ASCReader(path, relative_timestamp=False)
    return can.io.BLFReader(path)


def message_to_frame(msg: Any) -> CanFrame:
    """A python-can Message as a CanFrame (t_ns from ``msg.timestamp`` seconds)."""
    return CanFrame(
        t_ns=int(round(float(msg.timestamp) * 1e9)),
        arbitration_id=int(msg.arbitration_id),
        data=bytes(msg.data or b""),
        is_extended=bool(msg.is_extended_id),
        is_error=bool(msg.is_error_frame),
        is_remote=bool(msg.is_remote_frame),
    )


def frame_to_message(frame: CanFrame, channel: Any = None) -> Any:
    """A CanFrame as a python-can Message (for writers and for sending)."""
    import can

    return can.Message(
        timestamp=frame.t_ns / 1e9,
        arbitration_id=frame.arbitration_id,
        data=frame.data,
        is_extended_id=frame.is_extended,
        is_error_frame=frame.is_error,
        is_remote_frame=frame.is_remote,
        dlc=len(frame.data),
        channel=channel,
    )


def read_can_log(path: str | Path) -> Iterator[CanFrame]:
    """Yield the frames of a candump -L (.log), Vector ASC (.asc) or BLF (.blf) file in file order."""
    p = Path(path)
    fmt = _format_of(p)
    if not p.is_file():
        raise LogError(f"{p}: CAN log not found")
    if fmt == "candump":
        yield from _read_candump(p)
        return
    try:
        reader = _open_reader(p, fmt)
    except Exception as exc:
        raise LogError(f"{p}: cannot be opened as a {fmt} CAN log: {exc}") from None
    n = 0
    try:
        for msg in reader:
            n += 1
            yield message_to_frame(msg)
    except LogError:
        raise
    except Exception as exc:
        raise LogError(f"{p}: corrupt {fmt} CAN log after {n} frames: {type(exc).__name__}: {exc}") from None
    finally:
        stop = getattr(reader, "stop", None)
        if stop is not None:
            stop()


def write_can_log(path: str | Path, frames: Iterable[CanFrame], channel: Any = "can0") -> int:
    """Write frames to a .log / .asc / .blf file; return the count.

    ASC and BLF go through python-can's writers; candump lines are formatted here (keeping the
    error class of error frames, which python-can's candump writer replaces by 0x080).
    """
    p = Path(path)
    fmt = _format_of(p)
    if fmt == "candump":
        n = 0
        with p.open("w", encoding="ascii") as fh:
            for frame in frames:
                fh.write(format_candump_line(frame, str(channel)) + "\n")
                n += 1
        return n
    import can

    if fmt == "asc":
        writer = can.io.ASCWriter(p)
        ch = 1
    else:
        writer = can.io.BLFWriter(p)
        ch = 1
    n = 0
    try:
        for frame in frames:
            writer.on_message_received(frame_to_message(frame, channel=ch))
            n += 1
    finally:
        writer.stop()
    return n
