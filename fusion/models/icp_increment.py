"""KISS-ICP increment: relative pose of the body between two scan times, through a pose clone.

At every LiDAR scan the filter clones its pose (R_c, p_c) into the ICP clone slot (stochastic
cloning: the clone keeps its cross-covariance with the state). The increment measured between
that scan and the next, ``Z = T_B0B1`` (rotation Z_R, translation Z_t in B0), is then

    h(x) = [ Log(Z_R^T R_c^T R) ,  R_c^T (p - p_c) ]       residual  r = [Log(h_R^T Z_R), Z_t - h_t]

over [dtheta, dp] (right perturbation, dp in B0), as the front-end's information matrix is.

Rank deficiency. In a straight pipe ICP cannot see the motion along the axis (nor the roll
about it): its information ``Lambda`` has (near) zero eigenvalues there. The update uses only
the observable directions: with rotations scaled to arc length at the mean range ``L`` (so
metres and radians compare, as :mod:`mapping.icp` does), ``S Lambda S = V diag(w) V^T``; the
eigenvectors with ``w >= ratio * w_max`` form ``U = S^-1 ... `` i.e. the measurement is
``y = V_k^T S^-1 r`` (k <= 6 components) with noise ``diag(1 / w_k)``. The unobserved
directions receive no update at all (the eigen-projection, not a large-variance inverse), so
the filter's covariance along the pipe axis is left exactly as the prediction made it
(test: tests/fusion/test_perception_models.py).

Noise. The point-to-plane information (range noise only) is far too confident for what a
scan-to-map increment really carries (motion distortion within a scan, voxel and normal
errors, a map restarted at each selection): on elbows-12in the increments' NIS averaged 41
(ICP everywhere) and 123 (ICP only where the cylinder is not regular, i.e. in the elbows, each
with a fresh map), and 26 such updates in the elbows set the encoder scale 2.6 % off (drift 3.6 %).
``inflate`` (default 25) scales the projected noise: NIS 5.9 there, drift 0.26 %.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from fusion._so3 import exp3, log3
from fusion.models.measurement import Measurement, ModelOutput, Rejection
from fusion.state import EP, ETH, NP, NR, clone_pose


@njit(cache=True)
def residual(x, X, z, params):
    """params = [xa, ea, k, U (k x 6 row-major)], z = [Z_R (9), Z_t (3), zeros(k)] -> Y (N, k)."""
    N = X.shape[0]
    xa = int(params[0])
    ea = int(params[1])
    k = int(params[2])
    U = params[3:3 + 6 * k].reshape(k, 6)
    ZR = z[0:9].reshape(3, 3)
    Y = np.empty((N, k))
    E = np.empty((3, 3))
    th = np.empty(3)
    r = np.empty(6)
    R = x[NR:NR + 9].reshape(3, 3)
    Rc = x[xa:xa + 9].reshape(3, 3)
    for i in range(N):
        Xi = X[i]
        exp3(Xi[ETH], Xi[ETH + 1], Xi[ETH + 2], E)
        Ri = R @ E
        exp3(Xi[ea], Xi[ea + 1], Xi[ea + 2], E)
        Rci = Rc @ E
        hR = Rci.T @ Ri
        log3(hR.T @ ZR, th)
        dp0 = x[NP] + Xi[EP] - x[xa + 9] - Xi[ea + 3]
        dp1 = x[NP + 1] + Xi[EP + 1] - x[xa + 10] - Xi[ea + 4]
        dp2 = x[NP + 2] + Xi[EP + 2] - x[xa + 11] - Xi[ea + 5]
        r[0], r[1], r[2] = th[0], th[1], th[2]
        for a in range(3):
            r[3 + a] = z[9 + a] - (Rci[0, a] * dp0 + Rci[1, a] * dp1 + Rci[2, a] * dp2)
        for j in range(k):
            s = 0.0
            for a in range(6):
                s += U[j, a] * r[a]
            Y[i, j] = s
    return Y


def observable_projection(information: np.ndarray, length_m: float = 1.0, ratio: float = 1e-3):
    """(U (k, 6), R (k, k)) projecting a [dtheta, dp] residual onto the observed directions.

    ``information`` (6, 6) over [dtheta, dp]; eigen-analysis with rotations scaled by
    ``length_m``; directions with eigenvalue below ``ratio`` x the largest are dropped.
    """
    Lam = 0.5 * (information + information.T)
    S = np.diag([1.0 / length_m] * 3 + [1.0] * 3)  # scaled coords: [dtheta * L, dp]
    w, V = np.linalg.eigh(S @ Lam @ S)
    wmax = float(w[-1]) if w.size else 0.0
    if not wmax > 0:
        return np.zeros((0, 6)), np.zeros((0, 0))
    keep = w >= ratio * wmax
    Vk = V[:, keep]
    # Lam = S^-1 (S Lam S) S^-1, so r^T Lam r = sum_j w_j (v_j . S^-1 r)^2: y = V_k^T S^-1 r
    U = Vk.T @ np.diag([length_m] * 3 + [1.0] * 3)
    return U, np.diag(1.0 / w[keep])


class IcpIncrementModel:
    name = "icp"

    def __init__(self, layout, clone_slot: int, *, ratio: float = 1e-3, length_m: float = 1.5, inflate: float = 25.0,
                 min_dims: int = 1):
        self.layout = layout
        cn = layout.nominal_clone(clone_slot)
        ce = layout.clone(clone_slot)
        self.xa, self.ea = cn.start, ce.start
        self.ratio, self.length_m, self.inflate, self.min_dims = ratio, length_m, inflate, min_dims
        self.clone_t_ns: int | None = None
        self.dims_used: dict[int, int] = {}

    def snapshot(self):
        return (self.clone_t_ns, dict(self.dims_used))

    def restore(self, s) -> None:
        self.clone_t_ns, self.dims_used = s[0], dict(s[1])

    def clone(self, t_ns: int, x: np.ndarray, P: np.ndarray) -> None:
        """Copy the current pose into this model's clone slot (cross-covariances included)."""
        clone_pose(x, P, self.xa, self.ea)
        self.clone_t_ns = int(t_ns)

    def measurement(self, m) -> ModelOutput:
        """The projected increment of a :class:`pipeodo.core.types.RelativePose` that matches the clone
        (dimension k = the observed directions), or a rejection: 'not_converged', 'no_clone',
        'nonfinite', 'no_information'."""
        if not m.converged:
            return Rejection("not_converged")
        if self.clone_t_ns is None or int(m.t0_ns) != self.clone_t_ns:
            return Rejection("no_clone")
        T = np.asarray(m.T_B0B1, dtype=np.float64)
        I = np.asarray(m.information, dtype=np.float64)
        if not (np.isfinite(T).all() and np.isfinite(I).all()):
            return Rejection("nonfinite")
        U, R = observable_projection(I, self.length_m, self.ratio)
        k = U.shape[0]
        if k < self.min_dims:
            return Rejection("no_information")
        self.dims_used[k] = self.dims_used.get(k, 0) + 1
        z = np.concatenate([T[:3, :3].ravel(), T[:3, 3], np.zeros(k)])
        params = np.concatenate([[float(self.xa), float(self.ea), float(k)], U.ravel()])
        return Measurement(residual, z, R * self.inflate, params)
