"""REPORT/report.html and its PNGs, from the summary (the dict of summary.json) and the arrays."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeodo.app.check.analysis import Analysis
from pipeodo.core.units import MM_PER_IN
from pipeodo.services.report.html import render_report
from pipeodo.services.report.plots import plot_diameter_oor, plot_oor_heatmap, plot_plan_elevation

PATH_PLOT = "Plan and elevation of the path"
DIAMETER_PLOT = "Diameter and out-of-roundness along the pipe"
OOR_PLOT = "Unrolled pipe: out-of-roundness map"


def write_report(summary: dict, a: Analysis, out: Path) -> Path:
    """Plots into ``out`` and report.html; returns the page's path."""
    plots: dict[str, Path | None] = {PATH_PLOT: None, DIAMETER_PLOT: None, OOR_PLOT: None}
    if a.path_s is not None and len(a.path_s) >= 2:
        p = a.georef.W_to_ENU(a.path_p) if a.georef is not None else a.path_p
        plots[PATH_PLOT] = plot_plan_elevation(
            out / "path.png",
            a.path_s,
            p,
            summary.get("elbows") or [],
            summary.get("defects") or [],
            frame="ENU at the entry" if a.georef is not None else "local frame W",
        )
    prof = a.profile
    if prof is not None:
        camera_spans = [
            (
                iv["start_chainage_m"],
                iv["end_chainage_m"],
                "camera fogged" if iv["cause"].startswith("fogged") else "laser ring lost",
            )
            for iv in summary.get("intervals") or []
            if iv.get("source") == "camera" and "start_chainage_m" in iv
        ]
        plots[DIAMETER_PLOT] = plot_diameter_oor(
            out / "diameter.png",
            prof.chainage_m,
            prof.diameter_m * 1e3,
            summary["nominal_diameter_mm"],
            prof.ovality_pct,
            prof.oor_max_pct,
            summary.get("defects") or [],
            summary.get("diameter_tolerance_mm", MM_PER_IN),
            camera_spans,
        )
        plots[OOR_PLOT] = plot_oor_heatmap(
            out / "oor_map.png",
            prof.chainage_m,
            np.degrees(prof.sector_angle_rad),
            prof.oor_grid_pct,
            summary.get("defects") or [],
        )
    return render_report(summary, plots, out / "report.html")
