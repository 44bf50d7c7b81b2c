"""The per-channel freeze detector: on simulated 10- and 12-bit IMU data of a rig at rest and turned by
hand, a gyro-only, a one-axis and an all-six freeze are flagged from their first repeated sample;
quantised data at rest, a slow stop and a clipped channel are not."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeodo.core import lie
from pipeodo.core.config import RobotDescription
from pipeodo.core.freeze import (
    ALL,
    CHANNEL,
    GROUP,
    IMU_GROUPS,
    FreezeDetector,
    imu_channel_model,
    imu_entity_name,
    repeat_probability,
)
from pipeodo.core.health_config import SourceMonitorConfig
from pipeodo.core.monitor import FLAG_STUCK_GROUP, SourceMonitor
from pipeodo.services.sim.imu_model import ImuModel

RATE = 100.0
CFG = SourceMonitorConfig()


def robot_with(bits: int):
    r = RobotDescription()
    return r.model_copy(update={"imu": r.imu.model_copy(update={"rate_hz": RATE, "resolution_bits": bits})})


def hand_held(bits: int, seed: int, rest_s: float = 5.0, turn_s: float = 20.0):
    """IMU samples (t_ns, (n, 6)) of a rig at rest for ``rest_s``, turned by hand (smooth random
    rotation, ~1 rad/s, correlation 0.4 s, smooth 1-s start) for ``turn_s``, and at rest again."""
    rng = np.random.default_rng(seed)
    dt, n = 1.0 / RATE, int((2 * rest_s + turn_s) * RATE)
    t = np.arange(n) * dt
    env = np.clip(np.minimum(t - rest_s, rest_s + turn_s - t), 0.0, 1.0)
    env = 0.5 - 0.5 * np.cos(np.pi * env)
    w = np.zeros((n, 3))
    phi = math.exp(-dt / 0.4)
    for k in range(1, n):
        w[k] = phi * w[k - 1] + math.sqrt(1 - phi**2) * rng.normal(0.0, 1.0, 3)
    w *= env[:, None]
    R = np.empty((n, 3, 3))
    R[0] = np.eye(3)
    for k in range(1, n):
        R[k] = R[k - 1] @ lie.so3_exp(w[k - 1] * dt)
    t_ns = 1_000_000_000 + np.round(t * 1e9).astype(np.int64)
    robot = robot_with(bits)
    b = ImuModel(robot.imu, rng, quantisation_bits=bits).measure(t_ns, R, np.zeros((n, 3)), w)
    return robot, t_ns, np.hstack([b.gyro_B, b.accel_B])


def detect(robot, t_ns, v):
    """Every stuck entity the detector reports: {(kind, index): (first stamp, last stamp)}."""
    lsb, sigma = imu_channel_model(robot.imu)
    fr = FreezeDetector(6, robot.health.estimator, RATE, lsb, sigma, IMU_GROUPS)
    out: dict = {}
    for t, row in zip(t_ns.tolist(), v.tolist()):
        fr.update(t, row)
        for r in fr.runs:
            t0, _ = out.get((r.kind, r.index), (r.t0_ns, 0))
            out[(r.kind, r.index)] = (min(t0, r.t0_ns), t)
    return out


def freeze(v, k0, k1, channels):
    v = v.copy()
    v[k0:k1, list(channels)] = v[k0 - 1, list(channels)]
    return v


def test_repeat_probability_limits():
    assert repeat_probability(1.0, 0.01) == pytest.approx(1.0)  # varies far below one step: repeats
    s = 50.0  # varies over many steps: ~lsb / (sqrt(pi) s)
    assert repeat_probability(1.0, s) == pytest.approx(1.0 / (math.sqrt(math.pi) * s), rel=1e-3)
    assert repeat_probability(1.0, 0.0) == 1.0 and repeat_probability(math.inf, 1.0) == 1.0


@pytest.mark.parametrize("bits", [10, 12])
@pytest.mark.parametrize("seed", [1, 2])
def test_quantised_rest_and_turning_raise_no_alarm(bits, seed):
    robot, t_ns, v = hand_held(bits, seed)
    assert detect(robot, t_ns, v) == {}
    # the quantised channels at rest did repeat, for long: legitimately
    rest = v[: int(4 * RATE)]
    assert (np.diff(rest[:, 0]) == 0).mean() > 0.5


@pytest.mark.parametrize("bits", [10, 12])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_gyro_only_freeze_while_turning_flagged_from_its_start(bits, seed):
    robot, t_ns, v = hand_held(bits, seed)
    k0, k1 = int(12 * RATE), int(13.5 * RATE)  # 1.5 s of the three gyros, the accelerometer goes on
    found = detect(robot, t_ns, freeze(v, k0, k1, (0, 1, 2)))
    assert list(found) == [(GROUP, 0)]
    t0, t1 = found[(GROUP, 0)]
    assert t0 == t_ns[k0] and t1 == t_ns[k1 - 1]  # from the first repeated sample to the last one
    assert imu_entity_name(GROUP, 0) == "imu gyro"


@pytest.mark.parametrize("bits", [10, 12])
@pytest.mark.parametrize("channel", [1, 5])
def test_one_axis_freeze_flagged(bits, channel):
    robot, t_ns, v = hand_held(bits, seed=4)
    k0, k1 = int(15 * RATE), int(17 * RATE)
    found = detect(robot, t_ns, freeze(v, k0, k1, (channel,)))
    assert list(found) == [(CHANNEL, channel)]
    t0, t1 = found[(CHANNEL, channel)]
    # a 10-bit accelerometer axis may have held the value already (the run starts earlier) or go
    # on holding it after the freeze (the run ends later): a repeat the detector cannot split
    assert t_ns[k0 - 5] <= t0 <= t_ns[k0] and t1 >= t_ns[k1 - 1]


@pytest.mark.parametrize("bits", [10, 12, 16])
def test_all_six_frozen_while_turning_flagged(bits):
    robot, t_ns, v = hand_held(bits, seed=5)
    k0, k1 = int(20 * RATE), int(21 * RATE)
    found = detect(robot, t_ns, freeze(v, k0, k1, range(6)))
    assert found.pop((ALL, -1)) == (t_ns[k0], t_ns[k1 - 1])
    # a quantised channel may go on holding the frozen value after the others move again: flagged
    # from then on, not reported twice
    assert all(kind == CHANNEL and t0 == t_ns[k1] for kind, _ in found for t0, _ in [found[(kind, _)]])


def test_clipped_channel_is_saturated_not_stuck():
    n = 400
    rng = np.random.default_rng(0)
    v = rng.normal(0.0, 1.0, (n, 2))
    v[100:300, 0] = 5.0  # at its rail
    t = np.arange(n, dtype=np.int64) * 10_000_000
    fr = FreezeDetector(2, CFG, RATE, limit=5.0)
    assert not any(fr.update(int(a), b) for a, b in zip(t, v.tolist()))
    fr = FreezeDetector(2, CFG, RATE)  # without a limit the same run is stuck
    assert any(fr.update(int(a), b) for a, b in zip(t, v.tolist()))


def test_unknown_step_is_learned():
    """resolution 0 (unknown): the step comes from the data; a quantised channel at rest repeats
    without alarm, the same channel frozen while it varies is flagged."""
    rng = np.random.default_rng(3)
    n, lsb = 3000, 0.05
    t = np.arange(n, dtype=np.int64) * 10_000_000
    k = np.arange(n) * 0.05
    slow = np.round(rng.normal(0.0, 0.005, n) / lsb) * lsb  # noise well below a step
    fast = np.round(np.sin(k) / lsb) * lsb  # swings over 40 steps
    other = np.round(np.cos(0.7 * k) / lsb) * lsb  # the evidence that the rig goes on moving
    fast[1000:1100] = fast[999]
    fr = FreezeDetector(3, CFG, RATE)
    v = np.column_stack([slow, fast, other]).tolist()
    hits = [(int(a), fr.mask, fr.runs[0].t0_ns) for a, b in zip(t, v) if fr.update(int(a), b)]
    assert hits and {m for _, m, _ in hits} == {0b010} and fr.lsb[1] == pytest.approx(lsb)
    assert {t0 for _, _, t0 in hits} == {t[1000]} and hits[-1][0] == t[1099]


def test_the_monitor_reports_the_detector_with_the_run_start():
    robot, t_ns, v = hand_held(10, seed=6)
    k0, k1 = int(12 * RATE), int(14 * RATE)
    v = freeze(v, k0, k1, (0, 1, 2))
    lsb, sigma = imu_channel_model(robot.imu)
    mon = SourceMonitor("imu", robot.health.check, 1e9 / RATE, n_channels=6, lsb=lsb, noise_sigma=sigma,
                        groups=IMU_GROUPS)
    flags = mon.feed(t_ns, v)
    ivs = [iv for iv in mon.finish() if iv.cause.startswith("stuck")]
    assert (ivs[0].cause, ivs[0].channel, ivs[0].t0_ns, ivs[0].t1_ns, ivs[0].n_samples) == (
        "stuck_group", 0, t_ns[k0], t_ns[k1 - 1], k1 - k0)
    # an axis that happens to hold the frozen value once more is flagged from there, not backdated
    assert all(iv.cause == "stuck_channel" and iv.t0_ns == t_ns[k1] for iv in ivs[1:])
    hit = np.flatnonzero(flags & FLAG_STUCK_GROUP)
    assert hit[-1] == k1 - 1 and k0 < hit[0] < k0 + 20  # judged within 0.2 s, backdated to k0
    assert mon.counts["stuck_group"] == k1 - k0
