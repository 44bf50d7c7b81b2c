"""Camera source: trigger pairing and classification, JPEG off-thread, drop accounting, files."""

import time

import cv2
import numpy as np
import pytest

from drivers.camera.opencv_source import CameraSource, DirectoryCapture, TriggerBuffer, TriggeredCapture, open_capture
from drivers.camera.realsense_source import depth_to_points
from drivers.serial.clock_sync import HostClock
from drivers.serial.trigger_source import TriggerEvent
from pipeodo.core.errors import DeviceError


def _render(t_ns, kind):
    img = np.zeros((48, 64, 3), np.uint8)
    img[:] = 200 if kind == "visual" else 20
    return img


def test_triggered_frames_are_paired_and_classified():
    clock = HostClock(speed=2.0)
    cap = TriggeredCapture(_render, clock, readout_s=0.005)
    buf = TriggerBuffer()
    src = CameraSource(cap, buf, clock=clock.now_ns, window_s=0.004, latency_s=0.007)
    src.start()
    fired = {}
    t0 = clock.now_ns() + 20_000_000
    for i in range(20):
        t = t0 + i * 16_666_667
        kind = "visual" if i % 2 == 0 else "profile"
        clock.sleep_until(t)
        ev = TriggerEvent(t, kind, 2_000_000, i, i)
        buf.add(ev)
        cap.on_shutter(t, kind, 2_000_000)
        fired[ev.mid_exposure_ns] = kind
    frames = []
    t_end = time.monotonic() + 3
    it = src.frames()
    while len(frames) < 20 and time.monotonic() < t_end:
        frames.append(next(it))
    src.close()
    assert len(frames) == 20
    for f in frames:
        assert f.t_ns in fired  # stamp = the trigger's mid-exposure time
        assert f.kind == fired[f.t_ns]
        mean = f.decode().mean()
        assert (mean > 100) == (f.kind == "visual")
    assert src.unpaired == 0


def test_frames_without_trigger_are_unpaired_and_counted(tmp_path):
    for i in range(5):
        cv2.imwrite(str(tmp_path / f"{i:03d}.png"), _render(0, "visual"))
    src = CameraSource(DirectoryCapture(tmp_path), TriggerBuffer(), trigger_wait_s=0.0, raw_queue_size=16)
    assert list(src.frames()) == []
    assert src.unpaired == 5 and src.captured == 5


def test_untriggered_camera_alternates_kinds(tmp_path):
    for i in range(6):
        cv2.imwrite(str(tmp_path / f"{i:03d}.png"), _render(0, "visual"))
    src = CameraSource(DirectoryCapture(tmp_path), None, raw_queue_size=16)
    frames = list(src.frames())
    assert [f.kind for f in frames] == ["visual", "profile"] * 3
    assert all(f.data[:2] == b"\xff\xd8" for f in frames)  # JPEG SOI
    assert all(a.t_ns <= b.t_ns for a, b in zip(frames, frames[1:]))


def test_drops_are_counted_when_consumer_stalls(tmp_path):
    rng = np.random.default_rng(0)
    for i in range(120):
        cv2.imwrite(str(tmp_path / f"{i:03d}.png"), rng.integers(0, 255, (60, 80, 3), dtype=np.uint8))
    src = CameraSource(DirectoryCapture(tmp_path), None, raw_queue_size=2)
    src.start()
    time.sleep(1.0)  # nobody consumes: the output queue (64) fills, then frames are dropped
    got = list(src.frames())
    h = src.health()
    assert h["captured"] == 120
    assert h["dropped"] > 0
    # every captured frame is accounted for
    assert h["captured"] == len(got) + h["dropped_encoder"] + h["dropped_consumer"] + h["unpaired"]


def test_trigger_buffer_nearest_unused():
    buf = TriggerBuffer()
    for i, t in enumerate((1000, 2000, 3000)):
        buf.add(TriggerEvent(t, "visual", 0, i, 0))
    assert buf.match(2100, 500).t_ns == 2000
    assert buf.match(2100, 500) is None  # used once only
    assert buf.match(2600, 500).t_ns == 3000
    assert buf.match(5000, 500) is None


def test_open_capture_errors(tmp_path):
    with pytest.raises(DeviceError, match="no image files"):
        open_capture(str(tmp_path))
    with pytest.raises(DeviceError, match="could not open"):
        open_capture(str(tmp_path / "missing.avi"))


def test_video_file_capture(tmp_path):
    path = str(tmp_path / "v.avi")
    w = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 30, (64, 48))
    for i in range(8):
        w.write(_render(0, "visual" if i % 2 == 0 else "profile"))
    w.release()
    frames = list(CameraSource(open_capture(path), None, raw_queue_size=16).frames())
    assert len(frames) == 8
    means = [f.decode().mean() for f in frames]
    assert all((m > 100) == (f.kind == "visual") for m, f in zip(means, frames))


def test_realsense_missing_extra_is_clear():
    try:
        import pyrealsense2  # noqa: F401

        pytest.skip("pyrealsense2 installed")
    except ImportError:
        pass
    from drivers.camera.realsense_source import RealSenseSource

    with pytest.raises(
        DeviceError, match=r"pyrealsense2 is not installed; install the extra with 'pip install pipeodo\[realsense\]'"
    ):
        RealSenseSource()


def test_depth_to_points_filters_invalid():
    v = np.array([[0, 0, 0], [0.1, 0.2, 1.0], [0, 0, 20.0], [0, 0, 0.1]], np.float32)
    p = depth_to_points(v, 0.25, 9.0)
    np.testing.assert_array_equal(p, v[1:2])
    assert p.dtype == np.float32


def test_directory_capture_paces_without_burst(tmp_path):
    for i in range(6):
        cv2.imwrite(str(tmp_path / f"{i:03d}.png"), _render(0, "visual"))
    cap = DirectoryCapture(tmp_path, rate_hz=50.0)
    time.sleep(0.3)  # a late start must not release a burst of frames
    t = []
    while cap.read()[0]:
        t.append(time.monotonic())
    assert len(t) == 6
    assert min(np.diff(t)) > 0.015  # 20 ms period, never back to back


def test_a_frame_is_never_paired_with_a_later_trigger():
    """A frame exposed after the visual trigger at 0 ms but read out late (10 ms) is nearer the
    profile trigger at 16.7 ms; that trigger fires after the exposure, so it cannot be the
    frame's. (At start-up this paired frames with the next trigger and gave the other kind.)"""
    buf = TriggerBuffer()
    buf.add(TriggerEvent(0, "visual", 2_000_000, 0, 0))
    buf.add(TriggerEvent(16_700_000, "profile", 2_000_000, 1, 16_700))
    ev = buf.match(10_000_000, window_ns=12_000_000)
    assert ev is not None and ev.kind == "visual" and ev.seq == 0
    # the profile trigger is still there for its own frame
    ev2 = buf.match(18_900_000, window_ns=12_000_000)
    assert ev2 is not None and ev2.kind == "profile"
    # a frame whose only candidate trigger lies in its future stays unpaired (counted, not guessed)
    future = TriggerBuffer()
    future.add(TriggerEvent(33_400_000, "visual", 2_000_000, 2, 33_400))
    assert future.match(25_000_000, window_ns=12_000_000) is None
