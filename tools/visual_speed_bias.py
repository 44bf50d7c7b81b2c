"""Bias of the laser-scaled visual speed on the simulator's frames, against its ground truth.

Renders pairs of consecutive visual frames (1 / camera rate apart) along a scenario's motion,
JPEG-encodes them at the robot's quality, decodes them as the pipeline does (half-size grey,
JPEG DCT scaling), tracks them with the pipeline's KLT settings and estimates the body velocity
with the *true* wall cylinder, so only the image side (tracking, photometric model, patch
geometry) is measured. Prints a row per configuration for BENCHMARKS.md / docs/perception.md::

    python tools/visual_speed_bias.py elbows-12in --start 30 --end 60 --pairs 16

``--log LOG`` instead measures the pipeline's own front-end (:class:`pipeodo.app.frontends.FrontEnds`,
its rates, the laser-ring wall model) on a simulated log's frames between ``--start`` and ``--end``
(log seconds) against the log's ground truth, and once more with the true wall in place of the
ring's, so the wall model's share of the error shows::

    python tools/visual_speed_bias.py --log LOG.mcap --start 30 --end 90

Configurations: the pipeline's (affine photometric refinement + patch-mean correction), and the
older ones for comparison (gain + bias refinement; no patch-mean correction; LK alone).
"""

from __future__ import annotations

import argparse
import datetime
from pathlib import Path

import numpy as np
from benchmachine import cpu_model  # noqa: E402  (tools/ is on sys.path when run as a script)


def render_pairs(scenario: str, start: float, end: float, pairs: int, seed: int = 1):
    """[(jpeg0, jpeg1, wall_B0, T_B0B1, dt)] of consecutive visual frames at ``pairs`` times."""
    import cv2

    from mapping.visual_velocity import WallCylinder
    from pipeodo.core.lie import se3_inverse
    from pipeodo.services.sim.camera_render import CameraRenderer
    from pipeodo.services.sim.motion import simulate_motion
    from pipeodo.services.sim.scenario import load_scenario
    from pipeodo.services.sim.world import PipeWorld

    sc = load_scenario(scenario)
    world = PipeWorld.from_scenario(sc)
    truth = simulate_motion(sc, world, duration_s=end + 1.0)
    rend = CameraRenderer(world, sc.robot)
    dt = 1.0 / sc.robot.camera.rate_hz
    q = [cv2.IMWRITE_JPEG_QUALITY, int(sc.robot.camera.jpeg_quality)]
    rng = np.random.default_rng(seed)
    out = []
    for t in np.linspace(start, end, pairs):
        T0, T1 = truth.pose_at(t), truth.pose_at(t + dt)
        jpg = [
            cv2.imencode(".jpg", rend.render(float(tt), T, "visual", rng), q)[1] for tt, T in ((t, T0), (t + dt, T1))
        ]
        s = float(truth.chainage_at(t))
        p_c, R_WP = world.centreline(s)
        T_BW = se3_inverse(T0)
        wall = WallCylinder.make(
            T_BW[:3, :3] @ p_c + T_BW[:3, 3], T_BW[:3, :3] @ R_WP[:, 0], world.nominal_diameter(s) / 2
        )
        out.append((jpg[0], jpg[1], wall, se3_inverse(T0) @ T1, dt))
    return sc.robot, out


def speed_errors(
    robot, pairs, *, gradients: bool = True, patch_mean: bool = True, photometric: bool = True
) -> np.ndarray:
    """Relative error of the forward speed per pair (NaN where no estimate)."""
    import cv2

    import mapping.klt as klt
    from mapping.visual_velocity import estimate_body_velocity
    from pipeodo.core.camera import FisheyeCamera

    cam = FisheyeCamera.from_config(robot.camera)
    s = 0.5
    vcam = cam.scaled(s)
    T_BC = robot.camera.T_BC.matrix()
    params = klt.KltParams(
        max_corners=200, min_tracks=10**6, photometric_refine=photometric, refine_gradients=gradients
    )  # as pipeodo.app.frontends
    err = []
    for j0, j1, wall, T01, dt in pairs:
        g = [cv2.imdecode(j, cv2.IMREAD_REDUCED_GRAYSCALE_2) for j in (j0, j1)]
        trk = klt.KltTracker(params)
        trk.step(g[0])
        p = trk.step(g[1], detect=False)
        vv = estimate_body_velocity(p.uv0, p.uv1, dt, vcam, wall, T_BC, T01[:3, :3],
                                    patch_sigma_px=params.refine_sigma_px if patch_mean else 0.0)
        err.append(np.nan if vv is None else vv.v_B[0] / (T01[0, 3] / dt) - 1.0)
    return np.array(err)


