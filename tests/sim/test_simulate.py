"""simulate(): the log it writes, checked from geometry and physics rather than its own code paths.

* IMU against ground truth differentiated numerically from the *logged* poses (5-point stencils),
  residuals compared with the configured noise densities (chi-square style);
* encoder distance decoded here from the CiA 406 spec against the path length of the logged poses;
* GPS fixes converted back to ENU by an independent formula, against the true centreline;
* determinism per seed; a sensor left out does not change the others.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeodo.services.io import open_log
from pipeodo.services.io import ros_types as rt
from pipeodo.core.lie import quat_wxyz_to_R, so3_log
from pipeodo.services.sim.scenario import scenario_from_toml
from pipeodo.services.sim.simulate import ALL_SENSORS, parse_sensors, simulate
from pipeodo.services.sim.world import PipeWorld
from pipeodo.core.types import CanFrame, GpsFix, ImuSample, Pose

SCENARIO = """
name = "test-elbow"
seed = 11
[mission]
cruise_speed_m_s = 0.4
accel_limit_m_s2 = 0.2
start_chainage_m = 0.5
distance_m = 12.0
start_rest_s = 1.0
[environment]
diameter_m = 0.3048
material = "steel"
[[environment.segments]]
kind = "straight"
length_m = 3.0
[[environment.segments]]
kind = "elbow"
angle_deg = 90.0
bend_radius_D = 1.5
plane_deg = 0.0
[[environment.segments]]
kind = "straight"
length_m = 12.0
[environment.georef]
latitude_deg = 47.0
longitude_deg = 8.0
altitude_m = 400.0
azimuth_deg = 30.0
marker_chainage_m = 5.0
[[robot.encoders]]
name = "wheel"
[robot.encoders.sim]
slip_bursts_per_100m = SLIP
"""
DURATION = 20.0


def _scenario(slip: float = 0.0):
    return scenario_from_toml(SCENARIO.replace("SLIP", repr(float(slip))), "test-elbow.toml")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    sc = _scenario()
    out = tmp_path_factory.mktemp("sim") / "log"
    res = simulate(sc, out, duration_s=DURATION, sensors=("imu", "can", "gps"), seed=3, progress=False)
    log = open_log(out)
    msgs = list(log.messages())
    return sc, res, log, msgs


def _texts(log, topic):
    store = rt.typestore()
    return [store.deserialize_cdr(data, msgtype).data for _, msgtype, _, data in log.raw([topic])]


def _poses(msgs):
    gt = [m for m in msgs if isinstance(m, Pose)]
    t = np.array([m.t_ns for m in gt], dtype=np.int64)
    R = quat_wxyz_to_R(np.array([m.quat_wxyz for m in gt]))
    p = np.array([m.p_WB for m in gt])
    return t, R, p


def test_log_has_the_sensor_and_truth_topics(run):
    _, res, log, _ = run
    for topic in ("/imu/data", "/can/rx", "/gps/fix", "/ground_truth/pose", "/pipeodo/robot", "/tf_static",
                  "/sim/scenario", "/ground_truth/imu", "/ground_truth/imu_bias"):
        assert topic in log.topics, topic
    assert log.topics["/imu/data"].count == log.topics["/ground_truth/pose"].count == int(DURATION * 200) + 1
    assert res.counts["/imu/data"] == log.topics["/imu/data"].count
    assert "test-elbow" in log.text("/sim/scenario")
    assert log.start_ns == res.t0_ns


def test_imu_agrees_with_differentiated_ground_truth_within_the_noise_model(run):
    sc, _, log, msgs = run
    cfg = sc.robot.imu
    t_ns, R, p = _poses(msgs)
    imu = [m for m in msgs if isinstance(m, ImuSample)]
    assert np.array_equal([m.t_ns for m in imu], t_ns)
    gyro = np.array([m.gyro_B for m in imu])
    accel = np.array([m.accel_B for m in imu])
    h = np.median(np.diff(t_ns)) * 1e-9
    assert h == pytest.approx(1 / cfg.rate_hz)
    # 7-point stencils (error O(h^6)): angular rate = d/dt Log(R_k^T R(t)) at t_k, acceleration = p''
    k = np.arange(3, t_ns.size - 3)
    phi = {j: so3_log(np.swapaxes(R[k], 1, 2) @ R[k + j]) for j in (-3, -2, -1, 1, 2, 3)}
    w_fd = (-phi[-3] + 9 * phi[-2] - 45 * phi[-1] + 45 * phi[1] - 9 * phi[2] + phi[3]) / (60 * h)
    a_fd = (2 * p[k - 3] - 27 * p[k - 2] + 270 * p[k - 1] - 490 * p[k] + 270 * p[k + 1] - 27 * p[k + 2]
            + 2 * p[k + 3]) / (180 * h * h)
    f_fd = np.einsum("nji,nj->ni", R[k], a_fd - np.array([0.0, 0.0, -9.80665]))
    # where the centreline's curvature jumps (elbow ends) the true turn rate steps: no finite
    # difference resolves a step, so leave out 5 cm around those chainages (found from the geometry)
    world = PipeWorld.from_scenario(scenario_from_toml(log.text("/sim/scenario"), "log"))
    grid = np.linspace(0.0, world.length_m, 200_001)
    edges = grid[1:][np.diff(world.curvature(grid)) != 0]
    s_k, _, _ = world.pipe_coords(p[k])
    smooth = np.min(np.abs(s_k[:, None] - edges[None, :]), axis=1) > 0.05
    assert edges.size == 2 and smooth.mean() > 0.95
    k, w_fd, f_fd = k[smooth], w_fd[smooth], f_fd[smooth]

    truth = json.loads(_texts(log, "/ground_truth/imu")[0])
    bias = [json.loads(s) for s in _texts(log, "/ground_truth/imu_bias")]
    tb = np.concatenate([b["t_ns"] for b in bias])
    bg = np.concatenate([b["gyro_bias_B"] for b in bias])
    ba = np.concatenate([b["accel_bias_B"] for b in bias])
    bg_k = np.stack([np.interp(t_ns[k], tb, bg[:, i]) for i in range(3)], axis=1)
    ba_k = np.stack([np.interp(t_ns[k], tb, ba[:, i]) for i in range(3)], axis=1)

    r_g = gyro[k] - w_fd @ np.array(truth["gyro_C"]).T - bg_k
    r_a = accel[k] - f_fd @ np.array(truth["accel_C"]).T - ba_k
    sg = cfg.gyro_noise_density_rad_s_sqrt_hz * np.sqrt(cfg.rate_hz)
    sa = cfg.accel_noise_density_m_s2_sqrt_hz * np.sqrt(cfg.rate_hz)
    n = r_g.size
    band = 5 * np.sqrt(2.0 / n)  # 5 sigma of the chi-square / n statistic
    assert abs(np.sum((r_g / sg) ** 2) / n - 1) < band + 0.02  # + quantisation and 10 Hz bias sampling
    assert abs(np.sum((r_a / sa) ** 2) / n - 1) < band + 0.02
    assert np.all(np.abs(r_g.mean(axis=0)) < 5 * sg / np.sqrt(k.size))
    assert np.all(np.abs(r_a.mean(axis=0)) < 5 * sa / np.sqrt(k.size))
    # the motion is rich enough for this to mean something: turning in the elbow, vibrating
    assert np.max(np.abs(w_fd[:, 2])) > 0.3 and np.std(f_fd[:, 2]) > 3 * sa
    # and without the sensor errors the residuals are far off (the errors are really simulated)
    assert np.sum(((accel[k] - f_fd) / sa) ** 2) / n > 1 + 10 * band
    assert np.max(np.abs((gyro[k] - w_fd).mean(axis=0))) > 10 * sg / np.sqrt(k.size)


def _encoder_distance(msgs, enc):
    frames = [m for m in msgs if isinstance(m, CanFrame) and not m.is_error and m.arbitration_id == enc.cob_id]
    t = np.array([f.t_ns for f in frames], dtype=np.int64)
    nb = enc.bits // 8
    raw = np.array(
        [int.from_bytes(f.data[enc.byte_offset : enc.byte_offset + nb], "little") for f in frames], dtype=np.int64
    )
    m = 1 << enc.bits
    d = (np.diff(raw) + m // 2) % m - m // 2
    ticks = np.concatenate([[0], np.cumsum(d)])
    return t, enc.direction * (raw[0] - enc.sim.initial_ticks + ticks) * enc.metres_per_tick


def _forward_path(t_ns, R, p):
    """Distance rolled along the body's x axis, and the path length, from the logged poses."""
    dp = np.diff(p, axis=0)
    x_mid = R[:-1, :, 0] + R[1:, :, 0]
    x_mid /= np.linalg.norm(x_mid, axis=1, keepdims=True)
    fwd = np.concatenate([[0.0], np.cumsum(np.einsum("ni,ni->n", dp, x_mid))])
    length = np.concatenate([[0.0], np.cumsum(np.linalg.norm(dp, axis=1))])
    return fwd, length


