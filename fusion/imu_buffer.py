"""The IMU sample buffer: preallocated time / gyro / accelerometer arrays, kept in time order.

One shift implementation serves the three ways the buffer changes shape: a late sample inserted
in the middle, old samples dropped at the front (compaction, or a static initialisation window
that slides), and growth (doubling) when no sample can go. Times are float64 seconds since the
estimator's first measurement.
"""

from __future__ import annotations

import numpy as np

DUPLICATE_STAMP_S = 1e-10  # a late sample this close to a buffered one is the same sample


class ImuBuffer:
    """Samples ``t[:n]`` (s), ``g[:n]`` (rad/s, B) and ``a[:n]`` (m/s^2, B), sorted by time."""

    def __init__(self, capacity: int = 1 << 14):
        self.t = np.empty(capacity)
        self.g = np.empty((capacity, 3))
        self.a = np.empty((capacity, 3))
        self.n = 0

    def __len__(self) -> int:
        return self.n

    @property
    def capacity(self) -> int:
        return self.t.shape[0]

    @property
    def full(self) -> bool:
        return self.n == self.t.shape[0]

    def append(self, t: float, g0: float, g1: float, g2: float, a0: float, a1: float, a2: float) -> int:
        """Store a sample after the last one (capacity must allow: see :meth:`full`); its index."""
        n = self.n
        self.t[n] = t
        self.g[n] = (g0, g1, g2)
        self.a[n] = (a0, a1, a2)
        self.n = n + 1
        return n

    def position(self, t: float) -> int:
        """Index where a sample at t goes (first buffered sample at or after t)."""
        return int(np.searchsorted(self.t[: self.n], t))

    def has_stamp_at(self, i: int, t: float) -> bool:
        return i < self.n and abs(self.t[i] - t) < DUPLICATE_STAMP_S

    def insert(self, i: int, t: float, g0: float, g1: float, g2: float, a0: float, a1: float, a2: float) -> None:
        """Store a late sample at index i (from :meth:`position`), shifting the later ones back."""
        n = self.n
        self._move(i, n, i + 1)
        self.t[i] = t
        self.g[i] = (g0, g1, g2)
        self.a[i] = (a0, a1, a2)
        self.n = n + 1

    def drop_front(self, count: int) -> None:
        """Forget the ``count`` oldest samples."""
        n = self.n
        self._move(count, n, 0)
        self.n = n - count

    def grow(self) -> None:
        """Double the capacity (the samples are kept)."""
        n = self.n
        cap = 2 * self.t.shape[0]
        t, g, a = np.empty(cap), np.empty((cap, 3)), np.empty((cap, 3))
        t[:n], g[:n], a[:n] = self.t[:n], self.g[:n], self.a[:n]
        self.t, self.g, self.a = t, g, a

    def _move(self, i0: int, i1: int, dst: int) -> None:
        """Copy samples [i0, i1) to start at index dst (overlapping ranges allowed)."""
        j1 = dst + (i1 - i0)
        self.t[dst:j1] = self.t[i0:i1].copy()
        self.g[dst:j1] = self.g[i0:i1].copy()
        self.a[dst:j1] = self.a[i0:i1].copy()
