"""MEMS IMU model: true motion -> raw gyro and accelerometer samples in the body frame B.

Physics (DESIGN.md frames, B = IMU):

    w_B   true angular rate of B in B
    f_B = R_WB^T (a_W - g_W),  g_W = (0, 0, -9.80665)      true specific force

Sensor model, per axis triad (gyro and accelerometer drawn independently):

    y = C @ x + b(t) + n,      C = (I + diag(scale)) @ (I + M)

* ``scale``: per-axis scale errors, each drawn N(0, scale_error_ppm * 1e-6) once per run;
* ``M``: axis non-orthogonality, off-diagonal entries drawn N(0, misalignment_rad), zero diagonal;
* ``b(t) = b0 + b_rw(t) + b_gm(t)``: initial bias b0 ~ N(0, initial_bias) per axis, a random walk
  with density ``random_walk`` (discrete step sigma = density * sqrt(dt)), and a first-order
  Gauss-Markov process with steady-state sigma ``bias_instability`` and correlation time
  ``bias_correlation_time_s`` (the flicker floor of the Allan deviation, as is usual in
  simulators);
* ``n``: white noise, discrete sigma = noise_density * sqrt(rate_hz);
* then range saturation (clip at +-range) and, optionally, quantisation to a 16-bit LSB over the
  range (``quantisation_bits``; None switches it off).

The model is stateful so that a long run can be generated in chunks: call :meth:`ImuModel.measure`
on consecutive chunks of truth and the bias processes continue where they stopped. Everything is
vectorised over samples (cumsum for the random walk, a blockwise closed form of the first-order
recursion for the Gauss-Markov process, see :func:`ar1`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from pipeodo.core.config import ImuConfig
from pipeodo.core.errors import ConfigError

log = logging.getLogger(__name__)

G_W = np.array([0.0, 0.0, -9.80665])


@dataclass(frozen=True, slots=True)
class ImuTruthParameters:
    """The true, constant imperfections of one simulated IMU (for tests and NEES)."""

    gyro_C: np.ndarray  # (3, 3) y = C x + b + n
    accel_C: np.ndarray  # (3, 3)
    gyro_scale: np.ndarray  # (3,) relative
    accel_scale: np.ndarray  # (3,)
    gyro_misalignment: np.ndarray  # (3, 3) off-diagonal
    accel_misalignment: np.ndarray  # (3, 3)
    gyro_initial_bias_B: np.ndarray  # (3,) rad/s
    accel_initial_bias_B: np.ndarray  # (3,) m/s^2

    def to_dict(self) -> dict:
        return {k: np.asarray(getattr(self, k)).tolist() for k in self.__slots__}


@dataclass(frozen=True, slots=True)
class ImuBatch:
    """A chunk of simulated IMU output.

    t_ns (N,) int64; gyro_B, accel_B (N, 3) measured; gyro_bias_B, accel_bias_B (N, 3) the
    true additive biases b(t) at each sample; saturated (N,) bool, any axis clipped.
    """

    t_ns: np.ndarray
    gyro_B: np.ndarray
    accel_B: np.ndarray
    gyro_bias_B: np.ndarray
    accel_bias_B: np.ndarray
    saturated: np.ndarray


def specific_force_B(R_WB: np.ndarray, a_W: np.ndarray) -> np.ndarray:
    """f_B = R_WB^T (a_W - g_W) for (N, 3, 3) R_WB and (N, 3) a_W."""
    return np.einsum("nji,nj->ni", R_WB, a_W - G_W)


def ar1(drive: np.ndarray, phi: float, x_prev: np.ndarray) -> np.ndarray:
    """x_k = phi x_{k-1} + drive_k along axis 0, from x_{-1} = x_prev, without a per-sample loop.

    Within a block of B samples, x_{i0+j} = phi^j (phi x_{i0-1} + sum_{m<=j} phi^-m d_m): a cumsum.
    B keeps phi^-B <= e^10, so the scaled terms lose no more than ~1e-12 relative precision.
    """
    n = drive.shape[0]
    out = np.empty_like(drive)
    if n == 0:
        return out
    if phi <= 0.0:
        return drive.copy()
    lam = -np.log(phi)  # > 0
    B = n if lam * n <= 10.0 else max(1, int(10.0 / lam))
    x = np.asarray(x_prev, dtype=np.float64)
    for i0 in range(0, n, B):
        i1 = min(n, i0 + B)
        j = np.arange(i1 - i0, dtype=np.float64)[:, None]
        acc = np.cumsum(np.exp(lam * j) * drive[i0:i1], axis=0)
        out[i0:i1] = np.exp(-lam * j) * (phi * x + acc)
        x = out[i1 - 1]
    return out


class _BiasProcess:
    """b(t) = b0 + random walk + first-order Gauss-Markov, continued across chunks."""

    def __init__(self, b0: np.ndarray, rw_density: float, gm_sigma: float, gm_tau_s: float, dt: float):
        self.rw_state = b0.astype(np.float64).copy()
        self.rw_step = rw_density * np.sqrt(dt)
        self.gm_sigma = gm_sigma
        if gm_sigma > 0:
            self.phi = float(np.exp(-dt / gm_tau_s))
            self.gm_drive = gm_sigma * np.sqrt(1.0 - self.phi**2)
        else:
            self.phi = 0.0
            self.gm_drive = 0.0
        self.gm_state: np.ndarray | None = None  # last GM value (3,)

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        # random walk: b_k = b_{k-1} + step * w_k (the first sample already takes one step)
        rw = self.rw_state + np.cumsum(self.rw_step * rng.standard_normal((n, 3)), axis=0)
        self.rw_state = rw[-1].copy() if n else self.rw_state
        if self.gm_sigma <= 0:
            return rw
        if self.gm_state is None:
            self.gm_state = self.gm_sigma * rng.standard_normal(3)  # stationary start
        drive = self.gm_drive * rng.standard_normal((n, 3))
        gm = ar1(drive, self.phi, self.gm_state)  # x_k = phi x_{k-1} + drive_k
        if n:
            self.gm_state = gm[-1].copy()
        return rw + gm


class ImuModel:
    """A simulated MEMS IMU built from ``robot.imu``; call :meth:`measure` on consecutive chunks."""

    def __init__(
        self,
        cfg: ImuConfig,
        rng: np.random.Generator,
        *,
        bias_correlation_time_s: float = 100.0,
        quantisation_bits: int | None = 16,
    ):
        if bias_correlation_time_s <= 0:
            raise ConfigError(f"imu model: bias_correlation_time_s must be > 0 (got {bias_correlation_time_s})")
        self.cfg = cfg
        self.rng = rng
        self.rate_hz = float(cfg.rate_hz)
        self.dt = 1.0 / self.rate_hz
        sim = cfg.sim

        def misalign(sigma: float) -> np.ndarray:
            M = sigma * rng.standard_normal((3, 3))
            np.fill_diagonal(M, 0.0)
            return M

        g_scale = sim.gyro_scale_error_ppm * 1e-6 * rng.standard_normal(3)
        a_scale = sim.accel_scale_error_ppm * 1e-6 * rng.standard_normal(3)
        g_mis = misalign(sim.misalignment_rad)
        a_mis = misalign(sim.misalignment_rad)
        g_b0 = sim.gyro_initial_bias_rad_s * rng.standard_normal(3)
        a_b0 = sim.accel_initial_bias_m_s2 * rng.standard_normal(3)
        self.truth = ImuTruthParameters(
            gyro_C=(np.eye(3) + np.diag(g_scale)) @ (np.eye(3) + g_mis),
            accel_C=(np.eye(3) + np.diag(a_scale)) @ (np.eye(3) + a_mis),
            gyro_scale=g_scale,
            accel_scale=a_scale,
            gyro_misalignment=g_mis,
            accel_misalignment=a_mis,
            gyro_initial_bias_B=g_b0,
            accel_initial_bias_B=a_b0,
        )
        self._gyro_bias = _BiasProcess(
            g_b0, cfg.gyro_random_walk_rad_s2_sqrt_hz, cfg.gyro_bias_instability_rad_s, bias_correlation_time_s, self.dt
        )
        self._accel_bias = _BiasProcess(
            a_b0, cfg.accel_random_walk_m_s3_sqrt_hz, cfg.accel_bias_instability_m_s2, bias_correlation_time_s, self.dt
        )
        self.gyro_sigma = cfg.gyro_noise_density_rad_s_sqrt_hz * np.sqrt(self.rate_hz)
        self.accel_sigma = cfg.accel_noise_density_m_s2_sqrt_hz * np.sqrt(self.rate_hz)
        if quantisation_bits is not None:
            self.gyro_lsb = cfg.gyro_range_rad_s / 2.0 ** (quantisation_bits - 1)
            self.accel_lsb = cfg.accel_range_m_s2 / 2.0 ** (quantisation_bits - 1)
        else:
            self.gyro_lsb = self.accel_lsb = 0.0

    def measure(self, t_ns: np.ndarray, R_WB: np.ndarray, a_W: np.ndarray, w_B: np.ndarray) -> ImuBatch:
        """Measure one chunk of truth: t_ns (N,), R_WB (N, 3, 3), a_W (N, 3), w_B (N, 3).

        The truth must be sampled at the IMU rate (``cfg.rate_hz``), one sample per measurement;
        the bias processes assume that step.
        """
        t_ns = np.asarray(t_ns, dtype=np.int64)
        n = t_ns.shape[0]
        if R_WB.shape != (n, 3, 3) or a_W.shape != (n, 3) or w_B.shape != (n, 3):
            raise ConfigError(
                f"imu model: truth arrays must be R_WB (N,3,3), a_W (N,3), w_B (N,3) with N={n}; "
                f"got {R_WB.shape}, {a_W.shape}, {w_B.shape}"
            )
        rng = self.rng
        f_B = specific_force_B(R_WB, a_W)
        b_g = self._gyro_bias.sample(n, rng)
        b_a = self._accel_bias.sample(n, rng)
        gyro = w_B @ self.truth.gyro_C.T + b_g + self.gyro_sigma * rng.standard_normal((n, 3))
        accel = f_B @ self.truth.accel_C.T + b_a + self.accel_sigma * rng.standard_normal((n, 3))
        g_range = self.cfg.gyro_range_rad_s
        a_range = self.cfg.accel_range_m_s2
        saturated = np.any(np.abs(gyro) > g_range, axis=1) | np.any(np.abs(accel) > a_range, axis=1)
        if np.any(saturated):
            log.debug("imu: %d of %d samples saturated", int(saturated.sum()), n)
        gyro = np.clip(gyro, -g_range, g_range)
        accel = np.clip(accel, -a_range, a_range)
        if self.gyro_lsb > 0:
            gyro = np.round(gyro / self.gyro_lsb) * self.gyro_lsb
            accel = np.round(accel / self.accel_lsb) * self.accel_lsb
        return ImuBatch(t_ns, gyro, accel, b_g, b_a, saturated)
