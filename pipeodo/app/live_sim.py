"""The simulation rig behind ``pipeodo live --simulate`` / ``pipeodo record --simulate``.

Every source of a live session is fed by a device model, through the same seam the
real hardware uses, on one shared :class:`~drivers.serial.clock_sync.HostClock` (which may
run faster than real time for soak tests):

* IMU: the I2C IMU register model behind the real driver when ``drivers.imu_source`` and
  the IMU device models are available, else the :mod:`pipeodo.services.sim.imu_model` sensor model
  read in FIFO-sized bursts (:class:`SimImuSource`);
* CAN: a simulated encoder node (:mod:`pipeodo.services.sim.encoder_model`, CiA 406 / ODrive / DBC
  frames) sending on a python-can ``virtual`` bus, read by :class:`drivers.can.source.CanSource`;
* trigger controller and GPS: protocol models writing to ptys, read with pyserial by
  :class:`~drivers.serial.trigger_source.TriggerSource` and :class:`~drivers.serial.gps_source.GpsSource`;
* camera: the trigger model's shutter line exposes a :class:`~drivers.camera.opencv_source.TriggeredCapture`
  whose frames :class:`~drivers.camera.opencv_source.CameraSource` pairs and compresses;
* LiDAR (``lidar=True``, ``--lidar``): scans ray-cast in the scenario world (numba; the
  first scan is rendered before the session starts so that a compile does not stall it);
* ground truth ``/ground_truth/pose`` at the IMU rate (simulated logs only).

The true motion comes from the scenario (:mod:`pipeodo.services.sim.motion`) when that module is
available; otherwise from :class:`AnalyticMotion`, a straight pipe driven at a smooth
speed profile with a slow heading wobble (pose, velocity, acceleration and rate are exact
derivatives of each other).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from pipeodo.core import types as pt
from pipeodo.core.config import RobotDescription
from pipeodo.app.live import ImuSourceAdapter

log = logging.getLogger(__name__)

GEO_DEFAULT = (52.2297, 21.0122, 100.0)  # entry lat, lon, h when there is no scenario georef


@dataclass
class TruthTable:
    """True motion sampled at the IMU rate from t = 0 (session start), arrays over N samples."""

    rate_hz: float
    t_s: np.ndarray
    R_WB: np.ndarray
    p_WB: np.ndarray
    v_W: np.ndarray
    a_W: np.ndarray
    w_B: np.ndarray
    s_m: np.ndarray
    wheel_m: np.ndarray

    def index(self, t_s: float) -> int:
        return int(min(max(round(t_s * self.rate_hz), 0), self.t_s.size - 1))

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])


def analytic_motion(
    rate_hz: float,
    duration_s: float,
    *,
    speed_m_s: float = 0.15,
    rest_s: float = 2.0,
    ramp_s: float = 3.0,
    yaw_amplitude_rad: float = 0.04,
    yaw_period_s: float = 25.0,
) -> TruthTable:
    """Straight pipe along x_W; rest, smooth (1 - cos) ramp to cruise; heading wobble."""
    n = int(math.ceil(duration_s * rate_hz)) + 1
    t = np.arange(n) / rate_hz
    tau = np.clip(t - rest_s, 0.0, None)
    in_ramp = tau < ramp_s
    v = np.where(in_ramp, 0.5 * speed_m_s * (1 - np.cos(np.pi * tau / ramp_s)), speed_m_s)
    dv = np.where(in_ramp & (t > rest_s), 0.5 * speed_m_s * np.pi / ramp_s * np.sin(np.pi * tau / ramp_s), 0.0)
    s = np.where(
        in_ramp,
        0.5 * speed_m_s * (tau - ramp_s / np.pi * np.sin(np.pi * tau / ramp_s)),
        0.5 * speed_m_s * ramp_s + speed_m_s * (tau - ramp_s),
    )
    om = 2 * np.pi / yaw_period_s
    # the wobble fades in with the same ramp so that the crawler is at rest at the start
    fade = np.where(in_ramp, 0.5 * (1 - np.cos(np.pi * tau / ramp_s)), 1.0)
    dfade = np.where(in_ramp & (t > rest_s), 0.5 * np.pi / ramp_s * np.sin(np.pi * tau / ramp_s), 0.0)
    psi = yaw_amplitude_rad * fade * np.sin(om * tau)
    dpsi = yaw_amplitude_rad * (dfade * np.sin(om * tau) + fade * om * np.cos(om * tau))
    c, sn = np.cos(psi), np.sin(psi)
    v_W = np.stack([v * c, v * sn, np.zeros(n)], axis=1)
    a_W = np.stack([dv * c - v * dpsi * sn, dv * sn + v * dpsi * c, np.zeros(n)], axis=1)
    # position: integrate v_W with the trapezoid rule corrected by the known acceleration
    # (Hermite/Simpson-like, error O(dt^4) per step)
    dt = 1.0 / rate_hz
    inc = 0.5 * dt * (v_W[1:] + v_W[:-1]) + dt * dt / 12.0 * (a_W[:-1] - a_W[1:])
    p_W = np.concatenate([np.zeros((1, 3)), np.cumsum(inc, axis=0)])
    R = np.zeros((n, 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -sn, sn, c, 1.0
    w_B = np.stack([np.zeros(n), np.zeros(n), dpsi], axis=1)
    return TruthTable(rate_hz, t, R, p_W, v_W, a_W, w_B, s, s.copy())


def scenario_motion(scenario, robot: RobotDescription, duration_s: float, seed: int) -> tuple[TruthTable, object] | None:
    """The scenario's true motion and world, or None when pipeodo.services.sim.motion is not available."""
    try:
        from pipeodo.services.sim.motion import simulate_motion
        from pipeodo.services.sim.world import PipeWorld
    except ImportError:
        return None
    world = PipeWorld.from_environment(scenario.environment)
    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(1)[0])
    tr = simulate_motion(scenario, world, float(robot.imu.rate_hz), rng, duration_s)
    t = np.asarray(tr.t_s, dtype=float)
    t = t - t[0]
    return (
        TruthTable(
            float(robot.imu.rate_hz), t, np.asarray(tr.R_WB), np.asarray(tr.p_WB), np.asarray(tr.v_W),
            np.asarray(tr.a_W), np.asarray(tr.w_B), np.asarray(tr.s_m), np.asarray(tr.wheel_distance_m),
        ),
        world,
    )


