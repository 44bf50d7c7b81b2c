"""Residuals of the keyframe window, with their Jacobians and whitening.

Variables: keyframe k has the error state ``[dtheta, dp, dv, db_g, db_a]`` (15, the order of
:mod:`fusion.state`), with the right perturbation ``R = R_hat Exp(dtheta)`` and plain vectors
otherwise; the encoder scales ``s`` (one per encoder, constant over the window, ``s = true /
nominal metres per tick`` as in the filter) are one extra block, key :data:`SCALE`.

Every factor has ``keys`` (keyframe indices, or SCALE), ``evaluate(state) -> (r, [(key, J)])``
with the *raw* residual and ``J = d r / d (error of that variable)``, and ``sqrt_info`` (m', m)
with ``sqrt_info^T sqrt_info = cov^+``: the whitened residual is ``sqrt_info @ r``. A
rank-deficient covariance (an ICP increment along the axis of a straight pipe) keeps only the
rows of its range: the solver gets no information along the degenerate direction.

Factors (i, j keyframe indices, dt = t_j - t_i, g_W = (0, 0, -9.80665)):

* ImuFactor (Forster 2017): ``[Log(dR(b)^T R_i^T R_j), R_i^T (v_j - v_i - g dt) - dv(b),
  R_i^T (p_j - p_i - v_i dt - g dt^2/2) - dp(b)]``, biases of keyframe i, cov of the preintegration.
* BiasWalkFactor: ``[b_g,j - b_g,i, b_a,j - b_a,i]``, cov ``diag(sigma_bg^2, sigma_ba^2) dt``.
* PriorFactor: ``x_0 (-) x_prior`` over [keyframe 0, scales], cov = the filter's marginal.
* EncoderFactor: ``s_e d_nominal - n . (p_j - p_i)`` with n the unit bisector of the body x
  axes of i and j (the chord direction of a circular arc; arc minus chord is ``L theta^2 / 24``).
* BodyVelocityFactor: ``S (R_i^T v_i - v_B)`` for visual velocity or wheel odometry (S selects
  rows); NonholonomicFactor is its lateral and vertical rows with v_B = 0.
* RelativePoseFactor: ``[Log(R_z^T R_i^T R_j), R_i^T (p_j - p_i) - p_z]`` for an ICP increment
  T_BiBj (already in the body frame), 6x6 cov over ``[dtheta, dp]``, may be rank-deficient.
* CylinderAxisFactor: the pipe axis (unit ``axis_W``, point ``point_W``, held constant over a
  reference window) seen from keyframe i: tilt ``Bm^T R_i^T axis_W`` and lateral offset
  ``Bm^T (R_i^T (I - a a^T)(p_i - point_W) - offset_B)`` with Bm (3, 2) an orthonormal basis
  perpendicular to the measured axis direction ``axis_B``; 4x4 cov over [tilt(2), offset(2)].
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fusion.state import GRAVITY_W
from fusion.window.preintegration import Preintegrated
from pipeodo.core.errors import PipeodoError
from pipeodo.core.lie import hat, so3_exp, so3_log, so3_right_jacobian, so3_right_jacobian_inv

SCALE = -1  # key of the encoder-scale block
KF_DIM = 15
_E1 = np.array([1.0, 0.0, 0.0])


class FactorError(PipeodoError):
    """A factor was given a measurement or covariance of the wrong shape or value."""


def axis_key(axis_id: int) -> int:
    """Key of pipe-axis variable ``axis_id`` (0, 1, ...): -2, -3, ..."""
    return -2 - int(axis_id)


AXIS_DIM = 4  # direction on the sphere (2) and the axis point across the axis (2)


def _empty3():
    return np.zeros((0, 3))


@dataclass
class WindowState:
    """Keyframe states: R (K, 3, 3), p, v, b_g, b_a (K, 3), encoder scales s (E,), and pipe axes
    (A, 3) directions ``axis_a`` (unit) and points ``axis_c`` (variables of the window, optional).

    Error vector order: [keyframe 0 (15), ..., keyframe K-1 (15), scales (E), axis 0 (4), ...].
    An axis moves as ``a <- normalise(a + B(a) d_a)``, ``c <- c + B(a) d_c`` with B(a) the
    (3, 2) basis of :func:`perpendicular_basis` (moving c along the axis changes nothing).
    """

    R: np.ndarray
    p: np.ndarray
    v: np.ndarray
    b_g: np.ndarray
    b_a: np.ndarray
    s: np.ndarray
    axis_a: np.ndarray = field(default_factory=_empty3)
    axis_c: np.ndarray = field(default_factory=_empty3)

    @property
    def n_keyframes(self) -> int:
        return self.R.shape[0]

    @property
    def n_axes(self) -> int:
        return self.axis_a.shape[0]

    @property
    def dim(self) -> int:
        return KF_DIM * self.n_keyframes + self.s.shape[0] + AXIS_DIM * self.n_axes

    def offsets(self, keys) -> np.ndarray:
        """Offsets in the error vector of variable keys (keyframe >= 0, SCALE, axis_key(i))."""
        k = np.asarray(keys)
        K, E = self.n_keyframes, self.s.shape[0]
        return np.where(k >= 0, KF_DIM * k, np.where(k == SCALE, KF_DIM * K, KF_DIM * K + E + AXIS_DIM * (-2 - k)))

    def copy(self) -> "WindowState":
        return WindowState(self.R.copy(), self.p.copy(), self.v.copy(), self.b_g.copy(), self.b_a.copy(), self.s.copy(), self.axis_a.copy(), self.axis_c.copy())

    def plus(self, dx: np.ndarray) -> "WindowState":
        """State (+) dx (order in the class docstring)."""
        K, E, A = self.n_keyframes, self.s.shape[0], self.n_axes
        dx = np.asarray(dx, dtype=float)
        d = dx[: KF_DIM * K].reshape(K, KF_DIM)
        a, c = self.axis_a, self.axis_c
        if A:
            da = dx[KF_DIM * K + E:].reshape(A, AXIS_DIM)
            B = np.stack([perpendicular_basis(x) for x in self.axis_a])
            a = self.axis_a + (B @ da[:, 0:2, None])[..., 0]
            a = a / np.linalg.norm(a, axis=1, keepdims=True)
            c = self.axis_c + (B @ da[:, 2:4, None])[..., 0]
        return WindowState(
            self.R @ so3_exp(d[:, 0:3]),
            self.p + d[:, 3:6],
            self.v + d[:, 6:9],
            self.b_g + d[:, 9:12],
            self.b_a + d[:, 12:15],
            self.s + dx[KF_DIM * K:KF_DIM * K + E],
            a,
            c,
        )

    def minus(self, other: "WindowState") -> np.ndarray:
        """dx with other.plus(dx) == self."""
        th = so3_log(np.swapaxes(other.R, -1, -2) @ self.R)
        kf = np.concatenate([th, self.p - other.p, self.v - other.v, self.b_g - other.b_g, self.b_a - other.b_a], axis=1)
        ax = []
        for a0, c0, a1, c1 in zip(other.axis_a, other.axis_c, self.axis_a, self.axis_c):
            B = perpendicular_basis(a0)
            ax.append(np.r_[B.T @ a1 / (a0 @ a1), B.T @ (c1 - c0)])
        return np.concatenate([kf.ravel(), self.s - other.s] + ax)

    def keyframe_vector(self, k: int) -> np.ndarray:
        """Nominal keyframe k in the fusion.state layout [R (9), p, v, b_g, b_a, scales]."""
        return np.concatenate([self.R[k].ravel(), self.p[k], self.v[k], self.b_g[k], self.b_a[k], self.s])


def sqrt_information(cov, name: str = "covariance", rel_tol: float = 1e-9) -> np.ndarray:
    """(m', m) W with W^T W = pseudo-inverse of cov, rows spanning the range of cov.

    Eigenvalues below ``rel_tol * max`` are treated as no information along their direction.
    """
    C = np.asarray(cov, dtype=float)
    if C.ndim != 2 or C.shape[0] != C.shape[1]:
        raise FactorError(f"{name}: expected a square matrix, got shape {C.shape}")
    if not np.all(np.isfinite(C)):
        raise FactorError(f"{name}: expected finite values, got {C.tolist()}")
    C = 0.5 * (C + C.T)
    lam, U = np.linalg.eigh(C)
    lmax = lam[-1] if lam.size else 0.0
    if lmax <= 0.0:
        raise FactorError(f"{name}: expected a positive semi-definite matrix with at least one positive eigenvalue, got eigenvalues {lam.tolist()}")
    if lam[0] < -1e-9 * lmax:
        raise FactorError(f"{name}: expected positive semi-definite, got eigenvalue {lam[0]:.3g}")
    keep = lam > rel_tol * lmax
    return (U[:, keep] / np.sqrt(lam[keep])).T


def _block(rows: int, cols: slice, M: np.ndarray, dim: int = KF_DIM) -> np.ndarray:
    J = np.zeros((rows, dim))
    J[:, cols] = M
    return J


_TH, _P, _V, _BG, _BA = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15)


class Factor:
    """Base: keys, sqrt_info and evaluate(state) -> (r, [(key, J)])."""

    keys: tuple = ()
    sqrt_info: np.ndarray
    name = "factor"
    huber: float | None = None  # Huber threshold on the whitened residual norm (None: least squares)

    def evaluate(self, st: WindowState):  # pragma: no cover - interface
        raise NotImplementedError

    def whitened(self, st: WindowState):
        r, blocks = self.evaluate(st)
        W = self.sqrt_info
        return W @ r, [(k, W @ J) for k, J in blocks]


class ImuFactor(Factor):
    name = "imu"

    def __init__(self, i: int, j: int, pre: Preintegrated):
        self.keys = (i, j)
        self.i, self.j, self.pre = i, j, pre
        self.sqrt_info = sqrt_information(pre.cov, f"IMU preintegration {i}->{j} covariance")

    def evaluate(self, st):
        i, j, pre = self.i, self.j, self.pre
        dt = pre.dt
        Ri, Rj = st.R[i], st.R[j]
        dbg = st.b_g[i] - pre.b_g0
        dba = st.b_a[i] - pre.b_a0
        phi_b = pre.J_R_bg @ dbg
        Eb = so3_exp(phi_b)
        dR = pre.dR @ Eb
        dv = pre.dv + pre.J_v_bg @ dbg + pre.J_v_ba @ dba
        dp = pre.dp + pre.J_p_bg @ dbg + pre.J_p_ba @ dba
        rR = so3_log(dR.T @ Ri.T @ Rj)
        av = Ri.T @ (st.v[j] - st.v[i] - GRAVITY_W * dt)
        ap = Ri.T @ (st.p[j] - st.p[i] - st.v[i] * dt - 0.5 * GRAVITY_W * dt * dt)
        r = np.concatenate([rR, av - dv, ap - dp])
        Jri = so3_right_jacobian_inv(rR)
        Ji = np.zeros((9, KF_DIM))
        Jj = np.zeros((9, KF_DIM))
        Ji[0:3, _TH] = -Jri @ Rj.T @ Ri
        Ji[0:3, _BG] = -Jri @ so3_exp(rR).T @ so3_right_jacobian(phi_b) @ pre.J_R_bg
        Jj[0:3, _TH] = Jri
        Ji[3:6, _TH] = hat(av)
        Ji[3:6, _V] = -Ri.T
        Ji[3:6, _BG] = -pre.J_v_bg
        Ji[3:6, _BA] = -pre.J_v_ba
        Jj[3:6, _V] = Ri.T
        Ji[6:9, _TH] = hat(ap)
        Ji[6:9, _P] = -Ri.T
        Ji[6:9, _V] = -Ri.T * dt
        Ji[6:9, _BG] = -pre.J_p_bg
        Ji[6:9, _BA] = -pre.J_p_ba
        Jj[6:9, _P] = Ri.T
        return r, [(i, Ji), (j, Jj)]


class BiasWalkFactor(Factor):
    name = "bias_walk"

    def __init__(self, i: int, j: int, dt: float, sigma_bg: float, sigma_ba: float):
        if not dt > 0:
            raise FactorError(f"bias random walk {i}->{j}: expected dt > 0 s, got {dt!r}")
        self.keys = (i, j)
        self.i, self.j = i, j
        self.sqrt_info = np.diag(np.r_[np.full(3, 1.0 / (sigma_bg * np.sqrt(dt))), np.full(3, 1.0 / (sigma_ba * np.sqrt(dt)))])

    def evaluate(self, st):
        i, j = self.i, self.j
        r = np.concatenate([st.b_g[j] - st.b_g[i], st.b_a[j] - st.b_a[i]])
        Jj = np.zeros((6, KF_DIM))
        Jj[:, 9:15] = np.eye(6)
        return r, [(i, -Jj), (j, Jj)]


class PriorFactor(Factor):
    """Prior on keyframe k (normally 0) and the scales: mean x_prior (fusion.state layout), cov."""

    name = "prior"

    def __init__(self, k: int, x_prior: np.ndarray, cov: np.ndarray, n_encoders: int):
        x = np.asarray(x_prior, dtype=float)
        E = n_encoders
        if x.shape[0] < 21 + E:
            raise FactorError(f"prior mean: expected at least {21 + E} values (R, p, v, b_g, b_a, scales), got {x.shape[0]}")
        C = np.asarray(cov, dtype=float)
        if C.shape != (KF_DIM + E, KF_DIM + E):
            raise FactorError(f"prior covariance: expected shape ({KF_DIM + E}, {KF_DIM + E}), got {C.shape}")
        self.keys = (k, SCALE)
        self.k, self.E = k, E
        self.R0 = x[0:9].reshape(3, 3).copy()
        self.rest = x[9:21].copy()
        self.s0 = x[21:21 + E].copy()
        self.sqrt_info = sqrt_information(C, "prior covariance (filter marginal at the first keyframe)")

    def evaluate(self, st):
        k, E = self.k, self.E
        rth = so3_log(self.R0.T @ st.R[k])
        r = np.concatenate([rth, np.concatenate([st.p[k], st.v[k], st.b_g[k], st.b_a[k]]) - self.rest, st.s - self.s0])
        Jk = np.zeros((KF_DIM + E, KF_DIM))
        Jk[0:3, 0:3] = so3_right_jacobian_inv(rth)
        Jk[3:15, 3:15] = np.eye(12)
        Js = np.zeros((KF_DIM + E, E))
        Js[KF_DIM:, :] = np.eye(E)
        return r, [(k, Jk), (SCALE, Js)]


class EncoderFactor(Factor):
    """Encoder e measured d_nominal metres (ticks x nominal metres per tick) between keyframes i, j."""

    name = "encoder"

    def __init__(self, i: int, j: int, d_nominal_m: float, sigma_m: float, encoder: int, n_encoders: int, huber: float | None = None):
        self.huber = huber
        if not sigma_m > 0:
            raise FactorError(f"encoder increment {i}->{j}: expected sigma > 0 m, got {sigma_m!r}")
        self.keys = (i, j, SCALE)
        self.i, self.j, self.d, self.e, self.E = i, j, float(d_nominal_m), encoder, n_encoders
        self.sqrt_info = np.array([[1.0 / sigma_m]])

    def evaluate(self, st):
        i, j = self.i, self.j
        u = st.R[i] @ _E1 + st.R[j] @ _E1
        nu = np.linalg.norm(u)
        n = u / nu
        dp = st.p[j] - st.p[i]
        r = np.array([st.s[self.e] * self.d - n @ dp])
        Pn = (np.eye(3) - np.outer(n, n)) / nu
        Ji = np.zeros((1, KF_DIM))
        Jj = np.zeros((1, KF_DIM))
        Ji[0, _P] = n
        Jj[0, _P] = -n
        # du/dtheta_i = -R_i hat(e1)
        Ji[0, _TH] = dp @ Pn @ st.R[i] @ hat(_E1)
        Jj[0, _TH] = dp @ Pn @ st.R[j] @ hat(_E1)
        Js = np.zeros((1, self.E))
        Js[0, self.e] = self.d
        return r, [(i, Ji), (j, Jj), (SCALE, Js)]


class BodyVelocityFactor(Factor):
    """Body-frame velocity v_B at keyframe k (visual velocity, wheel odometry), cov (3, 3)."""

    name = "body_velocity"

    def __init__(self, k: int, v_B, cov, rows=(0, 1, 2)):
        self.keys = (k,)
        self.k = k
        self.rows = np.asarray(rows, dtype=int)
        self.z = np.asarray(v_B, dtype=float).reshape(3)[self.rows]
        C = np.asarray(cov, dtype=float)
        m = self.rows.size
        if C.shape != (m, m):
            raise FactorError(f"body velocity at keyframe {k}: expected a ({m}, {m}) covariance, got {C.shape}")
        self.sqrt_info = sqrt_information(C, f"body velocity covariance at keyframe {k}")

    def evaluate(self, st):
        k = self.k
        Rt = st.R[k].T
        vb = Rt @ st.v[k]
        J = np.zeros((3, KF_DIM))
        J[:, _TH] = hat(vb)
        J[:, _V] = Rt
        return vb[self.rows] - self.z, [(k, J[self.rows])]


class BodyVelocityAtFactor(Factor):
    """Body velocity v_B measured at a time t between keyframes i and the next one.

    The state at t follows from keyframe i through the IMU preintegrated over [t_i, t]
    (``pre``): ``R(t) = R_i dR(b)``, ``v(t) = v_i + g tau + R_i dv(b)``, so
    ``r = dR^T (R_i^T (v_i + g tau) + dv) - v_B``. The preintegration noise over [t_i, t] is added
    to the measurement covariance.
    """

    name = "body_velocity_at"

    def __init__(self, i: int, pre: Preintegrated, v_B, cov):
        self.keys = (i,)
        self.i, self.pre = i, pre
        self.z = np.asarray(v_B, dtype=float).reshape(3)
        C = np.asarray(cov, dtype=float)
        if C.shape != (3, 3):
            raise FactorError(f"body velocity after keyframe {i}: expected a (3, 3) covariance, got {C.shape}")
        # preintegration noise: r depends on [dtheta_pre, dv_pre] through [hat(dR^T (u + dv)), dR^T]
        self._C = C
        self.sqrt_info = sqrt_information(C, f"body velocity covariance after keyframe {i}")
        self._noise_set = False

    def _parts(self, st):
        i, pre = self.i, self.pre
        dbg = st.b_g[i] - pre.b_g0
        dba = st.b_a[i] - pre.b_a0
        phi_b = pre.J_R_bg @ dbg
        dR = pre.dR @ so3_exp(phi_b)
        dv = pre.dv + pre.J_v_bg @ dbg + pre.J_v_ba @ dba
        u = st.R[i].T @ (st.v[i] + GRAVITY_W * pre.dt)
        return phi_b, dR, dv, u

    def set_noise(self, st) -> None:
        """Fold the preintegration noise in, linearised at st (done once, by the window)."""
        _, dR, dv, u = self._parts(st)
        G = np.concatenate([hat(dR.T @ (u + dv)), dR.T], axis=1)
        self.sqrt_info = sqrt_information(self._C + G @ self.pre.cov[0:6, 0:6] @ G.T, f"body velocity covariance after keyframe {self.i}")
        self._noise_set = True

    def evaluate(self, st):
        i, pre = self.i, self.pre
        phi_b, dR, dv, u = self._parts(st)
        y = dR.T @ (u + dv)
        J = np.zeros((3, KF_DIM))
        J[:, _TH] = dR.T @ hat(u)
        J[:, _V] = dR.T @ st.R[i].T
        J[:, _BG] = hat(y) @ so3_right_jacobian(phi_b) @ pre.J_R_bg + dR.T @ pre.J_v_bg
        J[:, _BA] = dR.T @ pre.J_v_ba
        return y - self.z, [(i, J)]


class NonholonomicFactor(BodyVelocityFactor):
    """The crawler does not slide sideways or jump: (v_B)_y = (v_B)_z = 0 with sigma (m/s)."""

    name = "nonholonomic"

    def __init__(self, k: int, sigma_m_s: float):
        super().__init__(k, np.zeros(3), np.eye(2) * sigma_m_s ** 2, rows=(1, 2))


class RelativePoseFactor(Factor):
    """Relative pose T_BiBj measured (ICP increment in B), cov (6, 6) over [dtheta, dp], may be singular."""

    name = "relative_pose"

    def __init__(self, i: int, j: int, R_ij, p_ij, cov, rel_tol: float = 1e-9):
        self.keys = (i, j)
        self.i, self.j = i, j
        self.Rz = np.asarray(R_ij, dtype=float).reshape(3, 3)
        self.pz = np.asarray(p_ij, dtype=float).reshape(3)
        C = np.asarray(cov, dtype=float)
        if C.shape != (6, 6):
            raise FactorError(f"relative pose {i}->{j}: expected a (6, 6) covariance over [dtheta, dp], got {C.shape}")
        self.sqrt_info = sqrt_information(C, f"relative pose {i}->{j} covariance", rel_tol)

    def evaluate(self, st):
        i, j = self.i, self.j
        Ri, Rj = st.R[i], st.R[j]
        rth = so3_log(self.Rz.T @ Ri.T @ Rj)
        a = Ri.T @ (st.p[j] - st.p[i])
        Jri = so3_right_jacobian_inv(rth)
        Ji = np.zeros((6, KF_DIM))
        Jj = np.zeros((6, KF_DIM))
        Ji[0:3, _TH] = -Jri @ Rj.T @ Ri
        Jj[0:3, _TH] = Jri
        Ji[3:6, _TH] = hat(a)
        Ji[3:6, _P] = -Ri.T
        Jj[3:6, _P] = Ri.T
        return np.concatenate([rth, a - self.pz]), [(i, Ji), (j, Jj)]


def perpendicular_basis(a) -> np.ndarray:
    """(3, 2) orthonormal basis of the plane perpendicular to unit vector a."""
    a = np.asarray(a, dtype=float)
    t = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    b1 = np.cross(a, t)
    b1 /= np.linalg.norm(b1)
    return np.stack([b1, np.cross(a, b1)], axis=1)


class CylinderAxisFactor(Factor):
    """Pipe axis (axis_W, point_W) measured from keyframe k as direction axis_B and offset offset_B."""

    name = "cylinder_axis"

    def __init__(self, k: int, axis_B, offset_B, cov, axis_W, point_W):
        self.keys = (k,)
        self.k = k
        m = np.asarray(axis_B, dtype=float).reshape(3)
        nm = np.linalg.norm(m)
        a = np.asarray(axis_W, dtype=float).reshape(3)
        na = np.linalg.norm(a)
        if not (nm > 0 and na > 0):
            raise FactorError(f"cylinder axis at keyframe {k}: expected non-zero axis directions, got axis_B={m.tolist()}, axis_W={a.tolist()}")
        self.m = m / nm
        self.a = a / na
        self.c = np.asarray(point_W, dtype=float).reshape(3)
        self.Bm = perpendicular_basis(self.m)
        self.o = self.Bm.T @ np.asarray(offset_B, dtype=float).reshape(3)
        C = np.asarray(cov, dtype=float)
        if C.shape != (4, 4):
            raise FactorError(f"cylinder axis at keyframe {k}: expected a (4, 4) covariance over [tilt (2), offset (2)], got {C.shape}")
        self.sqrt_info = sqrt_information(C, f"cylinder axis covariance at keyframe {k}")
        self.Pa = np.eye(3) - np.outer(self.a, self.a)

    def evaluate(self, st):
        k = self.k
        Rt = st.R[k].T
        aB = Rt @ self.a
        q = Rt @ (self.Pa @ (st.p[k] - self.c))
        J = np.zeros((4, KF_DIM))
        J[0:2, _TH] = self.Bm.T @ hat(aB)
        J[2:4, _TH] = self.Bm.T @ hat(q)
        J[2:4, _P] = self.Bm.T @ Rt @ self.Pa
        return np.concatenate([self.Bm.T @ aB, self.Bm.T @ q - self.o]), [(k, J)]


class CylinderAxisVariableFactor(CylinderAxisFactor):
    """As CylinderAxisFactor, but the pipe axis is a window variable (key ``axis_key(axis_id)``):
    the straight pipe's axis is unknown and held constant over the reference window, so the
    cylinder fits constrain the keyframes relative to each other (tilt and lateral offset)."""

    name = "cylinder_axis_variable"

    def __init__(self, k: int, axis_B, offset_B, cov, axis_id: int):
        super().__init__(k, axis_B, offset_B, cov, np.array([1.0, 0.0, 0.0]), np.zeros(3))
        self.axis_id = int(axis_id)
        self.keys = (k, axis_key(axis_id))

    def evaluate(self, st):
        k, ia = self.k, self.axis_id
        a, c = st.axis_a[ia], st.axis_c[ia]
        Ba = perpendicular_basis(a)
        Rt = st.R[k].T
        Pa = np.eye(3) - np.outer(a, a)
        w = st.p[k] - c
        aB = Rt @ a
        q = Rt @ (Pa @ w)
        J = np.zeros((4, KF_DIM))
        J[0:2, _TH] = self.Bm.T @ hat(aB)
        J[2:4, _TH] = self.Bm.T @ hat(q)
        J[2:4, _P] = self.Bm.T @ Rt @ Pa
        Jax = np.zeros((4, AXIS_DIM))
        Jax[0:2, 0:2] = self.Bm.T @ Rt @ Ba
        Jax[2:4, 0:2] = -self.Bm.T @ Rt @ ((a @ w) * Ba + np.outer(a, w @ Ba))
        Jax[2:4, 2:4] = -self.Bm.T @ Rt @ Ba
        return np.concatenate([self.Bm.T @ aB, self.Bm.T @ q - self.o]), [(k, J), (self.keys[1], Jax)]


# --------------------------------------------------------------------------------------------
# Batched evaluation: the solver evaluates all factors of one kind in one vectorised call.
# Each batch is built once per solve from a list of factors of the same class (and residual
# size) and gives ``evaluate(st) -> (r (n, m), [(keys (n,), J (n, m, d))])`` with the same
# values as the per-factor ``evaluate`` (tested), and ``W`` (n, m, m), the square-root
# informations padded with zero rows where a covariance is rank-deficient.
# --------------------------------------------------------------------------------------------
def huber_weights(rw: np.ndarray, k: float | None):
    """IRLS weights (n,) and robust cost terms (n,) for whitened residuals rw (n, m).

    Huber: rho(e) = e^2 / 2 for |e| <= k, k |e| - k^2 / 2 beyond; weight min(1, k / |e|).
    """
    e = np.linalg.norm(rw, axis=1)
    if k is None:
        return np.ones_like(e), 0.5 * e * e
    out = e > k
    w = np.where(out, k / np.where(out, e, 1.0), 1.0)
    return w, np.where(out, k * e - 0.5 * k * k, 0.5 * e * e)


def _padded_W(fs) -> np.ndarray:
    m = fs[0].sqrt_info.shape[1]
    W = np.zeros((len(fs), m, m))
    for a, f in enumerate(fs):
        W[a, : f.sqrt_info.shape[0]] = f.sqrt_info
    return W


def _T(M):
    return np.swapaxes(M, -1, -2)


def _mv(M, v):
    return (M @ v[..., None])[..., 0]


class _Loop:
    """Fallback: per-factor evaluation stacked."""

    def __init__(self, fs):
        self.fs = fs
        self.W = _padded_W(fs)

    def evaluate(self, st):
        rs, blocks = [], None
        for f in self.fs:
            r, b = f.evaluate(st)
            rs.append(r)
            if blocks is None:
                blocks = [([k], [J]) for k, J in b]  # same key slots and block widths in a batch
            else:
                for slot, (k, J) in zip(blocks, b):
                    slot[0].append(k)
                    slot[1].append(J)
        return np.stack(rs), [(np.asarray(k), np.stack(J)) for k, J in blocks]


class _ImuBatch:
    def __init__(self, fs):
        self.i = np.array([f.i for f in fs])
        self.j = np.array([f.j for f in fs])
        P = [f.pre for f in fs]
        g = lambda name: np.stack([getattr(p, name) for p in P])  # noqa: E731
        self.dt = np.array([p.dt for p in P])
        self.dR, self.dv, self.dp = g("dR"), g("dv"), g("dp")
        self.JRg, self.Jvg, self.Jva, self.Jpg, self.Jpa = g("J_R_bg"), g("J_v_bg"), g("J_v_ba"), g("J_p_bg"), g("J_p_ba")
        self.bg0, self.ba0 = g("b_g0"), g("b_a0")
        self.W = _padded_W(fs)

    def evaluate(self, st):
        i, j, dt = self.i, self.j, self.dt
        n = i.shape[0]
        Ri, Rj = st.R[i], st.R[j]
        RiT = _T(Ri)
        dbg = st.b_g[i] - self.bg0
        dba = st.b_a[i] - self.ba0
        phi_b = _mv(self.JRg, dbg)
        dR = self.dR @ so3_exp(phi_b)
        dv = self.dv + _mv(self.Jvg, dbg) + _mv(self.Jva, dba)
        dp = self.dp + _mv(self.Jpg, dbg) + _mv(self.Jpa, dba)
        rR = so3_log(_T(dR) @ RiT @ Rj)
        av = _mv(RiT, st.v[j] - st.v[i] - GRAVITY_W * dt[:, None])
        ap = _mv(RiT, st.p[j] - st.p[i] - st.v[i] * dt[:, None] - 0.5 * GRAVITY_W * (dt * dt)[:, None])
        r = np.concatenate([rR, av - dv, ap - dp], axis=1)
        Jri = so3_right_jacobian_inv(rR)
        Ji = np.zeros((n, 9, KF_DIM))
        Jj = np.zeros((n, 9, KF_DIM))
        Ji[:, 0:3, _TH] = -Jri @ _T(Rj) @ Ri
        Ji[:, 0:3, _BG] = -Jri @ _T(so3_exp(rR)) @ so3_right_jacobian(phi_b) @ self.JRg
        Jj[:, 0:3, _TH] = Jri
        Ji[:, 3:6, _TH] = hat(av)
        Ji[:, 3:6, _V] = -RiT
        Ji[:, 3:6, _BG] = -self.Jvg
        Ji[:, 3:6, _BA] = -self.Jva
        Jj[:, 3:6, _V] = RiT
        Ji[:, 6:9, _TH] = hat(ap)
        Ji[:, 6:9, _P] = -RiT
        Ji[:, 6:9, _V] = -RiT * dt[:, None, None]
        Ji[:, 6:9, _BG] = -self.Jpg
        Ji[:, 6:9, _BA] = -self.Jpa
        Jj[:, 6:9, _P] = RiT
        return r, [(i, Ji), (j, Jj)]


class _BiasWalkBatch:
    def __init__(self, fs):
        self.i = np.array([f.i for f in fs])
        self.j = np.array([f.j for f in fs])
        self.W = _padded_W(fs)
        Jj = np.zeros((6, KF_DIM))
        Jj[:, 9:15] = np.eye(6)
        self.Jj = np.broadcast_to(Jj, (len(fs), 6, KF_DIM))

    def evaluate(self, st):
        i, j = self.i, self.j
        r = np.concatenate([st.b_g[j] - st.b_g[i], st.b_a[j] - st.b_a[i]], axis=1)
        return r, [(i, -self.Jj), (j, self.Jj)]


class _EncoderBatch:
    def __init__(self, fs):
        self.i = np.array([f.i for f in fs])
        self.j = np.array([f.j for f in fs])
        self.d = np.array([f.d for f in fs])
        self.e = np.array([f.e for f in fs])
        self.E = fs[0].E
        self.W = _padded_W(fs)

    def evaluate(self, st):
        i, j = self.i, self.j
        n = i.shape[0]
        u = st.R[i][:, :, 0] + st.R[j][:, :, 0]
        nu = np.linalg.norm(u, axis=1)
        nv = u / nu[:, None]
        dp = st.p[j] - st.p[i]
        r = (st.s[self.e] * self.d - np.sum(nv * dp, axis=1))[:, None]
        Pn = (np.eye(3) - nv[:, :, None] * nv[:, None, :]) / nu[:, None, None]
        w = _mv(_T(Pn), dp)  # dp^T Pn
        He = hat(_E1)
        Ji = np.zeros((n, 1, KF_DIM))
        Jj = np.zeros((n, 1, KF_DIM))
        Ji[:, 0, _P] = nv
        Jj[:, 0, _P] = -nv
        Ji[:, 0, _TH] = _mv(_T(st.R[i] @ He), w)
        Jj[:, 0, _TH] = _mv(_T(st.R[j] @ He), w)
        Js = np.zeros((n, 1, self.E))
        Js[np.arange(n), 0, self.e] = self.d
        return r, [(i, Ji), (j, Jj), (np.full(n, SCALE), Js)]


class _BodyVelocityBatch:
    def __init__(self, fs):
        self.k = np.array([f.k for f in fs])
        self.rows = fs[0].rows
        self.z = np.stack([f.z for f in fs])
        self.W = _padded_W(fs)

    def evaluate(self, st):
        k = self.k
        Rt = _T(st.R[k])
        vb = _mv(Rt, st.v[k])
        J = np.zeros((k.shape[0], 3, KF_DIM))
        J[:, :, _TH] = hat(vb)
        J[:, :, _V] = Rt
        return vb[:, self.rows] - self.z, [(k, J[:, self.rows])]


class _RelativePoseBatch:
    def __init__(self, fs):
        self.i = np.array([f.i for f in fs])
        self.j = np.array([f.j for f in fs])
        self.Rz = np.stack([f.Rz for f in fs])
        self.pz = np.stack([f.pz for f in fs])
        self.W = _padded_W(fs)

    def evaluate(self, st):
        i, j = self.i, self.j
        Ri, Rj = st.R[i], st.R[j]
        rth = so3_log(_T(self.Rz) @ _T(Ri) @ Rj)
        a = _mv(_T(Ri), st.p[j] - st.p[i])
        Jri = so3_right_jacobian_inv(rth)
        n = i.shape[0]
        Ji = np.zeros((n, 6, KF_DIM))
        Jj = np.zeros((n, 6, KF_DIM))
        Ji[:, 0:3, _TH] = -Jri @ _T(Rj) @ Ri
        Jj[:, 0:3, _TH] = Jri
        Ji[:, 3:6, _TH] = hat(a)
        Ji[:, 3:6, _P] = -_T(Ri)
        Jj[:, 3:6, _P] = _T(Ri)
        return np.concatenate([rth, a - self.pz], axis=1), [(i, Ji), (j, Jj)]


class _CylinderBatch:
    def __init__(self, fs):
        self.k = np.array([f.k for f in fs])
        self.a = np.stack([f.a for f in fs])
        self.c = np.stack([f.c for f in fs])
        self.BmT = _T(np.stack([f.Bm for f in fs]))
        self.o = np.stack([f.o for f in fs])
        self.Pa = np.stack([f.Pa for f in fs])
        self.W = _padded_W(fs)

    def evaluate(self, st):
        k = self.k
        Rt = _T(st.R[k])
        aB = _mv(Rt, self.a)
        q = _mv(Rt, _mv(self.Pa, st.p[k] - self.c))
        J = np.zeros((k.shape[0], 4, KF_DIM))
        J[:, 0:2, _TH] = self.BmT @ hat(aB)
        J[:, 2:4, _TH] = self.BmT @ hat(q)
        J[:, 2:4, _P] = self.BmT @ Rt @ self.Pa
        return np.concatenate([_mv(self.BmT, aB), _mv(self.BmT, q) - self.o], axis=1), [(k, J)]


_BATCH = {
    ImuFactor: _ImuBatch,
    BiasWalkFactor: _BiasWalkBatch,
    EncoderFactor: _EncoderBatch,
    BodyVelocityFactor: _BodyVelocityBatch,
    NonholonomicFactor: _BodyVelocityBatch,
    RelativePoseFactor: _RelativePoseBatch,
    CylinderAxisFactor: _CylinderBatch,
}


def make_batches(factors: list[Factor]) -> list:
    """Group factors by class and residual size into vectorised batches (order of first appearance)."""
    groups: dict = {}
    for f in factors:
        key = (type(f), f.sqrt_info.shape[1], tuple(getattr(f, "rows", ())), f.huber, getattr(f, "axis_id", None))
        groups.setdefault(key, []).append(f)
    out = []
    for key, fs in groups.items():
        b = _BATCH.get(key[0], _Loop)(fs)
        b.huber = key[3]
        out.append(b)
    return out


def relative_pose_to_body(R_L0L1, p_L0L1, cov_L, R_BL, p_BL):
    """An increment measured in the LiDAR frame (ICP) -> (R_B0B1, p_B0B1, cov_B) in the body frame.

    T_B0B1 = T_BL T_L0L1 T_LB. The covariance is over [dtheta, dp] in the convention of
    :class:`RelativePoseFactor` (R_z = R Exp(dtheta), p_z = p + dp): with p_LB = -R_BL^T p_BL,
    ``dtheta_B = R_BL dtheta_L``, ``dp_B = R_BL dp_L - R_BL R_L0L1 hat(p_LB) dtheta_L``.
    """
    R_L = np.asarray(R_L0L1, dtype=float)
    p_L = np.asarray(p_L0L1, dtype=float)
    R_BL = np.asarray(R_BL, dtype=float)
    p_BL = np.asarray(p_BL, dtype=float)
    C = np.asarray(cov_L, dtype=float)
    if C.shape != (6, 6):
        raise FactorError(f"LiDAR increment covariance: expected (6, 6) over [dtheta, dp], got {C.shape}")
    p_LB = -R_BL.T @ p_BL
    R_B = R_BL @ R_L @ R_BL.T
    p_B = R_BL @ (R_L @ p_LB + p_L) + p_BL
    J = np.zeros((6, 6))
    J[0:3, 0:3] = R_BL
    J[3:6, 0:3] = -R_BL @ R_L @ hat(p_LB)
    J[3:6, 3:6] = R_BL
    return R_B, p_B, J @ C @ J.T
