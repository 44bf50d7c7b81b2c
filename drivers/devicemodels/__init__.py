"""Register-level models of the I2C IMUs, behind the smbus2 seam the drivers use.

* :mod:`~drivers.devicemodels.base` -- SimClock, SimI2CBus (smbus2 subset, wire time, NACK
  injection), RegisterDevice, ByteFifo (datasheet overflow behaviours), SampleClock.
* :mod:`~drivers.devicemodels.stimulus` -- true rate / specific force over time.
* :mod:`~drivers.devicemodels.mpu6050`, :mod:`~drivers.devicemodels.bmi088`,
  :mod:`~drivers.devicemodels.lsm6dsox` -- the parts, register map per datasheet.

Each model keeps a ``truth`` record (``t_ns``, ``gyro``, ``accel``) of every sample that
entered its FIFO, so tests compare a driver's output with what the device really sampled.
"""