def test_encoder_distance_matches_the_true_path_within_scale(run):
    sc, _, _, msgs = run
    enc = sc.robot.encoders[0]
    t_enc, d_enc = _encoder_distance(msgs, enc)
    t_ns, R, p = _poses(msgs)
    fwd, length = _forward_path(t_ns, R, p)
    fwd_at = np.interp(t_enc, t_ns, fwd)
    true_mpt = enc.metres_per_tick * (1 + enc.sim.scale_error)
    # the decoded count, with the true scale, is the rolled distance to a tick (+ 1 mm of pose sampling)
    assert np.max(np.abs(d_enc * (1 + enc.sim.scale_error) - fwd_at)) < true_mpt + 1e-3
    assert length[-1] > 5.0  # it drove through the elbow
    # against the path length: within the configured scale error (1 %) and the 3 cm axis offset's share
    err = d_enc[-1] - np.interp(t_enc[-1], t_ns, length)
    assert abs(err) < abs(enc.sim.scale_error) * length[-1] + 0.02
    assert abs(err) > 0.5 * abs(enc.sim.scale_error) * length[-1]  # the scale error is really there
    assert len(t_enc) == pytest.approx(DURATION * enc.rate_hz * (1 - enc.sim.frame_drop_probability), rel=0.04)


def test_encoder_slip_stays_within_the_configured_slip(tmp_path):
    sc = _scenario(slip=40.0)  # ~ 3 bursts over the run
    enc = sc.robot.encoders[0]
    simulate(sc, tmp_path / "log", duration_s=DURATION, sensors=("can",), seed=4, progress=False)
    msgs = list(open_log(tmp_path / "log").messages())
    t_enc, d_enc = _encoder_distance(msgs, enc)
    t_ns, R, p = _poses(msgs)
    fwd, _ = _forward_path(t_ns, R, p)
    excess = d_enc * (1 + enc.sim.scale_error) - np.interp(t_enc, t_ns, fwd)
    tick = enc.metres_per_tick * (1 + enc.sim.scale_error)
    assert excess.min() > -tick - 1e-3  # slip only adds wheel turns
    assert excess[-1] > 0.02  # bursts happened
    assert excess[-1] < enc.sim.slip_fraction * fwd[-1]
    # the wheel runs at most (1 + slip_fraction) times the true speed
    rate = np.diff(excess) / np.maximum(np.diff(np.interp(t_enc, t_ns, fwd)), 1e-9)
    moving = np.diff(np.interp(t_enc, t_ns, fwd)) > 0.003
    assert np.all(rate[moving] < enc.sim.slip_fraction + 0.3)


