"""Gyro axes frozen while the accelerometer goes on (:attr:`fusion.input_checks.ImuInputChecks.frozen_gyro_mask`).

The samples are kept (a 2-s IMU gap would leave the velocity unobserved by the IMU for 2 s); the frozen
axes read the mean rate of the last :data:`FREEZE_HOLD_S` before the freeze was seen (a crawler's roll
and turn rates are steady; the frozen value itself is one sample of the vibration: holding it turned a
2-s freeze into a 30-deg heading error in the simulator), and the attitude about those axes becomes
uncertain at :data:`FREEZE_TURN_Q` per second, so that the speed sensors, the crawler constraints and
gravity take the attitude back. A rewind across a freeze keeps the narrower P (the widening is applied
as the samples arrive and is not replayed).
"""

from __future__ import annotations

import numpy as np

FREEZE_HOLD_S = 0.5  # frozen gyro axes read the mean rate of this long before the freeze was seen
# how far the rate of frozen gyro axes may wander from the held mean: sigma_w ~ 0.1 rad/s over a typical
# 2-s freeze (issue #13's 1.3-2.8 s), i.e. sigma_theta ~ 0.2 rad, as a random walk of 0.1^2 * 2 rad^2/s
FREEZE_TURN_Q = 0.02


class FrozenGyroHold:
    """R_BI: the IMU's mounting rotation (None: identity); the held rate is kept in I's axes."""

    def __init__(self, R_BI: np.ndarray | None):
        self.R_BI = R_BI
        self.hold_I: np.ndarray | None = None

    def reset(self) -> None:
        """The gyro speaks again: the next freeze holds its own mean."""
        self.hold_I = None

    def apply(self, vals: tuple, mask: int, buffer, P: np.ndarray, theta: slice, dt: float) -> tuple:
        """The raw sample ``vals`` (gyro xyz, accel xyz in I) with the axes of ``mask`` held; widens P's
        attitude block (``theta``) in place for one sample of ``dt`` s. ``buffer``: the IMU buffer (B's
        axes) the held mean is taken from."""
        if self.hold_I is None:
            b = buffer
            i0 = int(np.searchsorted(b.t[:b.n], b.t[b.n - 1] - FREEZE_HOLD_S)) if b.n else 0
            w_B = b.g[i0:b.n].mean(axis=0) if b.n > i0 else np.zeros(3)
            self.hold_I = self.R_BI.T @ w_B if self.R_BI is not None else w_B
        sel = np.diag([float(mask >> i & 1) for i in range(3)])
        Q = sel if self.R_BI is None else self.R_BI @ sel @ self.R_BI.T
        P[theta, theta] += Q * (FREEZE_TURN_Q * dt)
        w = self.hold_I
        return tuple(float(w[i]) if mask >> i & 1 else vals[i] for i in range(3)) + tuple(vals[3:])
