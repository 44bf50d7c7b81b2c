"""Simulated hand-held IMU sets with motion-capture attitude truth, for tools/bench_attitude.py.

Each set is a rig moved by hand: smooth random rotations (peak body rate 2-3 rad/s in the
liveliest segment, 0.2-1 times that in the others), pauses,
small translations (RMS 3-15 cm), 30-120 s long, starting and ending at rest (as a
motion-capture take does). The IMU frame is the rig's body frame (mocap tracks the IMU board).
The sensor is a consumer MEMS part read through a 10-bit ADC at 100 Hz, simulated by
:class:`pipeodo.services.sim.imu_model.ImuModel` (noise, bias processes, scale, misalignment,
saturation, quantisation). In six of the nine sets the three gyros alone freeze (they repeat
their last reading) for 1.3-2.8 s while the rig turns; the accelerometer goes on.

Truth: the body rate w_B(t) and the position p_W(t) are cubic splines through Gaussian-smoothed
random processes times a motion envelope; w_B is integrated on a fine grid (>= 1 kHz,
trapezoidal rate, exact exponential per step) into R_WB, a_W is the spline's second derivative;
the IMU samples every K-th fine step. ``ideal_gyro_B`` / ``ideal_accel_B`` are the noise-free
readings (true rate and specific force) at the IMU samples.

Seeds are fixed: :data:`MAIN_SETS` (H1-H9, 100 Hz, 10 bit), :data:`LOWRATE_SETS` (L1-L3, 30 Hz,
12 bit) and :data:`TUNING_SET` (a separate seed, never in a table, for anyone who tunes once).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.ndimage import gaussian_filter1d

from pipeodo.core.config import ImuConfig, ImuSimTruth
from pipeodo.core.lie import so3_exp
from pipeodo.services.sim.imu_model import G_W, ImuModel, specific_force_B

REST_START_S = 2.5  # a take starts at rest (the rig lies on the table while mocap starts)
REST_END_S = 1.5
FINE_RATE_HZ = 1000.0  # the attitude truth is integrated at >= this rate
RATE_SMOOTHING_S = 0.12  # Gaussian smoothing of the body-rate process (hand motion, ~1-2 Hz)
TRANSLATION_SMOOTHING_S = 0.35  # positions: accelerations of ~0.5-3 m/s^2, as a hand moves a rig
KNOT_S = 0.01  # knot spacing of the motion splines
RAMP_S = 0.4  # raised-cosine ramps between motion and pauses


@dataclass(frozen=True)
class SetSpec:
    """What a set is: name, seed, IMU rate and ADC bits, and how many gyro freezes it has."""

    name: str
    seed: int
    rate_hz: float = 100.0
    bits: int = 10
    n_freezes: int = 0


MAIN_SETS = tuple(
    SetSpec(f"H{i}", 100 + i, 100.0, 10, n_freezes=(1 + i % 2 if i in (1, 2, 4, 5, 7, 8) else 0)) for i in range(1, 10)
)
LOWRATE_SETS = tuple(SetSpec(f"L{i}", 200 + i, 30.0, 12, n_freezes=(1 if i <= 2 else 0)) for i in range(1, 4))
TUNING_SET = SetSpec("T0", 99, 100.0, 10, n_freezes=1)


@dataclass(frozen=True)
class HandheldSet:
    """One set: IMU samples (frame I = B), truth at the IMU samples, and the freeze intervals.

    t_ns (N,) int64; gyro_I, accel_I (N, 3) measured (rad/s, m/s^2); R_WB (N, 3, 3) truth;
    ideal_gyro_B, ideal_accel_B (N, 3) noise-free readings; frozen (N,) bool, gyros frozen at
    that sample; freezes [(t0_s, t1_s)] from the first sample's time; imu: the ImuConfig that
    describes the sensor (the same for every set of one rate and word size).
    """

    spec: SetSpec
    t_ns: np.ndarray
    gyro_I: np.ndarray
    accel_I: np.ndarray
    R_WB: np.ndarray
    ideal_gyro_B: np.ndarray
    ideal_accel_B: np.ndarray
    frozen: np.ndarray
    freezes: tuple[tuple[float, float], ...]
    imu: ImuConfig

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def t_s(self) -> np.ndarray:
        return (self.t_ns - self.t_ns[0]) * 1e-9

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])


def handheld_imu(rate_hz: float = 100.0, bits: int = 10) -> ImuConfig:
    """A consumer MEMS IMU (MPU-6000 class, +-500 deg/s, +-4 g) read through a ``bits``-bit ADC."""
    return ImuConfig(
        model=f"handheld-{bits}bit",
        rate_hz=rate_hz,
        resolution_bits=bits,
        gyro_noise_density_rad_s_sqrt_hz=1.5e-4,
        gyro_random_walk_rad_s2_sqrt_hz=4.0e-5,
        gyro_bias_instability_rad_s=5.0e-5,
        accel_noise_density_m_s2_sqrt_hz=2.5e-3,
        accel_random_walk_m_s3_sqrt_hz=5.0e-4,
        accel_bias_instability_m_s2=1.0e-3,
        gyro_range_rad_s=math.radians(500.0),
        accel_range_m_s2=4 * 9.80665,
        sim=ImuSimTruth(gyro_scale_error_ppm=5000.0, accel_scale_error_ppm=5000.0, misalignment_rad=3e-3,
                        gyro_initial_bias_rad_s=5e-3, accel_initial_bias_m_s2=0.08),
    )


def _envelope(t: np.ndarray, rng: np.random.Generator, duration: float):
    """Motion envelope in [0, 1] (0 at rest) and the list of full-motion intervals [(a, b)].

    Each motion segment has its own level (uniform in [0.2, 1], the largest scaled to 1): a hand
    tilts a rig slowly at times and turns it fast at others."""
    edges = []  # motion segments (start, end)
    s = REST_START_S
    while True:
        length = rng.uniform(4.0, 15.0)
        e = min(s + length, duration - REST_END_S)
        if e - s < 2 * RAMP_S + 1.0:
            break
        edges.append((s, e))
        s = e + rng.uniform(1.0, 3.0)  # a pause
    levels = rng.uniform(0.2, 1.0, len(edges))
    levels /= levels.max()
    env = np.zeros_like(t)
    for (a, b), level in zip(edges, levels):
        up = np.clip((t - a) / RAMP_S, 0.0, 1.0)
        down = np.clip((b - t) / RAMP_S, 0.0, 1.0)
        env = np.maximum(env, level * (0.5 - 0.5 * np.cos(np.pi * np.minimum(up, down))))
    full = [(a + RAMP_S, b - RAMP_S) for a, b in edges]
    return env, full


def _smooth_noise(t_c: np.ndarray, sigma_s: float, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) Gaussian-smoothed white noise with unit RMS per axis on the coarse grid t_c."""
    dt = float(t_c[1] - t_c[0])
    x = gaussian_filter1d(rng.standard_normal((t_c.shape[0], 3)), sigma_s / dt, axis=0, mode="wrap")
    return x / np.sqrt(np.mean(x**2, axis=0))


