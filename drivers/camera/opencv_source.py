"""Camera frames from cv2.VideoCapture, paired with trigger times and JPEG-compressed off the capture thread.

Pipeline (one :class:`CameraSource`)::

    capture thread:   cap.read() -> (t_rx, BGR)  -> raw queue (bounded; full -> frame dropped, counted)
    encoder thread(s): raw queue -> trigger match -> cv2.imencode(JPEG) -> ImageFrame -> output queue

The capture thread only reads and stamps, so a slow encoder never makes the camera
driver's own buffer overflow silently: the drop happens here, where it is counted.
``cv2.imencode`` releases the GIL, so the encoder runs in parallel with Python work.

Pairing: the trigger controller reports each shutter time (``drivers.serial.trigger_source``).
A frame received at ``t_rx`` belongs to the unused trigger nearest to ``t_rx - latency_s``
within ``window_s``; its kind (visual/profile) comes from that trigger and its stamp is the
trigger's mid-exposure time. A frame without a trigger in the window is dropped and counted
(``unpaired``): its kind would be a guess. Without a trigger buffer (``triggers=None``)
kinds alternate starting with visual and the stamp is ``t_rx - latency_s``.

Captures: anything with ``read() -> (ok, img)`` and ``release()``: ``cv2.VideoCapture``
(device index, V4L2 path, video file), :class:`DirectoryCapture` (image files, for tests
and replays of frame dumps) or the simulator's triggered capture.
"""

from __future__ import annotations

import bisect
import logging
import queue
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from pipeodo.core.errors import DeviceError
from pipeodo.core.types import ImageFrame

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


class TriggerBuffer:
    """Recent trigger events (anything with ``t_ns``, ``kind``, ``mid_exposure_ns``), thread-safe."""

    def __init__(self, horizon_s: float = 2.0) -> None:
        self.horizon_ns = int(horizon_s * 1e9)
        self._t: list[int] = []
        self._ev: list = []
        self._used: list[bool] = []
        self._cond = threading.Condition()
        self.count = 0

    def add(self, ev) -> None:
        with self._cond:
            i = bisect.bisect_right(self._t, ev.t_ns)
            self._t.insert(i, ev.t_ns)
            self._ev.insert(i, ev)
            self._used.insert(i, False)
            cut = bisect.bisect_left(self._t, ev.t_ns - self.horizon_ns)
            if cut:
                del self._t[:cut], self._ev[:cut], self._used[:cut]
            self.count += 1
            self._cond.notify_all()

    def latest_ns(self) -> int | None:
        with self._cond:
            return self._t[-1] if self._t else None

    def match(self, t_ns: int, window_ns: int, wait_s: float = 0.0, causal_tol_ns: int = 2_000_000):
        """Take the unused event nearest ``t_ns`` within ``window_ns``; wait up to ``wait_s``
        for an event at or after ``t_ns`` to arrive (the serial report may lag the frame).

        Causality: a frame is exposed after its trigger, so a trigger later than ``t_ns`` by
        more than ``causal_tol_ns`` (stamp jitter) cannot be its trigger, however near. Without
        this, a frame whose own trigger report has not arrived yet (at start-up, or when the
        serial link lags) was paired with the *next* trigger and got the other kind."""
        deadline = time.monotonic() + wait_s
        with self._cond:
            while (not self._t or self._t[-1] < t_ns) and wait_s > 0:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(left)
            lo = bisect.bisect_left(self._t, t_ns - window_ns)
            hi = bisect.bisect_right(self._t, t_ns + min(window_ns, causal_tol_ns))
            best, best_d = None, None
            for i in range(lo, hi):
                if not self._used[i]:
                    d = abs(self._t[i] - t_ns)
                    if best_d is None or d < best_d:
                        best, best_d = i, d
            if best is None:
                return None
            self._used[best] = True
            return self._ev[best]


