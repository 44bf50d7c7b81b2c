"""pipeodo.app.frontends on the simulator's own frames and scans: decimation, measurement objects
against the truth, factor selection, fog, the LiDAR -> body increment transform, the diameter report."""

import numpy as np
import pytest

from pipeodo.core.errors import ConfigError
from pipeodo.app.frontend_rates import FrontendRates
from pipeodo.app.frontends import FrontEnds
from pipeodo.app.lidar_increment import increment_to_body
from pipeodo.app.pipeline import ring_diameter_report
from pipeodo.core.lie import se3_inverse, so3_exp, so3_log
from pipeodo.core.types import BodyVelocity, CylinderAxisObservation, ImageFrame, PointCloud, RelativePose, RingProfile


@pytest.fixture(scope="module")
def sim():
    from pipeodo.services.sim.camera_render import CameraRenderer
    from pipeodo.services.sim.motion import simulate_motion
    from pipeodo.services.sim.scenario import load_scenario
    from pipeodo.services.sim.world import PipeWorld

    sc = load_scenario("straight-12in")
    world = PipeWorld.from_scenario(sc)
    truth = simulate_motion(sc, world, duration_s=12.0)
    return sc.robot, world, truth, CameraRenderer(world, sc.robot)


def _frame(rend, truth, t, kind):
    import cv2

    ok, buf = cv2.imencode(".jpg", rend.render(t, truth.pose_at(t), kind), [cv2.IMWRITE_JPEG_QUALITY, 85])
    return ImageFrame(t_ns=int(round(t * 1e9)), kind=kind, data=buf.tobytes())


def _scan(robot, world, truth, t, rng):
    L = robot.lidar
    az = np.radians(np.linspace(-L.fov_h_deg / 2, L.fov_h_deg / 2, L.cols))
    el = np.radians(np.linspace(-L.fov_v_deg / 2, L.fov_v_deg / 2, L.rows))
    A, E = np.meshgrid(az, el)
    rays = np.stack([np.tan(A), np.tan(E), np.ones_like(A)], -1).reshape(-1, 3)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    T_WL = truth.pose_at(t) @ L.T_BL.matrix()
    h = world.raycast(T_WL[:3, 3], rays @ T_WL[:3, :3].T)
    ok = (h.surface > 0) & (h.range_m < L.range_max_m)
    pts = rays[ok] * (h.range_m[ok] + rng.normal(0, L.range_noise_m, ok.sum()))[:, None]
    return PointCloud(t_ns=int(round(t * 1e9)), points_L=pts.astype(np.float32))


def _motion(truth):
    return lambda t0, t1: se3_inverse(truth.pose_at(t0 * 1e-9)) @ truth.pose_at(t1 * 1e-9)


def test_rates_parse():
    r = FrontendRates.parse("ring=5,lidar=0")
    assert (r.ring_hz, r.visual_hz, r.lidar_hz) == (5.0, FrontendRates().visual_hz, 0.0)
    with pytest.raises(
        ConfigError, match=r"--rates: 'camera=3' must look like ring=2, visual=5 or lidar=2 \(Hz, >= 0\)"
    ):
        FrontendRates.parse("camera=3")
    with pytest.raises(ConfigError, match="front-ends: unknown"):
        FrontEnds(__import__("pipeodo.core.config", fromlist=["x"]).RobotDescription(), enabled=("sonar",))