def _integrate(R0: np.ndarray, w_B: np.ndarray, dt: float) -> np.ndarray:
    """R_WB on the fine grid: R_{k+1} = R_k Exp((w_k + w_{k+1}) dt / 2)."""
    R = np.empty((w_B.shape[0], 3, 3))
    R[0] = R0
    R[1:] = so3_exp(0.5 * (w_B[:-1] + w_B[1:]) * dt)
    # inclusive prefix product R_0 S_0 S_1 ... S_k by doubling (log2 N vectorised passes)
    shift = 1
    while shift < R.shape[0]:
        R[shift:] = R[:-shift] @ R[shift:]
        shift *= 2
    return R  # each row is a product of <= 2 log2 N rotations: orthonormal to round-off


def _freezes(full, n_freezes: int, rng: np.random.Generator):
    """Freeze intervals of 1.3-2.8 s inside full-motion segments, one per segment at most."""
    out = []
    candidates = [seg for seg in full if seg[1] - seg[0] > 3.0]
    order = rng.permutation(len(candidates))
    for i in order[:n_freezes]:
        a, b = candidates[i]
        d = rng.uniform(1.3, 2.8)
        s = rng.uniform(a, max(a, b - d))
        out.append((float(s), float(min(s + d, b))))
    return tuple(sorted(out))


