"""Protocol-level model of the trigger controller, writing to the master end of a pty.

The model fires at twice the pair rate, alternating visual (LED) and profile (laser)
triggers, and writes one TRIGGER frame per shutter plus a STATUS frame every second. Its
microsecond clock has its own offset and drift against the host. Each trigger also calls
``on_shutter(t_host_ns, kind, exposure_ns)``: the hardware trigger line into the camera,
which the simulated camera uses to expose a frame.

Fault injection for the tests: ``garbage_probability`` (random bytes between frames),
``corrupt_probability`` (one flipped bit in a frame), ``drop_probability`` (a frame never
sent: a sequence gap).
"""

from __future__ import annotations

import errno
import os
from collections import deque
from collections.abc import Callable

import numpy as np

from drivers.devicemodels.pty import PtyDeviceModel, open_pty  # noqa: F401  (open_pty re-exported)
from drivers.serial import trigger_protocol as tp
from drivers.serial.clock_sync import HostClock


class TriggerControllerModel(PtyDeviceModel):
    thread_name = "trigger-model"

    def __init__(
        self,
        pair_rate_hz: float = 30.0,
        exposure_us: int = 2000,
        *,
        clock: HostClock | None = None,
        device_offset_us: int = 123_456_789,
        drift_ppm: float = 20.0,
        on_shutter: Callable[[int, str, int], None] | None = None,
        garbage_probability: float = 0.0,
        corrupt_probability: float = 0.0,
        drop_probability: float = 0.0,
        seed: int = 0,
        start_seq: int = 0,
        history: int = 4096,
    ) -> None:
        super().__init__()
        self.clock = clock or HostClock()
        self.pair_rate_hz = pair_rate_hz
        self.exposure_us = exposure_us
        self.device_offset_us = device_offset_us
        self.drift = drift_ppm * 1e-6
        self.on_shutter = on_shutter
        self.p_garbage = garbage_probability
        self.p_corrupt = corrupt_probability
        self.p_drop = drop_probability
        self.rng = np.random.default_rng(seed)
        self.seq = start_seq
        self.fired: deque[tuple[int, str]] = deque(maxlen=history)  # (host ns, kind) of recent triggers
        self.bytes_dropped = 0  # UART overflow: the host did not read fast enough
        self.configs: list[tp.ConfigMessage] = []
        self._t0_host: int | None = None
        self._parser = tp.StreamParser()

    def device_us(self, t_host_ns: int) -> int:
        """The controller's microsecond clock at host time ``t_host_ns``."""
        assert self._t0_host is not None
        dt = t_host_ns - self._t0_host
        return self.device_offset_us + int(dt * (1.0 + self.drift) / 1000)

    def start(self) -> "TriggerControllerModel":
        self._t0_host = self.clock.now_ns()
        return super().start()

    def _write(self, data: bytes) -> None:
        try:
            n = os.write(self.master_fd, data)
            self.bytes_dropped += len(data) - n
        except OSError as exc:
            if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EIO):
                self.bytes_dropped += len(data)
            else:
                raise

    def _read_host(self) -> None:
        try:
            data = os.read(self.master_fd, 4096)
        except OSError:
            return
        for m in self._parser.feed(data):
            if isinstance(m, tp.ConfigMessage):
                self.configs.append(m)
                self.pair_rate_hz = m.pair_rate_hz
                self.exposure_us = m.exposure_us

    def _run(self) -> None:
        assert self._t0_host is not None
        t_next = self._t0_host + 1_000_000  # first trigger 1 ms after start
        t_status = self._t0_host
        kind_i = 0
        fired_total = 0
        while not self._stop.is_set():
            self.clock.sleep_until(t_next, self._stop)
            if self._stop.is_set():
                break
            self._read_host()
            kind = "visual" if kind_i % 2 == 0 else "profile"
            kind_i += 1
            fired_total += 1
            self.fired.append((t_next, kind))
            if self.on_shutter is not None:
                self.on_shutter(t_next, kind, self.exposure_us * 1000)
            frame = tp.encode_trigger(self.seq, self.device_us(t_next), kind, self.exposure_us)
            self.seq = (self.seq + 1) & 0xFFFF
            self._emit(frame)
            if t_next - t_status >= 1_000_000_000:
                t_status = t_next
                self._emit(tp.encode_status(self.seq, self.device_us(t_next), fired_total))
                self.seq = (self.seq + 1) & 0xFFFF
            t_next += int(round(1e9 / (2.0 * self.pair_rate_hz)))

    def _emit(self, frame: bytes) -> None:
        rng = self.rng
        if self.p_garbage and rng.random() < self.p_garbage:
            g = rng.integers(0, 256, int(rng.integers(1, 24)), dtype=np.uint8).tobytes()
            self._write(g)
        if self.p_drop and rng.random() < self.p_drop:
            return
        if self.p_corrupt and rng.random() < self.p_corrupt:
            b = bytearray(frame)
            i = int(rng.integers(2, len(b)))
            b[i] ^= 1 << int(rng.integers(0, 8))
            frame = bytes(b)
        self._write(frame)
