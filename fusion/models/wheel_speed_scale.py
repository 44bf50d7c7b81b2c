"""Wheel-odometry twist with the lever arm of its frame O and an estimated speed scale: the compiled
residual and the layout of its ``params``.

The twist reports the velocity of O's origin in O's axes (ROS ``child_frame_id``; ``T_BO`` from
``robot.wheel_odometry.T_BO``). With ``T_BO = (R_BO, t_BO)`` and the body rate ``w_B`` (the gyro near
the stamp minus its bias; per sigma point also minus that point's bias error, so the lever-arm term is
correlated with the bias as it should be)::

    v_O = R_BO^T (R_WB^T v_W + w_B x t_BO),        h(x) = v_O / s_w

``s_w`` is the wheel-odometry speed scale state (:attr:`fusion.state.Layout.nominal_wheel_scale`), with
the encoders' convention: true speed / reported speed, 1 when the odometry is right; a wheel radius
1 % too small reports 1 % too fast and gives ``s_w = 0.99``. Without a scale state (``params[0] < 0``)
``h = v_O``. The scale divides all three components (a wheel-radius error scales the whole reported
velocity; the lateral components of a wheeled robot's twist are ~0 anyway).

``params`` (16 values): ``[nominal index of s_w or -1, R_BO row-major (9), t_BO (3), w_B (3)]``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from fusion.models._kinematics import body_velocity
from fusion.state import EBG, ES, NS

N_PARAMS = 16


@njit(cache=True)
def residual(x, X, z, params):
    """Y[i] = z - v_O,i / s_i (see the module docstring for params)."""
    N = X.shape[0]
    j = int(params[0])
    Y = np.empty((N, 3))
    E = np.empty((3, 3))
    vb = np.empty(3)
    tx, ty, tz = params[10], params[11], params[12]
    for i in range(N):
        body_velocity(x, X[i], E, vb)
        wx = params[13] - X[i, EBG]
        wy = params[14] - X[i, EBG + 1]
        wz = params[15] - X[i, EBG + 2]
        ux = vb[0] + wy * tz - wz * ty
        uy = vb[1] + wz * tx - wx * tz
        uz = vb[2] + wx * ty - wy * tx
        s = 1.0
        if j >= 0:
            s = x[j] + X[i, j - NS + ES]
        for a in range(3):
            # (R_BO^T u)_a = sum_b R_BO[b, a] u_b
            Y[i, a] = z[a] - (params[1 + a] * ux + params[4 + a] * uy + params[7 + a] * uz) / s
    return Y


def twist_params(nominal_scale_index: int, T_BO: np.ndarray, w_B: np.ndarray) -> np.ndarray:
    """The residual's params for a scale state at ``nominal_scale_index`` (-1: none), the 4x4 ``T_BO``
    and the bias-corrected body rate ``w_B`` (rad/s, in B)."""
    T = np.asarray(T_BO, dtype=np.float64)
    p = np.empty(N_PARAMS)
    p[0] = float(nominal_scale_index)
    p[1:10] = T[:3, :3].ravel()
    p[10:13] = T[:3, 3]
    p[13:16] = np.asarray(w_B, dtype=np.float64).reshape(3)
    return p


def predicted_twist(x: np.ndarray, dim: int, params: np.ndarray) -> np.ndarray:
    """h(x) at the nominal state (no error): the twist the filter expects, (3,)."""
    return -residual(x, np.zeros((1, dim)), np.zeros(3), params)[0]
