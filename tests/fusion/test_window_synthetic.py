"""Synthetic truth for the keyframe-window tests (and tools/bench_window.py), and its own checks.

Two analytic crawler trajectories with closed-form pose, velocity, acceleration and body rate,
the body x axis always along the velocity (non-holonomic exactly):

* ``curve``: a helix (curve radius r, climb c per radian) at a varying speed, rolling:
  ``psi(t) = w t + A sin(W t)``, ``p = [r sin psi, r (1 - cos psi), c psi]``,
  ``R = Rz(psi) Ry(beta) Rx(gamma(t))``, ``w_B = Rx^T Ry^T e_z psi' + gamma' e_x``;
* ``straight``: a straight pipe (axis a_W, centre point c_W), the body offset from the axis,
  ``p = c_W + o_W + L psi(t) a_W``, ``R = R0 Rx(gamma(t))``.

IMU samples are made from these with the robot's noise densities and biases that are constant
between keyframes and random-walk at keyframes (the model of the window's factors).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fusion.propagation import noise_densities
from fusion.state import GRAVITY_W
from fusion.window.variables import WindowState
from pipeodo.core.lie import so3_exp, so3_log


def _Rx(a):
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(np.shape(a) + (3, 3))
    R[..., 0, 0] = 1
    R[..., 1, 1] = c
    R[..., 1, 2] = -s
    R[..., 2, 1] = s
    R[..., 2, 2] = c
    return R


def _Ry(a):
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(np.shape(a) + (3, 3))
    R[..., 1, 1] = 1
    R[..., 0, 0] = c
    R[..., 0, 2] = s
    R[..., 2, 0] = -s
    R[..., 2, 2] = c
    return R


def _Rz(a):
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(np.shape(a) + (3, 3))
    R[..., 2, 2] = 1
    R[..., 0, 0] = c
    R[..., 0, 1] = -s
    R[..., 1, 0] = s
    R[..., 1, 1] = c
    return R


@dataclass
class Truth:
    kind: str = "curve"
    r: float = 2.0
    c: float = 0.05
    w: float = 0.1
    A: float = 0.05
    W: float = 1.0
    G: float = 0.1
    Gw: float = 2.0
    phase: float = 0.0

    @property
    def L(self) -> float:
        return float(np.hypot(self.r, self.c))

    # straight-pipe geometry
    R0 = _Rz(0.3) @ _Ry(-0.05)
    c_W = np.array([1.0, -2.0, 0.5])
    o_W = _Rz(0.3) @ _Ry(-0.05) @ np.array([0.0, 0.01, -0.02])

    @property
    def axis_W(self):
        return self.R0[:, 0].copy()

    def psi(self, t):
        s, c = np.sin(self.W * t), np.cos(self.W * t)
        return self.w * t + self.A * s, self.w + self.A * self.W * c, -self.A * self.W ** 2 * s

    def at(self, t):
        """(R_WB, p_WB, v_W, a_W, w_B) at times t (N,)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        ps, ps1, ps2 = self.psi(t)
        g = self.G * np.sin(self.Gw * t + self.phase)
        g1 = self.G * self.Gw * np.cos(self.Gw * t + self.phase)
        ex = np.array([1.0, 0.0, 0.0])
        if self.kind == "curve":
            r, c = self.r, self.c
            beta = -np.arcsin(c / self.L)
            Ryb = _Ry(np.full_like(t, beta))
            R = _Rz(ps) @ Ryb @ _Rx(g)
            tang = np.stack([r * np.cos(ps), r * np.sin(ps), np.full_like(t, c)], axis=1)
            p = np.stack([r * np.sin(ps), r * (1 - np.cos(ps)), c * ps], axis=1)
            v = ps1[:, None] * tang
            normal = np.stack([-r * np.sin(ps), r * np.cos(ps), np.zeros_like(t)], axis=1)
            a = ps2[:, None] * tang + (ps1 ** 2)[:, None] * normal
            ez = np.array([0.0, 0.0, 1.0])
            wB = (np.swapaxes(_Rx(g), -1, -2) @ (_Ry(beta).T @ ez))[..., :] * ps1[:, None] + g1[:, None] * ex
        else:
            L = self.L
            aW = self.axis_W
            R = self.R0 @ _Rx(g)
            p = self.c_W + self.o_W + (L * ps)[:, None] * aW
            v = (L * ps1)[:, None] * aW
            a = (L * ps2)[:, None] * aW
            wB = g1[:, None] * ex
        return R, p, v, a, wB

    def arc(self, t0, t1) -> float:
        """Distance travelled between t0 and t1 (the speed never changes sign)."""
        return self.L * float(self.psi(t1)[0] - self.psi(t0)[0])


