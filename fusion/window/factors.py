"""Residuals of the keyframe window, with their Jacobians and whitening, each written once, batched.

A factor object is a batch of n factors of one kind: its constructor makes one (n = 1), and
:func:`make_batches` stacks the factors of one kind and shape into one object, so that the solver
evaluates each kind in one vectorised call. ``evaluate(state) -> (r (n, m), [(keys (n,), J (n, m, d))])``
gives the *raw* residuals and ``J = d r / d (error of the variable of that key)`` (the variables,
their keys and their manifold: :mod:`fusion.window.variables`); ``W`` (n, m, m) holds the square
roots of the informations, ``W^T W = cov^+`` (:func:`sqrt_information`), so the whitened residual
is ``W @ r``. A rank-deficient covariance (an ICP increment along the axis of a straight pipe)
keeps only the rows of its range, padded with zero rows: the solver gets no information along
the degenerate direction.

Factors (i, j keyframe indices, dt = t_j - t_i, g_W = (0, 0, -9.80665)):

* ImuFactor (Forster 2017): ``[Log(dR(b)^T R_i^T R_j), R_i^T (v_j - v_i - g dt) - dv(b),
  R_i^T (p_j - p_i - v_i dt - g dt^2/2) - dp(b)]``, biases of keyframe i, cov of the preintegration.
* BiasWalkFactor: ``[b_g,j - b_g,i, b_a,j - b_a,i]``, cov ``diag(sigma_bg^2, sigma_ba^2) dt``.
* PriorFactor: ``x_0 (-) x_prior`` over [keyframe 0, scales], cov = the filter's marginal.
* EncoderFactor: ``s_e d_nominal - n . (p_j - p_i)`` with n the unit bisector of the body x
  axes of i and j (the chord direction of a circular arc; arc minus chord is ``L theta^2 / 24``).
* BodyVelocityFactor: ``S (R_i^T v_i - v_B)`` for visual velocity or wheel odometry (S selects
  rows); NonholonomicFactor is its lateral and vertical rows with v_B = 0.
* BodyVelocityAtFactor: body velocity at a time between keyframes, through the IMU preintegrated
  from the earlier keyframe to that time.
* RelativePoseFactor: ``[Log(R_z^T R_i^T R_j), R_i^T (p_j - p_i) - p_z]`` for an ICP increment
  T_BiBj (already in the body frame), 6x6 cov over ``[dtheta, dp]``, may be rank-deficient.
* CylinderAxisFactor: the pipe axis (unit ``axis_W``, point ``point_W``, held constant over a
  reference window) seen from keyframe i: tilt ``Bm^T R_i^T axis_W`` and lateral offset
  ``Bm^T (R_i^T (I - a a^T)(p_i - point_W) - offset_B)`` with Bm (3, 2) an orthonormal basis
  perpendicular to the measured axis direction ``axis_B``; 4x4 cov over [tilt(2), offset(2)].
  CylinderAxisVariableFactor: the same with the axis a variable of the window.

Bad input (a non-finite or wrongly sized measurement or covariance) raises :class:`FactorError`.
"""

from __future__ import annotations

import copy

import numpy as np

from fusion.state import GRAVITY_W
from fusion.window.preintegration import Preintegrated
from fusion.window.variables import (
    AXIS_DIM,
    KF_DIM,
    SCALE,
    WindowState,
    axis_key,
    perpendicular_bases,
    perpendicular_basis,
)
from fusion.window.whitening import (
    FactorError,
    as_covariance,
    as_vector,
    huber_weights,
    padded,
    positive,
    sqrt_information,
)
from pipeodo.core.lie import hat, so3_exp, so3_log, so3_right_jacobian, so3_right_jacobian_inv

