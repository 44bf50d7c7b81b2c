"""Live runner: time ordering, IMU never dropped while camera frames are (and counted),
UDP/JSON status, chainage from the encoder."""

import json
import math
import socket
import threading
import time

import numpy as np
import pytest

from pipeodo.app.live import LiveRunner, SourceSpec, TimeOrderedQueue, parse_address, quat_wxyz_to_rpy_deg
from pipeodo.core import types as pt
from pipeodo.core.config import RobotDescription
from pipeodo.core.errors import ConfigError


class PacedSource:
    """Messages made by ``make(t_ns)`` at ``rate_hz`` on the host clock."""

    def __init__(self, rate_hz, make, n=None):
        self.rate_hz, self.make, self.n = rate_hz, make, n
        self._stop = threading.Event()
        self.produced = 0

    def __iter__(self):
        period = 1.0 / self.rate_hz
        t_next = time.monotonic()
        while not self._stop.is_set() and (self.n is None or self.produced < self.n):
            t_next += period
            dt = t_next - time.monotonic()
            if dt > 0:
                self._stop.wait(dt)
            self.produced += 1
            yield self.make(time.time_ns())

    def close(self):
        self._stop.set()


def _imu(t):
    # noisy as a MEMS part at rest (the reference IMU's sigmas at 200 Hz): an exactly repeating gyro would be
    # a frozen one (pipeodo.core.freeze)
    return pt.ImuSample(t, np.array([0.0, 0.0, 0.01]) + 3.4e-3 * np.random.randn(3),
                        np.array([0.0, 0.0, 9.81]) + 2.5e-2 * np.random.randn(3))


def _img(t):
    return pt.ImageFrame(t, "visual", b"\xff\xd8" + bytes(1000), "jpeg")


class SlowEstimator:
    """Takes 30 ms per camera frame (a KLT front-end on a slow computer)."""

    def __init__(self):
        self.imu = []
        self.images = 0

    @staticmethod
    def accepts(msg):
        return True

    def finish(self):
        return []

    def feed(self, msg):
        if isinstance(msg, pt.ImuSample):
            self.imu.append(msg.t_ns)
            if len(self.imu) % 20 == 0:
                q = np.array([math.cos(math.radians(15)), 0, 0, math.sin(math.radians(15))])  # yaw 30 deg
                return [
                    pt.Odometry(msg.t_ns, q, np.array([1.0, 2.0, 0.5]), np.eye(6), np.array([0.1, 0, 0]), np.eye(3))
                ]
        elif isinstance(msg, pt.ImageFrame):
            self.images += 1
            time.sleep(0.03)
        return []


class ListRecorder:
    path = None

    def __init__(self):
        self.msgs = []
        self.lock = threading.Lock()

    @property
    def counts(self):
        return {}

    def health(self):
        return {}

    def write(self, msg):
        with self.lock:
            self.msgs.append(msg)
        return True


def test_queue_orders_and_releases_after_lag():
    now = [10_000]
    q = TimeOrderedQueue(1000, lambda: now[0], {"imu": None, "camera": 2})
    for t in (9_500, 8_000, 9_000):
        q.put("imu", pt.ImuSample(t, np.zeros(3), np.zeros(3)))
    assert [m.t_ns for _, m in q.pop_ready(0.0)] == [8_000, 9_000]  # 9_500 is within the lag
    now[0] = 11_000
    assert [m.t_ns for _, m in q.pop_ready(0.0)] == [9_500]
    # a late IMU sample is released anyway (never lost) and counted; a late camera frame is dropped
    assert q.put("imu", pt.ImuSample(9_100, np.zeros(3), np.zeros(3)))
    assert not q.put("camera", _img(9_100))
    assert q.late == {"imu": 1, "camera": 1} and q.dropped["camera"] == 1 and q.dropped["imu"] == 0


def test_queue_caps_camera_never_imu():
    q = TimeOrderedQueue(10**12, time.time_ns, {"imu": None, "camera": 5})
    t0 = time.time_ns()
    for i in range(20_000):
        assert q.put("imu", pt.ImuSample(t0 + i, np.zeros(3), np.zeros(3)))
    kept = sum(q.put("camera", _img(t0 + i)) for i in range(50))
    assert kept == 5 and q.dropped["camera"] == 45 and q.dropped["imu"] == 0
    q.close()
    out = []
    while True:
        b = q.pop_ready(0.0)
        if not b:
            break
        out += b
    assert sum(1 for n, _ in out if n == "imu") == 20_000
    t = [m.t_ns for _, m in out]
    assert t == sorted(t)


