"""CAN wheel/tether encoder: distance increments from unwrapped ticks, with an estimated scale.

Between two readings k-1, k of one encoder (decoded from CAN by ``drivers.can.decode`` in the
pipeline), the counter increment is unwrapped modulo ``2**bits``
(``d = ((t_k - t_{k-1} + 2^(b-1)) mod 2^b) - 2^(b-1)``), turned into the nominal distance
``dd = d * metres_per_tick * direction`` and into the mean forward speed ``z = dd / dt``.

    h(x) = (R_WB^T v_W + w_B x c_B)_x / s      s: scale state, true / nominal metres per tick

where ``c_B`` is the encoder's ``contact_point_B_m`` (where the wheel or tether meets the wall) and
``w_B = w_m - b_g`` the bias-corrected gyro rate near the stamp, which the caller provides; a zero
contact point (the reference crawler) is the body origin's speed, ``(R_WB^T v_W)_x / s``.

R = 2 sigma_r^2 / dt^2 (two readings, each with the configured ``distance_noise_m``) plus
``(a_max dt / 2)^2`` for the mean-versus-end-of-interval velocity difference.

Faults handled before the update (rejected, reported, the counter re-based):
* a jump: an implied speed above ``max_speed_m_s`` (e.g. a million ticks in 20 ms);
* a duplicate or non-increasing stamp; a gap longer than ``max_gap_s`` (no increment is formed).

Slip (the wheel turns more than the crawler travels): the chi-square gate rejects an encoder
speed that disagrees with the IMU-propagated speed; a rejection with ``|z| > |z_hat|`` opens a
slip burst of ``slip_hold_s`` during which R is inflated by ``slip_inflation`` (down-weighted,
not fused blindly), extended by every further rejection. After ``max_consecutive_rejects``
rejections in a row the next reading is fused with the inflated R regardless of the gate, so a
filter whose velocity drifted re-locks instead of rejecting forever.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from fusion.errors import EstimatorError
from fusion.models._kinematics import body_velocity
from fusion.models.measurement import Measurement, ModelOutput, Rejection
from fusion.state import EBG, ES, NS, Layout


@njit(cache=True)
def residual(x, X, z, params):
    """Y[i] = z - (v_B,i + w_i x c_B)_x / s_i; params[0] = index of this encoder's scale state, then
    (only with a contact point) w_B (3) and c_B (3), w_i = w_B - db_g,i."""
    N = X.shape[0]
    j = int(params[0])
    arm = params.shape[0] > 1
    Y = np.empty((N, 1))
    E = np.empty((3, 3))
    vb = np.empty(3)
    for i in range(N):
        body_velocity(x, X[i], E, vb)
        s = x[NS + j] + X[i, ES + j]
        u = vb[0]
        if arm:
            u += (params[2] - X[i, EBG + 1]) * params[6] - (params[3] - X[i, EBG + 2]) * params[5]
        Y[i, 0] = z[0] - u / s
    return Y


class EncoderModel:
    """Per-encoder bookkeeping (unwrap, faults, slip bursts) around the compiled residual."""

    dim = 1

    def __init__(
        self,
        cfg,
        index: int,
        *,
        max_speed_m_s: float = 3.0,
        max_gap_s: float = 1.0,
        accel_max_m_s2: float = 0.5,
        slip_hold_s: float = 1.0,
        slip_inflation: float = 400.0,
        max_consecutive_rejects: int = 25,
    ):
        self.cfg = cfg
        self.name = f"encoder:{cfg.name}"
        self.index = index
        self.metres_per_tick = cfg.metres_per_tick * cfg.direction
        self.sigma_r = cfg.distance_noise_m
        self.max_speed = max_speed_m_s
        self.max_gap_s = max_gap_s
        self.accel_max = accel_max_m_s2
        self.slip_hold_s = slip_hold_s
        self.slip_inflation = slip_inflation
        self.max_rejects = max_consecutive_rejects
        self.params = np.array([float(index)])
        self.contact_B = np.asarray(cfg.contact_point_B_m, dtype=np.float64)
        self.has_contact_arm = bool(np.any(self.contact_B != 0.0))
        self.modulus = None
        # mutable state (snapshot/restore for the queue's rewind)
        self.last_ticks: int | None = None
        self.last_t: float = 0.0
        self.last_motion_t: float = -np.inf
        self.slip_until: float = -np.inf
        self.consecutive_rejects = 0
        self.bursts = 0
        self.total_distance_nominal_m = 0.0

    # -- rewind support ------------------------------------------------------------------
    def snapshot(self):
        return (
            self.last_ticks,
            self.last_t,
            self.last_motion_t,
            self.slip_until,
            self.consecutive_rejects,
            self.bursts,
            self.total_distance_nominal_m,
        )

    def restore(self, s) -> None:
        (self.last_ticks, self.last_t, self.last_motion_t, self.slip_until, self.consecutive_rejects, self.bursts,
         self.total_distance_nominal_m) = s

    # -- measurement ---------------------------------------------------------------------
    def unwrap(self, ticks: int, bits: int) -> int:
        m = 1 << bits
        return ((ticks - self.last_ticks + (m >> 1)) % m) - (m >> 1)

    def in_slip(self, t: float) -> bool:
        return t < self.slip_until

    def still_for(self, t: float) -> float:
        """Seconds since the counter last moved (0 if never read)."""
        if self.last_ticks is None:
            return 0.0
        return t - self.last_motion_t

    def set_reference(self, t: float, ticks: int) -> None:
        """Use a reading only as the reference of the next increment (readings before the start)."""
        if self.last_ticks is None or t > self.last_t:
            self.last_ticks, self.last_t = int(ticks), t
            self.last_motion_t = t

    def _params(self, w_B) -> np.ndarray:
        if not self.has_contact_arm:
            return self.params
        if w_B is None:
            raise EstimatorError(f"{self.name}: contact_point_B_m = {tuple(self.contact_B)} m is not the body origin, "
                                 "so the encoder measurement needs the body rate w_B near the stamp (got None)")
        return np.concatenate([self.params, np.asarray(w_B, dtype=np.float64).reshape(3), self.contact_B])

    def measurement(self, t: float, ticks: int, bits: int, w_B: np.ndarray | None = None) -> ModelOutput:
        """The speed measurement of the increment since the last reading, or a rejection
        ('first', 'duplicate', 'gap', 'jump') when no increment is fused. w_B: bias-corrected gyro rate
        near t (rad/s, B), needed when the contact point is not the body origin."""
        if self.last_ticks is None:
            self.last_ticks, self.last_t = int(ticks), t
            self.last_motion_t = t
            return Rejection("first")
        dt = t - self.last_t
        if dt <= 0.0:
            return Rejection("duplicate")
        d = self.unwrap(int(ticks), bits)
        self.last_ticks, self.last_t = int(ticks), t
        if dt > self.max_gap_s:
            return Rejection("gap")
        dd = d * self.metres_per_tick
        z = dd / dt
        if not np.isfinite(z) or abs(z) > self.max_speed:
            return Rejection("jump")
        if d != 0:
            self.last_motion_t = t
        self.total_distance_nominal_m += dd
        var = 2.0 * self.sigma_r ** 2 / (dt * dt) + (0.5 * self.accel_max * dt) ** 2
        force = False
        if self.in_slip(t):
            var *= self.slip_inflation
        if self.consecutive_rejects >= self.max_rejects:
            var *= self.slip_inflation
            force = True
        return Measurement(residual, np.array([z]), np.array([[var]]), self._params(w_B), force)

    def predicted_speed(self, x: np.ndarray, w_B: np.ndarray | None = None) -> float:
        """The speed the encoder should read at the nominal state x (w_B as in :meth:`measurement`)."""
        R = x[Layout.nominal_R].reshape(3, 3)
        u = (R.T @ x[Layout.nominal_v])[0]
        if self.has_contact_arm and w_B is not None:
            u += float(np.cross(np.asarray(w_B, dtype=np.float64), self.contact_B)[0])
        return float(u / x[Layout.nominal_scale_start + self.index])

    def after_update(self, t: float, accepted: bool, z: float, z_hat: float) -> bool:
        """Slip bookkeeping; returns True if this reading opened a new slip burst."""
        if accepted:
            self.consecutive_rejects = 0
            return False
        self.consecutive_rejects += 1
        if abs(z) > abs(z_hat):
            new = not self.in_slip(t)
            self.slip_until = t + self.slip_hold_s
            if new:
                self.bursts += 1
            return new
        return False
