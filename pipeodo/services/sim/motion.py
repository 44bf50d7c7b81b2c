"""The true crawler trajectory: speed profile along the pipe plus ride, roll and vibration.

Construction (every number from the scenario's [mission] and [crawler] tables):

1. Travel u(t) along the centreline (:mod:`pipeodo.services.sim.speed_profile`): rest, then legs
   between stops, each leg a cosine acceleration ramp (peak acceleration pi/4 * accel_limit),
   cruise and a mirrored ramp; with ``mission.start_speed_m_s`` > 0 the first leg starts at that
   speed at t = 0 (no rest). Speed ripple and short jerks (surges/stalls) multiply/add while
   moving. Chainage s(t) = start +- u(t). A ground environment is a level network of straights
   and turns: the same path, with no axis offset and no roll wander.
2. Path: a rigid crawler does not follow the centreline's curvature steps at elbow ends; its
   body spans its wheelbase L (``crawler.wheelbase_m``, default 0.2 m), so
   the reference pose is the centreline averaged over the wheelbase with a Hann kernel
   (support [-L/2, L/2]): c~(s) = int c(s + x) k(x) dx, and the frame R~(s) with column 0 along
   c~'(s) (the averaged tangent) and column 2 the averaged column 2 made orthogonal. The
   curvature then ramps smoothly (C1) over L around each elbow end instead of jumping; on
   straights c~ = c, inside a bend the path cuts the corner by sigma^2 / (2 rb) (1.4 mm for
   L = 0.2 m, rb = 0.457 m), and by symmetry an elbow's midpoint keeps its chainage and
   frame. The average is exact to rounding: Gauss-Legendre on each segment's part of the
   window (the centreline is analytic within a segment).
3. Pose: the body B rides at ``axis_offset_m`` from the axis toward the pipe angle
   phi_b(t) = invert angle(s) + slow wander(u); its z axis points from the wall to the axis
   (so it rolls with phi_b), plus roll wobble, pitch/yaw and vertical vibration that scale
   with speed (a parked crawler is exactly still), and the optional motor vibration and shocks of
   :mod:`pipeodo.services.sim.ride`:
   R_WB = R~(s) Rx(phi_b + pi/2 + wobble) Ry(pitch) Rz(yaw) [Rz(pi) when reversing],
   p_WB = c~(s) + R~(s) (0, e cos phi_b, e sin phi_b) + R_WB (0, 0, z_vib).
4. p_WB(t) and the (sign-continuous) quaternion of R_WB(t), sampled at the IMU rate times
   ``oversample`` (>= 200 Hz in the simulator, :func:`truth_oversampling`), are interpolated by
   quintic splines; v_W, a_W are the position spline's derivatives, w_B = 2 vec(q* dq/dt) and
   alpha_B = 2 vec(q* d2q/dt2) of the normalised quaternion spline, so pose, velocity,
   acceleration, rate and angular acceleration are exact derivatives of one another (and
   ``pose_at`` evaluates the same splines at any time, e.g. camera frames).
5. ``wheel_distance_m`` integrates the body's forward speed times (1 + slip_fraction) during
   slip bursts of robot.encoders[0].sim (robot.wheel_odometry.sim without encoders; Poisson in
   distance); ``wheel_speed_m_s`` is its rate. The encoder's and the wheel odometry's scale
   errors are applied by their models, not here.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit
from scipy.interpolate import make_interp_spline

from pipeodo.core.errors import ConfigError
from pipeodo.core.lie import R_to_quat_wxyz, quat_wxyz_to_R, se3_from_Rp
from pipeodo.services.sim import pipe_geometry as pg
from pipeodo.services.sim.ride import extra_ride
from pipeodo.services.sim.scenario import Scenario
from pipeodo.services.sim.speed_profile import mission_phases, profile

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CrawlerTruth:
    """Ground truth at the sample times ``t_s`` (s, from 0), frames as in DESIGN.md."""

    t_s: np.ndarray  # (N,)
    R_WB: np.ndarray  # (N, 3, 3)
    p_WB: np.ndarray  # (N, 3)
    v_W: np.ndarray  # (N, 3)
    a_W: np.ndarray  # (N, 3) kinematic acceleration (gravity not included)
    w_B: np.ndarray  # (N, 3) angular rate of B in B
    s_m: np.ndarray  # (N,) chainage of the nearest centreline point of the path
    wheel_distance_m: np.ndarray  # (N,) signed distance the wheel rolled (slip included)
    slipping: np.ndarray  # (N,) bool, inside a slip burst
    wheel_speed_m_s: np.ndarray | None = None  # (N,) d wheel_distance_m / dt (forward speed, slip included)
    _p_spline: object = field(repr=False, default=None)
    _q_spline: object = field(repr=False, default=None)
    _s_spline: object = field(repr=False, default=None)

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0])

    @property
    def quat_wxyz(self) -> np.ndarray:
        return R_to_quat_wxyz(self.R_WB)

    @property
    def T_WB(self) -> np.ndarray:
        return se3_from_Rp(self.R_WB, self.p_WB)

    def _clip(self, t) -> np.ndarray:
        return np.clip(np.asarray(t, dtype=np.float64), self.t_s[0], self.t_s[-1])

    def pose_at(self, t_s) -> np.ndarray:
        """(..., 4, 4) T_WB at arbitrary times (the same splines as the samples)."""
        t = self._clip(t_s)
        q = self._q_spline(t)
        q = q / np.linalg.norm(q, axis=-1, keepdims=True)
        return se3_from_Rp(quat_wxyz_to_R(q), self._p_spline(t))

    def chainage_at(self, t_s) -> np.ndarray:
        return self._s_spline(self._clip(t_s))

    def state_at(self, t_s) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(R_WB, p_WB, v_W, a_W, w_B) at arbitrary times."""
        t = self._clip(t_s)
        R, w = _rotation_and_rate(self._q_spline, t)
        return R, self._p_spline(t), self._p_spline(t, 1), self._p_spline(t, 2), w

    def angular_acceleration_at(self, t_s) -> np.ndarray:
        """(..., 3) alpha_B = d w_B / dt at arbitrary times, analytic from the quaternion spline."""
        return _angular_acceleration(self._q_spline, self._clip(t_s))

    def wheel_speed_at(self, t_s) -> np.ndarray:
        """Forward wheel speed (slip included), linear between the samples."""
        return np.interp(np.asarray(t_s, dtype=np.float64), self.t_s, self.wheel_speed_m_s)


