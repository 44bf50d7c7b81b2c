"""Perception front-ends on log messages -> measurements the estimator takes.

``FrontEnds(robot, rates, enabled, motion)`` runs the geometry front-ends of :mod:`mapping` on
decoded log messages with a compute-aware decimation, and turns their outputs into
:mod:`pipeodo.core.types` measurements for :class:`fusion.estimator.Estimator`:

* profiling frames (``rates.ring_hz``): ``extract_ring`` -> ``triangulate_ring`` -> ``fit_ring``
  -> :class:`~pipeodo.core.types.RingProfile` (diameter, centre, tilt) and the local wall cylinder
  that scales the visual flow (its axis through this ring's centre and an earlier ring's, a
  quarter diameter back: a single ring's ellipse cannot tell an oval pipe from a tilt);
* visual frames (``rates.visual_hz``): image quality (contrast, sharpness, tracked features)
  -> :class:`mapping.image_quality.ImageQualityMonitor` -> :class:`fusion.factor_selection.FactorSelector`
  (fog switches the visual model off and on by itself); ``KltTracker`` ->
  ``estimate_body_velocity`` (gyro rotation over the pair from ``motion``) ->
  :class:`~pipeodo.core.types.BodyVelocity` stamped at the pair's midpoint; paused in bends (the body
  turned more than ``BEND_TURN_RAD`` in the last ``BEND_WINDOW_S``, or two ring chords disagreed
  by as much within ``BEND_HOLD_S``): the wall there is a torus, not the ring's cylinder;
* LiDAR scans (``rates.lidar_hz``): ``fit_cylinder`` (in B) -> factor selection on the
  cylindrical regularity R: :class:`~pipeodo.core.types.CylinderAxisObservation` where R is high,
  else a KISS-ICP increment (``IcpOdometry``, initial guess from ``motion``) ->
  :class:`~pipeodo.core.types.RelativePose` in B with its rank-deficient information. ICP runs only
  where it is selected (its map restarts when it is selected again), which is both what VILL-SLAM
  does and what keeps the LiDAR cost at one fit per scan in straight pipe.

Decimation keeps a frame when at least ``1/rate`` (minus half a source period) has passed
since the last one kept, so rates are met on average whatever the source rate.
``motion(t0_ns, t1_ns) -> T_B0B1`` is the estimator's predicted relative motion (pipeline:
``Estimator.relative_motion``); None: identity (the tests pass the truth).

This module wires :mod:`mapping` and :mod:`fusion` (like :mod:`pipeodo.app.pipeline`); costs per
stage are accumulated in ``FrontEnds.cost_s`` (process time) for the summary and the benchmarks.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from fusion.errors import EstimatorError
from pipeodo.core.errors import ConfigError, PipeodoError
from pipeodo.core.lie import so3_log
from pipeodo.core.types import (
    BodyVelocity,
    CameraIntrinsics,
    CylinderAxisObservation,
    ImageFrame,
    PointCloud,
    RelativePose,
    RingProfile,
)

from pipeodo.app.frontend_rates import FrontendRates, make_decimators
from pipeodo.app.lidar_increment import _se3_inv, increment_to_body

log = logging.getLogger(__name__)

FRONTENDS = ("ring", "visual_velocity", "cylinder_axis", "icp")
#: what a front-end's fit may raise on a degenerate input (a pipe end, water, a featureless wall): the
#: project's own errors, and a singular system in a least-squares step; the frame then gives no
#: measurement (counted in the stats). Anything else is a bug and propagates.
FRONTEND_FAILURES = (PipeodoError, np.linalg.LinAlgError)
BEND_WINDOW_S = 1.0  # the visual model pauses while the body turned more than BEND_TURN_RAD over this window
BEND_TURN_RAD = float(np.radians(3.0))  # a 1.5D elbow turns ~25 deg/s at 0.2 m/s; vibration ~0.5 deg per second
BEND_HOLD_S = 2.0  # ... and for this long after two ring chords disagreed by as much (the bend is ahead, in view)
CHORD_MAX_AGE_S = 10.0  # an anchor ring older than this (rings lost in fog) is dropped: the chord restarts


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.arccos(np.clip(a @ b / max(float(np.linalg.norm(a) * np.linalg.norm(b)), 1e-12), -1.0, 1.0)))


@dataclass
class FrontendStats:
    frames: dict = field(default_factory=lambda: {"profile": 0, "visual": 0, "lidar": 0})
    processed: dict = field(default_factory=lambda: {"ring": 0, "visual": 0, "lidar": 0})
    outputs: dict = field(default_factory=lambda: {"ring": 0, "visual_velocity": 0, "cylinder_axis": 0, "icp": 0})
    failures: dict = field(default_factory=dict)

    def fail(self, key: str) -> None:
        self.failures[key] = self.failures.get(key, 0) + 1


class FrontEnds:
    """Decimated perception front-ends; :meth:`process` returns the measurements of one message."""

    def __init__(self, robot, *, rates: FrontendRates | None = None, enabled=FRONTENDS, motion=None,
                 regularity_on: float = 0.7, regularity_off: float = 0.6, min_points: int = 200, image_filter=None):
        import cv2

        from fusion.factor_selection import FactorSelector
        from mapping.image_quality import ImageQualityMonitor
        from mapping.klt import KltTracker
        from mapping.ring_triangulate import LaserPlane
        from pipeodo.core.camera import FisheyeCamera

        cv2.setNumThreads(1)
        bad = sorted(set(enabled) - set(FRONTENDS))
        if bad:
            raise ConfigError(f"front-ends: unknown {bad}; valid: {list(FRONTENDS)}")
        self.robot = robot
        self.enabled = set(enabled)
        self.rates = rates or FrontendRates()
        self.motion = motion
        self.image_filter = image_filter  # e.g. a fog model in tools/ablation.py: img -> img
        self.camera = FisheyeCamera.from_config(robot.camera)
        self.plane = LaserPlane.from_config(robot.laser)
        self.T_BC = robot.camera.T_BC.matrix()
        self.T_BL = robot.lidar.T_BL.matrix()
        self.T_LB = _se3_inv(self.T_BL)
        self.dec_ring, self.dec_vis, self.dec_lidar = make_decimators(robot, self.rates, self.enabled)
        self.selector = FactorSelector(
            regularity_on=regularity_on,
            regularity_off=regularity_off,
            min_points=min_points,
            cylinder_enabled="cylinder_axis" in self.enabled,
            icp_enabled="icp" in self.enabled,
            visual_enabled="visual_velocity" in self.enabled,
        )
        self.monitor = ImageQualityMonitor()
        from mapping.klt import KltParams

        self.klt = KltTracker(KltParams(max_corners=200, min_tracks=10 ** 6))
        self._pair_first: int | None = None
        self._set_visual_camera(self.camera)
        self.wall_B = None
        self._wall_t_ns = -(1 << 62)
        self._wall_sigma = 0.0
        self._ring_anchor: tuple[int, np.ndarray] | None = None  # (t_ns, ring centre in B then): chord origin
        self._chord_axis: np.ndarray | None = None  # last chord axis, in the anchor ring's body frame
        self._bend_seen_ns = -(1 << 62)  # last time two successive ring chords turned by more than BEND_TURN_RAD
        self.icp = None
        self._icp_prev_ns: int | None = None
        self._last_lidar_choice: str | None = None
        self.stats = FrontendStats()
        self.cost_s = {
            "decode": 0.0,
            "ring": 0.0,
            "klt": 0.0,
            "quality": 0.0,
            "visual_velocity": 0.0,
            "cylinder": 0.0,
            "icp": 0.0,
        }
        self.t0_ns: int | None = None

    # ------------------------------------------------------------------ dispatch
    def process(self, m) -> list:
        if self.t0_ns is None:
            self.t0_ns = int(m.t_ns)
        if isinstance(m, ImageFrame):
            if m.kind == "profile":
                self.stats.frames["profile"] += 1
                return self._profile(m) if self.dec_ring.keep(m.t_ns) else []
            self.stats.frames["visual"] += 1
            if self._pair_first is not None:
                return self._visual(m)  # second frame of a pair
            if self.dec_vis.keep(m.t_ns):
                self._visual_first(m)
            return []
        if isinstance(m, PointCloud):
            self.stats.frames["lidar"] += 1
            return self._lidar(m) if self.dec_lidar.keep(m.t_ns) else []
        if isinstance(m, CameraIntrinsics):
            from pipeodo.core.camera import FisheyeCamera

            if m.model == "equidistant":
                self.camera = FisheyeCamera(
                    m.width,
                    m.height,
                    m.fx,
                    m.fy,
                    m.cx,
                    m.cy,
                    tuple(m.distortion)[:4] if len(m.distortion) >= 4 else (0.0,) * 4,
                )
                self._set_visual_camera(self.camera)
        return []

    def _set_visual_camera(self, cam) -> None:
        """The camera model of the (scaled) visual frames (:meth:`FisheyeCamera.scaled`)."""
        s = self.rates.visual_scale
        if s not in (1.0, 0.5, 0.25):
            raise ConfigError(f"front-ends: visual_scale {s} must be 1, 0.5 or 0.25 (JPEG decoder scaling)")
        self.vis_camera = cam.scaled(s)

    def _decode_visual(self, m: ImageFrame) -> np.ndarray:
        import cv2

        s = self.rates.visual_scale
        if s == 1.0:
            return self._decode(m)
        c0 = time.process_time()
        flag = cv2.IMREAD_REDUCED_GRAYSCALE_2 if s == 0.5 else cv2.IMREAD_REDUCED_GRAYSCALE_4
        img = cv2.imdecode(np.frombuffer(m.data, dtype=np.uint8), flag)
        self.cost_s["decode"] += time.process_time() - c0
        if img is None:
            from pipeodo.core.errors import LogError

            raise LogError(f"image at t={m.t_ns} ns ({m.kind}) could not be decoded as {m.format}")
        return img if self.image_filter is None else self.image_filter(img)

    def _ts(self, t_ns: int) -> float:
        return (int(t_ns) - (self.t0_ns or 0)) * 1e-9

    def _motion(self, t0_ns: int, t1_ns: int) -> np.ndarray:
        if self.motion is None:
            return np.eye(4)
        try:
            return np.asarray(self.motion(int(t0_ns), int(t1_ns)), dtype=np.float64)
        except EstimatorError as exc:  # the estimator is not initialised yet
            log.debug("motion prediction %d..%d unavailable: %s", t0_ns, t1_ns, exc)
            return np.eye(4)

    def _decode(self, m: ImageFrame) -> np.ndarray:
        c0 = time.process_time()
        img = m.decode()
        self.cost_s["decode"] += time.process_time() - c0
        return img if self.image_filter is None else self.image_filter(img)

    # ------------------------------------------------------------------ laser ring
    def _profile(self, m: ImageFrame) -> list:
        from mapping.circle_fit import fit_ring
        from mapping.ring_extract import extract_ring
        from mapping.ring_triangulate import triangulate_ring
        from mapping.visual_velocity import wall_from_ring

        img = self._decode(m)
        c0 = time.process_time()
        self.stats.processed["ring"] += 1
        try:
            px = extract_ring(img, (self.camera.cx, self.camera.cy), stripe_width_px=self.robot.laser.stripe_width_px)
            pts = triangulate_ring(px.uv, self.camera, self.plane, self.T_BC)
            fit = fit_ring(pts.plane_xy, self.robot.laser.stripe_sigma_m) if len(pts.plane_xy) >= 20 else None
        except FRONTEND_FAILURES as exc:  # a degenerate ring (pipe end, water) is no ring
            log.debug("ring at %d: %s", m.t_ns, exc)
            fit = None
        out = []
        if fit is None:
            self.stats.fail("ring:no_fit")
        else:
            hint = self.wall_B.axis if self.wall_B is not None else (1.0, 0.0, 0.0)
            try:
                wall = self._wall_axis_by_chord(wall_from_ring(fit, self.plane, self.T_BC, hint), int(m.t_ns))
                self.wall_B, self._wall_t_ns = wall, int(m.t_ns)
                self._wall_sigma = fit.diameter_sigma_m / max(fit.diameter_m, 1e-9)
                out.append(
                    RingProfile(
                        t_ns=int(m.t_ns),
                        diameter_m=float(fit.diameter_m),
                        diameter_sigma_m=float(fit.diameter_sigma_m),
                        min_diameter_m=float(fit.min_diameter_m),
                        max_diameter_m=float(fit.max_diameter_m),
                        centre_B=np.asarray(wall.point),
                        tilt_rad=float(fit.tilt_rad),
                        n_points=int(fit.inliers.sum()),
                    )
                )
                self.stats.outputs["ring"] += 1
            except FRONTEND_FAILURES as exc:
                log.debug("wall model at %d: %s", m.t_ns, exc)
                self.stats.fail("ring:wall_model")
        self.cost_s["ring"] += time.process_time() - c0
        return out

    def _wall_axis_by_chord(self, wall, t_ns: int):
        """The wall cylinder with its axis through this ring's centre and an earlier one's.

        The ring's own tilt (ellipse) is kept only until the crawler has moved a quarter diameter
        from the anchor ring; then the chord between the two centres (through the filter's motion)
        gives the axis (:func:`mapping.visual_velocity.axis_from_ring_chord`), and this ring
        becomes the anchor. In between (short chord, e.g. at a stop) the last chord axis is kept,
        rotated into the current body frame. An anchor older than ``CHORD_MAX_AGE_S`` starts over.
        """
        from mapping.visual_velocity import WallCylinder, axis_from_ring_chord

        D = 2.0 * wall.radius
        anchor = self._ring_anchor
        if anchor is not None and (t_ns - anchor[0]) * 1e-9 > CHORD_MAX_AGE_S:
            # no ring for a while (fog, laser lost): the filter's motion since then is no base
            # for a chord, and it may reach past the history the estimator keeps
            anchor = self._ring_anchor = self._chord_axis = None
        if anchor is None:
            self._ring_anchor = (t_ns, wall.point)
            return wall
        T01 = self._motion(anchor[0], t_ns)
        hint = wall.axis if self._chord_axis is None else T01[:3, :3].T @ self._chord_axis  # kept in the anchor's frame
        axis = axis_from_ring_chord(anchor[1], wall.point, T01, hint, 0.25 * D)
        if axis is not None and self._chord_axis is not None and _angle(axis, hint) > BEND_TURN_RAD:
            self._bend_seen_ns = t_ns  # the pipe axis turns between the rings: a bend at the laser plane
        if axis is not None:
            self._ring_anchor = (t_ns, wall.point)
            self._chord_axis = axis
            return WallCylinder.make(wall.point, axis, wall.radius)
        if self._chord_axis is not None:
            return WallCylinder.make(wall.point, hint, wall.radius)
        return wall

    # ------------------------------------------------------------------ visual velocity
    def _visual_first(self, m: ImageFrame) -> None:
        """First frame of a pair: quality check; corners detected afresh (a pair spans one frame period)."""
        from mapping.image_quality import measure

        img = self._decode_visual(m)
        self.stats.processed["visual"] += 1
        c0 = time.process_time()
        ok = self.monitor.update(int(m.t_ns), measure(img, None))
        self.cost_s["quality"] += time.process_time() - c0
        use = self.selector.camera_state(self._ts(m.t_ns), ok, self.monitor._cause)
        if not use:
            return
        c0 = time.process_time()
        self.klt.reset()
        self.klt.step(img)
        self.cost_s["klt"] += time.process_time() - c0
        self._pair_first = int(m.t_ns)

    def _visual(self, m: ImageFrame) -> list:
        """Second frame of a pair: track, check quality with the tracked count, estimate v_B."""
        from mapping.image_quality import measure
        from mapping.visual_velocity import estimate_body_velocity

        t_prev, self._pair_first = self._pair_first, None
        img = self._decode_visual(m)
        self.stats.processed["visual"] += 1
        c0 = time.process_time()
        pair = self.klt.step(img, detect=False)  # a pair's second frame: corners start afresh with the next pair
        self.cost_s["klt"] += time.process_time() - c0
        c0 = time.process_time()
        ok = self.monitor.update(int(m.t_ns), measure(img, len(pair.uv0) if pair is not None else 0))
        self.cost_s["quality"] += time.process_time() - c0
        use = self.selector.camera_state(self._ts(m.t_ns), ok, self.monitor._cause)
        if not use or pair is None:
            return []
        if self.wall_B is None or int(m.t_ns) - self._wall_t_ns > 2_000_000_000:
            self.stats.fail("visual:no_wall_model")
            return []
        c0 = time.process_time()
        dt = (int(m.t_ns) - t_prev) * 1e-9
        T01 = self._motion(t_prev, int(m.t_ns))
        turn = float(np.linalg.norm(so3_log(self._motion(int(m.t_ns) - int(BEND_WINDOW_S * 1e9), int(m.t_ns))[:3, :3])))
        if turn > BEND_TURN_RAD or int(m.t_ns) - self._bend_seen_ns < int(BEND_HOLD_S * 1e9):
            # in a bend the wall is a torus, not the ring's cylinder: depths and so the speed are off
            # by a few percent (elbows-12in: +1..+4 %); the encoder carries the distance through it
            self.cost_s["visual_velocity"] += time.process_time() - c0
            self.stats.fail("visual:in_bend")
            return []
        try:
            vv = estimate_body_velocity(
                pair.uv0,
                pair.uv1,
                dt,
                self.vis_camera,
                self.wall_B,
                self.T_BC,
                T01[:3, :3],
                depth_scale_sigma=self._wall_sigma,
                patch_sigma_px=self.klt.params.refine_sigma_px,
            )
        except FRONTEND_FAILURES as exc:
            log.debug("visual velocity at %d: %s", m.t_ns, exc)
            vv = None
        self.cost_s["visual_velocity"] += time.process_time() - c0
        if vv is None:
            self.stats.fail("visual:no_estimate")
            return []
        self.stats.outputs["visual_velocity"] += 1
        return [
            BodyVelocity(
                t_ns=(t_prev + int(m.t_ns)) // 2,
                v_B=np.asarray(vv.v_B),
                covariance=np.asarray(vv.cov),
                t0_ns=t_prev,
                t1_ns=int(m.t_ns),
                n_features=int(vv.translation.n_used),
            )
        ]

    # ------------------------------------------------------------------ LiDAR
    def _lidar(self, m: PointCloud) -> list:
        from fusion.models.cylinder_axis import perp_basis
        from mapping.cylinder_fit import fit_cylinder

        self.stats.processed["lidar"] += 1
        L = self.robot.lidar
        t = self._ts(m.t_ns)
        c0 = time.process_time()
        try:
            fit = fit_cylinder(m.points_L, crop_min_m=L.crop_min_m, crop_max_m=L.crop_max_m)
        except FRONTEND_FAILURES as exc:
            log.debug("cylinder fit at %d: %s", m.t_ns, exc)
            fit = None
        fit_B = fit.transformed(self.T_BL) if fit is not None else None
        self.cost_s["cylinder"] += time.process_time() - c0
        choice = self.selector.select_lidar(
            t,
            fit_B.regularity if fit_B is not None else None,
            fit_B.n_points if fit_B is not None else 0,
            fit_B.origin_inside if fit_B is not None else False,
        )
        out = []
        if choice == "cylinder":
            a = np.asarray(fit_B.axis, dtype=np.float64)
            if a[0] < 0:
                a = -a
            E = perp_basis(a)
            out.append(
                CylinderAxisObservation(
                    t_ns=int(m.t_ns),
                    axis_B=a,
                    offset_B=np.asarray(fit_B.offset_from_axis()),
                    basis_B=E,
                    covariance=fit_B.cov_tilt_offset(E),
                    radius_m=float(fit_B.radius),
                    regularity=float(fit_B.regularity),
                    n_points=int(fit_B.n_points),
                    origin_inside=bool(fit_B.origin_inside),
                )
            )
            self.stats.outputs["cylinder_axis"] += 1
        elif choice == "icp":
            out.extend(self._icp_step(m))
        self._last_lidar_choice = choice
        return out

    def _icp_step(self, m: PointCloud) -> list:
        from mapping.icp import IcpOdometry

        c0 = time.process_time()
        L = self.robot.lidar
        if self.icp is None or self._last_lidar_choice != "icp":
            self.icp = IcpOdometry(min_range_m=L.crop_min_m, max_range_m=L.crop_max_m, sigma_m=L.range_noise_m)
            self._icp_prev_ns = None
        t_prev = self._icp_prev_ns
        if t_prev is None:
            inc = self.icp.register(m.points_L)
        else:
            T_pred_B = self._motion(t_prev, int(m.t_ns))
            inc = self.icp.register(m.points_L, self.T_LB @ T_pred_B @ self.T_BL)
        self._icp_prev_ns = int(m.t_ns)
        self.cost_s["icp"] += time.process_time() - c0
        if t_prev is None or not inc.converged:
            return [
                RelativePose(
                    t_ns=int(m.t_ns),
                    t0_ns=int(t_prev or m.t_ns),
                    T_B0B1=np.eye(4),
                    information=np.zeros((6, 6)),
                    covariance=np.eye(6),
                    converged=False,
                )
            ]
        T_B, info_B, cov_B = increment_to_body(inc.T_prev_curr, inc.information, inc.cov, self.T_BL)
        # the information without the degenerate directions' normal-estimation noise (as inc.cov)
        self.stats.outputs["icp"] += 1
        return [
            RelativePose(
                t_ns=int(m.t_ns), t0_ns=int(t_prev), T_B0B1=T_B, information=info_B, covariance=cov_B, converged=True
            )
        ]

    # ------------------------------------------------------------------ report
    def fog_intervals(self) -> list[dict]:
        t0 = self.t0_ns or 0
        return [
            {
                "start_s": (iv.start_ns - t0) * 1e-9,
                "end_s": None if iv.end_ns is None else (iv.end_ns - t0) * 1e-9,
                "cause": iv.cause,
            }
            for iv in self.monitor.intervals
        ]

    def summary(self, t_end_s: float | None = None) -> dict:
        return {
            "rates_hz": {"ring": self.rates.ring_hz, "visual": self.rates.visual_hz, "lidar": self.rates.lidar_hz},
            "enabled": sorted(self.enabled),
            "frames": dict(self.stats.frames),
            "processed": dict(self.stats.processed),
            "outputs": dict(self.stats.outputs),
            "failures": dict(self.stats.failures),
            "cpu_s": {k: round(v, 4) for k, v in self.cost_s.items()},
            "fog_intervals": self.fog_intervals(),
            "selection": self.selector.summary(t_end_s),
        }
