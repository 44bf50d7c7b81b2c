"""Cylinder-axis pseudo-measurement: the body's tilt against the pipe axis and its lateral offset
from it, relative to the pipe axis held constant within a reference window.

A cylinder fit (LiDAR RANSAC cylinder, :mod:`mapping.cylinder_fit`, taken to B) at time t gives
the pipe axis direction ``a_B`` and the offset ``o_B`` of the body origin from the axis. The pipe
axis is not a state: at the first accepted fit of a straight (the *reference*) the filter clones
its pose (R_c, p_c) into the cylinder clone slot (stochastic cloning) and keeps the reference fit
(a_r, o_r in the clone's body frame). The axis in W is then ``a_W = R_c a_r`` through the point
``q_W = p_c - R_c o_r``. Every later fit within the window measures

    a_hat = R^T R_c a_r                                     predicted axis in B
    o_hat = -(I - a_hat a_hat^T) R^T (q_W - p)              predicted offset of B from the axis
    h(x)  = [ E^T a_hat (2),  E^T o_hat (2) ],   z = [0, 0, E^T o_B]

with ``E`` (3, 2) the measured fit's basis orthogonal to ``a_B`` (so the measured tilt is 0).
R = the fit's 4x4 covariance + the reference fit's, mapped into E (``M = E^T R^T R_c E_r``) with
its tilt error growing into offset over the axial distance ``d`` travelled since the reference:
``J_r = [[M, 0], [-d M, M]]``. The reference's error is common to every update of a window,
which independent noise cannot represent; windows are therefore bounded (``window_s``) and a new
reference is taken after it, after an elbow, or after ``max_silence_s`` without an accepted fit.
``window_s`` is 600 s, i.e. in practice one window per straight: every new reference re-anchors
the tilt at the current estimate, so short windows let the gyro bias walk the pitch between them
(gas-main-500ft, 600 s, all sensors: 30-s windows drift 0.57 % with a 0.3-degree pitch error at the
end, 600-s windows 0.32 %); the model's NIS stays below its dimension either way (0.84-0.87 of 4).

Combination with the straight-pipe constraint (:mod:`fusion.models.straight_pipe`): both constrain
the same directions (pitch/yaw against a cloned pose, lateral offset), the straight-pipe one by
assumption and this one by measurement. While the cylinder model has fused within the last
``max_silence_s`` the straight-pipe update is skipped (its state machine keeps running so it takes
over when the fits stop), so the two are never counted together.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from fusion._so3 import exp3
from fusion.models.measurement import Measurement, ModelOutput, Rejection
from fusion.state import EP, ETH, NP, NR, Layout, clone_pose


@njit(cache=True)
def residual(x, X, z, params):
    """params = [xa, ea, a_r (3), o_r (3), E (3x2 row-major, 6)]; z = [0, 0, E^T o_B] -> Y (N, 4)."""
    N = X.shape[0]
    xa = int(params[0])
    ea = int(params[1])
    ar = params[2:5]
    orr = params[5:8]
    Em = params[8:14].reshape(3, 2)
    Y = np.empty((N, 4))
    Ex = np.empty((3, 3))
    R = x[NR:NR + 9].reshape(3, 3)
    Rc = x[xa:xa + 9].reshape(3, 3)
    aW = np.empty(3)
    qW = np.empty(3)
    for i in range(N):
        Xi = X[i]
        exp3(Xi[ETH], Xi[ETH + 1], Xi[ETH + 2], Ex)
        Ri = R @ Ex
        exp3(Xi[ea], Xi[ea + 1], Xi[ea + 2], Ex)
        Rci = Rc @ Ex
        for a in range(3):
            aW[a] = Rci[a, 0] * ar[0] + Rci[a, 1] * ar[1] + Rci[a, 2] * ar[2]
            qW[a] = x[xa + 9 + a] + Xi[ea + 3 + a] - (Rci[a, 0] * orr[0] + Rci[a, 1] * orr[1] + Rci[a, 2] * orr[2])
        p0 = x[NP] + Xi[EP]
        p1 = x[NP + 1] + Xi[EP + 1]
        p2 = x[NP + 2] + Xi[EP + 2]
        d0 = qW[0] - p0
        d1 = qW[1] - p1
        d2 = qW[2] - p2
        ah = np.empty(3)
        dq = np.empty(3)
        for a in range(3):
            ah[a] = Ri[0, a] * aW[0] + Ri[1, a] * aW[1] + Ri[2, a] * aW[2]
            dq[a] = Ri[0, a] * d0 + Ri[1, a] * d1 + Ri[2, a] * d2
        s = ah[0] * dq[0] + ah[1] * dq[1] + ah[2] * dq[2]
        oh = np.empty(3)
        for a in range(3):
            oh[a] = -(dq[a] - s * ah[a])
        for j in range(2):
            Y[i, j] = z[j] - (Em[0, j] * ah[0] + Em[1, j] * ah[1] + Em[2, j] * ah[2])
            Y[i, 2 + j] = z[2 + j] - (Em[0, j] * oh[0] + Em[1, j] * oh[1] + Em[2, j] * oh[2])
    return Y


def perp_basis(a: np.ndarray) -> np.ndarray:
    """(3, 2) orthonormal basis orthogonal to the unit vector a."""
    a = np.asarray(a, dtype=np.float64)
    seed = np.array([0.0, 0.0, 1.0]) if abs(a[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = seed - (seed @ a) * a
    u /= np.linalg.norm(u)
    return np.column_stack([u, np.cross(a, u)])


class CylinderAxisModel:
    name = "cylinder_axis"
    dim = 4

    def __init__(self, layout, clone_slot: int, *, window_s: float = 600.0, max_silence_s: float = 1.5,
                 exit_angle_rad: float = 0.05, sigma_floor_rad: float = 1e-3, sigma_floor_m: float = 2e-3):
        self.layout = layout
        cn = layout.nominal_clone(clone_slot)
        ce = layout.clone(clone_slot)
        self.xa, self.ea = cn.start, ce.start
        self.window_s, self.max_silence_s, self.exit_angle = window_s, max_silence_s, exit_angle_rad
        self.floor = np.diag([sigma_floor_rad ** 2] * 2 + [sigma_floor_m ** 2] * 2)
        # reference (snapshot/restore)
        self.ref = None  # (t, a_r, o_r, E_r, C_r)
        self.last_fused_t = -np.inf
        self.references = 0

    def snapshot(self):
        return (self.ref, self.last_fused_t, self.references)

    def restore(self, s) -> None:
        self.ref, self.last_fused_t, self.references = s

    def active(self, t: float) -> bool:
        """True while this model fuses (the straight-pipe update then stands aside)."""
        return self.ref is not None and t - self.last_fused_t <= self.max_silence_s

    def _take_reference(self, t: float, m, x: np.ndarray, P: np.ndarray) -> None:
        clone_pose(x, P, self.xa, self.ea)
        a = np.asarray(m.axis_B, dtype=np.float64)
        a = a / np.linalg.norm(a)
        o = np.asarray(m.offset_B, dtype=np.float64)
        o = o - (o @ a) * a
        E = np.asarray(m.basis_B, dtype=np.float64).reshape(3, 2)
        self.ref = (t, a, o, E, np.asarray(m.covariance, dtype=np.float64).reshape(4, 4) + self.floor)
        self.references += 1
        self.last_fused_t = t

    def measurement(self, t: float, m, x: np.ndarray, P: np.ndarray) -> ModelOutput:
        """The measurement against the reference, or a rejection: 'reference' when a new window
        starts (the pose is cloned), 'nonfinite' for an unusable fit."""
        a = np.asarray(m.axis_B, dtype=np.float64)
        na = float(np.linalg.norm(a))
        finite = np.isfinite(a).all() and np.isfinite(m.offset_B).all() and np.isfinite(m.covariance).all()
        if not (finite and na > 0.5):
            return Rejection("nonfinite")
        a = a / na
        if self.ref is not None and (t - self.ref[0] > self.window_s or t - self.last_fused_t > self.max_silence_s):
            self.ref = None
        if self.ref is None:
            self._take_reference(t, m, x, P)
            return Rejection("reference")
        _, a_r, o_r, E_r, C_r = self.ref
        R = x[Layout.nominal_R].reshape(3, 3)
        Rc = x[self.xa:self.xa + 9].reshape(3, 3)
        a_hat = R.T @ Rc @ a_r
        if float(np.arccos(np.clip(abs(a_hat @ a), -1.0, 1.0))) > self.exit_angle:
            # the axis turned (elbow) or the fit is another pipe: start a new window
            self._take_reference(t, m, x, P)
            return Rejection("reference")
        if a @ a_hat < 0:
            a = -a
        E = np.asarray(m.basis_B, dtype=np.float64).reshape(3, 2)
        E = E - np.outer(a, a @ E)
        E = E / np.linalg.norm(E, axis=0)
        o = np.asarray(m.offset_B, dtype=np.float64)
        qW = x[self.xa + 9:self.xa + 12] - Rc @ o_r
        d = float((x[Layout.nominal_p] - qW) @ (Rc @ a_r))
        M = E.T @ (R.T @ Rc) @ E_r
        J = np.zeros((4, 4))
        J[:2, :2] = M
        J[2:, :2] = -d * M
        J[2:, 2:] = M
        # the fit's covariance is given in its own basis; re-express it in E
        Em = np.asarray(m.basis_B, dtype=np.float64).reshape(3, 2)
        Mm = E.T @ Em
        Jm = np.zeros((4, 4))
        Jm[:2, :2] = Mm
        Jm[2:, 2:] = Mm
        Rn = Jm @ (np.asarray(m.covariance, dtype=np.float64).reshape(4, 4) + self.floor) @ Jm.T + J @ C_r @ J.T
        z = np.array([0.0, 0.0, float(E[:, 0] @ o), float(E[:, 1] @ o)])
        params = np.concatenate([[float(self.xa), float(self.ea)], a_r, o_r, E.ravel()])
        return Measurement(residual, z, 0.5 * (Rn + Rn.T), params)

    def accepted(self, t: float) -> None:
        self.last_fused_t = t
