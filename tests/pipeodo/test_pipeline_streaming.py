"""run_log streams its outputs as the estimator forgets its history: same files, bounded rows."""

import numpy as np

from pipeodo.app import pipeline, session
from pipeodo.core.trajectory import read_tum
from pipeodo.services.io import open_log
from pipeodo.services.sim.simulate import simulate


def test_streamed_outputs_equal_the_unbounded_run(tmp_path, monkeypatch):
    log = tmp_path / "log"
    simulate("elbows-12in", log, duration_s=130.0, sensors="imu,can", progress=False)
    kept = []
    orig = session.StreamedOutputs.add

    def spy(self, t_ns, p, q, odo):
        kept.append(len(t_ns))
        return orig(self, t_ns, p, q, odo)

    monkeypatch.setattr(session.StreamedOutputs, "add", spy)
    a = pipeline.run_log(log, tmp_path / "streamed", progress=False)
    n_chunks = len(kept)
    monkeypatch.setattr(session, "FORGET_EVERY_S", 1e9)  # never forget: everything at the end
    kept.clear()
    b = pipeline.run_log(log, tmp_path / "whole", progress=False)
    assert n_chunks >= 3 and len(kept) == 1  # the first run handed rows over during the replay
    assert (tmp_path / "streamed" / "trajectory.tum").read_text() == (tmp_path / "whole" / "trajectory.tum").read_text()
    assert a["poses"] == b["poses"] == len(read_tum(tmp_path / "whole" / "trajectory.tum"))
    assert np.isclose(a["path_length_m"], b["path_length_m"], rtol=1e-12)
    odo_a = [m.t_ns for m in open_log(tmp_path / "streamed" / "odometry").messages()]
    odo_b = [m.t_ns for m in open_log(tmp_path / "whole" / "odometry").messages()]
    assert len(odo_a) > 100 and odo_a == odo_b
