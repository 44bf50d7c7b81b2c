"""Accelerometer tilt update ("gravity"): the mean specific force of a short window as a measurement of
the gravity direction in B.

    z    = mean over the window of the specific force, each sample rotated into the body axes at the
           window's end with the gyro, minus the lever-arm terms of the IMU point (w x (w x t_BI) and
           alpha x t_BI, from the window's rates)
    h(x) = (1 + k_a) * R_WB^T (0, 0, g) + b_a + w x (R_WB^T v_W)     (k_a = 0 without the scale states)

``w x v_B`` is the centripetal part of the body's acceleration (a_B = dv_B/dt + w x v_B), w the window's
mean rate: a robot that turns while it drives (an elbow, a ground robot's turn) does not tilt the
estimate, and with an unknown velocity (IMU only) the term's uncertainty widens the innovation instead.
The rest of the robot's own acceleration (dv_B/dt) is what the model leaves out; the noise says how
large it may be:
per axis ``sigma^2 = floor^2 + sigma_w^2 / N + (c_d d)^2 + max(0, s^2 - sigma_w^2) + (c_w |w|)^2``
with sigma_w the accelerometer's white sigma per sample (quantisation included), s the spread of the
de-rotated force within the window, |w| the mean rate, ``c_w`` = :data:`RATE_SIGMA_M_S2_PER_RAD_S`
(motion that turns the body also accelerates it) and d the larger of the window's ``| |f| - g |`` and
the RMS of ``|f_k| - g`` over the last :data:`CONTEXT_S` (white noise removed): how much the robot has
been accelerating lately, since an acceleration across gravity barely changes |f| at the moment it acts
(``c_d`` = :data:`DEVIATION_FACTOR`). A window with ``| |f| - g |`` or ``|w|`` over its
maximum gives a :class:`Rejection` ("accelerating", "rotating"); non-finite input "nonfinite".
Residual sigma points: ``Y_i = z - ((1 + k_a,i) Exp(dtheta_i)^T R^T g_up + b_a + db_a,i + w x v_B,i)``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from fusion.models._kinematics import body_velocity
from fusion.models.measurement import Measurement, ModelOutput, Rejection
from fusion.state import EBA, NBA, NR, NV

G_M_S2 = 9.80665
RATE_SIGMA_M_S2_PER_RAD_S = 0.3  # unmodelled acceleration per rad/s of body rate (hand-held, turning robots)
DEVIATION_FACTOR = 2.0  # a | |f| - g | deviation comes with perpendicular acceleration of similar size
CONTEXT_S = 1.0  # the recent-acceleration statistic looks back this far


@njit(cache=True)
def residual(x, X, z, params):
    """params = [g, nominal index of k_a (-1: none), error index of k_a, w_x, w_y, w_z]."""
    N = X.shape[0]
    Y = np.empty((N, 3))
    E = np.empty((3, 3))
    vb = np.empty(3)
    wx, wy, wz = params[3], params[4], params[5]
    g = params[0]
    ika = int(params[1])
    eka = int(params[2])
    # u = R^T (0, 0, g): the third row of R (row-major) times g
    ux, uy, uz = x[NR + 6] * g, x[NR + 7] * g, x[NR + 8] * g
    for i in range(N):
        body_velocity(x, X[i], E, vb)  # also leaves Exp(dtheta_i) in E
        c0 = wy * vb[2] - wz * vb[1]
        c1 = wz * vb[0] - wx * vb[2]
        c2 = wx * vb[1] - wy * vb[0]
        for a in range(3):
            h = E[0, a] * ux + E[1, a] * uy + E[2, a] * uz
            if ika >= 0:
                h *= 1.0 + x[ika + a] + X[i, eka + a]
            c = c0 if a == 0 else (c1 if a == 1 else c2)
            Y[i, a] = z[a] - (h + x[NBA + a] + X[i, EBA + a] + c)
    return Y


def predicted(x, w_B=(0.0, 0.0, 0.0), ika: int = -1, g: float = G_M_S2) -> np.ndarray:
    """h(x) at the nominal state (for tests and diagnostics)."""
    R = x[NR:NR + 9].reshape(3, 3)
    h = R.T @ np.array([0.0, 0.0, g])
    if ika >= 0:
        h = h * (1.0 + x[ika:ika + 3])
    return h + x[NBA:NBA + 3] + np.cross(np.asarray(w_B, dtype=np.float64), R.T @ x[NV:NV + 3])


def _rotate(v: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Exp(phi_k) v_k for (N, 3) rotation vectors and vectors (Rodrigues, vectorised)."""
    th = np.linalg.norm(phi, axis=1, keepdims=True)
    small = th[:, 0] < 1e-12
    k = np.where(th > 1e-12, phi / np.where(th > 1e-12, th, 1.0), 0.0)
    c, s = np.cos(th), np.sin(th)
    out = v * c + np.cross(k, v) * s + k * np.sum(k * v, axis=1, keepdims=True) * (1.0 - c)
    out[small] = v[small]
    return out


