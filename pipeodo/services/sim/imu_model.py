"""MEMS IMU model: true motion of the body B -> raw gyro and accelerometer samples in the IMU frame I.

Physics (DESIGN.md frames; the IMU is mounted at ``robot.imu.T_BI``: p_B = R_BI p_I + t_BI):

    w_B   true angular rate of B in B,  alpha_B = d w_B / dt
    f_B = R_WB^T (a_W - g_W),  g_W = (0, 0, -9.80665)      true specific force at B's origin
    w_I = R_BI^T w_B
    f_I = R_BI^T (f_B + alpha_B x t_BI + w_B x (w_B x t_BI))   specific force at the IMU's point

(the rigid-body acceleration of the point t_BI; with T_BI = identity, I = B and the model is exactly
the old body-frame one, bit for bit).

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
* then range saturation (clip at +-range) and quantisation to one LSB = range / 2**(bits-1), bits from
  ``robot.imu.resolution_bits`` (16 by default; 0 or ``quantisation_bits=None`` switches it off);
* optionally, freezes: channels marked frozen in a sample repeat their last output (see
  :mod:`pipeodo.services.sim.imu_faults` for the schedule), continued across chunks.

Everything the model draws (scale, misalignment, biases) lives in the sensor's axes I. The true biases
that :meth:`ImuModel.measure` returns (``gyro_bias_B``, historical name) are in I too; the simulator
rotates them into B's axes (R_BI b_I, the frame of the estimator's biases) before writing them.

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


FROM_CONFIG = "config"  # ImuModel(quantisation_bits=FROM_CONFIG): robot.imu.resolution_bits


def imu_point_kinematics(
    T_BI: np.ndarray, w_B: np.ndarray, f_B: np.ndarray, alpha_B: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    """(w_I, f_I) at the IMU's point and in its axes from the body's (N, 3) w_B, f_B, alpha_B.

    f_I = R_BI^T (f_B + alpha_B x t_BI + w_B x (w_B x t_BI)); ``alpha_B`` may be None when t_BI = 0.
    """
    R_BI = T_BI[:3, :3]
    t_BI = T_BI[:3, 3]
    f_P = f_B
    if np.any(t_BI != 0.0):
        if alpha_B is None:
            raise ConfigError("imu model: a lever arm t_BI needs the body's angular acceleration alpha_B")
        f_P = f_B + np.cross(alpha_B, t_BI) + np.cross(w_B, np.cross(w_B, t_BI))
    return w_B @ R_BI, f_P @ R_BI  # rows: (R_BI^T x)^T = x^T R_BI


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
        quantisation_bits: int | str | None = FROM_CONFIG,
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
        bits = cfg.resolution_bits if quantisation_bits == FROM_CONFIG else quantisation_bits
        if bits:
            self.gyro_lsb = cfg.gyro_range_rad_s / 2.0 ** (bits - 1)
            self.accel_lsb = cfg.accel_range_m_s2 / 2.0 ** (bits - 1)
        else:
            self.gyro_lsb = self.accel_lsb = 0.0
        self.T_BI = cfg.T_BI.matrix()
        self.mounted = not np.array_equal(self.T_BI, np.eye(4))
        self._last = None  # (6,) the last output [gyro, accel], for freezes across chunks

    def measure(
        self,
        t_ns: np.ndarray,
        R_WB: np.ndarray,
        a_W: np.ndarray,
        w_B: np.ndarray,
        alpha_B: np.ndarray | None = None,
        frozen: np.ndarray | None = None,
    ) -> ImuBatch:
        """Measure one chunk of truth: t_ns (N,), R_WB (N, 3, 3), a_W (N, 3), w_B (N, 3) of the body B.

        The truth must be sampled at the IMU rate (``cfg.rate_hz``), one sample per measurement;
        the bias processes assume that step. ``alpha_B`` (N, 3), the body's angular acceleration,
        is needed with a lever arm (``cfg.T_BI`` translation); None there falls back to a central
        difference of ``w_B`` over the chunk. ``frozen`` (N, 6) bool over [gx, gy, gz, ax, ay, az]:
        those channels repeat their previous output.
        """
        t_ns = np.asarray(t_ns, dtype=np.int64)
        n = t_ns.shape[0]
        if R_WB.shape != (n, 3, 3) or a_W.shape != (n, 3) or w_B.shape != (n, 3):
            raise ConfigError(
                f"imu model: truth arrays must be R_WB (N,3,3), a_W (N,3), w_B (N,3) with N={n}; "
                f"got {R_WB.shape}, {a_W.shape}, {w_B.shape}"
            )
        rng = self.rng
        w_I = w_B
        f_I = specific_force_B(R_WB, a_W)
        if self.mounted:
            if alpha_B is None and n >= 2 and np.any(self.T_BI[:3, 3] != 0.0):
                alpha_B = np.gradient(w_B, self.dt, axis=0)
            w_I, f_I = imu_point_kinematics(self.T_BI, w_B, f_I, alpha_B)
        b_g = self._gyro_bias.sample(n, rng)
        b_a = self._accel_bias.sample(n, rng)
        gyro = w_I @ self.truth.gyro_C.T + b_g + self.gyro_sigma * rng.standard_normal((n, 3))
        accel = f_I @ self.truth.accel_C.T + b_a + self.accel_sigma * rng.standard_normal((n, 3))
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
        if frozen is not None and n:
            gyro, accel = self._freeze(gyro, accel, np.asarray(frozen, dtype=bool))
        if n:
            self._last = np.concatenate([gyro[-1], accel[-1]])
        return ImuBatch(t_ns, gyro, accel, b_g, b_a, saturated)

    def _freeze(self, gyro: np.ndarray, accel: np.ndarray, frozen: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Frozen channels repeat the last unfrozen output (forward fill, from the previous chunk on)."""
        n = gyro.shape[0]
        if frozen.shape != (n, 6):
            raise ConfigError(f"imu model: frozen must be (N, 6) bool with N={n}; got {frozen.shape}")
        y = np.concatenate([gyro, accel], axis=1)
        prev = self._last if self._last is not None else y[0]
        y = np.concatenate([prev[None], y], axis=0)  # row 0: the value before the chunk
        f = np.concatenate([np.zeros((1, 6), dtype=bool), frozen], axis=0)
        idx = np.where(f, 0, np.arange(n + 1)[:, None])
        idx = np.maximum.accumulate(idx, axis=0)
        y = np.take_along_axis(y, idx, axis=0)[1:]
        return y[:, :3].copy(), y[:, 3:].copy()
