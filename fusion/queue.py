"""Time-ordered measurement queue with rewind and replay for late measurements.

Measurements other than IMU samples wait in a heap ordered by ``(t_ns, kind, source)`` (a key
that does not depend on arrival order, so a shuffled stream gives the same sequence). They are
applied once the IMU covers their time. After each application the estimator stores a
snapshot (state, covariance, model states, health, output lengths) together with the length
of the applied-history. A measurement that arrives later than the current filter time but
within ``max_lag_s`` rewinds to the newest snapshot strictly before it: the history applied
after that snapshot goes back into the heap and is replayed with the late one. Older than the
lag: rejected as ``too_late``. An exact repeat of an applied or waiting key is a duplicate.
"""

from __future__ import annotations

import heapq
from collections import deque


class MeasurementQueue:
    def __init__(self, max_lag_ns: int):
        self.max_lag_ns = int(max_lag_ns)
        self._heap: list = []
        self._history: deque = deque()  # (key, item) applied, in order
        self._hist_base = 0  # global index of _history[0]
        self._snaps: deque = deque()  # (t_ns, hist_index, snapshot)
        self._keys: set = set()

    # -- pending ---------------------------------------------------------------------------
    def push(self, key: tuple, item) -> bool:
        """Queue an item; False if the same key is already waiting or applied (duplicate)."""
        if key in self._keys:
            return False
        self._keys.add(key)
        heapq.heappush(self._heap, (key, item))
        return True

    def peek_time(self) -> int | None:
        """Stamp (ns) of the next item to come out, None if nothing waits."""
        return self._heap[0][0][0] if self._heap else None

    def has_due(self, limit_ns: int | None) -> bool:
        """True if an item waits with a stamp at or before ``limit_ns`` (None: any item)."""
        h = self._heap
        return bool(h) and (limit_ns is None or h[0][0][0] <= limit_ns)

    def pop(self):
        key, item = heapq.heappop(self._heap)
        self._history.append((key, item))
        return key, item

    def __len__(self) -> int:
        return len(self._heap)

    def pending(self):
        """The waiting (key, item) pairs, in no particular order (read-only use)."""
        return iter(self._heap)

    # -- snapshots -------------------------------------------------------------------------
    def save(self, t_ns: int, snapshot) -> None:
        self._snaps.append((int(t_ns), self._hist_base + len(self._history), snapshot))

    def rewind(self, t_ns: int):
        """Newest snapshot strictly before t_ns, with the history after it re-queued; None if gone."""
        while self._snaps and self._snaps[-1][0] >= t_ns:
            self._snaps.pop()
        if not self._snaps:
            return None
        _, hidx, snap = self._snaps[-1]
        keep = hidx - self._hist_base
        while len(self._history) > keep:
            key, item = self._history.pop()
            heapq.heappush(self._heap, (key, item))
        return snap

    def map_snapshots(self, fn) -> None:
        """Replace every saved snapshot by ``fn(snapshot)`` (e.g. to shift record indices)."""
        self._snaps = type(self._snaps)((t, h, fn(snap)) for t, h, snap in self._snaps)

    def oldest_snapshot_ns(self) -> int | None:
        return self._snaps[0][0] if self._snaps else None

    def prune(self, t_now_ns: int) -> None:
        """Forget snapshots (and history) that no measurement within the lag can need."""
        horizon = t_now_ns - self.max_lag_ns
        while len(self._snaps) > 1 and self._snaps[1][0] < horizon:
            self._snaps.popleft()
        if self._snaps:
            keep_from = self._snaps[0][1]
            while self._hist_base < keep_from and self._history:
                key, _ = self._history.popleft()
                self._keys.discard(key)
                self._hist_base += 1

    def is_known(self, key) -> bool:
        return key in self._keys

    def clear(self) -> None:
        """Drop snapshots and history (after a re-anchor nothing before it can be replayed)."""
        self._snaps.clear()
        for key, _ in self._history:
            self._keys.discard(key)
        self._hist_base += len(self._history)
        self._history.clear()

    def snapshots(self):
        """The saved (t_ns, history index, snapshot) triples, oldest first (read-only use)."""
        return self._snaps
