"""Compiled helpers shared by the velocity-type models (body velocity of a sigma point)."""

from __future__ import annotations

from numba import njit

from fusion._so3 import exp3
from fusion.state import ETH, EV, NR, NV


@njit(cache=True)
def body_velocity(x, Xi, E, out):
    """out = R_i^T v_i with R_i = R Exp(dtheta_i), v_i = v + dv_i (E: (3, 3) scratch)."""
    vx = x[NV] + Xi[EV]
    vy = x[NV + 1] + Xi[EV + 1]
    vz = x[NV + 2] + Xi[EV + 2]
    # u = R^T v (R row-major at NR)
    ux = x[NR] * vx + x[NR + 3] * vy + x[NR + 6] * vz
    uy = x[NR + 1] * vx + x[NR + 4] * vy + x[NR + 7] * vz
    uz = x[NR + 2] * vx + x[NR + 5] * vy + x[NR + 8] * vz
    exp3(Xi[ETH], Xi[ETH + 1], Xi[ETH + 2], E)
    # Exp(dtheta)^T u
    out[0] = E[0, 0] * ux + E[1, 0] * uy + E[2, 0] * uz
    out[1] = E[0, 1] * ux + E[1, 1] * uy + E[2, 1] * uz
    out[2] = E[0, 2] * ux + E[1, 2] * uy + E[2, 2] * uz
