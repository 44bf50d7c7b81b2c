"""From the trajectory and the rings to the findings: distance, diameter against the records,
defects (and what is not assessed), georeference, and the CSV / GeoJSON exports."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mapping.defects import detect_defects, outside_elbows
from mapping.elbows import path_on_chainage
from mapping.georef import Georef, GeorefError, georef_from_trajectory, to_geojson, write_frames_csv, write_geojson
from mapping.profile import Profile, chainage_at
from mapping.profile_types import Defect, Elbow
from pipeodo.app.check.result import Diameter, DiameterMeasurement, HealthInterval
from pipeodo.app.check.thresholds import CHAINAGE_STEP_M, PATH_STEP_M, lateral_only


@dataclass
class Analysis:
    """The findings, and the arrays the report plots."""

    diameter: Diameter
    path_length_m: float | None = None
    defects: list[Defect] | None = None
    not_assessed: list[Defect] = field(default_factory=list)
    georef: Georef | None = None
    profile: Profile | None = None
    path_s: np.ndarray | None = None  # the path on a chainage grid (m) ...
    path_p: np.ndarray | None = None  # ... and its positions in W
    geojson: str | None = None
    csv: str | None = None


def path_length_m(traj) -> float:
    """Length of the trajectory measured as the chainage is (positions thinned to 0.1 m): summing
    every 200-Hz position step counts the estimate's jitter as distance (gas main: 156.4 m for a 150.7 m run)."""
    ends = chainage_at(traj, traj.t_s[[0, -1]], 0.0, CHAINAGE_STEP_M)
    return float(ends[1] - ends[0])


def add_chainage(intervals: list[HealthInterval], traj, start_chainage_m: float, start_ns: int) -> None:
    """Give each health interval (log seconds from ``start_ns``) the chainage of its start and end (m)."""
    if traj is None or not intervals:
        return
    t0 = start_ns * 1e-9
    for iv in intervals:
        t = float(np.clip(t0 + iv.start_s, traj.t_s[0], traj.t_s[-1]))
        iv.start_chainage_m = float(chainage_at(traj, [t], start_chainage_m, CHAINAGE_STEP_M)[0])
        t = float(np.clip(t0 + iv.end_s, traj.t_s[0], traj.t_s[-1]))
        iv.end_chainage_m = float(chainage_at(traj, [t], start_chainage_m, CHAINAGE_STEP_M)[0])


def assess_defects(
    defects: list[Defect],
    elbows: list[Elbow],
    blind: list[HealthInterval],
    diameter_m: float,
    estimated: bool,
    notes: list[str],
) -> tuple[list[Defect], list[Defect]]:
    """(defects reported, anomalies not assessed in fogged / laser-lost stretches); anomalies in
    elbows and lateral-only steps on an estimate are noted only."""
    defects, in_bends = outside_elbows(defects, elbows, diameter_m)
    if in_bends:
        notes.append(
            f"{len(in_bends)} ring anomal{'y' if len(in_bends) == 1 else 'ies'} inside elbows not assessed "
            "(the rings are not cross-sections there)"
        )
    spans = [{"start_m": iv.start_chainage_m, "end_m": iv.end_chainage_m} for iv in blind]
    defects, in_fog = outside_elbows(defects, spans, diameter_m)  # same test: chainage spans widened by D
    if estimated:
        # a lateral step of the ring centres in W with no diameter step: on an estimated
        # trajectory the estimate's own lateral jumps look the same (seen on a clear 127 s
        # gas-main stretch: 3-7 mm "offsets" where the truth has none), so these are noted only
        lateral = [d for d in defects if lateral_only(d, diameter_m)]
        if lateral:
            defects = [d for d in defects if d not in lateral]
            notes.append(
                f"{len(lateral)} lateral axis step(s) without a diameter step not reported (unconfirmed on an "
                "estimated trajectory): "
                + ", ".join(
                    f"{d.lateral_offset_mm:.1f} mm at {d.chainage_m:.2f} m"
                    for d in lateral
                    if d.lateral_offset_mm is not None
                )
            )
    if in_fog:
        notes.append(not_assessed_note(in_fog, "in fogged / laser-lost stretches"))
    return defects, in_fog


