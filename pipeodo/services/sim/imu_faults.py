"""IMU channel freezes: the schedule from ``robot.imu.sim`` and its truth for scoring detection.

A freeze holds some channels (``gx gy gz ax ay az``) at their last output: every IMU sample whose time
lies in ``[t_start_s, t_start_s + duration_s)`` repeats, on those channels, the value of the sample
before the freeze (:meth:`pipeodo.services.sim.imu_model.ImuModel.measure` with ``frozen``). The
schedule is the listed ``imu.sim.freezes`` plus random ones: Poisson with ``freezes_per_min``, start
uniform over the log, duration uniform in ``freeze_duration_s``, on ``freeze_channels``.

The truth goes into the log as one JSON message on ``/ground_truth/imu_faults`` at the log's start
(only when there is at least one freeze; no message = no freeze):

    {"channels": ["gx", ...], "freezes": [{"channels": ["gx", "gy", "gz"], "t_start_ns": ..,
      "t_end_ns": .., "first_sample_ns": .., "last_sample_ns": .., "n_samples": ..}, ...]}

``first_sample_ns`` .. ``last_sample_ns`` are the stamps of the frozen samples (inclusive); a freeze
that falls outside the simulated samples is left out.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from pipeodo.core.config import IMU_CHANNELS, ImuSimTruth

TOPIC_IMU_FAULTS = "/ground_truth/imu_faults"
_GROUPS = {"gyro": IMU_CHANNELS[:3], "accel": IMU_CHANNELS[3:], "all": IMU_CHANNELS}


@dataclass(frozen=True, slots=True)
class Freeze:
    """Channels ``mask`` (6,) bool frozen over [t_start_s, t_end_s) (seconds from the log start)."""

    t_start_s: float
    t_end_s: float
    mask: np.ndarray

    @property
    def channels(self) -> list[str]:
        return [c for c, m in zip(IMU_CHANNELS, self.mask) if m]


def channel_mask(channels: str) -> np.ndarray:
    """'gyro' | 'accel' | 'all' | 'gx,az' ... -> (6,) bool over IMU_CHANNELS."""
    names: set[str] = set()
    for item in channels.split(","):
        names.update(_GROUPS.get(item, (item,)))
    return np.array([c in names for c in IMU_CHANNELS])


def freeze_schedule(sim: ImuSimTruth, duration_s: float, rng: np.random.Generator) -> list[Freeze]:
    """The listed freezes and the random ones over [0, duration_s), ordered by start."""
    out = [Freeze(f.t_start_s, f.t_start_s + f.duration_s, channel_mask(f.channels)) for f in sim.freezes]
    if sim.freezes_per_min > 0:
        n = int(rng.poisson(sim.freezes_per_min * duration_s / 60.0))
        t0 = rng.uniform(0.0, duration_s, n)
        dur = rng.uniform(sim.freeze_duration_s[0], sim.freeze_duration_s[1], n)
        mask = channel_mask(sim.freeze_channels)
        out += [Freeze(float(a), float(a + d), mask) for a, d in zip(t0, dur)]
    return sorted(out, key=lambda f: f.t_start_s)


def frozen_mask(schedule: list[Freeze], t_s: np.ndarray) -> np.ndarray:
    """(N, 6) bool: which channels of the samples at ``t_s`` are frozen."""
    t_s = np.asarray(t_s, dtype=np.float64)
    out = np.zeros((t_s.size, 6), dtype=bool)
    for f in schedule:
        inside = (t_s >= f.t_start_s) & (t_s < f.t_end_s)
        out |= inside[:, None] & f.mask[None, :]
    return out


def faults_truth_json(schedule: list[Freeze], t_s: np.ndarray, t0_ns: int) -> str | None:
    """The /ground_truth/imu_faults message for the IMU samples at ``t_s`` (None: no freeze in the log)."""
    t_s = np.asarray(t_s, dtype=np.float64)
    t_ns = t0_ns + np.round(t_s * 1e9).astype(np.int64)
    items = []
    for f in schedule:
        idx = np.flatnonzero((t_s >= f.t_start_s) & (t_s < f.t_end_s))
        if idx.size == 0:
            continue
        items.append({
            "channels": f.channels,
            "t_start_ns": int(t0_ns + round(f.t_start_s * 1e9)),
            "t_end_ns": int(t0_ns + round(f.t_end_s * 1e9)),
            "first_sample_ns": int(t_ns[idx[0]]),
            "last_sample_ns": int(t_ns[idx[-1]]),
            "n_samples": int(idx.size),
        })
    if not items:
        return None
    return json.dumps({"channels": list(IMU_CHANNELS), "freezes": items})
