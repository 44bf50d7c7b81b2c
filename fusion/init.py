"""Filter initialisation: from a static interval, or from an external pose.

Static interval (the crawler stands still for ``robot.filter.static_init_s`` at the start):
the mean specific force f gives roll and pitch (R_WB^T e_z g = f - b_a), yaw is set to 0 (the
world frame W is defined by the initial heading), the mean gyro reading is the gyro bias.
The accelerometer bias cannot be told apart from tilt at rest; it keeps its prior and the
tilt error it induces is put into P as a correlation: with R = R_hat Exp(dtheta),
``dtheta = [f]x b_a / |f|^2``, so ``P_theta = J P_ba J^T``, ``P_theta,ba = J P_ba``,
``J = [f]x / |f|^2``.

Start-up decision (``robot.filter.start``; docs/estimator.md "Start-up"): :func:`still_window` judges the
first ``static_init_s`` from the IMU statistics (per-axis spread within ``STILL_K_SIGMA`` of the white
noise including quantisation, ``sqrt(sigma_n^2 + lsb^2 / 12)``; the mean rate small against the gyro-bias
prior; ``|f|`` close to g). Still: the static initialisation above. Moving: :func:`moving_init` at the
window's first sample: the specific force de-rotated into the first sample's frame with the gyro and
averaged gives the gravity direction (roll, pitch), yaw 0, the tilt sigma from the spread of the
de-rotated force, the biases 0 with their full priors (motion is never taken as bias) and the velocity 0
with a wide sigma that the first speed measurements pull in.
"""

from __future__ import annotations

import logging

import numpy as np

from fusion.propagation import quantisation_bias_variances
from fusion.state import NBA, NBG, NP, NR, NV, Layout, new_nominal
from pipeodo.core.errors import PipeodoError
from pipeodo.core.lie import hat, quat_wxyz_to_R, so3_exp

log = logging.getLogger(__name__)

# priors the robot description does not carry (turn-on biases of a BMI088-class IMU)
ACCEL_BIAS_PRIOR_M_S2 = 0.08
GYRO_BIAS_PRIOR_RAD_S = 5e-3
ACCEL_SCALE_PRIOR = 3e-3  # relative, per axis (BMI088 class sensitivity tolerance)
YAW_PRIOR_RAD = 1e-3  # the world frame is defined by the initial heading
VELOCITY_PRIOR_M_S = 0.05  # for an external-pose start while moving: overridden by the caller
STILL_K_SIGMA = 3.0  # still-window test: spread, mean rate and |f| - g within this many sigma
G_M_S2 = 9.80665
MOVING_TILT_FLOOR_M_S2 = 0.02  # least unexplained specific force in a moving start's gravity direction


class InitialisationError(PipeodoError):
    """The static interval is unusable (too short, moving, or non-finite)."""


def rotation_from_gravity(f_B: np.ndarray) -> np.ndarray:
    """R_WB with zero yaw such that R_WB^T (0, 0, |f|) = f (roll and pitch from the specific force)."""
    f = np.asarray(f_B, dtype=np.float64)
    g = f / np.linalg.norm(f)  # body-frame 'up'
    roll = np.arctan2(g[1], g[2])
    pitch = np.arctan2(-g[0], np.hypot(g[1], g[2]))
    cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return Ry @ Rx


def initial_covariance(layout: Layout, encoder_scale_sigmas, theta_sigma=(1e-3, 1e-3, YAW_PRIOR_RAD), pos_sigma=1e-4,
                       vel_sigma=1e-3, bg_sigma=GYRO_BIAS_PRIOR_RAD_S, ba_sigma=ACCEL_BIAS_PRIOR_M_S2) -> np.ndarray:
    n = layout.dim
    P = np.zeros((n, n))
    P[layout.theta, layout.theta] = np.diag(np.asarray(theta_sigma, dtype=float) ** 2)
    P[layout.p, layout.p] = np.eye(3) * pos_sigma ** 2
    P[layout.v, layout.v] = np.eye(3) * vel_sigma ** 2
    P[layout.b_g, layout.b_g] = np.eye(3) * np.square(bg_sigma)
    P[layout.b_a, layout.b_a] = np.eye(3) * np.square(ba_sigma)
    P[layout.scale, layout.scale] = np.diag(np.asarray(encoder_scale_sigmas, dtype=float) ** 2)
    for c in range(layout.n_clones):
        P[layout.clone(c), layout.clone(c)] = np.eye(6) * 1e-12
    if layout.accel_scale:
        P[layout.k_a, layout.k_a] = np.eye(3) * ACCEL_SCALE_PRIOR ** 2
    return P


