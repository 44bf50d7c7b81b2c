"""Ring-map accuracy against the simulator's true wall (rows for docs/profile.md).

    python tools/ring_map_accuracy.py LOG REPORT_DIR [--segment-m 3.6576]

LOG is a simulated log, REPORT_DIR a `pipeodo check LOG -o REPORT_DIR` output (its ring_map.ply,
and estimate/trajectory.tum when the check ran the estimator). The map is in the odometry frame
of the trajectory it was registered with; it is brought into the simulator's world frame

* by the first pose (estimate's first pose onto the truth's at the same time: the error a crew
  would see at the entry end, drift included), and
* by the best rigid fit of the map onto the true wall (Gauss-Newton on SE(3) over the
  point-to-surface distances, started from the first-pose alignment): the map's *shape* error,
  which is how mapping accuracy is usually reported (VILL-SLAM: 0.88 mm per point against a
  scanned reference).

``--segment-m L`` also fits every L-metre piece of chainage on its own (a pipe section: the local
shape error, which the trajectory's drift over the whole run does not enter) and reports the
distribution of the pieces' mean errors.
With `--ground-truth` checks (the map registered with the true trajectory) the frames coincide.
Prints the mean / median / p95 |point-to-surface| error and the mean signed error per alignment.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np


def surface_error(world, P: np.ndarray) -> np.ndarray:
    s, rho, phi = world.pipe_coords(P)
    return rho - world.radius(s, phi)


def axial_slide(world, P: np.ndarray, reach_m: float = 0.6, step_m: float = 0.005, n_sample: int = 20000) -> np.ndarray:
    """(3,) translation along the map's own axis (first principal direction) that minimises the
    mean squared surface error, by a grid search over +-reach_m. A feature (a joint's diameter
    step) that the estimate placed some decimetres off along the pipe is out of reach of the local
    least-squares fit below, which would tilt the section instead of sliding it."""
    rng = np.random.default_rng(0)
    Q = P[rng.choice(len(P), n_sample, replace=False)] if len(P) > n_sample else P
    X = Q - Q.mean(axis=0)
    axis = np.linalg.svd(X, full_matrices=False)[2][0]
    best, best_t = np.inf, 0.0
    for t in np.arange(-reach_m, reach_m + 0.5 * step_m, step_m):
        e = surface_error(world, Q + t * axis)
        cost = float(np.nanmean(e * e))
        if cost < best:
            best, best_t = cost, t
    return best_t * axis


def fit_rigid(world, P: np.ndarray, iterations: int = 20, h: float = 1e-6, slide: bool = True) -> np.ndarray:
    """4x4 T minimising sum e(T P)^2 (see :func:`_lm_rigid`); with ``slide``, the local fit is
    followed by the best slide along the pipe (:func:`axial_slide`) and fitted again: a feature
    that the estimate placed decimetres off along the pipe is out of reach of the local fit."""
    T = _lm_rigid(world, P, iterations, h)
    if slide:
        Q = P @ T[:3, :3].T + T[:3, 3]
        S = np.eye(4)
        S[:3, 3] = axial_slide(world, Q)
        T = S @ T
        Q = P @ T[:3, :3].T + T[:3, 3]
        T = _lm_rigid(world, Q, iterations, h) @ T
    return T


def _lm_rigid(world, P: np.ndarray, iterations: int = 20, h: float = 1e-6) -> np.ndarray:
    """Levenberg-Marquardt on SE(3) (left perturbation about the map's centroid, numerical
    Jacobian of the surface distance); a step is kept only if it lowers the cost, so a degenerate
    direction (axial slide, roll in a round pipe) cannot run away."""
    from pipeodo.core.lie import so3_exp

    c = P.mean(axis=0)

    def apply(T, X):
        return X @ T[:3, :3].T + T[:3, 3]

    def step_T(dx):
        R = so3_exp(dx[:3])
        S = np.eye(4)
        S[:3, :3], S[:3, 3] = R, c + dx[3:] - R @ c
        return S

    T = np.eye(4)
    e0 = surface_error(world, P)
    cost = float(e0 @ e0)
    lam = 1e-3
    for _ in range(iterations):
        Q = apply(T, P)
        J = np.empty((len(Q), 6))
        for k in range(6):
            d = np.zeros(6)
            d[k] = h
            J[:, k] = (surface_error(world, apply(step_T(d), Q)) - e0) / h
        H, g = J.T @ J, J.T @ e0
        improved = False
        for _ in range(8):
            dx = -np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-12), g)
            T_new = step_T(dx) @ T
            e_new = surface_error(world, apply(T_new, P))
            c_new = float(e_new @ e_new)
            if np.isfinite(c_new) and c_new < cost:
                T, e0, lam, improved = T_new, e_new, max(lam / 10, 1e-9), True
                done = cost - c_new < 1e-10 * cost
                cost = c_new
                break
            lam *= 10
        if not improved or done:
            break
    return T


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("log")
    ap.add_argument("report", type=Path)
    ap.add_argument(
        "--segment-m", type=float, default=None, help="also fit each piece of this much chainage on its own"
    )
    ap.add_argument(
        "--per-piece", action="store_true", help="with --segment-m: print each piece's chainage span and mean error"
    )
    a = ap.parse_args()

    from mapping.ring_map import read_ply
    from pipeodo.services.io import open_log
    from pipeodo.core.lie import quat_wxyz_to_R
    from pipeodo.services.sim.scenario import load_scenario
    from pipeodo.services.sim.world import PipeWorld
    from pipeodo.core.trajectory import read_tum
    from pipeodo.services.io.ground_truth import ground_truth_from_log

    log = open_log(a.log)
    with tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False) as f:
        f.write(log.text("/sim/scenario"))
    world = PipeWorld.from_scenario(load_scenario(f.name))
    ply = read_ply(a.report / "ring_map.ply")
    P = np.stack([ply["x"], ply["y"], ply["z"]], 1).astype(np.float64)
    rows = []
    est_path = a.report / "estimate" / "trajectory.tum"
    if est_path.exists():
        est, gt = read_tum(est_path), ground_truth_from_log(a.log)
        g = gt.interpolate(est.t_s[:1])
        T_gt, T_est = np.eye(4), np.eye(4)
        T_gt[:3, :3], T_gt[:3, 3] = quat_wxyz_to_R(g.quat_wxyz[0]), g.p_WB[0]
        T_est[:3, :3], T_est[:3, 3] = quat_wxyz_to_R(est.quat_wxyz[0]), est.p_WB[0]
        T0 = T_gt @ np.linalg.inv(T_est)
        P = P @ T0[:3, :3].T + T0[:3, 3]
        rows.append(("estimate, first pose", P))
    else:
        rows.append(("as registered (ground-truth trajectory)", P))
    T = fit_rigid(world, P)
    rows.append((rows[0][0] + " + rigid fit to the wall", P @ T[:3, :3].T + T[:3, 3]))
    print("| map | alignment | voxels | mean abs error | median | p95 | mean signed |")
    print("|---|---|---|---|---|---|---|")
    for name, Q in rows:
        e = surface_error(world, Q) * 1e3
        print(f"| {a.report.name} | {name} | {len(Q)} | {np.abs(e).mean():.3f} mm | {np.median(np.abs(e)):.3f} mm | "
              f"{np.percentile(np.abs(e), 95):.3f} mm | {e.mean():+.3f} mm |")
    if a.segment_m:
        ch = np.asarray(ply["chainage"], np.float64)
        P0 = rows[0][1]
        means = []
        abs_sum, n_sum = 0.0, 0
        for k in np.unique(np.floor((ch - ch.min()) / a.segment_m)):
            sel = np.floor((ch - ch.min()) / a.segment_m) == k
            if sel.sum() < 500:
                continue
            T = fit_rigid(world, P0[sel])
            e_abs = np.abs(surface_error(world, P0[sel] @ T[:3, :3].T + T[:3, 3]))
            means.append(e_abs.mean() * 1e3)
            abs_sum, n_sum = abs_sum + float(e_abs.sum()) * 1e3, n_sum + int(e_abs.size)
            if a.per_piece:
                print(
                    f"piece {ch[sel].min():8.2f} - {ch[sel].max():8.2f} m: "
                    f"{int(sel.sum()):7d} voxels, mean |error| {means[-1]:.3f} mm"
                )
        m = np.array(means)
        print(
            f"| {a.report.name} | each {a.segment_m:g} m of chainage fitted on its own ({m.size} pieces) | {len(P0)} | "
            f"{m.mean():.3f} mm (mean of the pieces; {abs_sum / max(n_sum, 1):.3f} "
            f"mm over their {n_sum} voxels) | {np.median(m):.3f} mm | "
            f"{np.percentile(m, 95):.3f} mm (p95 piece) | worst piece {m.max():.3f} mm |"
        )


if __name__ == "__main__":
    main()