__all__ = [
    "AXIS_DIM", "KF_DIM", "SCALE", "BiasWalkFactor", "BodyVelocityAtFactor", "BodyVelocityFactor",
    "CylinderAxisFactor", "CylinderAxisVariableFactor", "EncoderFactor", "Factor", "FactorError", "ImuFactor",
    "NonholonomicFactor", "PriorFactor", "RelativePoseFactor", "WindowState", "axis_key", "huber_weights",
    "make_batches", "perpendicular_basis", "sqrt_information", "stack",
]

_TH, _P, _V, _BG, _BA = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15)


def _T(M):
    return np.swapaxes(M, -1, -2)


def _mv(M, v):
    return (M @ v[..., None])[..., 0]


# ------------------------------------------------------------------ batches
class Factor:
    """A batch of n factors of one kind: ``W`` (n, m, m), ``evaluate(st) -> (r (n, m), [(keys (n,), J)])``.

    ``batched`` names the per-factor arrays (leading axis n) that :func:`stack` joins; every other
    attribute is shared by the batch, and :meth:`group` says which factors may be stacked.
    """

    name = "factor"
    batched: tuple[str, ...] = ()
    huber: float | None = None  # Huber threshold on the whitened residual norm (None: least squares)
    W: np.ndarray

    def __len__(self) -> int:
        return self.W.shape[0]

    def group(self) -> tuple:
        """Factors of equal groups stack into one batch: kind, residual size, robust threshold."""
        return (type(self), self.W.shape[2], self.huber)

    def evaluate(self, st: WindowState):  # pragma: no cover - interface
        raise NotImplementedError


def stack(fs: list[Factor]) -> Factor:
    """One batch of the factors fs (all of one group), in their order."""
    out = copy.copy(fs[0])
    for attr in ("W",) + fs[0].batched:
        setattr(out, attr, np.concatenate([getattr(f, attr) for f in fs]))
    return out


def make_batches(factors: list[Factor]) -> list[Factor]:
    """Stack factors by group into batches (groups in order of first appearance)."""
    groups: dict = {}
    for f in factors:
        groups.setdefault(f.group(), []).append(f)
    return [stack(fs) for fs in groups.values()]


# ------------------------------------------------------------------ IMU
class _Preintegrations(Factor):
    """Holds one IMU preintegration per factor, from keyframe ``i``, bias-corrected at i's biases."""

    _pre = ("dt", "dR", "dv", "dp", "J_R_bg", "J_v_bg", "J_v_ba", "J_p_bg", "J_p_ba", "b_g0", "b_a0", "cov_pre")

    def _set_preintegration(self, pre: Preintegrated, what: str) -> None:
        positive(pre.dt, f"{what} interval (s)")
        parts = {"dR": pre.dR, "dv": pre.dv, "dp": pre.dp, "J_R_bg": pre.J_R_bg, "J_v_bg": pre.J_v_bg,
                 "J_v_ba": pre.J_v_ba, "J_p_bg": pre.J_p_bg, "J_p_ba": pre.J_p_ba, "b_g0": pre.b_g0, "b_a0": pre.b_a0}
        for part, x in parts.items():
            shape = (3,) if part in ("dv", "dp", "b_g0", "b_a0") else (3, 3)
            if np.shape(x) != shape:
                raise FactorError(f"{what} {part}: expected shape {shape}, got {np.shape(x)}")
        # one finiteness check of all values: this runs for every IMU factor of every build
        if not np.isfinite(np.concatenate([np.ravel(x) for x in parts.values()])).all():
            bad = [part for part, x in parts.items() if not np.isfinite(x).all()]
            raise FactorError(f"{what}: expected finite deltas, Jacobians and biases, got non-finite {bad}")
        self.dt = np.array([float(pre.dt)])
        self.dR, self.dv, self.dp = pre.dR[None], pre.dv[None], pre.dp[None]
        self.J_R_bg, self.J_v_bg, self.J_v_ba = pre.J_R_bg[None], pre.J_v_bg[None], pre.J_v_ba[None]
        self.J_p_bg, self.J_p_ba = pre.J_p_bg[None], pre.J_p_ba[None]
        self.b_g0, self.b_a0 = pre.b_g0[None], pre.b_a0[None]
        self.cov_pre = as_covariance(pre.cov, 9, f"{what} covariance")[None]

    def _corrected(self, st: WindowState):
        """phi_b = J_R_bg db_g, and the deltas (dR, dv, dp) at the biases of keyframe i."""
        i = self.i
        dbg = st.b_g[i] - self.b_g0
        dba = st.b_a[i] - self.b_a0
        phi_b = _mv(self.J_R_bg, dbg)
        dR = self.dR @ so3_exp(phi_b)
        dv = self.dv + _mv(self.J_v_bg, dbg) + _mv(self.J_v_ba, dba)
        dp = self.dp + _mv(self.J_p_bg, dbg) + _mv(self.J_p_ba, dba)
        return phi_b, dR, dv, dp