def make_set(spec: SetSpec) -> HandheldSet:
    """Generate one set from its spec (deterministic in the spec's seed)."""
    rng = np.random.default_rng(spec.seed)
    duration = float(rng.uniform(30.0, 120.0))
    k_fine = max(1, math.ceil(FINE_RATE_HZ / spec.rate_hz))
    dt_f = 1.0 / (spec.rate_hz * k_fine)
    n_imu = int(duration * spec.rate_hz) + 1
    t_f = np.arange((n_imu - 1) * k_fine + 1) * dt_f
    # the motion is a C2 cubic spline through smoothed noise on a 100-Hz knot grid: rates and
    # accelerations on the fine grid are exact derivatives, not finite differences
    t_c = np.arange(0.0, t_f[-1] + 2 * KNOT_S, KNOT_S)
    env, full = _envelope(t_c, rng, duration)
    peak = rng.uniform(2.0, 3.0)  # rad/s, the 99.5th percentile of |w| in the liveliest segment
    w_c = _smooth_noise(t_c, RATE_SMOOTHING_S, rng)
    w_c *= peak / np.quantile(np.linalg.norm(w_c[env > 0.99], axis=1), 0.995) * env[:, None]
    w_B = CubicSpline(t_c, w_c, axis=0)(t_f)
    # small translations: smooth random positions while moving
    p_c = _smooth_noise(t_c, TRANSLATION_SMOOTHING_S, rng) * rng.uniform(0.03, 0.15) * env[:, None]
    a_W = CubicSpline(t_c, p_c, axis=0)(t_f, 2)
    yaw0, tilt_axis, tilt = rng.uniform(-np.pi, np.pi), rng.uniform(-np.pi, np.pi), rng.uniform(0.0, 0.5)
    R0 = so3_exp(np.array([0.0, 0.0, yaw0])) @ so3_exp(tilt * np.array([np.cos(tilt_axis), np.sin(tilt_axis), 0.0]))
    R_f = _integrate(R0, w_B, dt_f)
    sl = slice(None, None, k_fine)
    R_WB, w_imu, a_imu = R_f[sl], w_B[sl], a_W[sl]
    t0_ns = 1_000_000_000
    t_ns = t0_ns + np.round(np.arange(n_imu) * 1e9 / spec.rate_hz).astype(np.int64)
    imu = handheld_imu(spec.rate_hz, spec.bits)
    batch = ImuModel(imu, rng, quantisation_bits=spec.bits or None).measure(t_ns, R_WB, a_imu, w_imu)
    gyro = batch.gyro_B.copy()
    freezes = _freezes(full, spec.n_freezes, rng)
    t_s = np.arange(n_imu) / spec.rate_hz
    frozen = np.zeros(n_imu, dtype=bool)
    for a, b in freezes:
        idx = np.flatnonzero((t_s >= a) & (t_s < b))
        gyro[idx] = gyro[idx[0] - 1]  # the gyros repeat their last reading
        frozen[idx] = True
    return HandheldSet(spec, t_ns, gyro, batch.accel_B, R_WB, w_imu, specific_force_B(R_WB, a_imu), frozen,
                       freezes, imu)


def gravity_direction_B(R_WB: np.ndarray) -> np.ndarray:
    """(N, 3) unit 'down' direction of gravity in the body frame, R_WB^T g_W / |g|."""
    return np.einsum("nji,j->ni", R_WB, G_W / np.linalg.norm(G_W))
