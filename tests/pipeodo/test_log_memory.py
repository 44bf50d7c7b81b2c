"""Reading streams: peak memory stays far below the log size (indexed and recovered paths)."""

from __future__ import annotations

import shutil
import tracemalloc

import numpy as np

from pipeodo.core import types as pt
from pipeodo.services.io import LogWriter, open_log


def _peak_while_reading(path) -> tuple[int, int]:
    tracemalloc.start()
    try:
        n = 0
        with open_log(path) as log:
            for m in log.messages(types=[pt.ImageFrame]):
                n += len(m.data) > 0
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return n, peak


def test_reading_a_large_log_streams(tmp_path, robot):
    blob = np.random.default_rng(0).integers(0, 256, 80_000, dtype=np.uint8).tobytes()
    path = tmp_path / "run"
    n_img = 400  # 32 MB of images
    with LogWriter(path, robot) as w:
        for i in range(n_img):
            w.write(pt.ImageFrame(10**9 + i * 16_666_667, "visual", blob))
    size = (path / "run.mcap").stat().st_size
    assert size > 30e6
    n, peak = _peak_while_reading(path)
    assert n == n_img and peak < size / 4, (peak, size)
    # the recovery path (footer cut off) streams too
    shutil.copyfile(path / "run.mcap", tmp_path / "cut.mcap")
    with open(tmp_path / "cut.mcap", "r+b") as f:
        f.truncate(size - 100)
    n, peak = _peak_while_reading(tmp_path / "cut.mcap")
    assert n == n_img and peak < size / 4, (peak, size)