def not_assessed_note(items: list[Defect], where: str, listed: int = 3) -> str:
    """One line for the operator: up to ``listed`` anomalies by name, else their count, span and
    the largest (the whole list is in summary.json ``not_assessed``)."""
    n = len(items)
    head = f"{n} ring anomal{'y' if n == 1 else 'ies'} {where} not assessed"
    if n <= listed:
        return head + ": " + ", ".join(f"{d.kind} {d.size_mm:.1f} mm at {d.chainage_m:.2f} m" for d in items)
    big = max(items, key=lambda d: d.size_mm)
    lo, hi = min(d.chainage_m for d in items), max(d.chainage_m for d in items)
    largest = f"largest {big.kind} {big.size_mm:.1f} mm at {big.chainage_m:.2f} m"
    return head + f" ({lo:.2f}-{hi:.2f} m; {largest}; all in summary.json not_assessed)"


def measure_diameter(prof: Profile) -> DiameterMeasurement:
    return DiameterMeasurement(
        prof.median_diameter_m() * 1e3,
        float(np.nanmedian(prof.ovality_pct)),
        float(np.nanmax(prof.oor_max_pct)),
        len(prof),
    )


def georeference(traj, fixes: list, start_chainage_m: float, notes: list[str]) -> Georef | None:
    """W -> ENU from the GPS markers (the entry marker is surveyed at the pipe entry: chainage 0)."""
    if traj is None:
        return None
    if not fixes:
        notes.append("no GPS markers: not georeferenced (GeoJSON not written; CSV without latitude/longitude)")
        return None
    try:
        return georef_from_trajectory(traj, fixes, entry_chainage_m=0.0, start_chainage_m=start_chainage_m)
    except GeorefError as exc:
        notes.append(str(exc))
        return None


def analyse(
    robot,
    traj,
    elbows: list[Elbow] | None,
    profile: Profile | None,
    defects: list[Defect] | None,
    fixes: list,
    start_chainage_m: float,
    blind: list[HealthInterval],
    estimated: bool,
    notes: list[str],
) -> Analysis:
    """The findings (no files written; :func:`write_exports` writes the CSV and the GeoJSON)."""
    D = robot.pipe.nominal_diameter_m
    a = Analysis(Diameter(D * 1e3, robot.pipe.mismatch_tolerance_m * 1e3), profile=profile)
    if traj is not None:
        a.path_length_m = path_length_m(traj)
        a.path_s, a.path_p = path_on_chainage(traj, start_chainage_m, PATH_STEP_M)
    if profile is not None:
        found = defects if defects is not None else detect_defects(profile)
        a.defects, a.not_assessed = assess_defects(found, elbows or [], blind, D, estimated, notes)
        a.diameter.measured = measure_diameter(profile)
    a.georef = georeference(traj, fixes, start_chainage_m, notes)
    return a


def write_exports(a: Analysis, elbows: list[Elbow] | None, out: Path, log_path) -> None:
    """run.geojson (georeferenced runs) and frames.csv (with rings); their paths go into ``a``."""
    if a.georef is not None and a.path_s is not None:
        gj = to_geojson(
            a.georef,
            a.path_s,
            a.path_p,
            [d.to_dict() for d in a.defects or []],
            [e.to_dict() for e in elbows or []],
            properties={"log": str(log_path)},
        )
        a.geojson = str(write_geojson(out / "run.geojson", gj))
    prof = a.profile
    if prof is not None:
        lat = lon = None
        if a.georef is not None:
            lat, lon, _ = a.georef.W_to_geodetic(prof.centre_W)
        a.csv = str(
            write_frames_csv(
                out / "frames.csv",
                prof.t_ns,
                prof.chainage_m,
                prof.oor_max_pct,
                prof.diameter_m * 1e3,
                lat,
                lon,
                prof.ovality_pct,
            )
        )
