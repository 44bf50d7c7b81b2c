"""SO(3) and SE(3): small pure functions, vectorised over leading batch dimensions.

Perturbation convention (stated once, used everywhere in pipeodo):

    R = R_hat @ Exp(dtheta)          (right perturbation, dtheta in the body frame)
    p = p_hat + dp                   (positions and velocities are plain vectors)

so ``so3_plus(R, d) = R @ Exp(d)`` and ``so3_minus(R1, R2) = Log(R2^T @ R1)``; then
``so3_plus(R2, so3_minus(R1, R2)) == R1``.

Shapes: a rotation vector is (..., 3), a rotation matrix (..., 3, 3), a quaternion
(..., 4) in (w, x, y, z) order (``quat_wxyz``), a twist (..., 6) = [rho, phi] for SE(3)
(translation part first, as in manif/Sophus), a transform (..., 4, 4).

Jacobians are named ``J_out_in``; ``so3_right_jacobian(phi)`` is Jr with
``Exp(phi + d) ~= Exp(phi) @ Exp(Jr(phi) @ d)``, and ``Jl(phi) = Jr(-phi)``.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-8


def _as_array(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


# --------------------------------------------------------------------------------------
# so(3) algebra
# --------------------------------------------------------------------------------------
def hat(phi) -> np.ndarray:
    """(..., 3) vector -> (..., 3, 3) skew-symmetric matrix with hat(a) @ b = a x b."""
    phi = _as_array(phi)
    out = np.zeros(phi.shape[:-1] + (3, 3))
    x, y, z = phi[..., 0], phi[..., 1], phi[..., 2]
    out[..., 0, 1] = -z
    out[..., 0, 2] = y
    out[..., 1, 0] = z
    out[..., 1, 2] = -x
    out[..., 2, 0] = -y
    out[..., 2, 1] = x
    return out


def vee(Phi) -> np.ndarray:
    """(..., 3, 3) skew-symmetric matrix -> (..., 3) vector (antisymmetric part)."""
    Phi = _as_array(Phi)
    return 0.5 * np.stack(
        [Phi[..., 2, 1] - Phi[..., 1, 2], Phi[..., 0, 2] - Phi[..., 2, 0], Phi[..., 1, 0] - Phi[..., 0, 1]],
        axis=-1,
    )


def _sinc_terms(theta: np.ndarray):
    """A = sin(t)/t, B = (1-cos t)/t^2, C = (t - sin t)/t^3, with Taylor series near 0."""
    small = theta < 1e-4
    t = np.where(small, 1.0, theta)
    t2 = theta * theta
    A = np.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, np.sin(t) / t)
    B = np.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - np.cos(t)) / (t * t))
    C = np.where(small, 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0, (t - np.sin(t)) / (t * t * t))
    return A, B, C


def so3_exp(phi) -> np.ndarray:
    """Exp: (..., 3) rotation vector -> (..., 3, 3) rotation matrix (Rodrigues)."""
    phi = _as_array(phi)
    theta = np.linalg.norm(phi, axis=-1)
    A, B, _ = _sinc_terms(theta)
    K = hat(phi)
    KK = K @ K
    return np.eye(3) + A[..., None, None] * K + B[..., None, None] * KK


def so3_log(R) -> np.ndarray:
    """Log: (..., 3, 3) rotation matrix -> (..., 3) rotation vector with norm in [0, pi].

    Robust near the identity (series) and near pi (from the symmetric part).
    """
    R = _as_array(R)
    tr = np.trace(R, axis1=-2, axis2=-1)
    cos_t = np.clip(0.5 * (tr - 1.0), -1.0, 1.0)
    w = vee(R)  # antisymmetric part of R: sin(theta) * axis
    # atan2 is well conditioned at both ends, where arccos(cos_t) loses half the digits
    # (an error of ~1e-8 rad near 0 and near pi)
    sin_t = np.linalg.norm(w, axis=-1)
    theta = np.arctan2(sin_t, cos_t)
    near_pi = theta > np.pi - 1e-3
    small = theta < 1e-4
    scale = np.where(small, 1.0 + theta * theta / 6.0, theta / np.where(small | near_pi, 1.0, sin_t))
    phi = scale[..., None] * w
    if np.any(near_pi):
        # symmetric part: (R + R^T)/2 = cos I + (1 - cos) a a^T, exact for the axis a
        Rp = R[near_pi]
        th = theta[near_pi]
        c = cos_t[near_pi]
        B = (0.5 * (Rp + np.swapaxes(Rp, -1, -2)) - c[..., None, None] * np.eye(3)) / (1.0 - c)[..., None, None]
        diag = np.diagonal(B, axis1=-2, axis2=-1)
        k = np.argmax(diag, axis=-1)
        col = np.take_along_axis(B, k[..., None, None].repeat(3, axis=-1), axis=-2)[..., 0, :]
        axis = col / np.linalg.norm(col, axis=-1, keepdims=True)
        # fix the sign with the (small) antisymmetric part
        sgn = np.sign(np.sum(axis * w[near_pi], axis=-1))
        sgn = np.where(sgn == 0, 1.0, sgn)
        phi[near_pi] = (sgn * th)[..., None] * axis
    return phi


def so3_right_jacobian(phi) -> np.ndarray:
    """Jr(phi), (..., 3) -> (..., 3, 3): Exp(phi + d) ~= Exp(phi) Exp(Jr d)."""
    phi = _as_array(phi)
    theta = np.linalg.norm(phi, axis=-1)
    _, B, C = _sinc_terms(theta)
    K = hat(phi)
    return np.eye(3) - B[..., None, None] * K + C[..., None, None] * (K @ K)


def so3_left_jacobian(phi) -> np.ndarray:
    """Jl(phi) = Jr(-phi): Exp(phi + d) ~= Exp(Jl d) Exp(phi)."""
    return so3_right_jacobian(-_as_array(phi))


def so3_right_jacobian_inv(phi) -> np.ndarray:
    """Jr(phi)^-1 in closed form."""
    phi = _as_array(phi)
    theta = np.linalg.norm(phi, axis=-1)
    small = theta < 1e-4
    t = np.where(small, 1.0, theta)
    # coefficient of K^2: 1/t^2 - (1+cos t)/(2 t sin t); series 1/12 + t^2/720
    coef = np.where(
        small,
        1.0 / 12.0 + theta * theta / 720.0,
        1.0 / (t * t) - (1.0 + np.cos(t)) / (2.0 * t * np.sin(np.where(small, 1.0, t))),
    )
    K = hat(phi)
    return np.eye(3) + 0.5 * K + coef[..., None, None] * (K @ K)


def so3_left_jacobian_inv(phi) -> np.ndarray:
    return so3_right_jacobian_inv(-_as_array(phi))


def so3_plus(R, dtheta) -> np.ndarray:
    """R (+) dtheta = R @ Exp(dtheta) (right perturbation)."""
    return _as_array(R) @ so3_exp(dtheta)


def so3_minus(R1, R2) -> np.ndarray:
    """R1 (-) R2 = Log(R2^T @ R1), so that so3_plus(R2, so3_minus(R1, R2)) = R1."""
    return so3_log(np.swapaxes(_as_array(R2), -1, -2) @ _as_array(R1))


def so3_between(R1, R2) -> np.ndarray:
    """Relative rotation R1^T @ R2 (R2 expressed in R1's frame)."""
    return np.swapaxes(_as_array(R1), -1, -2) @ _as_array(R2)


def so3_normalize(R) -> np.ndarray:
    """Project a near-rotation onto SO(3) (SVD), e.g. after long integration."""
    U, _, Vt = np.linalg.svd(_as_array(R))
    D = np.ones(U.shape[:-1])
    D[..., -1] = np.sign(np.linalg.det(U @ Vt))
    return (U * D[..., None, :]) @ Vt


# --------------------------------------------------------------------------------------
# quaternions (Hamilton, wxyz)
# --------------------------------------------------------------------------------------
def quat_wxyz_to_R(quat_wxyz) -> np.ndarray:
    """(..., 4) unit quaternion (w, x, y, z) -> (..., 3, 3) rotation matrix."""
    q = _as_array(quat_wxyz)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def R_to_quat_wxyz(R) -> np.ndarray:
    """(..., 3, 3) rotation matrix -> (..., 4) unit quaternion (w, x, y, z) with w >= 0."""
    R = _as_array(R)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    # Shepperd: choose the largest of 4 candidates for numerical stability
    cand = np.stack([tr, m00, m11, m22], axis=-1)
    k = np.argmax(cand, axis=-1)
    q = np.empty(R.shape[:-2] + (4,))
    r21, r12 = R[..., 2, 1], R[..., 1, 2]
    r02, r20 = R[..., 0, 2], R[..., 2, 0]
    r10, r01 = R[..., 1, 0], R[..., 0, 1]
    s0 = np.sqrt(np.maximum(1.0 + tr, 1e-300)) * 2
    s1 = np.sqrt(np.maximum(1.0 + m00 - m11 - m22, 1e-300)) * 2
    s2 = np.sqrt(np.maximum(1.0 + m11 - m00 - m22, 1e-300)) * 2
    s3 = np.sqrt(np.maximum(1.0 + m22 - m00 - m11, 1e-300)) * 2
    q0 = np.stack([0.25 * s0, (r21 - r12) / s0, (r02 - r20) / s0, (r10 - r01) / s0], axis=-1)
    q1 = np.stack([(r21 - r12) / s1, 0.25 * s1, (r01 + r10) / s1, (r02 + r20) / s1], axis=-1)
    q2 = np.stack([(r02 - r20) / s2, (r01 + r10) / s2, 0.25 * s2, (r12 + r21) / s2], axis=-1)
    q3 = np.stack([(r10 - r01) / s3, (r02 + r20) / s3, (r12 + r21) / s3, 0.25 * s3], axis=-1)
    q = np.where((k == 0)[..., None], q0, np.where((k == 1)[..., None], q1, np.where((k == 2)[..., None], q2, q3)))
    q = q * np.where(q[..., :1] < 0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quat_wxyz_multiply(q1, q2) -> np.ndarray:
    """Hamilton product q1 * q2 (R(q1 q2) = R(q1) R(q2))."""
    a = _as_array(q1)
    b = _as_array(q2)
    w1, x1, y1, z1 = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    w2, x2, y2, z2 = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def quat_wxyz_to_xyzw(q) -> np.ndarray:
    q = _as_array(q)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def quat_xyzw_to_wxyz(q) -> np.ndarray:
    q = _as_array(q)
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


# --------------------------------------------------------------------------------------
# SE(3): twist xi = [rho, phi] (translation first)
# --------------------------------------------------------------------------------------
def se3_from_Rp(R, p) -> np.ndarray:
    """Build (..., 4, 4) homogeneous transforms from (..., 3, 3) R and (..., 3) p."""
    R = _as_array(R)
    p = _as_array(p)
    T = np.zeros(np.broadcast_shapes(R.shape[:-2], p.shape[:-1]) + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = p
    T[..., 3, 3] = 1.0
    return T


def se3_inverse(T) -> np.ndarray:
    T = _as_array(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return se3_from_Rp(Rt, -(Rt @ T[..., :3, 3:4])[..., 0])


def se3_hat(xi) -> np.ndarray:
    xi = _as_array(xi)
    out = np.zeros(xi.shape[:-1] + (4, 4))
    out[..., :3, :3] = hat(xi[..., 3:])
    out[..., :3, 3] = xi[..., :3]
    return out


def se3_vee(Xi) -> np.ndarray:
    Xi = _as_array(Xi)
    return np.concatenate([Xi[..., :3, 3], vee(Xi[..., :3, :3])], axis=-1)


def se3_exp(xi) -> np.ndarray:
    """Exp: (..., 6) twist [rho, phi] -> (..., 4, 4); t = Jl(phi) @ rho."""
    xi = _as_array(xi)
    rho, phi = xi[..., :3], xi[..., 3:]
    R = so3_exp(phi)
    V = so3_left_jacobian(phi)
    return se3_from_Rp(R, (V @ rho[..., None])[..., 0])


def se3_log(T) -> np.ndarray:
    """Log: (..., 4, 4) -> (..., 6) twist [rho, phi]."""
    T = _as_array(T)
    phi = so3_log(T[..., :3, :3])
    rho = (so3_left_jacobian_inv(phi) @ T[..., :3, 3:4])[..., 0]
    return np.concatenate([rho, phi], axis=-1)


def se3_plus(T, xi) -> np.ndarray:
    """T (+) xi = T @ Exp(xi) (right perturbation)."""
    return _as_array(T) @ se3_exp(xi)


def se3_minus(T1, T2) -> np.ndarray:
    """T1 (-) T2 = Log(T2^-1 @ T1)."""
    return se3_log(se3_inverse(T2) @ _as_array(T1))


def se3_between(T1, T2) -> np.ndarray:
    """Relative transform T1^-1 @ T2."""
    return se3_inverse(T1) @ _as_array(T2)


def se3_adjoint(T) -> np.ndarray:
    """(..., 6, 6) adjoint for twists [rho, phi]: Ad(T) = [[R, hat(t) R], [0, R]]."""
    T = _as_array(T)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Ad = np.zeros(T.shape[:-2] + (6, 6))
    Ad[..., :3, :3] = R
    Ad[..., :3, 3:] = hat(t) @ R
    Ad[..., 3:, 3:] = R
    return Ad


def se3_to_pose_arrays(T) -> tuple[np.ndarray, np.ndarray]:
    """(..., 4, 4) -> ((..., 4) quat_wxyz, (..., 3) p)."""
    T = _as_array(T)
    return R_to_quat_wxyz(T[..., :3, :3]), T[..., :3, 3].copy()


def is_rotation(R, tol: float = 1e-6) -> np.ndarray:
    R = _as_array(R)
    RtR = np.swapaxes(R, -1, -2) @ R
    ortho = np.max(np.abs(RtR - np.eye(3)), axis=(-1, -2)) < tol
    return ortho & (np.abs(np.linalg.det(R) - 1.0) < tol)
