"""Nominal state, error-state layout and plus/minus on the manifold.

Nominal state (one flat float64 array ``x``, preallocated, numba-friendly):

    x[0:9]    R_WB, row-major            x[9:12]  p_WB        x[12:15] v_W
    x[15:18]  b_g (gyro bias, rad/s)     x[18:21] b_a (accelerometer bias, m/s^2)
    x[21:21+E]  encoder scale s_e = true metres per tick / nominal metres per tick
    then, if ``wheel_scale``, the wheel-odometry speed scale s_w = true speed / reported speed
    (one more scale state right after the encoders'; ``S = E + wheel_scale`` scale states in all)
    then C clone slots of a past pose, 12 each: R (9, row-major), p (3)
    then, if ``accel_scale``, k_a (3): accelerometer scale errors, f_m - b_a = (1 + k_a) * f

Error state (tangent space, dimension ``n = 15 + S + 6 C``), right perturbation as in
:mod:`pipeodo.core.lie`:

    R = R_hat @ Exp(dtheta), p = p_hat + dp, v = v_hat + dv, b = b_hat + db, s = s_hat + ds,
    clones: R_c = R_c_hat @ Exp(dtheta_c), p_c = p_c_hat + dp_c; everything after the clones
    (k_a) is additive, in both layouts.

``plus(x, dx)`` applies an error vector, ``minus(x1, x2)`` returns ``dx`` with
``plus(x2, dx) == x1``. Both have batched numba versions over sigma points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from fusion._so3 import exp3, log3, orthonormalise

GRAVITY_W = np.array([0.0, 0.0, -9.80665])

# nominal offsets
NR, NP, NV, NBG, NBA, NS = 0, 9, 12, 15, 18, 21
# error-state offsets
ETH, EP, EV, EBG, EBA, ES = 0, 3, 6, 9, 12, 15


@dataclass(frozen=True, slots=True)
class Layout:
    """Sizes and named slices of the nominal and error state."""

    n_encoders: int = 1
    n_clones: int = 0
    accel_scale: bool = False
    wheel_scale: bool = False

    @property
    def n_scales(self) -> int:
        """Scale states of the speed sensors: the encoders', then wheel odometry's if carried. The
        compiled kernels (plus/minus, the update) take this count as their ``n_enc``."""
        return self.n_encoders + (1 if self.wheel_scale else 0)

    @property
    def nominal_dim(self) -> int:
        return NS + self.n_scales + 12 * self.n_clones + (3 if self.accel_scale else 0)

    @property
    def dim(self) -> int:
        return ES + self.n_scales + 6 * self.n_clones + (3 if self.accel_scale else 0)

    @property
    def nominal_k_a(self) -> int:
        """Nominal index of k_a (-1 without accelerometer scale states)."""
        return NS + self.n_scales + 12 * self.n_clones if self.accel_scale else -1

    @property
    def k_a(self) -> slice:
        a = ES + self.n_scales + 6 * self.n_clones
        return slice(a, a + 3) if self.accel_scale else slice(a, a)

    @property
    def nominal_wheel_scale(self) -> int:
        """Nominal index of the wheel-odometry speed scale (-1 without it)."""
        return NS + self.n_encoders if self.wheel_scale else -1

    @property
    def wheel_scale_index(self) -> int:
        """Error-state index of the wheel-odometry speed scale (-1 without it)."""
        return ES + self.n_encoders if self.wheel_scale else -1

    # error-state slices
    theta = slice(ETH, ETH + 3)
    p = slice(EP, EP + 3)
    v = slice(EV, EV + 3)
    b_g = slice(EBG, EBG + 3)
    b_a = slice(EBA, EBA + 3)
    pose = slice(ETH, EP + 3)  # [dtheta, dp], the pose block of P
    # nominal-state slices
    nominal_R = slice(NR, NR + 9)  # R_WB, row-major
    nominal_p = slice(NP, NP + 3)
    nominal_v = slice(NV, NV + 3)
    nominal_b_g = slice(NBG, NBG + 3)
    nominal_b_a = slice(NBA, NBA + 3)
    nominal_scale_start = NS  # nominal index of encoder 0's scale

    @property
    def nominal_scale(self) -> slice:
        return slice(NS, NS + self.n_encoders)

    @property
    def scale(self) -> slice:
        """The encoders' scale states (error state; wheel odometry's is :attr:`wheel_scale_index`)."""
        return slice(ES, ES + self.n_encoders)

    def clone(self, i: int) -> slice:
        """Error-state slice [dtheta_c, dp_c] of clone slot i."""
        a = ES + self.n_scales + 6 * i
        return slice(a, a + 6)

    def nominal_clone(self, i: int) -> slice:
        a = NS + self.n_scales + 12 * i
        return slice(a, a + 12)

    def names(self) -> list[str]:
        out = [f"{b}_{a}" for b in ("theta", "p", "v", "bg", "ba") for a in "xyz"]
        out += [f"scale_{i}" for i in range(self.n_encoders)]
        out += ["scale_wheel_odometry"] if self.wheel_scale else []
        for c in range(self.n_clones):
            out += [f"clone{c}_{b}_{a}" for b in ("theta", "p") for a in "xyz"]
        if self.accel_scale:
            out += [f"ka_{a}" for a in "xyz"]
        return out


def new_nominal(layout: Layout) -> np.ndarray:
    """Identity attitude, zero position, velocity and biases, unit encoder and wheel scales."""
    x = np.zeros(layout.nominal_dim)
    x[NR:NR + 9] = np.eye(3).ravel()
    x[NS:NS + layout.n_scales] = 1.0
    for c in range(layout.n_clones):
        s = layout.nominal_clone(c)
        x[s.start:s.start + 9] = np.eye(3).ravel()
    return x


def clone_pose(x: np.ndarray, P: np.ndarray, xa: int, ea: int) -> None:
    """Stochastic cloning: copy the pose (R_WB, p_WB) into the clone slot at nominal offset ``xa``
    and error offset ``ea``, with its covariance and its cross-covariances with the whole state."""
    x[xa:xa + 12] = x[NR:NP + 3]
    c = slice(ea, ea + 6)
    pose = Layout.pose
    P[c, :] = P[pose, :]
    P[:, c] = P[:, pose]
    P[c, c] = P[pose, pose]


@njit(cache=True)
def plus_inplace(x, dx, n_enc, n_clones):
    """x <- x (+) dx, for one nominal state."""
    E = np.empty((3, 3))
    R = x[NR:NR + 9].reshape(3, 3)
    exp3(dx[ETH], dx[ETH + 1], dx[ETH + 2], E)
    Rn = R @ E
    orthonormalise(Rn)
    x[NR:NR + 9] = Rn.ravel()
    for j in range(EP, ES + n_enc):
        x[j + NP - EP] += dx[j]  # p, v, bg, ba, scales are contiguous in both layouts (offset 6)
    for c in range(n_clones):
        xa = NS + n_enc + 12 * c
        ea = ES + n_enc + 6 * c
        Rc = x[xa:xa + 9].reshape(3, 3)
        exp3(dx[ea], dx[ea + 1], dx[ea + 2], E)
        Rcn = Rc @ E
        orthonormalise(Rcn)
        x[xa:xa + 9] = Rcn.ravel()
        for j in range(3):
            x[xa + 9 + j] += dx[ea + 3 + j]
    xt = NS + n_enc + 12 * n_clones
    et = ES + n_enc + 6 * n_clones
    for j in range(dx.shape[0] - et):
        x[xt + j] += dx[et + j]


@njit(cache=True)
def minus(x1, x2, n_enc, n_clones):
    """dx with x2 (+) dx == x1."""
    xt = NS + n_enc + 12 * n_clones
    et = ES + n_enc + 6 * n_clones
    n = et + (x1.shape[0] - xt)
    dx = np.empty(n)
    R1 = x1[NR:NR + 9].reshape(3, 3)
    R2 = x2[NR:NR + 9].reshape(3, 3)
    th = np.empty(3)
    log3(R2.T @ R1, th)
    dx[ETH:ETH + 3] = th
    for j in range(EP, ES + n_enc):
        dx[j] = x1[j + NP - EP] - x2[j + NP - EP]
    for c in range(n_clones):
        xa = NS + n_enc + 12 * c
        ea = ES + n_enc + 6 * c
        log3(x2[xa:xa + 9].reshape(3, 3).T @ x1[xa:xa + 9].reshape(3, 3), th)
        dx[ea:ea + 3] = th
        for j in range(3):
            dx[ea + 3 + j] = x1[xa + 9 + j] - x2[xa + 9 + j]
    for j in range(n - et):
        dx[et + j] = x1[xt + j] - x2[xt + j]
    return dx


def plus(x: np.ndarray, dx: np.ndarray, layout: Layout) -> np.ndarray:
    """Return x (+) dx (copy)."""
    y = np.array(x, dtype=np.float64, copy=True)
    plus_inplace(y, np.ascontiguousarray(dx, dtype=np.float64), layout.n_scales, layout.n_clones)
    return y


def state_minus(x1: np.ndarray, x2: np.ndarray, layout: Layout) -> np.ndarray:
    """Return x1 (-) x2."""
    return minus(np.ascontiguousarray(x1), np.ascontiguousarray(x2), layout.n_scales, layout.n_clones)


@njit(cache=True)
def reset_covariance(P, dtheta):
    """Covariance reset after injecting an error mean: G = blockdiag(I - hat(dtheta)/2, I).

    The error is re-centred on the new nominal; for the rotation block the first-order
    Jacobian of that re-centring is ``I - 0.5 hat(dtheta)`` (Sola 2017, sec. 7.2).
    """
    n = P.shape[0]
    G = np.eye(3)
    G[0, 1] += 0.5 * dtheta[2]
    G[0, 2] -= 0.5 * dtheta[1]
    G[1, 0] -= 0.5 * dtheta[2]
    G[1, 2] += 0.5 * dtheta[0]
    G[2, 0] += 0.5 * dtheta[1]
    G[2, 1] -= 0.5 * dtheta[0]
    top = G @ P[0:3, :]
    P[0:3, :] = top
    left = P[:, 0:3] @ G.T
    P[:, 0:3] = left
    for i in range(n):
        for j in range(i + 1, n):
            a = 0.5 * (P[i, j] + P[j, i])
            P[i, j] = a
            P[j, i] = a
