"""Real-robot IMU nuisances of the simulator: mounting (rotation + lever arm), quantisation, freezes, rates."""

from __future__ import annotations

import numpy as np
import pytest

from pipeodo.core.config import ImuConfig, ImuSimTruth, RobotDescription
from pipeodo.core.errors import ConfigError
from pipeodo.core.lie import quat_wxyz_to_R
from pipeodo.services.sim.imu_faults import channel_mask, faults_truth_json, freeze_schedule, frozen_mask
from pipeodo.services.sim.imu_model import G_W, ImuModel
from pipeodo.services.sim.motion import simulate_motion, truth_oversampling
from pipeodo.services.sim.scenario import load_scenario
from pipeodo.services.sim.world import PipeWorld

RATE = 400.0
Q_BI = (0.5, 0.5, -0.5, -0.5)  # yaw -90 deg, roll +90 deg (the wheeled robot's IMU)
T_BI_M = (0.0, 0.3, 0.52)


def _quiet_cfg(**kw) -> ImuConfig:
    """An IMU with (practically) no noise, bias or scale error, mounted rotated with a lever arm."""
    base = dict(
        rate_hz=RATE, resolution_bits=0, gyro_noise_density_rad_s_sqrt_hz=1e-15, accel_noise_density_m_s2_sqrt_hz=1e-15,
        gyro_random_walk_rad_s2_sqrt_hz=1e-15, accel_random_walk_m_s3_sqrt_hz=1e-15, gyro_bias_instability_rad_s=0.0,
        accel_bias_instability_m_s2=0.0, T_BI={"translation_m": T_BI_M, "quat_wxyz": Q_BI},
        sim=ImuSimTruth(gyro_scale_error_ppm=0, accel_scale_error_ppm=0, misalignment_rad=0,
                        gyro_initial_bias_rad_s=0, accel_initial_bias_m_s2=0),
    )
    base.update(kw)
    return ImuConfig(**base)


def _rx(b):
    c, s = np.cos(b), np.sin(b)
    R = np.zeros(b.shape + (3, 3))
    R[..., 0, 0], R[..., 1, 1], R[..., 1, 2], R[..., 2, 1], R[..., 2, 2] = 1.0, c, -s, s, c
    return R


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
    return R


def tumbling_body(t):
    """A body on a circle, R_WB = Rz(a) Rx(b) with a = w0 t + k t^2 / 2 and b = B sin(W t), in closed form:
    w_B = Rx(b)^T e_z a' + e_x b', alpha_B = -b' e_x x (Rx(b)^T e_z a') + Rx(b)^T e_z a'' + e_x b''."""
    w0, k, B, W, r = 0.4, 0.05, 0.3, 2.0, 1.5
    a, da, dda = w0 * t + 0.5 * k * t**2, w0 + k * t, k + 0 * t
    b, db, ddb = B * np.sin(W * t), B * W * np.cos(W * t), -B * W**2 * np.sin(W * t)
    R = _rz(a) @ _rx(b)
    ez_B = np.einsum("nji,j->ni", _rx(b), np.array([0.0, 0.0, 1.0]))
    ex = np.array([1.0, 0.0, 0.0])
    w = ez_B * da[:, None] + ex * db[:, None]
    alpha = -np.cross(ex * db[:, None], ez_B * da[:, None]) + ez_B * dda[:, None] + ex * ddb[:, None]
    # the body's origin moves on a circle of radius r at the heading rate: a_W closed form
    p = r * np.stack([np.cos(a), np.sin(a), 0 * t], axis=1)
    acc = r * np.stack([-np.sin(a) * dda - np.cos(a) * da**2, np.cos(a) * dda - np.sin(a) * da**2, 0 * t], axis=1)
    return R, p, acc, w, alpha