def _window(gyro_B, accel_B, n_min: int, what: str) -> tuple[np.ndarray, np.ndarray]:
    """The start window's (N, 3) gyro and accel as float64; InitialisationError if shorter than n_min or
    not finite."""
    gyro_B = np.asarray(gyro_B, dtype=np.float64)
    accel_B = np.asarray(accel_B, dtype=np.float64)
    if gyro_B.shape[0] < n_min:
        raise InitialisationError(f"{what} needs at least {n_min} IMU samples (got {gyro_B.shape[0]})")
    if not (np.all(np.isfinite(gyro_B)) and np.all(np.isfinite(accel_B))):
        raise InitialisationError(f"{what}: non-finite IMU samples in the window")
    return gyro_B, accel_B


def static_init(gyro_B: np.ndarray, accel_B: np.ndarray, layout: Layout, encoder_scale_sigmas, gyro_density: float,
                rate_hz: float, quantisation_var=(0.0, 0.0)):
    """(x, P) from IMU samples of a static interval ((N, 3) gyro, (N, 3) accel). quantisation_var: the
    bias-like quantisation variances (gyro, accel) of :func:`fusion.propagation.quantisation_bias_variances`
    (0 for a dithered IMU: today's numbers exactly), added to the gyro- and accelerometer-bias sigmas."""
    gyro_B, accel_B = _window(gyro_B, accel_B, 10, "static initialisation")
    f = accel_B.mean(axis=0)
    fn = np.linalg.norm(f)
    if not (7.0 < fn < 12.5):
        raise InitialisationError(
            f"static initialisation: mean specific force {fn:.2f} m/s^2 is not gravity (moving or saturated?)")
    x = new_nominal(layout)
    R = rotation_from_gravity(f)
    x[NR:NR + 9] = R.ravel()
    x[NBG:NBG + 3] = gyro_B.mean(axis=0)
    N = gyro_B.shape[0]
    sigma_bg = np.sqrt((gyro_density * np.sqrt(rate_hz)) ** 2 / N + 2e-5 ** 2)
    qg, qa = quantisation_var
    if qg > 0.0 or qa > 0.0:
        sigma_bg = np.sqrt(sigma_bg ** 2 + qg)
        P = initial_covariance(layout, encoder_scale_sigmas, bg_sigma=sigma_bg,
                               ba_sigma=np.sqrt(ACCEL_BIAS_PRIOR_M_S2 ** 2 + qa))
    else:
        P = initial_covariance(layout, encoder_scale_sigmas, bg_sigma=sigma_bg)
    J = hat(f) / fn ** 2
    Pba = P[layout.b_a, layout.b_a]
    P[layout.theta, layout.theta] = J @ Pba @ J.T + np.diag([1e-6, 1e-6, YAW_PRIOR_RAD ** 2])
    P[layout.theta, layout.b_a] = J @ Pba
    P[layout.b_a, layout.theta] = (J @ Pba).T
    return x, P


def pose_init(
    quat_wxyz,
    p_WB,
    cov6,
    layout: Layout,
    encoder_scale_sigmas,
    v_W=None,
    v_sigma: float = VELOCITY_PRIOR_M_S,
    b_g=None,
    b_a=None,
):
    """(x, P) from an external pose T_WB with a 6x6 covariance over [dtheta, dp]."""
    x = new_nominal(layout)
    x[NR:NR + 9] = quat_wxyz_to_R(np.asarray(quat_wxyz, dtype=float)).ravel()
    x[NP:NP + 3] = np.asarray(p_WB, dtype=float)
    if v_W is not None:
        x[NV:NV + 3] = np.asarray(v_W, dtype=float)
    if b_g is not None:
        x[NBG:NBG + 3] = b_g
    if b_a is not None:
        x[NBA:NBA + 3] = b_a
    P = initial_covariance(layout, encoder_scale_sigmas, vel_sigma=v_sigma)
    C = np.asarray(cov6, dtype=float)
    P[layout.pose, layout.pose] = 0.5 * (C + C.T)
    return x, P


def white_sigmas(imu_cfg) -> tuple[float, float]:
    """Per-sample white sigma of gyro and accelerometer including quantisation: sqrt(sigma_n^2 + lsb^2 / 12)."""
    r = float(imu_cfg.rate_hz)
    sg = np.hypot(imu_cfg.gyro_noise_density_rad_s_sqrt_hz * np.sqrt(r), imu_cfg.gyro_lsb_rad_s / np.sqrt(12.0))
    sa = np.hypot(imu_cfg.accel_noise_density_m_s2_sqrt_hz * np.sqrt(r), imu_cfg.accel_lsb_m_s2 / np.sqrt(12.0))
    return float(sg), float(sa)