def imu_samples(truth: Truth, t0: float, t1: float, rate_hz: float, bg_fn, ba_fn, sigma_g=0.0, sigma_a=0.0, rng=None):
    """(t, gyro_B, accel_B) from truth on [t0, t1] at rate_hz; bias functions of t (N,) -> (N, 3)."""
    n = round((t1 - t0) * rate_hz) + 1
    t = t0 + np.arange(n) / rate_hz
    R, _, _, a, wB = truth.at(t)
    f = (np.swapaxes(R, -1, -2) @ (a - GRAVITY_W)[..., None])[..., 0]
    g = wB + bg_fn(t)
    acc = f + ba_fn(t)
    if sigma_g > 0 or sigma_a > 0:
        dt = 1.0 / rate_hz
        g = g + rng.normal(size=g.shape) * sigma_g / np.sqrt(dt)
        acc = acc + rng.normal(size=acc.shape) * sigma_a / np.sqrt(dt)
    return t, g, acc


def true_deltas(truth: Truth, t0: float, t1: float):
    """Preintegrated deltas (dR, dv, dp) of the true motion (no bias, no noise)."""
    R, p, v, _, _ = truth.at(np.array([t0, t1]))
    dt = t1 - t0
    dR = R[0].T @ R[1]
    dv = R[0].T @ (v[1] - v[0] - GRAVITY_W * dt)
    dp = R[0].T @ (p[1] - p[0] - v[0] * dt - 0.5 * GRAVITY_W * dt * dt)
    return dR, dv, dp


def sample_psd(rng, C):
    lam, U = np.linalg.eigh(0.5 * (C + C.T))
    return U @ (np.sqrt(np.clip(lam, 0, None)) * rng.normal(size=lam.shape))


def prior_cov(E=1):
    return np.diag(np.r_[[0.01 ** 2, 0.01 ** 2, 0.03 ** 2], [0.05 ** 2] * 3, [0.02 ** 2] * 3, [5e-4 ** 2] * 3,
                         [0.02 ** 2] * 3, [0.02 ** 2] * E])


def icp_cov(R_B0W=None, degenerate=True):
    """ICP increment covariance over [dtheta, dp]: roll about and translation along body x unobserved."""
    C = np.diag([2e-3 ** 2, 2e-3 ** 2, 2e-3 ** 2, 5e-3 ** 2, 3e-3 ** 2, 3e-3 ** 2])
    if degenerate:
        C[0, 0] = 0.0
        C[3, 3] = 0.0
    return C


@dataclass
class Problem:
    window: object
    truth_last: np.ndarray  # true core state of the last keyframe (fusion.state layout)
    truth_states: WindowState
    t_kf: np.ndarray