# ---------------------------------------------------------------------------------- sources
class _Paced:
    """Base of the simulated sources: a thread-free iterator paced by the shared clock."""

    def __init__(self, clock, t0_ns: int, truth: TruthTable) -> None:
        self.clock = clock
        self.t0_ns = int(t0_ns)
        self.truth = truth
        self._closed = threading.Event()
        self.count = 0

    def close(self) -> None:
        self._closed.set()

    def health(self) -> dict:
        return {"count": self.count}

    def _bursts(self, burst_s: float):
        """Yield ``(a, b, t_ns)``: the truth rows ``a:b`` whose time has passed, one burst at a time
        (``t_ns`` their int64 stamps), until closed or the table ends; counts what was yielded."""
        k = 0
        tr = self.truth
        while not self._closed.is_set() and k < tr.t_s.size:
            a, b = self._ready_indices(k, burst_s)
            if b <= a:
                continue
            yield a, b, self.t0_ns + np.round(tr.t_s[a:b] * 1e9).astype(np.int64)
            self.count += b - a
            k = b

    def _ready_indices(self, k_next: int, burst_s: float):
        """Wait one burst, then return the sample indices whose time has passed."""
        self.clock.sleep(burst_s, self._closed)
        now = self.clock.now_ns()
        k_end = int((now - self.t0_ns) * self.truth.rate_hz // 1e9) + 1
        k_end = min(k_end, self.truth.t_s.size)
        return k_next, max(k_next, k_end)


class SimImuSource(_Paced):
    """IMU samples from the sensor model, read in FIFO bursts (``burst_s``) like the I2C driver."""

    name = "imu"

    def __init__(self, clock, t0_ns, truth, robot, seed: int = 0, burst_s: float = 0.02) -> None:
        from pipeodo.services.sim.imu_model import ImuModel

        super().__init__(clock, t0_ns, truth)
        self.model = ImuModel(robot.imu, np.random.default_rng(seed))
        self.burst_s = burst_s

    def __iter__(self):
        tr = self.truth
        for a, b, t_ns in self._bursts(self.burst_s):
            batch = self.model.measure(t_ns, tr.R_WB[a:b], tr.a_W[a:b], tr.w_B[a:b])
            for i in range(b - a):
                yield pt.ImuSample(int(t_ns[i]), batch.gyro_B[i], batch.accel_B[i])


class ModelClock:
    """The device models' clock on the shared real-time HostClock: time passes by itself
    (a bus transaction's ``advance_ns`` is a no-op, the wire time is real), ``sleep`` waits."""

    def __init__(self, host, t0_ns: int) -> None:
        self.host = host
        self.t0_ns = int(t0_ns)

    def now_ns(self) -> int:
        return self.host.now_ns()

    __call__ = now_ns

    def advance_ns(self, dt_ns: int) -> None:
        pass

    def sleep(self, dt_s: float) -> None:
        self.host.sleep(dt_s)

    def seconds(self, t_ns):
        return (np.asarray(t_ns, dtype=np.int64) - self.t0_ns) * 1e-9


class I2cImuSim(ImuSourceAdapter):
    """The real I2C IMU driver (drivers.i2c via drivers.imu_source) reading the register-level
    model of ``robot.imu.model`` on a simulated SMBus. The model's stimulus is what the sensor
    model (noise, bias, scale, misalignment) measures of the true motion, so the samples carry
    realistic errors and the driver's FIFO timing, scaling and clock alignment are exercised."""

    name = "imu"

    def __init__(self, clock, t0_ns, truth: TruthTable, robot: RobotDescription, seed: int = 0) -> None:
        from drivers.devicemodels.base import SimI2CBus
        from drivers.devicemodels.stimulus import from_arrays
        from drivers.i2c.bus import I2CBus
        from drivers.imu_source import ImuSource, driver_from_config

        from pipeodo.services.sim.imu_model import ImuModel

        meas = ImuModel(robot.imu, np.random.default_rng(seed), quantisation_bits=None).measure(
            t0_ns + np.round(truth.t_s * 1e9).astype(np.int64), truth.R_WB, truth.a_W, truth.w_B
        )
        stim = from_arrays(truth.t_s, meas.gyro_B, meas.accel_B)
        mclock = ModelClock(clock, t0_ns)
        self.bus_model = SimI2CBus(mclock, bus_hz=400_000.0)
        model = robot.imu.model.lower().replace("-", "").replace("_", "")
        if model == "bmi088":
            from drivers.devicemodels.bmi088 import Bmi088AccelModel, Bmi088GyroModel

            self.bus_model.attach(Bmi088AccelModel(stim, mclock, record=False))
            self.bus_model.attach(Bmi088GyroModel(stim, mclock, record=False))
        elif model.startswith("mpu"):
            from drivers.devicemodels.mpu6050 import VARIANTS, Mpu6050Model

            variant = model if model in VARIANTS else "mpu6050"
            self.bus_model.attach(Mpu6050Model(stim, mclock, variant=variant, record=False))
        elif model == "lsm6dsox":
            from drivers.devicemodels.lsm6dsox import Lsm6dsoxModel

            self.bus_model.attach(Lsm6dsoxModel(stim, mclock, record=False))
        else:
            raise ImportError(f"no register model for imu.model {robot.imu.model!r}")
        bus = I2CBus(self.bus_model, name="sim-i2c", sleep=mclock.sleep)
        self.driver = driver_from_config(robot.imu, bus, now_ns=mclock.now_ns, sleep=mclock.sleep)
        super().__init__(ImuSource(self.driver, sleep=mclock.sleep, monotonic=lambda: mclock.now_ns() * 1e-9))

    def frames(self, stop=None):
        stop = stop or self._stop
        self.src.open()
        # the driver configures the device now; the true motion starts at t0
        try:
            for s in self.src.samples(stop=stop):
                if self._stop.is_set():
                    return
                yield s
        finally:
            self.src.close()


class SimTruthSource(_Paced):
    """Ground-truth poses T_WB at the IMU rate (``/ground_truth/pose``)."""

    name = "truth"

    def __init__(self, clock, t0_ns, truth, burst_s: float = 0.05) -> None:
        super().__init__(clock, t0_ns, truth)
        self.burst_s = burst_s

    def __iter__(self):
        from pipeodo.core.lie import R_to_quat_wxyz

        tr = self.truth
        for a, b, t_ns in self._bursts(self.burst_s):
            q = R_to_quat_wxyz(tr.R_WB[a:b])
            for i in range(b - a):
                yield pt.Pose(int(t_ns[i]), q[i], tr.p_WB[a + i].copy())


class SimLidarSource(_Paced):
    """LiDAR scans ray-cast in the scenario world (pipeodo.services.sim.lidar_render) at ``lidar.rate_hz``,
    stamped at the scan time; a scan that took too long to render is skipped, as a depth
    camera drops frames nobody dequeues."""

    name = "lidar"

    def __init__(self, clock, t0_ns, truth, world, robot, seed: int = 0) -> None:
        from pipeodo.services.sim.lidar_render import LidarRenderer

        super().__init__(clock, t0_ns, truth)
        self.renderer = LidarRenderer(world, robot)
        self.period_ns = int(round(1e9 / robot.lidar.rate_hz))
        self.rng = np.random.default_rng(seed)
        self.skipped = 0
        # one scan now: numba compiles (or loads) the ray caster here, holding the GIL, and
        # not in the middle of the session where it would starve the IMU thread
        from pipeodo.core.lie import se3_from_Rp

        self.renderer.render(se3_from_Rp(truth.R_WB[0], truth.p_WB[0]), self.rng)

    def health(self) -> dict:
        return {"count": self.count, "skipped": self.skipped}

    def __iter__(self):
        from pipeodo.core.lie import se3_from_Rp

        t_next = self.t0_ns
        tr = self.truth
        while not self._closed.is_set():
            self.clock.sleep_until(t_next, self._closed)
            if self._closed.is_set():
                return
            now = self.clock.now_ns()
            if now - t_next > 2 * self.period_ns:  # fell behind: skip to the current scan
                n = (now - t_next) // self.period_ns
                self.skipped += int(n)
                t_next += int(n) * self.period_ns
            k = tr.index((t_next - self.t0_ns) / 1e9)
            if k >= tr.t_s.size - 1:
                return
            pts = self.renderer.render(se3_from_Rp(tr.R_WB[k], tr.p_WB[k]), self.rng)
            self.count += 1
            yield pt.PointCloud(int(t_next), np.ascontiguousarray(pts, dtype=np.float32))
            t_next += self.period_ns


class SimEncoderNode:
    """A CAN node on a python-can virtual channel sending the encoders' frames on the clock."""

    def __init__(self, clock, t0_ns, truth: TruthTable, robot: RobotDescription, channel: str, seed: int = 0) -> None:
        import can

        from pipeodo.services.sim.encoder_model import EncoderModel

        self.clock = clock
        self.t0_ns = int(t0_ns)
        self.truth = truth
        path_len = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(truth.p_WB, axis=0), axis=1))])
        rng = np.random.default_rng(seed)
        self.models = [
            (EncoderModel(e, np.random.default_rng(rng.integers(2**63)), t0_ns=self.t0_ns),
             truth.wheel_m if e.kind == "wheel" else path_len)
            for e in robot.encoders
        ]
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sim-can-node", daemon=True)
        self.sent = 0

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.bus.shutdown()

    def _run(self) -> None:
        import can

        chunk_s = 0.1
        tr = self.truth
        a = 0.0
        while not self._stop.is_set() and a < tr.duration_s:
            b = min(a + chunk_s, tr.duration_s)
            i0, i1 = tr.index(a), min(tr.index(b) + 2, tr.t_s.size)
            frames = []
            for model, dist in self.models:
                fr, _ = model.frames(tr.t_s[i0:i1], dist[i0:i1], a, b)
                frames += fr
            frames.sort(key=lambda f: f.t_ns)
            for f in frames:
                self.clock.sleep_until(f.t_ns, self._stop)
                if self._stop.is_set():
                    return
                msg = can.Message(
                    arbitration_id=f.arbitration_id, data=f.data, is_extended_id=f.is_extended,
                    is_error_frame=f.is_error, is_remote_frame=f.is_remote,
                )
                try:
                    self.bus.send(msg)
                    self.sent += 1
                except can.CanError:
                    pass
            a = b


