"""``pipeodo live`` memory: the online estimator's bookkeeping stays bounded over a long run.

The growth left after ``Estimator.forget_history`` was the health bookkeeping (one Python float
per NIS value, one dict per interval, for ever). These tests feed the live estimator a long
synthetic stream (IMU + CiA 406 CAN frames through the same decoders as the runner) and
assert the *lengths* of its structures, not the size of the process.
"""

import json
import threading
import time

import numpy as np

from fusion.health import MAX_INTERVALS, NIS_WINDOW, NisStats
from fusion.synthetic import make_run
from pipeodo.app.live import JsonlWriter, LiveEstimator, LiveRunner, SourceSpec
from pipeodo.core import types as pt
from pipeodo.core.config import RobotDescription
from pipeodo.services.sim.encoder_model import EncoderModel


def _stream(robot, duration_s, seed=3, gaps_every_s=None, t0_ns=0):
    """Time-ordered IMU samples and encoder CAN frames of a synthetic crawler run; with
    ``gaps_every_s`` an IMU gap of 0.1 s is cut out every that many seconds."""
    run = make_run(robot, duration_s, seed=seed, t0_ns=t0_ns)
    t_s = (run.t_ns - t0_ns) * 1e-9
    keep = np.ones(t_s.size, bool)
    if gaps_every_s:
        ph = np.mod(t_s, gaps_every_s)
        keep &= ~((ph > 0.5 * gaps_every_s) & (ph < 0.5 * gaps_every_s + 0.1) & (t_s > 5.0))
    imu = [pt.ImuSample(int(t), g, a) for t, g, a, k in zip(run.t_ns, run.gyro_B, run.accel_B, keep) if k]
    enc = EncoderModel(robot.encoders[0], np.random.default_rng(seed), t0_ns=t0_ns, error_frame_probability=0.0)
    frames, _ = enc.frames(t_s, run.s_m)
    return sorted(imu + frames, key=lambda m: m.t_ns)


def _sizes(oe):
    est = oe.estimator
    h, q = est.health, est.queue
    return {
        "nis_structure": sum(len(st.hist) + len(st.last) for st in h.nis.values()),
        "nis_models": len(h.nis),
        "intervals": len(h.intervals),
        "events": len(h.events),
        "queue_history": len(q._history),
        "queue_snapshots": len(q._snaps),
        "queue_keys": len(q._keys),
        "rec_rows": est.n_rec,
        "odo_rows": est.n_odo,
    }


def test_online_estimator_structures_do_not_grow_with_the_run():
    robot = RobotDescription()
    msgs = _stream(robot, 150.0)
    oe = LiveEstimator(robot, keep_history_s=2.0)
    mid = None
    peak = {}
    for i, m in enumerate(msgs):
        oe.feed(m)
        if i > len(msgs) // 3:
            s = _sizes(oe)
            if mid is None:
                mid = s
            peak = {k: max(v, peak.get(k, 0)) for k, v in s.items()}
    h = oe.estimator.health
    assert h.max_intervals == MAX_INTERVALS  # the live estimator is bounded
    nis_values = sum(st.count for st in h.nis.values())
    # thousands of NIS values were recorded (the old lists held one float each) ...
    assert nis_values > 10_000
    # ... in a structure of fixed size: a histogram and a ring of NIS_WINDOW per model
    assert peak["nis_structure"] == mid["nis_structure"] == len(h.nis) * (len(NisStats(1).hist) + NIS_WINDOW)
    assert peak["nis_models"] == mid["nis_models"]
    # the measurement queue keeps only what a rewind within the lag can need
    assert peak["queue_history"] <= 4 * robot.encoders[0].rate_hz * robot.filter.max_lag_s + 8
    assert peak["queue_snapshots"] <= mid["queue_snapshots"] + 2 and peak["queue_keys"] <= peak["queue_history"] + 8
    # trajectory/odometry rows: the kept span + forget_history's amortisation step (4096 rows)
    assert peak["rec_rows"] <= (oe.session.keep_history_s + 1.0) * robot.imu.rate_hz + 4096
    assert oe.estimator.rec_base + oe.estimator.n_rec > 2 * peak["rec_rows"]
    # the summary still reports every value: count, mean and band fraction are exact
    s = oe.estimator.stats()["nis"]["encoder:wheel"]
    assert s["count"] == h.nis["encoder:wheel"].count > 5000
    assert 0.5 < s["band_fraction"] <= 1.0 and s["mean"] > 0 and s["median"] > 0