def test_camera_front_ends_give_ring_and_body_velocity(sim):
    robot, world, truth, rend = sim
    fe = FrontEnds(
        robot,
        rates=FrontendRates(ring_hz=2.0, visual_hz=2.0),
        enabled=("ring", "visual_velocity"),
        motion=_motion(truth),
    )
    dt = 1.0 / robot.camera.rate_hz
    out = []
    for t0 in (8.0, 8.5):
        # decimation: the 2nd profile frame 1/30 s later is skipped; a visual pair is two consecutive frames
        for t, kind in (
            (t0, "profile"),
            (t0 + dt, "profile"),
            (t0 + 0.5 * dt, "visual"),
            (t0 + 1.5 * dt, "visual"),
            (t0 + 2.5 * dt, "visual"),
        ):
            out += fe.process(_frame(rend, truth, t, kind))
    rings = [o for o in out if isinstance(o, RingProfile)]
    vels = [o for o in out if isinstance(o, BodyVelocity)]
    assert len(rings) == 2 and len(vels) == 2
    nominal = float(world.nominal_diameter(float(truth.chainage_at(8.0))))
    assert all(abs(r.diameter_m - nominal) < 1e-3 for r in rings)
    for v in vels:
        T01 = _motion(truth)(v.t0_ns, v.t1_ns)
        v_true = T01[:3, 3] / ((v.t1_ns - v.t0_ns) * 1e-9)
        assert v.t_ns == (v.t0_ns + v.t1_ns) // 2
        assert np.linalg.norm(v.v_B - v_true) < 0.1 * np.linalg.norm(v_true) + 5e-3
    assert fe.summary()["processed"] == {"ring": 2, "visual": 4, "lidar": 0}


def test_visual_velocity_pauses_in_a_bend(sim):
    """A body that turned 10 degrees in the last second is in an elbow: the ring's cylinder is not
    the wall there, so no visual velocity (counted), and it resumes once the turn is over."""
    from pipeodo.app.frontends import BEND_TURN_RAD, BEND_WINDOW_S

    robot, world, truth, rend = sim
    true_motion = _motion(truth)
    turning_until_ns = int(8.3e9)

    def motion(t0, t1):  # the truth, plus a 10-degree yaw over any window reaching back >= 1 s before 8.3 s
        T = true_motion(t0, t1)
        if t1 <= turning_until_ns and t1 - t0 >= BEND_WINDOW_S * 1e9 * 0.99:
            T = T.copy()
            T[:3, :3] = T[:3, :3] @ so3_exp([0.0, 0.0, np.radians(10.0)])
        return T

    assert np.radians(10.0) > BEND_TURN_RAD
    fe = FrontEnds(
        robot, rates=FrontendRates(ring_hz=2.0, visual_hz=2.0), enabled=("ring", "visual_velocity"), motion=motion
    )
    dt = 1.0 / robot.camera.rate_hz
    got = []
    for t0 in (8.0, 8.5):
        for t, kind in ((t0, "profile"), (t0 + 0.5 * dt, "visual"), (t0 + 1.5 * dt, "visual")):
            got += [(t0, o) for o in fe.process(_frame(rend, truth, t, kind)) if isinstance(o, BodyVelocity)]
    assert [t0 for t0, _ in got] == [8.5]
    assert fe.stats.failures.get("visual:in_bend") == 1


def test_fogged_camera_switches_visual_off_by_itself(sim):
    import cv2

    robot, world, truth, rend = sim

    def fog(img):
        f = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 4.0)
        return np.clip(0.1 * f + 0.9 * f.mean(), 0, 255).astype(np.uint8)

    fe = FrontEnds(
        robot,
        rates=FrontendRates(visual_hz=30.0),
        enabled=("visual_velocity",),
        motion=_motion(truth),
        image_filter=fog,
    )
    dt = 1.0 / robot.camera.rate_hz
    out = []
    for i in range(6):
        out += fe.process(_frame(rend, truth, 8.0 + i * dt, "visual"))
    assert out == []
    ivs = fe.summary()["selection"]["intervals"]
    assert len(ivs) == 1 and ivs[0]["factor"] == "visual_velocity" and ivs[0]["cause"].startswith("fog: contrast")
    assert fe.fog_intervals()[0]["end_s"] is None


