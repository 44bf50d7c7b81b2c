"""Perception measurement models: zero residual at the true state, consistent noise (NIS over a
synthetic Monte Carlo run), the rank-deficient ICP update, factor selection and fog switching."""

import numpy as np
from scipy.stats import chi2

from fusion.factor_selection import FactorSelector
from fusion.models import cylinder_axis, icp_increment, visual_velocity
from fusion.models.cylinder_axis import CylinderAxisModel, perp_basis
from fusion.models.icp_increment import IcpIncrementModel, observable_projection
from fusion.models.measurement import Rejection
from fusion.models.visual_velocity import VisualVelocityModel
from fusion.sigma_points import merwe_weights
from fusion.state import Layout, new_nominal, plus
from fusion.update import unscented_update
from pipeodo.core.lie import so3_exp
from pipeodo.core.types import BodyVelocity, CylinderAxisObservation, RelativePose

LAYOUT = Layout(n_encoders=1, n_clones=2)  # clone 0: cylinder reference, clone 1: ICP scan


def _prior(rng, sig_th=2e-3, sig_p=0.02, sig_v=0.02):
    x = new_nominal(LAYOUT)
    R = so3_exp(rng.normal(0, 0.3, 3))
    x[0:9] = R.ravel()
    x[9:12] = rng.normal(0, 1, 3)
    x[12:15] = R @ np.array([0.2, 0.0, 0.0])
    n = LAYOUT.dim
    P = np.eye(n) * 1e-10
    P[0:3, 0:3] = np.eye(3) * sig_th**2
    P[3:6, 3:6] = np.eye(3) * sig_p**2
    P[6:9, 6:9] = np.eye(3) * sig_v**2
    P[9:15, 9:15] = np.eye(6) * 1e-8
    P[15, 15] = 1e-4
    return x, P


def _sample(x, P, rng):
    L = np.linalg.cholesky(P + 1e-15 * np.eye(P.shape[0]))
    return plus(x, L @ rng.standard_normal(P.shape[0]), LAYOUT)


def _clone(x, P, slot):
    cn, ce = LAYOUT.nominal_clone(slot), LAYOUT.clone(slot)
    x[cn.start:cn.start + 12] = x[0:12]
    P[ce, :] = P[0:6, :]
    P[:, ce] = P[:, 0:6]
    P[ce, ce] = P[0:6, 0:6]


def _grow(x, P, rng, dp_B, sig_th=2e-3, sig_p=0.01):
    """Move the current pose (not the clones) by dp_B and add motion noise (a propagation)."""
    R = x[0:9].reshape(3, 3)
    x[9:12] = x[9:12] + R @ dp_B
    x[0:9] = (R @ so3_exp(rng.normal(0, 0.01, 3))).ravel()
    P[0:3, 0:3] += np.eye(3) * sig_th**2
    P[3:6, 3:6] += np.eye(3) * sig_p**2


def _nis_mean(trial, n=300, seed=0):
    rng = np.random.default_rng(seed)
    vals = [trial(rng) for _ in range(n)]
    return float(np.mean(vals)), len(vals)


def _band(dim, n, p=0.999):
    return chi2.ppf((1 - p) / 2, n * dim) / n, chi2.ppf(1 - (1 - p) / 2, n * dim) / n


W = merwe_weights(LAYOUT.dim)


# ---------------------------------------------------------------- visual velocity
def _vv_meas(xt, rng, sig=0.003, t0=0, t1=0):
    v_B = xt[0:9].reshape(3, 3).T @ xt[12:15]
    C = np.eye(3) * sig**2
    return BodyVelocity(
        t_ns=(t0 + t1) // 2, v_B=v_B + rng.multivariate_normal(np.zeros(3), C), covariance=C, t0_ns=t0, t1_ns=t1
    )


def test_visual_velocity_residual_zero_at_true_state():
    rng = np.random.default_rng(1)
    x, _P = _prior(rng)
    v_B = x[0:9].reshape(3, 3).T @ x[12:15]
    Y = visual_velocity.residual(x, np.zeros((3, LAYOUT.dim)), v_B, np.zeros(1))
    assert np.abs(Y).max() < 1e-12


def test_visual_velocity_nis_consistent():
    model = VisualVelocityModel(sigma_floor_m_s=1e-9, sigma_scale=0.0)

    def trial(rng):
        x, P = _prior(rng)
        xt = _sample(x, P, rng)
        meas = model.measurement(_vv_meas(xt, rng))
        assert meas.dim == 3
        z, R, prm = meas.z, meas.R, meas.params
        return unscented_update(x, P, W, 1, 2, visual_velocity.residual, z, R, 1e9, prm).nis

    m, n = _nis_mean(trial)
    lo, hi = _band(3, n)
    assert lo < m < hi, m


