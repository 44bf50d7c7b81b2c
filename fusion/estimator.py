"""The library API of the ES-UKF: ``Estimator(robot)``, ``feed``, ``pose_at``, ``relative_motion``,
``reanchor``, ``health`` / ``stats``.

Processing model. IMU samples are only buffered on arrival (preallocated arrays); other
measurements wait in :class:`fusion.queue.MeasurementQueue` until the IMU covers their time,
then one compiled call integrates the buffered samples up to the measurement
(:func:`fusion.propagation.propagate`) and the measurement's model goes through the shared
unscented update (:func:`fusion.update.unscented_update`). With no other measurement the
buffer is integrated every ``chunk`` samples. Every sample time reached writes a trajectory row
(t, p_WB, quat_wxyz); every fused encoder/twist time writes an odometry row with covariance.
Late measurements (within ``robot.filter.max_lag_s``) rewind to a snapshot and replay; see
:mod:`fusion.queue`.

Times: int64 ns at the API; inside, float64 seconds since the first measurement (``t0_ns``).
"""

from __future__ import annotations

import logging
import math

import numpy as np

from fusion import propagation
from fusion._so3 import mat_to_quat_wxyz
from fusion.health import Health
from fusion.init import InitialisationError, pose_init, static_init
from fusion.models import encoder as enc_model
from fusion.models import cylinder_axis, icp_increment, nonholonomic, straight_pipe, visual_velocity, wheel_odometry, zupt
from fusion.models.cylinder_axis import CylinderAxisModel
from fusion.models.encoder import EncoderModel
from fusion.models.icp_increment import IcpIncrementModel
from fusion.models.nonholonomic import NonholonomicModel
from fusion.models.straight_pipe import StraightPipeModel
from fusion.models.visual_velocity import VisualVelocityModel
from fusion.models.wheel_odometry import WheelOdometryModel
from fusion.models.zupt import ZuptModel
from fusion.queue import MeasurementQueue
from fusion.sigma_points import make_spd, merwe_weights
from fusion.state import NP, NR, NV, Layout
from fusion.update import UpdateResult, gate_threshold, stacked_update, unscented_update
from pipeodo.core.errors import PipeodoError
from pipeodo.core.lie import R_to_quat_wxyz, hat, quat_wxyz_to_R
from pipeodo.core.types import (BodyVelocity, CylinderAxisObservation, EncoderReading, ImuSample, PoseWithCovariance, RelativePose,
                           RingProfile, TwistMeasurement)

log = logging.getLogger(__name__)

_KIND_RANK = {"encoder": 0, "twist": 1, "visual_velocity": 2, "cylinder_axis": 3, "icp": 4}
_TICK = -1  # queue rank of propagation ticks
BASE_SENSORS = ("imu", "encoder", "wheel_odometry", "zupt", "nonholonomic", "straight_pipe")
PERCEPTION = ("visual_velocity", "cylinder_axis", "icp")
ALL_SENSORS = BASE_SENSORS + PERCEPTION
ODO_COLS = 1 + 3 + 4 + 36 + 3 + 9  # t, p, q, cov6, v, vcov


class EstimatorError(PipeodoError):
    """The estimator was asked for something it cannot give (no state yet, time out of range)."""


