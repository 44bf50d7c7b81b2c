"""Ablation of the perception front-ends, side by side per scenario (rows for BENCHMARKS.md).

    python tools/ablation.py LOG [LOG ...] [--configs all,fog,...] [--out DIR] [--jobs 2]

Each LOG (a simulated run log with IMU, CAN, camera and LiDAR; ``pipeodo simulate SC -o LOG``) is
replayed through ``pipeodo.app.pipeline.run_log`` once per configuration and evaluated against its
ground truth (``pipeodo.services.eval.evaluate``: drift_pct with the VILL-SLAM 10 m yaw+translation
alignment, ATE). Configurations:

* ``all``        imu, can, camera, lidar (cylinder axis / ICP by factor selection)
* ``fog``        all, with every camera frame fogged (veil + blur, see :func:`fog`): the image
                 quality monitor must switch the visual model off by itself
* ``-camera``, ``-lidar``, ``-cylinder``, ``-icp``, ``-can``: one front-end or sensor switched off
* ``imu+can``    the ES-UKF without perception (crawler constraints on)
* ``icp-only``   IMU + KISS-ICP increments only (no encoder, no cylinder, no straight-pipe
                 constraint): ICP cannot see the motion along a straight pipe's axis
Diameter: the laser ring's median against the scenario's true pipe diameter (world model) and
the records in the robot description.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np  # noqa: E402

CONFIGS = {
    "all": "imu,can,camera,lidar",
    "fog": "imu,can,camera,lidar",
    "-camera": "imu,can,lidar",
    "-lidar": "imu,can,camera",
    "-cylinder": "imu,can,camera,lidar,-cylinder_axis",
    "-icp": "imu,can,camera,lidar,-icp",
    "-can": "imu,camera,lidar",
    "imu+can": "imu,can",
    "icp-only": "imu,lidar,-cylinder_axis,-straight_pipe,-zupt",
}


def fog(img: np.ndarray, veil: float = 0.9, blur_sigma: float = 4.0) -> np.ndarray:
    """A dense fog on the lens: most of the light is a uniform veil, the rest blurred."""
    import cv2

    f = img.astype(np.float32)
    f = cv2.GaussianBlur(f, (0, 0), blur_sigma)
    f = (1.0 - veil) * f + veil * float(f.mean())
    return np.clip(f, 0, 255).astype(np.uint8)


def true_diameter(log_path: str) -> float | None:
    from pipeodo.services.io import open_log
    from pipeodo.services.sim.scenario import load_scenario
    from pipeodo.services.sim.world import PipeWorld

    with open_log(log_path) as lg:
        text = lg.text("/sim/scenario")
    if text is None:
        return None
    with tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False) as f:
        f.write(text)
        path = f.name
    try:
        sc = load_scenario(path)
        world = PipeWorld.from_scenario(sc)
        return float(np.median(world.nominal_diameter(np.linspace(0, world.length_m, 200))))
    finally:
        os.unlink(path)


def log_labels(logs: list[str]) -> dict[str, str]:
    """A distinct label per log: its name, or parent-name where names repeat (rosbag2 logs from
    ``pipeodo simulate SC -o DIR/log`` are all called "log"; their runs must not share a directory)."""
    names = [Path(lg).name for lg in logs]
    out = {}
    for lg, n in zip(logs, names):
        out[lg] = n if names.count(n) == 1 else f"{Path(lg).resolve().parent.name}-{n}"
    if len(set(out.values())) != len(out):
        out = {lg: f"{i}-{out[lg]}" for i, lg in enumerate(logs)}
    return out


def run_one(log_path: str, cfg: str, out_root: str, overrides: tuple = (), label: str | None = None) -> dict:
    from pipeodo.core.config import apply_overrides
    from pipeodo.services.eval import evaluate
    from pipeodo.services.io import open_log
    from pipeodo.app.pipeline import run_log
    from pipeodo.core.trajectory import read_tum
    from pipeodo.services.io.ground_truth import ground_truth_from_log

    label = label or Path(log_path).name
    out = Path(out_root) / (label + "_" + cfg.replace("+", "p").replace("-", "no_"))
    robot = None
    if overrides:
        with open_log(log_path) as lg:
            robot = apply_overrides(lg.robot, list(overrides))
    s = run_log(
        log_path,
        out,
        robot=robot,
        sensors=CONFIGS[cfg],
        progress=False,
        write_bag=False,
        image_filter=fog if cfg == "fog" else None,
    )
    gt = ground_truth_from_log(log_path)
    est = read_tum(out / "trajectory.tum")
    try:
        ev = evaluate(est, gt)
    except Exception as exc:  # e.g. a diverged estimate
        ev = {"drift_pct": float("nan"), "ate_rmse_m": float("nan"), "error": str(exc)}
    fe = s.get("frontends") or {}
    sel = (fe.get("selection") or {}).get("factors", {})
    return {
        "log": label,
        "config": cfg,
        "drift_pct": ev.get("drift_pct"),
        "ate_rmse_m": ev.get("ate_rmse_m"),
        "path_length_m": ev.get("path_length_m"),
        "duration_s": s["duration_s"],
        "cpu_rtf": s.get("cpu_realtime_factor"),
        "outputs": fe.get("outputs"),
        "off": {k: round(v["off_s"], 1) for k, v in sel.items()},
        "fog": fe.get("fog_intervals", [])[:3],
        "ring": s.get("ring_diameter"),
        "nis": {k: v["mean"] for k, v in s["nis"].items()},
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("logs", nargs="+")
    ap.add_argument("--configs", default=",".join(CONFIGS))
    ap.add_argument("--out", default=None)
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--json", default=None, help="also write all rows to this JSON file")
    ap.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        help="robot override for every run, e.g. encoders.0.distance_noise_m=6e-5",
    )
    a = ap.parse_args(argv)
    cfgs = [c for c in a.configs.split(",") if c]
    bad = [c for c in cfgs if c not in CONFIGS]
    if bad:
        print(f"unknown configuration(s) {bad}; valid: {list(CONFIGS)}", file=sys.stderr)
        return 2
    out_root = a.out or tempfile.mkdtemp(prefix="pipeodo_ablation_")
    labels = log_labels(a.logs)
    jobs = [(lg, c) for lg in a.logs for c in cfgs]
    if a.jobs > 1:
        with ProcessPoolExecutor(a.jobs) as ex:
            rows = list(
                ex.map(
                    run_one,
                    [j[0] for j in jobs],
                    [j[1] for j in jobs],
                    [out_root] * len(jobs),
                    [tuple(a.overrides)] * len(jobs),
                    [labels[j[0]] for j in jobs],
                )
            )
    else:
        rows = [run_one(lg, c, out_root, tuple(a.overrides), labels[lg]) for lg, c in jobs]
    machine = f"{platform.machine()} {platform.system()} (shared, 2 cores)"
    date = datetime.date.today().isoformat()
    if a.overrides:
        print(f"robot overrides: {', '.join(a.overrides)}")
    print(
        "| machine | date | log | configuration | drift_pct | ATE rmse m | "
        "path m | CPU real-time factor | front-end outputs | off (s) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        outs = ", ".join(f"{k} {v}" for k, v in (r["outputs"] or {}).items())
        off = ", ".join(f"{k} {v}" for k, v in r["off"].items())
        def f(v, fmt):
            return "n/a" if v is None or not np.isfinite(v) else format(v, fmt)

        print(
            f"| {machine} | {date} | {r['log']} ({r['duration_s']:.0f} s) | {r['config']} ({CONFIGS[r['config']]}) | "
            f"{f(r['drift_pct'], '.2f')} | {f(r['ate_rmse_m'], '.3f')} | "
            f"{f(r['path_length_m'], '.1f')} | {f(r['cpu_rtf'], '.1f')}x | {outs} | "
            f"{off} |"
        )
    for lg in a.logs:
        truth = true_diameter(lg)
        rr = [
            r
            for r in rows
            if r["log"] == labels[lg] and r["config"] == "all" and r["ring"] and r["ring"].get("n_rings")
        ]
        if rr and truth:
            rd = rr[0]["ring"]
            print(
                f"| {machine} | {date} | {labels[lg]} | laser ring diameter "
                f"({rd['n_rings']} rings) | median {rd['median_m'] * 1e3:.2f} mm, "
                f"truth {truth * 1e3:.2f} mm, error "
                f"{(rd['median_m'] - truth) * 1e3:+.2f} mm; reported "
                f"{rd['nominal_size_in']} in, records "
                f"{rd['records_in']:.0f} in |"
            )
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
