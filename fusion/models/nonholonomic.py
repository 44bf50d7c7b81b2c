"""Non-holonomic constraint: a crawler in a pipe neither slides sideways nor jumps.

``h(x) = (R_WB^T v_W)[y, z] = 0`` with noise ``robot.filter.nonholonomic_sigma_m_s`` (which
also absorbs the lever arm between the IMU and the wheel contact in bends). Applied at the
encoder rate.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from fusion.models._kinematics import body_velocity


@njit(cache=True)
def residual(x, X, z, params):
    N = X.shape[0]
    Y = np.empty((N, 2))
    E = np.empty((3, 3))
    vb = np.empty(3)
    for i in range(N):
        body_velocity(x, X[i], E, vb)
        Y[i, 0] = z[0] - vb[1]
        Y[i, 1] = z[1] - vb[2]
    return Y


class NonholonomicModel:
    name = "nonholonomic"
    dim = 2

    def __init__(self, sigma_m_s: float):
        self.z = np.zeros(2)
        self.R = np.eye(2) * sigma_m_s ** 2
        self.params = np.zeros(1)

    def measurement(self):
        return self.z, self.R, self.params
