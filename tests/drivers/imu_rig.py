"""Shared helpers of the IMU driver tests: a simulated bus, a polling loop, truth matching."""

import numpy as np

from drivers.devicemodels.base import SimClock, SimI2CBus
from drivers.i2c.bus import I2CBus


def rig(nack_probability=0.0, seed=0):
    clock = SimClock()
    sim = SimI2CBus(clock, bus_hz=400_000, nack_probability=nack_probability, seed=seed)
    bus = I2CBus(sim, name="sim-i2c", sleep=clock.sleep)
    return clock, sim, bus


def poll(driver, clock, duration_s, poll_s=0.02, jitter_s=0.002, seed=1, stall=None):
    """Read the driver every poll_s (+ exponential jitter) for duration_s; stall=(t_s, dur_s) skips reads."""
    rng = np.random.default_rng(seed)
    end = clock.now_ns() + int(duration_s * 1e9)
    t_start = clock.now_ns()
    batches = []
    stalled = False
    while clock.now_ns() < end:
        clock.sleep(poll_s + rng.exponential(jitter_s))
        if stall is not None and not stalled and (clock.now_ns() - t_start) * 1e-9 >= stall[0]:
            clock.sleep(stall[1])
            stalled = True
        batches.append(driver.read())
    return batches


def concat(batches):
    t = np.concatenate([b.t_ns for b in batches])
    g = np.concatenate([b.gyro_B for b in batches])
    a = np.concatenate([b.accel_B for b in batches])
    return t, g, a


def match_truth(t_ns, truth_t_ns):
    """Index of the truth sample nearest each driver time."""
    idx = np.searchsorted(truth_t_ns, t_ns)
    idx = np.clip(idx, 1, len(truth_t_ns) - 1)
    left = truth_t_ns[idx - 1]
    right = truth_t_ns[idx]
    return np.where(np.abs(t_ns - left) <= np.abs(right - t_ns), idx - 1, idx)
