"""KISS-ICP wrapper: increments and the axial degeneracy of a straight pipe in the covariance."""

import numpy as np
import pytest
from mapping_synth import cylinder_cloud, torus_cloud

from mapping.icp import IcpOdometry, analyse_information
from pipeodo.core.errors import PipeodoError
from pipeodo.core.lie import se3_from_Rp, se3_inverse, so3_exp

R_PIPE = 0.1524


def _world_surface(rng, kind, n=20000):
    if kind == "straight":
        return cylinder_cloud(rng, n, np.zeros(3), [0, 0, 1.0], R_PIPE, (-0.5, 7.0), 0.0)
    # straight lead-in to 0.8 m, then a 90 deg bend of radius 0.9 m (3D), then a straight after it
    n1, n2 = n // 4, n // 2
    a = cylinder_cloud(rng, n1, np.zeros(3), [0, 0, 1.0], R_PIPE, (-0.5, 0.8), 0.0)
    b = torus_cloud(rng, n2, 0.9, R_PIPE, np.pi / 2, 0.0) + [0, 0, 0.8]
    c = cylinder_cloud(rng, n - n1 - n2, np.array([0.9, 0, 1.7]), [1.0, 0, 0], R_PIPE, (0.0, 3.0), 0.0)
    return np.vstack([a, b, c])


def _scan(rng, kind, T_WL, noise=0.004):
    """Fresh surface samples (a continuous wall, not a re-used point set) seen from T_WL."""
    P = _world_surface(rng, kind)
    T_LW = se3_inverse(T_WL)
    p = P @ T_LW[:3, :3].T + T_LW[:3, 3]
    r = np.linalg.norm(p, axis=1)
    ang = np.degrees(np.arccos(np.clip(p[:, 2] / np.maximum(r, 1e-9), -1, 1)))
    keep = (p[:, 2] > 0) & (ang < 35) & (r > 0.4) & (r < 6.0)
    return p[keep] + rng.normal(0, noise, (keep.sum(), 3))


def _run(kind, axial_guess_error=0.02):
    rng = np.random.default_rng(7)
    T1 = se3_from_Rp(so3_exp([0.0, 0.0, 0.01]), [0.004, -0.003, 0.03])
    icp = IcpOdometry()
    first = icp.register(_scan(rng, kind, np.eye(4)))
    assert not first.converged
    T_pred = T1.copy()
    T_pred[2, 3] += axial_guess_error
    T_pred[0, 3] += 0.01  # lateral error that ICP must remove
    inc = icp.register(_scan(rng, kind, T1), T_pred)
    return inc, T1


def test_straight_pipe_leaves_axis_unobserved():
    inc, T1 = _run("straight")
    assert inc.converged and inc.n_correspondences > 500
    # lateral and attitude recovered, the axial component stays where the prediction put it
    assert abs(inc.T_prev_curr[0, 3] - T1[0, 3]) < 3e-3
    assert abs(inc.T_prev_curr[1, 3] - T1[1, 3]) < 3e-3
    # near-null information along the axis (dp_z) and about it (dtheta_z)
    Lam = inc.information
    assert Lam[5, 5] < 5e-3 * Lam[3, 3] and Lam[2, 2] < 5e-3 * Lam[0, 0]
    assert inc.degenerate.shape[0] == 2
    span = inc.degenerate.T @ inc.degenerate  # projector onto the degenerate subspace
    assert span[5, 5] > 0.99 and span[2, 2] > 0.99
    assert np.sqrt(inc.cov[5, 5]) > 0.09 and np.sqrt(inc.cov[3, 3]) < 1e-3  # prior-sized vs sub-mm
    # solution remapping: along the axis the increment is the prediction (2 cm too long)
    assert abs(inc.T_prev_curr[2, 3] - (T1[2, 3] + 0.02)) < 1e-3


def test_bend_constrains_the_axial_translation():
    inc_s, _ = _run("straight")
    inc, T1 = _run("bend")
    assert inc.converged
    # pure translation along the axis at the sensor is observed in the bend ...
    assert inc.information[5, 5] > 0.3 * inc.information[3, 3]
    assert inc.information[5, 5] > 50 * inc_s.information[5, 5]
    # ... and is not a degenerate direction (a torus only slides round the bend: rotation + translation)
    span = inc.degenerate.T @ inc.degenerate if len(inc.degenerate) else np.zeros((6, 6))
    assert span[5, 5] < 0.5
    assert inc.degeneracy_ratio > 10 * inc_s.degeneracy_ratio


def test_analyse_information_scaling():
    Lam = np.diag([4.0, 4.0, 0.0, 1.0, 1.0, 0.0])
    w, V, deg = analyse_information(Lam, length_m=2.0)
    assert np.allclose(w, [0, 0, 1, 1, 1, 1])
    assert deg.shape == (2, 6)


def test_empty_scans_keep_the_prediction():
    icp = IcpOdometry()
    assert not icp.register(np.zeros((0, 3))).converged
    rng = np.random.default_rng(1)
    icp.register(_scan(rng, "straight", np.eye(4)))
    T_pred = se3_from_Rp(np.eye(3), [0.0, 0.0, 0.03])
    inc = icp.register(np.zeros((5, 3)), T_pred)
    assert not inc.converged and np.allclose(inc.T_prev_curr, T_pred)
    assert np.allclose(icp.pose, T_pred)
    assert np.allclose(inc.cov, np.diag([0.1**2] * 6))  # the prior alone


def test_bad_scan_shape():
    with pytest.raises(PipeodoError, match=r"ICP: expected an \(N, 3\) LiDAR scan"):
        IcpOdometry().register(np.zeros((10, 2)))
