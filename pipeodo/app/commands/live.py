"""``pipeodo live``: read the crawler's sensors, record everything, estimate and publish poses."""

from __future__ import annotations

from pathlib import Path

import typer


def _none(v: str | None) -> str | None:
    return None if v is None or v.lower() in ("", "none", "off") else v


def session(
    *,
    estimate: bool,
    config: Path | None,
    simulate: str | None,
    outdir: Path | None,
    duration: float | None,
    udp: str | None,
    speed: float,
    seed: int,
    overrides: list[str],
    i2c_bus: str,
    can_channel: str,
    trigger_port: str,
    gps_port: str,
    camera: str,
    lidar: bool,
    image_scale: float,
    rates: str | None = None,
) -> None:
    """Shared by ``pipeodo live`` and ``pipeodo record``."""
    import signal
    import threading
    import time

    from drivers.serial.clock_sync import HostClock
    from pipeodo.app.live import HardwarePorts, build_hardware_sources, parse_address, run_session
    from pipeodo.core.errors import ConfigError

    if speed <= 0:
        raise ConfigError(f"--speed must be > 0 (got {speed})")
    if speed != 1.0 and not simulate:
        raise ConfigError("--speed applies to --simulate only (real sensors run in real time)")
    if duration is not None and duration <= 0:
        raise ConfigError(f"--duration must be > 0 s (got {duration})")
    address = parse_address(udp) if _none(udp) else None
    scenario, robot = _robot(config, simulate, image_scale, overrides)
    if outdir is None:
        outdir = Path(time.strftime("pipeodo-%Y%m%d-%H%M%S", time.gmtime()))

    stop = threading.Event()

    def _on_signal(signum, frame):  # SIGTERM from systemd, SIGINT from Ctrl-C: stop cleanly
        stop.set()

    old = {s: signal.signal(s, _on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    rig = None
    try:
        if simulate:
            from pipeodo.app.live.sim_rig import SimRig

            clock = HostClock(speed)
            rig = SimRig(robot, scenario, clock=clock, duration_s=duration or 60.0, seed=seed, lidar=lidar)
            sources = rig.sources  # called by run_session once the log is open
            texts = rig.texts()
            topics = rig.topics()
            now = clock.now_ns
        else:
            ports = HardwarePorts(
                i2c_bus=None if _none(i2c_bus) is None else int(i2c_bus),
                can_channel=_none(can_channel),
                trigger_port=_none(trigger_port),
                gps_port=_none(gps_port),
                camera=_none(camera),
                lidar=lidar,
            )
            now = time.time_ns
            sources = build_hardware_sources(robot, ports, now)
            texts = []
            topics = None  # from the sources' names
        what = "simulated devices" if simulate else ", ".join(s.name for s in sources)
        typer.echo(f"pipeodo {'live' if estimate else 'record'}: {what} -> {outdir}"
                   + (f", status on udp://{address[0]}:{address[1]}" if address else ""))
        summary = run_session(robot, sources, outdir, clock=now, estimate=estimate, duration_s=duration,
                              status_address=address, texts=texts, stop=stop, topics=topics,
                              rates=rates)
    finally:
        if rig is not None:
            rig.close()
        for s, h in old.items():
            signal.signal(s, h)
    _report(summary, estimate, outdir)


def _robot(config, simulate, image_scale: float, overrides: list[str]):
    """(scenario or None, robot description): the scenario's robot unless -c names one; a simulated
    camera scaled by --image-scale; --set overrides last."""
    from pipeodo.core.config import apply_overrides, load_robot
    from pipeodo.core.errors import ConfigError

    scenario = None
    if simulate:
        from pipeodo.services.sim.scenario import load_scenario

        scenario = load_scenario(simulate)
        robot = load_robot(config) if config is not None else scenario.robot
    else:
        robot = load_robot(config)
    if image_scale != 1.0:
        if not simulate:
            raise ConfigError("--image-scale applies to --simulate only")
        c = robot.camera
        w, h = max(32, round(c.width * image_scale)), max(32, round(c.height * image_scale))
        sx, sy = w / c.width, h / c.height
        overrides = [f"camera.width={w}", f"camera.height={h}", f"camera.fx={c.fx * sx}", f"camera.fy={c.fy * sy}",
                     f"camera.cx={(c.cx + 0.5) * sx - 0.5}", f"camera.cy={(c.cy + 0.5) * sy - 0.5}", *overrides]
    if overrides:
        robot = apply_overrides(robot, overrides)
    return scenario, robot


def _report(summary, estimate: bool, outdir: Path) -> None:
    import json
    import logging

    log = logging.getLogger("pipeodo.app.live")
    rec = summary.recorded
    typer.echo(f"recorded {sum(rec.values())} messages in {summary.duration_s:.1f} s -> {summary.log_path}")
    dropped = {k: v for k, v in summary.dropped.items() if v}
    if dropped:
        typer.echo(f"dropped (consumer behind): {json.dumps(dropped)}")
    if estimate:
        if summary.trajectory_path:
            typer.echo(f"{summary.poses} poses -> {summary.trajectory_path}")
        else:
            log.warning("no estimator available: recorded only")
            typer.echo("estimator not available: recorded only")
    typer.echo(f"summary -> {Path(outdir) / 'summary.json'}")


def make_command(*, estimate: bool, output_help: str, doc: str):
    """The typer function of ``pipeodo live`` (``estimate=True``) or ``pipeodo record``: one option
    set for both, so the two verbs cannot drift apart; only ``--output``'s help and the doc differ."""

    def command(
        config: Path = typer.Option(None, "--config", "-c",
                                    help="Robot description TOML (default: reference crawler, or the scenario's)."),
        simulate: str = typer.Option(None, "--simulate",
                                     help="Feed every driver from device models driven by this scenario."),
        outdir: Path = typer.Option(None, "--output", "-o", help=output_help),
        duration: float = typer.Option(None, "--duration",
                                       help="Stop after this many seconds (default: until SIGINT/SIGTERM; "
                                            "60 s simulated)."),
        udp: str = typer.Option("127.0.0.1:9870", "--udp",
                                help="UDP/JSON status stream HOST:PORT ('none' to disable)."),
        speed: float = typer.Option(1.0, "--speed", help="Simulated clock speed (with --simulate)."),
        seed: int = typer.Option(0, "--seed", help="Random seed of the simulation."),
        overrides: list[str] = typer.Option([], "--set", help="Override a robot key: section.key=value (repeatable)."),
        i2c_bus: str = typer.Option("1", "--i2c-bus", help="I2C bus number of the IMU ('none' to disable)."),
        can_channel: str = typer.Option("can0", "--can", help="SocketCAN channel of the encoders ('none')."),
        trigger_port: str = typer.Option("/dev/ttyACM0", "--trigger-port",
                                         help="Serial port of the trigger controller ('none')."),
        gps_port: str = typer.Option("/dev/ttyUSB0", "--gps-port", help="Serial port of the NMEA GPS ('none')."),
        camera: str = typer.Option("0", "--camera",
                                   help="Camera index, /dev/videoN, video file or image directory ('none')."),
        lidar: bool = typer.Option(False, "--lidar/--no-lidar",
                                   help="Read a RealSense LiDAR (realsense extra); with --simulate, ray-cast scans."),
        image_scale: float = typer.Option(1.0, "--image-scale", help="Scale of simulated camera images."),
        rates: str = typer.Option(None, "--rates",
                                  help="Front-end rates as `pipeodo run --rates` (ring=1,visual=2,lidar=2; "
                                  "replay the recording with the same to get the same trajectory)."),
    ) -> None:
        session(estimate=estimate, config=config, simulate=simulate, outdir=outdir, duration=duration, udp=udp,
                speed=speed, seed=seed, overrides=overrides, i2c_bus=i2c_bus, can_channel=can_channel,
                trigger_port=trigger_port, gps_port=gps_port, camera=camera, lidar=lidar, image_scale=image_scale,
                rates=rates)

    command.__doc__ = doc
    return command


command = make_command(
    estimate=True,
    output_help="Output directory (log/, trajectory.tum, summary.json).",
    doc="Run on the crawler: read the sensors, record everything, estimate poses (TUM) and stream status.",
)
