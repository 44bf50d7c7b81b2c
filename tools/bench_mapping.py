"""Per-stage cost of the geometry front-ends in mapping/ on simulator frames and scans.

    python tools/bench_mapping.py [--scenario straight-12in] [--frames 20] [--t0 8]

Renders consecutive camera frames (pipeodo.services.sim.camera_render) and LiDAR scans (rays of the
LiDAR grid cast into the simulator's PipeWorld with the configured range noise) along the
true trajectory, then times each stage on one core. Prints rows for BENCHMARKS.md: machine,
date, stage, median CPU time per call (process time, single-threaded OpenCV and numba, so
other users of the shared machine count less) and the real-time factor at the sensor's
configured rate (period / cost), then the factor of all front-ends together, plus accuracy
figures that come for free (ring diameter against the nominal, visual speed against truth).
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="straight-12in")
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--t0", type=float, default=8.0)
    a = ap.parse_args(argv)

    import cv2

    cv2.setNumThreads(1)
    from mapping.circle_fit import fit_ring
    from mapping.cylinder_fit import fit_cylinder
    from mapping.icp import IcpOdometry
    from mapping.image_quality import measure
    from mapping.klt import KltTracker
    from mapping.ring_extract import extract_ring
    from mapping.ring_triangulate import LaserPlane, triangulate_ring
    from mapping.visual_velocity import WallCylinder, estimate_body_velocity
    from pipeodo.core.camera import FisheyeCamera
    from pipeodo.core.lie import se3_inverse
    from pipeodo.services.sim.camera_render import CameraRenderer
    from pipeodo.services.sim.motion import simulate_motion
    from pipeodo.services.sim.scenario import load_scenario
    from pipeodo.services.sim.world import PipeWorld

    sc = load_scenario(a.scenario)
    world = PipeWorld.from_scenario(sc)
    robot = sc.robot
    cam_rate, lidar_rate = robot.camera.rate_hz, robot.lidar.rate_hz
    truth = simulate_motion(sc, world, duration_s=a.t0 + a.frames / cam_rate + 2.0)
    cam = FisheyeCamera.from_config(robot.camera)
    rend = CameraRenderer(world, robot)
    plane = LaserPlane.from_config(robot.laser)
    T_BC = robot.camera.T_BC.matrix()
    T_BL = robot.lidar.T_BL.matrix()
    L = robot.lidar
    az = np.radians(np.linspace(-L.fov_h_deg / 2, L.fov_h_deg / 2, L.cols))
    el = np.radians(np.linspace(-L.fov_v_deg / 2, L.fov_v_deg / 2, L.rows))
    A, E = np.meshgrid(az, el)
    rays_L = np.stack([np.tan(A), np.tan(E), np.ones_like(A)], -1).reshape(-1, 3)
    rays_L /= np.linalg.norm(rays_L, axis=1, keepdims=True)
    rng = np.random.default_rng(0)

    def scan(t):
        T_WL = truth.pose_at(t) @ T_BL
        h = world.raycast(T_WL[:3, 3], rays_L @ T_WL[:3, :3].T)
        ok = (h.surface > 0) & (h.range_m < L.range_max_m)
        return rays_L[ok] * (h.range_m[ok] + rng.normal(0, L.range_noise_m, ok.sum()))[:, None]

    n = a.frames
    ts = a.t0 + np.arange(n + 1) / cam_rate
    prof = [rend.render(t, truth.pose_at(t), "profile") for t in ts[:n]]
    vis = [rend.render(t, truth.pose_at(t), "visual") for t in ts]
    n_scans = max(3, int(n * lidar_rate / cam_rate))
    tl = a.t0 + np.arange(n_scans) / lidar_rate
    scans = [scan(t) for t in tl]

    cost: dict[str, float] = {}
    # warm-up (numba compile / caches), not timed
    fit_cylinder(scans[0])
    rp = extract_ring(prof[0], (cam.cx, cam.cy))
    fit_ring(triangulate_ring(rp.uv, cam, plane, T_BC).plane_xy)

    def per_frame(fn, items):
        out, t = [], []
        for it in items:
            t0 = time.process_time()  # CPU time of this process: the machine is shared
            out.append(fn(it))
            t.append(time.process_time() - t0)
        return out, float(np.median(t))

    rings_px, cost["ring extraction (profile frame)"] = per_frame(lambda im: extract_ring(im, (cam.cx, cam.cy)), prof)
    rings, cost["ring triangulation"] = per_frame(lambda r: triangulate_ring(r.uv, cam, plane, T_BC), rings_px)
    fits, cost["ring circle+ellipse fit"] = per_frame(lambda r: fit_ring(r.plane_xy, robot.laser.stripe_sigma_m), rings)
    trk = KltTracker()
    trk.step(vis[0])
    pairs, cost["KLT (Shi-Tomasi + pyramidal LK, FB check)"] = per_frame(trk.step, vis[1:])
    _, cost["image quality (contrast, sharpness)"] = per_frame(measure, vis[1:])

    speeds = []

    def vv(k):
        t0, t1 = ts[k], ts[k + 1]
        T0, T1 = truth.pose_at(t0), truth.pose_at(t1)
        s = float(truth.chainage_at(t0))
        p_c, R_WP = world.centreline(s)
        T_BW = se3_inverse(T0)
        f = fits[k]
        radius = f.diameter_m / 2 if f is not None else float(world.nominal_diameter(s)) / 2
        wall = WallCylinder.make(T_BW[:3, :3] @ p_c + T_BW[:3, 3], T_BW[:3, :3] @ R_WP[:, 0], radius)
        T01 = se3_inverse(T0) @ T1
        r = estimate_body_velocity(pairs[k].uv0, pairs[k].uv1, t1 - t0, cam, wall, T_BC, T01[:3, :3])
        if r is not None:
            speeds.append((np.linalg.norm(r.v_B), np.linalg.norm(T01[:3, 3]) / (t1 - t0)))
        return r

    _, cost["visual velocity (RANSAC + GN)"] = per_frame(vv, range(n))
    cyl, cost["LiDAR cylinder fit (crop, voxel, LO-RANSAC, LS)"] = per_frame(fit_cylinder, scans)
    icp = IcpOdometry()
    icp.register(scans[0])
    prev = [truth.pose_at(t) @ T_BL for t in tl]
    preds = [se3_inverse(prev[k]) @ prev[k + 1] for k in range(len(scans) - 1)]
    it = iter(preds)
    incs, cost["KISS-ICP increment + covariance"] = per_frame(lambda s: icp.register(s, next(it)), scans[1:])

    machine = f"{platform.machine()} {platform.system()} (shared, 2 cores)"
    date = datetime.date.today().isoformat()
    rates = {
        "ring extraction (profile frame)": cam_rate,
        "ring triangulation": cam_rate,
        "ring circle+ellipse fit": cam_rate,
        "KLT (Shi-Tomasi + pyramidal LK, FB check)": cam_rate,
        "image quality (contrast, sharpness)": cam_rate,
        "visual velocity (RANSAC + GN)": cam_rate,
        "LiDAR cylinder fit (crop, voxel, LO-RANSAC, LS)": lidar_rate,
        "KISS-ICP increment + covariance": lidar_rate,
    }
    print("| machine | date | benchmark | figure |")
    print("|---|---|---|---|")
    for k, c in cost.items():
        print(
            f"| {machine} | {date} | mapping: {k} at {rates[k]:.0f} Hz, "
            f"{a.scenario} | {c * 1e3:.2f} ms/call, {1.0 / (rates[k] * c):.0f}x "
            "real time |"
        )
    load = sum(rates[k] * c for k, c in cost.items())
    print(
        f"| {machine} | {date} | mapping: all front-ends together (camera "
        f"{cam_rate:.0f} Hz pairs, LiDAR {lidar_rate:.0f} Hz), {a.scenario} | "
        f"{1.0 / load:.1f}x real time on one core |"
    )
    D = np.array([f.diameter_m for f in fits if f is not None])
    nominal = float(world.nominal_diameter(float(truth.chainage_at(a.t0))))
    print(
        f"| {machine} | {date} | mapping: ring diameter over {len(D)} profile "
        f"frames, {a.scenario} | mean error {np.mean(D - nominal) * 1e3:+.3f} "
        f"mm, max {np.max(np.abs(D - nominal)) * 1e3:.3f} mm (nominal "
        f"{nominal * 1e3:.1f} mm) |"
    )
    if speeds:
        sp = np.array(speeds)
        rel = np.abs(sp[:, 0] - sp[:, 1]) / np.maximum(sp[:, 1], 1e-9)
        print(
            f"| {machine} | {date} | mapping: visual speed vs truth over {len(sp)} "
            f"frame pairs (true wall axis, ring radius), {a.scenario} | median "
            f"{np.median(rel) * 100:.2f} %, max {rel.max() * 100:.2f} % |"
        )
    R = np.array([c.regularity for c in cyl if c is not None])
    print(
        f"| {machine} | {date} | mapping: cylindrical regularity R over "
        f"{len(R)} scans, {a.scenario} | min {R.min():.2f}, median "
        f"{np.median(R):.2f} |"
    )
    degen = np.mean([len(i.degenerate) > 0 for i in incs])
    print(
        f"| {machine} | {date} | mapping: ICP increments with a degenerate "
        f"(axial) direction, {a.scenario} | {degen * 100:.0f} % |"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