def test_visual_velocity_rejects_nonfinite():
    m = BodyVelocity(t_ns=0, v_B=np.array([np.nan, 0, 0]), covariance=np.eye(3))
    assert VisualVelocityModel().measurement(m) == Rejection("nonfinite")


# ---------------------------------------------------------------- cylinder axis
def _pipe():
    """A straight pipe axis in W: point q_W, direction a_W."""
    return np.array([0.3, -0.2, 0.1]), np.array([np.cos(0.3), np.sin(0.3), 0.05]) / np.linalg.norm(
        [np.cos(0.3), np.sin(0.3), 0.05]
    )


def _cyl_obs(x, rng=None, sig_a=1e-3, sig_o=2e-3, t_ns=0):
    q_W, a_W = _pipe()
    R, p = x[0:9].reshape(3, 3), x[9:12]
    a_B = R.T @ a_W
    if a_B[0] < 0:
        a_B = -a_B
    d = R.T @ (p - q_W)
    o_B = d - (d @ a_B) * a_B
    E = perp_basis(a_B)
    C = np.diag([sig_a**2, sig_a**2, sig_o**2, sig_o**2])
    if rng is not None:
        e = rng.multivariate_normal(np.zeros(4), C)
        a_B = a_B + E @ e[:2]
        a_B /= np.linalg.norm(a_B)
        o_B = o_B + E @ e[2:]
        o_B = o_B - (o_B @ a_B) * a_B
        E = perp_basis(a_B)
    return CylinderAxisObservation(
        t_ns=t_ns, axis_B=a_B, offset_B=o_B, basis_B=E, covariance=C, radius_m=0.15, regularity=0.9, n_points=1000
    )


def _on_axis_state(rng):
    """A prior whose mean rides near the pipe axis, pointing along it."""
    q_W, a_W = _pipe()
    x, P = _prior(rng)
    u = np.cross(a_W, [0, 0, 1.0])
    u /= np.linalg.norm(u)
    R = np.column_stack([a_W, u, np.cross(a_W, u)]) @ so3_exp(rng.normal(0, 0.01, 3))
    x[0:9] = R.ravel()
    x[9:12] = q_W + 2.0 * a_W + 0.01 * u
    x[12:15] = R @ np.array([0.2, 0, 0])
    return x, P


def test_cylinder_axis_residual_zero_at_true_state():
    rng = np.random.default_rng(2)
    x, P = _on_axis_state(rng)
    model = CylinderAxisModel(LAYOUT, 0, sigma_floor_rad=1e-9, sigma_floor_m=1e-9)
    assert model.measurement(0.0, _cyl_obs(x), x, P) == Rejection("reference")
    _grow(x, P, rng, np.array([1.5, 0.01, -0.005]))
    out = model.measurement(1.0, _cyl_obs(x), x, P)
    assert out.dim == 4
    z, R, prm = out.z, out.R, out.params
    Y = cylinder_axis.residual(x, np.zeros((3, LAYOUT.dim)), z, prm)
    assert np.abs(Y).max() < 1e-10
    # the reference's tilt error grows into offset with the distance travelled (1.5 m)
    assert R[2, 2] > R[0, 0] * 1.5**2 * 0.9


def _move_both(x, P, xt, rng, step_W, sig_th=2e-3, sig_p=0.01):
    """Same world displacement for estimate and truth, then motion noise drawn for the truth."""
    x[9:12] += step_W
    xt[9:12] += step_W
    Q = np.zeros(LAYOUT.dim)
    Q[0:3], Q[3:6] = sig_th**2, sig_p**2
    P += np.diag(Q)
    return plus(xt, np.sqrt(Q) * rng.standard_normal(LAYOUT.dim), LAYOUT)


def test_cylinder_axis_nis_consistent():
    _q_W, a_W = _pipe()

    def trial(rng):
        x, P = _on_axis_state(rng)
        xt = _sample(x, P, rng)
        model = CylinderAxisModel(LAYOUT, 0, sigma_floor_rad=1e-9, sigma_floor_m=1e-9)
        model.measurement(0.0, _cyl_obs(xt, rng), x, P)  # reference: the estimate's pose is cloned
        xt[LAYOUT.nominal_clone(0)] = xt[0:12]  # the true clone is the true pose at that time
        xt = _move_both(x, P, xt, rng, 1.0 * a_W)
        out = model.measurement(1.0, _cyl_obs(xt, rng), x, P)
        z, R, prm = out.z, out.R, out.params
        return unscented_update(x, P, W, 1, 2, cylinder_axis.residual, z, R, 1e9, prm).nis

    m, n = _nis_mean(trial, n=200)
    lo, hi = _band(4, n)
    assert lo < m < hi, m


