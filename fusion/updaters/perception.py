"""Perception updates: laser-scaled visual velocity, cylinder-axis fits and KISS-ICP increments
(the last two through pose clones)."""

from __future__ import annotations

from fusion.models.cylinder_axis import CylinderAxisModel
from fusion.models.icp_increment import IcpIncrementModel
from fusion.models.measurement import Measurement, Rejection
from fusion.models.visual_velocity import VisualVelocityModel
from fusion.updaters.shared import FilterView, SharedUpdate


class PerceptionUpdater:
    """clone_slots: the clone slot of "cylinder_axis" and of "icp" (absent: that model is off)."""

    def __init__(self, f: FilterView, update: SharedUpdate, clone_slots: dict[str, int]):
        self.f = f
        self.update = update
        self.visual = VisualVelocityModel()
        slot = clone_slots.get("cylinder_axis")
        self.cylinder = CylinderAxisModel(f.layout, slot) if slot is not None else None
        slot = clone_slots.get("icp")
        self.icp = IcpIncrementModel(f.layout, slot) if slot is not None else None

    def snapshot(self) -> tuple:
        return (self.cylinder.snapshot() if self.cylinder is not None else None,
                self.icp.snapshot() if self.icp is not None else None)

    def restore(self, s: tuple) -> None:
        if self.cylinder is not None:
            self.cylinder.restore(s[0])
        if self.icp is not None:
            self.icp.restore(s[1])

    def cylinder_active(self, t: float) -> bool:
        return self.cylinder is not None and self.cylinder.active(t)

    def visual_velocity(self, m) -> Measurement | None:
        """Apply a :class:`pipeodo.core.types.BodyVelocity`; the measurement, None if unusable."""
        out = self.visual.measurement(m)
        if isinstance(out, Rejection):
            self.f.health.reject(self.visual.name, out.reason)
            return None
        self.update(self.visual.name, out)
        return out

    def cylinder_axis(self, t: float, m) -> bool:
        """Apply a :class:`pipeodo.core.types.CylinderAxisObservation`; True if fused."""
        cm = self.cylinder
        h = self.f.health
        if not h.enabled(cm.name, t):
            h.reject(cm.name, "switched_off")
            return False
        had = cm.ref
        out = cm.measurement(t, m, self.f.x, self.f.P)
        if isinstance(out, Rejection):
            if out.reason == "reference":
                if had is not None:
                    h.interval(cm.name, "window", had[0], t)
                h.fused[cm.name + ":references"] += 1
            else:
                h.reject(cm.name, out.reason)
            return False
        if not self.update(cm.name, out).accepted:
            return False
        cm.accepted(t)
        return True

    def icp_increment(self, t: float, m) -> bool:
        """Apply a :class:`pipeodo.core.types.RelativePose` and clone the pose at its scan (the
        start of the next increment); True if an update was tried."""
        im = self.icp
        h = self.f.health
        tried = False
        if h.enabled(im.name, t):
            out = im.measurement(m)
            if isinstance(out, Rejection):
                if out.reason != "not_converged":
                    h.reject(im.name, out.reason)
            else:
                self.update(im.name, out)
                tried = True
        else:
            h.reject(im.name, "switched_off")
        im.clone(m.t_ns, self.f.x, self.f.P)
        return tried
