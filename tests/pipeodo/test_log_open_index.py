"""open_log takes per-topic first/last stamps from the MCAP indexes, without reading the messages."""

from __future__ import annotations

import numpy as np

from pipeodo.core import types as pt
from pipeodo.core.config import RobotDescription
from pipeodo.services.io import LogWriter, open_log

T0 = 1_700_000_000_000_000_000


def _write(path):
    rng = np.random.default_rng(2)
    with LogWriter(path, RobotDescription(), t0_ns=T0, flush_interval_s=0.05) as w:  # many small chunks
        for k in range(300):
            t = T0 + k * 5_000_000
            w.write(pt.ImuSample(t, rng.standard_normal(3), rng.standard_normal(3)))
            if k % 7 == 3:
                w.write(pt.CanFrame(t + 11, 0x181, b"\x01\x02"))
            if k % 50 == 10:
                w.write(pt.ImageFrame(t + 13, "visual", rng.bytes(64), "jpeg"))
    return path


def _truth(log):
    out = {}
    for topic, _, t, _ in log.raw():
        a, b = out.get(topic, (t, t))
        out[topic] = (min(a, t), max(b, t))
    return out


def test_first_last_from_the_index_equal_the_messages(tmp_path):
    path = _write(tmp_path / "run")
    with open_log(path) as log:
        truth = _truth(log)
        assert {t: (i.first_ns, i.last_ns) for t, i in log.topics.items()} == truth
        assert truth["/can/rx"] == (T0 + 3 * 5_000_000 + 11, T0 + 297 * 5_000_000 + 11)
        assert truth["/camera/visual/compressed"] == (T0 + 10 * 5_000_000 + 13, T0 + 260 * 5_000_000 + 13)
    with open_log(next(path.glob("*.mcap"))) as bare:  # McapFileSource: the same figures
        assert {t: (i.first_ns, i.last_ns) for t, i in bare.topics.items()} == truth


def test_open_does_not_read_the_messages(tmp_path, monkeypatch):
    path = _write(tmp_path / "run")
    from rosbags.highlevel import AnyReader

    def refuse(self, *a, **k):
        raise AssertionError("open_log read the messages")

    with open_log(path) as log:  # reads the robot description (one message) before the patch
        expected = {t: (i.first_ns, i.last_ns, i.count) for t, i in log.topics.items()}
    import pipeodo.services.io.reader as reader

    monkeypatch.setattr(AnyReader, "messages", refuse)
    monkeypatch.setattr(reader.RunLog, "_resolve_robot", lambda self, robot: RobotDescription())
    with open_log(path) as log:
        assert {t: (i.first_ns, i.last_ns, i.count) for t, i in log.topics.items()} == expected