class ImuFactor(_Preintegrations):
    name = "imu"
    batched = ("i", "j") + _Preintegrations._pre

    def __init__(self, i: int, j: int, pre: Preintegrated):
        self.i, self.j = np.array([i]), np.array([j])
        self._set_preintegration(pre, f"IMU preintegration {i}->{j}")
        self.W = padded(sqrt_information(pre.cov, f"IMU preintegration {i}->{j} covariance"))

    def evaluate(self, st):
        i, j, dt = self.i, self.j, self.dt
        n = i.shape[0]
        Ri, Rj = st.R[i], st.R[j]
        RiT = _T(Ri)
        phi_b, dR, dv, dp = self._corrected(st)
        rR = so3_log(_T(dR) @ RiT @ Rj)
        av = _mv(RiT, st.v[j] - st.v[i] - GRAVITY_W * dt[:, None])
        ap = _mv(RiT, st.p[j] - st.p[i] - st.v[i] * dt[:, None] - 0.5 * GRAVITY_W * (dt * dt)[:, None])
        r = np.concatenate([rR, av - dv, ap - dp], axis=1)
        Jri = so3_right_jacobian_inv(rR)
        Ji = np.zeros((n, 9, KF_DIM))
        Jj = np.zeros((n, 9, KF_DIM))
        Ji[:, 0:3, _TH] = -Jri @ _T(Rj) @ Ri
        Ji[:, 0:3, _BG] = -Jri @ _T(so3_exp(rR)) @ so3_right_jacobian(phi_b) @ self.J_R_bg
        Jj[:, 0:3, _TH] = Jri
        Ji[:, 3:6, _TH] = hat(av)
        Ji[:, 3:6, _V] = -RiT
        Ji[:, 3:6, _BG] = -self.J_v_bg
        Ji[:, 3:6, _BA] = -self.J_v_ba
        Jj[:, 3:6, _V] = RiT
        Ji[:, 6:9, _TH] = hat(ap)
        Ji[:, 6:9, _P] = -RiT
        Ji[:, 6:9, _V] = -RiT * dt[:, None, None]
        Ji[:, 6:9, _BG] = -self.J_p_bg
        Ji[:, 6:9, _BA] = -self.J_p_ba
        Jj[:, 6:9, _P] = RiT
        return r, [(i, Ji), (j, Jj)]


class BiasWalkFactor(Factor):
    name = "bias_walk"
    batched = ("i", "j")

    def __init__(self, i: int, j: int, dt: float, sigma_bg: float, sigma_ba: float):
        if not dt > 0:
            raise FactorError(f"bias random walk {i}->{j}: expected dt > 0 s, got {dt!r}")
        positive(sigma_bg, f"bias random walk {i}->{j} gyro sigma")
        positive(sigma_ba, f"bias random walk {i}->{j} accelerometer sigma")
        self.i, self.j = np.array([i]), np.array([j])
        w = np.r_[np.full(3, 1.0 / (sigma_bg * np.sqrt(dt))), np.full(3, 1.0 / (sigma_ba * np.sqrt(dt)))]
        self.W = np.diag(w)[None]

    def evaluate(self, st):
        i, j = self.i, self.j
        r = np.concatenate([st.b_g[j] - st.b_g[i], st.b_a[j] - st.b_a[i]], axis=1)
        Jj = np.zeros((i.shape[0], 6, KF_DIM))
        Jj[:, :, 9:15] = np.eye(6)
        return r, [(i, -Jj), (j, Jj)]


