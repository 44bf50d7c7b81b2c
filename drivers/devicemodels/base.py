"""Building blocks of the register-level device models: clock, bus, register file, FIFO.

A test wires them like the robot wires the hardware::

    clock = SimClock()
    bus = SimI2CBus(clock, bus_hz=400_000)          # the smbus2 subset the drivers use
    imu = bus.attach(Mpu6050Model(stimulus, clock))  # a device at its I2C address
    driver = Mpu6050(I2CBus(bus), now_ns=clock.now_ns, sleep=clock.sleep)

* :class:`SimClock` is the one time base of a test: the host clock the driver reads
  (``now_ns``), the device's oscillator (``clock_ppm`` off it) and ``sleep``, which just
  advances time. Every bus transaction advances it by its duration on the wire
  (9 bits per byte at ``bus_hz``), so a FIFO read takes as long as on the robot.
* :class:`SimI2CBus` dispatches by address and injects NACKs: ``OSError(121,
  'Remote I/O error')`` as the Linux i2c-dev driver raises it (``nack_next``, random
  ``nack_probability``, or an absent address). A NACK happens in the address phase: the
  device sees nothing; ``lose_next_read`` fails a read after its data phase instead (the
  device's FIFO has popped, the bytes are lost), the case a driver must resynchronise from.
* :class:`RegisterDevice` holds the 256-byte register file and implements burst reads with
  auto-increment (``next_reg``: FIFO data registers override it).
* :class:`ByteFifo` is a FIFO of fixed byte capacity with the overflow behaviours the
  datasheets describe (``overwrite_bytes``: MPU-6050 ring, oldest *bytes* lost;
  ``overwrite_frames``: oldest whole frames lost; ``stop``: new data dropped).
* :class:`SampledDevice` is a :class:`RegisterDevice` that samples a stimulus on its own
  oscillator (:class:`SampleClock`) into a :class:`ByteFifo`: the base of the IMU models.
"""

from __future__ import annotations

import errno
import logging
from collections.abc import Callable

import numpy as np

log = logging.getLogger(__name__)

Stimulus = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]  # t_s (N,) -> gyro_B (N,3), accel_B (N,3)


class SimClock:
    """Simulated host clock in int64 ns; ``sleep`` advances it."""

    def __init__(self, t0_ns: int = 1_797_000_000_000_000_000) -> None:
        self.t0_ns = int(t0_ns)
        self.t_ns = int(t0_ns)

    def now_ns(self) -> int:
        return self.t_ns

    __call__ = now_ns

    def advance_ns(self, dt_ns: int) -> None:
        self.t_ns += int(dt_ns)

    def sleep(self, dt_s: float) -> None:
        if dt_s > 0:
            self.t_ns += int(round(dt_s * 1e9))

    def seconds(self, t_ns: np.ndarray | int) -> np.ndarray:
        """Seconds since ``t0_ns`` (the time base stimuli are written in)."""
        return (np.asarray(t_ns, dtype=np.int64) - self.t0_ns) * 1e-9


class RegisterDevice:
    """A device with a 256-byte register file at an I2C address."""

    def __init__(self, address: int, clock: SimClock) -> None:
        self.address = int(address)
        self.clock = clock
        self.regs = bytearray(256)

    # hooks for subclasses
    def catch_up(self, t_ns: int) -> None:
        """Advance the device's internal state (sampling) to host time ``t_ns``."""

    def next_reg(self, reg: int) -> int:
        return (reg + 1) & 0xFF

    def read_reg(self, reg: int) -> int:
        return self.regs[reg]

    def write_reg(self, reg: int, value: int) -> None:
        self.regs[reg] = value & 0xFF

    # transactions (called by the bus)
    def read(self, reg: int, n: int) -> list[int]:
        out = []
        for _ in range(n):
            out.append(self.read_reg(reg) & 0xFF)
            reg = self.next_reg(reg)
        return out

    def write(self, reg: int, data: list[int]) -> None:
        for v in data:
            self.write_reg(reg, v)
            reg = self.next_reg(reg)


