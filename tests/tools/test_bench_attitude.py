"""tools/handheld_sets.py (the truth is consistent, the freezes are where it says) and the metrics of
tools/bench_attitude.py (a known yaw offset or tilt error gives the known figures). The AHRS peers'
packages are optional (the ``bench`` extra)."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tools"))
try:
    import bench_attitude as ba
    import handheld_sets as hs
finally:
    sys.path.pop(0)

from pipeodo.core.lie import so3_exp, so3_log  # noqa: E402

SPECS = {s.name: s for s in (*hs.MAIN_SETS, *hs.LOWRATE_SETS, hs.TUNING_SET)}


@pytest.fixture(scope="module")
def h2():
    return hs.make_set(SPECS["H2"])  # 44 s, one freeze


def _random_rotations(n, seed=0):
    rng = np.random.default_rng(seed)
    return so3_exp(rng.normal(size=(n, 3)) * 1.5)


def _truncated(s: hs.HandheldSet, seconds: float, ideal: bool = False) -> hs.HandheldSet:
    """The first ``seconds`` of a set; ``ideal``: the noise-free readings plus a little white noise
    (unquantised, so that no health check takes exact repeats at rest for a stuck sensor)."""
    n = int(seconds * s.spec.rate_hz)
    cut = {f.name: getattr(s, f.name)[:n] for f in dataclasses.fields(s)
           if isinstance(getattr(s, f.name), np.ndarray)}
    if ideal:
        rng = np.random.default_rng(7)
        cut["gyro_I"] = cut["ideal_gyro_B"] + 1e-3 * rng.standard_normal((n, 3))
        cut["accel_I"] = cut["ideal_accel_B"] + 1e-2 * rng.standard_normal((n, 3))
    return dataclasses.replace(s, **cut)


# ------------------------------------------------------------------ the data generator
def test_specs_nine_main_sets_six_with_freezes_and_fixed_distinct_seeds():
    assert [s.name for s in hs.MAIN_SETS] == [f"H{i}" for i in range(1, 10)]
    assert sum(s.n_freezes > 0 for s in hs.MAIN_SETS) == 6
    assert all(s.rate_hz == 100.0 and s.bits == 10 for s in hs.MAIN_SETS)
    assert all(s.rate_hz == 30.0 and s.bits == 12 for s in hs.LOWRATE_SETS)
    seeds = [s.seed for s in SPECS.values()]
    assert len(set(seeds)) == len(seeds)


def test_ideal_gyro_integrated_reproduces_the_truth_attitude(h2):
    """The noise-free gyro integrated at the IMU rate (trapezoidal rate) stays on R_WB: the only
    difference is the discretisation of 100 Hz against the >= 1 kHz truth."""
    s = h2
    steps = so3_exp(0.5 * (s.ideal_gyro_B[:-1] + s.ideal_gyro_B[1:]) / s.spec.rate_hz)
    R = s.R_WB[0].copy()
    worst = 0.0
    for k in range(steps.shape[0]):
        R = R @ steps[k]
        if k % 50 == 0:
            worst = max(worst, float(np.linalg.norm(so3_log(s.R_WB[k + 1].T @ R))))
    assert np.degrees(worst) < 0.1
    # and the rig does turn a lot: the truth is not trivially constant
    assert np.degrees(np.linalg.norm(so3_log(s.R_WB[0].T @ s.R_WB[len(s.t_ns) // 2]))) > 10.0


def test_truth_is_at_rest_at_the_start_and_the_ideal_accel_is_gravity_there(h2):
    s = h2
    rest = s.t_s < hs.REST_START_S - 0.5  # the splines ring for a few knots before the motion starts
    assert np.abs(s.ideal_gyro_B[rest]).max() < 1e-9
    up_B = np.einsum("nji,j->ni", s.R_WB[rest], np.array([0.0, 0.0, 9.80665]))
    np.testing.assert_allclose(s.ideal_accel_B[rest], up_B, atol=1e-9)
    np.testing.assert_allclose(hs.gravity_direction_B(s.R_WB[:3]) * -9.80665, up_B[:3], atol=1e-12)
    # the measured data are the ideal ones plus errors within the sensor's bias, noise and word size
    imu = s.imu
    g_err = np.abs(s.gyro_I[rest] - s.ideal_gyro_B[rest]).max()
    assert g_err < 5 * imu.sim.gyro_initial_bias_rad_s + imu.gyro_lsb_rad_s
    assert np.all(np.abs(np.round(s.gyro_I / imu.gyro_lsb_rad_s) * imu.gyro_lsb_rad_s - s.gyro_I) < 1e-12)


def test_freezes_are_where_the_set_says_gyros_only_while_the_rig_turns(h2):
    s = h2
    assert len(s.freezes) == SPECS["H2"].n_freezes >= 1
    t = s.t_s
    expect = np.zeros_like(s.frozen)
    for a, b in s.freezes:
        assert 1.3 - 0.01 <= b - a <= 2.8 + 0.01
        idx = np.flatnonzero((t >= a) & (t < b))
        expect[idx] = True
        # the gyros repeat the reading before the freeze, the accelerometer goes on
        assert np.all(s.gyro_I[idx] == s.gyro_I[idx[0] - 1])
        assert np.ptp(s.accel_I[idx], axis=0).max() > 10 * s.imu.accel_lsb_m_s2
        turned = np.linalg.norm(so3_log(s.R_WB[idx[0]].T @ s.R_WB[idx[-1]]))
        assert np.degrees(turned) > 5.0
    np.testing.assert_array_equal(s.frozen, expect)
    # turning outside the freezes, the gyro never repeats all three axes for as long as a short freeze
    # (at rest a 10-bit word does repeat: that is the point of the sets)
    moving = np.linalg.norm(s.ideal_gyro_B[1:], axis=1) > 0.5
    d = np.all(np.diff(s.gyro_I, axis=0) == 0, axis=1) & ~s.frozen[1:] & moving
    runs = np.diff(np.flatnonzero(np.diff(np.r_[0, d.astype(int), 0])).reshape(-1, 2), axis=1)
    assert runs.size == 0 or runs.max() < 0.2 * s.spec.rate_hz


def test_sets_are_deterministic_in_their_seed():
    a, b = hs.make_set(SPECS["L2"]), hs.make_set(SPECS["L2"])
    np.testing.assert_array_equal(a.gyro_I, b.gyro_I)
    np.testing.assert_array_equal(a.R_WB, b.R_WB)
    assert a.freezes == b.freezes
    assert 30.0 <= a.duration_s <= 120.0


# ------------------------------------------------------------------ metrics
def test_a_constant_yaw_offset_gives_zero_full_error_after_alignment():
    R_true = _random_rotations(200)
    Rz = so3_exp(np.array([0.0, 0.0, 2.1]))
    R_est = Rz @ R_true
    np.testing.assert_allclose(ba.yaw_alignment(R_true, R_est), Rz.T, atol=1e-12)
    assert ba.rms(ba.attitude_errors_deg(R_true, R_est)) < 1e-5
    assert ba.rms(ba.tilt_errors_deg(R_true, R_est)) < 1e-5


def test_a_varying_yaw_error_is_not_aligned_away():
    R_true = _random_rotations(200, seed=1)
    psi = np.where(np.arange(200) % 2 == 0, 0.1, -0.1)  # best constant offset: 0
    R_est = so3_exp(np.stack([0 * psi, 0 * psi, psi], axis=1)) @ R_true
    assert ba.rms(ba.attitude_errors_deg(R_true, R_est)) == pytest.approx(np.degrees(0.1), rel=1e-6)
    assert ba.rms(ba.tilt_errors_deg(R_true, R_est)) < 1e-5


def test_a_known_tilt_error_gives_that_tilt_rms():
    R_true = _random_rotations(300, seed=2)
    up_B = np.einsum("nji,j->ni", R_true, np.array([0.0, 0.0, 1.0]))
    u = np.cross(up_B, np.random.default_rng(3).normal(size=(300, 3)))
    u /= np.linalg.norm(u, axis=1, keepdims=True)  # a body axis perpendicular to 'up'
    alpha = np.radians(4.0)
    R_est = R_true @ so3_exp(alpha * u)  # R_est^T e_z = Exp(-alpha u) up_B: turned by alpha
    assert ba.rms(ba.tilt_errors_deg(R_true, R_est)) == pytest.approx(4.0, rel=1e-6)
    assert ba.rms(ba.attitude_errors_deg(R_true, R_est)) >= 4.0 * (1 - 1e-6)


def test_write_benchmarks_replaces_only_its_section(tmp_path):
    p = tmp_path / "BENCHMARKS.md"
    p.write_text("# Benchmarks\n\nMachine: x\n\n## bench_filter\n\nrow\n\n## " + ba.SECTION + "\n\nold\n")
    ba.write_benchmarks("## " + ba.SECTION + "\n\nnew\n", p)
    text = p.read_text()
    assert "## bench_filter\n\nrow" in text and "new" in text and "old" not in text
    assert text.count("## " + ba.SECTION) == 1


# ------------------------------------------------------------------ the filters on ideal data
def test_pipeodo_and_gyro_runners_track_ideal_data(h2):
    s = _truncated(h2, 15.0, ideal=True)
    res = ba.evaluate(s, ba.OURS)
    for name, (full, tilt) in res.items():
        assert tilt < 2.0, name
        assert full < 3.0, name


@pytest.mark.parametrize("peer", ["Madgwick", "Mahony", "ahrs EKF", "imufusion"])
def test_peers_track_ideal_data(h2, peer):
    pytest.importorskip(ba.PEER_PACKAGES[peer])
    s = _truncated(h2, 15.0, ideal=True)
    full, tilt = ba.evaluate(s, {peer: ba.PEERS[peer]})[peer]
    assert np.isfinite(full) and tilt < 5.0