class PriorFactor(Factor):
    """Prior on keyframe k (normally 0) and the scales: mean x_prior (fusion.state layout), cov."""

    name = "prior"
    batched = ("k", "R0", "rest", "s0")

    def __init__(self, k: int, x_prior: np.ndarray, cov: np.ndarray, n_encoders: int):
        x = np.asarray(x_prior, dtype=float).ravel()
        E = n_encoders
        if x.shape[0] < 21 + E:
            raise FactorError(f"prior mean: expected at least {21 + E} values (R, p, v, b_g, b_a, scales), "
                              f"got {x.shape[0]}")
        x = as_vector(x[:21 + E], 21 + E, "prior mean")
        C = np.asarray(cov, dtype=float)
        if C.shape != (KF_DIM + E, KF_DIM + E):
            raise FactorError(f"prior covariance: expected shape ({KF_DIM + E}, {KF_DIM + E}), got {C.shape}")
        self.k, self.E = np.array([k]), E
        self.R0 = x[0:9].reshape(1, 3, 3)
        self.rest = x[None, 9:21]
        self.s0 = x[None, 21:21 + E]
        self.W = padded(sqrt_information(C, "prior covariance (filter marginal at the first keyframe)"))

    def evaluate(self, st):
        k, E = self.k, self.E
        n = k.shape[0]
        rth = so3_log(_T(self.R0) @ st.R[k])
        rest = np.concatenate([st.p[k], st.v[k], st.b_g[k], st.b_a[k]], axis=1) - self.rest
        r = np.concatenate([rth, rest, st.s[None, :] - self.s0], axis=1)
        Jk = np.zeros((n, KF_DIM + E, KF_DIM))
        Jk[:, 0:3, 0:3] = so3_right_jacobian_inv(rth)
        Jk[:, 3:15, 3:15] = np.eye(12)
        Js = np.zeros((n, KF_DIM + E, E))
        Js[:, KF_DIM:, :] = np.eye(E)
        return r, [(k, Jk), (np.full(n, SCALE), Js)]


class EncoderFactor(Factor):
    """Encoder e measured d_nominal metres (ticks x nominal metres per tick) between keyframes i, j."""

    name = "encoder"
    batched = ("i", "j", "d", "e")

    def __init__(self, i: int, j: int, d_nominal_m: float, sigma_m: float, encoder: int, n_encoders: int,
                 huber: float | None = None):
        self.huber = huber
        if not sigma_m > 0:
            raise FactorError(f"encoder increment {i}->{j}: expected sigma > 0 m, got {sigma_m!r}")
        if not 0 <= encoder < n_encoders:
            raise FactorError(f"encoder increment {i}->{j}: expected an encoder index < {n_encoders}, got {encoder}")
        self.i, self.j, self.e, self.E = np.array([i]), np.array([j]), np.array([encoder]), n_encoders
        self.d = as_vector(d_nominal_m, 1, f"encoder increment {i}->{j} (m)")
        self.W = np.array([[[1.0 / sigma_m]]])

    def group(self) -> tuple:
        return super().group() + (self.E,)

    def evaluate(self, st):
        i, j = self.i, self.j
        n = i.shape[0]
        u = st.R[i][:, :, 0] + st.R[j][:, :, 0]  # R e1 + R e1
        nu = np.linalg.norm(u, axis=1)
        nv = u / nu[:, None]
        dp = st.p[j] - st.p[i]
        r = (st.s[self.e] * self.d - np.sum(nv * dp, axis=1))[:, None]
        Pn = (np.eye(3) - nv[:, :, None] * nv[:, None, :]) / nu[:, None, None]
        w = _mv(_T(Pn), dp)  # dp^T Pn
        He = hat(np.array([1.0, 0.0, 0.0]))
        Ji = np.zeros((n, 1, KF_DIM))
        Jj = np.zeros((n, 1, KF_DIM))
        Ji[:, 0, _P] = nv
        Jj[:, 0, _P] = -nv
        # du/dtheta_i = -R_i hat(e1)
        Ji[:, 0, _TH] = _mv(_T(st.R[i] @ He), w)
        Jj[:, 0, _TH] = _mv(_T(st.R[j] @ He), w)
        Js = np.zeros((n, 1, self.E))
        Js[np.arange(n), 0, self.e] = self.d
        return r, [(i, Ji), (j, Jj), (np.full(n, SCALE), Js)]


