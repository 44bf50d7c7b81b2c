"""``pipeodo check LOG -o REPORT``: the field sanity check right after a run.

The options and the printing; the check itself is the library :mod:`pipeodo.app.check`
(``run_check`` returns a :class:`~pipeodo.app.check.result.CheckResult`, docs/profile.md).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from pipeodo.app.check.options import ESTIMATOR_SENSORS  # light: the engine is imported in the command
from pipeodo.core.units import M_PER_FT

SENSORS_HELP = (
    "Sensors the ES-UKF fuses for the trajectory (as pipeodo run --sensors). Default: the IMU and the speed sensors "
    f"the log has (CAN encoders if their frames decode, wheel odometry if its topic has messages; {ESTIMATOR_SENSORS} "
    "on a crawler log: a 10-minute log is checked in ~45 s); imu,can,camera,lidar takes ~85 s for a better estimate "
    "(gas-main drift 0.33 % against 0.56 %)."
)
STRIDE_HELP = (
    "Coarse pass: every N-th profiling frame (4 = a ring every ~2.7 cm at 0.2 m/s and 30 Hz), sooner after D/12 of "
    "travel, every 8 N-th at a stop."
)
ANCHOR_HELP = (
    "Register the ring map's rings across the pipe on an axis fitted over +-10 m of ring centres (takes the "
    "trajectory's lateral wander out; joint steps and elbows kept)."
)


def command(
    log_path: Annotated[
        Path, typer.Argument(metavar="LOG", help="Run log: rosbag2 directory, .mcap file or ROS 1 .bag.")
    ],
    out: Annotated[
        Path,
        typer.Option("--out", "-o", help="Report directory to create (summary.json, report.html, PLY, CSV, GeoJSON)."),
    ],
    robot_path: Annotated[
        Path | None,
        typer.Option("--robot", "-c", help="Robot TOML for a foreign bag (topics, extrinsics, nominal diameter)."),
    ] = None,
    trajectory: Annotated[
        Path | None, typer.Option("--trajectory", help="Use this TUM trajectory instead of running the estimator.")
    ] = None,
    ground_truth: Annotated[
        bool, typer.Option("--ground-truth", help="Simulated logs: use /ground_truth/pose as the trajectory.")
    ] = False,
    sensors: Annotated[str | None, typer.Option("--sensors", help=SENSORS_HELP)] = None,
    ring_stride: Annotated[int, typer.Option(min=1, help=STRIDE_HELP)] = 4,
    refine: Annotated[
        bool, typer.Option(help="Full-rate second pass around the defects found by the coarse pass (coarse-to-fine).")
    ] = True,
    voxel_mm: Annotated[float, typer.Option(help="Ring-map voxel edge, mm.")] = 5.0,
    anchor_map: Annotated[bool, typer.Option(help=ANCHOR_HELP)] = True,
    start_chainage_m: Annotated[
        float | None,
        typer.Option(help="Chainage of the start of the run, m (default: the simulated scenario's, else 0)."),
    ] = None,
    progress: Annotated[bool, typer.Option(help="Show progress bars.")] = True,
) -> None:
    """Check a run: sensor verdicts, distance, diameter against records, elbows, defects, map."""
    from rich.console import Console

    from pipeodo.app.check.engine import run_check
    from pipeodo.app.check.options import CheckOptions
    from pipeodo.app.check.result import summary_dict
    from pipeodo.core.config import load_robot

    from pipeodo.app.extrinsics import robot_for_log
    from pipeodo.services.io import open_log

    # the robot: -c or the log's own, with extrinsics from /tf_static where it gives none
    with open_log(log_path, load_robot(robot_path) if robot_path is not None else None) as lg:
        robot = robot_for_log(lg)
    opts = CheckOptions(
        trajectory=trajectory,
        ground_truth=ground_truth,
        sensors=sensors,
        ring_stride=ring_stride,
        refine=refine,
        voxel_m=voxel_mm * 1e-3,
        anchor_map=anchor_map,
        start_chainage_m=start_chainage_m,
    )
    result = run_check(log_path, out, opts, robot=robot, progress=RichProgress() if progress else None)
    print_summary(Console(), summary_dict(result))


class RichProgress:
    """A rich progress bar for the check's log pass (and the estimator's own bar)."""

    shown = True

    def __init__(self):
        self._bar = self._task = None

    def start(self, label: str) -> None:
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        self._bar = Progress(
            TextColumn(f"check: {label}"),
            BarColumn(),
            TextColumn("{task.percentage:>3.0f}%"),
            TimeElapsedColumn(),
            transient=True,
        )
        self._bar.start()
        self._task = self._bar.add_task(label, total=100.0)

    def update(self, fraction: float) -> None:
        if self._bar is not None:
            self._bar.update(self._task, completed=100.0 * fraction)

    def stop(self) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None


def _ft(m: float) -> float:
    return m / M_PER_FT


def print_summary(console, s: dict) -> None:
    """The summary (the dict of summary.json) for the operator's terminal."""
    fused = f" fusing {', '.join(s['estimator_sensors'])}" if s.get("estimator_sensors") else ""
    console.print(
        f"[bold]pipeodo check[/] {s['log']}  ({s['duration_s']:.1f} s, trajectory: {s['trajectory_source']}{fused})"
    )
    for name, v in s["sensors"].items():
        colour = {"ok": "green", "degraded": "yellow", "failed": "red", "missing": "bright_black"}.get(
            v["verdict"], "white"
        )
        notes = "; ".join(v.get("notes") or [])
        console.print(f"  {name:14s} [{colour}]{v['verdict'].upper():9s}[/] {notes}")
    d = s["distance"]
    for label, key in (("encoder", "encoder_m"), ("wheel odometry", "wheel_odometry_m"), ("estimate", "estimate_m")):
        if d.get(key) is not None:
            console.print(f"  distance by {label}: {d[key]:.2f} m ({_ft(d[key]):.1f} ft)")
    if s.get("diameter_mm") is not None:
        line = (
            f"  diameter {s['diameter_mm']:.1f} mm ({s['measured_diameter_in']:.1f} in), "
            f"records {s['nominal_diameter_mm']:.1f} mm ({s['nominal_diameter_in']:.1f} in)"
        )
        console.print(("[bold red]" + line + "  MISMATCH[/]") if s.get("diameter_mismatch") else line)
    for e in s.get("elbows") or []:
        console.print(f"  elbow {e['angle_deg']:.1f} deg at {e['chainage_m']:.2f} m ({e['chainage_ft']:.1f} ft)")
    for df in s.get("defects") or []:
        where = (f"at {df['chainage_m']:.2f} m ({df['chainage_ft']:.1f} ft)" if df.get("chainage_m") is not None
                 else "(chainage not trusted)")
        console.print(f"  {df['kind']} {df['size_mm']:.1f} mm {where}")
    for iv in s.get("intervals") or []:
        where = ""
        if iv.get("start_chainage_m") is not None:
            a, b = iv["start_chainage_m"], iv["end_chainage_m"]
            where = f", {a:.2f}-{b:.2f} m ({_ft(a):.1f}-{_ft(b):.1f} ft)"
        t = "-".join(f"{x:.1f}" if isinstance(x, (int, float)) else "?" for x in (iv.get("start_s"), iv.get("end_s")))
        console.print(f"  [yellow]{iv.get('source', '')}[/] {iv.get('cause', '')}: {t} s{where}")
    for n in s.get("notes") or []:
        console.print(f"  [bright_black]{n}[/]")
    console.print(f"  report: {s['outputs'].get('report')}")
    _print_plausibility(console, s.get("plausibility"))


def _print_plausibility(console, pl: dict | None) -> None:
    """The verdict on the trajectory, last: a WARNING line unless ok."""
    if not pl:
        return
    if pl["status"] == "ok":
        console.print(f"  plausibility: [green]ok[/] (position {pl['position']})")
        return
    from rich.markup import escape

    colour = "bold red" if pl["status"] == "implausible" else "bold yellow"
    text = escape("; ".join(r["message"] for r in pl.get("reasons") or []))
    console.print(f"[{colour}]WARNING: trajectory {pl['status'].upper()}: {text}[/]", markup=True, highlight=False)
