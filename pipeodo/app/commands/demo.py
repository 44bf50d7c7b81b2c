"""``pipeodo demo [-o DIR]``: simulate a short run of the default scenario, estimate it, evaluate it."""

from __future__ import annotations

from pathlib import Path

import typer

DEFAULT_SCENARIO = "elbows-12in"


def command(
    out: Path = typer.Option(
        Path("pipeodo-demo"), "-o", "--out", help="Directory for the simulated log and the outputs."
    ),
    duration: float | None = typer.Option(
        None,
        "--duration",
        help="Seconds of the mission to simulate (default: the whole mission, ~100 m, ~8.5 min of log).",
    ),
    scenario: str = typer.Option(DEFAULT_SCENARIO, "--scenario", help="Shipped scenario name or TOML path."),
    sensors: str = typer.Option("imu,can", "--sensors", help="Sensors to simulate and fuse."),
) -> None:
    """Simulate a 12-inch pipe run (IMU + CAN encoder), run the ES-UKF on it and print drift and ATE."""
    import json
    import shutil

    from pipeodo.app.commands.run import rich_progress
    from pipeodo.app.pipeline import run_log
    from pipeodo.core.errors import LogError
    from pipeodo.core.trajectory import read_tum
    from pipeodo.services.eval import evaluate
    from pipeodo.services.io import open_log
    from pipeodo.services.io.ground_truth import ground_truth_from_log
    from pipeodo.services.sim.simulate import simulate

    out.mkdir(parents=True, exist_ok=True)
    log_path = out / "log"
    if log_path.exists():
        if not (log_path / "metadata.yaml").exists():
            raise LogError(f"{log_path}: exists and is not a run log; choose another -o")
        shutil.rmtree(log_path)
    sim_sensors = ",".join(s for s in sensors.split(",") if s in ("imu", "can", "camera", "lidar", "gps"))
    span = "the whole mission" if duration is None else f"{duration:.0f} s"
    typer.echo(f"simulating {span} of {scenario} ({sim_sensors}) ...")
    res = simulate(scenario, log_path, duration_s=duration, sensors=sim_sensors, progress=True)
    est_dir = out / "estimate"
    s = run_log(log_path, est_dir, sensors=sensors, progress=rich_progress)
    with open_log(log_path) as lg:
        gt = ground_truth_from_log(lg)
    ev = evaluate(read_tum(est_dir / "trajectory.tum"), gt)
    (est_dir / "eval.json").write_text(json.dumps(ev, indent=2) + "\n", encoding="utf-8")
    ate = ev["ate_rmse_m"]
    typer.echo(
        f"{res.path_length_m:.1f} m of {scenario} in {s['duration_s']:.0f} s of "
        f"log; estimated at {s['realtime_factor']:.0f}x real time"
    )
    typer.echo(
        f"drift_pct {ev['drift_pct']:.2f} %  (max error "
        f"{ev['drift_max_error_m']:.3f} m after aligning the first 10 m)   "
        + (
            f"ATE rmse {ate:.3f} m, max {ev['ate_max_m']:.3f} m"
            if ate is not None
            else f"ATE n/a ({ev.get('ate_note')})"
        )
    )
    typer.echo(
        f"outputs: log {log_path}, trajectory {est_dir / 'trajectory.tum'}, "
        f"summary {est_dir / 'summary.json'}, evaluation "
        f"{est_dir / 'eval.json'}, odometry bag {est_dir / 'odometry'}"
    )