# ------------------------------------------------------------------ body velocity
class BodyVelocityFactor(Factor):
    """Body-frame velocity v_B at keyframe k (visual velocity, wheel odometry), cov over the rows kept."""

    name = "body_velocity"
    batched = ("k", "z")

    def __init__(self, k: int, v_B, cov, rows=(0, 1, 2)):
        self.k = np.array([k])
        self.rows = np.asarray(rows, dtype=int)
        self.z = as_vector(v_B, 3, f"body velocity at keyframe {k} (m/s)")[None, self.rows]
        m = self.rows.size
        C = np.asarray(cov, dtype=float)
        if C.shape != (m, m):
            raise FactorError(f"body velocity at keyframe {k}: expected a ({m}, {m}) covariance, got {C.shape}")
        self.W = padded(sqrt_information(C, f"body velocity covariance at keyframe {k}"))

    def group(self) -> tuple:
        return super().group() + (tuple(self.rows),)

    def evaluate(self, st):
        k = self.k
        Rt = _T(st.R[k])
        vb = _mv(Rt, st.v[k])
        J = np.zeros((k.shape[0], 3, KF_DIM))
        J[:, :, _TH] = hat(vb)
        J[:, :, _V] = Rt
        return vb[:, self.rows] - self.z, [(k, J[:, self.rows])]


class NonholonomicFactor(BodyVelocityFactor):
    """The crawler does not slide sideways or jump: (v_B)_y = (v_B)_z = 0 with sigma (m/s)."""

    name = "nonholonomic"

    def __init__(self, k: int, sigma_m_s: float):
        super().__init__(k, np.zeros(3), np.eye(2) * sigma_m_s ** 2, rows=(1, 2))


