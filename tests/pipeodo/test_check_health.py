"""``pipeodo check`` verdicts from the log pass: IMU saturation, CAN losses, fog (no simulation)."""

from types import SimpleNamespace

import numpy as np

from pipeodo.core.config import ImuConfig
from pipeodo.core.health_config import HealthConfig

from pipeodo.app.check.health import apply_pass_health
from pipeodo.app.check.result import HealthInterval, SensorVerdict
from pipeodo.app.check.watch import CanHealth, ImuHealth, ImuWatch, runs


def _imu(t_ns, gyro, accel):
    return SimpleNamespace(t_ns=int(t_ns), gyro_B=np.asarray(gyro, float), accel_B=np.asarray(accel, float))


def test_imu_watch_counts_saturated_and_nonfinite_samples_in_blocks():
    cfg = ImuConfig()  # 200 Hz, +-1000 deg/s, +-6 g
    w = ImuWatch(cfg, start_ns=0, monitor=HealthConfig().check, block=7)
    rng = np.random.default_rng(3)
    for k in range(50):  # 200 Hz; saturated accel x at samples 10-12, NaN gyro at 30; noisy as a MEMS part
        a = [6 * 9.80665 if 10 <= k <= 12 else 0.1, 0.0, 9.81] + rng.normal(0, 0.025, 3) * (not 10 <= k <= 12)
        g = [np.nan, 0, 0] if k == 30 else [0.01, 0, 0] + rng.normal(0, 3.4e-3, 3)
        w.feed(_imu(k * 5_000_000, g, a))
    w.flush()
    assert (w.n, w.n_saturated, w.n_nonfinite) == (50, 3, 1)
    assert np.allclose(w.saturated_t, [0.05, 0.055, 0.06])
    (iv,) = runs(w.saturated_t, gap_s=0.5, min_len=1, source="imu", cause="IMU saturated")
    assert iv.source == "imu" and iv.cause == "IMU saturated"
    assert iv.start_s == 0.05 and abs(iv.end_s - 0.06) < 1e-12
    h = w.health(gap_s=0.5)
    assert (h.samples, h.saturated, h.nonfinite) == (50, 3, 1) and h.saturated_intervals == [iv]
    assert h.stuck_intervals == []  # noisy channels never repeat


def test_imu_watch_flags_frozen_gyros_while_the_accelerometer_moves():
    """Gyros alone frozen for 1 s while the rig moves (the accelerometer sees it): one 'imu gyro' interval
    over the freeze; the IMU verdict is degraded by it."""
    w = ImuWatch(ImuConfig(), start_ns=0, monitor=HealthConfig().check)
    rng = np.random.default_rng(4)
    g_frozen = None
    for k in range(800):  # 4 s at 200 Hz, frozen 1.0-2.0 s
        t = k / 200.0
        g = np.array([0.5 * np.sin(2 * t), 0.3 * np.cos(3 * t), 0.2]) + rng.normal(0, 3.4e-3, 3)
        if 200 <= k < 400:
            g_frozen = g if g_frozen is None else g_frozen
            g = g_frozen
        a = np.array([0.8 * np.sin(2 * t), 0.5 * np.cos(3 * t), 9.81]) + rng.normal(0, 0.025, 3)
        w.feed(_imu(k * 5_000_000, g, a))
    h = w.health(gap_s=0.5)
    (iv,) = h.stuck_intervals
    assert iv.source == "imu gyro" and iv.cause == "IMU stuck"
    assert abs(iv.start_s - 1.0) < 0.01 and abs(iv.end_s - 2.0) < 0.05
    s = _sensors()
    _pass(s, imu=h)
    assert s["imu"].verdict == "degraded" and "imu gyro" in " ".join(s["imu"].notes)


def _sensors():
    return {n: SensorVerdict("ok", []) for n in ("imu", "camera", "encoders")}