def test_cylinder_axis_new_window_after_elbow():
    rng = np.random.default_rng(3)
    x, P = _on_axis_state(rng)
    model = CylinderAxisModel(LAYOUT, 0)
    model.measurement(0.0, _cyl_obs(x), x, P)
    # past an elbow the fitted axis is 0.2 rad off the reference's: a new reference, no update
    xr = x.copy()
    xr[0:9] = (x[0:9].reshape(3, 3) @ so3_exp([0, 0, 0.2])).ravel()
    out = model.measurement(0.5, _cyl_obs(xr), x, P)
    assert out == Rejection("reference") and model.references == 2
    assert model.active(0.6) and not model.active(3.0)


# ---------------------------------------------------------------- ICP increment
def _rel(x, xc):
    Rc, R = xc[0:9].reshape(3, 3), x[0:9].reshape(3, 3)
    T = np.eye(4)
    T[:3, :3] = Rc.T @ R
    T[:3, 3] = Rc.T @ (x[9:12] - xc[9:12])
    return T


def _straight_info(axial=0.0):
    """ICP information of a straight pipe along x_B0: no axial translation, no roll."""
    return np.diag([0.0 + axial, 4e4, 4e4, axial, 1e5, 1e5])


def test_icp_residual_zero_at_true_state():
    rng = np.random.default_rng(4)
    x, P = _prior(rng)
    model = IcpIncrementModel(LAYOUT, 1)
    model.clone(100, x, P)
    xc = x.copy()
    _grow(x, P, rng, np.array([0.05, 0.001, 0.0]))
    m = RelativePose(t_ns=200, t0_ns=100, T_B0B1=_rel(x, xc), information=np.eye(6) * 1e4, covariance=np.eye(6) * 1e-4)
    out = model.measurement(m)
    z, prm, k = out.z, out.params, out.dim
    assert k == 6
    Y = icp_increment.residual(x, np.zeros((3, LAYOUT.dim)), z, prm)
    assert np.abs(Y).max() < 1e-10


def test_icp_projection_keeps_observed_directions_only():
    U, R = observable_projection(_straight_info(), length_m=1.5)
    assert U.shape == (4, 6)
    # the axial translation (dp_x) and the roll (dtheta_x) are not measured at all
    assert np.allclose(U[:, 0], 0.0) and np.allclose(U[:, 3], 0.0)
    r = np.random.default_rng(0).normal(size=6)
    assert np.isclose(r @ _straight_info() @ r, (U @ r) @ np.linalg.solve(R, U @ r))


def test_icp_rank_deficient_update_leaves_axial_covariance_untouched():
    rng = np.random.default_rng(5)
    x, P = _prior(rng)
    # the body along W x (R = I) so that the pipe axis is x_B0 = x_W
    x[0:9] = np.eye(3).ravel()
    model = IcpIncrementModel(
        LAYOUT, 1, inflate=1.0
    )  # the projection itself; the default noise inflation is a tuning (docstring)
    model.clone(100, x, P)
    xc = x.copy()
    _grow(x, P, rng, np.array([0.05, 0.0, 0.0]))
    x[0:9] = np.eye(3).ravel()
    ce = LAYOUT.clone(1)
    a = np.zeros(LAYOUT.dim)
    a[3], a[ce.start + 3] = 1.0, -1.0  # relative axial translation (p - p_c) . x
    lat = np.zeros(LAYOUT.dim)
    lat[4], lat[ce.start + 4] = 1.0, -1.0
    var_ax0, var_lat0, P_ax_v0 = a @ P @ a, lat @ P @ lat, P[3, 6:9].copy()
    m = RelativePose(t_ns=200, t0_ns=100, T_B0B1=_rel(x, xc), information=_straight_info(), covariance=np.eye(6))
    out = model.measurement(m)
    z, R, prm, k = out.z, out.R, out.params, out.dim
    assert k == 4
    res = unscented_update(x, P, W, 1, 2, icp_increment.residual, z, R, 1e9, prm)
    assert res.accepted
    assert np.isclose(a @ P @ a, var_ax0, rtol=1e-9)
    assert lat @ P @ lat < 0.1 * var_lat0
    assert np.allclose(P[3, 6:9], P_ax_v0, atol=1e-12)


