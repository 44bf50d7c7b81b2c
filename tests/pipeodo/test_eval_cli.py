"""`pipeodo eval`: JSON output equals evaluate(), table output, errors with exit status 2, light imports."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from pipeodo.core import lie
from pipeodo.app.cli import main
from pipeodo.services.eval import evaluate
from pipeodo.core.trajectory import Trajectory, read_tum, write_tum


def _pair(tmp_path, lag=0.0):
    t = 50.0 + np.arange(0.0, 40.0, 0.01)
    u = t - t[0]
    p = np.column_stack([0.5 * u, np.sin(0.3 * u), 0.05 * u])
    q = lie.R_to_quat_wxyz(lie.so3_exp(np.column_stack([0.1 * np.sin(u), 0 * u, 0.3 * u / 40])))
    gt = Trajectory(t, p, q, name="gt")
    rng = np.random.default_rng(2)
    te = t[::4]
    pe = p[::4] + rng.normal(0, 0.02, (te.size, 3)) + 0.003 * u[::4, None]
    est = Trajectory(te + lag, pe, q[::4], name="est")
    fe, fg = tmp_path / "est.tum", tmp_path / "gt.tum"
    write_tum(fe, est)
    write_tum(fg, gt)
    return fe, fg


def test_json_is_one_object_equal_to_evaluate(tmp_path, capsys):
    fe, fg = _pair(tmp_path, lag=0.5)
    code = main(["eval", str(fe), str(fg), "--offset", "-0.5", "--align-first-m", "5", "--json"])
    out, err = capsys.readouterr()
    assert code == 0
    result = json.loads(out)  # the whole of stdout is one JSON object
    expected = evaluate(read_tum(fe), read_tum(fg), align_first_m=5.0, offset_s=-0.5)
    assert result.keys() == expected.keys()
    for key, value in expected.items():
        if isinstance(value, float):
            assert result[key] == pytest.approx(value, rel=1e-12), key
        else:
            assert result[key] == value, key
    for key in ("ate_rmse_m", "ate_max_m", "drift_pct", "path_length_m"):
        assert isinstance(result[key], float)
    assert result["matched_poses"] == 1000 and result["align_first_m"] == 5.0


def test_table_output(tmp_path, capsys):
    fe, fg = _pair(tmp_path)
    assert main(["eval", str(fe), str(fg)]) == 0
    out = capsys.readouterr().out
    assert "ATE RMSE" in out and "drift (yaw+t on first 10 m)" in out and "matched poses" in out
    assert "1000" in out


def test_missing_file_and_malformed_line_exit_2(tmp_path, capsys):
    fe, fg = _pair(tmp_path)
    assert main(["eval", str(tmp_path / "none.tum"), str(fg)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "none.tum: no such file" in err
    assert main(["eval", str(fe), str(tmp_path / "nogt")]) == 2
    assert "nogt: no such file or directory (expected a TUM file or a run log)" in capsys.readouterr().err
    lines = fe.read_text().splitlines()
    lines[5] = lines[5].rsplit(" ", 1)[0]  # drop qw on the 6th line
    fe.write_text("\n".join(lines) + "\n")
    assert main(["eval", str(fe), str(fg), "--json"]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert f"error: {fe}: line 6: 7 fields, expected 8" in err


def test_no_overlap_exit_2(tmp_path, capsys):
    fe, fg = _pair(tmp_path, lag=1000.0)
    assert main(["eval", str(fe), str(fg)]) == 2
    assert "do not overlap in time" in capsys.readouterr().err


def test_ground_truth_from_a_log(tmp_path, capsys):
    try:
        from pipeodo.services import io

        io.open_log, io.LogWriter  # noqa: B018 - lazy attributes of pipeodo.services.io
    except ImportError:
        pytest.skip("pipeodo.services.io has no log reader yet")
    from pipeodo.core.config import load_robot
    from pipeodo.core.types import Pose

    fe, fg = _pair(tmp_path)
    gt = read_tum(fg)
    log = tmp_path / "run"
    with io.LogWriter(log, load_robot(None)) as w:
        for k in range(len(gt)):
            w.write(Pose(t_ns=int(round(gt.t_s[k] * 1e9)), quat_wxyz=gt.quat_wxyz[k], p_WB=gt.p_WB[k]))
    assert main(["eval", str(fe), str(log), "--json"]) == 0
    from_log = json.loads(capsys.readouterr().out)
    assert main(["eval", str(fe), str(fg), "--json"]) == 0
    from_tum = json.loads(capsys.readouterr().out)
    assert from_log["matched_poses"] == from_tum["matched_poses"]
    assert from_log["ate_rmse_m"] == pytest.approx(from_tum["ate_rmse_m"], rel=1e-6)


def test_log_detection(tmp_path):
    from pipeodo.app.commands.eval_cmd import _is_log

    mcap = tmp_path / "x.dat"
    mcap.write_bytes(b"\x89MCAP0\r\n" + b"\0" * 8)
    tum = tmp_path / "x.txt"
    tum.write_text("0 0 0 0 0 0 0 1\n")
    assert _is_log(tmp_path) and _is_log(mcap) and not _is_log(tum)


def test_cli_import_does_not_import_numpy():
    code = (
        "import sys, pipeodo.app.cli, pipeodo.app.commands.eval_cmd\n"
        "heavy = sorted(m for m in ('numpy', 'scipy', 'rosbags', "
        "'pipeodo.services.eval', 'rich.table') if m in sys.modules)\n"
        "print(','.join(heavy))\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert res.stdout.strip() == ""
    commands = subprocess.run(
        [sys.executable, "-c", "from pipeodo.app.commands import COMMANDS; print([n for n, _ in COMMANDS])"],
        capture_output=True, text=True, timeout=60, check=True,
    )
    assert "'eval'" in commands.stdout
