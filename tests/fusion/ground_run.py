"""A planar ground robot (or a crawler in a long flat pipe) for the speed-sensor tests: rest, drive with
gentle turns, a full stop, drive again; an IMU with a random-walk gyro bias, optional vibration while
moving and ADC quantisation; wheel-odometry twists at their rate with a scale error and slip bursts.
Truth is exact (closed-form speed, numerically integrated heading and position on the IMU grid)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeodo.core.types import ImuSample, TwistMeasurement

G = 9.80665
T0_NS = 1_700_000_000_000_000_000


@dataclass
class GroundRun:
    t: np.ndarray  # (N,) s from the start
    psi: np.ndarray  # heading
    p_W: np.ndarray
    speed: np.ndarray
    b_g: np.ndarray  # (N, 3) true gyro bias
    imu: list
    twists: list
    moving: np.ndarray  # (N,) bool: the robot moves (speed > 0)

    def measurements(self, twists: bool = True) -> list:
        out = self.imu + (self.twists if twists else [])
        out.sort(key=lambda m: (m.t_ns, isinstance(m, TwistMeasurement)))
        return out

    def index(self, t_s: float) -> int:
        return int(np.clip(np.searchsorted(self.t, t_s), 0, self.t.size - 1))


def _ramp(t, t0, dur):
    u = np.clip((t - t0) / dur, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * u)


def speed_profile(t, v0, stops):
    """v0 outside the stops, 2-s cosine ramps; stops: ((t_stop_begin, t_stop_end), ...); the first
    interval [0, 2 s] is at rest (the start-up)."""
    v = v0 * _ramp(t, 2.0, 2.0)
    for a, b in stops:
        v = v * (1.0 - _ramp(t, a - 2.0, 2.0) + _ramp(t, b, 2.0))
    return v


def _quantise(x, lsb):
    return x if lsb <= 0.0 else np.round(x / lsb) * lsb


def make_ground_run(robot, duration_s=45.0, *, seed=0, v0=0.3, stops=((18.0, 28.0),), turn_rate=0.08,
                    vibration=0.0, wheel_scale_error=0.01, wheel_noise=0.005, slip=(), slip_fraction=0.5,
                    bias_walk=None, gyro_bias=(0.001, -0.001, 0.002), turns="wave", T_BO=None) -> GroundRun:
    """vibration: accelerometer vibration amplitude (m/s^2) while moving (gyro: a tenth, rad/s), a sum of
    three sines at 11-23 Hz with random phases plus white noise; bias_walk: the gyro-bias random-walk
    density (default the robot's); turns: "wave" (turn rate turn_rate sin(2 pi t / 17 s)), "steady"
    (turn_rate throughout the drive) or "none"; T_BO: the twists report the velocity of O's origin in O
    (robot.wheel_odometry.T_BO's convention; None: O = B)."""
    rng = np.random.default_rng(seed)
    imu = robot.imu
    dt = 1.0 / imu.rate_hz
    t = np.arange(0.0, duration_s, dt)
    n = t.size
    v = speed_profile(t, v0, stops)
    shape = {"wave": np.sin(2 * np.pi * t / 17.0), "steady": np.ones(n), "none": np.zeros(n)}[turns]
    r = turn_rate * shape * (v / v0)
    psi = np.concatenate([[0.0], np.cumsum(0.5 * (r[1:] + r[:-1]) * dt)])
    vW = np.stack([v * np.cos(psi), v * np.sin(psi), np.zeros(n)], -1)
    p = np.concatenate([np.zeros((1, 3)), np.cumsum(0.5 * (vW[1:] + vW[:-1]) * dt, axis=0)])
    vdot = np.gradient(v, dt)
    # body frame: x forward, z up; f_B = R^T (a_W - g_W)
    f_B = np.stack([vdot, v * r, np.full(n, G)], -1)
    w_B = np.stack([np.zeros(n), np.zeros(n), r], -1)
    moving = v > 1e-6
    if vibration > 0.0:
        ph = rng.uniform(0, 2 * np.pi, (3, 3))
        fr = np.array([11.0, 17.0, 23.0])
        vib = sum(np.sin(2 * np.pi * fr[i] * t[:, None] + ph[i]) for i in range(3)) / 3.0
        vib = vib + 0.5 * rng.normal(0, 1, (n, 3))
        amp = vibration * np.minimum(v / v0, 1.0)[:, None]
        f_B = f_B + amp * vib
        w_B = w_B + 0.1 * amp * vib[:, ::-1]
    q = imu.gyro_random_walk_rad_s2_sqrt_hz if bias_walk is None else bias_walk
    b_g = np.asarray(gyro_bias) + np.cumsum(rng.normal(0, q * np.sqrt(dt), (n, 3)), axis=0)
    sg = imu.gyro_noise_density_rad_s_sqrt_hz * np.sqrt(imu.rate_hz)
    sa = imu.accel_noise_density_m_s2_sqrt_hz * np.sqrt(imu.rate_hz)
    gyro = _quantise(w_B + b_g + rng.normal(0, sg, (n, 3)), imu.gyro_lsb_rad_s)
    accel = _quantise(f_B + np.array([0.02, -0.01, 0.03]) + rng.normal(0, sa, (n, 3)), imu.accel_lsb_m_s2)
    t_ns = T0_NS + np.round(t * 1e9).astype(np.int64)
    ims = [ImuSample(int(t_ns[i]), gyro[i], accel[i]) for i in range(n)]
    wo = robot.wheel_odometry
    tw = np.arange(0.0371, duration_s, 1.0 / wo.rate_hz)
    vs = np.interp(tw, t, v)
    slipping = np.zeros(tw.size, dtype=bool)
    for a, b in slip:
        slipping |= (tw >= a) & (tw <= b)
    reported = vs * (1.0 + wheel_scale_error) * np.where(slipping, 1.0 + slip_fraction, 1.0)
    cov = np.diag([wheel_noise ** 2] * 3 + [1e-4] * 3)
    tws = []
    T = np.eye(4) if T_BO is None else np.asarray(T_BO, dtype=float)
    rw = np.interp(tw, t, r)
    for k, tk in enumerate(tw):
        noise = rng.normal(0, wheel_noise, 3) if vs[k] > 1e-6 else np.zeros(3)  # a parked wheel reads 0
        if T_BO is None:
            v_B = np.array([reported[k], 0.0, 0.0]) + noise
        else:  # scale and slip as a wheel-radius error: the whole reported twist
            v_O = T[:3, :3].T @ (np.array([vs[k], 0.0, 0.0]) + np.cross([0.0, 0.0, rw[k]], T[:3, 3]))
            v_B = v_O * (reported[k] / vs[k] if vs[k] > 1e-6 else 1.0) + noise
        tws.append(TwistMeasurement(T0_NS + int(round(tk * 1e9)), v_B, np.zeros(3), cov))
    return GroundRun(t, psi, p, v, b_g, ims, tws, moving)