def make_problem(robot, rng, kind="curve", K=10, dt_kf=0.5, t_start=None, icp=True, icp_degenerate=True, velocity=True,
                 encoder=True, cylinder=False, max_iterations=10, nonholonomic=True, phase=None, slip=None,
                 encoder_huber=3.0, cylinder_axis="known", velocity_offset_s=0.0):
    """A window of K keyframes with noisy IMU (robot noise densities), encoder, ICP, body velocity.

    slip: (keyframe interval k, extra metres) the wheel turns beyond the travel in that interval.

    Keyframes are offered with a dead-reckoned state (the prior mean propagated through the noisy
    IMU with the prior biases), i.e. the unaided filter's prediction; the prior is drawn
    consistently: x_prior = x_true (+) e, e ~ N(0, P0).
    """
    from fusion.window import KeyframeWindow, preintegrate

    E = len(robot.encoders)
    truth = Truth(kind=kind, phase=rng.uniform(0, 2 * np.pi) if phase is None else phase)
    t0 = rng.uniform(0.0, 20.0) if t_start is None else t_start
    t_kf = t0 + dt_kf * np.arange(K)
    q = noise_densities(robot.imu)
    sg, sa, sbg, sba = np.sqrt(q)
    # true biases per keyframe: random walk
    bg = np.empty((K, 3))
    ba = np.empty((K, 3))
    P0 = prior_cov(E)
    bg[0] = rng.normal(size=3) * 1e-3
    ba[0] = rng.normal(size=3) * 0.03
    for k in range(1, K):
        bg[k] = bg[k - 1] + rng.normal(size=3) * sbg * np.sqrt(dt_kf)
        ba[k] = ba[k - 1] + rng.normal(size=3) * sba * np.sqrt(dt_kf)
    s_true = 1.0 + rng.normal(size=E) * 0.02

    def bias_at(b):
        return lambda t: b[np.clip(np.floor((t - t0) / dt_kf + 1e-9).astype(int), 0, K - 1)]

    rate = robot.imu.rate_hz
    it, ig, ia = imu_samples(truth, t0 - 0.05, t_kf[-1] + 0.05, rate, bias_at(bg), bias_at(ba), sg, sa, rng)
    R, p, v, _, _wB = truth.at(t_kf)
    xs_true = np.concatenate([R.reshape(K, 9), p, v, bg, ba, np.tile(s_true, (K, 1))], axis=1)
    # prior: x_true (+) e
    e = sample_psd(rng, P0)
    x_prior = xs_true[0].copy()
    x_prior[0:9] = (R[0] @ so3_exp(e[0:3])).ravel()
    x_prior[9:21] += e[3:15]
    x_prior[21:21 + E] += e[15:15 + E]
    win = KeyframeWindow(robot, keyframe_every_s=dt_kf * 0.99, max_keyframes=K, max_iterations=max_iterations,
                         nonholonomic=nonholonomic, encoder_huber=encoder_huber)
    win.add_imu(np.round(it * 1e9).astype(np.int64), ig, ia)
    # dead reckoning from the prior
    x = x_prior.copy()
    t_ns = np.round(t_kf * 1e9).astype(np.int64)
    for k in range(K):
        if k > 0:
            pre = preintegrate(it, ig, ia, t_kf[k - 1], t_kf[k], x[15:18], x[18:21], sg, sa)
            Ri = x[0:9].reshape(3, 3)
            dt = pre.dt
            pn = x[9:12] + x[12:15] * dt + 0.5 * GRAVITY_W * dt * dt + Ri @ pre.dp
            vn = x[12:15] + GRAVITY_W * dt + Ri @ pre.dv
            x = x.copy()
            x[0:9] = (Ri @ pre.dR).ravel()
            x[9:12], x[12:15] = pn, vn
        assert win.offer_keyframe(int(t_ns[k]), x, P0, force=(k == 0))
    if encoder:
        cum = 0.0
        for e_i, ecfg in enumerate(robot.encoders):
            cum = 0.0
            win.add_encoder(int(t_ns[0]), e_i, 0.0)
            sig = np.sqrt(2.0) * ecfg.distance_noise_m
            for k in range(1, K):
                # increments with independent noise (the factor's model)
                cum += truth.arc(t_kf[k - 1], t_kf[k]) / s_true[e_i] + rng.normal() * sig
                if slip is not None and slip[0] == k:
                    cum += slip[1]
                win.add_encoder(int(t_ns[k]), e_i, cum)
    if velocity:
        Cv = np.eye(3) * 0.01 ** 2
        tv = t_kf[1::2] + velocity_offset_s  # between keyframes when offset
        Rv, _, vv, _, _ = truth.at(tv)
        for k in range(tv.shape[0]):
            vB = Rv[k].T @ vv[k]
            win.add_body_velocity(round(tv[k] * 1e9), vB + rng.normal(size=3) * 0.01, Cv)
    if icp:
        C = icp_cov(degenerate=icp_degenerate)
        for k in range(1, K):
            Rij = R[k - 1].T @ R[k]
            pij = R[k - 1].T @ (p[k] - p[k - 1])
            xi = sample_psd(rng, C)
            Rz = Rij @ so3_exp(xi[0:3])
            pz = pij + xi[3:6]
            if icp_degenerate:
                pz[0] = 0.0  # ICP stuck along the axis of the pipe: no information there
                Rz = Rz @ so3_exp(np.array([rng.normal() * 0.05, 0.0, 0.0]))  # and arbitrary about it
            win.add_relative_pose(int(t_ns[k - 1]), int(t_ns[k]), Rz, pz, C)
    if cylinder:
        assert kind == "straight"
        Cc = np.diag([1e-3 ** 2, 1e-3 ** 2, 2e-3 ** 2, 2e-3 ** 2])
        aW = truth.axis_W
        for k in range(K):
            aB = R[k].T @ aW
            oB = R[k].T @ truth.o_W
            from fusion.window.variables import perpendicular_basis

            Bm = perpendicular_basis(aB)
            aBn = aB + Bm @ (rng.normal(size=2) * 1e-3)
            oBn = oB + perpendicular_basis(aBn) @ (rng.normal(size=2) * 2e-3)
            if cylinder_axis == "known":
                win.add_cylinder(int(t_ns[k]), aBn / np.linalg.norm(aBn), oBn, Cc, aW, truth.c_W)
            else:
                win.add_cylinder(int(t_ns[k]), aBn / np.linalg.norm(aBn), oBn, Cc, axis_id=7)
    ts = WindowState(R.copy(), p.copy(), v.copy(), bg.copy(), ba.copy(), s_true.copy())
    return Problem(win, xs_true[-1], ts, t_kf)