class Estimator:
    """Error-state UKF over IMU, CAN encoders, wheel odometry, ZUPT and the crawler constraints.

    robot: :class:`pipeodo.core.config.RobotDescription`. sensors: subset of :data:`ALL_SENSORS`
    (None: :data:`BASE_SENSORS`, i.e. without the perception models, which only cost state when
    asked for: each of cylinder_axis and icp adds a pose clone); "straight_pipe" assumes a network of straight pipes joined by elbows. init_pose: start from an external
    pose instead of the static interval. record: keep the trajectory and odometry rows.
    estimate_accel_scale: carry the accelerometer scale errors k_a (3 states) in the filter.
    """

    def __init__(self, robot, *, sensors=None, init_pose: PoseWithCovariance | None = None, init_velocity_W=None, record: bool = True, chunk: int = 64, estimate_accel_scale: bool = False,
                 refine_window: bool = False, refine_budget_fraction: float = 0.3, cylinder_replaces_straight: bool = True):
        self.robot = robot
        fc = robot.filter
        self.sensors = set(sensors) if sensors is not None else set(BASE_SENSORS)
        unknown = self.sensors - set(ALL_SENSORS)
        if unknown:
            raise EstimatorError(f"unknown sensor(s) {sorted(unknown)}; expected a subset of {list(ALL_SENSORS)}")
        # clone slots: straight pipe (slot 0, as StraightPipeModel expects), cylinder reference, ICP scan
        slots = [s for s in ("straight_pipe", "cylinder_axis", "icp") if s in self.sensors]
        self.layout = Layout(n_encoders=len(robot.encoders), n_clones=len(slots), accel_scale=estimate_accel_scale)
        self.n_clones = self.layout.n_clones
        self.ika = self.layout.nominal_k_a
        self.eka = self.layout.k_a.start if estimate_accel_scale else -1
        self.n_enc = self.layout.n_encoders
        self.weights = merwe_weights(self.layout.dim)
        self.gate_p = fc.chi2_gate_probability
        self.max_lag_ns = int(round(fc.max_lag_s * 1e9))
        self.per_sample = fc.covariance_propagation == "per_sample"
        imu = robot.imu
        self.imu_dt = 1.0 / imu.rate_hz
        self.gap_s = max(5.0 * self.imu_dt, 0.05)
        self.time_jump_s = 10.0  # longer IMU silences are clock jumps (a crawler gap is bridged)
        self.q = propagation.noise_densities(imu)
        # crawler motion across an IMU gap: 0.5 rad/s/sqrt(s) turn, 0.5 m/s^2/sqrt(s) accel
        self.gap_q = np.array([0.5 ** 2, 0.5 ** 2])
        self.gyro_range = imu.gyro_range_rad_s
        self.accel_range = imu.accel_range_m_s2
        self.encoders = {e.name: EncoderModel(e, i) for i, e in enumerate(robot.encoders)}
        self.nhc = NonholonomicModel(fc.nonholonomic_sigma_m_s, robot.crawler.axis_offset_m)
        self.zupt = ZuptModel(fc.zupt_velocity_sigma_m_s, imu.rate_hz, imu.gyro_noise_density_rad_s_sqrt_hz, imu.accel_noise_density_m_s2_sqrt_hz)
        self.wheel = WheelOdometryModel()
        self.straight = (StraightPipeModel(self.layout, axis_offset_m=robot.crawler.axis_offset_m, sigma_lat_m=fc.straight_pipe_lateral_sigma_m)
                         if "straight_pipe" in self.sensors else None)
        self.visual = VisualVelocityModel()
        self.cylinder = CylinderAxisModel(self.layout, slots.index("cylinder_axis")) if "cylinder_axis" in self.sensors else None
        self.icp = IcpIncrementModel(self.layout, slots.index("icp")) if "icp" in self.sensors else None
        self.rings: list[RingProfile] = []
        self.cylinder_replaces_straight = cylinder_replaces_straight
        self.window = None
        self.scheduler = None
        self.refinements_applied = 0
        self._win_last = {}
        if refine_window:
            from fusion.window import KeyframeWindow, RefinementScheduler

            self.window = KeyframeWindow(robot, keyframe_every_s=0.5, max_keyframes=10, max_iterations=10)
            self.scheduler = RefinementScheduler(budget_fraction=refine_budget_fraction, every_s=fc.refine_every_s, max_lag_s=max(fc.max_lag_s, 0.5),
                                                 min_realtime_factor=0.0)
        self.scale_sigmas = [e.scale_prior_sigma for e in robot.encoders]
        # propagation ticks on a fixed absolute time grid (deterministic under reordering)
        self.tick_ns = int(round(chunk / imu.rate_hz * 1e9))
        self._next_tick_ns = 0
        self.init_ns = -1
        self._zaru_t = -np.inf
        self.record = record
        self.health = Health()
        self.queue = MeasurementQueue(self.max_lag_ns)
        self._init_pose = init_pose
        self._init_velocity = init_velocity_W
        self.t0_ns: int | None = None
        self.initialised = False
        self.x: np.ndarray | None = None
        self.P: np.ndarray | None = None
        self.t_s = 0.0
        self.k = 0
        # IMU buffer
        cap = 1 << 14
        self.imu_t = np.empty(cap)
        self.imu_g = np.empty((cap, 3))
        self.imu_a = np.empty((cap, 3))
        self.n_imu = 0
        self._last_imu_ns: int | None = None
        self._stall = 0
        self._stall_t0 = 0.0
        self._stuck = 0
        self._last_vals = None
        # outputs
        self.rec_t = np.empty(1 << 15)
        self.rec_x = np.empty((1 << 15, 7))
        self.n_rec = 0
        self.odo = np.empty((1 << 13, ODO_COLS))
        self.n_odo = 0
        # absolute row numbers of rec/odo row 0 (rows before them were dropped by forget_history)
        self.rec_base = 0
        self.odo_base = 0
        self._latest_ns: int | None = None

    # ------------------------------------------------------------------ time helpers
    def _ts(self, t_ns: int) -> float:
        return (int(t_ns) - self.t0_ns) * 1e-9

    def _ns(self, t_s: float) -> int:
        return self.t0_ns + int(round(t_s * 1e9))

    # ------------------------------------------------------------------ feeding
    def feed(self, m) -> None:
        """Hand one measurement to the filter (any order within the lag)."""
        if isinstance(m, ImuSample):
            if "imu" in self.sensors:
                self._feed_imu(m.t_ns, m.gyro_B, m.accel_B)
            return
        if isinstance(m, EncoderReading):
            if "encoder" not in self.sensors and "zupt" not in self.sensors:
                return
            src = f"encoder:{m.source}"
            key = (int(m.t_ns), _KIND_RANK["encoder"], m.source)
        elif isinstance(m, TwistMeasurement):
            if "wheel_odometry" not in self.sensors:
                return
            src = "wheel_odometry"
            key = (int(m.t_ns), _KIND_RANK["twist"], "")
        elif isinstance(m, BodyVelocity):
            if "visual_velocity" not in self.sensors:
                return
            src = "visual_velocity"
            key = (int(m.t_ns), _KIND_RANK[src], m.source)
        elif isinstance(m, CylinderAxisObservation):
            if "cylinder_axis" not in self.sensors:
                return
            src = "cylinder_axis"
            key = (int(m.t_ns), _KIND_RANK[src], m.source)
        elif isinstance(m, RelativePose):
            if "icp" not in self.sensors:
                return
            src = "icp"
            key = (int(m.t_ns), _KIND_RANK[src], m.source)
        elif isinstance(m, RingProfile):
            self.health.receive("ring_profile")
            self.rings.append(m)
            return
        elif isinstance(m, PoseWithCovariance):
            self.reanchor(m)
            return
        else:
            self.health.receive(type(m).__name__)
            return
        self.health.receive(src)
        if self.t0_ns is None:
            self.t0_ns = int(m.t_ns)
        t_ns = int(m.t_ns)
        self._latest_ns = t_ns if self._latest_ns is None else max(self._latest_ns, t_ns)
        if self.initialised and t_ns < self._ns(self.t_s):
            if t_ns <= self.init_ns and t_ns >= self._ns(self.t_s) - self.max_lag_ns:
                # a reference reading from before the start: replay from the start
                if not self.queue.push(key, m):
                    self.health.reject_input(src, "duplicate", self._ts(t_ns))
                    return
                self._rewind(self.init_ns + 1)
                self._advance()
                return
            if t_ns < self._ns(self.t_s) - self.max_lag_ns or self.queue.is_known(key):
                self.health.reject_input(src, "too_late" if not self.queue.is_known(key) else "duplicate", self._ts(t_ns))
                return
            if not self.queue.push(key, m):
                self.health.reject_input(src, "duplicate", self._ts(t_ns))
                return
            if not self._rewind(t_ns):
                self.health.reject_input(src, "too_late", self._ts(t_ns))
            self._advance()
            return
        if not self.queue.push(key, m):
            self.health.reject_input(src, "duplicate", self._ts(t_ns))
            return
        self._advance()

    def feed_imu_arrays(self, t_ns: np.ndarray, gyro_B: np.ndarray, accel_B: np.ndarray) -> None:
        """Bulk IMU input (same checks as :meth:`feed`, one sample at a time)."""
        for i in range(len(t_ns)):
            self._feed_imu(int(t_ns[i]), gyro_B[i], accel_B[i])

    def _feed_imu(self, t_ns: int, g, a) -> None:
        h = self.health
        h.receive("imu")
        t_ns = int(t_ns)
        if self.t0_ns is None:
            self.t0_ns = t_ns
        g0, g1, g2 = g.tolist() if type(g) is np.ndarray else (float(g[0]), float(g[1]), float(g[2]))
        a0, a1, a2 = a.tolist() if type(a) is np.ndarray else (float(a[0]), float(a[1]), float(a[2]))
        if not (math.isfinite(g0 + g1 + g2 + a0 + a1 + a2)):
            h.reject_input("imu", "nonfinite", self._ts(t_ns))
            return
        last = self._last_imu_ns
        if last is not None and t_ns <= last:
            if t_ns == last:
                self._stall += 1
                if self._stall == 1:
                    self._stall_t0 = self._ts(t_ns)
                h.reject_input("imu", "duplicate_stamp", self._ts(t_ns))
                if self._stall >= 3:
                    h.interval("imu", "stalled_clock", self._stall_t0, self._ts(t_ns) + self._stall * self.imu_dt)
                return
            self._insert_late_imu(t_ns, g0, g1, g2, a0, a1, a2)
            return
        self._stall = 0
        vals = (g0, g1, g2, a0, a1, a2)
        # stuck sensor: a noisy MEMS IMU never repeats all six values exactly
        if vals == self._last_vals:
            self._stuck += 1
            if self._stuck >= 2:
                h.reject_input("imu", "stuck", self._ts(t_ns))
                h.interval("imu", "stuck", self._ts(t_ns) - self._stuck * self.imu_dt, self._ts(t_ns), input=True)
                return  # dropped: the propagation bridges it as a gap
        else:
            self._stuck = 0
        self._last_vals = vals
        if max(abs(g0), abs(g1), abs(g2)) >= 0.999 * self.gyro_range or max(abs(a0), abs(a1), abs(a2)) >= 0.999 * self.accel_range:
            # clipped: still the best rate available; reported with its interval
            h.reject_input("imu", "saturated", self._ts(t_ns))
            h.interval("imu", "saturated", self._ts(t_ns) - self.imu_dt, self._ts(t_ns), input=True)
        jump = False
        if last is not None:
            dt = (t_ns - last) * 1e-9
            if dt > self.time_jump_s:
                # a clock jump, not a journey: the filter skips the interval without motion
                h.interval("imu", "time_jump", self._ts(last), self._ts(t_ns), input=True)
                h.reject_input("imu", "time_jump", self._ts(t_ns))
                jump = True
            elif dt > self.gap_s:
                h.interval("imu", "gap", self._ts(last), self._ts(t_ns), input=True)
                h.reject_input("imu", "gap", self._ts(t_ns))  # reported; the gap is bridged, not integrated
        n = self.n_imu
        if n == self.imu_t.shape[0]:
            self._grow_imu()
            n = self.n_imu
        self.imu_t[n] = (t_ns - self.t0_ns) * 1e-9
        self.imu_g[n] = (g0, g1, g2)
        self.imu_a[n] = (a0, a1, a2)
        self.n_imu = n + 1
        self._last_imu_ns = t_ns
        if self.window is not None:
            self.window.add_imu(t_ns, (g0, g1, g2), (a0, a1, a2))
        if not self.initialised:
            self._try_init()
            return
        if jump:
            self._skip_time_jump(n)
        if self.imu_t[n] < self.t_s:
            # measurements were released across an IMU silence and the IMU is back: replay
            if not self._rewind(t_ns):
                h.reject_input("imu", "too_late", self.imu_t[n])
        while t_ns >= self._next_tick_ns:
            self.queue.push((self._next_tick_ns, _TICK, ""), None)
            self._next_tick_ns += self.tick_ns
        if self.queue._heap and self.queue._heap[0][0][0] <= t_ns:
            self._advance()

    def _skip_time_jump(self, n: int) -> None:
        """Bring the filter across a clock jump between samples n-1 and n without integrating it.

        Measurements stamped inside the jump are applied first (their increments are then
        rejected as gaps by their models); the state keeps its pose, and the velocity
        uncertainty grows by what the crawler could have done in one IMU period of a gap.
        """
        t_prev = self.imu_t[n - 1]
        self._advance(limit_ns=self._ns(t_prev))
        if self.t_s < t_prev:
            self._propagate_to(t_prev)
        self.t_s = self.imu_t[n]
        self.k = n
        self.P[6:9, 6:9] += np.eye(3) * self.gap_q[1] * self.gap_s
        self._record_row(self.t_s)
        self._next_tick_ns = (self._ns(self.t_s) // self.tick_ns + 1) * self.tick_ns
        self._save()

    def _insert_late_imu(self, t_ns, g0, g1, g2, a0, a1, a2) -> None:
        h = self.health
        t = self._ts(t_ns)
        if self.initialised and t_ns < self._ns(self.t_s) - self.max_lag_ns:
            h.reject_input("imu", "too_late", t)
            return
        n = self.n_imu
        i = int(np.searchsorted(self.imu_t[:n], t))
        if i < n and abs(self.imu_t[i] - t) < 1e-10:
            h.reject_input("imu", "duplicate_stamp", t)
            return
        if n == self.imu_t.shape[0]:
            self._grow_imu()
            n = self.n_imu
            i = int(np.searchsorted(self.imu_t[:n], t))
        self.imu_t[i + 1:n + 1] = self.imu_t[i:n].copy()
        self.imu_g[i + 1:n + 1] = self.imu_g[i:n].copy()
        self.imu_a[i + 1:n + 1] = self.imu_a[i:n].copy()
        self.imu_t[i] = t
        self.imu_g[i] = (g0, g1, g2)
        self.imu_a[i] = (a0, a1, a2)
        self.n_imu = n + 1
        if not self.initialised:
            self._try_init()
            return
        if t < self.t_s:
            if not self._rewind(t_ns):
                h.reject_input("imu", "too_late", t)
        self._advance()

    def _grow_imu(self) -> None:
        """Compact (drop samples no snapshot can need) or double the IMU buffer."""
        n = self.n_imu
        oldest = self.queue.oldest_snapshot_ns()
        keep_t = min(self.t_s, self._ts(oldest) if oldest is not None else self.t_s) - 1.0
        drop = int(np.searchsorted(self.imu_t[:n], keep_t)) - 2
        if drop > n // 2:
            self.imu_t[: n - drop] = self.imu_t[drop:n].copy()
            self.imu_g[: n - drop] = self.imu_g[drop:n].copy()
            self.imu_a[: n - drop] = self.imu_a[drop:n].copy()
            self.n_imu = n - drop
            self.k = max(0, self.k - drop)
            return
        cap = 2 * self.imu_t.shape[0]
        for name in ("imu_t", "imu_g", "imu_a"):
            old = getattr(self, name)
            new = np.empty((cap,) + old.shape[1:])
            new[:n] = old[:n]
            setattr(self, name, new)

    # ------------------------------------------------------------------ initialisation
    def _try_init(self) -> None:
        n = self.n_imu
        if self._init_pose is not None:
            p = self._init_pose
            self.x, self.P = pose_init(p.quat_wxyz, p.p_WB, p.covariance, self.layout, self.scale_sigmas, v_W=self._init_velocity, v_sigma=0.01)
            t_init = max(self._ts(p.t_ns), self.imu_t[0])
            if self.imu_t[n - 1] < t_init:
                return
            self.t_s = t_init
            self._finish_init()
            return
        # the window [first sample, first + static_init_s] is used once the lag has passed beyond
        # it, so that late samples are in (initialisation independent of arrival order)
        t_end = self.imu_t[0] + self.robot.filter.static_init_s
        if self.imu_t[n - 1] < t_end + self.max_lag_ns * 1e-9 - 1e-9:
            return
        n_win = int(np.searchsorted(self.imu_t[:n], t_end + 1e-9))
        try:
            x, P = static_init(self.imu_g[:n_win], self.imu_a[:n_win], self.layout, self.scale_sigmas, self.robot.imu.gyro_noise_density_rad_s_sqrt_hz, self.robot.imu.rate_hz)
        except InitialisationError as exc:
            # slide the window: drop the oldest half and wait
            self.health.reject_input("imu", "init_not_static", self.imu_t[n - 1])
            log.debug("static init deferred: %s", exc)
            h = n // 2
            self.imu_t[: n - h] = self.imu_t[h:n].copy()
            self.imu_g[: n - h] = self.imu_g[h:n].copy()
            self.imu_a[: n - h] = self.imu_a[h:n].copy()
            self.n_imu = n - h
            return
        self.x, self.P = x, P
        self.t_s = self.imu_t[n_win - 1]
        self._finish_init()

    def _finish_init(self) -> None:
        self.initialised = True
        t_start = self._ns(self.t_s)
        self._next_tick_ns = (t_start // self.tick_ns + 1) * self.tick_ns
        self.k = max(0, int(np.searchsorted(self.imu_t[: self.n_imu], self.t_s, side="right")) - 1)
        self._record_row(self.t_s)
        # measurements before the start only set the encoder references
        self.init_ns = self._ns(self.t_s)
        self._save()
        self._advance()

    def _record_row(self, t: float) -> None:
        if not self.record:
            return
        if self.n_rec == self.rec_t.shape[0]:
            self._grow_rec(1)
        self.rec_t[self.n_rec] = t
        self.rec_x[self.n_rec, 0:3] = self.x[NP:NP + 3]
        mat_to_quat_wxyz(self.x[NR:NR + 9].reshape(3, 3), self.rec_x[self.n_rec, 3:7])
        self.n_rec += 1

    def _grow_rec(self, need: int) -> None:
        cap = self.rec_t.shape[0]
        while cap < self.n_rec + need:
            cap *= 2
        t = np.empty(cap)
        x = np.empty((cap, 7))
        t[: self.n_rec] = self.rec_t[: self.n_rec]
        x[: self.n_rec] = self.rec_x[: self.n_rec]
        self.rec_t, self.rec_x = t, x

    # ------------------------------------------------------------------ processing
    def _propagate_to(self, t1: float) -> None:
        if t1 <= self.t_s:
            return
        if self.record:
            need = int((t1 - self.t_s) / self.imu_dt * 1.5) + 8
            if self.n_rec + need > self.rec_t.shape[0]:
                self._grow_rec(need)
            rt, rx = self.rec_t, self.rec_x
        else:
            rt, rx = _EMPTY_T, _EMPTY_X
        self.k, n_rec = propagation.propagate(
            self.x, self.P, self.t_s, t1, self.imu_t, self.imu_g, self.imu_a, self.k, self.n_imu,
            self.q, self.gap_s, self.gap_q, self.per_sample, rt, rx, self.n_rec if self.record else 0, self.ika, self.eka,
        )
        if self.record:
            self.n_rec = n_rec
        self.t_s = t1

    def _advance(self, flush: bool = False, limit_ns: int | None = None) -> None:
        if not self.initialised:
            return
        q = self.queue
        last_imu = self._last_imu_ns if self._last_imu_ns is not None else self.t0_ns
        # measurements wait for IMU coverage; across a long IMU silence they are released
        limit = last_imu
        if self._latest_ns is not None and self._latest_ns - last_imu > int(self.gap_s * 1e9):
            limit = self._latest_ns - int(self.gap_s * 1e9)
        if flush:
            limit = None
        if limit_ns is not None:
            limit = limit_ns
        applied = False
        while q._heap and (limit is None or q._heap[0][0][0] <= limit):
            key, m = q.pop()
            t = self._ts(key[0])
            if key[0] <= self.init_ns:
                # before the start: encoder readings only set the reference of the next increment
                if isinstance(m, EncoderReading) and m.source in self.encoders:
                    self.encoders[m.source].set_reference(t, int(m.ticks))
                self._save()
                applied = True
                continue
            if key[1] == _TICK:
                # snapshots on the tick grid only: a rewind replays the history after the last one
                self._propagate_to(t)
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
        if self.initialised and self.n_imu and self.imu_t[self.n_imu - 1] > self.t_s:
            self._propagate_to(self.imu_t[self.n_imu - 1])
            self._save()

    def _update(self, name, dim, fn, z, R, params, force=False):
        if not self.health.enabled(name, self.t_s):
            self.health.reject(name, "switched_off")
            return UpdateResult(float("nan"), False, dim)
        res = unscented_update(self.x, self.P, self.weights, self.n_enc, self.n_clones, fn, z, R, gate_threshold(dim, self.gate_p), params, force)
        self.health.nis_record(name, dim, res.nis, res.accepted, self.t_s)
        if res.spd_repaired:
            self.health.spd_repairs += 1
        return res

    def _apply(self, t: float, m) -> None:
        if isinstance(m, EncoderReading):
            model = self.encoders.get(m.source)
            if model is None:
                self.health.reject(f"encoder:{m.source}", "unknown_source")
                return
            out, reason = model.measurement(t, int(m.ticks), int(m.bits))
            if out is None:
                if reason in ("jump", "gap", "duplicate"):
                    self.health.reject(model.name, reason)
                    self.health.interval(model.name, reason, t, t)
                return
            z, R, params, force = out
            use_nhc = "nonholonomic" in self.sensors and m.source == self.robot.encoders[0].name
            done_nhc = False
            if "encoder" in self.sensors and not self.health.enabled(model.name, t):
                self.health.reject(model.name, "switched_off")
            elif "encoder" in self.sensors:
                z_hat = model.predicted_speed(self.x)
                nis = None
                if use_nhc and not force and self.health.enabled(model.name, t) and self.health.enabled("nonholonomic", t):
                    # encoder and NHC in one joint update (marginal NIS gated per model)
                    zz, RR, pp = self.nhc.measurement(self._roll_rate(t))
                    nis = stacked_update(self.x, self.P, self.weights, self.n_enc, self.n_clones,
                                         [(enc_model.residual, z, R, params), (nonholonomic.residual, zz, RR, pp)], self.gate_p)
                if nis is not None:
                    self.health.nis_record(model.name, 1, nis[0], True, t)
                    self.health.nis_record("nonholonomic", 2, nis[1], True, t)
                    done_nhc = True
                    accepted = True
                else:
                    accepted = self._update(model.name, 1, enc_model.residual, z, R, params, force).accepted
                if model.after_update(t, accepted, float(z[0]), z_hat):
                    log.debug("slip burst on %s at t=%.3f s", model.name, t)
                if model.in_slip(t):
                    self.health.interval(model.name, "slip", t, model.slip_until)
            if use_nhc and not done_nhc:
                zz, RR, pp = self.nhc.measurement(self._roll_rate(t))
                self._update("nonholonomic", 2, nonholonomic.residual, zz, RR, pp)
            if "zupt" in self.sensors:
                still = model.still_for(t)
                if still >= self.zupt.window_s:
                    i1 = self.k + 1
                    i0 = max(0, int(np.searchsorted(self.imu_t[:i1], t - self.zupt.window_s)))
                    if self.zupt.is_stationary(still, self.imu_g[i0:i1], self.imu_a[i0:i1]):
                        zz, RR, pp = self.zupt.measurement()
                        self._update("zupt", 3, zupt.residual, zz, RR, pp)
                        # zero-rate update on samples not used by the previous one
                        if t - self._zaru_t >= self.zupt.window_s:
                            j0 = max(i0, int(np.searchsorted(self.imu_t[:i1], self._zaru_t, side="right")))
                            if i1 - j0 >= 10:
                                zz, RR, pp = self.zupt.rate_measurement(self.imu_g[j0:i1])
                                self._update("zaru", 3, zupt.residual_rate, zz, RR, pp)
                                self._zaru_t = self.imu_t[i1 - 1]
            if self.straight is not None and m.source == self.robot.encoders[0].name:
                self._straight_pipe(t)
            if self.window is not None:
                self._window_add("enc:" + m.source, t, lambda tn: self.window.add_encoder(tn, m.source, model.total_distance_nominal_m))
                if m.source == self.robot.encoders[0].name:
                    self._window_step(t)
            self._odometry_row(t)
        elif isinstance(m, BodyVelocity):
            out = self.visual.measurement(m)
            if out is None:
                self.health.reject("visual_velocity", "nonfinite")
                return
            z, R, params = out
            self._update("visual_velocity", 3, visual_velocity.residual, z, R, params)
            if self.window is not None:
                self._window_add("vel", t, lambda tn: self.window.add_body_velocity(tn, z, R))
            self._odometry_row(t)
        elif isinstance(m, CylinderAxisObservation):
            self._cylinder(t, m)
        elif isinstance(m, RelativePose):
            self._icp(t, m)
        elif isinstance(m, TwistMeasurement):
            out = self.wheel.measurement(m)
            if out is None:
                self.health.reject("wheel_odometry", "nonfinite")
                return
            z, R, params = out
            self._update("wheel_odometry", 3, wheel_odometry.residual, z, R, params)
            self._odometry_row(t)

    def _cylinder(self, t: float, m) -> None:
        cm = self.cylinder
        if not self.health.enabled(cm.name, t):
            self.health.reject(cm.name, "switched_off")
            return
        had = cm.ref
        out, reason = cm.measurement(t, m, self.x, self.P)
        if out is None:
            if reason == "reference":
                if had is not None:
                    self.health.interval(cm.name, "window", had[0], t)
                self.health.fused[cm.name + ":references"] += 1
            else:
                self.health.reject(cm.name, reason)
            return
        z, R, params = out
        res = self._update(cm.name, 4, cylinder_axis.residual, z, R, params)
        if res.accepted:
            cm.accepted(t)
            if self.window is not None:
                self._window_add("cyl", t, lambda tn: self._window_cylinder(tn, m, cm.references))

    def _icp(self, t: float, m) -> None:
        im = self.icp
        if self.health.enabled(im.name, t):
            out, reason = im.measurement(m)
            if out is None:
                if reason not in ("not_converged",):
                    self.health.reject(im.name, reason)
            else:
                z, R, params, k = out
                self._update(im.name, k, icp_increment.residual, z, R, params)
                if self.window is not None:
                    T = np.asarray(m.T_B0B1)
                    self._window_add("icp", t, lambda tn: self.window.add_relative_pose(int(m.t0_ns), tn, T[:3, :3], T[:3, 3], m.covariance))
        else:
            self.health.reject(im.name, "switched_off")
        # the next increment starts at this scan
        im.clone(m.t_ns, self.x, self.P)

    # ------------------------------------------------------------------ keyframe window
    def _window_add(self, stream: str, t: float, add) -> None:
        """Hand a fused measurement to the window once: a replay after a rewind does not repeat it."""
        t_ns = self._ns(t)
        if t_ns <= self._win_last.get(stream, -(1 << 62)):
            return
        self._win_last[stream] = t_ns
        try:
            add(t_ns)
        except PipeodoError as exc:
            log.debug("window: %s at %d not taken: %s", stream, t_ns, exc)

    def _window_cylinder(self, t_ns: int, m, axis_id: int) -> None:
        from fusion.window.factors import perpendicular_basis

        a = np.asarray(m.axis_B, dtype=float)
        Bm = perpendicular_basis(a)
        M = Bm.T @ np.asarray(m.basis_B)
        J = np.zeros((4, 4))
        J[:2, :2] = M
        J[2:, 2:] = M
        self.window.add_cylinder(t_ns, a, np.asarray(m.offset_B), J @ np.asarray(m.covariance) @ J.T + np.diag([1e-6, 1e-6, 4e-6, 4e-6]), axis_id=axis_id)

    def _window_step(self, t: float) -> None:
        """Offer a keyframe at the filter's time; when the scheduler allows, refine and hand back."""
        from fusion.window import apply_to_filter

        t_ns = self._ns(self.t_s)
        if not self.window.offer_keyframe(t_ns, self.x, self.P):
            return
        if len(self.window.keyframes) < self.window.max_keyframes:
            return
        lag = (self._latest_ns - t_ns) * 1e-9 if self._latest_ns is not None else None
        ref = self.scheduler.run(self.t_s, self.window.refine, lag_s=lag)
        if ref is None or ref.t_ns != t_ns or not ref.converged:
            return
        x_new, P_new = apply_to_filter(self.x, self.P, ref, self.layout)
        if not (np.isfinite(x_new).all() and np.isfinite(P_new).all()):
            return
        self.x[:] = x_new
        self.P[:] = P_new
        self.refinements_applied += 1
        self._save()

    def _roll_rate(self, t: float) -> float:
        """Mean roll rate (gyro x minus its bias) over the NHC's window up to t, rad/s."""
        if self.nhc.axis_offset_m == 0.0:
            return 0.0  # the NHC's expected sideways speed d w_x is then zero anyway
        i1 = self.k + 1
        i0 = int(self.imu_t[:i1].searchsorted(t - self.nhc.window_s))
        if i1 <= i0:
            return 0.0
        return float(self.imu_g[i0:i1, 0].sum()) / (i1 - i0) - float(self.x[15])  # sum / n: a third of mean()'s overhead

    def _straight_pipe(self, t: float) -> None:
        sp = self.straight
        if t - sp.last_check_t < sp.period_s:
            return
        sp.last_check_t = t
        i1 = self.k + 1
        it = self.imu_t[:i1]
        i_long = int(np.searchsorted(it, t - sp.window_s))
        i_short = int(np.searchsorted(it, t - sp.short_window_s))
        bg = self.x[15:18]
        r_long = sp.turn_rate(self.imu_g[i_long:i1], bg)
        r_short = sp.turn_rate(self.imu_g[i_short:i1], bg)
        was = sp.active
        if sp.step(t, self.x, self.P, r_long, r_short):
            if self.cylinder is not None and self.cylinder_replaces_straight and self.cylinder.active(t):
                # the cylinder-axis model measures what this constraint assumes: never both
                self.health.reject("straight_pipe", "cylinder_axis_active")
            else:
                zz, RR, pp = sp.measurement()
                self._update("straight_pipe", 4, straight_pipe.residual, zz, RR, pp)
        if was and not sp.active:
            self.health.interval("straight_pipe", "straight", sp.t_begin, t)

    def _odometry_row(self, t: float) -> None:
        if not self.record:
            return
        if self.n_odo == self.odo.shape[0]:
            new = np.empty((2 * self.odo.shape[0], ODO_COLS))
            new[: self.n_odo] = self.odo[: self.n_odo]
            self.odo = new
        r = self.odo[self.n_odo]
        x, P = self.x, self.P
        r[0] = t
        r[1:4] = x[NP:NP + 3]
        mat_to_quat_wxyz(x[NR:NR + 9].reshape(3, 3), r[4:8])
        r[8:44] = P[0:6, 0:6].ravel()
        r[44:47] = x[NV:NV + 3]
        r[47:56] = P[6:9, 6:9].ravel()
        self.n_odo += 1

    # ------------------------------------------------------------------ snapshots
    def _snapshot(self):
        return (
            self.t_s, self.x.copy(), self.P.copy(), self.k, self.n_rec, self.n_odo,
            tuple(e.snapshot() for e in self.encoders.values()), self.health.snapshot(), self._zaru_t,
            self.straight.snapshot() if self.straight is not None else None,
            self.cylinder.snapshot() if self.cylinder is not None else None,
            self.icp.snapshot() if self.icp is not None else None,
        )

    def _save(self) -> None:
        self.queue.save(self._ns(self.t_s), self._snapshot())

    def _rewind(self, t_ns: int) -> bool:
        snap = self.queue.rewind(t_ns)
        if snap is None:
            return False
        t_s, x, P, k, n_rec, n_odo, encs, hs, self._zaru_t, sps, cys, ics = snap
        if self.straight is not None:
            self.straight.restore(sps)
        if self.cylinder is not None:
            self.cylinder.restore(cys)
        if self.icp is not None:
            self.icp.restore(ics)
        self.t_s, self.x, self.P, self.k = t_s, x.copy(), P.copy(), k
        self.n_rec, self.n_odo = min(n_rec, self.n_rec), min(n_odo, self.n_odo)
        for e, s in zip(self.encoders.values(), encs):
            e.restore(s)
        self.health.restore(hs)
        self.health.rejected["queue:rewinds"] = self.health.rejected.get("queue:rewinds", 0)
        self.health.input_rejected  # (rewinds are counted in stats)
        self.rewinds = getattr(self, "rewinds", 0) + 1
        return True

    def forget_history(self, keep_s: float, min_rows: int = 4096, on_drop=None) -> None:
        """Drop trajectory and odometry rows older than ``keep_s`` before the filter time, for
        flat memory in long live runs (``pipeodo live``); a replay keeps everything.

        Rows a rewind may still return to (those after the oldest saved snapshot) are always
        kept. Row numbers stay absolute through ``rec_base``/``odo_base``; ``pose_at`` and
        ``relative_motion`` answer within the kept history only. Amortised: nothing happens
        until at least ``min_rows`` trajectory rows can go. ``on_drop(t_ns, p_WB, quat_wxyz, odometry)``
        receives the rows about to go (as :meth:`trajectory_arrays` and :meth:`odometry_arrays`
        give them): final rows, which no rewind can change, e.g. to stream them to disk."""
        if not self.record or self.n_rec == 0:
            return
        snaps = [snap for _, _, snap in self.queue.snapshots()]
        cut = self.t_s - keep_s
        dr = int(np.searchsorted(self.rec_t[: self.n_rec], cut))
        do = int(np.searchsorted(self.odo[: self.n_odo, 0], cut))
        if snaps:
            dr = min(dr, min(s[4] for s in snaps))
            do = min(do, min(s[5] for s in snaps))
        if dr < min_rows:
            return
        if on_drop is not None:
            t_ns, p, q = self.trajectory_arrays()
            odo = self.odometry_arrays()
            on_drop(t_ns[:dr], p[:dr], q[:dr], {k: v[:do] for k, v in odo.items()})
        n_r, n_o = self.n_rec - dr, self.n_odo - do
        self.rec_t[:n_r] = self.rec_t[dr : self.n_rec]
        self.rec_x[:n_r] = self.rec_x[dr : self.n_rec]
        self.odo[:n_o] = self.odo[do : self.n_odo]
        self.n_rec, self.n_odo = n_r, n_o
        self.rec_base += dr
        self.odo_base += do
        self.queue.map_snapshots(lambda s: s[:4] + (s[4] - dr, s[5] - do) + s[6:])

    # ------------------------------------------------------------------ outputs
    def _require(self) -> None:
        if not self.initialised:
            raise EstimatorError("estimator has no state yet (static initialisation needs robot.filter.static_init_s of IMU samples)")

    def trajectory_arrays(self):
        """(t_ns (N,), p_WB (N, 3), quat_wxyz (N, 4)) of every IMU sample time since the start."""
        self._require()
        n = self.n_rec
        t_ns = self.t0_ns + np.round(self.rec_t[:n] * 1e9).astype(np.int64)
        return t_ns, self.rec_x[:n, 0:3].copy(), self.rec_x[:n, 3:7].copy()

    def odometry_arrays(self) -> dict:
        """Odometry rows at fused measurement times: t_ns, p_WB, quat_wxyz, cov6, v_W, v_cov."""
        n = self.n_odo
        o = self.odo[:n]
        return {
            "t_ns": (self.t0_ns or 0) + np.round(o[:, 0] * 1e9).astype(np.int64),
            "p_WB": o[:, 1:4].copy(),
            "quat_wxyz": o[:, 4:8].copy(),
            "cov6": o[:, 8:44].reshape(n, 6, 6).copy(),
            "v_W": o[:, 44:47].copy(),
            "v_cov": o[:, 47:56].reshape(n, 3, 3).copy(),
        }

    def _predicted(self, t: float):
        """(x, P) at t >= filter time, by propagating copies (the filter itself is not touched)."""
        x, P = self.x.copy(), self.P.copy()
        if t > self.t_s:
            propagation.propagate(x, P, self.t_s, t, self.imu_t, self.imu_g, self.imu_a, self.k, self.n_imu, self.q, self.gap_s, self.gap_q, self.per_sample, _EMPTY_T, _EMPTY_X, 0, self.ika, self.eka)
        return x, P

    def _pose_cov_at(self, t: float):
        """(R, p, cov6) at time t (s): predicted if t is ahead of the filter, else from the records."""
        if t >= self.t_s - 1e-12:
            x, P = self._predicted(t)
            return x[NR:NR + 9].reshape(3, 3).copy(), x[NP:NP + 3].copy(), P[0:6, 0:6].copy()
        if not self.record or self.n_rec == 0:
            raise EstimatorError(f"pose at t={t:.6f} s is in the past and the estimator does not record (record=False)")
        rt = self.rec_t[: self.n_rec]
        if t < rt[0] - 1e-9:
            raise EstimatorError(f"pose at t={t:.6f} s precedes the start of the estimate ({rt[0]:.6f} s)")
        i = int(np.clip(np.searchsorted(rt, t), 1, self.n_rec - 1)) if self.n_rec > 1 else 0
        if self.n_rec > 1:
            t0, t1 = rt[i - 1], rt[i]
            u = 0.0 if t1 <= t0 else float(np.clip((t - t0) / (t1 - t0), 0.0, 1.0))
            R0 = quat_wxyz_to_R(self.rec_x[i - 1, 3:7])
            R1 = quat_wxyz_to_R(self.rec_x[i, 3:7])
            from pipeodo.core.lie import so3_exp, so3_log

            R = R0 @ so3_exp(u * so3_log(R0.T @ R1))
            p = (1 - u) * self.rec_x[i - 1, 0:3] + u * self.rec_x[i, 0:3]
        else:
            R = quat_wxyz_to_R(self.rec_x[0, 3:7])
            p = self.rec_x[0, 0:3].copy()
        if self.n_odo:
            j = int(np.clip(np.searchsorted(self.odo[: self.n_odo, 0], t, side="right") - 1, 0, self.n_odo - 1))
            cov = self.odo[j, 8:44].reshape(6, 6).copy()
        else:
            cov = self.P[0:6, 0:6].copy()
        return R, p, cov

    def pose_at(self, t_ns: int) -> PoseWithCovariance:
        """T_WB at t_ns with its 6x6 covariance over [dtheta, dp] (right perturbation)."""
        self._require()
        R, p, cov = self._pose_cov_at(self._ts(t_ns))
        return PoseWithCovariance(t_ns=int(t_ns), quat_wxyz=R_to_quat_wxyz(R), p_WB=p, covariance=cov)

    def relative_motion(self, t0_ns: int, t1_ns: int):
        """(T_B0B1 (4, 4), cov6 over [dtheta, dp] of the relative pose, dp in B0).

        The covariance is the growth of uncertainty between t0 and t1: with
        ``xi_1 = B xi_0 + C xi_rel`` (first order, xi_rel independent of xi_0),
        ``Sigma_rel = C^-1 (Sigma_1 - B Sigma_0 B^T) C^-T``, projected to the nearest SPD matrix.
        """
        self._require()
        R0, p0, S0 = self._pose_cov_at(self._ts(t0_ns))
        R1, p1, S1 = self._pose_cov_at(self._ts(t1_ns))
        dR = R0.T @ R1
        dp = R0.T @ (p1 - p0)
        T = np.eye(4)
        T[:3, :3] = dR
        T[:3, 3] = dp
        B = np.zeros((6, 6))
        B[:3, :3] = dR.T
        B[3:, :3] = -R0 @ hat(dp)
        B[3:, 3:] = np.eye(3)
        Ci = np.zeros((6, 6))
        Ci[:3, :3] = np.eye(3)
        Ci[3:, 3:] = R0.T
        S = Ci @ (S1 - B @ S0 @ B.T) @ Ci.T
        return T, make_spd(S, floor=1e-12)

    def reanchor(self, pose: PoseWithCovariance) -> None:
        """Replace the pose by an external one (e.g. from SLAM) and its covariance.

        Velocity, biases and encoder scales are kept (velocity rotated with the attitude change, as
        it is known in the body frame); cross-covariances of the pose with them are dropped, and
        nothing before the re-anchor can be replayed any more.
        """
        self._require()
        t = self._ts(pose.t_ns)
        if t > self.t_s:
            self._propagate_to(min(t, self.imu_t[self.n_imu - 1]) if self.n_imu else t)
        R_new = quat_wxyz_to_R(np.asarray(pose.quat_wxyz, dtype=float))
        R_old = self.x[NR:NR + 9].reshape(3, 3).copy()
        v_B = R_old.T @ self.x[NV:NV + 3]
        self.x[NR:NR + 9] = R_new.ravel()
        self.x[NP:NP + 3] = np.asarray(pose.p_WB, dtype=float)
        self.x[NV:NV + 3] = R_new @ v_B
        C = np.asarray(pose.covariance, dtype=float)
        self.P[0:6, :] = 0.0
        self.P[:, 0:6] = 0.0
        self.P[0:6, 0:6] = 0.5 * (C + C.T)
        self.queue.clear()
        self._record_row(self.t_s)
        self._save()

    # ------------------------------------------------------------------ health
    @property
    def health_report(self) -> dict:
        return self.health.summary()

    def stats(self) -> dict:
        s = self.health.summary()
        s["rewinds"] = getattr(self, "rewinds", 0)
        if self.scheduler is not None:
            s["refinement"] = {**self.scheduler.stats(), "applied": self.refinements_applied, "unassociated": self.window.unassociated}
        s["initialised"] = self.initialised
        if self.initialised:
            s["state"] = {
                "b_g": self.x[15:18].tolist(),
                "b_a": self.x[18:21].tolist(),
                "encoder_scale": self.x[21:21 + self.n_enc].tolist(),
                "sigma_encoder_scale": np.sqrt(np.diag(self.P)[15:15 + self.n_enc]).tolist(),
            }
        return s

    def state_time_ns(self) -> int:
        self._require()
        return self._ns(self.t_s)


_EMPTY_T = np.empty(0)
_EMPTY_X = np.empty((0, 7))
