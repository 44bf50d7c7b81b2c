"""VILL-SLAM factor selection: which perception model the filter fuses, and when, and why.

* LiDAR: where the cylindrical regularity R of the scan's cylinder fit (inliers / cropped
  points) is at least ``regularity_on`` -- and the fit has ``n_points >= min_points`` and the
  sensor lies inside the fitted cylinder (``origin_inside``; in a tight elbow the best cylinder
  is the next straight) -- the cylinder-axis pseudo-measurement is used; elsewhere (elbows,
  junctions, defects, too few points) the KISS-ICP increment. A hysteresis band
  (``regularity_off < regularity_on``) keeps the choice from chattering on a noisy R.
* Camera: the visual velocity model is switched off while the image quality monitor
  (:class:`mapping.image_quality.ImageQualityMonitor`, contrast / sharpness / tracked features,
  with its own hysteresis) says the lens is fogged, and back on by itself when it clears. The
  monitor's state is handed in as a boolean with its cause (fusion does not import mapping).

Every switch is recorded: :meth:`FactorSelector.intervals` lists, per factor, each interval in
which it was *off* with its cause (``regularity 0.41 < 0.70``, ``not inside the fitted
cylinder``, ``fog: contrast 0.012 < 0.02``, ...), open intervals ending at the last time seen.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(slots=True)
class OffInterval:
    factor: str
    start_s: float
    end_s: float | None
    cause: str

    def as_dict(self, t_end: float) -> dict:
        return {
            "factor": self.factor,
            "start_s": self.start_s,
            "end_s": self.end_s if self.end_s is not None else t_end,
            "cause": self.cause,
        }


@dataclass
class FactorSelector:
    regularity_on: float = 0.7
    regularity_off: float = 0.6
    min_points: int = 200
    cylinder_enabled: bool = True
    icp_enabled: bool = True
    visual_enabled: bool = True
    use_cylinder: bool = False
    visual_on: bool = True
    t_last: float = 0.0
    _open: dict = field(default_factory=dict)
    _closed: list = field(default_factory=list)
    switches: int = 0

    # -- interval bookkeeping --------------------------------------------------------------
    def _off(self, factor: str, t: float, cause: str) -> None:
        if factor not in self._open:
            self._open[factor] = OffInterval(factor, t, None, cause)
            self.switches += 1

    def _on(self, factor: str, t: float) -> None:
        iv = self._open.pop(factor, None)
        if iv is not None:
            iv.end_s = t
            self._closed.append(iv)
            self.switches += 1

    def is_off(self, factor: str) -> bool:
        return factor in self._open

    # -- LiDAR -----------------------------------------------------------------------------
    def select_lidar(
        self, t: float, regularity: float | None, n_points: int = 0, origin_inside: bool = True
    ) -> str | None:
        """'cylinder', 'icp' or None (neither usable / enabled) for a scan at t (s)."""
        self.t_last = max(self.t_last, t)
        if regularity is None:
            good, cause = False, "no cylinder fit"
        elif n_points < self.min_points:
            good, cause = False, f"{n_points} points < {self.min_points}"
        elif not origin_inside:
            good, cause = False, "sensor not inside the fitted cylinder"
        else:
            thr = self.regularity_off if self.use_cylinder else self.regularity_on
            good = regularity >= thr
            cause = f"regularity {regularity:.2f} < {thr:.2f}"
        self.use_cylinder = good
        if not self.cylinder_enabled:
            self.use_cylinder = False
            self._off("cylinder_axis", t, "disabled")
        elif good:
            self._on("cylinder_axis", t)
        else:
            self._off("cylinder_axis", t, cause)
        if not self.icp_enabled:
            self._off("icp", t, "disabled")
        elif self.use_cylinder:
            self._off("icp", t, "cylinder regular: cylinder-axis model used")
        else:
            self._on("icp", t)
        if self.use_cylinder:
            return "cylinder"
        return "icp" if self.icp_enabled else None

    # -- camera ----------------------------------------------------------------------------
    def camera_state(self, t: float, usable: bool, cause: str = "") -> bool:
        """Feed the image quality monitor's verdict at t; returns whether visual velocity is fused."""
        self.t_last = max(self.t_last, t)
        if not self.visual_enabled:
            self._off("visual_velocity", t, "disabled")
            self.visual_on = False
            return False
        if usable:
            self._on("visual_velocity", t)
        else:
            self._off("visual_velocity", t, f"fog: {cause}" if cause else "fog")
        self.visual_on = usable
        return usable

    # -- report ----------------------------------------------------------------------------
    def intervals(self, t_end: float | None = None) -> list[dict]:
        te = self.t_last if t_end is None else t_end
        out = [iv.as_dict(te) for iv in self._closed] + [iv.as_dict(te) for iv in self._open.values()]
        return sorted(out, key=lambda d: (d["factor"], d["start_s"]))

    def summary(self, t_end: float | None = None) -> dict:
        ivs = self.intervals(t_end)
        by: dict[str, dict] = {}
        for d in ivs:
            b = by.setdefault(d["factor"], {"off_intervals": 0, "off_s": 0.0})
            b["off_intervals"] += 1
            b["off_s"] += d["end_s"] - d["start_s"]
        return {"switches": self.switches, "factors": by, "intervals": ivs}
