"""The check's own pass over the log: CAN, IMU, GPS, fog, and the laser rings (coarse to fine).

CAN frames -> encoder distance and losses; wheel odometry -> distance (the integral of its speed),
NaN and stuck; IMU samples -> saturation / NaN; GPS fixes; visual
frames -> fog monitor (every third, half-size grey decode) and ring-map colours; every
``stride``-th profiling frame -> laser ring -> profile + PLY (the coarse pass). Then, with
``refine``, defects are detected on the coarse profile and a second, full-rate pass reads only
the time windows around them (:func:`mapping.defects.refinement_windows`) to size them
(:func:`mapping.defects.refine_defects`): coarse-to-fine, so a short bump keeps its height.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mapping.defects import detect_defects, outside_elbows, refine_defects, refinement_windows
from mapping.image_quality import HALF_SIZE_THRESHOLDS, ImageQualityMonitor, measure_jpeg_half
from mapping.profile import Profile, ProfileBuilder, chainage_at, poses_at
from mapping.profile_types import Defect, Elbow
from mapping.ring_map import RingMapWriter
from pipeodo.app.check.progress import PassProgress
from pipeodo.app.check.result import HealthInterval
from pipeodo.app.check.rings import RingColours, RingMaker
from pipeodo.app.check.thresholds import (
    CHAINAGE_STEP_M,
    FOG_FRAME_STRIDE,
    RING_LOST_GAP_STRIDES,
    RING_SPACING_DIVISOR,
    STOP_MOVE_FRACTION,
    STOP_STRIDE_FACTOR,
    lateral_only,
)
from pipeodo.app.check.watch import CanHealth, EncoderDistance, ImuHealth, ImuWatch, TwistHealth, TwistWatch, runs
from pipeodo.core import lie
from pipeodo.core.camera import FisheyeCamera
from pipeodo.core.types import CanFrame, GpsFix, ImageFrame, ImuSample, TwistMeasurement

PLY_NAME = "ring_map.ply"


@dataclass
class LogPassResult:
    """What the log pass found. ``coarse`` / ``coarse_defects``: the coarse profile (3 rings or
    more) and every defect on it (elbows included), for the map's registration."""

    encoder_m: float | None = None
    wheel_odometry_m: float | None = None
    can: CanHealth | None = None
    twist: TwistHealth | None = None
    imu: ImuHealth | None = None
    fixes: list[GpsFix] = field(default_factory=list)
    fogged: list[HealthInterval] = field(default_factory=list)
    ring_lost: list[HealthInterval] = field(default_factory=list)
    ring_lost_fraction: float = 0.0
    n_profile: int = 0
    n_rings: int = 0
    n_refined: int = 0
    refine_windows_s: list[tuple[float, float]] = field(default_factory=list)
    coarse: Profile | None = None
    coarse_defects: list[Defect] | None = None
    profile: Profile | None = None
    defects: list[Defect] | None = None  # None: not detected yet (under 3 rings)
    ply: Path | None = None


class _Placer:
    """Ring poses and chainage on the trajectory."""

    def __init__(self, traj, start_chainage_m: float):
        self.traj = traj
        self.chain = chainage_at(traj, traj.t_s, start_chainage_m, CHAINAGE_STEP_M)
        self.t_lo, self.t_hi = traj.t_s[0], traj.t_s[-1]

    def covers(self, t_ns: int) -> bool:
        return bool(self.t_lo <= t_ns * 1e-9 <= self.t_hi)

    def chainage(self, t_ns: int) -> float:
        return float(np.interp(t_ns * 1e-9, self.traj.t_s, self.chain))

    def pose(self, t_ns: int):
        """(T_WB (4, 4), chainage m) at ``t_ns``."""
        R, p = poses_at(self.traj, [t_ns * 1e-9])
        return lie.se3_from_Rp(R[0], p[0]), self.chainage(t_ns)