def _pass(s, fogged=(), ring_lost_fraction=0.0, can=None, imu=None):
    apply_pass_health(s, list(fogged), ring_lost_fraction, can, imu)


def test_normal_can_loss_stays_ok_and_heavy_loss_degrades():
    s = _sensors()
    ok = CanHealth({"wheel": {"decoded": 990, "missing": 10, "garbage": 0}}, error_frames=1)
    _pass(s, can=ok)
    assert s["encoders"].verdict == "ok"
    assert s["encoders"].notes[0] == "wheel: 10 of 1000 frames lost (1.0 %), 0 garbled"
    s = _sensors()
    bad = CanHealth({"wheel": {"decoded": 900, "missing": 100, "garbage": 0}}, error_frames=0)
    _pass(s, can=bad)
    assert s["encoders"].verdict == "degraded" and "100 of 1000 frames lost (10.0 %)" in s["encoders"].notes[0]
    assert s["encoders"].to_dict()["decoders"] == bad.decoders and s["encoders"].to_dict()["error_frames"] == 0


def test_saturation_and_fog_degrade_imu_and_camera():
    s = _sensors()
    fog = [HealthInterval("camera", 13.2, 64.8, "fogged (sharpness 5.4 < 6.0)", 60.84, 71.14)]
    ih = ImuHealth(
        samples=100, saturated=3, nonfinite=0, saturated_intervals=[HealthInterval("imu", 1.0, 1.1, "IMU saturated")]
    )
    _pass(s, fogged=fog, ring_lost_fraction=0.63, imu=ih)
    assert s["imu"].verdict == "degraded" and s["imu"].saturated_samples == 3
    assert s["imu"].notes == ["3 saturated sample(s) in 1 interval(s)"]
    cam = s["camera"]
    assert cam.verdict == "degraded" and cam.fogged_intervals == fog
    assert cam.notes == ["laser ring lost in 63 % of profiling frames", "fogged 13.2-64.8 s (60.8-71.1 m)"]
    assert cam.to_dict()["fogged_intervals"] == [
        {"source": "camera", "start_s": 13.2, "end_s": 64.8, "cause": "fogged (sharpness 5.4 < 6.0)",
         "start_chainage_m": 60.84, "end_chainage_m": 71.14}
    ]


def test_a_missing_sensor_keeps_its_verdict_and_its_summary_keys():
    s = {"camera": SensorVerdict("missing", ["no /camera/visual/compressed in the log"])}
    _pass(s, ring_lost_fraction=0.9)
    assert s["camera"].to_dict() == {"verdict": "missing", "notes": ["no /camera/visual/compressed in the log"]}
    timed = SensorVerdict("ok", [], count=10, timed=True, rate_hz=None, expected_hz=200.0)
    assert list(timed.to_dict()) == ["verdict", "rate_hz", "expected_hz", "count", "notes"]
    assert HealthInterval("imu", 1.0, 2.0, "x").to_dict() == {
        "source": "imu",
        "start_s": 1.0,
        "end_s": 2.0,
        "cause": "x",
    }


def test_many_not_assessed_anomalies_make_one_short_line():
    from mapping.profile_types import Defect
    from pipeodo.app.check.analysis import not_assessed_note

    few = [Defect("dislocation", 61.46, 3.3, 0.6), Defect("bump", 62.0, 5.0, 0.7)]
    line = not_assessed_note(few, "in fogged stretches")
    assert line.startswith("2 ring anomalies in fogged stretches not assessed: ") and "bump 5.0 mm at 62.00 m" in line
    many = [Defect("dislocation", 61.0 + 0.4 * k, 4.0, 0.6) for k in range(25)] + [
        Defect("dislocation", 71.4, 137.2, 0.9)
    ]
    line = not_assessed_note(many, "in fogged stretches")
    assert "26 ring anomalies" in line and "61.00-71.40 m" in line and "largest dislocation 137.2 mm at 71.40 m" in line
    assert len(line) < 200