def _enu(lat, lon, h, lat0, lon0, h0):
    a, f = 6378137.0, 1 / 298.257223563
    e2 = f * (2 - f)

    def ecef(la, lo, hh):
        la, lo = np.radians(la), np.radians(lo)
        N = a / np.sqrt(1 - e2 * np.sin(la) ** 2)
        return np.array(
            [(N + hh) * np.cos(la) * np.cos(lo), (N + hh) * np.cos(la) * np.sin(lo), (N * (1 - e2) + hh) * np.sin(la)]
        )

    d = ecef(lat, lon, h) - ecef(lat0, lon0, h0)
    la, lo = np.radians(lat0), np.radians(lon0)
    E = np.array([-np.sin(lo), np.cos(lo), 0])
    Nn = np.array([-np.sin(la) * np.cos(lo), -np.sin(la) * np.sin(lo), np.cos(la)])
    U = np.array([np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)])
    return np.array([d @ E, d @ Nn, d @ U])


def test_gps_markers_convert_back_to_the_true_positions(run):
    sc, res, log, msgs = run
    fixes = [m for m in msgs if isinstance(m, GpsFix)]
    assert [f.label for f in fixes] == ["entry", "marker"]
    world = PipeWorld.from_scenario(scenario_from_toml(log.text("/sim/scenario"), "log"))
    geo = sc.environment.georef
    sig = np.array([sc.robot.gps.horizontal_sigma_m] * 2 + [sc.robot.gps.vertical_sigma_m])
    c_marker, _ = world.centreline(np.array([5.0]))
    for f, truth in zip(fixes, (np.zeros(3), c_marker[0])):
        enu = _enu(f.latitude_deg, f.longitude_deg, f.altitude_m, geo.latitude_deg, geo.longitude_deg, geo.altitude_m)
        assert np.all(np.abs(enu - truth) < 4.5 * sig)
        assert np.allclose(f.position_covariance, np.diag(sig**2))
    gt = [json.loads(s) for s in _texts(log, "/ground_truth/gps")]
    assert np.allclose(gt[1]["p_W"], c_marker[0], atol=1e-9)
    # the marker's fix is taken when the crawler passes chainage 5 m (GT poses projected on the axis)
    t_ns, _, p = _poses(msgs)
    s, _, _ = world.pipe_coords(p)
    t_cross = t_ns[np.flatnonzero(s >= 5.0)[0]]
    assert abs(fixes[1].t_ns - t_cross) <= 2 * 5_000_000
    # the marker lies past the elbow (W = ENU): 3 m at azimuth 30 deg, a 90 deg left bend of radius
    # 1.5 D, then 1.282 m at azimuth 300 deg
    az0, az1, rb = np.radians(30), np.radians(300), 1.5 * 0.3048
    t0, n0 = np.array([np.sin(az0), np.cos(az0), 0]), np.array([-np.cos(az0), np.sin(az0), 0])
    expect = 3 * t0 + rb * (t0 + n0) + (5.0 - 3.0 - rb * np.pi / 2) * np.array([np.sin(az1), np.cos(az1), 0])
    assert np.allclose(c_marker[0], expect, atol=1e-6)


