"""True motion of a simulated live session: the scenario's, or an analytic straight pipe.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from pipeodo.core.config import RobotDescription

log = logging.getLogger(__name__)


GEO_DEFAULT = (52.2297, 21.0122, 100.0)  # entry lat, lon, h when there is no scenario georef


@dataclass
class TruthTable:
    """True motion sampled at the IMU rate from t = 0 (session start), arrays over N samples."""

    rate_hz: float
    t_s: np.ndarray
    R_WB: np.ndarray
    p_WB: np.ndarray
    v_W: np.ndarray
    a_W: np.ndarray
    w_B: np.ndarray
    s_m: np.ndarray
    wheel_m: np.ndarray

    def index(self, t_s: float) -> int:
        return int(min(max(round(t_s * self.rate_hz), 0), self.t_s.size - 1))

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])


def analytic_motion(
    rate_hz: float,
    duration_s: float,
    *,
    speed_m_s: float = 0.15,
    rest_s: float = 2.0,
    ramp_s: float = 3.0,
    yaw_amplitude_rad: float = 0.04,
    yaw_period_s: float = 25.0,
) -> TruthTable:
    """Straight pipe along x_W; rest, smooth (1 - cos) ramp to cruise; heading wobble."""
    n = int(math.ceil(duration_s * rate_hz)) + 1
    t = np.arange(n) / rate_hz
    tau = np.clip(t - rest_s, 0.0, None)
    in_ramp = tau < ramp_s
    v = np.where(in_ramp, 0.5 * speed_m_s * (1 - np.cos(np.pi * tau / ramp_s)), speed_m_s)
    dv = np.where(in_ramp & (t > rest_s), 0.5 * speed_m_s * np.pi / ramp_s * np.sin(np.pi * tau / ramp_s), 0.0)
    s = np.where(
        in_ramp,
        0.5 * speed_m_s * (tau - ramp_s / np.pi * np.sin(np.pi * tau / ramp_s)),
        0.5 * speed_m_s * ramp_s + speed_m_s * (tau - ramp_s),
    )
    om = 2 * np.pi / yaw_period_s
    # the wobble fades in with the same ramp so that the crawler is at rest at the start
    fade = np.where(in_ramp, 0.5 * (1 - np.cos(np.pi * tau / ramp_s)), 1.0)
    dfade = np.where(in_ramp & (t > rest_s), 0.5 * np.pi / ramp_s * np.sin(np.pi * tau / ramp_s), 0.0)
    psi = yaw_amplitude_rad * fade * np.sin(om * tau)
    dpsi = yaw_amplitude_rad * (dfade * np.sin(om * tau) + fade * om * np.cos(om * tau))
    c, sn = np.cos(psi), np.sin(psi)
    v_W = np.stack([v * c, v * sn, np.zeros(n)], axis=1)
    a_W = np.stack([dv * c - v * dpsi * sn, dv * sn + v * dpsi * c, np.zeros(n)], axis=1)
    # position: integrate v_W with the trapezoid rule corrected by the known acceleration
    # (Hermite/Simpson-like, error O(dt^4) per step)
    dt = 1.0 / rate_hz
    inc = 0.5 * dt * (v_W[1:] + v_W[:-1]) + dt * dt / 12.0 * (a_W[:-1] - a_W[1:])
    p_W = np.concatenate([np.zeros((1, 3)), np.cumsum(inc, axis=0)])
    R = np.zeros((n, 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -sn, sn, c, 1.0
    w_B = np.stack([np.zeros(n), np.zeros(n), dpsi], axis=1)
    return TruthTable(rate_hz, t, R, p_W, v_W, a_W, w_B, s, s.copy())


def scenario_motion(scenario, robot: RobotDescription, duration_s: float,
                    seed: int) -> tuple[TruthTable, object] | None:
    """The scenario's true motion and world, or None when pipeodo.services.sim.motion is not available."""
    try:
        from pipeodo.services.sim.motion import simulate_motion
        from pipeodo.services.sim.world import PipeWorld
    except ImportError:
        return None
    world = PipeWorld.from_environment(scenario.environment)
    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(1)[0])
    tr = simulate_motion(scenario, world, float(robot.imu.rate_hz), rng, duration_s)
    t = np.asarray(tr.t_s, dtype=float)
    t = t - t[0]
    return (
        TruthTable(
            float(robot.imu.rate_hz), t, np.asarray(tr.R_WB), np.asarray(tr.p_WB), np.asarray(tr.v_W),
            np.asarray(tr.a_W), np.asarray(tr.w_B), np.asarray(tr.s_m), np.asarray(tr.wheel_distance_m),
        ),
        world,
    )
