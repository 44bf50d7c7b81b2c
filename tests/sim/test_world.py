"""PipeWorld geometry and the ray caster, checked against closed-form geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeodo.services.sim.scenario import load_scenario, scenario_from_toml
from pipeodo.services.sim.world import PipeWorld

STRAIGHT = """
name = "s"
[environment]
diameter_m = 0.3048
slope_deg = 5.0
[environment.georef]
azimuth_deg = 40.0
[[environment.segments]]
kind = "straight"
length_m = 20.0
"""

ELBOW = """
name = "e"
[environment]
diameter_m = 0.3048
[[environment.segments]]
kind = "straight"
length_m = 2.0
[[environment.segments]]
kind = "elbow"
angle_deg = 90.0
bend_radius_D = 1.5
plane_deg = 30.0
[[environment.segments]]
kind = "straight"
length_m = 2.0
"""


def _world(text):
    return PipeWorld.from_environment(scenario_from_toml(text, "t").environment)


def _random_dirs(rng, n):
    d = rng.normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def test_straight_pipe_hits_match_the_closed_form():
    w = _world(STRAIGHT)
    rng = np.random.default_rng(1)
    c, R = w.centreline(np.array([8.0]))
    t_hat, y_hat, z_hat = R[0][:, 0], R[0][:, 1], R[0][:, 2]
    r = 0.1524
    for _ in range(5):
        o = c[0] + rng.uniform(-3, 3) * t_hat + rng.uniform(-0.1, 0.1) * y_hat + rng.uniform(-0.1, 0.1) * z_hat
        d = _random_dirs(rng, 4000)
        h = w.raycast(o, d)
        # closed form: |w_perp + t d_perp| = r
        wv = o - c[0]
        wp = wv - (wv @ t_hat) * t_hat
        dp = d - (d @ t_hat)[:, None] * t_hat
        a = np.sum(dp * dp, 1)
        b = 2 * dp @ wp
        cc = wp @ wp - r * r
        t_exact = (-b + np.sqrt(b * b - 4 * a * cc)) / (2 * a)
        s_exact = (o - c[0]) @ t_hat + 8.0 + t_exact * (d @ t_hat)
        inside = (s_exact > 0.01) & (s_exact < 19.99)
        assert np.all(h.surface[inside] == 1)
        assert np.all(h.surface[s_exact > 20.01] == 0)
        assert np.max(np.abs(h.range_m[inside] - t_exact[inside])) < 1e-5
        # the normal of a cylinder is radial: cos = |d_perp . e_rho|
        P = o + d[inside] * t_exact[inside, None]
        e = (P - c[0]) - ((P - c[0]) @ t_hat)[:, None] * t_hat
        e /= np.linalg.norm(e, axis=1, keepdims=True)
        assert np.allclose(h.cos_incidence[inside], np.abs(np.sum(d[inside] * e, 1)), atol=1e-3)


def test_elbow_hits_lie_on_the_torus():
    w = _world(ELBOW)
    el = w.elbows[0]
    rb = el["bend_radius_m"]
    assert el["chainage_m"] == pytest.approx(2.0 + 0.5 * math.pi / 2 * rb)
    seg = w.seg[1]
    C, b = seg[24:27], seg[30:33]
    rng = np.random.default_rng(2)
    n_checked = 0
    for s0 in (2.1, 2.35, 2.6):
        c, R = w.centreline(np.array([s0]))
        o = c[0] + 0.05 * R[0][:, 1] - 0.04 * R[0][:, 2]
        d = _random_dirs(rng, 4000)
        h = w.raycast(o, d)
        P = o + d * h.range_m[:, None]
        on_arc = (h.surface == 1) & (h.s > 2.0 + 1e-3) & (h.s < w.seg[2, 0] - 1e-3)
        q = P[on_arc] - C
        zb = q @ b
        rad = np.linalg.norm(q - zb[:, None] * b, axis=1)
        tor = np.sqrt((rad - rb) ** 2 + zb**2)  # distance from the bend's centre circle
        assert np.max(np.abs(tor - 0.1524)) < 1e-5
        n_checked += on_arc.sum()
    assert n_checked > 3000


def test_hits_land_on_the_true_wall_with_defects():
    sc = load_scenario("gas-main-500ft")
    w = PipeWorld.from_scenario(sc)
    rng = np.random.default_rng(3)
    for s0 in (102.2, 102.5, 117.0):
        c, R = w.centreline(np.array([s0]))
        o = c[0] - 0.03 * R[0][:, 2]
        dirs = _random_dirs(rng, 5000)
        h = w.raycast(o, dirs)
        hit = h.surface == 1
        P = o + dirs[hit] * h.range_m[hit, None]
        s, rho, phi = w.pipe_coords(P)
        assert np.max(np.abs(rho - w.radius(s, phi))) < 1e-5
        assert np.allclose(s, h.s[hit]) and np.allclose(np.cos(phi), np.cos(h.phi[hit]))


def test_defect_and_ovality_radii():
    w = PipeWorld.from_scenario(load_scenario("gas-main-500ft"))
    r0 = 0.1524
    a = 1.5 / 200
    assert w.radius(50.0, 0.0) == pytest.approx(r0 * (1 + a))
    assert w.radius(50.0, math.pi / 2) == pytest.approx(r0 * (1 - a))
    # bump centre: 19 mm inward of the local (dislocated) wall
    bump = np.radians(-60.0)
    env = load_scenario("gas-main-500ft").environment
    no_bump = env.model_copy(update={"defects": [d for d in env.defects if d.kind != "bump"]})
    base = PipeWorld.from_environment(no_bump)
    assert base.radius(102.47, bump) - w.radius(102.47, bump) == pytest.approx(0.019, abs=1e-9)
    # dislocated section (round pipe): a circle 18 mm wider, its centre 4 mm toward phi = -90 deg
    from pipeodo.services.sim.scenario import Ovality

    rnd = PipeWorld.from_environment(no_bump.model_copy(update={"ovality": Ovality()}))
    phis = np.linspace(-np.pi, np.pi, 721)[:-1]
    p = rnd.wall_point(np.full_like(phis, 104.0), phis)
    c104, R104 = rnd.centreline(np.array([104.0]))
    yz = (p - c104[0]) @ R104[0][:, 1:]
    A = np.column_stack([2 * yz, np.ones(len(yz))])
    sol = np.linalg.lstsq(A, np.sum(yz**2, axis=1), rcond=None)[0]
    radius = math.sqrt(sol[2] + sol[0] ** 2 + sol[1] ** 2)
    assert sol[:2] == pytest.approx([0.0, -0.004], abs=1e-9)
    assert 2 * radius == pytest.approx(0.3048 + 0.018, abs=1e-9)
    assert rnd.radius(50.0, phis) == pytest.approx(0.1524)


def test_centreline_frames_and_pipe_coords_round_trip():
    w = PipeWorld.from_scenario(load_scenario("elbows-12in"))
    s = np.linspace(0.0, w.length_m, 50001)
    p, R = w.centreline(s)
    assert np.allclose(np.swapaxes(R, 1, 2) @ R, np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)
    ds = s[1] - s[0]
    tangent_fd = (p[2:] - p[:-2]) / (2 * ds)
    assert np.max(np.abs(tangent_fd - R[1:-1, :, 0])) < 2e-3  # 1e-3 of it at the kinks of curvature
    assert np.allclose(np.linalg.norm(np.diff(p, axis=0), axis=1), ds, rtol=1e-4)  # arc-length parametrised
    # entry: W is ENU, tangent along the azimuth, column 2 up
    az = math.radians(30.0)
    assert R[0, :, 0] == pytest.approx([math.sin(az), math.cos(az), 0.0])
    assert R[0, :, 2] == pytest.approx([0.0, 0.0, 1.0])
    rng = np.random.default_rng(4)
    ss = rng.uniform(0.1, w.length_m - 0.1, 2000)
    ph = rng.uniform(-np.pi, np.pi, 2000)
    pw = w.wall_point(ss, ph)
    s2, rho, ph2 = w.pipe_coords(pw)
    assert np.allclose(s2, ss, atol=1e-9)
    assert np.allclose(rho, 0.1524, atol=1e-9)
    assert np.allclose(np.angle(np.exp(1j * (ph2 - ph))), 0.0, atol=1e-9)


def test_elbow_chainages_are_bend_midpoints():
    w = PipeWorld.from_scenario(load_scenario("gas-main-500ft"))
    assert [round(e["chainage_m"], 3) for e in w.elbows] == [117.04]
    # the tangent turned by half the elbow angle at its chainage
    _, R = w.centreline(np.array([0.0, 117.04]))
    assert math.degrees(math.acos(R[0, :, 0] @ R[1, :, 0])) == pytest.approx(22.5, abs=1e-4)


def test_standing_water_surface():
    w = PipeWorld.from_scenario(load_scenario("stormwater-18in"))
    assert w.water_depth(16.0) == pytest.approx(0.03)
    assert w.water_depth(25.0) == 0.0
    c, R = w.centreline(np.array([16.0]))
    down = np.array([0.0, 0.0, -1.0])
    h = w.raycast(c[0], down[None, :])
    assert h.surface[0] == 2
    # invert of the (2 % oval) pipe below the axis, minus the water depth
    phi_inv = float(w.invert_angle(np.array([16.0]))[0])
    r_inv = w.radius(16.0, phi_inv)
    cos_slope = math.cos(math.radians(0.5))
    assert h.range_m[0] == pytest.approx((r_inv - 0.03) / cos_slope, abs=1e-4)
    assert h.cos_incidence[0] == pytest.approx(cos_slope, abs=1e-4)
    h = w.raycast(w.centreline(np.array([25.0]))[0][0], down[None, :])
    assert h.surface[0] == 1


def test_fog_by_chainage_and_time():
    w = PipeWorld.from_scenario(load_scenario("gas-main-500ft"))
    assert w.fog(0.0, 66.0) == pytest.approx((0.7, 4.0))
    assert w.fog(0.0, 10.0) == (0.0, 0.0)
    assert w.fog(0.0, 60.5)[0] == pytest.approx(0.35)  # half-way up the 1 m ramp
    sc = scenario_from_toml(STRAIGHT + "\n[[environment.fog]]\nt_start_s = 5\nt_end_s = 9\ncontrast_loss = 0.5\n", "f")
    wt = PipeWorld.from_environment(sc.environment)
    assert wt.fog(7.0)[0] == pytest.approx(0.5)
    assert wt.fog(2.0) == (0.0, 0.0)


def test_albedo_per_material_has_texture_where_expected():
    rng = np.random.default_rng(5)
    s = rng.uniform(1, 10, 20000)
    phi = rng.uniform(-np.pi, np.pi, 20000)
    std = {}
    for name in ("gas-main-500ft", "stormwater-18in", "duct-90"):
        w = PipeWorld.from_scenario(load_scenario(name))
        a = w.albedo(s, phi)
        assert a.shape == (20000, 3) and a.min() >= 0 and a.max() <= 1
        std[name] = float(a.mean(axis=1).std())
        # the texture wraps around the pipe without a seam
        e = 1e-6
        assert np.allclose(w.albedo(s[:100], np.pi - e), w.albedo(s[:100], -np.pi + e), atol=1e-3)
    assert std["duct-90"] < 0.5 * std["stormwater-18in"]
    w = PipeWorld.from_scenario(load_scenario("gas-main-500ft"))
    assert np.array_equal(w.albedo(s, phi), PipeWorld.from_scenario(load_scenario("gas-main-500ft")).albedo(s, phi))


REDUCER = """
name = "r"
[environment]
diameter_m = 0.3048
[[environment.segments]]
kind = "straight"
length_m = 3.0
[[environment.segments]]
kind = "reducer"
length_m = 0.5
diameter_m = 0.2032
[[environment.segments]]
kind = "straight"
length_m = 3.0
"""


def test_reducer_cone_and_hits():
    w = _world(REDUCER)
    assert w.radius(2.0, 0.3) == pytest.approx(0.1524)
    assert w.radius(3.25, 0.3) == pytest.approx(0.5 * (0.3048 + 0.2032) / 2)
    assert w.radius(5.0, 0.3) == pytest.approx(0.1016)
    c, R = w.centreline(np.array([2.6]))
    rng = np.random.default_rng(6)
    d = _random_dirs(rng, 5000)
    d[:, :] = d + 1.5 * R[0][:, 0]  # mostly forward, into the cone
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    h = w.raycast(c[0], d)
    hit = h.surface == 1
    P = c[0] + d[hit] * h.range_m[hit, None]
    s, rho, phi = w.pipe_coords(P)
    assert np.count_nonzero((s > 3.0) & (s < 3.5)) > 300
    assert np.max(np.abs(rho - w.radius(s, phi))) < 1e-5


def test_cracks_are_grooves_with_lips_and_dark_in_the_texture():
    w = PipeWorld.from_scenario(load_scenario("stormwater-18in"))
    phi = math.radians(30.0)  # the longitudinal crack at 17.0-18.2 m
    # references at the same angles before the crack (the pipe is 2 % oval)
    assert w.radius(17.5, phi) - w.radius(16.5, phi) == pytest.approx(0.002, abs=1e-9)  # groove: 2 mm outward
    lip = phi + 0.003 / 0.2286  # two half-widths beside it: the raised lip
    assert w.radius(16.5, lip) - w.radius(17.5, lip) == pytest.approx(0.004, abs=1e-5)
    a = w.albedo(np.array([17.5, 17.5]), np.array([phi, phi + 0.2])).mean(axis=1)
    assert a[0] < 0.4 * a[1]


@pytest.mark.parametrize("name, s_list", [("gas-main-500ft", (40.0, 102.2, 116.5, 117.1, 130.0)),
                                          ("stormwater-18in", (5.0, 13.0, 25.0)), ("elbows-12in", (9.0, 20.2, 40.9)),
                                          ("duct-90", (1.0, 2.0))])
def test_prismatic_shortcuts_agree_with_the_general_marcher(name, s_list):
    """Closed-form straight hits, sphere-traced bends and analytic normals (prismatic zones)
    give the same hits as the general marcher with every zone marked non-prismatic."""
    from pipeodo.services.sim import raycast as rc
    from pipeodo.services.sim.scenario import load_scenario

    w = PipeWorld.from_scenario(load_scenario(name))
    assert np.isfinite(w.zone_prism[:, 0]).any()
    rng = np.random.default_rng(5)
    d = rng.standard_normal((3000, 3))
    d[:, 0] = np.abs(d[:, 0]) * 3.0  # mostly forward, as the camera and LiDAR look
    for s0 in s_list:
        c, R = w.centreline(np.array([s0]))
        o = c[0] + R[0] @ np.array([0.0, 0.01, -0.02])
        D = np.ascontiguousarray((d / np.linalg.norm(d, axis=1, keepdims=True)) @ R[0].T)
        O = np.ascontiguousarray(np.broadcast_to(o, D.shape))
        out = []
        for zp in (w.zone_prism, np.full_like(w.zone_prism, np.nan)):
            n = len(D)
            res = [np.empty(n), np.empty(n), np.empty(n), np.empty(n, np.int8), np.empty(n), np.zeros(n, np.int32)]
            rc.cast_rays(O, D, w.seg, w.ov, w.dfx, w.wat, w.wramp, w.zone_s, w.zone_cap, w.zone_drin, zp,
                         w.sphere_kappa, w.length_m, 30.0, *res)
            out.append(res)
        (t1, s1, p1, f1, c1, _), (t2, s2, p2, f2, c2, _) = out
        assert np.array_equal(f1, f2)
        hit = f1 > 0
        assert hit.mean() > 0.9
        assert np.max(np.abs(t1[hit] - t2[hit])) < 1e-6
        assert np.max(np.abs(s1[hit] - s2[hit])) < 1e-6
        assert np.max(np.abs(c1[hit] - c2[hit])) < 1e-4
        wall = f1 == 1
        P = o + D[wall] * t1[wall, None]
        sh, rho, phi = w.pipe_coords(P)
        assert np.max(np.abs(rho - w.radius(sh, phi))) < 1e-6