def _raw(path):
    log = open_log(path)
    return [(topic, t, bytes(data)) for topic, _, t, data in log.raw()]


def test_same_seed_same_log_and_sensors_independent(tmp_path):
    sc = _scenario(slip=20.0)
    simulate(sc, tmp_path / "a", duration_s=4.0, sensors=("imu", "can", "gps"), seed=9, progress=False)
    simulate(sc, tmp_path / "b", duration_s=4.0, sensors=("imu", "can", "gps"), seed=9, progress=False)
    simulate(sc, tmp_path / "c", duration_s=4.0, sensors=("imu",), seed=9, progress=False)
    simulate(sc, tmp_path / "d", duration_s=4.0, sensors=("imu",), seed=10, progress=False)
    a, b, c, d = (_raw(tmp_path / x) for x in "abcd")
    assert a == b
    imu = lambda log: [m for m in log if m[0] == "/imu/data"]  # noqa: E731
    assert imu(a) == imu(c)  # leaving CAN and GPS out does not change the IMU
    assert imu(c) != imu(d)
    gt = lambda log: [m for m in log if m[0] == "/ground_truth/pose"]  # noqa: E731
    assert gt(a) == gt(c) and gt(c) != gt(d)


def test_sensor_selection_errors():
    assert parse_sensors("lidar, imu") == ("imu", "lidar")
    assert parse_sensors(ALL_SENSORS) == ALL_SENSORS
    with pytest.raises(Exception, match=r"unknown sensor\(s\) 'radar'; valid: imu,can,camera,lidar,gps"):
        parse_sensors("imu,radar")