def test_tumbling_body_fixture_is_self_consistent():
    t = np.arange(4001) / 2000.0
    R, p, acc, w, alpha = tumbling_body(t)
    dR = np.swapaxes(R[1:-1], 1, 2) @ (R[2:] - R[:-2]) * 1000.0
    assert np.max(np.abs(np.stack([dR[:, 2, 1], dR[:, 0, 2], dR[:, 1, 0]], 1) - w[1:-1])) < 1e-4
    assert np.max(np.abs((w[2:] - w[:-2]) * 1000.0 - alpha[1:-1])) < 1e-4
    assert np.max(np.abs((p[2:] - 2 * p[1:-1] + p[:-2]) * 2000.0**2 - acc[1:-1])) < 1e-4


def test_rotated_imu_with_lever_arm_measures_the_imu_point_in_its_axes():
    t = np.arange(2001) / RATE
    R, _, acc, w, alpha = tumbling_body(t)
    R_BI = quat_wxyz_to_R(np.array(Q_BI))
    t_BI = np.array(T_BI_M)
    # truth from geometry: the IMU point p_I = p_B + R t_BI differentiated twice in W, then into I
    a_I_W = acc + np.einsum("nij,nj->ni", R, np.cross(alpha, t_BI) + np.cross(w, np.cross(w, t_BI)))
    f_I = np.einsum("ji,nkj,nk->ni", R_BI, R, a_I_W - G_W)
    w_I = w @ R_BI
    out = ImuModel(_quiet_cfg(), np.random.default_rng(0)).measure(np.round(t * 1e9).astype(np.int64), R, acc, w, alpha)
    assert np.max(np.abs(out.gyro_B - w_I)) < 1e-9
    assert np.max(np.abs(out.accel_B - f_I)) < 1e-9
    # the lever-arm terms are not negligible here, and the rotation really is applied
    f_no_arm = np.einsum("ji,nkj,nk->ni", R_BI, R, acc - G_W)
    assert np.max(np.abs(f_I - f_no_arm)) > 0.1
    assert np.max(np.abs(out.gyro_B - w)) > 0.1
    # without alpha the model differences w_B: close to, not exactly, the analytic value
    approx = ImuModel(_quiet_cfg(), np.random.default_rng(0)).measure(np.round(t * 1e9).astype(np.int64), R, acc, w)
    assert np.max(np.abs(approx.accel_B[1:-1] - f_I[1:-1])) < 1e-4


def test_crawler_angular_acceleration_is_the_derivative_of_its_rate():
    sc = load_scenario("elbows-12in")
    tr = simulate_motion(sc, PipeWorld.from_scenario(sc), rng=np.random.default_rng(4), duration_s=80.0)
    t = np.linspace(1.0, 79.0, 4000)
    h = 1e-5  # central-difference truncation ~ h^2 / 6 * alpha''' stays below 1e-5 of alpha here
    _, _, _, _, w_p = tr.state_at(t + h)
    _, _, _, _, w_m = tr.state_at(t - h)
    alpha = tr.angular_acceleration_at(t)
    scale = np.max(np.abs(alpha))
    assert scale > 0.01  # the vibration and the elbows make it non-trivial
    assert np.max(np.abs((w_p - w_m) / (2 * h) - alpha)) < 1e-5 * max(1.0, scale)


@pytest.mark.parametrize("bits", [10, 12, 16])
def test_quantisation_step_is_one_lsb_of_the_configured_word(bits):
    cfg = ImuConfig(resolution_bits=bits)
    t = np.arange(4000) / cfg.rate_hz
    R = np.repeat(np.eye(3)[None], t.size, axis=0)
    w = np.stack([0.3 * np.sin(t), 0.2 * np.cos(2 * t), 0.1 * t], axis=1)
    out = ImuModel(cfg, np.random.default_rng(bits)).measure(np.round(t * 1e9).astype(np.int64), R,
                                                              np.zeros((t.size, 3)), w)
    for y, lsb, full in ((out.gyro_B, cfg.gyro_lsb_rad_s, cfg.gyro_range_rad_s),
                         (out.accel_B, cfg.accel_lsb_m_s2, cfg.accel_range_m_s2)):
        assert lsb == pytest.approx(full / 2 ** (bits - 1))
        k = y / lsb
        assert np.max(np.abs(k - np.round(k))) < 1e-6  # on the grid
        steps = np.abs(np.diff(np.unique(y[:, 0])))
        assert np.min(steps) == pytest.approx(lsb, rel=1e-6)  # and the grid is that fine


