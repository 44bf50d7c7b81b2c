"""Slip bursts of a wheel-odometry twist (the wheels turn faster than the robot moves).

As for the CAN encoder (:class:`fusion.models.encoder.EncoderModel`): a twist that the chi-square gate
rejects while it reports more forward speed than the filter predicts (by more than 3 sigma of its
forward noise: a twist rejected for a sideways or vertical disagreement is not slip) opens a burst of
``hold_s``.
Unlike the encoder, whose burst readings are fused with an inflated noise, a twist inside a burst is
not fused at all (rejected as ``slip``): at 10 Hz a burst is a handful of messages, and the IMU carries
the speed through it. The first twist after the hold is tested by the gate again (a new rejection
opens the next burst). After ``max_consecutive_rejects`` gate rejections in a row the next twist is
fused with its noise inflated by ``inflation`` regardless of the gate, so that a filter whose velocity
drifted re-locks instead of rejecting forever.
"""

from __future__ import annotations

import numpy as np


class WheelSlip:
    """rate_hz: the twist rate; a rejection within two periods of a burst's end continues that burst."""

    def __init__(self, rate_hz: float, hold_s: float = 1.0, inflation: float = 400.0, max_consecutive_rejects: int = 5):
        self.hold_s = float(hold_s)
        self.k = 3.0
        self.join_s = 2.0 / float(rate_hz)
        self.inflation = float(inflation)
        self.max_rejects = int(max_consecutive_rejects)
        self.slip_until = -np.inf
        self.burst_t0 = -np.inf  # start of the current (or last) burst
        self.consecutive_rejects = 0
        self.bursts = 0

    def snapshot(self) -> tuple:
        return self.slip_until, self.burst_t0, self.consecutive_rejects, self.bursts

    def restore(self, s: tuple) -> None:
        self.slip_until, self.burst_t0, self.consecutive_rejects, self.bursts = s

    def in_slip(self, t: float) -> bool:
        return t < self.slip_until

    @property
    def force_due(self) -> bool:
        """True when the next twist is to be fused regardless of the gate (with inflated noise)."""
        return self.consecutive_rejects >= self.max_rejects

    def after_update(self, t: float, accepted: bool, z_fwd: float, z_hat_fwd: float, sigma_fwd: float) -> bool:
        """Bookkeeping after a gated update (forward component of the twist, in O: reported, predicted
        and its noise sigma); True if this twist opened a new slip burst."""
        if accepted:
            self.consecutive_rejects = 0
            return False
        self.consecutive_rejects += 1
        if abs(z_fwd) - abs(z_hat_fwd) > self.k * sigma_fwd:
            new = t > self.slip_until + self.join_s
            if new:
                self.burst_t0 = t
                self.bursts += 1
            self.slip_until = t + self.hold_s
            return new
        return False