def test_under_load_camera_dropped_and_counted_imu_all_kept():
    robot = RobotDescription()
    imu = PacedSource(200.0, _imu)
    cam = PacedSource(60.0, _img)
    est = SlowEstimator()
    rec = ListRecorder()
    runner = LiveRunner(
        robot,
        [SourceSpec("imu", imu, rate_hz=200.0), SourceSpec("camera", cam, droppable=True, cap=4, rate_hz=60.0)],
        recorder=rec,
        estimator=est,
        max_lag_s=0.05,
    )
    summary = runner.run(duration_s=2.5)
    assert imu.produced > 350
    # every IMU sample reached the recorder and the estimator, in order
    rec_imu = [m.t_ns for m in rec.msgs if isinstance(m, pt.ImuSample)]
    assert len(rec_imu) == imu.produced == len(est.imu)
    assert est.imu == sorted(est.imu)
    # the estimator (30 ms per frame) cannot keep up with 60 frames/s: frames were dropped, counted
    assert summary.dropped["camera"] > 0 and summary.dropped["imu"] == 0
    rec_img = sum(isinstance(m, pt.ImageFrame) for m in rec.msgs)
    # every frame is accounted for: recorded unless dropped in the ordered queue, estimated
    # unless dropped again in the estimator's inbox
    assert rec_img == cam.produced - runner.queue.dropped["camera"] - runner.rec_inbox.dropped["camera"]
    assert est.images == rec_img - runner.inbox.dropped["camera"]
    assert runner.inbox.dropped["camera"] > 0
    assert summary.sensors["camera"]["dropped"] == summary.dropped["camera"]
    assert summary.poses == len(est.imu) // 20


def test_udp_status_stream_is_json():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(3.0)
    addr = rx.getsockname()
    robot = RobotDescription()
    runner = LiveRunner(robot, [SourceSpec("imu", PacedSource(200.0, _imu), rate_hz=200.0)],
                        estimator=SlowEstimator(), status_address=addr, max_lag_s=0.02)
    t = threading.Thread(target=runner.run, kwargs={"duration_s": 1.6})
    t.start()
    msgs = []
    try:
        while True:
            try:
                data, _ = rx.recvfrom(65536)
            except TimeoutError:
                break
            msgs.append(json.loads(data.decode()))
            if not t.is_alive() and len(msgs) >= 5:
                break
    finally:
        t.join()
        rx.close()
    assert len(msgs) >= 5  # ~5 Hz for 1.6 s plus the final one
    last = msgs[-1]
    for key in ("t_ns", "position_m", "chainage_m", "attitude_deg", "sensors", "mode"):
        assert key in last
    assert last["position_m"] == [1.0, 2.0, 0.5]
    assert last["attitude_deg"]["yaw"] == pytest.approx(30.0, abs=1e-3)
    assert last["chainage_m"] == 0.0 and last["chainage_source"] == "estimate"
    imu = last["sensors"]["imu"]
    assert imu["count"] > 250 and imu["dropped"] == 0
    healthy = [m["sensors"]["imu"]["healthy"] for m in msgs[2:-1]]
    assert healthy and all(healthy)


def test_chainage_from_encoder_frames():
    from pipeodo.services.sim.encoder_model import encode_cia406

    robot = RobotDescription()
    enc = robot.encoders[0]
    t0 = time.time_ns()
    d_true = np.linspace(0.0, 0.8, 40)
    ticks = enc.sim.initial_ticks + np.round(d_true / enc.metres_per_tick).astype(np.int64)  # wraps past 2**32
    frames = [pt.CanFrame(t0 + i * 10_000_000, enc.cob_id, encode_cia406(int(k), enc)) for i, k in enumerate(ticks)]
    runner = LiveRunner(robot, [SourceSpec("can", frames)], max_lag_s=0.0)
    runner.run(duration_s=2.0)
    assert runner.chainage_m == pytest.approx(0.8, abs=enc.metres_per_tick)
    assert runner.status()["chainage_source"] == "encoder"


