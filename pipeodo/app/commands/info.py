"""``pipeodo info LOG``: topics, types, counts, rates, gaps and time jumps of a run log."""

from __future__ import annotations

from pathlib import Path

import typer


def command(
    log_path: Path = typer.Argument(..., metavar="LOG", help="Run log: rosbag2 directory, .mcap file or ROS 1 .bag."),
    robot_path: Path = typer.Option(None, "--robot", "-c", help="Robot TOML (topic map) for a foreign bag."),
    gap_factor: float = typer.Option(
        None, help="A gap is an interval longer than this many median periods (default: the robot's health.info)."),
) -> None:
    """Show topics, types, counts, rates, gaps and time jumps of a run log."""
    from rich.console import Console
    from rich.table import Table

    from pipeodo.app.extrinsics import describe, robot_for_log
    from pipeodo.core.config import load_robot
    from pipeodo.services.io import open_log
    from pipeodo.services.io.stats import timing

    robot = load_robot(robot_path) if robot_path is not None else None
    console = Console()
    if not console.is_terminal:  # piped or captured: do not squeeze the table to 80 columns
        console = Console(width=160)
    with open_log(log_path, robot) as log:
        robot_for_log(log)
        stamps = log.stamps()
        cfg = log.robot.health.info
        gap_factor = cfg.gap_periods if gap_factor is None else gap_factor
        mapped = {t: k for k, t in log.robot.topics.topic_names().items()}
        table = Table(title=f"{log_path}  ({log.kind})")
        for col in ("topic", "type", "map", "count", "rate Hz", "duration s", "max gap s", "gaps", "jumps"):
            left = col in ("topic", "type", "map")
            table.add_column(col, justify="left" if left else "right", no_wrap=col in ("topic", "type"))
        for topic, info in log.topics.items():
            tm = timing(*stamps[topic], gap_factor=gap_factor, config=cfg)
            table.add_row(
                topic,
                info.msgtype,
                mapped.get(topic, ""),
                str(info.count),
                f"{tm.rate_hz:.2f}" if tm.rate_hz else "-",
                f"{tm.duration_s:.3f}",
                f"{tm.max_gap_s:.3f}" if tm.max_gap_s is not None else "-",
                str(tm.n_gaps) if tm.n_gaps == 0 else f"[yellow]{tm.n_gaps}[/]",
                str(tm.n_backwards) if tm.n_backwards == 0
                else f"[red]{tm.n_backwards}[/] (max {tm.max_backwards_s:.3f} s)",
            )
        console.print(table)
        console.print(f"robot: {log.robot.name}")
        console.print(f"duration: {log.duration_s:.3f} s, {log.message_count} messages, {len(log.topics)} topics")
        for f in log.extrinsics_from_tf:
            console.print(f"extrinsic from /tf_static: {describe(f)}")
        if log.missing:
            console.print("not in the log: " + ", ".join(f"{k} ({t})" for k, t in log.missing))
        if log.lost:
            console.print(f"[yellow]recovered: {log.lost}[/]")
        console.print(f"gaps: intervals > {gap_factor:g}x the median period; jumps: header stamps going backwards")
