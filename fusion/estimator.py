"""The library API of the ES-UKF: ``Estimator(robot)``, ``feed``, ``pose_at``, ``relative_motion``,
``reanchor``, ``health`` / ``stats``. The class routes data between its parts:

* :class:`fusion.input_checks.ImuInputChecks` checks each IMU sample (an ``ImuInputMonitor``);
* :class:`fusion.propagator.Propagator` owns the IMU buffer and integrates it;
* other measurements wait in :class:`fusion.queue.MeasurementQueue` until the IMU covers their time,
  then go to their updater (:mod:`fusion.updaters`), each of which calls the one shared update;
* :class:`fusion.records.Records` keeps the trajectory (every IMU sample time reached) and odometry
  rows (every fused encoder / twist / visual-velocity time) and answers queries in the past;
* late measurements (within ``robot.filter.max_lag_s``) rewind to a :class:`fusion.snapshot.Snapshot`
  and replay; with no other measurement the buffer is integrated on a tick grid of ``chunk`` samples.

Times: int64 ns at the API; inside, float64 seconds since the first measurement (``t0_ns``).
"""

from __future__ import annotations

import logging

import numpy as np

from fusion import input_checks as checks
from fusion.errors import EstimatorError
from fusion.frozen_gyro import FrozenGyroHold
from fusion.health import Health
from fusion.init import Initialiser, reanchor_state
from fusion.propagation import noise_densities
from fusion.propagator import Propagator
from fusion.queries import EstimateQueries
from fusion.queue import MeasurementQueue
from fusion.records import ODO_COLS, Records, state_summary
from fusion.snapshot import Snapshot
from fusion.state import Layout
from fusion.updaters.gravity import GravityTick, GravityUpdater
from fusion.updaters.kinematics import KinematicUpdater
from fusion.updaters.perception import PerceptionUpdater
from fusion.updaters.shared import SharedUpdate
from fusion.updaters.straight_pipe import StraightPipeUpdater
from pipeodo.core.types import (
    BodyVelocity,
    CylinderAxisObservation,
    EncoderReading,
    ImuSample,
    PoseWithCovariance,
    RelativePose,
    RingProfile,
    TwistMeasurement,
)

__all__ = ["ALL_SENSORS", "BASE_SENSORS", "ODO_COLS", "PERCEPTION", "Estimator", "EstimatorError"]
log = logging.getLogger(__name__)

BASE_SENSORS = ("imu", "encoder", "wheel_odometry", "zupt", "nonholonomic", "straight_pipe", "gravity")
PERCEPTION = ("visual_velocity", "cylinder_axis", "icp")
ALL_SENSORS = BASE_SENSORS + PERCEPTION
# queue: (health source, rank among equal stamps, sensor that must be on, source in the key?)
_ROUTES = {
    EncoderReading: ("encoder", 0, ("encoder", "zupt", "nonholonomic"), True),
    # a twist is fused with "wheel_odometry"; with "zupt" / "nonholonomic" it is also their witness
    TwistMeasurement: ("wheel_odometry", 1, ("wheel_odometry", "zupt", "nonholonomic"), False),
    BodyVelocity: ("visual_velocity", 2, ("visual_velocity",), True),
    CylinderAxisObservation: ("cylinder_axis", 3, ("cylinder_axis",), True),
    RelativePose: ("icp", 4, ("icp",), True),
}
_TICK = -1  # queue rank of propagation ticks
_GRAVITY = 9  # queue rank of the tilt updates' grid (after every measurement of the same stamp)