class LogPass:
    """One pass over an open RunLog (see the module docstring); :meth:`run` returns a :class:`LogPassResult`.

    ``missing``: the sensors the log lacks; ``elbows``: not refined inside them; ``estimated``:
    the trajectory is an estimate (lateral-only steps are not refined); ``notes``: appended to."""

    def __init__(
        self,
        log,
        robot,
        traj,
        out: Path,
        *,
        stride: int,
        voxel_m: float,
        start_chainage_m: float,
        refine: bool,
        missing: list[str],
        notes: list[str],
        elbows: list[Elbow] | None,
        estimated: bool,
        progress: PassProgress,
    ):
        self.log, self.robot, self.traj, self.stride, self.refine = log, robot, traj, stride, refine
        self.notes, self.elbows, self.estimated, self.progress = notes, elbows, estimated, progress
        self.D = robot.pipe.nominal_diameter_m
        self.enc = EncoderDistance(robot) if "encoders" not in missing and robot.encoders else None
        self.camera = "camera" not in missing
        self.imu = ImuWatch(robot.imu, log.start_ns, robot.health.check) if "imu" not in missing else None
        self.twist = (TwistWatch(robot.wheel_odometry, log.start_ns, robot.health.check)
                      if "wheel_odometry" not in missing else None)
        self.types: set[type] = {
            t
            for t, on in (
                (CanFrame, self.enc is not None),
                (GpsFix, "gps" not in missing),
                (ImuSample, self.imu is not None),
                (TwistMeasurement, self.twist is not None),
                (ImageFrame, self.camera),
            )
            if on
        }
        self.res = LogPassResult()
        if not self.camera:
            notes.append("no camera: no laser rings, so no diameter, OOR, defects or ring map")
        cam = FisheyeCamera.from_config(robot.camera) if self.camera else None
        self.make = RingMaker(robot, cam) if self.camera else None
        self.colours = RingColours(robot, cam) if self.camera else None
        self.placer = _Placer(traj, start_chainage_m) if traj is not None else None
        self.builder = ProfileBuilder(self.D)
        self.fog = ImageQualityMonitor(HALF_SIZE_THRESHOLDS)
        self.ply = out / PLY_NAME
        self.writer = RingMapWriter(self.ply, voxel_m=voxel_m) if (traj is not None and self.camera) else None
        self.spacing_m = self.D / RING_SPACING_DIVISOR
        self.done: set[int] = set()  # stamps of the profiling frames the coarse pass tried
        self.fail_t: list[float] = []  # log seconds of profiling frames without a usable ring
        self.n_tried = 0
        self.n_visual = 0
        self.k = 0
        self.k_last, self.s_last = -(10**9), -np.inf
        self.enc_last_map = None  # encoder distance at the last ring written to the map

    def run(self) -> LogPassResult:
        if not self.types:
            return self.res
        self.progress.start("camera, CAN and GPS")
        for m in self.log.messages(types=self.types):
            self._feed(m)
        if self.res.n_rings >= 3:
            self._refine()
        if self.writer is not None:
            self.writer.close()
            self.res.ply = self.ply
        self.progress.update(1.0)
        self.progress.stop()
        self._finish()
        return self.res

    def _feed(self, m) -> None:
        if isinstance(m, ImuSample):
            self.imu.feed(m)
        elif isinstance(m, CanFrame):
            self.enc.feed(m)
        elif isinstance(m, TwistMeasurement):
            self.twist.feed(m)
        elif isinstance(m, GpsFix):
            self.res.fixes.append(m)
        elif isinstance(m, ImageFrame):
            if m.kind == "visual":
                self._visual(m)
            else:
                self._profile(m)

    def _visual(self, m) -> None:
        if self.n_visual % FOG_FRAME_STRIDE == 0:
            q = measure_jpeg_half(m.data)
            if q is not None:
                self.fog.update(m.t_ns, q)
        self.n_visual += 1
        self.colours.see(m)

    def _profile(self, m) -> None:
        """The coarse pass: rings by distance as well as by frame count: every ``stride``-th
        frame, or sooner once the crawler has moved D/12 (a fast crawler keeps its ring
        spacing), and at a stop (under D/48 moved) only every 8 ``stride``-th frame."""
        self.res.n_profile += 1
        self.k += 1
        if self.placer is None or not self.placer.covers(m.t_ns):
            return
        s_now = self.placer.chainage(m.t_ns)
        moved, since = s_now - self.s_last, self.k - self.k_last
        if not (
            moved >= self.spacing_m
            or (since >= self.stride and moved >= STOP_MOVE_FRACTION * self.spacing_m)
            or since >= STOP_STRIDE_FACTOR * self.stride
        ):
            return
        self.k_last, self.s_last = self.k, s_now
        self.progress.update((m.t_ns - self.log.start_ns) * 1e-9 / max(self.log.duration_s, 1e-9))
        self.n_tried += 1
        self.done.add(m.t_ns)
        got = self.make(m)
        if got is None:
            self.fail_t.append((m.t_ns - self.log.start_ns) * 1e-9)
            return
        ring, rp = got
        T, s_body = self.placer.pose(ring.t_ns)
        pts = self.builder.add(ring, T, s_body)
        self.res.n_rings += 1
        self._map(pts, rp)

    def _map(self, pts, rp) -> None:
        """The map takes a ring only once the wheels have turned since the last one: at a stop
        the rings repeat the same wall while the filter's pose may still move (a stop's
        correction: 0.4 m back and 0.25 m up on the gas main), and the profile keeps them. Without
        encoders the wheel odometry's distance says whether the wheels turned."""
        enc_now = self.enc.result() if self.enc is not None else None
        if enc_now is None and self.twist is not None:
            enc_now = self.twist.distance.result()
        if self.writer is None or not (
            enc_now is None
            or self.enc_last_map is None
            or abs(enc_now - self.enc_last_map) >= STOP_MOVE_FRACTION * self.spacing_m
        ):
            return
        self.enc_last_map = enc_now
        self.writer.add(pts.points_W, pts.chainage_m, self.colours.of(rp.points_B), pts.deviation_m)

    def _refine(self) -> None:
        """Defects on the coarse profile; the fine pass reads every profiling frame in the windows
        around those that are reported (not in elbows, not lateral-only on an estimate)."""
        res, start_ns = self.res, self.log.start_ns
        res.coarse = coarse = self.builder.finish()
        res.coarse_defects = defects = detect_defects(coarse)
        if self.elbows:  # not refined: dropped from the report (mapping.defects.outside_elbows)
            defects = outside_elbows(defects, self.elbows, self.D)[0]
        to_refine = [d for d in defects if not (self.estimated and lateral_only(d, self.D))]
        windows = refinement_windows(coarse, to_refine) if (self.refine and self.stride > 1) else []
        for a, b in windows:
            for m in self.log.messages(types={ImageFrame}, start_ns=a, end_ns=b):
                if m.kind != "profile" or m.t_ns in self.done or not self.placer.covers(m.t_ns):
                    continue
                got = self.make(m)
                if got is not None:
                    T, s_body = self.placer.pose(got[0].t_ns)
                    self.builder.add(got[0], T, s_body)
                    res.n_refined += 1
        res.profile = self.builder.finish() if res.n_refined else coarse
        res.defects = refine_defects(res.profile, defects, windows) if windows else defects
        res.refine_windows_s = [((a - start_ns) * 1e-9, (b - start_ns) * 1e-9) for a, b in windows]

    def _finish(self) -> None:
        res, start_ns, end_ns = self.res, self.log.start_ns, self.log.end_ns
        end_s = (end_ns - start_ns) * 1e-9
        for iv in self.fog.intervals:
            a = (iv.start_ns - start_ns) * 1e-9
            b = ((iv.end_ns if iv.end_ns is not None else end_ns) - start_ns) * 1e-9
            res.fogged.append(HealthInterval("camera", a, min(b, end_s), f"fogged ({iv.cause})"))
        if self.enc is not None:
            res.encoder_m = self.enc.result()
            res.can = self.enc.health()
        if self.imu is not None:
            res.imu = self.imu.health(gap_s=self.robot.health.check.merge_s)
        if self.twist is not None:
            res.wheel_odometry_m = self.twist.distance.result()
            res.twist = self.twist.health(gap_s=self.robot.health.check.merge_s)
        n_fail = len(self.fail_t)
        if n_fail:
            self.notes.append(f"{n_fail} of {self.n_tried} profiling frame(s) without a usable laser ring")
            lost_gap_s = RING_LOST_GAP_STRIDES * self.stride / self.robot.camera.rate_hz
            res.ring_lost = runs(self.fail_t, gap_s=max(self.robot.health.check.gap_min_s, lost_gap_s))
            res.ring_lost_fraction = n_fail / max(self.n_tried, 1)
        if res.n_rings:
            if res.profile is None:  # under 3 rings: no defects detected here
                res.profile = self.builder.finish()
        elif self.traj is None and self.camera:
            self.notes.append("no trajectory: laser rings cannot be placed along the pipe")
