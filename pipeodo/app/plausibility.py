"""Is the estimated path plausible? The estimate checked against what the data can support.

``pipeodo run`` and ``pipeodo check`` put the verdict in summary.json (``plausibility``) and print a
WARNING line when it is not ``ok``; the check suppresses the geometry (elbows, chainage of defects)
of a path it cannot trust. The exit status stays 0 (issue #14 adds ``--strict``).

Checks, each a :class:`Reason` with a stable ``code`` and a ``severity`` (``degraded`` or ``implausible``):

* ``nonfinite_path``: the path length is NaN/inf (implausible);
* ``faster_than_robot``: the path is longer than ``robot.crawler.max_speed_m_s`` times the duration
  (plus :data:`SPEED_SLACK_M`): the robot cannot have driven it (implausible); ``peak_speed``: over
  :data:`PEAK_WINDOW_S` the path moved faster than :data:`PEAK_FACTOR` times that speed (degraded);
* ``distance_mismatch``: the path against the distance a speed sensor measured (CAN encoders:
  the path of the odometer's distance; wheel odometry: the integral of the twist's speed):
  off by more than ``DISTANCE_DEGRADED_FRACTION`` of it + ``DISTANCE_SLACK_M`` (degraded), longer
  than ``DISTANCE_IMPLAUSIBLE_RATIO`` times it or shorter than its inverse (+- the slack; implausible);
* ``attitude_only``: no model that measures speed or displacement (encoder, wheel odometry, visual
  velocity, ICP) had an accepted update: attitude only, position unbounded (degraded, and
  ``position`` is ``"unbounded"``);
* ``speed_sensor_inconsistent``: a speed model's mean NIS above ``NIS_FACTOR`` times its
  dimension (its readings disagree with the IMU: wrong scale, slip, a wrong extrinsic; degraded);
* ``covariance_overconfident``: the final position sigma claims far less than the distance
  mismatch implies (above ``COVARIANCE_SIGMAS`` sigma + the slack; degraded).

:func:`assess` is a pure function of :class:`PlausibilityInputs`; :meth:`Plausibility.to_dict` is
the summary.json form: ``{"status", "position", "geometry_trusted", "reasons": [{code, severity,
message}], "measures": {...}}`` (docs/plausibility.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

OK, DEGRADED, IMPLAUSIBLE = "ok", "degraded", "implausible"
_RANK = {OK: 0, DEGRADED: 1, IMPLAUSIBLE: 2}

#: models whose updates bound the position along the path (a speed or a displacement)
SPEED_MODELS = ("encoder", "wheel_odometry", "visual_velocity", "icp")
SPEED_SLACK_M = 1.0  # added to max_speed * duration (a start-up transient, the estimate's jitter)
PEAK_WINDOW_S = 5.0
PEAK_FACTOR = 1.5
DISTANCE_SLACK_M = 1.0
DISTANCE_DEGRADED_FRACTION = 0.2
DISTANCE_IMPLAUSIBLE_RATIO = 2.0
NIS_FACTOR = 3.0
COVARIANCE_SIGMAS = 3.0


@dataclass(frozen=True)
class Reason:
    """One finding: a stable ``code`` (for tools and #14's integrity flag), its severity, a message."""

    code: str
    severity: str
    message: str

    def to_dict(self) -> dict:
        return {"code": self.code, "severity": self.severity, "message": self.message}


@dataclass(frozen=True)
class PlausibilityInputs:
    """What the verdict is made from.

    ``speed_distance_m``: distance per speed sensor the log has (``encoder``, ``wheel_odometry``),
    m; ``fused``: accepted updates per model (None: unknown, e.g. a trajectory read from a file);
    ``nis``: mean NIS and dimension per model (``{"mean", "dim"}``, as the estimator's summary);
    ``position_sigma_m``: the final position's largest standard deviation (None: unknown);
    ``peak_speed_m_s``: the path's fastest :data:`PEAK_WINDOW_S` (None: unknown)."""

    duration_s: float
    path_length_m: float | None
    max_speed_m_s: float
    speed_distance_m: dict[str, float] = field(default_factory=dict)
    fused: dict[str, int] | None = None
    nis: dict[str, dict] = field(default_factory=dict)
    position_sigma_m: float | None = None
    peak_speed_m_s: float | None = None


@dataclass
class Plausibility:
    """The verdict (module docstring)."""

    status: str = OK
    position: str = "bounded"
    reasons: list[Reason] = field(default_factory=list)
    measures: dict = field(default_factory=dict)

    def add(self, code: str, severity: str, message: str) -> None:
        self.reasons.append(Reason(code, severity, message))
        if _RANK[severity] > _RANK[self.status]:
            self.status = severity

    @property
    def geometry_trusted(self) -> bool:
        """Whether elbows and chainages of this path may be reported."""
        return self.status != IMPLAUSIBLE and self.position == "bounded"

    def warning(self) -> str | None:
        """The operator's WARNING line (None when ok)."""
        if self.status == OK:
            return None
        return f"WARNING: estimate {self.status.upper()}: " + "; ".join(r.message for r in self.reasons)

    def to_dict(self) -> dict:
        return {"status": self.status, "position": self.position, "geometry_trusted": self.geometry_trusted,
                "reasons": [r.to_dict() for r in self.reasons], "measures": dict(self.measures)}


def fused_speed_models(fused: dict[str, int]) -> list[str]:
    """The speed models (:data:`SPEED_MODELS`) with at least one accepted update (``encoder:wheel`` -> encoder)."""
    out = {k.split(":")[0] for k, n in fused.items() if n > 0}
    return [m for m in SPEED_MODELS if m in out]


def assess(inp: PlausibilityInputs) -> Plausibility:
    """The verdict on one path (module docstring)."""
    v = Plausibility()
    L = inp.path_length_m
    v.measures = {"path_length_m": L, "duration_s": inp.duration_s, "max_speed_m_s": inp.max_speed_m_s,
                  "speed_distance_m": dict(inp.speed_distance_m), "position_sigma_m": inp.position_sigma_m,
                  "peak_speed_m_s": inp.peak_speed_m_s}
    if inp.fused is not None:
        bounded = fused_speed_models(inp.fused)
        v.measures["speed_models_fused"] = bounded
        if not bounded:
            v.position = "unbounded"
            v.add("attitude_only", DEGRADED, "attitude only; position unbounded (no speed sensor fused: "
                  "no encoder, wheel odometry, visual velocity or ICP update)")
    if L is None:
        return v
    if not math.isfinite(L):
        v.add("nonfinite_path", IMPLAUSIBLE, f"path length is {L}")
        return v
    _speed(v, inp, L)
    mismatch = _distance(v, inp, L)
    _nis(v, inp)
    sig = inp.position_sigma_m
    if mismatch is not None and sig is not None and mismatch > COVARIANCE_SIGMAS * sig + DISTANCE_SLACK_M:
        v.add("covariance_overconfident", DEGRADED, f"final position sigma {sig:.2f} m, but the path and the "
              f"speed sensor differ by {mismatch:.1f} m")
    return v


def _speed(v: Plausibility, inp: PlausibilityInputs, L: float) -> None:
    vmax = inp.max_speed_m_s
    limit = vmax * inp.duration_s + SPEED_SLACK_M
    v.measures["max_plausible_path_m"] = limit
    if L > limit:
        v.add("faster_than_robot", IMPLAUSIBLE, f"path {L:.1f} m in {inp.duration_s:.0f} s (mean "
              f"{L / max(inp.duration_s, 1e-9):.2f} m/s) exceeds robot.crawler.max_speed_m_s = {vmax:g} m/s")
    elif inp.peak_speed_m_s is not None and inp.peak_speed_m_s > PEAK_FACTOR * vmax:
        v.add("peak_speed", DEGRADED, f"the path moves at {inp.peak_speed_m_s:.2f} m/s over {PEAK_WINDOW_S:g} s, "
              f"over {PEAK_FACTOR:g} x robot.crawler.max_speed_m_s = {vmax:g} m/s")


def _distance(v: Plausibility, inp: PlausibilityInputs, L: float) -> float | None:
    """Flag the path against each speed sensor's distance; the largest mismatch (None: no sensor)."""
    worst = None
    r = DISTANCE_IMPLAUSIBLE_RATIO
    for name, d in inp.speed_distance_m.items():
        if d is None or not math.isfinite(d):
            continue
        label = "encoder" if name == "encoder" else name.replace("_", " ")
        diff = abs(L - d)
        worst = diff if worst is None else max(worst, diff)
        text = f"path {L:.1f} m, {label} distance {d:.1f} m"
        if L > r * d + DISTANCE_SLACK_M or L < d / r - DISTANCE_SLACK_M:
            v.add("distance_mismatch", IMPLAUSIBLE, text)
        elif diff > DISTANCE_DEGRADED_FRACTION * d + DISTANCE_SLACK_M:
            v.add("distance_mismatch", DEGRADED, text)
    return worst


def _nis(v: Plausibility, inp: PlausibilityInputs) -> None:
    for name, s in inp.nis.items():
        if name.split(":")[0] not in ("encoder", "wheel_odometry"):
            continue
        mean, dim = s.get("mean"), s.get("dim") or 1
        if mean is not None and mean > NIS_FACTOR * dim:
            v.add("speed_sensor_inconsistent", DEGRADED, f"{name} NIS mean {mean:.1f} (dimension {dim}): its "
                  "readings disagree with the IMU (scale, slip or extrinsic)")


def peak_speed(t_s: np.ndarray, d_m: np.ndarray, window_s: float = PEAK_WINDOW_S) -> float | None:
    """The fastest mean speed over ``window_s`` of a cumulative distance ``d_m`` at times ``t_s``
    (None when the record is shorter than the window)."""
    t_s, d_m = np.asarray(t_s, np.float64), np.asarray(d_m, np.float64)
    if t_s.size < 2 or t_s[-1] - t_s[0] < window_s:
        return None
    t_s = t_s - t_s[0]  # log seconds: epoch stamps leave no room for small offsets
    grid = np.r_[np.arange(0.0, t_s[-1] - window_s, 0.5), t_s[-1] - window_s]
    a = np.interp(grid, t_s, d_m)
    b = np.interp(grid + window_s, t_s, d_m)
    return float(np.max(b - a) / window_s)


class TwistDistance:
    """Distance from wheel odometry: the integral of the twist's linear speed |v_B| (trapezoid
    between messages; a gap longer than ``max_step_s`` is not bridged)."""

    def __init__(self, max_step_s: float = 1.0):
        self.max_step_s = max_step_s
        self.distance_m = 0.0
        self.count = 0
        self._t: float | None = None
        self._s = 0.0

    def push(self, t_ns: int, v_B) -> None:
        s = float(np.linalg.norm(np.asarray(v_B, np.float64)))
        t = t_ns * 1e-9
        if not math.isfinite(s):
            return
        if self._t is not None and 0.0 < t - self._t <= self.max_step_s:
            self.distance_m += 0.5 * (s + self._s) * (t - self._t)
        if self._t is None or t > self._t:
            self._t, self._s = t, s
        self.count += 1

    def result(self) -> float | None:
        return self.distance_m if self.count >= 2 else None


class SpeedSensorDistances:
    """The distance each speed sensor of a log measured, for :func:`assess`: a session observer
    (:class:`pipeodo.app.session.SessionObserver`) summing the path of each encoder's distance
    (``|step|`` per reading: a reversing robot's path, not its net distance; the tether if there is
    one, else the mean over the wheels), and the wheel odometry's :class:`TwistDistance`
    (:meth:`on_twist`)."""

    def __init__(self, encoders=()):
        self.kind = {e.name: e.kind for e in encoders}
        self._last: dict[str, float] = {}
        self._path: dict[str, float] = {}
        self.twist = TwistDistance()

    def on_imu(self, sample) -> None:
        pass

    def on_frontend_output(self, output) -> None:
        pass

    def on_reading(self, reading, distance_m: float | None) -> None:
        if distance_m is None:
            return
        name = reading.source
        prev = self._last.get(name)
        self._last[name] = distance_m
        self._path[name] = self._path.get(name, 0.0) + (abs(distance_m - prev) if prev is not None else 0.0)

    def on_twist(self, m) -> None:
        self.twist.push(m.t_ns, m.v_B)

    def encoder_m(self) -> float | None:
        if not self._path:
            return None
        tethers = [d for n, d in self._path.items() if self.kind.get(n) == "tether"]
        vals = tethers or list(self._path.values())
        return float(sum(vals) / len(vals))

    def distances(self) -> dict[str, float]:
        """{"encoder": m, "wheel_odometry": m} for the sensors that reported."""
        out = {"encoder": self.encoder_m(), "wheel_odometry": self.twist.result()}
        return {k: v for k, v in out.items() if v is not None}
