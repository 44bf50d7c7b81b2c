"""``pipeodo record``: what ``pipeodo live`` does, without the estimator."""

from __future__ import annotations

from pathlib import Path

import typer


def command(
    config: Path = typer.Option(None, "--config", "-c", help="Robot description TOML (default: reference crawler, or the scenario's)."),
    simulate: str = typer.Option(None, "--simulate", help="Feed every driver from device models driven by this scenario."),
    outdir: Path = typer.Option(None, "--output", "-o", help="Output directory (log/, summary.json)."),
    duration: float = typer.Option(None, "--duration", help="Stop after this many seconds (default: until SIGINT/SIGTERM; 60 s simulated)."),
    udp: str = typer.Option("127.0.0.1:9870", "--udp", help="UDP/JSON status stream HOST:PORT ('none' to disable)."),
    speed: float = typer.Option(1.0, "--speed", help="Simulated clock speed (with --simulate)."),
    seed: int = typer.Option(0, "--seed", help="Random seed of the simulation."),
    overrides: list[str] = typer.Option([], "--set", help="Override a robot key: section.key=value (repeatable)."),
    i2c_bus: str = typer.Option("1", "--i2c-bus", help="I2C bus number of the IMU ('none' to disable)."),
    can_channel: str = typer.Option("can0", "--can", help="SocketCAN channel of the encoders ('none')."),
    trigger_port: str = typer.Option("/dev/ttyACM0", "--trigger-port", help="Serial port of the trigger controller ('none')."),
    gps_port: str = typer.Option("/dev/ttyUSB0", "--gps-port", help="Serial port of the NMEA GPS ('none')."),
    camera: str = typer.Option("0", "--camera", help="Camera index, /dev/videoN, video file or image directory ('none')."),
    lidar: bool = typer.Option(False, "--lidar/--no-lidar", help="Read a RealSense LiDAR (realsense extra); with --simulate, ray-cast scans."),
    image_scale: float = typer.Option(1.0, "--image-scale", help="Scale of simulated camera images."),
) -> None:
    """Record every sensor into a run log without estimating (crash-safe: a power cut loses < 1 s)."""
    from pipeodo.commands.live import session

    session(estimate=False, config=config, simulate=simulate, outdir=outdir, duration=duration, udp=udp, speed=speed,
            seed=seed, overrides=overrides, i2c_bus=i2c_bus, can_channel=can_channel, trigger_port=trigger_port,
            gps_port=gps_port, camera=camera, lidar=lidar, image_scale=image_scale)
