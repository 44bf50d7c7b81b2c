"""The crawler's real devices as live-runner sources, and the adapters that make drivers sources.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from pipeodo.core.config import RobotDescription


from pipeodo.app.live.queues import ADMITTED_CAP, SourceSpec

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------- hardware
@dataclass
class HardwarePorts:
    """Where the crawler's devices are attached (command-line options of ``pipeodo live``).

    A value of ``"none"`` (or None) leaves that device out.
    """

    i2c_bus: int | None = 1
    imu_address: int | None = None  # None: the driver's default for robot.imu.model
    can_channel: str | None = "can0"
    can_interface: str = "socketcan"
    trigger_port: str | None = "/dev/ttyACM0"
    gps_port: str | None = "/dev/ttyUSB0"
    camera: str | None = "0"
    lidar: bool = False


def build_hardware_sources(robot: RobotDescription, ports: HardwarePorts, clock: Callable[[], int] = time.time_ns):
    """Open the real devices; returns (sources, closeables). Each missing device is a DeviceError
    naming it, raised before anything starts."""
    from pipeodo.core.errors import DeviceError

    sources: list[SourceSpec] = []
    if ports.i2c_bus is not None:
        imu = _open_imu(robot, ports, clock)
        sources.append(SourceSpec("imu", imu, rate_hz=robot.imu.rate_hz, health=imu.health))
    if ports.can_channel:
        from drivers.can.source import CanSource

        src = CanSource(ports.can_interface, ports.can_channel, timestamps="bus", now_ns=clock)
        can = CanAdapter(src)
        rate = sum(e.rate_hz for e in robot.encoders) or None
        sources.append(SourceSpec("can", can, rate_hz=rate, health=can.health))
    if ports.gps_port:
        from drivers.serial.gps_source import GpsSource

        gps = GpsSource(ports.gps_port, clock=clock, horizontal_sigma_m=robot.gps.horizontal_sigma_m,
                        vertical_sigma_m=robot.gps.vertical_sigma_m)
        sources.append(SourceSpec("gps", gps, health=gps.health))
    if ports.camera:
        from drivers.camera.opencv_source import CameraSource, TriggerBuffer, open_capture

        buf = None
        if ports.trigger_port:
            from drivers.serial.trigger_source import TriggerSource

            buf = TriggerBuffer()
            trig = TriggerSource(ports.trigger_port, clock=clock, pair_rate_hz=robot.camera.rate_hz)
            feed = TriggerFeed(trig, buf)
            sources.append(SourceSpec("trigger", feed, health=feed.health))
        cap = open_capture(ports.camera, robot.camera.width, robot.camera.height, 2 * robot.camera.rate_hz)
        cam = CameraSource(cap, buf, clock=clock, jpeg_quality=robot.camera.jpeg_quality)
        sources.append(SourceSpec("camera", cam, droppable=True, cap=8,
                                  estimator_cap=ADMITTED_CAP, rate_hz=2 * robot.camera.rate_hz,
                                  health=cam.health, start=cam.start))
    if ports.lidar:
        from drivers.camera.realsense_source import RealSenseSource

        lid = robot.lidar
        rs = RealSenseSource(rate_hz=30, range_min_m=lid.range_min_m, range_max_m=lid.range_max_m, clock=clock)
        sources.append(SourceSpec("lidar", rs, droppable=True, cap=2,
                                  estimator_cap=ADMITTED_CAP, rate_hz=None, health=rs.health))
    if not sources:
        raise DeviceError("pipeodo live: no device selected (every port is 'none')")
    return sources


def _open_imu(robot: RobotDescription, ports: HardwarePorts, clock):
    """The I2C IMU (``robot.imu.model``) on ``/dev/i2c-<bus>`` through smbus2, polled by
    :class:`drivers.imu_source.ImuSource`; identity check and configuration happen here, so a
    wrong or absent device fails before the session starts."""
    from drivers.i2c.bus import open_i2c_bus
    from drivers.imu_source import ImuSource, make_imu_driver

    bus = open_i2c_bus(ports.i2c_bus)
    imu = robot.imu
    driver = make_imu_driver(imu.model, bus, address=ports.imu_address, rate_hz=imu.rate_hz,
                             gyro_range_rad_s=imu.gyro_range_rad_s, accel_range_m_s2=imu.accel_range_m_s2, now_ns=clock)
    src = ImuSource(driver)
    src.open()
    return ImuSourceAdapter(src)


class ImuSourceAdapter:
    """:class:`drivers.imu_source.ImuSource` as a runner source (frames(stop), close, health)."""

    name = "imu"

    def __init__(self, src) -> None:
        self.src = src
        self._stop = threading.Event()

    def frames(self, stop: threading.Event | None = None):
        try:
            yield from self.src.samples(stop=stop or self._stop)
        finally:
            self.src.close()

    def __iter__(self):
        return self.frames(self._stop)

    def close(self) -> None:
        self._stop.set()

    def health(self) -> dict:
        d = self.src.health.as_dict()
        d["count"] = d.get("samples", 0)
        return d


class CanAdapter:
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
