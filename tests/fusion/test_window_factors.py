"""One battery run on every window factor type (as manif's common_tester runs one battery on every
Lie group): residual zero at the true state, analytic Jacobians equal to central differences on
the manifold, whitening consistent with the noise (Monte Carlo chi-square of the whitened residual
of measurements drawn from the factor's own noise model), a batch equal to its factors, and bad
input (non-finite, wrong shape) raising FactorError. Each factor type is one ``Case`` below; a
test checks that every concrete factor class has one."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import pytest
from scipy import stats
from test_window_synthetic import Truth, imu_samples, sample_psd

import fusion.window.factors as F
from fusion.window.factors import (
    KF_DIM,
    BiasWalkFactor,
    BodyVelocityAtFactor,
    BodyVelocityFactor,
    CylinderAxisFactor,
    CylinderAxisVariableFactor,
    EncoderFactor,
    Factor,
    FactorError,
    ImuFactor,
    NonholonomicFactor,
    PriorFactor,
    RelativePoseFactor,
    WindowState,
    make_batches,
    perpendicular_basis,
    stack,
)
from fusion.window.preintegration import preintegrate
from pipeodo.core.lie import so3_exp

T_KF = np.array([1.0, 1.5, 2.0])
NAN3 = [np.nan, 0.0, 0.0]


def truth_state(kind="curve", scale=1.03):
    tr = Truth(kind=kind, phase=0.3, G=0.2, Gw=2.5)
    R, p, v, _, _ = tr.at(T_KF)
    bg = np.array([[1e-3, -2e-3, 5e-4]] * 3)
    ba = np.array([[0.02, 0.01, -0.03]] * 3)
    return tr, WindowState(R, p, v, bg, ba, np.array([scale]))


def random_state(st: WindowState, rng, size=0.05):
    return st.plus(rng.normal(size=st.dim) * size)


def imu_pre(tr, st, t1, dbg=(1e-4, 0, -1e-4), dba=(0.002, -0.001, 0.0)):
    """Preintegration of the noise-free IMU from T_KF[0] to t1, linearised at biases off by (dbg, dba)."""
    t, g, a = imu_samples(tr, 0.5, 2.5, 1000.0, lambda t: np.tile(st.b_g[0], (np.size(t), 1)),
                          lambda t: np.tile(st.b_a[0], (np.size(t), 1)))
    return preintegrate(t, g, a, T_KF[0], t1, st.b_g[0] + dbg, st.b_a[0] + dba, 2.4e-4, 1.8e-3)


def perturbed_pre(pre, rng, n=9):
    """pre with its deltas [dtheta (right), dv, dp][:n] drawn from its covariance."""
    xi = np.r_[sample_psd(rng, pre.cov[:n, :n]), np.zeros(9 - n)]
    return replace(pre, dR=pre.dR @ so3_exp(xi[0:3]), dv=pre.dv + xi[3:6], dp=pre.dp + xi[6:9])


@dataclass
class Case:
    """A factor type: its constructor and noise-free arguments at the truth ``state``; ``sample(rng)``
    draws (factor, state) from the factor's noise model; ``bad`` holds argument overrides that must
    raise FactorError."""

    name: str
    ctor: Callable[..., Factor]
    kwargs: dict
    state: WindowState
    sample: Callable
    bad: dict = field(default_factory=dict)
    zero_tol: float = 1e-9

    def make(self, **overrides) -> Factor:
        return self.ctor(**{**self.kwargs, **overrides})


def _imu_case():
    tr, st = truth_state()
    pre = imu_pre(tr, st, T_KF[1])
    return Case("imu", ImuFactor, {"i": 0, "j": 1, "pre": pre}, st,
                lambda rng: (ImuFactor(0, 1, perturbed_pre(pre, rng)), st),
                {"nan delta": {"pre": replace(pre, dv=np.array(NAN3))}, "dR shape": {"pre": replace(pre, dR=np.eye(2))},
                 "cov shape": {"pre": replace(pre, cov=np.eye(6))}}, zero_tol=1e-6)


def _bias_walk_case():
    _, st = truth_state()
    dt, sg, sa = 0.5, 2e-5, 3e-4

    def sample(rng):
        s = st.copy()
        s.b_g[1] = s.b_g[0] + rng.normal(size=3) * sg * np.sqrt(dt)
        s.b_a[1] = s.b_a[0] + rng.normal(size=3) * sa * np.sqrt(dt)
        return BiasWalkFactor(0, 1, dt, sg, sa), s

    st.b_g[1], st.b_a[1] = st.b_g[0], st.b_a[0]
    return Case("bias_walk", BiasWalkFactor, {"i": 0, "j": 1, "dt": dt, "sigma_bg": sg, "sigma_ba": sa}, st, sample,
                {"nan dt": {"dt": np.nan}, "nan sigma": {"sigma_bg": np.nan}, "zero sigma": {"sigma_ba": 0.0}})


def _prior_case():
    _, st = truth_state()
    x0 = st.keyframe_vector(0)
    C = np.diag(np.r_[[1e-4] * 3, [4e-4] * 3, [1e-4] * 3, [1e-6] * 3, [1e-4] * 3, [4e-4]])

    def sample(rng):
        n = sample_psd(rng, C)
        x = np.r_[(st.R[0] @ so3_exp(n[0:3])).ravel(), x0[9:] + n[3:]]
        return PriorFactor(0, x, C, 1), st

    bad_x = x0.copy()
    bad_x[10] = np.nan
    return Case("prior", PriorFactor, {"k": 0, "x_prior": x0, "cov": C, "n_encoders": 1}, st, sample,
                {"nan mean": {"x_prior": bad_x}, "short mean": {"x_prior": x0[:20]}, "cov shape": {"cov": np.eye(15)},
                 "nan cov": {"cov": np.full((16, 16), np.nan)}})


def _chord(st, i, j):
    """The encoder factor's model: the travel along the bisector of the body x axes, over the scale."""
    u = st.R[i][:, 0] + st.R[j][:, 0]
    return float(u @ (st.p[j] - st.p[i]) / np.linalg.norm(u) / st.s[0])