def core_error(x, x_true):
    """x (-) x_true for core states [R(9), p, v, b_g, b_a, s]."""
    Rt = x_true[0:9].reshape(3, 3)
    R = x[0:9].reshape(3, 3)
    return np.concatenate([so3_log(Rt.T @ R), x[9:] - x_true[9:]])


# ----------------------------------------------------------------------------- checks of the truth
def test_truth_is_consistent_and_nonholonomic():
    for kind in ("curve", "straight"):
        tr = Truth(kind=kind, phase=0.7)
        t = np.linspace(1.0, 3.0, 2001)
        R, p, v, a, wB = tr.at(t)
        h = t[1] - t[0]
        # velocity and acceleration are the derivatives of position and velocity
        assert np.max(np.abs((p[2:] - p[:-2]) / (2 * h) - v[1:-1])) < 1e-6
        assert np.max(np.abs((v[2:] - v[:-2]) / (2 * h) - a[1:-1])) < 1e-6
        # body rate: R^T dR/dt
        w_fd = so3_log(np.swapaxes(R[:-2], -1, -2) @ R[2:]) / (2 * h)
        assert np.max(np.abs(w_fd - wB[1:-1])) < 1e-6
        # crawler moves along body x only
        vB = (np.swapaxes(R, -1, -2) @ v[..., None])[..., 0]
        assert np.max(np.abs(vB[:, 1:])) < 1e-12
        assert np.all(vB[:, 0] > 0)
        # arc length
        d = np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1))
        assert abs(d - tr.arc(1.0, 3.0)) < 1e-6