class SimpleRenderer:
    """A cheap synthetic view down a straight pipe (fallback when pipeodo.services.sim.camera_render
    is not available): the visual frame shows a wall texture that moves with the chainage;
    the profile frame shows the laser ring where the laser plane meets the wall."""

    def __init__(self, robot: RobotDescription, truth: TruthTable, t0_ns: int, scale: float = 1.0) -> None:
        cam = robot.camera
        self.w, self.h = max(32, int(cam.width * scale)), max(32, int(cam.height * scale))
        f = cam.fx * self.w / cam.width
        cx, cy = cam.cx * self.w / cam.width, cam.cy * self.h / cam.height
        u, v = np.meshgrid(np.arange(self.w), np.arange(self.h))
        r = np.hypot(u - cx, v - cy)
        theta = np.clip(r / f, 1e-3, np.pi / 2 - 1e-3)  # equidistant: r = f theta
        self.phi = np.arctan2(v - cy, u - cx)
        R_pipe = robot.pipe.nominal_diameter_m / 2.0
        self.depth = R_pipe / np.tan(theta)  # distance along the axis where the ray meets the wall
        self.shade = np.clip(0.05 / (self.depth**2 + 0.05), 0.0, 1.0).astype(np.float32)
        ring_depth = robot.laser.offset_m
        ring_r = f * math.atan2(R_pipe, ring_depth)
        self.ring = np.exp(-0.5 * ((r - ring_r) / 1.5) ** 2)
        self.truth = truth
        self.t0_ns = t0_ns
        rng = np.random.default_rng(7)
        tex = (40 + 200 * rng.random((4096, 64))).astype(np.float32)
        self.tex_flat = tex.ravel()
        self._nz, self._np = tex.shape
        # per-pixel texture coordinates: axial cell (1 cm) and angular cell, fixed for a straight pipe
        self._z0 = np.round(self.depth / 0.01).astype(np.int64)
        self._pj = ((((self.phi + np.pi) / (2 * np.pi)) * self._np).astype(np.int64) % self._np)

    def render(self, t_ns: int, kind: str) -> np.ndarray:
        k = self.truth.index((t_ns - self.t0_ns) / 1e9)
        s = float(self.truth.s_m[k])
        img = np.zeros((self.h, self.w, 3), np.uint8)
        if kind == "visual":
            zi = (self._z0 + int(round(s / 0.01))) % self._nz
            val = self.tex_flat[zi * self._np + self._pj] * self.shade
            img[:] = val.astype(np.uint8)[:, :, None]
        else:
            img[:, :, 2] = np.clip(255 * self.ring, 0, 255).astype(np.uint8)
        return img


