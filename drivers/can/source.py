"""Live CAN reader: a python-can bus yielding :class:`pipeodo.core.types.CanFrame`.

Interface::

    with CanSource(interface="socketcan", channel="can0") as src:   # or bus=<python-can BusABC>
        for frame in src.frames(stop=threading_event):               # CanFrame, t_ns host clock
            ...
        src.health                                                    # CanHealth
    src.recv(timeout_s=0.1) -> CanFrame | None                        # one frame (None on timeout)

``python-can`` is imported only when a bus is opened here (never at module level). Tests use
python-can's ``"virtual"`` interface.

Time: ``t_ns`` is the receive time on the host clock in int64 ns. With ``timestamps="bus"``
(default) it is the interface's own receive stamp (``Message.timestamp``; SocketCAN gives the
kernel's wall-clock stamp, the virtual bus ``time.time()``), falling back to ``now_ns()`` when
the interface gives none; ``timestamps="host"`` always uses ``now_ns()`` (default
``time.time_ns``, the clock the other pipeodo sources use).

Health: every error frame is yielded (``CanFrame.is_error``, so the recorder logs it) and
classified in :class:`CanHealth` from the SocketCAN error class bits of its id
(``linux/can/error.h``: bus-off 0x040, controller 0x004 with warning/passive flags in
``data[1]``, restarted 0x100, ACK 0x020, protocol 0x008, ...). The bus ``state``
(python-can ``BusState``: ACTIVE / PASSIVE / ERROR = bus-off) is polled every
``state_poll_s`` where the interface reports one; each change is appended to
``health.state_changes`` and logged. A bus-off (either way) sets ``health.bus_off`` until the
controller reports it restarted or active again; nothing is raised, the reader keeps
listening so that an auto-restarting controller recovers by itself.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, Literal

from pipeodo.core.errors import DeviceError
from pipeodo.core.types import CanFrame

log = logging.getLogger(__name__)

# linux/can/error.h
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
CAN_ERR_CRTL_RX_OVERFLOW = 0x01
CAN_ERR_CRTL_TX_OVERFLOW = 0x02
CAN_ERR_CRTL_RX_WARNING = 0x04
CAN_ERR_CRTL_TX_WARNING = 0x08
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
CAN_ERR_CRTL_ACTIVE = 0x40


@dataclass
class CanHealth:
    """What the reader saw on the bus (counters only grow; ``state`` is the latest)."""

    frames: int = 0  # data + remote frames
    error_frames: int = 0
    bus_off_events: int = 0
    restarts: int = 0
    error_passive_events: int = 0
    error_warning_events: int = 0
    rx_overflows: int = 0  # controller lost frames (CAN_ERR_CRTL_RX_OVERFLOW)
    ack_errors: int = 0
    protocol_errors: int = 0
    state: str = "active"  # "active" | "passive" | "bus_off" | "unknown"
    bus_off: bool = False
    state_changes: list[tuple[int, str, str]] = field(default_factory=list)  # (t_ns, old, new)
    last_error_ns: int | None = None
    last_frame_ns: int | None = None

    def as_dict(self) -> dict[str, Any]:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "state_changes"}
        d["state_changes"] = len(self.state_changes)
        return d


def _state_name(state: Any) -> str:
    name = getattr(state, "name", str(state)).lower()
    return {"active": "active", "passive": "passive", "error": "bus_off"}.get(name, "unknown")


def _busabc_state() -> Any:
    try:
        import can
    except ImportError:  # pragma: no cover
        return None
    return can.BusABC.state


class CanSource:
    """Read frames from a live python-can bus (see module docstring)."""

    def __init__(
        self,
        interface: str | None = "socketcan",
        channel: str | int | None = "can0",
        *,
        bitrate: int | None = None,
        bus: Any | None = None,
        can_filters: list[dict] | None = None,
        timestamps: Literal["bus", "host"] = "bus",
        now_ns: Callable[[], int] = time.time_ns,
        state_poll_s: float = 0.5,
        **bus_kwargs: Any,
    ) -> None:
        self.now_ns = now_ns
        self.timestamps = timestamps
        self.state_poll_s = state_poll_s
        self.health = CanHealth()
        self._owns_bus = bus is None
        self.name = f"{interface}:{channel}" if bus is None else str(getattr(bus, "channel_info", "bus"))
        if bus is None:
            import can  # lazy: hardware library

            kwargs = dict(bus_kwargs)
            if bitrate is not None:
                kwargs["bitrate"] = bitrate
            try:
                bus = can.Bus(interface=interface, channel=channel, can_filters=can_filters, **kwargs)
            except Exception as exc:  # python-can raises CanError/OSError/ValueError subtypes
                raise DeviceError(f"CAN bus {interface}:{channel}: cannot be opened: {exc}") from None
        self.bus = bus
        # python-can's BusABC.state always answers ACTIVE; only interfaces that override it
        # (pcan, kvaser, ...) really report the controller state
        base_state = _busabc_state()
        self._reports_state = base_state is None or getattr(type(bus), "state", None) is not base_state
        self._next_state_poll = 0.0
        self._poll_state(force=True)

    # -- context ------------------------------------------------------------------------
    def __enter__(self) -> "CanSource":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        if self.bus is not None and self._owns_bus:
            self.bus.shutdown()
        self.bus = None

    # -- reading ------------------------------------------------------------------------
    def recv(self, timeout_s: float | None = 0.1) -> CanFrame | None:
        """One frame, or None when nothing arrived within ``timeout_s``."""
        if self.bus is None:
            raise DeviceError(f"CAN bus {self.name}: read after close")
        bus = self.bus
        try:
            msg = bus.recv(timeout_s)
        except Exception as exc:
            if self.bus is None:
                raise DeviceError(f"CAN bus {self.name}: closed while receiving") from None
            raise DeviceError(f"CAN bus {self.name}: receive failed: {exc}") from None
        self._poll_state()
        if msg is None:
            return None
        return self._convert(msg)

    def frames(self, stop: Any | None = None, timeout_s: float = 0.1) -> Iterator[CanFrame]:
        """Yield frames until ``stop.is_set()`` (a threading.Event) or the bus is closed."""
        while self.bus is not None and not (stop is not None and stop.is_set()):
            try:
                frame = self.recv(timeout_s)
            except DeviceError:
                if self.bus is None:  # closed from another thread while waiting
                    return
                raise
            if frame is not None:
                yield frame

    def __iter__(self) -> Iterator[CanFrame]:
        return self.frames()

    # -- internals ----------------------------------------------------------------------
    def _convert(self, msg: Any) -> CanFrame:
        ts = getattr(msg, "timestamp", 0.0) or 0.0
        t_ns = int(round(ts * 1e9)) if (self.timestamps == "bus" and ts > 0) else int(self.now_ns())
        frame = CanFrame(
            t_ns=t_ns,
            arbitration_id=int(msg.arbitration_id),
            data=bytes(msg.data or b""),
            is_extended=bool(msg.is_extended_id),
            is_error=bool(msg.is_error_frame),
            is_remote=bool(msg.is_remote_frame),
        )
        if frame.is_error:
            self._classify_error(frame)
        else:
            self.health.frames += 1
            self.health.last_frame_ns = t_ns
        return frame

    def _classify_error(self, frame: CanFrame) -> None:
        h = self.health
        h.error_frames += 1
        h.last_error_ns = frame.t_ns
        cls = frame.arbitration_id
        ctrl = frame.data[1] if len(frame.data) > 1 else 0
        if cls & CAN_ERR_ACK:
            h.ack_errors += 1
        if cls & (CAN_ERR_PROT | CAN_ERR_BUSERROR):
            h.protocol_errors += 1
        if cls & CAN_ERR_CRTL:
            if ctrl & (CAN_ERR_CRTL_RX_OVERFLOW | CAN_ERR_CRTL_TX_OVERFLOW):
                h.rx_overflows += 1
            if ctrl & (CAN_ERR_CRTL_RX_WARNING | CAN_ERR_CRTL_TX_WARNING):
                h.error_warning_events += 1
            if ctrl & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE):
                h.error_passive_events += 1
                self._set_state("passive", frame.t_ns)
            if ctrl & CAN_ERR_CRTL_ACTIVE:
                self._set_state("active", frame.t_ns)
        if cls & CAN_ERR_BUSOFF:
            self._set_state("bus_off", frame.t_ns)
        if cls & CAN_ERR_RESTARTED:
            h.restarts += 1
            self._set_state("active", frame.t_ns)

    def _set_state(self, new: str, t_ns: int) -> None:
        h = self.health
        if new == h.state:
            return
        h.state_changes.append((int(t_ns), h.state, new))
        if new == "bus_off":
            h.bus_off_events += 1
            h.bus_off = True
            log.error("CAN bus %s: bus-off at t=%d ns", self.name, t_ns)
        else:
            if h.bus_off:
                log.warning("CAN bus %s: recovered from bus-off (%s) at t=%d ns", self.name, new, t_ns)
            h.bus_off = False
            log.log(
                logging.WARNING if new == "passive" else logging.INFO,
                "CAN bus %s: state %s -> %s",
                self.name,
                h.state,
                new,
            )
        h.state = new

    def _poll_state(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now < self._next_state_poll:
            return
        self._next_state_poll = now + self.state_poll_s
        if not self._reports_state:
            return
        try:
            state = self.bus.state
        except (NotImplementedError, AttributeError):
            return
        name = _state_name(state)
        if name != "unknown":
            self._set_state(name, int(self.now_ns()))