class SimI2CBus:
    """The smbus2 subset over simulated devices, with wire time and NACK injection."""

    def __init__(
        self, clock: SimClock, *, bus_hz: float = 400_000.0, nack_probability: float = 0.0, seed: int = 0
    ) -> None:
        self.clock = clock
        self.bus_hz = float(bus_hz)
        self.devices: dict[int, RegisterDevice] = {}
        self.nack_probability = float(nack_probability)
        self.rng = np.random.default_rng(seed)
        self._nack_next: dict[int | None, int] = {}
        self._lose_next: dict[tuple[int | None, int | None], int] = {}
        self.transactions = 0
        self.nacks_injected = 0

    def attach(self, device: RegisterDevice) -> RegisterDevice:
        self.devices[device.address] = device
        return device

    def nack_next(self, count: int, address: int | None = None) -> None:
        """The next ``count`` transactions (to ``address``, or any) are NACKed."""
        self._nack_next[address] = self._nack_next.get(address, 0) + int(count)

    def lose_next_read(self, count: int = 1, address: int | None = None, register: int | None = None) -> None:
        """The next ``count`` block reads (of ``register`` at ``address``, or any) fail *after*
        the data phase (a timeout or arbitration loss): the device has delivered, FIFOs have
        popped, the host gets OSError(121)."""
        key = (address, register)
        self._lose_next[key] = self._lose_next.get(key, 0) + int(count)

    def _begin(self, addr: int, nbytes: int) -> RegisterDevice:
        self.transactions += 1
        # start + address + register + restart + address, then the data bytes; 9 bits each
        self.clock.advance_ns(int(round((4 + nbytes) * 9 / self.bus_hz * 1e9)))
        for key in (addr, None):
            if self._nack_next.get(key, 0) > 0:
                self._nack_next[key] -= 1
                self._nack()
        if self.nack_probability and self.rng.random() < self.nack_probability:
            self._nack()
        dev = self.devices.get(addr)
        if dev is None:
            self._nack()
        dev.catch_up(self.clock.now_ns())
        return dev

    def _nack(self) -> None:
        self.nacks_injected += 1
        raise OSError(errno.EREMOTEIO, "Remote I/O error")

    # smbus2 API subset
    def read_byte_data(self, i2c_addr: int, register: int, force: bool | None = None) -> int:
        return self._begin(i2c_addr, 1).read(register, 1)[0]

    def write_byte_data(self, i2c_addr: int, register: int, value: int, force: bool | None = None) -> None:
        self._begin(i2c_addr, 1).write(register, [value])

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int, force: bool | None = None) -> list[int]:
        if not 0 < length <= 32:
            raise ValueError(f"Desired block length over 32 bytes: {length}")  # smbus2's own check
        out = self._begin(i2c_addr, length).read(register, length)
        for key in ((i2c_addr, register), (i2c_addr, None), (None, register), (None, None)):
            if self._lose_next.get(key, 0) > 0:
                self._lose_next[key] -= 1
                self._nack()
        return out

    def write_i2c_block_data(self, i2c_addr: int, register: int, data: list[int], force: bool | None = None) -> None:
        if len(data) > 32:
            raise ValueError("Data length cannot exceed 32 bytes")
        self._begin(i2c_addr, len(data)).write(register, list(data))

    def close(self) -> None:
        pass


