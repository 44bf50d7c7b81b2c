"""Measure the per-channel freeze detection (issue #13) on simulated hand-held IMU data.

    PYTHONPATH=. python tools/freeze_detection.py [--seeds 1 2 3] [--bits 10 12 16] [--rate 100]
                                                  [--duration 120] [--alpha 1e-8] [--turn 1.0 0.3]
                                                  [--logs LOG ...]

A rig at rest and turned by hand (smooth random rotations), measured by
:class:`pipeodo.services.sim.imu_model.ImuModel` with ``robot.imu.resolution_bits`` set, and then
frozen: the three gyros alone for 1.3-2.8 s while it turns (the accelerometer goes on), one gyro
axis, one accelerometer axis, and all six channels. Each frozen channel holds the value of the
sample before the freeze, so its first repeated sample is the freeze's first one.

Both users of the detector are measured: the shared source monitor (``pipeodo info`` / check /
live: ``SourceMonitor`` with the robot's ``[health.check]`` thresholds, its intervals) and the
estimator's input checks (``ImuInputChecks``, the intervals it reports to the estimator's health).
Per line: frozen channel-time flagged (%, goal >= 90), unfrozen channel-time flagged while moving
(%, goal <= 1), false intervals at rest (goal 0), and the frozen episodes detected.

``--logs``: recorded logs (no freezes in them) instead: the stuck intervals that the monitor and
the estimator's checks find in their IMU stream with the log's own robot description (goal: none).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from fusion.health import Health
from fusion.input_checks import ImuInputChecks
from pipeodo.core import lie
from pipeodo.core.config import RobotDescription
from pipeodo.core.freeze import ALL, GROUP, IMU_CHANNELS, IMU_GROUP_NAMES, IMU_GROUPS, imu_channel_model
from pipeodo.core.monitor import SourceMonitor
from pipeodo.services.sim.imu_model import ImuModel

# (first sample s, duration s, channels) of the freezes, all while the rig turns
GYRO, ACC = (0, 1, 2), (3, 4, 5)


def smooth_noise(n: int, dt: float, tau_s: float, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) unit-variance noise low-passed twice (time constant ``tau_s`` each): smooth, with a
    bounded derivative, as a hand moves (a once-filtered process jumps from sample to sample)."""
    phi = np.exp(-dt / tau_s)
    x = np.zeros((n, 3))
    y = np.zeros((n, 3))
    drive = np.sqrt(1 - phi**2) * rng.normal(0.0, 1.0, (n, 3))
    for k in range(1, n):
        x[k] = phi * x[k - 1] + drive[k]
        y[k] = phi * y[k - 1] + (1 - phi) * x[k]
    return y / y[n // 10:].std()


def hand_truth(rate_hz: float, duration_s: float, rng: np.random.Generator, w_sigma: float = 1.0):
    """Stamps, R_WB, a_W, w_B and a 'moving' mask: 10 s at rest, then turning by hand with a 5-s
    rest every 30 s, and 10 s at rest at the end. The rate is smooth noise (``w_sigma`` rad/s,
    twice low-passed at 0.2 s per axis), the linear acceleration small (0.3 m/s^2)."""
    dt = 1.0 / rate_hz
    n = int(duration_s * rate_hz)
    t = np.arange(n) * dt
    moving = (t >= 10.0) & (t < duration_s - 10.0) & ((t - 10.0) % 30.0 < 25.0)
    w, a = smooth_noise(n, dt, 0.2, rng) * w_sigma, smooth_noise(n, dt, 0.15, rng) * 0.3
    ramp = np.hanning(int(rate_hz))
    env = np.convolve(moving.astype(float), ramp / ramp.sum(), mode="same")  # smooth 1-s starts and stops
    w *= env[:, None]
    a *= env[:, None]
    R = np.empty((n, 3, 3))
    R[0] = np.eye(3)
    for k in range(1, n):
        R[k] = R[k - 1] @ lie.so3_exp(w[k - 1] * dt)
    t_ns = 1_700_000_000_000_000_000 + np.round(t * 1e9).astype(np.int64)
    return t_ns, R, a, w, moving & (env > 0.999)


def freezes(moving: np.ndarray, rate_hz: float, rng: np.random.Generator) -> list[tuple[int, int, tuple]]:
    """Freeze episodes (first repeated sample, end, channels) placed while the rig turns."""
    spans = [(1.3 + 1.5 * rng.random(), GYRO) for _ in range(6)]
    spans += [(2.0, (int(rng.integers(0, 3)),)), (2.0, (3 + int(rng.integers(0, 3)),)), (1.0, GYRO + ACC)]
    out, k = [], int(np.argmax(moving)) + int(rate_hz)
    for dur, ch in spans:
        n = int(dur * rate_hz)
        while not moving[k:k + n + int(rate_hz)].all():
            k += int(rate_hz)
        out.append((k, k + n, ch))
        k += n + int(3 * rate_hz)
    return out


def apply(g: np.ndarray, a: np.ndarray, episodes) -> np.ndarray:
    """Freeze the channels in place; returns the truth mask (n, 6) of frozen (repeated) samples."""
    v = np.hstack([g, a])
    truth = np.zeros(v.shape, bool)
    for k0, k1, ch in episodes:
        for c in ch:
            v[k0:k1, c] = v[k0 - 1, c]
            truth[k0:k1, c] = True
    g[:], a[:] = v[:, :3], v[:, 3:]
    return truth


def channels_of(kind: str, index: int) -> tuple[int, ...]:
    return tuple(range(6)) if kind == ALL else IMU_GROUPS[index] if kind == GROUP else (index,)


def mask_from(intervals, t_ns: np.ndarray) -> np.ndarray:
    """Flagged (n, 6) from (t0_ns, t1_ns, channels) intervals."""
    m = np.zeros((t_ns.size, 6), bool)
    for t0, t1, ch in intervals:
        sel = (t_ns >= t0) & (t_ns <= t1)
        for c in ch:
            m[sel, c] = True
    return m


def monitor_mask(robot, t_ns, v) -> np.ndarray:
    imu = robot.imu
    lsb, sigma = imu_channel_model(imu)
    mon = SourceMonitor("imu", robot.health.check, 1e9 / imu.rate_hz, n_channels=6, lsb=lsb, noise_sigma=sigma,
                        groups=IMU_GROUPS)
    mon.feed(t_ns, v)
    ivs = [(iv.t0_ns, iv.t1_ns, channels_of(iv.cause, iv.channel)) for iv in mon.finish()
           if iv.cause in (ALL, GROUP, "stuck_channel")]
    return mask_from(ivs, t_ns)


_NAMES = {"imu": tuple(range(6)), **{f"imu {n}": g for n, g in zip(IMU_GROUP_NAMES, IMU_GROUPS)},
          **{f"imu {n}": (c,) for c, n in enumerate(IMU_CHANNELS)}}


def estimator_mask(robot, t_ns, v) -> np.ndarray:
    h = Health()
    chk = ImuInputChecks(robot.imu, h, 5.0 / robot.imu.rate_hz, robot.health.estimator)
    for t, row in zip(t_ns.tolist(), v.tolist()):
        chk.check(t, int(t_ns[0]), tuple(row))
    ivs = [(int(t_ns[0] + round(iv["t0_s"] * 1e9)), int(t_ns[0] + round(iv["t1_s"] * 1e9)), _NAMES[iv["source"]])
           for iv in h.intervals if iv["cause"] == "stuck"]
    return mask_from(ivs, t_ns)


def score(flag: np.ndarray, truth: np.ndarray, moving: np.ndarray, rest: np.ndarray, episodes) -> dict:
    hit = 100.0 * (flag & truth).sum() / truth.sum()
    free = ~truth & moving[:, None]
    false = 100.0 * (flag & free).sum() / free.sum()
    at_rest = flag & rest[:, None]
    starts = np.flatnonzero(np.diff(np.r_[0, at_rest.any(axis=1).astype(int)]) == 1).size
    found = sum(bool(flag[k0:k1, list(ch)].any()) for k0, k1, ch in episodes)
    return {"hit": hit, "false": false, "rest": starts, "found": found, "of": len(episodes)}


def one(bits: int, seed: int, rate_hz: float, duration_s: float, alpha: float | None,
        w_sigma: float = 1.0) -> dict[str, dict]:
    robot = RobotDescription()
    over = {"rate_hz": rate_hz, "resolution_bits": bits}
    robot = robot.model_copy(update={"imu": robot.imu.model_copy(update=over)})
    if alpha is not None:
        hc = robot.health
        hc = hc.model_copy(update={k: getattr(hc, k).model_copy(update={"freeze_alpha": alpha})
                                   for k in ("check", "estimator")})
        robot = robot.model_copy(update={"health": hc})
    rng = np.random.default_rng(seed)
    t_ns, R, a_W, w_B, moving = hand_truth(rate_hz, duration_s, rng, w_sigma)
    batch = ImuModel(robot.imu, rng, quantisation_bits=bits or None).measure(t_ns, R, a_W, w_B)
    g, a = batch.gyro_B.copy(), batch.accel_B.copy()
    episodes = freezes(moving, rate_hz, rng)
    truth = apply(g, a, episodes)
    v = np.hstack([g, a])
    rest = ~np.convolve(moving, np.ones(int(2 * rate_hz)), mode="same").astype(bool)
    return {user: score(fn(robot, t_ns, v), truth, moving, rest, episodes)
            for user, fn in (("monitor", monitor_mask), ("estimator", estimator_mask))}


def log_rows(path: str) -> None:
    from pipeodo.core.types import ImuSample
    from pipeodo.services.io import open_log

    with open_log(path) as log:
        robot = log.robot
        rows = [(m.t_ns, *m.gyro_B, *m.accel_B) for m in log.messages([ImuSample])]
    arr = np.array(rows, dtype=np.float64)
    t_ns, v = np.array([r[0] for r in rows], dtype=np.int64), arr[:, 1:]
    for user, fn in (("monitor", monitor_mask), ("estimator", estimator_mask)):
        m = fn(robot, t_ns, v)
        starts = int((np.diff(np.r_[0, m.any(axis=1).astype(int)]) == 1).sum())
        print(f"| {path} | {robot.imu.resolution_bits} | {user} | {t_ns.size} | {starts} | "
              f"{100.0 * m.any(axis=1).mean():.3f} |", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--bits", type=int, nargs="+", default=[10, 12, 16])
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--alpha", type=float, default=None, help="freeze_alpha (default: the robot's)")
    ap.add_argument("--turn", type=float, nargs="+", default=[1.0], help="sigma of the hand's turn rate, rad/s")
    ap.add_argument("--logs", nargs="+", default=None, help="recorded logs to scan for (false) stuck intervals")
    args = ap.parse_args(argv)
    if args.logs:
        print("| log | bits | user | IMU samples | stuck intervals | samples flagged % |")
        print("|---|---|---|---|---|---|")
        for path in args.logs:
            log_rows(path)
        return 0
    print("| turn rad/s | bits | seed | user | frozen flagged % | moving unfrozen flagged % | false at rest "
          "| episodes found |")
    print("|---|---|---|---|---|---|---|---|")
    for turn in args.turn:
        for bits in args.bits:
            for seed in args.seeds:
                for user, s in one(bits, seed, args.rate, args.duration, args.alpha, turn).items():
                    print(f"| {turn:g} | {bits} | {seed} | {user} | {s['hit']:.1f} | {s['false']:.2f} | {s['rest']} | "
                          f"{s['found']}/{s['of']} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