def _encoder_case():
    _, st = truth_state()
    d, sigma = _chord(st, 0, 2), 7e-4
    kw = {"i": 0, "j": 2, "d_nominal_m": d, "sigma_m": sigma, "encoder": 0, "n_encoders": 1}
    return Case("encoder", EncoderFactor, kw, st,
                lambda rng: (EncoderFactor(0, 2, d + rng.normal() * sigma / st.s[0], sigma, 0, 1), st),
                {"nan distance": {"d_nominal_m": np.nan}, "distance shape": {"d_nominal_m": [0.1, 0.2]},
                 "nan sigma": {"sigma_m": np.nan}, "encoder index": {"encoder": 1}})


def _body_velocity_case():
    _, st = truth_state()
    v_B, C = st.R[1].T @ st.v[1], np.array([[1e-4, 2e-5, 0], [2e-5, 4e-4, 0], [0, 0, 2e-4]])
    return Case("body_velocity", BodyVelocityFactor, {"k": 1, "v_B": v_B, "cov": C}, st,
                lambda rng: (BodyVelocityFactor(1, v_B + sample_psd(rng, C), C), st),
                {"nan velocity": {"v_B": NAN3}, "velocity shape": {"v_B": [1.0, 2.0]}, "cov shape": {"cov": np.eye(2)},
                 "nan cov": {"cov": np.full((3, 3), np.nan)}})


def _nonholonomic_case():
    _, st = truth_state()
    sigma = 0.02

    def sample(rng):
        s = st.copy()
        s.v[2] = s.v[2] + s.R[2] @ np.r_[0.0, rng.normal(size=2) * sigma]
        return NonholonomicFactor(2, sigma), s

    return Case("nonholonomic", NonholonomicFactor, {"k": 2, "sigma_m_s": sigma}, st, sample,
                {"nan sigma": {"sigma_m_s": np.nan}, "zero sigma": {"sigma_m_s": 0.0}})


def _body_velocity_at_case():
    tr, st = truth_state()
    tm = T_KF[0] + 0.237
    pre = imu_pre(tr, st, tm, dbg=(2e-4, -1e-4, 0.0), dba=(0.003, 0.0, -0.002))
    R, _, v, _, _ = tr.at(np.array([tm]))
    v_B, C = R[0].T @ v[0], np.eye(3) * 1e-6

    def made(pre_, v_):
        f = BodyVelocityAtFactor(0, pre_, v_, C)
        f.set_noise(st)
        return f

    return Case("body_velocity_at", made, {"pre_": pre, "v_": v_B}, st,
                lambda rng: (made(perturbed_pre(pre, rng, 6), v_B + sample_psd(rng, C)), st),
                {"nan velocity": {"v_": NAN3}, "velocity shape": {"v_": np.zeros(4)},
                 "nan delta": {"pre_": replace(pre, dR=np.full((3, 3), np.nan))}}, zero_tol=1e-6)


