"""The live runner's queues: sources merged in time order, and the FIFOs into the consumer threads.

Never blocking the IMU path: ``put`` never blocks and never refuses a non-droppable source
(IMU, CAN, GPS, truth). Droppable sources (camera, LiDAR) have a cap on the messages they
may have waiting; above it a message is dropped and counted.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, Protocol

from pipeodo.core import types as pt

log = logging.getLogger(__name__)


DROPPABLE_TYPES = (pt.ImageFrame, pt.PointCloud)
# frames waiting for the live estimator: > 10 s of decimated frames at the default front-end rates, and
# ~4 s of the whole camera stream (2 x 30 Hz), which is what waits before the filter has initialised
# and the front-ends have started (every frame is admitted until then; a loaded machine took >1 s)
ADMITTED_CAP = 256


class Source(Protocol):
    """An iterable of measurements that ends when closed (from another thread)."""

    def __iter__(self) -> Iterator: ...

    def close(self) -> None: ...


@dataclass
class SourceSpec:
    """A source and how the runner treats it.

    droppable: may lose messages when the consumers fall behind (camera, LiDAR).
    cap: maximum waiting messages of a droppable source per queue.
    rate_hz: expected rate for the health report (None: not checked).
    health, start: the source's driver counters and start call, if it has them.
    estimator_cap: the cap in the estimator's inbox (None: ``cap``); larger for the frames the live
        estimator admits (:data:`ADMITTED_CAP`).
    """

    name: str
    source: Source
    droppable: bool = False
    cap: int = 8
    rate_hz: float | None = None
    health: Callable[[], dict] | None = None  # the driver's own counters (in the status, per sensor)
    start: Callable[[], None] | None = None  # called when the runner starts
    estimator_cap: int | None = None  # waiting messages in the estimator's inbox (None: cap)


# ---------------------------------------------------------------------------------- queues
class TimeOrderedQueue:
    """Merge the sources into one time-ordered stream.

    A message is released once the host clock has passed its stamp by ``max_lag_ns``
    (every source has delivered what it measured before then). A message stamped before
    the last released one arrives too late: it is still released (never lost) and counted
    in ``late``; droppable sources' late messages are dropped instead.
    """

    def __init__(self, max_lag_ns: int, clock: Callable[[], int], caps: dict[str, int | None]) -> None:
        self.max_lag_ns = int(max_lag_ns)
        self.clock = clock
        self.caps = dict(caps)
        self._heap: list = []
        self._seq = itertools.count()
        self._cond = threading.Condition()
        self.pending = {k: 0 for k in caps}
        self.dropped = {k: 0 for k in caps}
        self.late = {k: 0 for k in caps}
        self.received = {k: 0 for k in caps}
        self.last_released_ns = -(2**62)
        self.closed = False

    def put(self, name: str, msg) -> bool:
        with self._cond:
            self.received[name] = self.received.get(name, 0) + 1
            cap = self.caps.get(name)
            if msg.t_ns < self.last_released_ns:
                self.late[name] = self.late.get(name, 0) + 1
                if cap is not None:
                    self.dropped[name] = self.dropped.get(name, 0) + 1
                    return False
            if cap is not None and self.pending.get(name, 0) >= cap:
                self.dropped[name] = self.dropped.get(name, 0) + 1
                return False
            heapq.heappush(self._heap, (msg.t_ns, next(self._seq), name, msg))
            self.pending[name] = self.pending.get(name, 0) + 1
            self._cond.notify()
            return True

    def __len__(self) -> int:
        return len(self._heap)

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify_all()

    def pop_ready(self, timeout_s: float = 0.05) -> list[tuple[str, Any]]:
        """Messages whose release time has come (everything once closed), in time order."""
        with self._cond:
            deadline = time.monotonic() + timeout_s
            while True:
                watermark = (2**63 - 1) if self.closed else self.clock() - self.max_lag_ns
                if self._heap and self._heap[0][0] <= watermark:
                    break
                left = deadline - time.monotonic()
                if left <= 0 or (self.closed and not self._heap):
                    return []
                self._cond.wait(min(left, 0.01))
            out = []
            heap = self._heap
            while heap and heap[0][0] <= watermark:
                t, _, name, msg = heapq.heappop(heap)
                self.pending[name] -= 1
                out.append((name, msg))
                self.last_released_ns = max(self.last_released_ns, t)
            return out


class Inbox:
    """FIFO into the estimator thread; droppable sources are capped (drop newest, counted)."""

    def __init__(self, caps: dict[str, int | None]) -> None:
        self.caps = dict(caps)
        self._q: deque = deque()
        self._cond = threading.Condition()
        self.pending = {k: 0 for k in caps}
        self.dropped = {k: 0 for k in caps}
        self.closed = False

    def put(self, name: str, msg) -> bool:
        with self._cond:
            cap = self.caps.get(name)
            if cap is not None and self.pending.get(name, 0) >= cap:
                self.dropped[name] = self.dropped.get(name, 0) + 1
                return False
            self._q.append((name, msg))
            self.pending[name] = self.pending.get(name, 0) + 1
            self._cond.notify()
            return True

    def backlog(self) -> int:
        """Messages waiting (the consumer's lag, in messages)."""
        with self._cond:
            return len(self._q)

    def get_all(self, timeout_s: float = 0.05) -> list[tuple[str, Any]]:
        with self._cond:
            if not self._q and not self.closed:
                self._cond.wait(timeout_s)
            out = list(self._q)
            self._q.clear()
            for name, _ in out:
                self.pending[name] -= 1
            return out

    def drain(self, timeout_s: float = 0.05):
        """The consumer thread's loop: yield every message in order, in batches of what is
        queued, until the inbox is closed and empty."""
        while True:
            batch = self.get_all(timeout_s)
            if not batch:
                if self.closed:
                    return
                continue
            for _, msg in batch:
                yield msg

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify_all()