def test_icp_nis_consistent():
    info = np.diag([1e3, 2e4, 2e4, 1e4, 5e4, 5e4])

    def trial(rng):
        x, P = _prior(rng)
        xt = _sample(x, P, rng)
        model = IcpIncrementModel(LAYOUT, 1, inflate=1.0)  # noise drawn from the stated information itself
        model.clone(100, x, P)
        xt[LAYOUT.nominal_clone(1)] = xt[0:12]
        xt = _move_both(x, P, xt, rng, x[0:9].reshape(3, 3) @ np.array([0.05, 0.0, 0.0]))
        T = _rel(xt, xt[LAYOUT.nominal_clone(1)])
        e = rng.multivariate_normal(np.zeros(6), np.linalg.inv(info))
        T[:3, :3] = T[:3, :3] @ so3_exp(e[:3])
        T[:3, 3] += e[3:]
        out = model.measurement(
            RelativePose(t_ns=200, t0_ns=100, T_B0B1=T, information=info, covariance=np.linalg.inv(info))
        )
        z, R, prm = out.z, out.R, out.params
        return unscented_update(x, P, W, 1, 2, icp_increment.residual, z, R, 1e9, prm).nis

    m, n = _nis_mean(trial, n=200)
    lo, hi = _band(6, n)
    assert lo < m < hi, m


def test_icp_needs_matching_clone():
    rng = np.random.default_rng(6)
    x, P = _prior(rng)
    model = IcpIncrementModel(LAYOUT, 1)
    m = RelativePose(t_ns=200, t0_ns=100, T_B0B1=np.eye(4), information=np.eye(6), covariance=np.eye(6))
    assert model.measurement(m) == Rejection("no_clone")
    model.clone(150, x, P)
    assert model.measurement(m) == Rejection("no_clone")
    first = RelativePose(
        t_ns=200, t0_ns=200, T_B0B1=np.eye(4), information=np.zeros((6, 6)), covariance=np.eye(6), converged=False
    )
    assert model.measurement(first) == Rejection("not_converged")


# ---------------------------------------------------------------- factor selection
def test_factor_selection_switches_on_regularity_with_hysteresis():
    fs = FactorSelector(regularity_on=0.7, regularity_off=0.6, min_points=100)
    seq = [(0.0, 0.9), (1.0, 0.65), (2.0, 0.55), (3.0, 0.65), (4.0, 0.75), (5.0, 0.8)]
    got = [fs.select_lidar(t, r, 500, True) for t, r in seq]
    assert got == ["cylinder", "cylinder", "icp", "icp", "cylinder", "cylinder"]
    ivs = [d for d in fs.intervals(6.0) if d["factor"] == "cylinder_axis"]
    assert ivs == [{"factor": "cylinder_axis", "start_s": 2.0, "end_s": 4.0, "cause": "regularity 0.55 < 0.60"}]
    icp = [d for d in fs.intervals(6.0) if d["factor"] == "icp"]
    assert [(d["start_s"], d["end_s"]) for d in icp] == [(0.0, 2.0), (4.0, 6.0)]
    assert icp[0]["cause"] == "cylinder regular: cylinder-axis model used"


def test_factor_selection_gates_points_and_origin():
    fs = FactorSelector(min_points=100)
    assert fs.select_lidar(0.0, 0.95, 50, True) == "icp"
    assert fs.intervals()[0]["cause"] == "50 points < 100"
    fs2 = FactorSelector()
    assert fs2.select_lidar(0.0, 0.95, 1000, False) == "icp"
    assert fs2.intervals()[0]["cause"] == "sensor not inside the fitted cylinder"
    fs3 = FactorSelector(icp_enabled=False)
    assert fs3.select_lidar(0.0, None) is None


def test_fog_switches_visual_off_and_on_with_hysteresis_and_intervals():
    from mapping.image_quality import ImageQualityMonitor, QualityMetrics

    mon = ImageQualityMonitor()
    fs = FactorSelector()
    clear, fogged = QualityMetrics(0.2, 50.0, 200), QualityMetrics(0.005, 0.2, 0)
    frames = [clear] * 5 + [fogged] * 2 + [clear] + [fogged] * 6 + [clear] * 4 + [fogged] + [clear] * 6
    on = []
    for i, q in enumerate(frames):
        ok = mon.update(i * 100_000_000, q)
        on.append(fs.camera_state(i * 0.1, ok, mon._cause))
    # two fogged frames are not enough (n_enter = 3); six are; four clear frames do not end it (n_exit = 5)
    assert all(on[:8]) and not any(on[10:19])
    assert on[-1]
    ivs = fs.intervals()
    assert len(ivs) == 1 and ivs[0]["factor"] == "visual_velocity"
    assert ivs[0]["cause"] == "fog: contrast 0.005 < 0.02"
    assert np.isclose(ivs[0]["start_s"], 1.0) and np.isclose(
        ivs[0]["end_s"], 2.3
    )  # the 5th clear frame after the one at 1.8 s