def _relative_pose_case():
    _, st = truth_state()
    Rz, pz = st.R[0].T @ st.R[2], st.R[0].T @ (st.p[2] - st.p[0])
    U = so3_exp(np.array([0.2, -0.1, 0.3]))
    C = np.zeros((6, 6))  # rank 4: no roll about, no translation along a rotated body x
    C[0:3, 0:3] = U @ np.diag([0.0, 4e-6, 4e-6]) @ U.T
    C[3:6, 3:6] = U @ np.diag([0.0, 1e-5, 1e-5]) @ U.T

    def sample(rng):
        xi = sample_psd(rng, C)
        return RelativePoseFactor(0, 2, Rz @ so3_exp(xi[0:3]), pz + xi[3:6], C), st

    return Case("relative_pose", RelativePoseFactor, {"i": 0, "j": 2, "R_ij": Rz, "p_ij": pz, "cov": C}, st, sample,
                {"nan rotation": {"R_ij": np.full((3, 3), np.nan)}, "rotation shape": {"R_ij": np.eye(2)},
                 "nan translation": {"p_ij": NAN3}, "cov shape": {"cov": np.eye(3)}})


def _cylinder_sample(ctor, aB, oB, C):
    Bm = perpendicular_basis(aB)

    def sample(rng):
        n = sample_psd(rng, C)
        return ctor(axis_B=aB + Bm @ n[0:2], offset_B=oB + Bm @ n[2:4])

    return sample


def _cylinder_case():
    tr, st = truth_state("straight")
    aB, oB = st.R[1].T @ tr.axis_W, st.R[1].T @ tr.o_W
    C = np.diag([1e-6, 2e-6, 4e-6, 3e-6])
    kw = {"k": 1, "axis_B": aB, "offset_B": oB, "cov": C, "axis_W": tr.axis_W, "point_W": tr.c_W}
    sample = _cylinder_sample(lambda **o: CylinderAxisFactor(**{**kw, **o}), aB, oB, C)
    return Case("cylinder_axis", CylinderAxisFactor, kw, st, lambda rng: (sample(rng), st),
                {"nan axis": {"axis_B": NAN3}, "zero axis": {"axis_W": np.zeros(3)},
                 "offset shape": {"offset_B": [0.0]},
                 "nan point": {"point_W": NAN3}, "cov shape": {"cov": np.eye(3)}})


def _cylinder_variable_case():
    tr, st = truth_state("straight")
    aW = tr.axis_W
    st = WindowState(st.R, st.p, st.v, st.b_g, st.b_a, st.s, aW[None, :].copy(), tr.c_W[None, :] + 0.7 * aW)
    aB, oB = st.R[2].T @ aW, st.R[2].T @ tr.o_W
    C = np.diag([1e-6, 2e-6, 4e-6, 3e-6])
    kw = {"k": 2, "axis_B": aB, "offset_B": oB, "cov": C, "axis_id": 0}
    sample = _cylinder_sample(lambda **o: CylinderAxisVariableFactor(**{**kw, **o}), aB, oB, C)
    return Case("cylinder_axis_variable", CylinderAxisVariableFactor, kw, st, lambda rng: (sample(rng), st),
                {"nan axis": {"axis_B": NAN3}, "axis shape": {"axis_B": np.ones(2)}, "nan offset": {"offset_B": NAN3},
                 "nan cov": {"cov": np.full((4, 4), np.nan)}})


CASES = [_imu_case(), _bias_walk_case(), _prior_case(), _encoder_case(), _body_velocity_case(), _nonholonomic_case(),
         _body_velocity_at_case(), _relative_pose_case(), _cylinder_case(), _cylinder_variable_case()]
BY_NAME = pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])


def _concrete_factor_classes():
    out, todo = set(), list(Factor.__subclasses__())
    while todo:
        c = todo.pop()
        todo += c.__subclasses__()
        if not c.__name__.startswith("_") and c.__module__ == F.__name__:
            out.add(c)
    return out


def test_every_factor_type_has_a_case():
    assert {type(c.make()) for c in CASES} == _concrete_factor_classes()
    assert {type(c.make()).name for c in CASES} == {c.name for c in CASES}