# --------------------------------------------------------------------------------------
# the wheelbase-averaged centreline
# --------------------------------------------------------------------------------------
WHEELBASE_DEFAULT_M = 0.2  # the scenario default of crawler.wheelbase_m
_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)


@njit(cache=True)
def _wheelbase_average(S, seg, L, xg, wg, out_c, out_M):
    """Hann-weighted averages over [s - L/2, s + L/2] of the centre c and of R_WP (row-major 9)."""
    fr = np.empty(12)
    n = seg.shape[0]
    for i in range(S.shape[0]):
        s = S[i]
        a = s - 0.5 * L
        b = s + 0.5 * L
        for j in range(3):
            out_c[i, j] = 0.0
        for j in range(9):
            out_M[i, j] = 0.0
        k = pg.seg_index(seg, a)
        lo = a
        while True:
            hi = b
            if k < n - 1 and seg[k + 1, 0] < b:
                hi = seg[k + 1, 0]
            if hi > lo:
                half = 0.5 * (hi - lo)
                mid = 0.5 * (hi + lo)
                for q in range(xg.shape[0]):
                    x = mid + half * xg[q]
                    wk = half * wg[q] * (1.0 + math.cos(2.0 * math.pi * (x - s) / L)) / L
                    pg.frame_at(seg, k, x, fr)
                    for j in range(3):
                        out_c[i, j] += wk * fr[j]
                    for j in range(9):
                        out_M[i, j] += wk * fr[3 + j]
            if hi >= b or k >= n - 1:
                break
            lo = hi
            k += 1