class BodyVelocityAtFactor(_Preintegrations):
    """Body velocity v_B measured at a time t between keyframes i and the next one.

    The state at t follows from keyframe i through the IMU preintegrated over [t_i, t]
    (``pre``): ``R(t) = R_i dR(b)``, ``v(t) = v_i + g tau + R_i dv(b)``, so
    ``r = dR^T (R_i^T (v_i + g tau) + dv) - v_B``. The preintegration noise over [t_i, t] is added
    to the measurement covariance by :meth:`set_noise`.
    """

    name = "body_velocity_at"
    batched = ("i", "z", "C") + _Preintegrations._pre

    def __init__(self, i: int, pre: Preintegrated, v_B, cov):
        self.i = np.array([i])
        self._set_preintegration(pre, f"IMU preintegration after keyframe {i}")
        self.z = as_vector(v_B, 3, f"body velocity after keyframe {i} (m/s)")[None]
        self.C = as_covariance(cov, 3, f"body velocity after keyframe {i}")[None]
        self.W = padded(sqrt_information(self.C[0], f"body velocity covariance after keyframe {i}"))

    def _parts(self, st):
        phi_b, dR, dv, _ = self._corrected(st)
        u = _mv(_T(st.R[self.i]), st.v[self.i] + GRAVITY_W * self.dt[:, None])
        return phi_b, dR, dv, u

    def set_noise(self, st) -> None:
        """Fold the preintegration noise in, linearised at st (done once, by the window)."""
        _, dR, dv, u = self._parts(st)
        # r depends on [dtheta_pre, dv_pre] through G = [hat(dR^T (u + dv)), dR^T]
        G = np.concatenate([hat(_mv(_T(dR), u + dv)), _T(dR)], axis=2)
        self.W = np.concatenate([
            padded(sqrt_information(self.C[a] + G[a] @ self.cov_pre[a, 0:6, 0:6] @ G[a].T,
                                     f"body velocity covariance after keyframe {self.i[a]}"))
            for a in range(len(self))
        ])

    def evaluate(self, st):
        i = self.i
        phi_b, dR, dv, u = self._parts(st)
        dRT = _T(dR)
        y = _mv(dRT, u + dv)
        J = np.zeros((i.shape[0], 3, KF_DIM))
        J[:, :, _TH] = dRT @ hat(u)
        J[:, :, _V] = dRT @ _T(st.R[i])
        J[:, :, _BG] = hat(y) @ so3_right_jacobian(phi_b) @ self.J_R_bg + dRT @ self.J_v_bg
        J[:, :, _BA] = dRT @ self.J_v_ba
        return y - self.z, [(i, J)]


# ------------------------------------------------------------------ LiDAR: ICP and cylinder
class RelativePoseFactor(Factor):
    """Relative pose T_BiBj measured (ICP increment in B), cov (6, 6) over [dtheta, dp], may be singular."""

    name = "relative_pose"
    batched = ("i", "j", "Rz", "pz")

    def __init__(self, i: int, j: int, R_ij, p_ij, cov, rel_tol: float = 1e-9):
        self.i, self.j = np.array([i]), np.array([j])
        self.Rz = as_vector(R_ij, 9, f"relative pose {i}->{j} rotation").reshape(1, 3, 3)
        self.pz = as_vector(p_ij, 3, f"relative pose {i}->{j} translation (m)")[None]
        C = np.asarray(cov, dtype=float)
        if C.shape != (6, 6):
            raise FactorError(f"relative pose {i}->{j}: expected a (6, 6) covariance over [dtheta, dp], got {C.shape}")
        self.W = padded(sqrt_information(C, f"relative pose {i}->{j} covariance", rel_tol))

    def evaluate(self, st):
        i, j = self.i, self.j
        n = i.shape[0]
        Ri, Rj = st.R[i], st.R[j]
        rth = so3_log(_T(self.Rz) @ _T(Ri) @ Rj)
        a = _mv(_T(Ri), st.p[j] - st.p[i])
        Jri = so3_right_jacobian_inv(rth)
        Ji = np.zeros((n, 6, KF_DIM))
        Jj = np.zeros((n, 6, KF_DIM))
        Ji[:, 0:3, _TH] = -Jri @ _T(Rj) @ Ri
        Jj[:, 0:3, _TH] = Jri
        Ji[:, 3:6, _TH] = hat(a)
        Ji[:, 3:6, _P] = -_T(Ri)
        Jj[:, 3:6, _P] = _T(Ri)
        return np.concatenate([rth, a - self.pz], axis=1), [(i, Ji), (j, Jj)]


def _axis_seen(BmT, Rt, a, Pa, w, o):
    """Residual [tilt, offset] (n, 4) of axis a (n, 3) through w = p - c seen with R^T = Rt, and its
    keyframe Jacobian (n, 4, 15); also aB = R^T a and the across-axis offset q = R^T Pa w."""
    aB = _mv(Rt, a)
    q = _mv(Rt, _mv(Pa, w))
    J = np.zeros((Rt.shape[0], 4, KF_DIM))
    J[:, 0:2, _TH] = BmT @ hat(aB)
    J[:, 2:4, _TH] = BmT @ hat(q)
    J[:, 2:4, _P] = BmT @ Rt @ Pa
    return np.concatenate([_mv(BmT, aB), _mv(BmT, q) - o], axis=1), J