def still_window(gyro_B: np.ndarray, accel_B: np.ndarray, imu_cfg, k: float = STILL_K_SIGMA) -> tuple[bool, str]:
    """(still?, reason) for a window of IMU samples: every axis's spread within k white sigmas, the mean
    rate within k sigma of the gyro-bias prior, |mean f| within k sigma of g (accelerometer-bias prior)."""
    g = np.asarray(gyro_B, dtype=np.float64)
    a = np.asarray(accel_B, dtype=np.float64)
    n = g.shape[0]
    if n < 2 or not (np.all(np.isfinite(g)) and np.all(np.isfinite(a))):
        return False, f"{n} samples, or non-finite ones"
    sg, sa = white_sigmas(imu_cfg)
    g_std, a_std = g.std(axis=0), a.std(axis=0)
    if np.any(g_std > k * sg):
        return False, f"gyro spread {g_std.max():.2g} rad/s > {k:g} x {sg:.2g}"
    if np.any(a_std > k * sa):
        return False, f"accelerometer spread {a_std.max():.2g} m/s^2 > {k:g} x {sa:.2g}"
    w = np.abs(g.mean(axis=0)).max()
    w_max = k * np.sqrt(GYRO_BIAS_PRIOR_RAD_S ** 2 + sg ** 2 / n + quantisation_bias_variances(imu_cfg)[0])
    if w > w_max:
        return False, f"mean rate {w:.3g} rad/s > {w_max:.2g} (turning)"
    dev = abs(float(np.linalg.norm(a.mean(axis=0))) - G_M_S2)
    dev_max = k * np.hypot(np.sqrt(3.0) * ACCEL_BIAS_PRIOR_M_S2, sa / np.sqrt(n))
    if dev > dev_max:
        return False, f"| |f| - g | = {dev:.2f} m/s^2 > {dev_max:.2f}"
    return True, f"IMU still over {n} samples"


def derotated_force(t: np.ndarray, gyro_B: np.ndarray, accel_B: np.ndarray) -> np.ndarray:
    """The specific force of each sample rotated into the first sample's body axes with the gyro
    (midpoint rule, bias unknown and taken as 0): (N, 3) R_0k f_k."""
    n = t.shape[0]
    R = np.eye(3)
    out = np.empty((n, 3))
    out[0] = accel_B[0]
    for i in range(1, n):
        R = R @ so3_exp(0.5 * (gyro_B[i - 1] + gyro_B[i]) * (t[i] - t[i - 1]))
        out[i] = R @ accel_B[i]
    return out


def moving_init(t: np.ndarray, gyro_B: np.ndarray, accel_B: np.ndarray, layout: Layout, encoder_scale_sigmas,
                vel_sigma: float, quantisation_var=(0.0, 0.0)):
    """(x, P, info) at the first sample of a window over which the robot moves (see the module text)."""
    t = np.asarray(t, dtype=np.float64)
    gyro_B, accel_B = _window(gyro_B, accel_B, 2, "moving start")
    f0 = derotated_force(t, gyro_B, accel_B)
    f = f0.mean(axis=0)
    fn = float(np.linalg.norm(f))
    if not (0.5 * G_M_S2 < fn < 1.5 * G_M_S2):
        raise InitialisationError(f"moving start: mean de-rotated specific force {fn:.2f} m/s^2 is not gravity")
    spread = float(np.sqrt(np.mean(np.sum((f0 - f) ** 2, axis=1)) / 3.0))
    tilt_sigma = float(np.sqrt(spread ** 2 + (fn - G_M_S2) ** 2 + MOVING_TILT_FLOOR_M_S2 ** 2)) / fn
    x = new_nominal(layout)
    x[NR:NR + 9] = rotation_from_gravity(f).ravel()
    qg, qa = quantisation_var
    P = initial_covariance(layout, encoder_scale_sigmas, vel_sigma=vel_sigma,
                           bg_sigma=np.sqrt(GYRO_BIAS_PRIOR_RAD_S ** 2 + qg),
                           ba_sigma=np.sqrt(ACCEL_BIAS_PRIOR_M_S2 ** 2 + qa))
    J = hat(f) / fn ** 2
    Pba = P[layout.b_a, layout.b_a]
    P[layout.theta, layout.theta] = J @ Pba @ J.T + np.diag([tilt_sigma ** 2, tilt_sigma ** 2, YAW_PRIOR_RAD ** 2])
    P[layout.theta, layout.b_a] = J @ Pba
    P[layout.b_a, layout.theta] = (J @ Pba).T
    return x, P, {"tilt_sigma_rad": tilt_sigma, "force_spread_m_s2": spread}