class DirectoryCapture:
    """A VideoCapture look-alike over the image files of a directory (sorted by name).

    rate_hz paces ``read`` (None: as fast as possible); loop restarts at the end.
    """

    def __init__(self, path: str | Path, rate_hz: float | None = None, loop: bool = False) -> None:
        self.path = Path(path)
        self.files = sorted(p for p in self.path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self.files:
            raise DeviceError(f"{self.path}: no image files ({', '.join(IMAGE_SUFFIXES)}) in the directory")
        self.rate_hz = rate_hz
        self.loop = loop
        self._i = 0
        self._t_next: float | None = None

    def isOpened(self) -> bool:  # noqa: N802 (cv2 API)
        return True

    def read(self) -> tuple[bool, np.ndarray | None]:
        import cv2

        if self._i >= len(self.files):
            if not self.loop:
                return False, None
            self._i = 0
        if self.rate_hz:
            if self._t_next is None:
                self._t_next = time.monotonic()
            dt = self._t_next - time.monotonic()
            if dt > 0:
                time.sleep(dt)
            # a late reader does not get a burst: the next frame is one period after now at the earliest
            self._t_next = max(self._t_next, time.monotonic()) + 1.0 / self.rate_hz
        f = self.files[self._i]
        self._i += 1
        img = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if img is None:
            raise DeviceError(f"{f}: not a readable image")
        return True, img

    def release(self) -> None:
        self._i = len(self.files)
        self.loop = False


def _is_finite(capture) -> bool:
    """True for captures that end (image directories, video files), False for cameras."""
    if isinstance(capture, DirectoryCapture):
        return True
    if hasattr(capture, "on_shutter"):
        return False
    try:
        import cv2

        return float(capture.get(cv2.CAP_PROP_FRAME_COUNT)) > 0
    except Exception:
        return False


def open_capture(spec: str | int, width: int | None = None, height: int | None = None, rate_hz: float | None = None):
    """Open a camera index / device path / video file (cv2.VideoCapture) or an image directory."""
    import cv2

    if isinstance(spec, str) and Path(spec).is_dir():
        return DirectoryCapture(spec, rate_hz)
    if isinstance(spec, str) and spec.isdigit():
        spec = int(spec)
    is_device = isinstance(spec, int) or str(spec).startswith("/dev/video")
    cap = cv2.VideoCapture(spec, cv2.CAP_V4L2) if is_device else cv2.VideoCapture(str(spec))
    if not cap.isOpened():
        raise DeviceError(f"camera {spec}: cv2.VideoCapture could not open it")
    if is_device:
        if width:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
        if height:
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
        if rate_hz:
            cap.set(cv2.CAP_PROP_FPS, rate_hz)
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # newest frame: latency matters more than backlog
    return cap


class CameraSource:
    """Iterable of :class:`pipeodo.core.types.ImageFrame` from a capture, paired with triggers."""

    name = "camera"

    def __init__(
        self,
        capture,
        triggers: TriggerBuffer | None = None,
        *,
        clock: Callable[[], int] | None = None,
        window_s: float = 0.012,
        latency_s: float = 0.0,
        trigger_wait_s: float = 0.05,
        jpeg_quality: int = 85,
        raw_queue_size: int = 4,
        encoder_threads: int = 1,
        finite: bool | None = None,
    ) -> None:
        self.capture = capture
        # a file or directory ends; a camera that fails a read is retried (and counted)
        self.finite = _is_finite(capture) if finite is None else bool(finite)
        self.triggers = triggers
        self._clock = clock or time.time_ns
        self.window_ns = int(window_s * 1e9)
        self.latency_ns = int(latency_s * 1e9)
        self.trigger_wait_s = trigger_wait_s
        self.jpeg_quality = int(jpeg_quality)
        self._raw: queue.Queue = queue.Queue(maxsize=raw_queue_size)
        self._out: queue.Queue = queue.Queue(maxsize=64)
        self._stop = threading.Event()
        self._capture_done = threading.Event()
        self._threads: list[threading.Thread] = []
        self._n_encoders = encoder_threads
        self._kind_toggle = 0
        self._lock = threading.Lock()
        self.captured = 0
        self.dropped_raw = 0  # encoder fell behind
        self.dropped_out = 0  # consumer fell behind
        self.unpaired = 0  # no trigger within the window
        self.encoded = 0
        self.read_failures = 0

    def health(self) -> dict:
        return {
            "captured": self.captured,
            "encoded": self.encoded,
            "dropped": self.dropped_raw + self.dropped_out,
            "dropped_encoder": self.dropped_raw,
            "dropped_consumer": self.dropped_out,
            "unpaired": self.unpaired,
            "read_failures": self.read_failures,
        }

    def start(self) -> "CameraSource":
        if self._threads:
            return self
        t = threading.Thread(target=self._capture_loop, name="camera-capture", daemon=True)
        self._threads.append(t)
        for i in range(self._n_encoders):
            self._threads.append(threading.Thread(target=self._encode_loop, name=f"camera-jpeg-{i}", daemon=True))
        for t in self._threads:
            t.start()
        return self

    def close(self) -> None:
        self._stop.set()
        try:
            self.capture.release()
        except Exception:
            pass
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=2.0)

    def _capture_loop(self) -> None:
        try:
            while not self._stop.is_set():
                ok, img = self.capture.read()
                if not ok or img is None:
                    if self._stop.is_set():
                        break
                    self.read_failures += 1
                    if self.finite and self.read_failures > 3:
                        break  # end of the file / directory
                    if not hasattr(self.capture, "on_shutter"):
                        self._stop.wait(0.01)  # a camera hiccup (USB): retry
                    continue
                # a capture that knows when its frame was read out (a driver buffer stamp, the
                # simulator) gives that time; else the host stamps it now
                stamp = getattr(self.capture, "frame_time_ns", None)
                t_rx = (stamp() if callable(stamp) else None) or self._clock()
                self.captured += 1
                try:
                    self._raw.put_nowait((t_rx, img))
                except queue.Full:
                    self.dropped_raw += 1
        finally:
            self._capture_done.set()

    def _pair(self, t_rx: int) -> tuple[int, str] | None:
        t_exp = t_rx - self.latency_ns
        if self.triggers is None:
            with self._lock:
                kind = "visual" if self._kind_toggle % 2 == 0 else "profile"
                self._kind_toggle += 1
            return t_exp, kind
        ev = self.triggers.match(t_exp, self.window_ns, self.trigger_wait_s)
        if ev is None:
            return None
        return ev.mid_exposure_ns, ev.kind

    def _encode_loop(self) -> None:
        import cv2

        params = [int(cv2.IMWRITE_JPEG_QUALITY), self.jpeg_quality]
        while not (self._stop.is_set() or (self._capture_done.is_set() and self._raw.empty())):
            try:
                t_rx, img = self._raw.get(timeout=0.05)
            except queue.Empty:
                continue
            paired = self._pair(t_rx)
            if paired is None:
                self.unpaired += 1
                continue
            t_ns, kind = paired
            ok, buf = cv2.imencode(".jpg", img, params)
            if not ok:
                self.read_failures += 1
                continue
            self.encoded += 1
            frame = ImageFrame(int(t_ns), kind, buf.tobytes(), "jpeg")
            try:
                self._out.put_nowait(frame)
            except queue.Full:
                self.dropped_out += 1

    def frames(self, stop: threading.Event | None = None) -> Iterator[ImageFrame]:
        self.start()
        while True:
            if stop is not None and stop.is_set():
                return
            try:
                yield self._out.get(timeout=0.05)
            except queue.Empty:
                if self._stop.is_set() or (
                    self._capture_done.is_set()
                    and self._raw.empty()
                    and all(not t.is_alive() for t in self._threads[1:])
                ):
                    while not self._out.empty():
                        yield self._out.get_nowait()
                    return

    def __iter__(self) -> Iterator[ImageFrame]:
        return self.frames()


