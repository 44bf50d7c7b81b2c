"""``pipeodo check`` verdicts from the log pass: IMU saturation, CAN losses, fog (no simulation)."""

from types import SimpleNamespace

import numpy as np

from pipeodo.app.commands.check import _ImuWatch, _pass_health, _runs


def _imu(t_ns, gyro, accel):
    return SimpleNamespace(t_ns=int(t_ns), gyro_B=np.asarray(gyro, float), accel_B=np.asarray(accel, float))


def test_imu_watch_counts_saturated_and_nonfinite_samples_in_blocks():
    cfg = SimpleNamespace(gyro_range_rad_s=np.radians(1000.0), accel_range_m_s2=6 * 9.80665)
    w = _ImuWatch(cfg, start_ns=0, block=7)
    for k in range(50):  # 200 Hz; saturated accel x at samples 10-12, NaN gyro at 30
        a = [6 * 9.80665 if 10 <= k <= 12 else 0.1, 0.0, 9.81]
        g = [np.nan, 0, 0] if k == 30 else [0.01, 0, 0]
        w.feed(_imu(k * 5_000_000, g, a))
    w.flush()
    assert (w.n, w.n_saturated, w.n_nonfinite) == (50, 3, 1)
    assert np.allclose(w.saturated_t, [0.05, 0.055, 0.06])
    (iv,) = _runs(w.saturated_t, gap_s=0.5, min_len=1, source="imu", cause="IMU saturated")
    assert iv["source"] == "imu" and iv["cause"] == "IMU saturated"
    assert iv["start_s"] == 0.05 and abs(iv["end_s"] - 0.06) < 1e-12


def _sensors():
    return {n: {"verdict": "ok", "notes": []} for n in ("imu", "camera", "encoders")}


def test_normal_can_loss_stays_ok_and_heavy_loss_degrades():
    s = _sensors()
    ok = {"decoders": {"wheel": {"decoded": 990, "missing": 10, "garbage": 0}}, "error_frames": 1}
    _pass_health(s, {"can_health": ok})
    assert s["encoders"]["verdict"] == "ok"
    assert s["encoders"]["notes"][0] == "wheel: 10 of 1000 frames lost (1.0 %), 0 garbled"
    s = _sensors()
    bad = {"decoders": {"wheel": {"decoded": 900, "missing": 100, "garbage": 0}}, "error_frames": 0}
    _pass_health(s, {"can_health": bad})
    assert s["encoders"]["verdict"] == "degraded" and "100 of 1000 frames lost (10.0 %)" in s["encoders"]["notes"][0]


def test_saturation_and_fog_degrade_imu_and_camera():
    s = _sensors()
    fog = [{"source": "camera", "start_s": 13.2, "end_s": 64.8, "cause": "fogged (sharpness 5.4 < 6.0)", "start_chainage_m": 60.84, "end_chainage_m": 71.14}]
    ih = {"samples": 100, "saturated": 3, "nonfinite": 0, "saturated_intervals": [{"start_s": 1.0, "end_s": 1.1}]}
    _pass_health(s, {"fogged": fog, "imu_health": ih, "ring_lost_fraction": 0.63})
    assert s["imu"]["verdict"] == "degraded" and s["imu"]["saturated_samples"] == 3
    assert s["imu"]["notes"] == ["3 saturated sample(s) in 1 interval(s)"]
    cam = s["camera"]
    assert cam["verdict"] == "degraded" and cam["fogged_intervals"] == fog
    assert cam["notes"] == ["laser ring lost in 63 % of profiling frames", "fogged 13.2-64.8 s (60.8-71.1 m)"]


def test_many_not_assessed_anomalies_make_one_short_line():
    from mapping.profile_types import Defect
    from pipeodo.app.commands.check import _not_assessed_note

    few = [Defect("dislocation", 61.46, 3.3, 0.6), Defect("bump", 62.0, 5.0, 0.7)]
    line = _not_assessed_note(few, "in fogged stretches")
    assert line.startswith("2 ring anomalies in fogged stretches not assessed: ") and "bump 5.0 mm at 62.00 m" in line
    many = [Defect("dislocation", 61.0 + 0.4 * k, 4.0, 0.6) for k in range(25)] + [Defect("dislocation", 71.4, 137.2, 0.9)]
    line = _not_assessed_note(many, "in fogged stretches")
    assert "26 ring anomalies" in line and "61.00-71.40 m" in line and "largest dislocation 137.2 mm at 71.40 m" in line
    assert len(line) < 200
