"""``pipeodo simulate SCENARIO -o LOG``: simulate a crawler run into a raw sensor log."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Optional

import typer

_VALID = "imu,can,camera,lidar,gps"  # the reference crawler; wheel_odometry on request


def _looks_like_run_log(path: Path) -> bool:
    """A rosbag2 directory (metadata.yaml or .mcap files and nothing else)."""
    if not path.is_dir():
        return False
    names = [p.name for p in path.iterdir()]
    return bool(names) and all(n == "metadata.yaml" or n.endswith((".mcap", ".db3")) for n in names)


def command(
    scenario: str = typer.Argument(..., help="A shipped scenario name (e.g. elbows-12in) or a scenario TOML path."),
    out: Path = typer.Option(..., "-o", "--out", help="Run log directory to create (rosbag2/MCAP)."),
    duration: Optional[float] = typer.Option(None, "--duration", help="Simulate only the first S seconds."),
    sensors: str = typer.Option(
        _VALID, "--sensors", help="Comma-separated sensors to simulate (also wheel_odometry, as nav_msgs/Odometry); "
        "ground truth is always written."
    ),
    seed: Optional[int] = typer.Option(
        None, "--seed", help="Random seed (default: the scenario's); same seed, same log."
    ),
    force: bool = typer.Option(False, "--force", help="Replace an existing LOG."),
) -> None:
    """Simulate SCENARIO into the run log LOG: IMU, CAN encoders, camera, LiDAR and GPS with ground truth."""
    from pipeodo.core.errors import ConfigError, LogError
    from pipeodo.services.sim.simulate import parse_sensors, simulate

    selected = parse_sensors(sensors)
    if not selected:
        raise ConfigError(f"--sensors: no sensor given; valid: {_VALID},wheel_odometry")
    if out.exists():
        if not force:
            raise LogError(f"{out}: exists already; pass --force to replace it")
        if out.is_dir() and _looks_like_run_log(out):
            shutil.rmtree(out)
        elif out.is_dir() and not any(out.iterdir()):
            out.rmdir()
        else:
            raise LogError(
                f"{out}: exists and is not a run log (rosbag2 directory); not replacing it even with --force"
            )
    res = simulate(scenario, out, duration_s=duration, sensors=selected, seed=seed, progress=True)
    total = sum(res.counts.values())
    typer.echo(
        f"wrote {out}: {res.duration_s:.1f} s of {res.scenario} (seed {res.seed}, sensors {','.join(res.sensors)}), "
        f"{total} messages, path {res.path_length_m:.1f} m, in {res.wall_s:.1f} "
        f"s ({res.real_time_factor:.1f}x real time)"
    )
