"""I2C IMU drivers behind an injected SMBus-like object.

* :mod:`~drivers.i2c.bus` -- :class:`I2CBus` (retries NACKs, counts, raises DeviceError on
  storms), :func:`open_i2c_bus` (smbus2, imported there only).
* :mod:`~drivers.i2c.mpu6050` (MPU-6050/9250/9255), :mod:`~drivers.i2c.bmi088`,
  :mod:`~drivers.i2c.lsm6dsox` -- one class each, the interface in :mod:`~drivers.i2c.common`.
* :mod:`~drivers.i2c.timestamps` -- :class:`FifoTimestamper`, host-clock sample times from
  FIFO counts and the ODR with drift tracking.
"""