def derotate_to_end(t: np.ndarray, w_B: np.ndarray, f_B: np.ndarray) -> np.ndarray:
    """Each f_k rotated into the body axes of the last sample: ``Exp(-phi_k) f_k`` with phi_k the rate
    integrated (trapezoid) from t_k to the end (first order in the axis change within the window)."""
    n = t.shape[0]
    if n < 2:
        return f_B.copy()
    inc = 0.5 * (w_B[1:] + w_B[:-1]) * np.diff(t)[:, None]
    phi = np.zeros_like(f_B)
    phi[:-1] = np.cumsum(inc[::-1], axis=0)[::-1]
    return _rotate(f_B, -phi)


class GravityModel:
    """The tilt measurement from a window of IMU samples (``measurement``); see the module text.

    accel_sigma_m_s2: per-sample white sigma of the accelerometer (quantisation included);
    t_BI: the IMU's lever arm in B (m); ika/eka: nominal/error index of k_a (-1: not estimated);
    quantisation_var_m2_s4: the undithered part of the quantisation (it does not average down over the
    window: :func:`fusion.propagation.quantisation_bias_variances`), added to sigma^2."""

    name = "gravity"
    dim = 3

    def __init__(self, accel_sigma_m_s2: float, floor_m_s2: float, max_deviation_m_s2: float, max_rate_rad_s: float,
                 t_BI=(0.0, 0.0, 0.0), ika: int = -1, eka: int = -1, quantisation_var_m2_s4: float = 0.0):
        self.sigma_w = float(accel_sigma_m_s2)
        self.floor = float(floor_m_s2)
        self.max_dev = float(max_deviation_m_s2)
        self.max_rate = float(max_rate_rad_s)
        self.t_BI = np.asarray(t_BI, dtype=np.float64).reshape(3)
        self.quant_var = float(quantisation_var_m2_s4)  # undithered quantisation: does not average down
        self.ika, self.eka = float(ika), float(eka)

    def measurement(self, t: np.ndarray, gyro_B: np.ndarray, accel_B: np.ndarray, b_g: np.ndarray,
                    accel_context_B: np.ndarray | None = None) -> ModelOutput:
        """From the window's sample times (s), rates and specific forces (B axes, at the IMU point), the
        gyro-bias estimate and the specific forces of the last :data:`CONTEXT_S` (None: the window's)."""
        n = t.shape[0]
        if n == 0:
            return Rejection("no_samples")
        if not (np.all(np.isfinite(gyro_B)) and np.all(np.isfinite(accel_B)) and np.all(np.isfinite(b_g))):
            return Rejection("nonfinite")
        w = gyro_B - b_g
        w_mean = w.mean(axis=0)
        rate = float(np.linalg.norm(w_mean))
        if rate > self.max_rate:
            return Rejection("rotating")
        f = derotate_to_end(t, w, accel_B)
        f_mean = f.mean(axis=0)
        dev = abs(float(np.linalg.norm(f_mean)) - G_M_S2)
        if dev > self.max_dev:
            return Rejection("accelerating")
        z = f_mean
        if np.any(self.t_BI != 0.0):
            r = self.t_BI
            alpha = (w[-1] - w[0]) / (t[-1] - t[0]) if n > 1 and t[-1] > t[0] else np.zeros(3)
            z = z - np.cross(w[-1], np.cross(w[-1], r)) - np.cross(alpha, r)
        ctx = accel_B if accel_context_B is None else accel_context_B
        if not np.all(np.isfinite(ctx)):
            return Rejection("nonfinite")
        recent2 = float(np.mean((np.linalg.norm(ctx, axis=1) - G_M_S2) ** 2)) - self.sigma_w ** 2
        dev = max(dev, np.sqrt(max(0.0, recent2)))
        spread2 = float(np.mean(f.var(axis=0))) if n > 1 else 0.0
        var = (self.floor ** 2 + self.quant_var + self.sigma_w ** 2 / n + (DEVIATION_FACTOR * dev) ** 2
               + max(0.0, spread2 - self.sigma_w ** 2) + (RATE_SIGMA_M_S2_PER_RAD_S * rate) ** 2)
        params = np.array([G_M_S2, self.ika, self.eka, w_mean[0], w_mean[1], w_mean[2]])
        return Measurement(residual, z, np.eye(3) * var, params)