def test_unquantised_word_leaves_the_values_off_grid():
    cfg = ImuConfig(resolution_bits=0)
    t = np.arange(500) / cfg.rate_hz
    out = ImuModel(cfg, np.random.default_rng(1)).measure(np.round(t * 1e9).astype(np.int64),
                                                           np.repeat(np.eye(3)[None], t.size, axis=0),
                                                           np.zeros((t.size, 3)), np.zeros((t.size, 3)))
    k = out.gyro_B / ImuConfig().gyro_lsb_rad_s
    assert np.mean(np.abs(k - np.round(k)) > 1e-3) > 0.9


def test_frozen_channels_repeat_their_last_value_across_chunks():
    cfg = ImuConfig()
    n = 600
    t = np.arange(n) / cfg.rate_hz
    t_ns = np.round(t * 1e9).astype(np.int64)
    R = np.repeat(np.eye(3)[None], n, axis=0)
    w = np.stack([np.sin(3 * t), np.cos(2 * t), 0.5 * t], axis=1)
    sched = freeze_schedule(ImuSimTruth(freezes=[{"t_start_s": 1.0, "duration_s": 1.0, "channels": "gyro"},
                                                 {"t_start_s": 2.5, "duration_s": 0.1, "channels": "ax,gz"}]),
                            3.0, np.random.default_rng(0))
    mask = frozen_mask(sched, t)
    m = ImuModel(cfg, np.random.default_rng(2))
    parts = [m.measure(t_ns[a:b], R[a:b], np.zeros((b - a, 3)), w[a:b], frozen=mask[a:b])
             for a, b in ((0, 250), (250, 600))]  # the chunk boundary falls inside the first freeze
    y = np.concatenate([np.concatenate([p.gyro_B, p.accel_B], 1) for p in parts])
    i0, i1 = int(np.searchsorted(t, 1.0)), int(np.searchsorted(t, 2.0))
    assert np.all(y[i0:i1, :3] == y[i0 - 1, :3])  # frozen at the value before the freeze
    assert np.all(np.ptp(y[i0:i1, 3:], axis=0) > 0)  # the accelerometer goes on (noise)
    assert np.ptp(y[i1:i1 + 20, 0]) > 0  # and the gyro runs again after it
    j0, j1 = int(np.searchsorted(t, 2.5)), int(np.searchsorted(t, 2.6))
    assert np.all(y[j0:j1, [2, 3]] == y[j0 - 1, [2, 3]])
    assert np.ptp(y[j0:j1, 0]) > 0


def test_freeze_schedule_channels_durations_and_truth():
    assert channel_mask("gyro").tolist() == [True] * 3 + [False] * 3
    assert channel_mask("all").all() and channel_mask("gx,az").tolist() == [True, False, False, False, False, True]
    sim = ImuSimTruth(freezes_per_min=6.0, freeze_duration_s=(1.3, 2.8), freeze_channels="gyro")
    sched = freeze_schedule(sim, 600.0, np.random.default_rng(5))
    assert 30 <= len(sched) <= 95  # Poisson(60)
    d = np.array([f.t_end_s - f.t_start_s for f in sched])
    assert d.min() >= 1.3 and d.max() <= 2.8
    t = np.arange(0, 600.0, 1 / 100.0)
    truth = faults_truth_json(sched, t, 1000)
    import json

    items = json.loads(truth)["freezes"]
    frozen = frozen_mask(sched, t)[:, 0]
    assert sum(i["n_samples"] for i in items) >= frozen.sum()  # overlapping freezes count twice
    assert all(i["channels"] == ["gx", "gy", "gz"] for i in items)
    assert faults_truth_json([], t, 0) is None
    with pytest.raises(Exception, match="unknown IMU channel"):
        ImuSimTruth(freeze_channels="gyros")