def test_lidar_cylinder_where_regular_and_icp_where_forced(sim):
    robot, world, truth, rend = sim
    rng = np.random.default_rng(0)
    fe = FrontEnds(robot, rates=FrontendRates(lidar_hz=10.0), enabled=("cylinder_axis", "icp"), motion=_motion(truth))
    out = fe.process(_scan(robot, world, truth, 8.0, rng))
    assert len(out) == 1 and isinstance(out[0], CylinderAxisObservation)
    c = out[0]
    T = truth.pose_at(8.0)
    s = float(truth.chainage_at(8.0))
    p_c, R_WP = world.centreline(s)
    p_c, R_WP = np.asarray(p_c).reshape(3), np.asarray(R_WP).reshape(3, 3)
    a_true = T[:3, :3].T @ R_WP[:, 0]
    assert np.degrees(np.arccos(min(1.0, abs(a_true @ c.axis_B)))) < 0.5
    d = T[:3, :3].T @ (T[:3, 3] - p_c)
    o_true = d - (d @ a_true) * a_true
    assert np.linalg.norm(c.offset_B - o_true) < 5e-3
    assert c.regularity > 0.7 and c.origin_inside
    # force ICP (no regularity is enough): the first scan starts a chain, the next one is an increment
    fe2 = FrontEnds(
        robot,
        rates=FrontendRates(lidar_hz=10.0),
        enabled=("cylinder_axis", "icp"),
        motion=_motion(truth),
        regularity_on=1.01,
        regularity_off=1.01,
    )
    a = fe2.process(_scan(robot, world, truth, 8.0, rng))
    b = fe2.process(_scan(robot, world, truth, 8.2, rng))
    assert isinstance(a[0], RelativePose) and not a[0].converged
    inc = b[0]
    assert isinstance(inc, RelativePose) and inc.converged and inc.t0_ns == a[0].t_ns
    T_true = _motion(truth)(inc.t0_ns, inc.t_ns)
    assert np.linalg.norm(so3_log(T_true[:3, :3].T @ inc.T_B0B1[:3, :3])) < 5e-3
    assert np.linalg.norm((inc.T_B0B1[:3, 3] - T_true[:3, 3])[1:]) < 5e-3
    # straight pipe: the axial translation (x_B) is the least informed direction
    w, V = np.linalg.eigh(inc.information[3:, 3:])
    assert abs(V[0, 0]) > 0.9
    ivs = fe2.summary()["selection"]["intervals"]
    assert any(d["factor"] == "cylinder_axis" and d["cause"].startswith("regularity") for d in ivs)


def test_increment_to_body_maps_motion_and_information():
    rng = np.random.default_rng(1)
    T_BL = np.eye(4)
    T_BL[:3, :3] = so3_exp([1.2, -0.3, 0.4])
    T_BL[:3, 3] = [0.12, 0.0, 0.05]
    T_L = np.eye(4)
    T_L[:3, :3] = so3_exp([0.01, -0.02, 0.005])
    T_L[:3, 3] = [0.01, -0.004, 0.05]
    A = rng.normal(size=(6, 6))
    info_L = A @ A.T
    T_B, info_B, cov_B = increment_to_body(T_L, info_L, np.linalg.inv(info_L), T_BL)
    assert np.allclose(T_B, T_BL @ T_L @ se3_inverse(T_BL))
    # the same small error, expressed in L and in B, has the same Mahalanobis length
    xi_B = rng.normal(0, 1e-4, 6)
    Tb = T_B.copy()
    Tb[:3, :3] = T_B[:3, :3] @ so3_exp(xi_B[:3])
    Tb[:3, 3] += xi_B[3:]
    Tl = se3_inverse(T_BL) @ Tb @ T_BL
    xi_L = np.r_[so3_log(T_L[:3, :3].T @ Tl[:3, :3]), Tl[:3, 3] - T_L[:3, 3]]
    assert np.isclose(xi_B @ info_B @ xi_B, xi_L @ info_L @ xi_L, rtol=1e-4)
    assert np.allclose(np.linalg.inv(info_B), cov_B, rtol=1e-6, atol=1e-12)


def test_ring_report_says_18_inches_against_24_in_records():
    rings = [
        RingProfile(
            t_ns=i * 10**8,
            diameter_m=0.4572 + 1e-4 * np.sin(i),
            diameter_sigma_m=1e-4,
            min_diameter_m=0.457,
            max_diameter_m=0.458,
            centre_B=np.zeros(3),
            tilt_rad=0.0,
        )
        for i in range(50)
    ]
    rep = ring_diameter_report(rings, lambda t: t * 1e-9 * 0.2, nominal_m=0.6096, bin_m=0.5)
    assert rep["nominal_size_in"] == 18 and round(rep["records_in"]) == 24
    assert abs(rep["median_m"] - 0.4572) < 2e-4 and rep["mismatch_m"] < -0.15
    assert sum(r["n"] for r in rep["per_chainage"]) == 50 and rep["per_chainage"][0]["from_m"] == 0.0