class TriggeredCapture:
    """A capture whose shutter is the trigger line: ``on_shutter(t_ns, kind, exposure_ns)``
    exposes one frame, rendered by ``render(t_mid_ns, kind) -> BGR``; ``read`` returns it
    once its readout would be done (exposure end + ``readout_s``) on ``clock``. A frame not
    read within ``max_age_s`` of its trigger is overwritten (counted in ``missed``).

    This is how the simulator drives the camera from the trigger-controller model.
    """

    def __init__(
        self, render: Callable[[int, str], np.ndarray], clock, readout_s: float = 0.008, max_age_s: float = 0.1
    ) -> None:
        self.render = render
        self.clock = clock
        self.readout_ns = int(readout_s * 1e9)
        self.max_age_ns = int(max_age_s * 1e9)
        self._pending: queue.Queue = queue.Queue(maxsize=8)
        self._released = threading.Event()
        self.missed = 0  # triggers while the sensor was still busy (camera's own buffer full)
        self._last_readout_ns: int | None = None

    def isOpened(self) -> bool:  # noqa: N802
        return not self._released.is_set()

    def on_shutter(self, t_ns: int, kind: str, exposure_ns: int) -> None:
        try:
            self._pending.put_nowait((t_ns, kind, exposure_ns))
        except queue.Full:
            self.missed += 1

    def read(self) -> tuple[bool, np.ndarray | None]:
        while not self._released.is_set():
            try:
                t_ns, kind, exposure_ns = self._pending.get(timeout=0.05)
            except queue.Empty:
                continue
            if self.clock.now_ns() - t_ns > self.max_age_ns:
                self.missed += 1  # not dequeued in time: the camera overwrote it (as V4L2 does)
                continue
            img = self.render(t_ns + exposure_ns // 2, kind)  # the exposure ...
            t_done = t_ns + exposure_ns + self.readout_ns
            self.clock.sleep_until(t_done, self._released)  # ... and the readout
            self._last_readout_ns = t_done
            return True, img
        return False, None

    def frame_time_ns(self) -> int | None:
        """End of readout of the frame last returned by ``read`` (the driver's buffer stamp)."""
        return self._last_readout_ns

    def release(self) -> None:
        self._released.set()