def test_intervals_beyond_the_bound_go_to_the_jsonl_file(tmp_path):
    """IMU gaps every 2 s make more intervals than the (lowered) bound: memory keeps at most
    the bound, the file plus memory hold every one (the same as an unbounded run), and the
    summary says where they went."""
    robot = RobotDescription()
    msgs = _stream(robot, 80.0, gaps_every_s=2.0)
    oe = LiveEstimator(robot)
    h = oe.estimator.health
    h.max_intervals = 16
    sink = JsonlWriter(tmp_path / "intervals.jsonl")
    h.interval_sink, h.intervals_file = sink, str(sink.path)
    peak = 0
    for m in msgs:
        oe.feed(m)
        peak = max(peak, len(h.intervals))
    oe.finish()
    sink.close()
    s = oe.estimator.stats()
    assert peak <= 16
    on_disk = [json.loads(x) for x in sink.path.read_text().splitlines()]
    gaps = [iv for iv in on_disk + s["intervals"] if iv["cause"] == "gap"]
    assert len(gaps) == s["rejected"]["imu:gap"] >= 30  # one interval per gap, none lost
    assert len(on_disk) == s["intervals_retired"]["count"] > 0
    assert str(sink.path) in s["intervals_retired"]["note"]
    # the same run with everything kept in memory: the file then the list are that, exactly
    ref = LiveEstimator(robot)
    ref.estimator.health.max_intervals = None  # everything in memory (as in a replay of the log)
    for m in msgs:
        ref.feed(m)
    ref.finish()
    assert on_disk + s["intervals"] == ref.estimator.stats()["intervals"]


class _ListSource:
    def __init__(self, msgs):
        self.msgs = msgs
        self._stop = threading.Event()

    def __iter__(self):
        for m in self.msgs:
            if self._stop.is_set():
                return
            yield m

    def close(self):
        self._stop.set()


class _Picky:
    """An estimator that names what it uses; counts what it is given."""

    def __init__(self):
        self.got = []

    @staticmethod
    def accepts(msg):
        return type(msg) is pt.ImuSample

    def feed(self, msg):
        self.got.append(type(msg).__name__)
        return []

    def finish(self):
        return []


def test_runner_sends_the_estimator_only_what_it_accepts():
    now = time.time_ns()
    imu = [pt.ImuSample(now + i * 5_000_000, np.zeros(3), np.array([0, 0, 9.81])) for i in range(40)]
    truth = [pt.Pose(now + i * 5_000_000, np.array([1.0, 0, 0, 0]), np.zeros(3)) for i in range(40)]
    est = _Picky()
    runner = LiveRunner(
        RobotDescription(),
        [SourceSpec("imu", _ListSource(imu)), SourceSpec("truth", _ListSource(truth))],
        estimator=est,
        max_lag_s=0.0,
    )
    summary = runner.run(duration_s=5.0)
    assert summary.received == {"imu": 40, "truth": 40}
    assert est.got == ["ImuSample"] * 40  # ground truth never waited in the estimator's inbox
    st = runner.status()
    assert st["backlog"] == {"estimator": 0, "recorder": 0}


def test_run_session_streams_retired_intervals_and_reports_them(tmp_path, monkeypatch):
    """End to end through ``run_session``: with a bound of 16 (patched), a session with an IMU
    gap every 2 s writes ``intervals.jsonl`` with every interval, and ``summary.json`` says so."""
    import fusion.health
    from drivers.serial.clock_sync import HostClock
    from pipeodo.app.live import run_session

    monkeypatch.setattr(fusion.health, "MAX_INTERVALS", 16)
    robot = RobotDescription()
    clock = HostClock(40.0)
    t0 = clock.now_ns() + 200_000_000
    msgs = _stream(robot, 60.0, gaps_every_s=2.0, t0_ns=t0)
    imu = [m for m in msgs if type(m) is pt.ImuSample]
    can = [m for m in msgs if type(m) is pt.CanFrame]
    sources = [SourceSpec("imu", _ListSource(imu)), SourceSpec("can", _ListSource(can))]
    summary = run_session(robot, sources, tmp_path / "s", clock=clock.now_ns, duration_s=62.0)
    est = summary.drivers["estimator"]
    path = tmp_path / "s" / "intervals.jsonl"
    lines = [json.loads(x) for x in path.read_text().splitlines()]
    assert est["intervals_retired"]["count"] > 0 and len(est["intervals"]) <= 16
    assert len(lines) == est["intervals_retired"]["count"] + len(est["intervals"])
    assert lines[len(lines) - len(est["intervals"]):] == est["intervals"]  # (lines[-0:] would be all)
    assert f"intervals.jsonl lists all {len(lines)} intervals" in est["intervals_retired"]["note"]
    # the IMU's gaps (a loaded machine may also show an encoder gap: host-stamped CAN at 40x)
    assert sum(iv["source"] == "imu" and iv["cause"] == "gap" for iv in lines) == est["rejected"]["imu:gap"] >= 20
    on_disk = json.loads((tmp_path / "s" / "summary.json").read_text())
    assert on_disk["drivers"]["estimator"]["intervals_retired"]["count"] == est["intervals_retired"]["count"]
