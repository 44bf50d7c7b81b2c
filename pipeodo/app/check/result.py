"""What a check finds: the result object of :func:`pipeodo.app.check.run_check`.

Dataclasses, no private keys; :func:`summary_dict` turns a :class:`CheckResult` into the dict
written to summary.json (``dataclasses.asdict`` for the parts, the mapping objects' own
``to_dict``, fields that a run does not have left out), key for key as before the check became
a library."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from mapping.georef import Georef
from mapping.profile_types import Defect, Elbow
from pipeodo.core.units import MM_PER_IN


@dataclass
class HealthInterval:
    """A stretch of the run where a source was unhealthy (log seconds from the first message)."""

    source: str | None
    start_s: float | None
    end_s: float | None
    cause: str | None
    start_chainage_m: float | None = None  # None: not placed along the pipe (no trajectory)
    end_chainage_m: float | None = None

    def to_dict(self) -> dict:
        d = asdict(self)
        if self.start_chainage_m is None:
            del d["start_chainage_m"], d["end_chainage_m"]
        return d


@dataclass
class SensorVerdict:
    """One sensor's verdict: ``ok`` / ``degraded`` / ``failed`` / ``missing`` with its notes.

    ``timed``: the verdict comes from the stamps' rate (``rate_hz``, ``expected_hz`` are in
    summary.json, None there when unknown). The log pass adds the per-sensor counters."""

    verdict: str
    notes: list[str] = field(default_factory=list)
    count: int | None = None
    timed: bool = False
    rate_hz: float | None = None
    expected_hz: float | None = None
    fogged_intervals: list[HealthInterval] | None = None  # camera
    decoders: dict[str, dict] | None = None  # encoders: per decoder counters
    error_frames: int | None = None  # encoders: the bus's error frames
    saturated_samples: int | None = None  # imu
    nonfinite_samples: int | None = None  # imu, wheel_odometry

    def degrade(self, note: str) -> None:
        """Note a problem; an ``ok`` sensor becomes ``degraded`` (a worse verdict stays)."""
        if self.verdict == "ok":
            self.verdict = "degraded"
        self.notes.append(note)

    def to_dict(self) -> dict:
        d: dict[str, Any] = {"verdict": self.verdict}
        if self.timed:
            d.update(rate_hz=self.rate_hz, expected_hz=self.expected_hz)
        if self.count is not None:
            d["count"] = self.count
        d["notes"] = self.notes
        if self.fogged_intervals is not None:
            d["fogged_intervals"] = [iv.to_dict() for iv in self.fogged_intervals]
        if self.decoders is not None:
            d.update(decoders=self.decoders, error_frames=self.error_frames)
        if self.saturated_samples is not None:
            d.update(saturated_samples=self.saturated_samples, nonfinite_samples=self.nonfinite_samples)
        elif self.nonfinite_samples is not None:  # wheel odometry
            d["nonfinite_samples"] = self.nonfinite_samples
        return d


@dataclass
class Distance:
    """Distance travelled, m: by the encoders (tether, else the mean of the wheels), along the
    trajectory, and by wheel odometry (the integral of its twist's speed)."""

    encoder_m: float | None = None
    estimate_m: float | None = None
    wheel_odometry_m: float | None = None


@dataclass
class DiameterMeasurement:
    """The diameter the laser rings measured over the run."""

    median_mm: float
    ovality_pct: float  # median
    oor_max_pct: float  # largest |OOR| of the nominal radius
    rings: int


@dataclass
class Diameter:
    """Diameter against the records (the robot description's nominal pipe)."""

    nominal_mm: float
    tolerance_mm: float
    measured: DiameterMeasurement | None = None  # None: no laser rings

    @property
    def mismatch(self) -> bool | None:
        if self.measured is None:
            return None
        return bool(abs(self.measured.median_mm - self.nominal_mm) > self.tolerance_mm)


@dataclass
class BendBridge:
    """An elbow span of the estimate bridged by encoder dead reckoning before the rings were placed."""

    elbow_chainage_m: float
    jump_mm: list[float]  # the jump taken out, W, mm
    distance_m: float  # encoder distance over the span


@dataclass
class MapAnchor:
    """The ring map's registration on the pipe axis: :meth:`mapping.axis_anchor.AxisAnchor.summary`
    and the elbow spans bridged."""

    anchor: dict[str, Any]
    bends_bridged: list[BendBridge] = field(default_factory=list)


@dataclass
class RingPasses:
    """Rings of the coarse and the refining pass."""

    coarse_rings: int = 0
    refined_rings: int = 0
    stride: int = 4
    profiling_frames: int = 0
    refine_windows_s: list[tuple[float, float]] = field(default_factory=list)


@dataclass
class Outputs:
    """Files written to the report directory (None: not written)."""

    ply: str | None = None
    geojson: str | None = None
    csv: str | None = None
    report: str | None = None
    summary: str | None = None


@dataclass
class CheckResult:
    """Everything :func:`~pipeodo.app.check.run_check` found and wrote."""

    log: str
    duration_s: float
    sensors: dict[str, SensorVerdict]
    missing: list[str]
    trajectory_source: str
    estimator_sensors: list[str] | None
    distance: Distance
    diameter: Diameter
    elbows: list[Elbow] | None  # None: no trajectory
    defects: list[Defect] | None  # None: no laser rings
    not_assessed: list[Defect]  # anomalies in fogged / laser-lost stretches
    georef: Georef | None
    intervals: list[HealthInterval]
    notes: list[str]
    outputs: Outputs
    ring_passes: RingPasses
    ring_map_anchor: MapAnchor | None = None
    cpu_s: dict[str, float] = field(default_factory=dict)
    #: :meth:`pipeodo.app.plausibility.Plausibility.to_dict` of the trajectory (None: no trajectory)
    plausibility: dict | None = None
    #: the estimator's :func:`pipeodo.app.fusion_report.fusion_report` (None: the estimator did not run)
    fusion: dict | None = None


def summary_dict(r: CheckResult) -> dict[str, Any]:
    """The summary.json form of a result (the key order of the files written before)."""
    dm = r.diameter
    s: dict[str, Any] = {
        "nominal_diameter_mm": dm.nominal_mm,
        "diameter_tolerance_mm": dm.tolerance_mm,
        "diameter_mm": dm.measured.median_mm if dm.measured is not None else None,
        "elbows": None if r.elbows is None else [e.to_dict() for e in r.elbows],
        "defects": None if r.defects is None else [_defect_dict(d, r.plausibility) for d in r.defects],
        "georef": r.georef.to_dict() if r.georef is not None else None,
        "outputs": {k: v for k, v in asdict(r.outputs).items() if v is not None},
    }
    if r.not_assessed:
        s["not_assessed"] = [d.to_dict() for d in r.not_assessed]
    if dm.measured is not None:
        s.update(
            ovality_pct=dm.measured.ovality_pct,
            oor_max_pct=dm.measured.oor_max_pct,
            rings=dm.measured.rings,
            diameter_mismatch=dm.mismatch,
            measured_diameter_in=dm.measured.median_mm / MM_PER_IN,
            nominal_diameter_in=dm.nominal_mm / MM_PER_IN,
        )
    s.update(
        log=r.log,
        duration_s=r.duration_s,
        sensors={name: v.to_dict() for name, v in r.sensors.items()},
        missing=r.missing,
        trajectory_source=r.trajectory_source,
        estimator_sensors=r.estimator_sensors,
        distance=asdict(r.distance),
        intervals=[iv.to_dict() for iv in r.intervals],
        notes=r.notes,
        cpu_s=r.cpu_s,
        ring_map_anchor=None
        if r.ring_map_anchor is None
        else {**r.ring_map_anchor.anchor, "bends_bridged": [asdict(b) for b in r.ring_map_anchor.bends_bridged]},
        ring_passes=asdict(r.ring_passes),
    )
    if r.plausibility is not None:
        s["plausibility"] = r.plausibility
    if r.fusion is not None:
        s["fusion"] = r.fusion
    return s


def geometry_trusted(plausibility: dict | None) -> bool:
    """Whether the trajectory's geometry (elbows, chainages) may be reported (no verdict: yes)."""
    return plausibility is None or bool(plausibility.get("geometry_trusted", True))


def _defect_dict(d: Defect, plausibility: dict | None) -> dict:
    """A defect's summary.json form; on an untrusted trajectory without its chainage (the ring
    itself, its size and kind, stays true)."""
    out = d.to_dict()
    if not geometry_trusted(plausibility):
        for k in ("chainage_m", "chainage_ft"):
            if k in out:
                out[k] = None
        out["chainage_suppressed"] = "the trajectory is not trusted (see plausibility)"
    return out
