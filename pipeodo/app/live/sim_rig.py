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
derivatives of each other)."""

from __future__ import annotations

import logging

import numpy as np

from pipeodo.core.config import RobotDescription


from pipeodo.app.live.hardware import CanAdapter, TriggerFeed
from pipeodo.app.live.queues import ADMITTED_CAP, SourceSpec
from pipeodo.app.live.sim_motion import GEO_DEFAULT, analytic_motion, scenario_motion
from pipeodo.app.live.sim_sources import (
    I2cImuSim,
    SimEncoderNode,
    SimImuSource,
    SimLidarSource,
    SimpleRenderer,
    SimTruthSource,
)

log = logging.getLogger(__name__)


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
        georef = scenario.environment.georef if scenario is not None else None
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

        r = self.robot
        clk = self.clock
        imu = self._imu_source()
        self._specs.append(SourceSpec("imu", imu, rate_hz=r.imu.rate_hz, health=imu.health))
        truth = SimTruthSource(clk, self.t0_ns, self.truth)
        self._specs.append(SourceSpec("truth", truth, rate_hz=r.imu.rate_hz, health=truth.health))
        if r.encoders:
            channel = f"pipeodo-sim-{os.getpid()}-{id(self)}"
            node = SimEncoderNode(clk, self.t0_ns, self.truth, r, channel, self.seed + 1)
            self._models.append(node)
            can_src = CanSource(interface="virtual", channel=channel, timestamps="host", now_ns=clk.now_ns,
                                receive_own_messages=False)
            can = CanAdapter(can_src)
            self._specs.append(SourceSpec("can", can, rate_hz=sum(e.rate_hz for e in r.encoders), health=can.health))
        gps_model = NmeaGpsModel(self._gps_position, rate_hz=1.0, clock=clk, seed=self.seed + 2)
        self._models.append(gps_model)
        gps = GpsSource(gps_model.port, clock=clk.now_ns, horizontal_sigma_m=r.gps.horizontal_sigma_m,
                        vertical_sigma_m=r.gps.vertical_sigma_m, label="entry")
        self._specs.append(SourceSpec("gps", gps, health=gps.health))
        if lidar and self.world is not None:
            try:
                lid = SimLidarSource(clk, self.t0_ns, self.truth, self.world, r, seed=self.seed + 4,
                                     renderer=self._lidar_renderer)
                self._specs.append(SourceSpec("lidar", lid, droppable=True, cap=2,
                                  estimator_cap=ADMITTED_CAP, rate_hz=r.lidar.rate_hz,
                                              health=lid.health))
            except ImportError as exc:
                log.info("no simulated LiDAR (%s)", exc)
        if camera:
            capture = TriggeredCapture(self._renderer(realistic_camera), clk, readout_s=0.006)
            trig_model = TriggerControllerModel(r.camera.rate_hz, 2000, clock=clk, on_shutter=capture.on_shutter,
                                                seed=self.seed + 3)
            self._models.append(trig_model)
            buf = TriggerBuffer()
            trig = TriggerSource(trig_model.port, clock=clk.now_ns, pair_rate_hz=r.camera.rate_hz, exposure_us=2000)
            feed = TriggerFeed(trig, buf)
            self._specs.append(SourceSpec("trigger", feed, health=feed.health))
            cam = CameraSource(capture, buf, clock=clk.now_ns, window_s=0.45 / (2 * r.camera.rate_hz),
                               latency_s=0.008, jpeg_quality=r.camera.jpeg_quality)
            self._specs.append(SourceSpec("camera", cam, droppable=True, cap=8,
                                  estimator_cap=ADMITTED_CAP, rate_hz=2 * r.camera.rate_hz,
                                          health=cam.health, start=cam.start))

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
            self._warm_up()
            self.t0_ns = self.clock.now_ns() + int(start_delay_s * 1e9)
            self._build(*self._opts)
            for m in self._models:
                m.start()
            self._started = True
        return list(self._specs)

    def topics(self) -> set[str]:
        """The topics the rig's sources will record (before they are built): what the live
        estimator fuses."""
        from pipeodo.app.live.estimator import live_topics

        camera, _, lidar = self._opts
        names = ["imu", "can"] + (["camera"] if camera else [])
        names += ["lidar"] if lidar and self.world is not None else []
        return live_topics(self.robot, names)

    def _warm_up(self) -> None:
        """Build the slow pieces (the LiDAR ray caster: a numba compile that takes minutes on a
        loaded machine) before the motion's start time is set, so that the session does not
        start with its whole true motion in the past."""
        self._lidar_renderer = None
        if self._opts[2] and self.world is not None:
            try:
                from pipeodo.core.lie import se3_from_Rp
                from pipeodo.services.sim.lidar_render import LidarRenderer
            except ImportError:
                return  # _build reports it
            self._lidar_renderer = LidarRenderer(self.world, self.robot)
            self._lidar_renderer.render(se3_from_Rp(self.truth.R_WB[0], self.truth.p_WB[0]), np.random.default_rng(0))

    def texts(self) -> list[tuple[str, str]]:
        if self.scenario is not None and self.scenario.source_toml:
            return [("/sim/scenario", self.scenario.source_toml)]
        return []

    def close(self) -> None:
        for m in self._models:
            try:
                m.stop()
            except Exception as exc:
                log.debug("stopping %s: %s", type(m).__name__, exc)
