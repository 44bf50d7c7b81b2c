"""``pipeodo eval EST GT``: ATE, RPE and drift of an estimated trajectory against ground truth.

Module level imports are typer and the standard library only (``pipeodo --help`` stays fast);
numpy, the evaluation and rosbags are imported inside :func:`command`.
"""

from __future__ import annotations

import json
from pathlib import Path

import typer

_LOG_MAGIC = (b"\x89MCAP", b"#ROSBAG", b"SQLite format 3\x00")
_LOG_SUFFIXES = {".mcap", ".bag", ".db3"}


def _is_log(path: Path) -> bool:
    """A rosbag (directory, .mcap/.bag/.db3, or a file with a bag's magic bytes), else a TUM file."""
    if path.is_dir() or path.suffix.lower() in _LOG_SUFFIXES:
        return True
    try:
        with open(path, "rb") as fh:
            head = fh.read(16)
    except OSError:
        return False
    return head.startswith(_LOG_MAGIC)


def load_ground_truth(path: Path):
    """A TUM file, or the /ground_truth/pose trajectory of a run log."""
    from pipeodo.core.errors import TrajectoryError
    from pipeodo.core.trajectory import read_tum
    from pipeodo.services.io.ground_truth import ground_truth_from_log

    if not path.exists():
        raise TrajectoryError(f"{path}: no such file or directory (expected a TUM file or a run log)")
    if _is_log(path):
        return ground_truth_from_log(path)
    return read_tum(path)


_ROWS = (
    ("ate_rmse_m", "ATE RMSE (SE(3) aligned)", "m", "{:.4f}"),
    ("ate_max_m", "ATE max", "m", "{:.4f}"),
    ("ate_mean_m", "ATE mean", "m", "{:.4f}"),
    ("ate_median_m", "ATE median", "m", "{:.4f}"),
    ("drift_pct", "drift (yaw+t on first {align_first_m:g} m)", "%", "{:.3f}"),
    ("drift_max_error_m", "drift max position error", "m", "{:.4f}"),
    ("rpe_rmse_m", "RPE RMSE per {rpe_delta_m:g} m", "m", "{:.4f}"),
    ("rpe_max_m", "RPE max per {rpe_delta_m:g} m", "m", "{:.4f}"),
    ("rpe_pairs", "RPE pairs", "", "{}"),
    ("path_length_m", "path length (ground truth)", "m", "{:.3f}"),
    ("duration_s", "matched duration", "s", "{:.2f}"),
    ("matched_poses", "matched poses", "", "{}"),
    ("est_poses", "estimate poses", "", "{}"),
    ("gt_poses", "ground-truth poses", "", "{}"),
    ("offset_s", "time offset added to estimate", "s", "{:g}"),
)


def _table(result: dict, est: Path, gt: Path):
    from rich.table import Table

    table = Table(title=f"{est} vs {gt}")
    table.add_column("figure")
    table.add_column("value", justify="right")
    table.add_column("unit")
    for key, label, unit, fmt in _ROWS:
        value = result.get(key)
        table.add_row(label.format(**result), "n/a" if value is None else fmt.format(value), unit)
    return table


def command(
    est: Path = typer.Argument(..., help="Estimated trajectory, TUM file (t tx ty tz qx qy qz qw)."),
    gt: Path = typer.Argument(..., help="Ground truth: a TUM file or a run log with /ground_truth/pose."),
    align_first_m: float = typer.Option(
        10.0, "--align-first-m", help="Metres of ground-truth travel for the drift alignment."
    ),
    offset: float = typer.Option(0.0, "--offset", help="Seconds added to the estimate's stamps before association."),
    max_diff: float = typer.Option(0.01, "--max-diff", help="Largest stamp difference for a match, seconds."),
    rpe_delta: float = typer.Option(1.0, "--rpe-delta", help="RPE distance between pose pairs, metres."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object and nothing else."),
) -> None:
    """ATE (evo_ape -a), RPE per distance and drift_pct of EST against GT."""
    from pipeodo.core.errors import TrajectoryError
    from pipeodo.services.eval import evaluate
    from pipeodo.core.trajectory import read_tum

    if not est.exists():
        raise TrajectoryError(f"{est}: no such file (expected a TUM trajectory)")
    est_traj = read_tum(est)
    gt_traj = load_ground_truth(gt)
    result = evaluate(
        est_traj, gt_traj, align_first_m=align_first_m, offset_s=offset, max_diff_s=max_diff, rpe_delta_m=rpe_delta
    )
    if as_json:
        typer.echo(json.dumps(result))
        return
    from rich.console import Console

    console = Console()
    console.print(_table(result, est, gt))
    if result.get("ate_note"):
        console.print(f"ATE not computed: {result['ate_note']}")
