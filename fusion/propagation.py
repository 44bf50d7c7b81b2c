"""IMU propagation: nominal state integrated per IMU sample, error covariance alongside.

Signal model. The IMU samples are point samples of angular rate and specific force; between two
samples the signal is taken as linear, and every integration piece (sample to sample, or to a
measurement time that falls between samples) uses the interpolated value at its midpoint (a
second-order scheme; zero-order hold would lag rotation by half a sample). Before the first and
after the last sample the nearest sample is held. An interval longer than ``gap_s`` between two
samples is an IMU gap: no inertial information is used there (constant velocity, no rotation) and
the process noise is that of the crawler's motion (``gap_q``), not of the sensor.

Nominal (right perturbation, W z up, g_W = (0, 0, -9.80665)):

    w = w_m - b_g,  f = f_m - b_a,  R_mid = R Exp(w dt / 2),  a_W = R_mid f + g_W
    p <- p + v dt + a_W dt^2 / 2,   v <- v + a_W dt,   R <- R Exp(w dt)

Error state (continuous):  dtheta' = -[w]x dtheta - db_g - n_g;  dp' = dv;
dv' = -R [f]x dtheta - R db_a - R n_a;  db_g' = n_bg;  db_a' = n_ba; scales and clones constant.

Covariance propagation, two modes (``robot.filter.covariance_propagation``):

* ``per_sample``: ``P <- F P F^T + Q`` for every piece, with ``F = I + A dt`` (rotation block
  ``Exp(-w dt)``) applied through its sparsity (only the 9 rows of attitude, position and
  velocity differ from I): about 4k multiply-adds for n = 16, ~2 us compiled.
* ``at_update``: the pieces between two measurement times are merged into one step with the
  interval's mean rate and specific force; one covariance step per measurement instead of one per
  sample (4 samples per encoder reading at 200/50 Hz).

Both are measured in tools/bench_filter.py and tools/nees_monte_carlo.py; docs/estimator.md has
the numbers and the choice. Everything here is one numba call per measurement interval
(``propagate``), so the Python cost per IMU sample is only buffering.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from fusion._so3 import exp3, mat_to_quat_wxyz, orthonormalise
from fusion.state import NBA, NBG, NP, NR, NV

G_Z = -9.80665


@njit(cache=True)
def _cov_step(P, dt, wx, wy, wz, fx, fy, fz, Rm, q, gap, gap_q, eka):
    """P <- F P F^T + Q for one step of length dt (see module docstring).

    eka >= 0: error index of the accelerometer scale states k_a (f = (f_m - b_a) / (1 + k_a),
    so dv' = ... - R diag(f) dk_a).
    """
    n = P.shape[0]
    F = np.zeros((9, 15))
    Fk = np.zeros((9, 3))
    dR = np.empty((3, 3))
    if gap:
        for i in range(9):
            F[i, i] = 1.0
        for i in range(3):
            F[3 + i, 6 + i] = dt
    else:
        exp3(wx * dt, wy * dt, wz * dt, dR)
        # Rm @ hat(f)
        Rf = np.empty((3, 3))
        for i in range(3):
            Rf[i, 0] = Rm[i, 1] * fz - Rm[i, 2] * fy
            Rf[i, 1] = -Rm[i, 0] * fz + Rm[i, 2] * fx
            Rf[i, 2] = Rm[i, 0] * fy - Rm[i, 1] * fx
        h = 0.5 * dt * dt
        for i in range(3):
            for j in range(3):
                F[i, j] = dR[j, i]  # Exp(-w dt) = dR^T
                F[3 + i, j] = -h * Rf[i, j]
                F[3 + i, 12 + j] = -h * Rm[i, j]
                F[6 + i, j] = -dt * Rf[i, j]
                F[6 + i, 12 + j] = -dt * Rm[i, j]
            F[i, 9 + i] = -dt
            F[3 + i, 3 + i] = 1.0
            F[3 + i, 6 + i] = dt
            F[6 + i, 6 + i] = 1.0
        if eka >= 0:
            fv = (fx, fy, fz)
            for i in range(3):
                for j in range(3):
                    Fk[3 + i, j] = -h * Rm[i, j] * fv[j]
                    Fk[6 + i, j] = -dt * Rm[i, j] * fv[j]
    FP = np.empty((9, n))
    for i in range(9):
        for j in range(n):
            s = 0.0
            for k in range(15):
                s += F[i, k] * P[k, j]
            if eka >= 0:
                for c in range(3):
                    s += Fk[i, c] * P[eka + c, j]
            FP[i, j] = s
    # new columns 0..8 for all rows: rows 0..8 from FP, rows 9.. from P
    newc = np.empty((n, 9))
    for i in range(n):
        for j in range(9):
            s = 0.0
            if i < 9:
                for k in range(15):
                    s += FP[i, k] * F[j, k]
                if eka >= 0:
                    for c in range(3):
                        s += FP[i, eka + c] * Fk[j, c]
            else:
                for k in range(15):
                    s += P[i, k] * F[j, k]
                if eka >= 0:
                    for c in range(3):
                        s += P[i, eka + c] * Fk[j, c]
            newc[i, j] = s
    for i in range(9):
        for j in range(9, n):
            P[i, j] = FP[i, j]
            P[j, i] = FP[i, j]
    for i in range(9):
        for j in range(9):
            P[i, j] = 0.5 * (newc[i, j] + newc[j, i])
    # process noise
    if gap:
        qg = gap_q[0] * dt
        qa = gap_q[1]
    else:
        qg = q[0] * dt
        qa = q[1]
    for i in range(3):
        P[i, i] += qg
        P[3 + i, 3 + i] += qa * dt * dt * dt / 3.0
        P[3 + i, 6 + i] += qa * dt * dt / 2.0
        P[6 + i, 3 + i] += qa * dt * dt / 2.0
        P[6 + i, 6 + i] += qa * dt
        P[9 + i, 9 + i] += q[2] * dt
        P[12 + i, 12 + i] += q[3] * dt


# long kernel: one pass over the IMU samples with the nominal state, its Jacobian and the covariance in registers
@njit(cache=True)
def propagate(x, P, t0, t1, it, ig, ia, k, n_imu, q, gap_s, gap_q, per_sample, rec_t, rec_x, n_rec, ika=-1, eka=-1):
    """Integrate nominal state x and covariance P from t0 to t1 (seconds) over IMU samples.

    it, ig, ia: sample times (n_imu used), gyro and accelerometer rows; k: index hint (last
    sample at or before t0). q = [sigma_g^2, sigma_a^2, sigma_bg^2, sigma_ba^2] continuous-time
    densities squared; gap_q = [sigma_w^2, sigma_a^2] used across IMU gaps. Each time an IMU sample
    time is reached, (t, p_WB, quat_wxyz) is written to rec_t/rec_x[n_rec] (if capacity allows).
    Returns (k, n_rec).
    """
    R = x[NR:NR + 9].reshape(3, 3).copy()
    Rm = np.empty((3, 3))
    dR = np.empty((3, 3))
    qtmp = np.empty(4)
    if n_imu == 0:
        return k, n_rec
    k = max(k, 0)
    while k + 1 < n_imu and it[k + 1] <= t0:
        k += 1
    while k > 0 and it[k] > t0:
        k -= 1
    t = t0
    # accumulators for at_update
    acc_dt = 0.0
    aw = np.zeros(3)
    af = np.zeros(3)
    R0 = R.copy()
    cap = rec_t.shape[0]
    while t < t1 - 1e-12:
        gap = False
        reached = False
        if t < it[0]:
            tb = min(t1, it[0])
            wx, wy, wz = ig[0, 0], ig[0, 1], ig[0, 2]
            fx, fy, fz = ia[0, 0], ia[0, 1], ia[0, 2]
            if tb >= it[0]:
                reached = True
            kk = -1
        elif k + 1 < n_imu:
            tb = min(t1, it[k + 1])
            span = it[k + 1] - it[k]
            if tb >= it[k + 1]:
                reached = True
            kk = k + 1
            if span > gap_s:
                gap = True
                wx = wy = wz = fx = fy = fz = 0.0
            else:
                u = (0.5 * (t + tb) - it[k]) / span
                wx = ig[k, 0] + u * (ig[k + 1, 0] - ig[k, 0])
                wy = ig[k, 1] + u * (ig[k + 1, 1] - ig[k, 1])
                wz = ig[k, 2] + u * (ig[k + 1, 2] - ig[k, 2])
                fx = ia[k, 0] + u * (ia[k + 1, 0] - ia[k, 0])
                fy = ia[k, 1] + u * (ia[k + 1, 1] - ia[k, 1])
                fz = ia[k, 2] + u * (ia[k + 1, 2] - ia[k, 2])
        else:
            tb = t1
            kk = -2
            wx, wy, wz = ig[k, 0], ig[k, 1], ig[k, 2]
            fx, fy, fz = ia[k, 0], ia[k, 1], ia[k, 2]
        dt = tb - t
        if gap:
            for j in range(3):
                x[NP + j] += x[NV + j] * dt
            if not per_sample and acc_dt > 0:
                _flush(P, acc_dt, aw, af, R0, q, gap_q, eka)
                acc_dt = 0.0
                aw[:] = 0.0
                af[:] = 0.0
            _cov_step(P, dt, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, R, q, True, gap_q, eka)
            R0[:, :] = R
        else:
            wx -= x[NBG]
            wy -= x[NBG + 1]
            wz -= x[NBG + 2]
            fx -= x[NBA]
            fy -= x[NBA + 1]
            fz -= x[NBA + 2]
            if ika >= 0:
                fx /= 1.0 + x[ika]
                fy /= 1.0 + x[ika + 1]
                fz /= 1.0 + x[ika + 2]
            exp3(0.5 * wx * dt, 0.5 * wy * dt, 0.5 * wz * dt, dR)
            Rm[:, :] = R @ dR
            awx = Rm[0, 0] * fx + Rm[0, 1] * fy + Rm[0, 2] * fz
            awy = Rm[1, 0] * fx + Rm[1, 1] * fy + Rm[1, 2] * fz
            awz = Rm[2, 0] * fx + Rm[2, 1] * fy + Rm[2, 2] * fz + G_Z
            h = 0.5 * dt * dt
            x[NP] += x[NV] * dt + h * awx
            x[NP + 1] += x[NV + 1] * dt + h * awy
            x[NP + 2] += x[NV + 2] * dt + h * awz
            x[NV] += awx * dt
            x[NV + 1] += awy * dt
            x[NV + 2] += awz * dt
            if per_sample:
                _cov_step(P, dt, wx, wy, wz, fx, fy, fz, Rm, q, False, gap_q, eka)
            else:
                acc_dt += dt
                aw[0] += wx * dt
                aw[1] += wy * dt
                aw[2] += wz * dt
                af[0] += fx * dt
                af[1] += fy * dt
                af[2] += fz * dt
            R = Rm @ dR
        t = tb
        if reached:
            if kk >= 0:
                k = kk
            if n_rec < cap:
                rec_t[n_rec] = t
                rec_x[n_rec, 0] = x[NP]
                rec_x[n_rec, 1] = x[NP + 1]
                rec_x[n_rec, 2] = x[NP + 2]
                mat_to_quat_wxyz(R, qtmp)
                rec_x[n_rec, 3:7] = qtmp
                n_rec += 1
    if not per_sample and acc_dt > 0:
        _flush(P, acc_dt, aw, af, R0, q, gap_q, eka)
    orthonormalise(R)
    x[NR:NR + 9] = R.ravel()
    return k, n_rec


@njit(cache=True)
def _flush(P, T, aw, af, R0, q, gap_q, eka):
    """One covariance step over a merged interval of length T (at_update mode)."""
    wx, wy, wz = aw[0] / T, aw[1] / T, aw[2] / T
    fx, fy, fz = af[0] / T, af[1] / T, af[2] / T
    dR = np.empty((3, 3))
    exp3(0.5 * wx * T, 0.5 * wy * T, 0.5 * wz * T, dR)
    Rm = R0 @ dR
    _cov_step(P, T, wx, wy, wz, fx, fy, fz, Rm, q, False, gap_q, eka)
    R0[:, :] = Rm @ dR


QUANTISATION_CORRELATION_S = 10.0  # an undithered quantisation error changes on this time scale


def quantisation_bias_variances(imu_cfg) -> tuple[float, float]:
    """(gyro, accelerometer) variance of the part of the quantisation error that behaves as a bias.

    With white noise well above one LSB the rounding error is white (dithered); with noise below an
    LSB (a 10-bit part at rest or turning slowly) the reading stays on one level and the error
    ``<= lsb / 2`` holds until the signal crosses the next level: a slowly varying bias of variance
    ``rho lsb^2 / 12``. ``rho = exp(-2 pi^2 (sigma_n / lsb)^2)`` is the undithered fraction: the
    characteristic function of the Gaussian noise at 2 pi / lsb, which (Widrow's quantisation theorem)
    measures how far the rounding error is from a white uniform one (~0 at 16 bits for the reference
    IMU, taken as exactly 0 below 1e-6; 0.8 for a 10-bit part)."""
    out = []
    for lsb, nd in ((imu_cfg.gyro_lsb_rad_s, imu_cfg.gyro_noise_density_rad_s_sqrt_hz),
                    (imu_cfg.accel_lsb_m_s2, imu_cfg.accel_noise_density_m_s2_sqrt_hz)):
        if lsb <= 0.0:
            out.append(0.0)
            continue
        rho = float(np.exp(-2.0 * np.pi ** 2 * (nd * np.sqrt(imu_cfg.rate_hz) / lsb) ** 2))
        out.append(rho * lsb ** 2 / 12.0 if rho > 1e-6 else 0.0)
    return out[0], out[1]


def noise_densities(imu_cfg, filter_cfg=None) -> np.ndarray:
    """q = [sigma_g^2, sigma_a^2, sigma_bg^2, sigma_ba^2] from the robot's IMU noise figures.

    White noise: the ADC's quantisation is a white error of variance lsb^2 / 12 per sample, i.e. a
    density lsb^2 / (12 rate) added to the sensor's (``imu_cfg.gyro_lsb_rad_s``; 16 bits add ~0.1 %,
    10 bits dominate). The bias instability (flicker floor) is folded into the random walk over a
    100 s horizon so that a first-order random-walk bias model covers it:
    sigma_rw_eff^2 = rw^2 + bi^2 / 100 s, then floored by ``filter_cfg``'s ``*_bias_walk_floor_*``
    (None: no floor), so that a bias never gets more certain than the floor walk allows. The undithered
    part of the quantisation (:func:`quantisation_bias_variances`) wanders as a bias would: it adds
    ``var / QUANTISATION_CORRELATION_S`` to the bias walk.
    """
    rate = float(imu_cfg.rate_hz)
    rw_g = imu_cfg.gyro_random_walk_rad_s2_sqrt_hz ** 2 + imu_cfg.gyro_bias_instability_rad_s ** 2 / 100.0
    rw_a = imu_cfg.accel_random_walk_m_s3_sqrt_hz ** 2 + imu_cfg.accel_bias_instability_m_s2 ** 2 / 100.0
    if filter_cfg is not None:
        rw_g = max(rw_g, filter_cfg.gyro_bias_walk_floor_rad_s2_sqrt_hz ** 2)
        rw_a = max(rw_a, filter_cfg.accel_bias_walk_floor_m_s3_sqrt_hz ** 2)
    qg, qa = quantisation_bias_variances(imu_cfg)
    rw_g += qg / QUANTISATION_CORRELATION_S
    rw_a += qa / QUANTISATION_CORRELATION_S
    return np.array(
        [
            imu_cfg.gyro_noise_density_rad_s_sqrt_hz ** 2 + imu_cfg.gyro_lsb_rad_s ** 2 / (12.0 * rate),
            imu_cfg.accel_noise_density_m_s2_sqrt_hz ** 2 + imu_cfg.accel_lsb_m_s2 ** 2 / (12.0 * rate),
            rw_g,
            rw_a,
        ]
    )