def log_errors(path: str, start: float, end: float, true_wall: bool):
    """(relative forward-speed errors, wall axis errors rad) of the front-end on a log's frames."""
    import tempfile

    from mapping.visual_velocity import WallCylinder
    from pipeodo.app.frontend_rates import FrontendRates
    from pipeodo.app.frontends import FrontEnds
    from pipeodo.services.io import open_log
    from pipeodo.core.lie import quat_wxyz_to_R, se3_inverse
    from pipeodo.services.sim.scenario import load_scenario
    from pipeodo.services.sim.world import PipeWorld
    from pipeodo.services.io.ground_truth import ground_truth_from_log
    from pipeodo.core.types import BodyVelocity, ImageFrame

    log = open_log(path)
    gt = ground_truth_from_log(path)
    with tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False) as f:
        f.write(log.text("/sim/scenario"))
    world = PipeWorld.from_scenario(load_scenario(f.name))
    t0 = log.start_ns

    def pose(t_ns):
        g = gt.interpolate(np.array([t_ns * 1e-9]))
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = quat_wxyz_to_R(g.quat_wxyz[0]), g.p_WB[0]
        return T

    def motion(a, b):
        return se3_inverse(pose(a)) @ pose(b)

    fe = FrontEnds(log.robot, rates=FrontendRates(), enabled=("ring", "visual_velocity"), motion=motion)
    err, axis_err = [], []
    phi = np.linspace(0, 2 * np.pi, 36, endpoint=False)
    for m in log.messages(types=[ImageFrame], start_ns=t0 + int(start * 1e9), end_ns=t0 + int(end * 1e9)):
        if m.kind == "visual" and fe._pair_first is not None and fe.wall_B is not None:
            T_BW = se3_inverse(pose(fe._pair_first))
            s, _, _ = world.pipe_coords(se3_inverse(T_BW)[:3, 3])
            p_c, R_WP = world.centreline(s)
            wall = WallCylinder.make(
                T_BW[:3, :3] @ np.asarray(p_c).reshape(3) + T_BW[:3, 3],
                T_BW[:3, :3] @ np.asarray(R_WP).reshape(3, 3)[:, 0],
                float(np.mean(world.radius(np.full(phi.size, s), phi))),
            )
            axis_err.append(float(np.arccos(min(1.0, abs(fe.wall_B.axis @ wall.axis)))))
            if true_wall:
                fe.wall_B = wall
        for o in fe.process(m):
            if isinstance(o, BodyVelocity):
                T01 = motion(o.t0_ns, o.t1_ns)
                v = T01[0, 3] / ((o.t1_ns - o.t0_ns) * 1e-9)
                if v > 0.05:
                    err.append(o.v_B[0] / v - 1.0)
    return np.array(err), np.array(axis_err)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scenario", nargs="?", default="elbows-12in")
    ap.add_argument("--start", type=float, default=30.0)
    ap.add_argument("--end", type=float, default=60.0)
    ap.add_argument("--pairs", type=int, default=16)
    ap.add_argument("--log", default=None, help="measure the pipeline's front-end on this simulated log instead")
    args = ap.parse_args()
    day = datetime.date.today().isoformat()
    if args.log:
        print(
            "| machine | date | frames | wall model | pairs | speed error mean | median | std | wall axis error mean |"
        )
        print("|---|---|---|---|---|---|---|---|---|")
        for true_wall in (False, True):
            e, a = log_errors(args.log, args.start, args.end, true_wall)
            print(
                f"| {cpu_model()} | {day} | {Path(args.log).name} "
                f"{args.start:g}-{args.end:g} s | "
                f"{'true wall' if true_wall else 'laser ring (pipeline)'} | "
                f"{e.size} | {100 * e.mean():+.2f} % | {100 * np.median(e):+.2f} % | "
                f"{100 * e.std():.2f} % | {1e3 * a.mean():.1f} mrad |"
            )
        return
    robot, pairs = render_pairs(args.scenario, args.start, args.end, args.pairs)
    configs = [
        ("pipeline: affine photometric refinement + patch-mean correction", {}),
        ("affine photometric refinement, no patch-mean correction", {"patch_mean": False}),
        (
            "gain + bias refinement (the earlier model), no patch-mean correction",
            {"gradients": False, "patch_mean": False},
        ),
        ("LK alone", {"photometric": False, "patch_mean": False}),
    ]
    print("| machine | date | frames | configuration | speed error mean | median | std |")
    print("|---|---|---|---|---|---|---|")
    for name, kw in configs:
        e = speed_errors(robot, pairs, **kw)
        print(
            f"| {cpu_model()} | {day} | {args.scenario} {args.start:g}-{args.end:g} "
            f"s, {args.pairs} pairs, half-size JPEG | {name} | "
            f"{100 * np.nanmean(e):+.2f} % | {100 * np.nanmedian(e):+.2f} % | {100 * np.nanstd(e):.2f} % |"
        )


if __name__ == "__main__":
    main()
