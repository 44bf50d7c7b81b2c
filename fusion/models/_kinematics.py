"""Compiled helpers shared by the velocity-type models (body velocity of a sigma point)."""

from __future__ import annotations

from numba import njit

from fusion._so3 import exp3


@njit(cache=True)
def body_velocity(x, Xi, E, out):
    """out = R_i^T v_i with R_i = R Exp(dtheta_i), v_i = v + dv_i (E: (3, 3) scratch)."""
    vx = x[12] + Xi[6]
    vy = x[13] + Xi[7]
    vz = x[14] + Xi[8]
    # u = R^T v
    ux = x[0] * vx + x[3] * vy + x[6] * vz
    uy = x[1] * vx + x[4] * vy + x[7] * vz
    uz = x[2] * vx + x[5] * vy + x[8] * vz
    exp3(Xi[0], Xi[1], Xi[2], E)
    # Exp(dtheta)^T u
    out[0] = E[0, 0] * ux + E[1, 0] * uy + E[2, 0] * uz
    out[1] = E[0, 1] * ux + E[1, 1] * uy + E[2, 1] * uz
    out[2] = E[0, 2] * ux + E[1, 2] * uy + E[2, 2] * uz