# ---------------------------------------------------------------------------------- the rig
class SimRig:
    """Device models + the real drivers reading them; ``sources()`` for the live runner."""

    def __init__(
        self,
        robot: RobotDescription,
        scenario=None,
        *,
        clock=None,
        duration_s: float = 60.0,
        seed: int = 0,
        camera: bool = True,
        realistic_camera: bool = False,
        imu_path: str = "i2c",
        lidar: bool = False,
    ) -> None:
        from drivers.serial.clock_sync import HostClock

        self.robot = robot
        self.scenario = scenario
        self.clock = clock or HostClock()
        self.t0_ns = self.clock.now_ns() + 100_000_000
        self.seed = seed
        self.imu_path = imu_path
        self._started = False
        margin = 5.0
        world = None
        got = scenario_motion(scenario, robot, duration_s + margin, seed) if scenario is not None else None
        if got is not None:
            self.truth, world = got
        else:
            if scenario is not None:
                log.info("pipeodo.services.sim.motion not available: analytic straight-pipe motion")
            self.truth = analytic_motion(float(robot.imu.rate_hz), duration_s + margin)
        self.world = world
        georef = getattr(getattr(scenario, "environment", None), "georef", None)
        self.geo = (georef.latitude_deg, georef.longitude_deg, georef.altitude_m) if georef else GEO_DEFAULT
        self._models: list = []
        self._specs = []
        self._opts = (camera, realistic_camera, lidar)

    # -- pieces ----------------------------------------------------------------------------
    def _renderer(self, realistic: bool):
        """The ray-cast renderer of the scenario world (realistic, ~50-100 ms a frame here, so
        most frames are then dropped as a slow camera's would be), or :class:`SimpleRenderer`
        (a few ms a frame: real time at 60 frames/s)."""
        if realistic and self.world is not None:
            try:
                from pipeodo.services.sim.camera_render import CameraRenderer

                cr = CameraRenderer(self.world, self.robot)
                from pipeodo.core.lie import se3_from_Rp

                def render(t_ns: int, kind: str) -> np.ndarray:
                    k = self.truth.index((t_ns - self.t0_ns) / 1e9)
                    T_WB = se3_from_Rp(self.truth.R_WB[k], self.truth.p_WB[k])
                    return cr.render((t_ns - self.t0_ns) / 1e9, T_WB, kind)

                return render
            except ImportError:
                pass
        return SimpleRenderer(self.robot, self.truth, self.t0_ns).render

    def _gps_position(self, t_ns: int):
        """Antenna position: a fix while the crawler is still at the entry (first metre), then no sky."""
        from pipeodo.core.geodesy import enu_to_geodetic

        k = self.truth.index((t_ns - self.t0_ns) / 1e9)
        if self.truth.s_m[k] > 1.0 or t_ns < self.t0_ns:
            return None
        lat, lon, h = enu_to_geodetic(self.truth.p_WB[k], *self.geo)
        return float(lat), float(lon), float(h)

    def _build(self, camera: bool, realistic_camera: bool, lidar: bool) -> None:
        import os

        from drivers.camera.opencv_source import CameraSource, TriggerBuffer, TriggeredCapture
        from drivers.can.source import CanSource
        from drivers.devicemodels.nmea_gps import NmeaGpsModel
        from drivers.devicemodels.trigger_controller import TriggerControllerModel
        from drivers.serial.gps_source import GpsSource
        from drivers.serial.trigger_source import TriggerSource
        from pipeodo.app.live import SourceSpec

        r = self.robot
        clk = self.clock
        self._specs.append(SourceSpec("imu", self._imu_source(), rate_hz=r.imu.rate_hz))
        self._specs.append(SourceSpec("truth", SimTruthSource(clk, self.t0_ns, self.truth), rate_hz=r.imu.rate_hz))
        if r.encoders:
            channel = f"pipeodo-sim-{os.getpid()}-{id(self)}"
            node = SimEncoderNode(clk, self.t0_ns, self.truth, r, channel, self.seed + 1)
            self._models.append(node)
            can_src = CanSource(interface="virtual", channel=channel, timestamps="host", now_ns=clk.now_ns,
                                receive_own_messages=False)
            self._specs.append(SourceSpec("can", _CanAdapter(can_src), rate_hz=sum(e.rate_hz for e in r.encoders)))
        gps_model = NmeaGpsModel(self._gps_position, rate_hz=1.0, clock=clk, seed=self.seed + 2)
        self._models.append(gps_model)
        self._specs.append(SourceSpec("gps", GpsSource(gps_model.port, clock=clk.now_ns,
                                                       horizontal_sigma_m=r.gps.horizontal_sigma_m,
                                                       vertical_sigma_m=r.gps.vertical_sigma_m, label="entry")))
        if lidar and self.world is not None:
            try:
                lid = SimLidarSource(clk, self.t0_ns, self.truth, self.world, r, seed=self.seed + 4)
                self._specs.append(SourceSpec("lidar", lid, droppable=True, cap=2, rate_hz=r.lidar.rate_hz))
            except ImportError as exc:
                log.info("no simulated LiDAR (%s)", exc)
        if camera:
            capture = TriggeredCapture(self._renderer(realistic_camera), clk, readout_s=0.006)
            trig_model = TriggerControllerModel(r.camera.rate_hz, 2000, clock=clk, on_shutter=capture.on_shutter,
                                                seed=self.seed + 3)
            self._models.append(trig_model)
            buf = TriggerBuffer()
            trig = TriggerSource(trig_model.port, clock=clk.now_ns, pair_rate_hz=r.camera.rate_hz, exposure_us=2000)
            self._specs.append(SourceSpec("trigger", TriggerFeed(trig, buf)))
            cam = CameraSource(capture, buf, clock=clk.now_ns, window_s=0.45 / (2 * r.camera.rate_hz),
                               latency_s=0.008, jpeg_quality=r.camera.jpeg_quality)
            self._specs.append(SourceSpec("camera", cam, droppable=True, cap=8, rate_hz=2 * r.camera.rate_hz))

    def _imu_source(self):
        if self.imu_path == "i2c":
            try:
                return I2cImuSim(self.clock, self.t0_ns, self.truth, self.robot, seed=self.seed)
            except ImportError as exc:
                log.warning("I2C IMU driver/model not available (%s): IMU from the sensor model", exc)
        return SimImuSource(self.clock, self.t0_ns, self.truth, self.robot, seed=self.seed)

    # -- lifecycle -------------------------------------------------------------------------
    def sources(self, start_delay_s: float = 0.5):
        """Build and start the device models; the simulated motion starts ``start_delay_s``
        (host clock) from now, so that nothing is stamped before the runner is up."""
        if not self._started:
            self.t0_ns = self.clock.now_ns() + int(start_delay_s * 1e9)
            self._build(*self._opts)
            for m in self._models:
                m.start()
            self._started = True
        return list(self._specs)

    def texts(self) -> list[tuple[str, str]]:
        if self.scenario is not None and getattr(self.scenario, "source_toml", None):
            return [("/sim/scenario", self.scenario.source_toml)]
        return []

    def close(self) -> None:
        for m in self._models:
            try:
                m.stop()
            except Exception as exc:
                log.debug("stopping %s: %s", type(m).__name__, exc)


class _CanAdapter:
    """CanSource as a runner source (iterable + close + health dict)."""

    name = "can"

    def __init__(self, src) -> None:
        self.src = src
        self._stop = threading.Event()

    def __iter__(self):
        return self.src.frames(self._stop)

    def close(self) -> None:
        self._stop.set()
        time.sleep(0.12)  # let the reader leave recv() before the bus goes away
        self.src.close()

    def health(self) -> dict:
        return self.src.health.as_dict()


class TriggerFeed:
    """Runner source that moves trigger events into the camera's TriggerBuffer (yields nothing)."""

    name = "trigger"

    def __init__(self, trigger_source, buffer) -> None:
        self.src = trigger_source
        self.buffer = buffer

    def __iter__(self):
        for ev in self.src:
            self.buffer.add(ev)
        return
        yield  # pragma: no cover - makes this a generator

    def close(self) -> None:
        self.src.close()

    def health(self) -> dict:
        return self.src.health()
