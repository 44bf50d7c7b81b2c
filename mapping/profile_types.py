"""Small frozen records exchanged by the profile analysis (:mod:`mapping.profile`, ``defects``, ``elbows``).

Conventions (see docs/profile.md):

* lengths in metres, sizes reported in mm only in ``*_mm`` fields and in ``to_dict()``;
* chainage = distance travelled along the trajectory plus the chainage of the start, metres;
* angular position around the pipe: ``angle`` clockwise from the crown (12 o'clock, W up) when
  looking along the direction of travel, so 90 deg = 3 o'clock = right-hand wall, 180 deg = invert.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from pipeodo.core.errors import PipeodoError
from pipeodo.core.units import M_PER_FT



class ProfileError(PipeodoError):
    """Profile input is unusable (wrong shape, no rings, trajectory does not cover a ring time)."""


def _vec(x, n: int, what: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    if a.shape != (n,) or not np.isfinite(a).all():
        raise ProfileError(f"RingObservation.{what}: expected {n} finite numbers, got {np.asarray(x).shape}")
    a.setflags(write=False)
    return a


@dataclass(frozen=True, slots=True)
class RingObservation:
    """One laser ring of a profiling frame, as the ring front-end hands it on.

    t_ns: frame time, int64 ns.
    points_B: (N, 3) wall points in the body frame B (they lie in the laser plane), metres.
    centre_B: (3,) fitted ring centre in B (where the pipe axis crosses the laser plane).
    diameter_m: fitted diameter (2 x semi-minor axis of the ellipse fit).
    semi_major_m, semi_minor_m: ellipse semi-axes, metres.
    quality: 0..1, e.g. the inlier fraction of the fit.
    axis_B: (3,) unit pipe-axis direction in B; ``None`` means the body x axis (the crawler
        drives along the pipe; a 2 deg pitch changes a radius by 0.06 %).
    """

    t_ns: int
    points_B: np.ndarray
    centre_B: np.ndarray
    diameter_m: float
    semi_major_m: float = float("nan")
    semi_minor_m: float = float("nan")
    quality: float = 1.0
    axis_B: np.ndarray | None = None

    def __post_init__(self) -> None:
        pts = np.asarray(self.points_B, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ProfileError(f"RingObservation.points_B at t_ns={self.t_ns}: expected (N, 3), got {pts.shape}")
        pts.setflags(write=False)
        object.__setattr__(self, "points_B", pts)
        object.__setattr__(self, "t_ns", int(self.t_ns))
        object.__setattr__(self, "centre_B", _vec(self.centre_B, 3, "centre_B"))
        if self.axis_B is not None:
            a = _vec(self.axis_B, 3, "axis_B")
            nrm = float(np.linalg.norm(a))
            if not nrm > 1e-9:
                raise ProfileError("RingObservation.axis_B: expected a non-zero direction")
            a = a / nrm
            a.setflags(write=False)
            object.__setattr__(self, "axis_B", a)


@dataclass(frozen=True, slots=True)
class Defect:
    """A local anomaly along the pipe.

    kind: "dislocation" (a joint offset: step in diameter and/or lateral centre offset),
        "bump" (abrupt inward protrusion: deposit, root, intruding joint ring) or
        "dent" (smooth deformation; ``direction`` says inward or outward).
    chainage_m: where it is (centre of the anomaly; for a dislocation the step location).
    size_mm: dislocation -> |diameter step| (or the lateral offset if larger); bump/dent -> height.
    confidence: 0..1 (0.5 at the detection threshold, -> 1 far above it).
    """

    kind: str
    chainage_m: float
    size_mm: float
    confidence: float
    angle_deg: float | None = None  # clock position (deg from crown, clockwise looking forward)
    length_m: float | None = None
    angular_width_deg: float | None = None
    diameter_step_mm: float | None = None  # signed: downstream minus upstream diameter
    lateral_offset_mm: float | None = None
    direction: str | None = None  # "inward" / "outward" for dents and bumps
    z_score: float = float("nan")

    @property
    def chainage_ft(self) -> float:
        return self.chainage_m / M_PER_FT

    def to_dict(self) -> dict:
        d = asdict(self)
        d["chainage_ft"] = self.chainage_ft
        return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in d.items()}


@dataclass(frozen=True, slots=True)
class Elbow:
    """A change of heading of the path: angle between the straights on either side."""

    chainage_m: float  # where half of the turn is done (the bend's midpoint)
    angle_deg: float
    confidence: float
    start_m: float
    end_m: float
    plane_normal_W: tuple[float, float, float] = field(default=(0.0, 0.0, 1.0))
    turn: str = "left"  # "left"/"right" (horizontal bends) or "up"/"down" (vertical), from the plane normal

    @property
    def chainage_ft(self) -> float:
        return self.chainage_m / M_PER_FT

    def to_dict(self) -> dict:
        d = asdict(self)
        d["plane_normal_W"] = list(self.plane_normal_W)
        d["chainage_ft"] = self.chainage_ft
        return d