class CylinderAxisFactor(Factor):
    """Pipe axis (axis_W, point_W) measured from keyframe k as direction axis_B and offset offset_B."""

    name = "cylinder_axis"
    batched = ("k", "a", "c", "Bm", "o", "Pa")

    def __init__(self, k: int, axis_B, offset_B, cov, axis_W, point_W):
        self.k = np.array([k])
        what = f"cylinder axis at keyframe {k}"
        m = as_vector(axis_B, 3, f"{what}: axis_B")
        a = as_vector(axis_W, 3, f"{what}: axis_W")
        nm, na = np.linalg.norm(m), np.linalg.norm(a)
        if not (nm > 0 and na > 0):
            raise FactorError(f"{what}: expected non-zero axis directions, got axis_B={m.tolist()}, "
                              f"axis_W={a.tolist()}")
        Bm = perpendicular_basis(m / nm)
        self.Bm = Bm[None]
        self.a = (a / na)[None]
        self.c = as_vector(point_W, 3, f"{what}: point_W (m)")[None]
        self.o = (Bm.T @ as_vector(offset_B, 3, f"{what}: offset_B (m)"))[None]
        C = np.asarray(cov, dtype=float)
        if C.shape != (4, 4):
            raise FactorError(f"{what}: expected a (4, 4) covariance over [tilt (2), offset (2)], got {C.shape}")
        self.W = padded(sqrt_information(C, f"cylinder axis covariance at keyframe {k}"))
        self.Pa = (np.eye(3) - np.outer(self.a[0], self.a[0]))[None]

    def evaluate(self, st):
        k = self.k
        r, J = _axis_seen(_T(self.Bm), _T(st.R[k]), self.a, self.Pa, st.p[k] - self.c, self.o)
        return r, [(k, J)]


class CylinderAxisVariableFactor(CylinderAxisFactor):
    """As CylinderAxisFactor, but the pipe axis is a window variable (key ``axis_key(axis_id)``):
    the straight pipe's axis is unknown and held constant over the reference window, so the
    cylinder fits constrain the keyframes relative to each other (tilt and lateral offset)."""

    name = "cylinder_axis_variable"
    batched = CylinderAxisFactor.batched + ("axis_id",)

    def __init__(self, k: int, axis_B, offset_B, cov, axis_id: int):
        super().__init__(k, axis_B, offset_B, cov, np.array([1.0, 0.0, 0.0]), np.zeros(3))
        self.axis_id = np.array([int(axis_id)])

    def group(self) -> tuple:
        return super().group() + (int(self.axis_id[0]),)  # one batch per axis

    def evaluate(self, st):
        k, ia = self.k, self.axis_id
        a, c = st.axis_a[ia], st.axis_c[ia]
        Ba = perpendicular_bases(a)
        Rt = _T(st.R[k])
        BmT = _T(self.Bm)
        Pa = np.eye(3) - a[:, :, None] * a[:, None, :]
        w = st.p[k] - c
        r, J = _axis_seen(BmT, Rt, a, Pa, w, self.o)
        aw = _mv(a[:, None, :], w)  # a . w, (n, 1)
        wB = w[:, None, :] @ Ba  # w^T Ba, (n, 1, 2)
        Jax = np.zeros((k.shape[0], 4, AXIS_DIM))
        Jax[:, 0:2, 0:2] = BmT @ Rt @ Ba
        Jax[:, 2:4, 0:2] = -BmT @ Rt @ (aw[:, :, None] * Ba + a[:, :, None] * wB)
        Jax[:, 2:4, 2:4] = -BmT @ Rt @ Ba
        return r, [(k, J), (-2 - ia, Jax)]  # -2 - ia: axis_key of each factor's axis
