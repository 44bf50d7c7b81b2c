"""Analytic crawler trajectories and ideal-model sensor streams, for tests and Monte Carlo runs.

The path is a smooth space curve ``c(s)`` parametrised by distance, travelled with a speed
profile ``s(t) = v0 (u - tau tanh(u / tau))``, ``u = t - t_static`` (zero for ``t < t_static``:
a static interval for the initialisation), so position, velocity and acceleration are exact
analytic derivatives. The body frame has x along the tangent and z as close to world up as
the tangent allows. The angular rate ``w_B = vee(R^T dR/ds) ds/dt`` uses a central difference
in s (h = 1e-5 m; error ~1e-10 rad/s, far below the gyro noise).

Sensors follow the models the filter assumes (white noise at the configured densities, random
walk biases, encoder quantisation with a true scale error), so that NEES/NIS tests measure
the filter and not model mismatch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeodo.core.lie import vee
from pipeodo.core.types import EncoderReading, ImuSample

G_W = np.array([0.0, 0.0, -9.80665])


@dataclass
class SyntheticRun:
    t_ns: np.ndarray  # (N,) IMU times
    R_WB: np.ndarray  # (N, 3, 3) truth
    p_WB: np.ndarray
    v_W: np.ndarray
    gyro_B: np.ndarray
    accel_B: np.ndarray
    b_g: np.ndarray  # (N, 3) true biases
    b_a: np.ndarray
    s_m: np.ndarray  # distance travelled
    enc_t_ns: np.ndarray
    enc_ticks: np.ndarray  # wrapped counter values
    enc_true_scale: float  # true metres per tick / nominal
    slipping: np.ndarray  # (M,) bool per encoder reading

    def measurements(self, source: str = "wheel", bits: int = 32) -> list:
        """Time-ordered ImuSample and EncoderReading objects."""
        out = [ImuSample(int(t), self.gyro_B[i], self.accel_B[i]) for i, t in enumerate(self.t_ns)]
        out += [EncoderReading(int(t), int(k), bits=bits, source=source) for t, k in zip(self.enc_t_ns, self.enc_ticks)]
        out.sort(key=lambda m: (m.t_ns, isinstance(m, EncoderReading)))
        return out


def _path(s, A, k1, B, k2):
    """c(s), c'(s), c''(s) for the S-curve used here (x = s, gentle lateral and vertical waves)."""
    c = np.stack([s, A * (1 - np.cos(k1 * s)), B * np.sin(k2 * s)], axis=-1)
    d1 = np.stack([np.ones_like(s), A * k1 * np.sin(k1 * s), B * k2 * np.cos(k2 * s)], axis=-1)
    d2 = np.stack([np.zeros_like(s), A * k1 * k1 * np.cos(k1 * s), -B * k2 * k2 * np.sin(k2 * s)], axis=-1)
    return c, d1, d2


def _frame(s, A, k1, B, k2):
    _, d1, _ = _path(s, A, k1, B, k2)
    x = d1 / np.linalg.norm(d1, axis=-1, keepdims=True)
    up = np.array([0.0, 0.0, 1.0])
    z = up - (x @ up)[..., None] * x
    z /= np.linalg.norm(z, axis=-1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=-1)  # columns


def make_run(
    robot,
    duration_s: float = 30.0,
    *,
    seed: int = 0,
    t_static_s: float = 2.0,
    v0: float = 0.3,
    tau: float = 1.5,
    A: float = 0.5,
    k1: float = 0.4,
    B: float = 0.1,
    k2: float = 0.25,
    gyro_bias_B=None,
    accel_bias_B=None,
    encoder_scale_error: float = 0.005,
    accel_scale_error=(0.0, 0.0, 0.0),
    slip_intervals_s: tuple = (),
    slip_fraction: float = 0.3,
    t0_ns: int = 1_700_000_000_000_000_000,
) -> SyntheticRun:
    rng = np.random.default_rng(seed)
    imu = robot.imu
    dt = 1.0 / imu.rate_hz
    N = int(round(duration_s / dt)) + 1
    t = np.arange(N) * dt
    u = np.maximum(t - t_static_s, 0.0)
    th = np.tanh(u / tau)
    s = v0 * (u - tau * th)
    sd = v0 * (1 - (1 - th * th))
    sd = v0 * th * th
    sdd = v0 * 2 * th * (1 - th * th) / tau
    c, d1, d2 = _path(s, A, k1, B, k2)
    p = c
    v = d1 * sd[:, None]
    a = d2 * (sd * sd)[:, None] + d1 * sdd[:, None]
    R = _frame(s, A, k1, B, k2)
    h = 1e-5
    dRds = (_frame(s + h, A, k1, B, k2) - _frame(s - h, A, k1, B, k2)) / (2 * h)
    w_B = vee(np.swapaxes(R, -1, -2) @ dRds) * sd[:, None]
    f_B = np.einsum("nji,nj->ni", R, a - G_W)
    bg0 = np.asarray(gyro_bias_B if gyro_bias_B is not None else rng.normal(0, 2e-3, 3))
    ba0 = np.asarray(accel_bias_B if accel_bias_B is not None else rng.normal(0, 0.03, 3))
    bg = bg0 + np.cumsum(rng.normal(0, imu.gyro_random_walk_rad_s2_sqrt_hz * np.sqrt(dt), (N, 3)), axis=0)
    ba = ba0 + np.cumsum(rng.normal(0, imu.accel_random_walk_m_s3_sqrt_hz * np.sqrt(dt), (N, 3)), axis=0)
    sg = imu.gyro_noise_density_rad_s_sqrt_hz * np.sqrt(imu.rate_hz)
    sa = imu.accel_noise_density_m_s2_sqrt_hz * np.sqrt(imu.rate_hz)
    gyro = w_B + bg + rng.normal(0, sg, (N, 3))
    accel = f_B * (1.0 + np.asarray(accel_scale_error)) + ba + rng.normal(0, sa, (N, 3))
    # encoder at its rate, with jitter-free stamps offset from the IMU grid
    e = robot.encoders[0]
    te = np.arange(0.0137, duration_s, 1.0 / e.rate_hz)
    se = np.interp(te, t, s)
    slipping = np.zeros(te.size, dtype=bool)
    wheel = se.copy()
    for (a0, a1) in slip_intervals_s:
        m = (te >= a0) & (te <= a1)
        slipping |= m
    # wheel distance: integrate (1 + slip_fraction) * ds over slipping stretches
    ds = np.diff(se, prepend=se[0])
    wheel = np.cumsum(ds * np.where(slipping, 1.0 + slip_fraction, 1.0))
    true_scale = 1.0 + encoder_scale_error
    counts = np.round(wheel / (e.metres_per_tick * true_scale)).astype(np.int64) * e.direction
    ticks = (np.int64(e.sim.initial_ticks) + counts) % (1 << e.bits)
    return SyntheticRun(
        t_ns=t0_ns + np.round(t * 1e9).astype(np.int64),
        R_WB=R, p_WB=p, v_W=v, gyro_B=gyro, accel_B=accel, b_g=bg, b_a=ba, s_m=s,
        enc_t_ns=t0_ns + np.round(te * 1e9).astype(np.int64), enc_ticks=ticks,
        enc_true_scale=true_scale, slipping=slipping,
    )
