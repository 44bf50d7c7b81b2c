"""The window's unknowns: keyframe states, the encoder scales and the pipe axes, and their manifold.

Keyframe k has the error state ``[dtheta, dp, dv, db_g, db_a]`` (15, the order of
:mod:`fusion.state`), with the right perturbation ``R = R_hat Exp(dtheta)`` and plain vectors
otherwise; the encoder scales ``s`` (one per encoder, constant over the window, ``s = true /
nominal metres per tick`` as in the filter) are one extra block, key :data:`SCALE`; an estimated
pipe axis ``a`` is the block of key :func:`axis_key` (4: direction on the sphere, point across the axis).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeodo.core.lie import so3_exp, so3_log

SCALE = -1  # key of the encoder-scale block
KF_DIM = 15
AXIS_DIM = 4  # direction on the sphere (2) and the axis point across the axis (2)


def axis_key(axis_id: int) -> int:
    """Key of pipe-axis variable ``axis_id`` (0, 1, ...): -2, -3, ..."""
    return -2 - int(axis_id)


def perpendicular_basis(a) -> np.ndarray:
    """(3, 2) orthonormal basis of the plane perpendicular to unit vector a."""
    a = np.asarray(a, dtype=float)
    t = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    b1 = np.cross(a, t)
    b1 /= np.linalg.norm(b1)
    return np.stack([b1, np.cross(a, b1)], axis=1)


def perpendicular_bases(a) -> np.ndarray:
    """(n, 3, 2): :func:`perpendicular_basis` of each row of a (n, 3)."""
    a = np.asarray(a, dtype=float).reshape(-1, 3)
    return np.stack([perpendicular_basis(x) for x in a]) if a.shape[0] else np.zeros((0, 3, 2))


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
        axis_offset = KF_DIM * K + E + AXIS_DIM * (-2 - k)
        return np.where(k >= 0, KF_DIM * k, np.where(k == SCALE, KF_DIM * K, axis_offset))

    def copy(self) -> WindowState:
        return WindowState(self.R.copy(), self.p.copy(), self.v.copy(), self.b_g.copy(), self.b_a.copy(),
                           self.s.copy(), self.axis_a.copy(), self.axis_c.copy())

    def plus(self, dx: np.ndarray) -> WindowState:
        """State (+) dx (order in the class docstring)."""
        K, E, A = self.n_keyframes, self.s.shape[0], self.n_axes
        dx = np.asarray(dx, dtype=float)
        d = dx[: KF_DIM * K].reshape(K, KF_DIM)
        a, c = self.axis_a, self.axis_c
        if A:
            da = dx[KF_DIM * K + E:].reshape(A, AXIS_DIM)
            B = perpendicular_bases(self.axis_a)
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

    def minus(self, other: WindowState) -> np.ndarray:
        """dx with other.plus(dx) == self."""
        th = so3_log(np.swapaxes(other.R, -1, -2) @ self.R)
        kf = np.concatenate([th, self.p - other.p, self.v - other.v, self.b_g - other.b_g, self.b_a - other.b_a],
                            axis=1)
        ax = []
        for a0, c0, a1, c1 in zip(other.axis_a, other.axis_c, self.axis_a, self.axis_c):
            B = perpendicular_basis(a0)
            ax.append(np.r_[B.T @ a1 / (a0 @ a1), B.T @ (c1 - c0)])
        return np.concatenate([kf.ravel(), self.s - other.s] + ax)

    def keyframe_vector(self, k: int) -> np.ndarray:
        """Nominal keyframe k in the fusion.state layout [R (9), p, v, b_g, b_a, scales]."""
        return np.concatenate([self.R[k].ravel(), self.p[k], self.v[k], self.b_g[k], self.b_a[k], self.s])
