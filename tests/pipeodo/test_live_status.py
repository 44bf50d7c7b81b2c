"""The status thread reads the sensors' health while the dispatcher writes it: it must never
fail (it once died with "deque mutated during iteration" 30 simulated minutes into a soak,
and the operator display went silent), and a failure of one reading must not end the stream."""

import sys
import threading

from pipeodo.app.live import LiveRunner, SensorHealth
from pipeodo.core import types as pt
from pipeodo.core.config import RobotDescription


def test_rate_read_while_observed_from_another_thread():
    h = SensorHealth(rate_hz_expected=100.0)
    frame = pt.CanFrame(t_ns=0, arbitration_id=0x185, data=b"\0\0\0\0")
    for i in range(256):
        h.observe(frame, i)
    stop = threading.Event()
    t_host = [256]

    def writer():
        while not stop.is_set():
            t_host[0] += 1
            h.observe(frame, t_host[0])

    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # switch threads as often as possible: the race shows at once
    th = threading.Thread(target=writer, daemon=True)
    th.start()
    errors = []
    try:
        for _ in range(3000):
            try:
                h.as_dict(t_host[0])
            except RuntimeError as exc:
                errors.append(str(exc))
    finally:
        stop.set()
        th.join()
        sys.setswitchinterval(old)
    assert errors == []
    assert h.count > 256


def test_status_loop_survives_a_failing_reading(monkeypatch):
    runner = LiveRunner(RobotDescription(), [], status_rate_hz=200.0)
    calls = {"n": 0}
    real = runner.status

    def flaky():
        calls["n"] += 1
        if calls["n"] % 2:
            raise RuntimeError("deque mutated during iteration")
        return real()

    monkeypatch.setattr(runner, "status", flaky)
    th = threading.Thread(target=runner._status_loop, daemon=True)
    th.start()
    while calls["n"] < 20:
        th.join(0.01)
    runner.stop()
    th.join(2.0)
    assert not th.is_alive()
    assert runner.status_errors >= 9 and len(runner.status_history) >= 9


def test_sensor_health_is_the_source_monitor_with_the_live_thresholds():
    import numpy as np

    h = SensorHealth(rate_hz_expected=100.0, monitor=RobotDescription().health.live)
    t = 0
    g, a = np.zeros(3), np.array([0.0, 0.0, 9.81])
    for _ in range(60):  # one frozen reading: stuck after 50 repeats (health.live.stuck_repeats)
        t += 10_000_000
        h.observe(pt.ImuSample(t, g, a), t)
    assert h.stuck and h.stuck_events == 1 and not h.as_dict(t)["healthy"]
    rng = np.random.default_rng(1)
    t += 50_000_000  # 5 periods: one gap (3 periods is the live threshold)
    # the freeze ends on all six channels (an accelerometer still repeating while the gyro moves would be a
    # frozen accelerometer triad, pipeodo.core.freeze)
    h.observe(pt.ImuSample(t, rng.normal(size=3), a + rng.normal(scale=0.01, size=3)), t)
    t += 10_000_000
    h.observe(pt.ImuSample(t, np.array([np.nan, 0.0, 0.0]), a), t)
    h.observe(pt.ImuSample(t - 5_000_000, rng.normal(size=3), a), t)  # older than the newest
    assert (h.gaps, h.non_finite, h.reordered) == (1, 1, 1)
    assert not h.stuck and h.as_dict(t)["gaps"] == 1
