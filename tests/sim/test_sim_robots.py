"""Real-robot scenarios of the simulator: moving start, wheel odometry, ground robot, freeze truth in the log,
and the default log unchanged (issue #13 point 9)."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from pipeodo.core.errors import ConfigError
from pipeodo.core.lie import quat_wxyz_to_R
from pipeodo.core.types import ImuSample, StaticTransform, TwistMeasurement
from pipeodo.services.io import open_log
from pipeodo.services.io import ros_types as rt
from pipeodo.services.sim.imu_faults import TOPIC_IMU_FAULTS
from pipeodo.services.sim.motion import simulate_motion, truth_oversampling
from pipeodo.services.sim.scenario import load_scenario, scenario_from_toml
from pipeodo.services.sim.simulate import simulate
from pipeodo.services.sim.world import PipeWorld

DURATION = 25.0
T_BO = {"translation_m": [-0.2, 0.1, 0.05], "quat_wxyz": [0.9659258, 0.0, 0.0, 0.2588190]}  # yaw 30 deg
EXTRA = """
[robot.wheel_odometry.T_BO]
translation_m = [-0.2, 0.1, 0.05]
quat_wxyz = [0.9659258, 0.0, 0.0, 0.2588190]
[robot.wheel_odometry.sim]
scale_error = 0.0
noise_m_s = 0.002
angular_noise_rad_s = 0.003
slip_bursts_per_100m = 0.0
[robot.topics.frames]
wheel_odometry = "wheel_odom"
[robot.imu.sim]
freezes = [{ t_start_s = 5.0, duration_s = 2.0, channels = "gyro" }]
"""


def _calm_ground(extra: str = "") -> str:
    """The shipped ground-robot scenario without speed ripple, jerks and vibration (a smooth truth)."""
    text = load_scenario("ground-robot").source_toml
    for key, val in (("speed_ripple", "0.0"), ("jerks_per_min", "0.0"), ("vibration_rad", "0.0"),
                     ("vibration_m", "0.0")):
        text = "\n".join(f"{key} = {val}" if line.startswith(f"{key} =") else line for line in text.splitlines())
    return text + "\n" + extra


def _truth_of(sc, duration):
    """The motion simulate() drew (its first random stream), rebuilt."""
    rng = np.random.default_rng(np.random.SeedSequence(sc.seed).spawn(8)[0])
    k = truth_oversampling(sc.robot.imu.rate_hz)
    return simulate_motion(sc, PipeWorld.from_scenario(sc), sc.robot.imu.rate_hz, rng, duration, oversample=k)


@pytest.fixture(scope="module")
def ground_log(tmp_path_factory):
    sc = scenario_from_toml(_calm_ground(EXTRA), "calm-ground.toml")
    out = tmp_path_factory.mktemp("sim") / "log"
    res = simulate(sc, out, duration_s=DURATION, sensors="imu,wheel_odometry", progress=False)
    log = open_log(out)
    return sc, res, log, list(log.messages())


def test_moving_start_has_the_speed_and_the_turn_rate_at_t0():
    sc = scenario_from_toml(_calm_ground(), "calm-ground.toml")
    tr = simulate_motion(sc, PipeWorld.from_scenario(sc), rng=np.random.default_rng(1), duration_s=5.0,
                         oversample=truth_oversampling(sc.robot.imu.rate_hz))  # as simulate() samples it
    speed = np.linalg.norm(tr.v_W, axis=1)
    # 0.6 m/s along the chainage; B follows the wheelbase-averaged path, which cuts the 3-m turn by
    # sigma^2 / (2 r) (Hann kernel over L = 0.5 m: sigma^2 = L^2 (1/12 - 1/(2 pi^2))): a radius smaller by that
    L, r = sc.crawler.wheelbase_m, 3.0
    cut = L**2 * (1 / 12 - 1 / (2 * np.pi**2)) / (2 * r)
    assert speed[0] == pytest.approx(0.6 * (r - cut) / r, rel=1e-4)
    assert speed[-1] > 0.6  # accelerating toward the cruise speed, no rest first
    # inside the first left turn (radius 3 m): yaw rate v / r about B's (upward) z axis
    assert tr.w_B[0, 2] == pytest.approx(0.6 / 3.0, rel=0.01)
    assert tr.R_WB[0, 2, 2] > np.cos(np.radians(1.0))


def test_moving_start_validation():
    base = load_scenario("elbows-12in").source_toml
    with pytest.raises(ConfigError, match="start_rest_s must be 0"):
        scenario_from_toml(base.replace("[mission]", "[mission]\nstart_speed_m_s = 0.1\nstart_rest_s = 1.0"), "m.toml")
    with pytest.raises(ConfigError, match="must not exceed cruise_speed_m_s"):
        scenario_from_toml(base.replace("[mission]", "[mission]\nstart_speed_m_s = 0.5"), "m.toml")
    sc = scenario_from_toml(base.replace("[mission]", "[mission]\nstart_speed_m_s = 0.1"), "m.toml")
    tr = simulate_motion(sc, PipeWorld.from_scenario(sc), rng=np.random.default_rng(2))
    # the mission still covers its distance along the centreline, and ends at rest
    assert tr.s_m[-1] - tr.s_m[0] == pytest.approx(98.5, abs=0.05)
    assert np.linalg.norm(tr.v_W[-1]) < 1e-6


def test_ground_robot_stays_on_flat_ground_with_its_stop():
    sc = load_scenario("ground-robot")
    tr = simulate_motion(sc, PipeWorld.from_scenario(sc), rng=np.random.default_rng(3), oversample=7)
    z = tr.p_WB[:, 2]
    assert np.ptp(z) < 3.0 * 2.45 * sc.crawler.vibration_m + 1e-9  # z = const up to the vertical vibration
    assert np.ptp(np.arccos(np.clip(tr.R_WB[:, 2, 2], -1, 1))) < np.radians(1.0)  # no roll wander
    speed = np.linalg.norm(tr.v_W, axis=1)
    assert speed[0] == pytest.approx(0.6, abs=0.05)
    dt = tr.t_s[1] - tr.t_s[0]
    still = speed < 1e-6
    runs = np.diff(np.flatnonzero(np.diff(np.concatenate([[0], still.astype(int), [0]]))))[::2] * dt
    assert np.any(np.abs(runs - 10.0) < 0.05)  # the one 10-s stop (and the end rest)
    path = np.sum(np.linalg.norm(np.diff(tr.p_WB[:, :2], axis=0), axis=1))
    assert 290.0 < path < 300.0


def test_ground_environment_refuses_walls_and_pipe_segments(tmp_path):
    sc = load_scenario("ground-robot")
    with pytest.raises(ConfigError, match="no walls"):
        simulate(sc, tmp_path / "x", duration_s=2.0, sensors="imu,camera", progress=False)
    text = sc.source_toml.replace('kind = "turn"\nangle_deg = 90.0\nradius_m = 3.0\ndirection = "left"',
                                  'kind = "elbow"\nangle_deg = 90.0', 1)
    assert text != sc.source_toml
    with pytest.raises(ConfigError, match="ground environment has straight / turn segments"):
        scenario_from_toml(text, "g.toml")
    with pytest.raises(ConfigError, match="radius_m 0.5 must be at least diameter_m"):
        scenario_from_toml(sc.source_toml.replace("radius_m = 3.0", "radius_m = 0.5", 1), "g.toml")


def test_tf_static_carries_the_imu_and_wheel_odometry_frames(ground_log):
    sc, _, _, msgs = ground_log
    tf = {m.child: m for m in msgs if isinstance(m, StaticTransform)}
    assert set(tf) >= {"imu_link", "wheel_odom", "camera", "lidar"}
    assert all(m.parent == "base_link" for m in tf.values())
    assert np.allclose(tf["imu_link"].translation, sc.robot.imu.T_BI.translation_m)
    assert np.allclose(tf["imu_link"].quat_wxyz, sc.robot.imu.T_BI.quat_wxyz)
    assert np.allclose(tf["wheel_odom"].translation, T_BO["translation_m"])


def test_wheel_odometry_round_trip_is_the_velocity_of_frame_o_in_o(ground_log):
    sc, res, _, msgs = ground_log
    tw = [m for m in msgs if isinstance(m, TwistMeasurement)]
    assert len(tw) == int(DURATION * sc.robot.wheel_odometry.rate_hz) + 1
    truth = _truth_of(sc, DURATION)
    t = np.array([(m.t_ns - res.t0_ns) * 1e-9 for m in tw])
    # geometry: O's origin p_WO = p_WB + R_WB t_BO, differentiated on the truth's splines
    R_BO = quat_wxyz_to_R(np.array(T_BO["quat_wxyz"]))
    t_BO = np.array(T_BO["translation_m"])
    h = 1e-4

    def p_WO(tt):
        T = truth.pose_at(tt)
        return T[:, :3, 3] + T[:, :3, :3] @ t_BO

    v_WO = (p_WO(t + h) - p_WO(t - h)) / (2 * h)
    R_WB = truth.pose_at(t)[:, :3, :3]
    v_O = np.einsum("ji,nkj,nk->ni", R_BO, R_WB, v_WO)
    _, _, _, _, w_B = truth.state_at(t)
    w_O = w_B @ R_BO
    inner = (t > h) & (t < t[-1] - h)
    dv = np.array([m.v_B for m in tw])[inner] - v_O[inner]
    dw = np.array([m.w_B for m in tw])[inner] - w_O[inner]
    n = int(inner.sum())
    for d, sigma in ((dv, 0.002), (dw, 0.003)):
        rms = np.sqrt(np.mean(d**2, axis=0))
        assert np.all(np.abs(rms / sigma - 1.0) < 0.25), rms  # the residual is the configured noise
        assert np.all(np.abs(d.mean(axis=0)) < 4 * sigma / np.sqrt(n))
    assert np.max(np.abs(v_O[:, 1])) > 0.02  # O's lateral velocity (lever arm in the turns) is present
    cov = tw[0].covariance
    assert np.allclose(np.diag(cov), [0.002**2] * 3 + [0.003**2] * 3)
    assert np.count_nonzero(cov - np.diag(np.diag(cov))) == 0


def test_rotated_imu_is_written_in_its_own_axes(ground_log):
    sc, res, _, msgs = ground_log
    imu = [m for m in msgs if isinstance(m, ImuSample)]
    assert len(imu) == int(DURATION * 30.0) + 1
    t = np.array([(m.t_ns - res.t0_ns) * 1e-9 for m in imu])
    assert np.allclose(np.diff(t), 1 / 30.0, atol=2e-9)
    truth = _truth_of(sc, DURATION)
    R_BI = sc.robot.imu.T_BI.matrix()[:3, :3]
    _, _, _, _, w_B = truth.state_at(t)
    g = np.array([m.gyro_B for m in imu])
    moving = (t < 4.5) | (t > 7.5)  # outside the freeze
    err = np.abs(g - w_B @ R_BI)[moving]
    assert np.max(err) < 0.015  # initial bias, 12-bit LSB and noise
    assert np.max(np.abs(g - w_B)[moving]) > 0.1  # read unrotated it would be far off
    lsb = sc.robot.imu.gyro_lsb_rad_s
    assert np.max(np.abs(g / lsb - np.round(g / lsb))) < 1e-6


def test_freeze_truth_is_written_and_the_channels_are_frozen(ground_log):
    _, res, log, msgs = ground_log
    info = json.loads(log.text(TOPIC_IMU_FAULTS))
    (f,) = info["freezes"]
    assert f["channels"] == ["gx", "gy", "gz"] and f["n_samples"] == 60
    imu = [m for m in msgs if isinstance(m, ImuSample)]
    frozen = [m for m in imu if f["first_sample_ns"] <= m.t_ns <= f["last_sample_ns"]]
    assert len(frozen) == 60 and frozen[0].t_ns >= res.t0_ns + 5_000_000_000
    g = np.array([m.gyro_B for m in frozen])
    a = np.array([m.accel_B for m in frozen])
    assert np.all(g == g[0]) and np.all(np.ptp(a, axis=0) > 0)


def test_a_log_without_freezes_has_no_fault_truth(tmp_path):
    simulate("elbows-12in", tmp_path / "l", duration_s=2.0, sensors="imu", progress=False)
    with open_log(tmp_path / "l") as log:
        assert TOPIC_IMU_FAULTS not in log.topics


# sha256 of each topic's raw CDR messages in `pipeodo simulate elbows-12in --duration 10 --sensors imu,can`
# as the simulator wrote them before issue #13 (commit 89b7890): the defaults keep every reading. /imu/data
# differs from then only by its header frame_id ("imu_link", the frame the values are in, since rr-frames);
# its stamps and the six values of all 2001 samples were compared equal to the 89b7890 log
GOLDEN_10S = {
    "/imu/data": "68fc8f294147a04aa19eae12d2995c49ff0950df40a733c168ced62b0097cf65",
    "/can/rx": "187dcf2ab53bff2f64a57389db09cc12f061487a61f16e25973758de083583c7",
    "/ground_truth/pose": "3e0cd7b19ec6b78a63958bdaaca8ce80af23b43e40be89e14d9304bbb8964776",
    "/ground_truth/imu": "86dda04897c2ea8a2a20040e762be3020045c1b94be12f8cd697b74ddf4aa209",
    "/ground_truth/imu_bias": "c689f1aa3eae6cf066da8d2f9f9cb471aafc3e797db1bda7801b3c68dd809c61",
}


def test_default_log_is_bit_identical_to_the_one_before_real_robot_nuisances(tmp_path):
    simulate("elbows-12in", tmp_path / "l", duration_s=10.0, sensors="imu,can", progress=False)
    h: dict[str, hashlib._Hash] = {}
    with open_log(tmp_path / "l") as log:
        for topic, _, _, data in log.raw(list(GOLDEN_10S)):
            h.setdefault(topic, hashlib.sha256()).update(bytes(data))
    assert {k: v.hexdigest() for k, v in h.items()} == GOLDEN_10S
    assert rt.FRAME_BODY == "base_link"