@pytest.mark.parametrize("rate", [30.0, 100.0, 400.0])
def test_truth_at_low_imu_rates_is_oversampled_on_the_imu_grid(rate):
    sc = load_scenario("elbows-12in")
    k = truth_oversampling(rate)
    assert rate * k >= 200.0 and (k == 1) == (rate >= 200.0)
    tr = simulate_motion(sc, PipeWorld.from_scenario(sc), rate, np.random.default_rng(1), 12.0, oversample=k)
    t_imu = tr.t_s[::k]
    assert np.allclose(np.diff(t_imu), 1.0 / rate)
    assert t_imu.size == int(np.floor(12.0 * rate + 1e-9)) + 1 and tr.t_s[-1] == pytest.approx(t_imu[-1])


def test_rates_below_10_hz_are_refused():
    sc = load_scenario("elbows-12in")
    with pytest.raises(ConfigError, match="below 10 Hz"):
        simulate_motion(sc, PipeWorld.from_scenario(sc), 5.0, np.random.default_rng(1), 5.0)
    with pytest.raises(Exception, match="rate_hz"):
        RobotDescription.model_validate({"imu": {"rate_hz": 5.0}})


def test_motor_vibration_aliases_into_a_low_rate_imu_and_shocks_are_pulses():
    base = load_scenario("elbows-12in").source_toml
    text = base.replace("[environment]", "[crawler]\nmotor_vibration_hz = 25.0\nmotor_vibration_rad = 1e-3\n"
                        "shocks_per_100m = 20.0\nshock_m = 0.004\nvibration_rad = 0.0\nvibration_m = 0.0\n"
                        "[environment]", 1)
    from pipeodo.services.sim.scenario import scenario_from_toml

    sc = scenario_from_toml(text, "motor.toml")
    k = truth_oversampling(30.0)
    tr = simulate_motion(sc, PipeWorld.from_scenario(sc), 30.0, np.random.default_rng(3), 60.0, oversample=k)
    speed = np.linalg.norm(tr.v_W, axis=1)
    cruise = (tr.t_s > 15.0) & (tr.t_s < 45.0) & (np.abs(speed - 0.2) < 0.02)
    w_imu = tr.w_B[::k, 1][cruise[::k]]  # pitch rate as a 30-Hz IMU samples it
    f = np.fft.rfftfreq(w_imu.size, 1 / 30.0)
    spec = np.abs(np.fft.rfft(w_imu - w_imu.mean()))
    band = f > 2.0
    assert abs(f[band][np.argmax(spec[band])] - 5.0) < 0.5  # 25 Hz seen at |25 - 30| = 5 Hz
    w_true = tr.w_B[:, 1][cruise]
    ft = np.fft.rfftfreq(w_true.size, 1 / (30.0 * k))
    st = np.abs(np.fft.rfft(w_true - w_true.mean()))
    assert abs(ft[ft > 2.0][np.argmax(st[ft > 2.0])] - 25.0) < 1.5  # at 25 Hz in the dense truth
    # shocks: vertical half-sine pulses of the configured peak along the body's z
    tr0 = simulate_motion(scenario_from_toml(text.replace("shocks_per_100m = 20.0", "shocks_per_100m = 0.0"),
                                             "m.toml"), PipeWorld.from_scenario(sc), 30.0,
                          np.random.default_rng(3), 60.0, oversample=k)
    dz = np.einsum("ni,ni->n", tr.p_WB - tr0.p_WB, tr.R_WB[:, :, 2])
    assert 0.5 * 0.004 < np.max(np.abs(dz)) < 2.5 * 0.004
