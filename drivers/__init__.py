"""Hardware sources of pipeodo: they yield :mod:`pipeodo.core.types` measurements.

Sub-packages (each imports only ``pipeodo`` core modules; hardware libraries such as
``smbus2`` and ``can`` are imported inside the function that opens a real device):

* :mod:`drivers.i2c` -- I2C IMUs (MPU-6050/9250, BMI088, LSM6DSOX) behind an injected
  SMBus-like object, FIFO burst reads, timestamps reconstructed from the FIFO.
* :mod:`drivers.devicemodels` -- register-level models of those IMUs (the seam for tests).
* :mod:`drivers.can` -- CAN encoder decoding (CiA 406, ODrive, DBC), live python-can
  reader, candump/ASC/BLF log readers.
* :mod:`drivers.imu_source` -- the polling loop that owns an IMU driver and yields samples;
  ``open_imu_source(robot, bus, address, clock)`` is what ``pipeodo live`` opens.
* :mod:`drivers.serial`, :mod:`drivers.camera` -- trigger controller / GPS over pyserial,
  cameras through OpenCV and LiDAR (see their own docstrings).
"""
