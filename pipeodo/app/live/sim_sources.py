"""Device models of a simulated live session, each read through the real driver's seam.
"""

from __future__ import annotations

import logging
import math
import threading

import numpy as np

from pipeodo.core import types as pt
from pipeodo.core.config import RobotDescription


from pipeodo.app.live.hardware import ImuSourceAdapter
from pipeodo.app.live.sim_motion import TruthTable

log = logging.getLogger(__name__)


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

    def __init__(self, clock, t0_ns, truth, world, robot, seed: int = 0, renderer=None) -> None:
        from pipeodo.services.sim.lidar_render import LidarRenderer

        super().__init__(clock, t0_ns, truth)
        self.renderer = renderer if renderer is not None else LidarRenderer(world, robot)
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