class Estimator(EstimateQueries):
    """Error-state UKF over IMU, CAN encoders, wheel odometry, ZUPT and the crawler constraints.

    robot: :class:`pipeodo.core.config.RobotDescription`. sensors: subset of :data:`ALL_SENSORS`
    (None: :data:`BASE_SENSORS`, i.e. without the perception models, which only cost state when
    asked for: each of cylinder_axis and icp adds a pose clone); "straight_pipe" assumes a network of
    straight pipes joined by elbows. init_pose: start from an external pose instead of the static
    interval. record: keep the trajectory and odometry rows. estimate_accel_scale: carry the
    accelerometer scale errors k_a (3 states). refine_window: refine a keyframe window when compute
    allows (``refine_budget_fraction`` of the time). cylinder_replaces_straight: the straight-pipe
    update stands aside while the cylinder-axis model fuses.
    """

    def __init__(self, robot, *, sensors=None, init_pose: PoseWithCovariance | None = None, init_velocity_W=None,
                 record: bool = True, chunk: int = 64, estimate_accel_scale: bool = False, refine_window: bool = False,
                 refine_budget_fraction: float = 0.3, cylinder_replaces_straight: bool = True):
        self.robot = robot
        fc = robot.filter
        self.sensors = set(sensors) if sensors is not None else set(BASE_SENSORS)
        unknown = self.sensors - set(ALL_SENSORS)
        if unknown:
            raise EstimatorError(f"unknown sensor(s) {sorted(unknown)}; expected a subset of {list(ALL_SENSORS)}")
        # clone slots: straight pipe (slot 0, as StraightPipeModel expects), cylinder reference, ICP scan
        slots = [s for s in ("straight_pipe", "cylinder_axis", "icp") if s in self.sensors]
        wheel_scale = "wheel_odometry" in self.sensors and robot.wheel_odometry.scale_prior_sigma > 0.0
        self.layout = Layout(n_encoders=len(robot.encoders), n_clones=len(slots), accel_scale=estimate_accel_scale,
                             wheel_scale=wheel_scale)
        self.max_lag_ns = round(fc.max_lag_s * 1e9)
        self.health = Health()
        self.queue = MeasurementQueue(self.max_lag_ns)
        self.propagator = Propagator(robot.imu, self.layout, per_sample=fc.covariance_propagation == "per_sample",
                                     monitor=robot.health.estimator)
        # samples arrive in I; the filter works in B's axes (rotated after the input checks)
        R_BI = np.asarray(robot.imu.T_BI.matrix())[:3, :3]
        self.R_BI: np.ndarray | None = None if np.array_equal(R_BI, np.eye(3)) else R_BI
        self.gap_ns = int(self.propagator.gap_s * 1e9)
        self.input_checks: checks.ImuInputMonitor = checks.ImuInputChecks(robot.imu, self.health, self.propagator.gap_s,
                                                                                   robot.health.estimator)
        self.records = Records(record)
        self.rings: list[RingProfile] = []
        self.update = SharedUpdate(self, fc.chi2_gate_probability)
        self.kinematics = KinematicUpdater(self, self.update, robot, self.sensors)
        self.perception = PerceptionUpdater(self, self.update, {s: i for i, s in enumerate(slots)})
        replaced = self.perception.cylinder_active if cylinder_replaces_straight else (lambda t: False)
        self.straight = (StraightPipeUpdater(self, self.update, robot, replaced) if "straight_pipe" in self.sensors
                         else None)
        self.link = None
        if refine_window:
            if self.propagator.t_BI is not None:
                raise EstimatorError(
                    f"refine_window: the keyframe window's IMU preintegration does not model the IMU lever arm "
                    f"(robot.imu.T_BI.translation_m = {tuple(robot.imu.T_BI.translation_m)}); run without "
                    "refine_window (--refine-window) for a robot whose IMU is not at the body origin")
            from fusion.window_link import WindowLink

            self.link = WindowLink(robot, refine_budget_fraction)
        self.initialiser = Initialiser(robot, self.layout, init_pose, init_velocity_W, self.max_lag_ns)
        self.propagator.q = noise_densities(robot.imu, fc)  # with the bias-walk floors of robot.filter
        self.gravity = GravityUpdater(self, self.update, robot) if "gravity" in self.sensors else None
        self._next_gravity_ns = 0
        # propagation ticks on a fixed absolute time grid (deterministic under reordering)
        self.tick_ns = round(chunk / robot.imu.rate_hz * 1e9)
        self._next_tick_ns = 0
        self.init_ns = -1
        self.t0_ns: int | None = None
        self.initialised = False
        self.x: np.ndarray | None = None
        self.P: np.ndarray | None = None
        self.t_s = 0.0
        self.rewinds = 0
        self.frozen_gyro = FrozenGyroHold(self.R_BI)
        self._latest_ns: int | None = None

    # ------------------------------------------------------------------ parts, as attributes
    imu = property(lambda self: self.propagator.buffer, doc="The IMU buffer (:class:`fusion.imu_buffer.ImuBuffer`).")
    k = property(lambda self: self.propagator.k, doc="Index of the last IMU sample integrated.")
    encoders = property(lambda self: self.kinematics.encoders)
    window = property(lambda self: self.link.window if self.link is not None else None)
    scheduler = property(lambda self: self.link.scheduler if self.link is not None else None)
    record = property(lambda self: self.records.enabled)
    n_rec = property(lambda self: self.records.n_rec)
    n_odo = property(lambda self: self.records.n_odo)
    rec_t = property(lambda self: self.records.rec_t)
    odo = property(lambda self: self.records.odo)
    rec_base = property(lambda self: self.records.rec_base)
    odo_base = property(lambda self: self.records.odo_base)
    imu_t = property(lambda self: self.propagator.buffer.t)

    # ------------------------------------------------------------------ feeding
    def feed(self, m) -> None:
        """Hand one measurement to the filter (any order within the lag)."""
        if isinstance(m, ImuSample):
            if "imu" in self.sensors:
                self._feed_imu(m.t_ns, m.gyro_B, m.accel_B)
            return
        route = _ROUTES.get(type(m))
        if route is None:
            if isinstance(m, RingProfile):
                self.health.receive("ring_profile")
                self.rings.append(m)
            elif isinstance(m, PoseWithCovariance):
                self.reanchor(m)
            else:
                self.health.receive(type(m).__name__)
            return
        src, rank, needs, keyed = route
        if not any(s in self.sensors for s in needs):
            return
        if src == "encoder":
            src = f"encoder:{m.source}"
        self.health.receive(src)
        t_ns = int(m.t_ns)
        if self.t0_ns is None:
            self.t0_ns = t_ns
        self._latest_ns = t_ns if self._latest_ns is None else max(self._latest_ns, t_ns)
        self._queue(src, (t_ns, rank, m.source if keyed else ""), m)

    def _queue(self, src: str, key: tuple, m) -> None:
        """Queue a measurement; one older than the filter time rewinds and replays (within the lag)."""
        t_ns = key[0]
        t_lag = self._ns(self.t_s) - self.max_lag_ns
        late = self.initialised and t_ns < self._ns(self.t_s)
        before_start = t_ns <= self.init_ns and t_ns >= t_lag  # a reference reading: replay from the start
        if late and not before_start and (t_ns < t_lag or self.queue.is_known(key)):
            self.health.reject_input(src, "too_late" if not self.queue.is_known(key) else "duplicate", self._ts(t_ns))
            return
        if not self.queue.push(key, m):
            self.health.reject_input(src, "duplicate", self._ts(t_ns))
            return
        if late:
            if before_start:
                self._rewind(self.init_ns + 1)
            elif not self._rewind(t_ns):
                self.health.reject_input(src, "too_late", self._ts(t_ns))
        self._advance()

    def _feed_imu(self, t_ns: int, g, a) -> None:
        self.health.receive("imu")
        t_ns = int(t_ns)
        if self.t0_ns is None:
            self.t0_ns = t_ns
        vals = tuple(g.tolist() + a.tolist()) if type(g) is np.ndarray and type(a) is np.ndarray else (
            float(g[0]), float(g[1]), float(g[2]), float(a[0]), float(a[1]), float(a[2]))
        verdict = self.input_checks.check(t_ns, self.t0_ns, vals)
        if verdict == checks.DROP:
            return
        mask = self.input_checks.frozen_gyro_mask
        if mask and self.initialised:
            vals = self.frozen_gyro.apply(vals, mask, self.imu, self.P, self.layout.theta, self.propagator.dt)
        else:
            self.frozen_gyro.reset()
        if self.R_BI is not None:  # raw values were judged above; from here on, B's axes
            R = self.R_BI
            g_B, a_B = R @ vals[:3], R @ vals[3:]
            vals = (float(g_B[0]), float(g_B[1]), float(g_B[2]), float(a_B[0]), float(a_B[1]), float(a_B[2]))
        if verdict == checks.LATE:
            self._insert_late_imu(t_ns, vals)
            return
        n = self.propagator.append((t_ns - self.t0_ns) * 1e-9, vals, self._oldest_needed_s)
        b = self.imu
        if self.link is not None:
            self.link.window.add_imu(t_ns, vals[:3], vals[3:])
        if not self.initialised:
            self._try_init()
            return
        if verdict == checks.ACCEPT_AFTER_JUMP:
            self._skip_time_jump(n)
        if b.t[n] < self.t_s and not self._rewind(t_ns):
            # measurements were released across an IMU silence and the IMU is back: replay
            self.health.reject_input("imu", "too_late", b.t[n])
        while t_ns >= self._next_tick_ns:
            self.queue.push((self._next_tick_ns, _TICK, ""), None)
            self._next_tick_ns += self.tick_ns
        self._schedule_gravity(t_ns)
        if self.queue.has_due(t_ns):
            self._advance()

    def _insert_late_imu(self, t_ns: int, vals) -> None:
        t = self._ts(t_ns)
        if self.initialised and t_ns < self._ns(self.t_s) - self.max_lag_ns:
            self.health.reject_input("imu", "too_late", t)
            return
        if not self.propagator.insert(t, vals, self._oldest_needed_s):
            self.health.reject_input("imu", "duplicate_stamp", t)
            return
        if not self.initialised:
            self._try_init()
            return
        if t < self.t_s and not self._rewind(t_ns):
            self.health.reject_input("imu", "too_late", t)
        self._advance()

    def _oldest_needed_s(self) -> float:
        """The oldest time a snapshot or the filter can still need IMU samples from."""
        oldest = self.queue.oldest_snapshot_ns()
        return min(self.t_s, self._ts(oldest) if oldest is not None else self.t_s)

    def _skip_time_jump(self, n: int) -> None:
        """Bring the filter across a clock jump between samples n-1 and n without integrating it.

        Measurements stamped inside the jump are applied first (their increments are then
        rejected as gaps by their models); the state keeps its pose, and the velocity
        uncertainty grows by what the crawler could have done in one IMU period of a gap.
        """
        b, pr = self.imu, self.propagator
        t_prev = b.t[n - 1]
        self._advance(limit_ns=self._ns(t_prev))
        if self.t_s < t_prev:
            self._propagate_to(t_prev)
        self.t_s = b.t[n]
        pr.k = n
        self.P[self.layout.v, self.layout.v] += np.eye(3) * pr.gap_q[1] * pr.gap_s
        self.records.trajectory_row(self.t_s, self.x)
        self._next_tick_ns = (self._ns(self.t_s) // self.tick_ns + 1) * self.tick_ns
        self._save()

    def _schedule_gravity(self, t_ns: int) -> None:
        """Queue the tilt updates of the grid points up to t_ns (after a long jump, only the last)."""
        g = self.gravity
        if g is None:
            return
        if t_ns - self._next_gravity_ns > 600 * g.period_ns:
            self._next_gravity_ns = (t_ns // g.period_ns) * g.period_ns
        while t_ns >= self._next_gravity_ns:
            self.queue.push((self._next_gravity_ns, _GRAVITY, ""), GravityTick())
            self._next_gravity_ns += g.period_ns

    # ------------------------------------------------------------------ initialisation
    def _start_witness(self, t0_s: float, t1_s: float) -> str | None:
        """Why the speed sensors say the robot moves in [t0_s, t1_s] (None: they do not, or there are
        none): an encoder that counted more than one tick, or a wheel odometry whose wheels turn (the
        forward speed v_x over 3 sigma; a sideways reading alone is not taken as motion)."""
        lo, hi = self._ns(t0_s), self._ns(t1_s)
        ticks: dict[str, list[tuple[int, int, int]]] = {}
        floor2 = self.robot.wheel_odometry.velocity_sigma_floor_m_s ** 2
        for (t_ns, _, _), m in self.queue.pending():
            if not lo <= t_ns <= hi:
                continue
            if isinstance(m, EncoderReading):
                ticks.setdefault(m.source, []).append((t_ns, int(m.ticks), int(m.bits)))
            elif isinstance(m, TwistMeasurement):
                C = np.asarray(m.covariance, dtype=np.float64)
                var = floor2 + (float(C[0, 0]) if C.shape == (6, 6) and np.isfinite(C[0, 0]) else 0.0)
                if abs(float(m.v_B[0])) > 3.0 * np.sqrt(var):
                    return f"wheel odometry reports {float(m.v_B[0]):.3f} m/s forward"
        for source, rows in ticks.items():
            rows.sort()
            wrap = 1 << rows[0][2]
            d = (rows[-1][1] - rows[0][1]) % wrap
            if min(d, wrap - d) > 1:
                return f"encoder {source} counted {min(d, wrap - d)} ticks"
        return None

    def _try_init(self) -> None:
        start = self.initialiser.attempt(self.imu, self.t0_ns, self.health, self._start_witness)
        if start is None:
            return
        self.x, self.P, self.t_s = start
        self.kinematics.prior(self.P)  # the wheel-odometry scale's prior (the initialiser sets the rest)
        self.initialised = True
        self._next_tick_ns = (self._ns(self.t_s) // self.tick_ns + 1) * self.tick_ns
        if self.gravity is not None:
            self._next_gravity_ns = (self._ns(self.t_s) // self.gravity.period_ns + 1) * self.gravity.period_ns
        self.propagator.k = max(0, int(np.searchsorted(self.imu.t[: self.imu.n], self.t_s, side="right")) - 1)
        self.records.trajectory_row(self.t_s, self.x)
        # measurements before the start only set the encoder references
        self.init_ns = self._ns(self.t_s)
        self._save()
        self._advance()

    # ------------------------------------------------------------------ processing
    def _propagate_to(self, t1: float) -> None:
        if t1 <= self.t_s:
            return
        r = self.records
        if r.enabled:
            r.reserve(int((t1 - self.t_s) / self.propagator.dt * 1.5) + 8)
            r.n_rec = self.propagator.propagate(self.x, self.P, self.t_s, t1, r.rec_t, r.rec_x, r.n_rec)
        else:
            self.propagator.propagate(self.x, self.P, self.t_s, t1)
        self.t_s = t1

    def _advance(self, flush: bool = False, limit_ns: int | None = None) -> None:
        if not self.initialised:
            return
        q = self.queue
        last_imu = self.input_checks.last_ns if self.input_checks.last_ns is not None else self.t0_ns
        # measurements wait for IMU coverage; across a long IMU silence they are released
        limit = last_imu
        if self._latest_ns is not None and self._latest_ns - last_imu > self.gap_ns:
            limit = self._latest_ns - self.gap_ns
        if flush:
            limit = None
        if limit_ns is not None:
            limit = limit_ns
        applied = False
        while q.has_due(limit):
            key, m = q.pop()
            t = self._ts(key[0])
            if key[0] <= self.init_ns or key[1] == _TICK:
                # before the start encoder readings only set the reference of the next increment;
                # snapshots on the tick grid only: a rewind replays the history after the last one
                if key[0] <= self.init_ns:
                    if isinstance(m, EncoderReading):
                        self.kinematics.set_reference(t, m.source, int(m.ticks))
                else:
                    self._propagate_to(t)
                    self.kinematics.tick(t)  # IMU-only stillness when no speed sensor speaks
                self._save()
                applied = True
                continue
            self._propagate_to(t)
            self._apply(t, m)
        if applied:
            q.prune(self._ns(self.t_s))

    def flush(self) -> None:
        """Apply everything still waiting (end of a log) and integrate the remaining IMU samples."""
        self._advance(flush=True)
        b = self.imu
        if self.initialised and b.n and b.t[b.n - 1] > self.t_s:
            self._propagate_to(b.t[b.n - 1])
            self._save()

    def _apply(self, t: float, m) -> None:
        """Route one measurement to its updater, then to the window and the records."""
        link, odometry = self.link, True
        if isinstance(m, GravityTick):
            self.gravity.step(t)
            return
        if isinstance(m, EncoderReading):
            model = self.kinematics.encoder(t, m)
            if model is None:
                return
            main = m.source == self.kinematics.main_encoder
            if self.straight is not None and main:
                self.straight.step(t)
            if link is not None:
                link.add("enc:" + m.source, self._ns(t),
                         lambda tn: link.window.add_encoder(tn, m.source, model.total_distance_nominal_m))
                if main and link.step(self.t_s, self._ns(self.t_s), self.x, self.P, self.layout, self._latest_ns):
                    self._save()
        elif isinstance(m, BodyVelocity):
            z = self.perception.visual_velocity(m)
            if z is None:
                return
            if link is not None:
                link.add("vel", self._ns(t), lambda tn: link.window.add_body_velocity(tn, z.z, z.R))
        elif isinstance(m, TwistMeasurement):
            odometry = self.kinematics.wheel_twist(t, m)
            if odometry and self.straight is not None and not self.kinematics.encoder_present(t):
                self.straight.step(t)  # the twist is the speed sensor: straight-pipe steps at its rate
        elif isinstance(m, CylinderAxisObservation):
            odometry = False
            if self.perception.cylinder_axis(t, m) and link is not None:
                refs = self.perception.cylinder.references
                link.add("cyl", self._ns(t), lambda tn: link.add_cylinder(tn, m, refs))
        elif isinstance(m, RelativePose):
            odometry = False
            if self.perception.icp_increment(t, m) and link is not None:
                T = np.asarray(m.T_B0B1)
                link.add("icp", self._ns(t), lambda tn: link.window.add_relative_pose(int(m.t0_ns), tn, T[:3, :3],
                                                                                    T[:3, 3], m.covariance))
        if odometry:
            self.records.odometry_row(t, self.x, self.P)

    # ------------------------------------------------------------------ snapshots
    def _save(self) -> None:
        self.queue.save(self._ns(self.t_s), Snapshot(
            self.t_s, self.x.copy(), self.P.copy(), self.propagator.k, self.records.n_rec, self.records.n_odo,
            self.health.snapshot(), self.kinematics.snapshot(),
            self.straight.snapshot() if self.straight is not None else None, self.perception.snapshot(),
            self.gravity.snapshot() if self.gravity is not None else 0))

    def _rewind(self, t_ns: int) -> bool:
        s: Snapshot | None = self.queue.rewind(t_ns)
        if s is None:
            return False
        self.t_s, self.x, self.P, self.propagator.k = s.t_s, s.x.copy(), s.P.copy(), s.k
        self.records.truncate(s.n_rec, s.n_odo)
        self.health.restore(s.health)
        self.kinematics.restore(s.kinematics)
        if self.straight is not None:
            self.straight.restore(s.straight_pipe)
        self.perception.restore(s.perception)
        if self.gravity is not None:
            self.gravity.restore(s.gravity)
        self.rewinds += 1
        return True

    def reanchor(self, pose: PoseWithCovariance) -> None:
        """Replace the pose by an external one (e.g. from SLAM) and its covariance: see
        :func:`fusion.init.reanchor_state`. Nothing before the re-anchor can be replayed any more."""
        self._require()
        t = self._ts(pose.t_ns)
        if t > self.t_s:
            b = self.imu
            self._propagate_to(min(t, b.t[b.n - 1]) if b.n else t)
        reanchor_state(self.x, self.P, pose)
        self.queue.clear()
        self.records.trajectory_row(self.t_s, self.x)
        self._save()

    def stats(self) -> dict:
        """The health summary (:meth:`fusion.health.Health.summary`) with ``fused`` the accepted updates per
        model (only models with at least one), ``fused_models`` their sorted names (what was actually
        fused, whatever the sensor set allowed), ``stillness`` the stillness detections per trigger
        (encoder, twist, imu), rewinds, refinement, and the state summary."""
        s = self.health.summary()
        s["fused"] = {k: v for k, v in s["fused"].items() if v > 0}
        s["fused_models"] = sorted(s["fused"])
        s["stillness"] = dict(self.kinematics.stillness.fired)
        s["rewinds"] = self.rewinds
        if self.link is not None:
            s["refinement"] = self.link.stats()
        s["initialised"] = self.initialised
        s["start"] = self.initialiser.start
        if self.initialised:
            s["state"] = state_summary(self.x, self.P, self.layout)
        return s
