"""Replay wiring: a short simulated log through `pipeodo run` gives the documented outputs."""

import json

import numpy as np
import pytest

from pipeodo.app.cli import main
from pipeodo.core.errors import ConfigError
from pipeodo.app.session import parse_sensors


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory):
    from pipeodo.services.sim.simulate import simulate

    d = tmp_path_factory.mktemp("sim")
    simulate("straight-12in", d / "log", duration_s=25.0, sensors="imu,can", progress=False)
    return d / "log"


def test_parse_sensors():
    assert parse_sensors("imu,can") == {"imu", "encoder", "zupt", "nonholonomic", "straight_pipe"}
    assert parse_sensors("imu,can,-straight_pipe") == {"imu", "encoder", "zupt", "nonholonomic"}
    with pytest.raises(ConfigError, match="unknown sensor"):
        parse_sensors("imu,lidarr")
    with pytest.raises(ConfigError, match="'imu' must be in the list"):
        parse_sensors("can")


def test_run_writes_outputs(sim_log, tmp_path):
    out = tmp_path / "out"
    assert main(["run", str(sim_log), "-o", str(out), "-q", "--set", "filter.max_lag_s=0.3"]) == 0
    s = json.loads((out / "summary.json").read_text())
    for key in ("path_length_m", "duration_s", "realtime_factor", "counts", "rejected", "nis"):
        assert key in s
    assert s["counts"]["imu"] > 4000 and s["counts"]["encoder:wheel"] > 1000
    assert s["nis"]["encoder:wheel"]["count"] > 1000
    assert 0.0 <= s["nis"]["encoder:wheel"]["band_fraction"] <= 1.0
    rows = np.loadtxt(out / "trajectory.tum")
    assert rows.shape[1] == 8 and np.all(np.isfinite(rows))
    assert s["path_length_m"] > 1.0
    from pipeodo.services.io import open_log
    from pipeodo.core.types import Odometry

    with open_log(out / "odometry") as lg:
        odo = list(lg.messages(types=[Odometry]))
    assert len(odo) > 100 and np.all(np.linalg.eigvalsh(odo[-1].covariance) > 0)


def test_run_with_bad_override_is_a_user_error(sim_log, tmp_path, capsys):
    assert main(["run", str(sim_log), "-o", str(tmp_path / "o"), "-q", "--set", "filter.nope=1"]) == 2
    assert "unknown key 'nope'" in capsys.readouterr().err