def jacobian_errors(f: Factor, st: WindowState, eps=1e-6, tol=1e-5):
    """Compare every analytic Jacobian block of the batch of one f with central differences; and
    check that the keyframes without a block do not move the residual."""
    r0, blocks = f.evaluate(st)
    assert r0.shape == (1, f.W.shape[1])
    for keys, J in blocks:
        assert keys.shape == (1,) and J.shape[:2] == (1, r0.shape[1])
        off = int(st.offsets(keys)[0])
        for c in range(J.shape[2]):
            d = np.zeros(st.dim)
            d[off + c] = eps
            rp = f.evaluate(st.plus(d))[0][0]
            d[off + c] = -eps
            rm = f.evaluate(st.plus(d))[0][0]
            np.testing.assert_allclose(J[0, :, c], (rp - rm) / (2 * eps), atol=tol, rtol=tol,
                                       err_msg=f"{f.name} key {keys[0]} column {c}")
    listed = {int(k[0]) for k, _ in blocks}
    for key in set(range(st.n_keyframes)) - listed:
        d = np.zeros(st.dim)
        d[KF_DIM * key:KF_DIM * (key + 1)] = 0.01
        np.testing.assert_allclose(f.evaluate(st.plus(d))[0], r0, atol=1e-12)


@BY_NAME
def test_residual_is_zero_at_the_truth(case):
    r, _ = case.make().evaluate(case.state)
    assert np.max(np.abs(r)) < case.zero_tol, (case.name, r)


@BY_NAME
def test_jacobians_match_numeric_ones(case):
    f = case.make()
    jacobian_errors(f, case.state)
    jacobian_errors(f, random_state(case.state, np.random.default_rng(3), 0.02))


@BY_NAME
def test_whitened_residual_is_chi_square_with_the_rank_of_the_noise(case):
    """Measurements drawn from the factor's noise model: |W r|^2 ~ chi2(rank of the covariance)."""
    rng = np.random.default_rng(11)
    n = 400
    rw, ranks = [], set()
    for _ in range(n):
        f, st = case.sample(rng)
        r, _ = f.evaluate(st)
        rw.append((f.W @ r[..., None])[0, :, 0])
        ranks.add(int(np.sum(np.any(f.W[0] != 0, axis=1))))
    (rank,) = ranks
    rw = np.array(rw)
    assert np.all(rw[:, rank:] == 0)  # the padding rows carry nothing
    e2 = np.sum(rw ** 2, axis=1)
    assert abs(np.mean(e2) - rank) < 4 * np.sqrt(2 * rank / n), (case.name, np.mean(e2), rank)
    assert stats.kstest(e2, stats.chi2(rank).cdf).pvalue > 1e-3
    # and white: unit covariance of the whitened residual in the rows of the range
    np.testing.assert_allclose(np.cov(rw[:, :rank].T).reshape(rank, rank), np.eye(rank), atol=0.25)


@BY_NAME
def test_a_batch_is_its_factors(case):
    rng = np.random.default_rng(5)
    fs = [case.sample(rng)[0] for _ in range(3)]
    st = random_state(case.state, rng, 0.02)
    (b,) = make_batches(fs)
    assert len(b) == 3 and type(b) is type(fs[0])
    r, blocks = b.evaluate(st)
    for a, f in enumerate(fs):
        rf, bf = f.evaluate(st)
        np.testing.assert_allclose(r[a], rf[0], rtol=1e-12, atol=1e-15)
        np.testing.assert_array_equal(b.W[a], f.W[0])
        for (keys, J), (kf, Jf) in zip(blocks, bf, strict=True):
            assert keys[a] == kf[0]
            np.testing.assert_allclose(J[a], Jf[0], rtol=1e-12, atol=1e-15)


BAD = [(c, label) for c in CASES for label in c.bad]


@pytest.mark.parametrize("case, label", BAD, ids=[f"{c.name}-{label}" for c, label in BAD])
def test_bad_input_raises_factor_error(case, label):
    with pytest.raises(FactorError):
        case.make(**case.bad[label])


def test_batches_keep_kinds_rows_robustness_and_axes_apart_in_order_of_first_use():
    c = {case.name: case for case in CASES}
    enc, nhc, vel = c["encoder"].make(), c["nonholonomic"].make(), c["body_velocity"].make()
    robust = c["encoder"].make(huber=3.0)
    ax0, ax1 = c["cylinder_axis_variable"].make(), c["cylinder_axis_variable"].make(axis_id=1)
    fs = [enc, nhc, robust, vel, ax0, enc, ax1, nhc, ax0]
    batches = make_batches(fs)
    assert [(b.name, len(b)) for b in batches] == [("encoder", 2), ("nonholonomic", 2), ("encoder", 1),
                                                   ("body_velocity", 1), ("cylinder_axis_variable", 2),
                                                   ("cylinder_axis_variable", 1)]
    assert batches[2].huber == 3.0 and batches[0].huber is None
    assert stack([enc]).W is not enc.W  # a batch never aliases its factors' arrays