class ByteFifo:
    """A byte FIFO of fixed capacity; ``push`` whole frames, ``pop`` any number of bytes."""

    def __init__(self, capacity: int, policy: str) -> None:
        if policy not in ("overwrite_bytes", "overwrite_frames", "stop"):
            raise ValueError(f"unknown FIFO overflow policy {policy!r}")
        self.capacity = int(capacity)
        self.policy = policy
        self.buf = bytearray()
        self.frames_lost = 0  # since the last clear_lost()
        self.overflowed = False

    def __len__(self) -> int:
        return len(self.buf)

    def clear(self) -> None:
        self.buf.clear()
        self.frames_lost = 0
        self.overflowed = False

    def push(self, frames: bytes, frame_size: int) -> None:
        if not frames:
            return
        if self.policy == "overwrite_bytes":
            self.buf += frames
            excess = len(self.buf) - self.capacity
            if excess > 0:
                del self.buf[:excess]
                self.overflowed = True
                self.frames_lost += -(-excess // frame_size)
        elif self.policy == "overwrite_frames":
            self.buf += frames
            excess = len(self.buf) - self.capacity
            if excess > 0:
                drop = -(-excess // frame_size) * frame_size  # whole frames (all frames have frame_size)
                del self.buf[:drop]
                self.overflowed = True
                self.frames_lost += drop // frame_size
        else:  # stop
            room = (self.capacity - len(self.buf)) // frame_size * frame_size
            if room < len(frames):
                self.overflowed = True
                self.frames_lost += (len(frames) - room) // frame_size
            self.buf += frames[:room]

    def pop(self, n: int) -> bytes:
        out = bytes(self.buf[:n])
        del self.buf[:n]
        return out


class SampleClock:
    """The device oscillator: sample times at the configured ODR off by ``ppm``."""

    def __init__(self, ppm: float = 0.0) -> None:
        self.ppm = float(ppm)
        self.odr_hz = 0.0
        self.running = False
        self._start_ns = 0
        self._k = 0

    def start(self, t_ns: int, odr_hz: float) -> None:
        """(Re)start sampling at ``odr_hz`` from ``t_ns`` (first sample one period later)."""
        self.odr_hz = float(odr_hz)
        self.running = odr_hz > 0
        self._start_ns = int(t_ns)
        self._k = 0

    def stop(self) -> None:
        self.running = False

    @property
    def period_ns(self) -> float:
        return 1e9 / (self.odr_hz * (1.0 + self.ppm * 1e-6))

    def due(self, t_ns: int) -> np.ndarray:
        """Times (int64 ns) of the samples produced since the last call, up to ``t_ns``."""
        if not self.running:
            return np.empty(0, dtype=np.int64)
        T = self.period_ns
        k_last = int(np.floor((t_ns - self._start_ns) / T)) - 1  # sample k at start + (k+1) T
        if k_last < self._k:
            return np.empty(0, dtype=np.int64)
        k = np.arange(self._k, k_last + 1, dtype=np.float64)
        self._k = k_last + 1
        return self._start_ns + np.round((k + 1.0) * T).astype(np.int64)


def quantise(values: np.ndarray, lsb: float, bits: int = 16) -> np.ndarray:
    """Values in SI over the LSB size, rounded and saturated to a signed ``bits`` integer."""
    lo, hi = -(1 << (bits - 1)), (1 << (bits - 1)) - 1
    return np.clip(np.round(np.asarray(values) / lsb), lo, hi).astype(np.int64)


class SampledDevice(RegisterDevice):
    """A sensor register device sampling a stimulus on its own oscillator into a FIFO: the state
    the IMU models share (stimulus, :class:`SampleClock` off by ``clock_ppm``, :class:`ByteFifo`,
    optional :class:`SampleRecorder` truth). Register maps and FIFO formats stay per device."""

    def __init__(self, address: int, clock: SimClock, stimulus: Stimulus, *, clock_ppm: float, fifo_bytes: int,
                 fifo_policy: str, record: bool) -> None:
        super().__init__(address, clock)
        self.stimulus = stimulus
        self.sampler = SampleClock(clock_ppm)
        self.fifo = ByteFifo(fifo_bytes, fifo_policy)
        self.truth = SampleRecorder() if record else None

    def due_samples(self, t_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The samples the oscillator produced since the last call up to host time ``t_ns``:
        (t_ns (K,) int64, gyro_B (K, 3), accel_B (K, 3)) of the true stimulus; K may be 0."""
        t = self.sampler.due(t_ns)
        if t.size == 0:
            return t, np.empty((0, 3)), np.empty((0, 3))
        gyro, accel = self.stimulus(self.clock.seconds(t))
        return t, gyro, accel


class SampleRecorder:
    """Optional truth record of what a model sampled (true times, true stimulus values)."""

    def __init__(self) -> None:
        self._t: list[np.ndarray] = []
        self._g: list[np.ndarray] = []
        self._a: list[np.ndarray] = []

    def add(self, t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray) -> None:
        self._t.append(t_ns)
        self._g.append(gyro)
        self._a.append(accel)

    @property
    def t_ns(self) -> np.ndarray:
        return np.concatenate(self._t) if self._t else np.empty(0, dtype=np.int64)

    @property
    def gyro(self) -> np.ndarray:
        return np.concatenate(self._g) if self._g else np.empty((0, 3))

    @property
    def accel(self) -> np.ndarray:
        return np.concatenate(self._a) if self._a else np.empty((0, 3))
