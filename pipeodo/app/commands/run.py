"""``pipeodo run LOG [-c ROBOT.toml] -o OUT [--sensors imu,can] [--set key=value]``: replay a log through the ES-UKF."""

from __future__ import annotations

from pathlib import Path

import typer


def rich_progress(total_s: float):
    """The terminal's progress bar over log seconds (a :class:`pipeodo.app.pipeline.Progress`)."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    bar = Progress(TextColumn("estimating"), BarColumn(), TextColumn("{task.completed:.0f}/{task.total:.0f} s"),
                   TimeRemainingColumn(), transient=True)
    task = bar.add_task("run", total=max(total_s, 1e-9))
    bar.start()

    class _Bar:
        def update(self, done_s: float) -> None:
            bar.update(task, completed=done_s)

        def close(self) -> None:
            bar.stop()

    return _Bar()


def command(
    log: Path = typer.Argument(..., help="Run log (rosbag2/MCAP directory, or any ROS 1/2 bag with -c)."),
    out: Path = typer.Option(
        ..., "-o", "--out", help="Output directory: trajectory.tum, summary.json, odometry/ (bag)."
    ),
    config: Path | None = typer.Option(
        None, "-c", "--config", help="Robot description TOML (default: the one embedded in the log)."
    ),
    sensors: str | None = typer.Option(
        None,
        "--sensors",
        help="Sensors to fuse: imu,can,wheel_odometry,camera,lidar (default all in "
        "the log); '-zupt', '-icp', '-cylinder_axis' ... drops a model.",
    ),
    rates: str | None = typer.Option(
        None, "--rates", help="Front-end processing rates, e.g. ring=2,visual=5,lidar=2 (Hz; 0 switches one off)."
    ),
    overrides: list[str] | None = typer.Option(
        None, "--set", help="Override a robot setting, e.g. --set filter.max_lag_s=0.5 (repeatable)."
    ),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
    refine_window: bool = typer.Option(
        False,
        "--refine-window",
        help="Refine a keyframe window every filter.refine_every_s when compute allows (fusion.window).",
    ),
) -> None:
    """Estimate the trajectory of LOG; write OUT/trajectory.tum, OUT/summary.json and an odometry bag."""
    from pipeodo.app.extrinsics import robot_for_log
    from pipeodo.app.pipeline import run_log
    from pipeodo.core.config import apply_overrides, load_robot
    from pipeodo.services.io import open_log

    # the robot: -c or the log's own, then extrinsics from /tf_static where it gives none, then --set
    with open_log(log, load_robot(config) if config is not None else None) as lg:
        robot = robot_for_log(lg)
        if overrides:
            lg.robot = robot = apply_overrides(robot, list(overrides))
        s = run_log(
            lg,
            out,
            sensors=sensors,
            progress=False if quiet else rich_progress,
            rates=rates,
            estimator_options={"refine_window": refine_window},
        )
    nis = ", ".join(
        f"{k} {v['mean']:.2f} (m={v['dim']}, {100 * v['band_fraction']:.0f}% in band)"
        for k, v in s["nis"].items()
        if v["mean"] is not None
    )
    typer.echo(
        f"{s['duration_s']:.1f} s of log in {s['wall_s']:.1f} s ({s['realtime_factor']:.0f}x real time), "
        f"path {s['path_length_m']:.2f} m, {s['rejected_total']} measurements rejected"
    )
    st = s.get("start")
    if st:
        typer.echo(f"start: {st['kind']} at t={st['t_s']:.2f} s ({st['reason']})")
    typer.echo(f"NIS mean per model: {nis}")
    if s.get("fusion"):
        from pipeodo.app.fusion_report import fusion_line

        typer.echo(fusion_line(s["fusion"]))
    if s["intervals"]:
        from collections import Counter

        c = Counter(f"{iv['source']} {iv['cause']}" for iv in s["intervals"])
        typer.echo("intervals: " + ", ".join(f"{k} x{v}" for k, v in sorted(c.items())) + " (times in summary.json)")
    fe = s.get("frontends")
    if fe:
        sel = fe["selection"]["factors"]
        typer.echo(
            "front-ends: "
            + ", ".join(f"{k} {v}" for k, v in fe["outputs"].items())
            + (
                "; off: " + ", ".join(f"{k} {v['off_intervals']}x {v['off_s']:.1f} s" for k, v in sel.items())
                if sel
                else ""
            )
        )
    if s.get("refinement"):
        r = s["refinement"]
        typer.echo(
            f"window refinements: {r['refinements_done']} done ({r['applied']} "
            f"applied), {r['refinements_skipped']} skipped"
        )
    rd = s.get("ring_diameter")
    if rd and rd.get("n_rings"):
        typer.echo(
            f"laser ring diameter: median {rd['median_m'] * 1e3:.1f} mm = "
            f"{rd['median_in']:.2f} in -> {rd['nominal_size_in']} in pipe (records "
            f"{rd['records_in']:.1f} in)"
        )
    typer.echo(
        f"wrote {out / 'trajectory.tum'}, {out / 'summary.json'}"
        + (f", {s['outputs']['odometry_bag']}" if s["outputs"]["odometry_bag"] else "")
    )
    _plausibility_line(s.get("plausibility"))


def _plausibility_line(pl: dict | None) -> None:
    """The verdict on the path, last, where a tired operator sees it: a WARNING unless ok."""
    if not pl:
        return
    if pl["status"] == "ok":
        typer.echo(f"plausibility: ok (position {pl['position']})")
        return
    text = f"WARNING: estimate {pl['status'].upper()}: " + "; ".join(r["message"] for r in pl["reasons"])
    typer.secho(text, fg="red" if pl["status"] == "implausible" else "yellow", bold=True)