class Initialiser:
    """When and from what the filter starts: an external pose (once the IMU reaches its time), or
    the window [first sample, first + ``static_init_s``] once the lag has passed beyond it, so that
    late samples are in (initialisation independent of arrival order). ``robot.filter.start``
    ``auto``: still window -> static start at its end, else a moving start at its first sample;
    ``still``: a window that is not still slides (its oldest half is dropped from the buffer);
    ``moving``: a moving start. :attr:`start` says which start was used (None before)."""

    def __init__(self, robot, layout: Layout, init_pose=None, init_velocity_W=None, max_lag_ns: int = 0):
        self.layout = layout
        self.scale_sigmas = [e.scale_prior_sigma for e in robot.encoders]
        self.static_s = robot.filter.static_init_s
        self.mode = robot.filter.start
        self.moving_vel_sigma = robot.filter.moving_start_velocity_sigma_m_s
        self.imu_cfg = robot.imu
        self.quant_var = quantisation_bias_variances(robot.imu)
        self.gyro_density = robot.imu.gyro_noise_density_rad_s_sqrt_hz
        self.rate_hz = robot.imu.rate_hz
        self.pose = init_pose
        self.velocity_W = init_velocity_W
        self.max_lag_ns = max_lag_ns
        self.start: dict | None = None

    def attempt(self, imu, t0_ns: int, health, witness=None):
        """(x, P, t_s) to start from, or None while the buffer (``fusion.imu_buffer.ImuBuffer``)
        does not allow it yet. witness(t0_s, t1_s) -> reason or None: the speed sensors' say on
        whether the robot moves over the window (an IMU cannot tell a straight constant-speed drive
        from standing still)."""
        n = imu.n
        if self.pose is not None:
            p = self.pose
            t_init = max((int(p.t_ns) - t0_ns) * 1e-9, imu.t[0])
            if imu.t[n - 1] < t_init:
                return None
            x, P = pose_init(p.quat_wxyz, p.p_WB, p.covariance, self.layout, self.scale_sigmas, v_W=self.velocity_W,
                             v_sigma=0.01)
            self.start = {"kind": "pose", "t_s": float(t_init), "reason": "external pose"}
            return x, P, t_init
        t_end = imu.t[0] + self.static_s
        if imu.t[n - 1] < t_end + self.max_lag_ns * 1e-9 - 1e-9:
            return None
        n_win = int(np.searchsorted(imu.t[:n], t_end + 1e-9))
        g, a = imu.g[:n_win], imu.a[:n_win]
        if self.mode == "moving":
            still, why = False, "robot.filter.start = moving"
        else:
            still, why = still_window(g, a, self.imu_cfg)
            auto = self.mode == "auto" and witness is not None
            moving_why = witness(float(imu.t[0]), float(imu.t[n_win - 1])) if still and auto else None
            if moving_why is not None:
                still, why = False, moving_why
        try:
            if still:
                x, P = static_init(g, a, self.layout, self.scale_sigmas, self.gyro_density, self.rate_hz,
                                   self.quant_var)
                self.start = {"kind": "still", "t_s": float(imu.t[n_win - 1]), "reason": why}
                return x, P, imu.t[n_win - 1]
            if self.mode == "still":
                raise InitialisationError(f"start window not still ({why}; robot.filter.start = still)")
            x, P, info = moving_init(imu.t[:n_win], g, a, self.layout, self.scale_sigmas, self.moving_vel_sigma,
                                     self.quant_var)
        except InitialisationError as exc:
            health.reject_input("imu", "init_not_static", imu.t[n - 1])
            log.debug("initialisation deferred: %s", exc)
            imu.drop_front(n // 2)
            return None
        self.start = {"kind": "moving", "t_s": float(imu.t[0]), "reason": why, **info}
        log.info("moving start at t=%.3f s: %s", imu.t[0], why)
        return x, P, imu.t[0]


def reanchor_state(x: np.ndarray, P: np.ndarray, pose) -> None:
    """Replace the pose in (x, P) in place by an external one (``PoseWithCovariance``, e.g. from SLAM).

    Velocity, biases and encoder scales are kept (velocity rotated with the attitude change, as
    it is known in the body frame); cross-covariances of the pose with them are dropped.
    """
    R_new = quat_wxyz_to_R(np.asarray(pose.quat_wxyz, dtype=float))
    v_B = x[Layout.nominal_R].reshape(3, 3).T @ x[Layout.nominal_v]
    x[Layout.nominal_R] = R_new.ravel()
    x[Layout.nominal_p] = np.asarray(pose.p_WB, dtype=float)
    x[Layout.nominal_v] = R_new @ v_B
    C = np.asarray(pose.covariance, dtype=float)
    P[Layout.pose, :] = 0.0
    P[:, Layout.pose] = 0.0
    P[Layout.pose, Layout.pose] = 0.5 * (C + C.T)