def wheelbase_centreline(world, s, wheelbase_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(N,) chainage -> ((N, 3) c~, (N, 3, 3) R~): the centreline and pipe frame averaged over
    the wheelbase (module docstring, step 2); ``wheelbase_m`` 0 gives the centreline itself."""
    S = np.ascontiguousarray(np.asarray(s, dtype=np.float64).ravel())
    if wheelbase_m <= 0.0:
        return world.centreline(S)
    c = np.empty((S.size, 3))
    M = np.empty((S.size, 9))
    _wheelbase_average(S, world.seg, float(wheelbase_m), _GL_X, _GL_W, c, M)
    M = M.reshape(-1, 3, 3)
    t = M[:, :, 0] / np.linalg.norm(M[:, :, 0], axis=1, keepdims=True)
    z = M[:, :, 2] - np.einsum("ni,ni->n", M[:, :, 2], t)[:, None] * t
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    R = np.stack([t, np.cross(z, t), z], axis=-1)
    return c, R


def _rx(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    R[..., 0, 0] = 1.0
    R[..., 1, 1], R[..., 1, 2], R[..., 2, 1], R[..., 2, 2] = c, -s, s, c
    return R


def _ry(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    R[..., 1, 1] = 1.0
    R[..., 0, 0], R[..., 0, 2], R[..., 2, 0], R[..., 2, 2] = c, s, -s, c
    return R


def _rz(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    R[..., 2, 2] = 1.0
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1] = c, -s, s, c
    return R


def _multisine(t: np.ndarray, f0: float, rng: np.random.Generator, n: int = 3) -> np.ndarray:
    """Unit-RMS sum of n sinusoids around f0 (0.7 f0 .. 1.4 f0) with random phases."""
    freqs = f0 * rng.uniform(0.7, 1.4, n)
    ph = rng.uniform(0, 2 * np.pi, n)
    out = np.zeros_like(t)
    for f, p in zip(freqs, ph):
        out += np.sin(2 * np.pi * f * t + p)
    return out * math.sqrt(2.0 / n)


def _rotation_and_rate(q_spline, t) -> tuple[np.ndarray, np.ndarray]:
    q = q_spline(t)
    dq = q_spline(t, 1)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    qh = q / n
    dqh = dq / n - q * (np.sum(q * dq, axis=-1, keepdims=True) / n**3)
    # w_B = 2 vec(conj(qh) * dqh)
    w0, v = qh[..., :1], qh[..., 1:]
    dw0, dv = dqh[..., :1], dqh[..., 1:]
    w_B = 2.0 * (w0 * dv - dw0 * v - np.cross(v, dv))
    return quat_wxyz_to_R(qh), w_B


def _angular_acceleration(q_spline, t) -> np.ndarray:
    """alpha_B = d/dt 2 vec(qh* dqh) = 2 vec(qh* ddqh) (the qh'* qh' term is a scalar)."""
    q, dq, ddq = q_spline(t), q_spline(t, 1), q_spline(t, 2)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    qd = np.sum(q * dq, axis=-1, keepdims=True)
    ddqh = (ddq / n - 2.0 * dq * qd / n**3 - q * (np.sum(dq * dq, axis=-1, keepdims=True)
            + np.sum(q * ddq, axis=-1, keepdims=True)) / n**3 + 3.0 * q * qd**2 / n**5)
    qh = q / n
    w0, v = qh[..., :1], qh[..., 1:]
    return 2.0 * (w0 * ddqh[..., 1:] - ddqh[..., :1] * v - np.cross(v, ddqh[..., 1:]))


MIN_TRUTH_RATE_HZ = 200.0  # the truth is sampled at a multiple of the IMU rate at least this fast


def truth_oversampling(imu_rate_hz: float) -> int:
    """Truth samples per IMU sample: 1 from 200 Hz up (as always), else enough for >= 200 Hz."""
    return max(1, int(math.ceil(MIN_TRUTH_RATE_HZ / float(imu_rate_hz) - 1e-9)))


def simulate_motion(
    scenario: Scenario,
    world,
    rate_hz: float | None = None,
    rng: np.random.Generator | None = None,
    duration_s: float | None = None,
    oversample: int = 1,
) -> CrawlerTruth:
    """True trajectory from t = 0, sampled at ``rate_hz`` (default robot.imu.rate_hz) times
    ``oversample``; the samples k * oversample fall on the ``rate_hz`` grid and the last sample is one
    of them (the IMU samples every ``oversample``-th truth sample, see :func:`truth_oversampling`)."""
    base = float(rate_hz if rate_hz is not None else scenario.robot.imu.rate_hz)
    if base < 10.0:
        raise ConfigError(f"simulate_motion: rate_hz {base} is below 10 Hz; use at least the IMU rate")
    if oversample < 1:
        raise ConfigError(f"simulate_motion: oversample must be >= 1 (got {oversample})")
    rate = base * oversample
    rng = rng if rng is not None else np.random.default_rng(scenario.seed)
    cr = scenario.crawler
    m = scenario.mission
    phases, s0, sign = mission_phases(scenario, world.length_m)
    total = sum(p[1] for p in phases)
    if m.duration_s is not None:
        total = m.duration_s
    if duration_s is not None:
        total = min(total, float(duration_s))
    n = (int(math.floor(total * base + 1e-9))) * oversample + 1
    if n < 8:
        raise ConfigError(f"simulate_motion: duration {total} s is too short (need at least 8 samples)")
    t = np.arange(n) / rate
    u_base, v_base = profile(t, phases)
    moving = v_base / m.cruise_speed_m_s  # 0 at rest, ~1 cruising

    # speed ripple and jerks, integrated (trapezoid at the sample rate; the spline follows)
    dv = m.cruise_speed_m_s * cr.speed_ripple * _multisine(t, 1.0 / cr.speed_ripple_period_s, rng) * moving
    n_jerk = rng.poisson(cr.jerks_per_min * total / 60.0)
    tj = rng.uniform(0.0, total, n_jerk)
    aj = cr.jerk_speed_m_s * rng.choice([-1.0, 1.0], n_jerk) * rng.uniform(0.5, 1.0, n_jerk)
    for tc, a in zip(tj, aj):
        x = (t - tc) / cr.jerk_duration_s
        win = np.where(np.abs(x) < 0.5, np.cos(np.pi * x) ** 2, 0.0)
        dv += a * win * np.clip(moving, 0.0, 1.0)
    speed = np.maximum(v_base + dv, 0.0)
    u = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) / rate)])
    s = s0 + sign * u

    wheelbase = float(cr.wheelbase_m)
    c, R_WP = wheelbase_centreline(world, s, wheelbase)
    g_P = -R_WP[:, 2, :]  # gravity direction in the (averaged) pipe frame, as PipeWorld.invert_angle
    phi_inv = np.unwrap(np.arctan2(g_P[:, 2], g_P[:, 1]))
    cruise_dist = m.cruise_speed_m_s * cr.roll_wander_period_s
    ground = scenario.environment.kind == "ground"  # flat ground: no roll wander, B on the path itself
    wander = (0.0 if ground else math.radians(cr.roll_wander_deg)) * _multisine(u / cruise_dist, 1.0, rng, 2)
    phi_b = phi_inv + wander
    wobble = math.radians(cr.roll_wobble_deg) * _multisine(t, cr.roll_wobble_hz, rng) * moving
    pitch = cr.vibration_rad * _multisine(t, cr.vibration_hz, rng) * moving
    yaw = cr.vibration_rad * _multisine(t, cr.vibration_hz, rng) * moving
    z_vib = cr.vibration_m * _multisine(t, cr.vibration_hz, rng) * moving
    d_pitch, d_yaw, d_z = extra_ride(cr, t, u, m.cruise_speed_m_s, moving, rng)  # off by default: no draws
    if cr.motor_vibration_hz > 0 or cr.shocks_per_100m > 0:
        pitch, yaw, z_vib = pitch + d_pitch, yaw + d_yaw, z_vib + d_z

    R_PB = _rx(phi_b + 0.5 * np.pi + wobble) @ _ry(pitch) @ _rz(yaw)
    if sign < 0:
        R_PB = R_PB @ _rz(np.full_like(t, np.pi))
    R_WB = R_WP @ R_PB
    e = 0.0 if ground else cr.axis_offset_m
    off_P = np.stack([np.zeros_like(t), e * np.cos(phi_b), e * np.sin(phi_b)], axis=-1)
    p = c + (R_WP @ off_P[..., None])[..., 0] + R_WB[..., :, 2] * z_vib[:, None]

    q = R_to_quat_wxyz(R_WB)
    flip = np.concatenate([[1.0], np.sign(np.sum(q[1:] * q[:-1], axis=1))])
    q = q * np.cumprod(np.where(flip == 0, 1.0, flip))[:, None]
    p_spl = make_interp_spline(t, p, k=5)
    q_spl = make_interp_spline(t, q, k=5)
    s_spl = make_interp_spline(t, s, k=3)
    R_s, w_B = _rotation_and_rate(q_spl, t)
    v_W = p_spl(t, 1)
    a_W = p_spl(t, 2)

    wheel, wheel_rate, slipping = _wheel(scenario.robot, t, u, v_W, R_s, rng, rate)
    log.debug("crawler truth: %d samples at %.0f Hz, %.2f m travelled", n, rate, u[-1])
    return CrawlerTruth(t, R_s, p_spl(t), v_W, a_W, w_B, s, wheel, slipping, wheel_speed_m_s=wheel_rate,
                        _p_spline=p_spl, _q_spline=q_spl, _s_spline=s_spl)


def _slip_process(robot):
    """The slip bursts of the wheels: robot.encoders[0].sim, or robot.wheel_odometry.sim without encoders."""
    return robot.encoders[0].sim if robot.encoders else robot.wheel_odometry.sim


def _wheel(robot, t, u, v_W, R_WB, rng, rate) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(wheel distance, wheel speed, slipping) with slip bursts Poisson in distance (module docstring, 5)."""
    n = t.size
    slip_w = np.zeros(n)
    es = _slip_process(robot)
    n_slip = rng.poisson(es.slip_bursts_per_100m * abs(u[-1]) / 100.0)
    if n_slip and es.slip_burst_duration_s > 0:
        u_c = rng.uniform(0.0, u[-1], n_slip)
        t_c = np.interp(u_c, u, t)
        for tc in t_c:
            x = (t - tc) / es.slip_burst_duration_s
            slip_w = np.maximum(slip_w, np.where(np.abs(x) < 0.5, np.cos(np.pi * x) ** 2, 0.0))
    v_fwd = np.einsum("ni,ni->n", v_W, R_WB[:, :, 0])
    wheel_rate = v_fwd * (1.0 + es.slip_fraction * slip_w)
    wheel = np.concatenate([[0.0], np.cumsum(0.5 * (wheel_rate[1:] + wheel_rate[:-1]) / rate)])
    slipping = (slip_w > 0.05) & (np.abs(v_fwd) > 1e-4)
    return wheel, wheel_rate, slipping