def test_rpy_and_address_parsing():
    q = np.array([math.cos(0.25), math.sin(0.25), 0, 0])  # roll 0.5 rad
    r, p, y = quat_wxyz_to_rpy_deg(q)
    assert r == pytest.approx(math.degrees(0.5)) and p == pytest.approx(0) and y == pytest.approx(0)
    assert parse_address("127.0.0.1:9870") == ("127.0.0.1", 9870)
    with pytest.raises(ConfigError, match=r"--udp 'localhost': expected HOST:PORT, e.g. 127.0.0.1:9870"):
        parse_address("localhost")


def test_live_without_devices_names_the_missing_port(tmp_path, capsys):
    from pipeodo.app.cli import main

    rc = main(["live", "-o", str(tmp_path / "o"), "--i2c-bus", "none", "--can", "none", "--camera", "none",
               "--gps-port", str(tmp_path / "ttyGPS"), "--udp", "none"])
    assert rc == 2
    assert f"serial port {tmp_path / 'ttyGPS'}: cannot open" in capsys.readouterr().err


def test_speed_needs_simulate(tmp_path, capsys):
    from pipeodo.app.cli import main

    assert main(["record", "--speed", "3", "-o", str(tmp_path / "o")]) == 2
    assert "--speed applies to --simulate only" in capsys.readouterr().err


def test_inbox_drain_yields_everything_in_order_then_stops_on_close():
    from pipeodo.app.live import Inbox

    box = Inbox({"imu": None, "camera": 2})

    def produce():
        for i in range(500):
            box.put("imu", i)
        box.close()

    th = threading.Thread(target=produce)
    th.start()
    got = list(box.drain(0.01))
    th.join()
    assert got == list(range(500)) and box.pending["imu"] == 0
    # a capped source drops the newest beyond its cap; what is queued at close is still delivered
    box = Inbox({"camera": 2})
    assert [box.put("camera", k) for k in "abc"] == [True, True, False]
    box.close()
    assert list(box.drain(0.01)) == ["a", "b"] and box.dropped == {"camera": 1}


def test_frame_admission_keeps_every_frame_the_frontends_take():
    """Frames admitted ahead (all until the estimator's front-ends start, then by the front-ends'
    own decimators) contain every frame the front-ends' decimation keeps on the whole stream, and
    the decimation picks the same frames from them."""
    from pipeodo.app.frontend_rates import FrontendRates, make_decimators
    from pipeodo.app.live.estimator import FrameAdmission
    from pipeodo.app.session import SessionPlan

    robot = RobotDescription()
    tp = robot.topics
    plan = SessionPlan.for_topics(robot, None, {tp.imu, tp.can, tp.camera_visual, tp.camera_profile, tp.lidar})
    rates = FrontendRates(ring_hz=2.0, visual_hz=3.0, lidar_hz=2.0)
    half_ns = int(1e9 / robot.camera.rate_hz / 2)
    frames = [pt.ImageFrame(i * half_ns, "visual" if i % 2 else "profile", b"", "jpeg") for i in range(1200)]
    frames += [pt.PointCloud(j * int(1e9 / robot.lidar.rate_hz) + 7, np.zeros((1, 3), np.float32)) for j in range(200)]
    frames.sort(key=lambda m: m.t_ns)
    start_ns = frames[300].t_ns  # the estimator initialised here

    def taken(stream):
        """The front-ends' decimation (FrontEnds.process): ring, visual pairs, LiDAR."""
        ring, vis, lidar = make_decimators(robot, rates, plan.frontends)
        out, pair = [], False
        for m in stream:
            if m.t_ns < start_ns:
                continue
            if isinstance(m, pt.PointCloud):
                ok = lidar.keep(m.t_ns)
            elif m.kind == "profile":
                ok = ring.keep(m.t_ns)
            elif pair:
                ok, pair = True, False
            else:
                ok = pair = vis.keep(m.t_ns)
            if ok:
                out.append(m.t_ns)
        return out

    adm = FrameAdmission(robot, plan, rates)
    admitted = []
    for k, m in enumerate(frames):
        if k == 340:  # the estimator thread reports its start a little later
            adm.start(start_ns)
        if adm.admit(m):
            admitted.append(m)
    late = [m for m in admitted if m.t_ns > frames[340].t_ns]
    assert len(late) < (len(frames) - 340) / 4  # once started, a few frames per second pass on
    assert taken(admitted) == taken(frames) and len(taken(frames)) > 50