def test_pipeline_with_all_sensors_reports_frontends(tmp_path):
    import json

    from pipeodo.app.pipeline import run_log
    from pipeodo.app.session import parse_sensors
    from pipeodo.services.sim.simulate import simulate

    assert parse_sensors("imu,can,camera,lidar,-icp") == {
        "imu",
        "encoder",
        "zupt",
        "nonholonomic",
        "straight_pipe",
        "gravity",
        "visual_velocity",
        "cylinder_axis",
    }
    simulate("straight-12in", tmp_path / "log", duration_s=3.5, sensors="imu,can,camera,lidar", progress=False)
    s = run_log(
        tmp_path / "log",
        tmp_path / "out",
        sensors="imu,can,camera,lidar",
        progress=False,
        write_bag=False,
        rates="ring=2,visual=2,lidar=2",
    )
    assert {"visual_velocity", "cylinder_axis", "icp"} <= set(s["sensors"])
    fe = s["frontends"]
    assert fe["outputs"]["ring"] >= 3 and fe["outputs"]["cylinder_axis"] >= 3
    assert s["fused"].get("cylinder_axis", 0) >= 1
    assert abs(s["ring_diameter"]["median_m"] - 0.3048) < 1e-3 and s["ring_diameter"]["nominal_size_in"] == 12
    assert s["refinement"] is None  # off by default (docs/perception.md)
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["frontends"]["selection"]["switches"] >= 1


def test_estimator_counts_window_refinements():
    from fusion.estimator import Estimator
    from fusion.synthetic import make_run
    from pipeodo.core.config import RobotDescription

    robot = RobotDescription()
    run = make_run(robot, 12.0, seed=2)
    est = Estimator(
        robot,
        sensors={"imu", "encoder", "nonholonomic", "visual_velocity"},
        refine_window=True,
        refine_budget_fraction=1.0,
    )
    for m in run.measurements():
        est.feed(m)
    est.flush()
    r = est.stats()["refinement"]
    assert r["refinements_done"] >= 1 and r["applied"] >= 1
    assert r["refinements_done"] + r["refinements_skipped"] + r["refinements_failed"] >= 3
    t, p, q = est.trajectory_arrays()
    assert np.isfinite(p).all()


def test_a_stale_chord_anchor_is_dropped_and_motion_is_not_asked_past_it():
    """After rings were lost for longer than CHORD_MAX_AGE_S (fog), the chord restarts from the
    next ring instead of asking the estimator for the motion since the old anchor (which a
    replay that forgets history cannot answer, so results depended on the memory policy)."""
    from mapping.visual_velocity import WallCylinder
    from pipeodo.core.config import RobotDescription
    from pipeodo.app.frontends import CHORD_MAX_AGE_S

    asked = []

    def motion(t0, t1):
        asked.append((t0, t1))
        T = np.eye(4)
        T[0, 3] = (t1 - t0) * 1e-9 * 0.2
        return T

    fe = FrontEnds(RobotDescription(), motion=motion, enabled=["ring"])
    wall = WallCylinder.make([0.25, 0.0, 0.03], [1.0, 0.0, 0.0], 0.1524)
    t0 = 10**9
    fe._wall_axis_by_chord(wall, t0)  # the anchor
    fe._wall_axis_by_chord(wall, t0 + int(0.5e9))  # 0.1 m on: a chord
    assert fe._chord_axis is not None and asked[-1] == (t0, t0 + int(0.5e9))
    late = t0 + int(0.5e9) + int((CHORD_MAX_AGE_S + 1.0) * 1e9)
    n = len(asked)
    out = fe._wall_axis_by_chord(wall, late)
    assert len(asked) == n  # no motion query across the gap
    assert fe._ring_anchor == (late, wall.point) and fe._chord_axis is None
    np.testing.assert_allclose(out.axis, wall.axis)
