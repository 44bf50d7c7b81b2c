"""The IMU polling loop over a device model."""

import math

import numpy as np
import pytest

from drivers.devicemodels import stimulus
from drivers.devicemodels.mpu6050 import Mpu6050Model
from drivers.imu_source import ImuSource, driver_from_config, make_imu_driver
from drivers.i2c.mpu6050 import Mpu6050
from imu_rig import rig
from pipeodo.core.config import ImuConfig
from pipeodo.core.errors import ConfigError, DeviceError
from pipeodo.core.types import ImuSample


def test_loop_yields_time_ordered_samples_at_rate():
    clock, sim, bus = rig()
    model = sim.attach(Mpu6050Model(stimulus.sinusoid(), clock))
    drv = Mpu6050(bus, rate_hz=200, now_ns=clock.now_ns, sleep=clock.sleep)
    with ImuSource(drv) as src:
        out = list(src.samples(duration_s=3.0))
    assert all(isinstance(s, ImuSample) for s in out)
    t = np.array([s.t_ns for s in out])
    assert np.all(np.diff(t) > 0)
    assert len(out) == pytest.approx(600, abs=10)
    assert src.health.samples == len(out) and src.health.overflows == 0 and src.health.errors == 0
    g = np.array([s.gyro_B for s in out])
    np.testing.assert_allclose(g, model.truth.gyro[: len(out)], atol=drv.gyro_lsb)
    assert src.health.rate_hz == pytest.approx(200.0, rel=1e-3)


def test_transient_nack_storm_reopens_and_continues():
    clock, sim, bus = rig()
    sim.attach(Mpu6050Model(stimulus.constant(), clock))
    drv = Mpu6050(bus, rate_hz=200, now_ns=clock.now_ns, sleep=clock.sleep)
    src = ImuSource(drv, poll_interval_s=0.01).open()
    clock.sleep(0.05)
    assert len(src.poll()) > 0
    sim.nack_next(5, address=0x68)  # exactly one readout's retries
    assert src.poll() == []
    assert src.health.errors == 1 and src.health.reopens == 1
    clock.sleep(0.05)
    assert len(src.poll()) > 0
    sim.nack_next(10_000, address=0x68)
    src.poll(), src.poll()
    with pytest.raises(DeviceError, match="NACK storm"):
        src.poll()


def test_factory_from_robot_description():
    clock, sim, bus = rig()
    drv = driver_from_config(
        ImuConfig(model="mpu6050", rate_hz=100, gyro_range_rad_s=math.radians(400)), bus, now_ns=clock.now_ns
    )
    assert isinstance(drv, Mpu6050) and drv.requested_rate_hz == 100 and drv.address == 0x68
    with pytest.raises(ConfigError, match=r"imu.model = 'adxl345': no driver"):
        make_imu_driver("adxl345", bus)


@pytest.mark.parametrize("model", ["bmi088", "lsm6dsox", "mpu9250"])
def test_every_part_through_the_factory_and_loop(model):
    from drivers.devicemodels.bmi088 import Bmi088AccelModel, Bmi088GyroModel
    from drivers.devicemodels.lsm6dsox import Lsm6dsoxModel

    clock, sim, bus = rig()
    stim = stimulus.constant(gyro_B=(0.1, -0.2, 0.3), accel_B=(0.5, 0.0, 9.80665))
    if model == "bmi088":
        sim.attach(Bmi088AccelModel(stim, clock))
        sim.attach(Bmi088GyroModel(stim, clock))
    elif model == "lsm6dsox":
        sim.attach(Lsm6dsoxModel(stim, clock))
    else:
        sim.attach(Mpu6050Model(stim, clock, variant="mpu9250"))
    cfg = ImuConfig(model=model, rate_hz=200)
    drv = driver_from_config(cfg, bus, now_ns=clock.now_ns, sleep=clock.sleep)
    with ImuSource(drv) as src:
        out = list(src.samples(duration_s=2.0))
    assert len(out) == pytest.approx(2.0 * drv.odr_hz, abs=15)
    g = np.array([s.gyro_B for s in out])
    a = np.array([s.accel_B for s in out])
    np.testing.assert_allclose(g, np.tile([0.1, -0.2, 0.3], (len(out), 1)), atol=drv.gyro_lsb)
    np.testing.assert_allclose(a, np.tile([0.5, 0.0, 9.80665], (len(out), 1)), atol=drv.accel_lsb)
    assert src.health.overflows == 0 and src.health.lost_samples == 0


def test_open_imu_source_for_the_live_runner():
    import threading

    from drivers.imu_source import open_imu_source
    from pipeodo.core.config import RobotDescription

    clock, sim, bus = rig()
    model = sim.attach(Mpu6050Model(stimulus.constant(), clock))
    robot = RobotDescription(imu=ImuConfig(model="mpu6050", rate_hz=200))
    src = open_imu_source(robot, bus=bus, clock=clock.now_ns)
    assert model.regs[0x19] == 4  # configured at open: 200 Hz
    src.source.sleep = clock.sleep
    src.source.monotonic = lambda: clock.now_ns() * 1e-9
    stop = threading.Event()
    got = []
    for s in src.frames(stop):
        got.append(s)
        if len(got) == 100:
            stop.set()
    assert len(got) >= 100 and all(isinstance(s, ImuSample) for s in got)
    h = src.health()
    assert h["count"] >= 100 and h["i2c_nacks"] == 0 and h["driver_overflows"] == 0
    assert not drv_is_awake(model)


def drv_is_awake(model):
    return not model.regs[0x6B] & 0x40


def test_open_imu_source_wrong_device_fails_before_run():
    from drivers.imu_source import open_imu_source
    from pipeodo.core.config import RobotDescription

    clock, sim, bus = rig()
    sim.attach(Mpu6050Model(stimulus.constant(), clock))
    robot = RobotDescription(imu=ImuConfig(model="lsm6dsox"))
    with pytest.raises(DeviceError, match=r"device 0x6A: NACK storm"):
        open_imu_source(robot, bus=bus, clock=clock.now_ns)
