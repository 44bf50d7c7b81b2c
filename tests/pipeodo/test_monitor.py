"""The source monitor: each cause on a synthetic stream with a known answer, no false alarm on
clean noisy or quantised data, and the same result whether a stream is fed whole, in blocks or
sample by sample."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeodo.core.config import ImuConfig
from pipeodo.core.health_config import HealthConfig, SourceMonitorConfig
from pipeodo.core.monitor import (
    FLAG_CLOCK_JUMP_BACK,
    FLAG_CLOCK_JUMP_FORWARD,
    FLAG_DUPLICATE,
    FLAG_GAP,
    FLAG_NONFINITE,
    FLAG_REORDERED,
    FLAG_SATURATED,
    FLAG_STUCK,
    FLAG_STUCK_CHANNEL,
    MonitorError,
    SourceMonitor,
    monitor_array,
)

P_NS = 5_000_000  # 200 Hz
CFG = SourceMonitorConfig()
T0 = 1_700_000_000_000_000_000


def imu_stream(n: int = 4000, seed: int = 0, jitter_ns: int = 0):
    rng = np.random.default_rng(seed)
    t = T0 + np.arange(n, dtype=np.int64) * P_NS + rng.integers(-jitter_ns, jitter_ns + 1, n)
    v = np.column_stack([rng.normal(0, 2.4e-3, (n, 3)), rng.normal(0, 1.8e-2, (n, 3)) + [0, 0, 9.81]])
    return t, v


def full_scale(imu: ImuConfig | None = None) -> np.ndarray:
    imu = ImuConfig() if imu is None else imu
    return np.array([imu.gyro_range_rad_s] * 3 + [imu.accel_range_m_s2] * 3)


def causes(ivs) -> list[str]:
    return [iv.cause for iv in ivs]


def test_gap_of_known_length():
    t, v = imu_stream()
    t, v = np.delete(t, np.s_[1000:1020], 0), np.delete(v, np.s_[1000:1020], 0)
    mon, flags = monitor_array("imu", CFG, t, v, P_NS, full_scale())
    ivs = mon.finish()
    assert causes(ivs) == ["gap"]
    (gap,) = ivs
    assert (gap.t0_ns, gap.t1_ns) == (T0 + 999 * P_NS, T0 + 1020 * P_NS)
    assert gap.value == pytest.approx(0.105) and gap.duration_s == pytest.approx(0.105)
    assert np.flatnonzero(flags).tolist() == [1000] and flags[1000] == FLAG_GAP
    assert mon.max_step_ns == 21 * P_NS and mon.counts["gap"] == 1


def test_gap_threshold_is_the_larger_of_periods_and_seconds():
    t = T0 + np.r_[0:10, 14:24] * P_NS  # a 20 ms step: 4 periods
    assert monitor_array("x", SourceMonitorConfig(gap_min_s=0.0), t, period_ns=P_NS)[0].counts["gap"] == 1
    assert monitor_array("x", SourceMonitorConfig(gap_min_s=0.05), t, period_ns=P_NS)[0].counts["gap"] == 0
    assert monitor_array("x", SourceMonitorConfig(gap_min_s=0.0), t)[0].counts["gap"] == 0  # no period: no test


def test_frozen_channel_and_frozen_sample():
    t, v = imu_stream()
    v[1000:1300, 2] = 0.25  # gyro z frozen for 300 samples (299 repeats)
    v[2000:2006] = v[1999]  # every channel repeats six times
    mon, flags = monitor_array("imu", CFG, t, v, P_NS, full_scale())
    ivs = mon.finish()
    assert causes(ivs) == ["stuck_channel", "stuck"]
    ch, allc = ivs
    # unquantised noisy floats never repeat: judged at the 3rd repeat (stuck_channel_repeats),
    # the interval starts at the first repeated sample (1001) and counts all 299 repeats
    assert (ch.channel, ch.t0_ns, ch.t1_ns, ch.n_samples) == (2, t[1001], t[1299], 299)
    assert (flags[1003:1300] & FLAG_STUCK_CHANNEL).all() and not (flags[:1003] & FLAG_STUCK_CHANNEL).any()
    # all channels: samples 2000.. are repeats, judged from the second (stuck_repeats), stuck since 2000
    assert (allc.channel, allc.t0_ns, allc.t1_ns, allc.n_samples) == (-1, t[2000], t[2005], 6)
    assert np.flatnonzero(flags & FLAG_STUCK).tolist() == list(range(2001, 2006))
    assert not (flags[2000:2006] & FLAG_STUCK_CHANNEL).any()  # inside the whole frozen sample


def test_stuck_after_two_repeats_like_the_estimator():
    t, v = imu_stream(20)
    v[5:9] = v[5]  # sample 5 and three repeats: the estimator drops repeats 2 and 3
    _, flags = monitor_array("imu", HealthConfig().estimator, t, v, P_NS)
    assert np.flatnonzero(flags & FLAG_STUCK).tolist() == [7, 8]
    mon = SourceMonitor("imu", HealthConfig().live, P_NS, n_channels=6)  # live: stuck from 50 repeats
    for a, b in zip(t[:9], v[:9]):
        mon.update(int(a), b)
    assert mon.repeats == 3 and mon.channel_repeats == (3,) * 6 and mon.counts["stuck"] == 0


def test_nan_burst_neither_breaks_nor_extends_a_frozen_stretch():
    t, v = imu_stream()
    v[500:510] = np.nan
    v[3000:3010] = v[2999]
    v[3004, 1] = np.inf
    mon, flags = monitor_array("imu", CFG, t, v, P_NS, full_scale())
    ivs = mon.finish()
    assert causes(ivs) == ["nonfinite", "stuck", "nonfinite"]  # sorted by start; inf is not saturation
    assert (ivs[0].t0_ns, ivs[0].t1_ns, ivs[0].n_samples) == (t[500], t[509], 10)
    assert ivs[2].n_samples == 1 and ivs[2].t0_ns == t[3004]
    # 2999, 3000, ... 3009 without 3004: repeats 1.. from 3000, judged at the second one (3001),
    # stuck since the first (3000): 9 repeated samples
    assert ivs[1].n_samples == 9 and (ivs[1].t0_ns, ivs[1].t1_ns) == (t[3000], t[3009])
    assert np.flatnonzero(flags & FLAG_STUCK).tolist() == [3001, 3002, 3003, 3005, 3006, 3007, 3008, 3009]
    assert flags[3004] == FLAG_NONFINITE


def test_clock_step_back_and_forward():
    t, v = imu_stream()
    t[2000:] -= 20_000_000_000  # the clock is set back by 20 s
    t[3000:] += 3600_000_000_000  # and forward by an hour
    mon, flags = monitor_array("imu", CFG, t, v, P_NS, full_scale())
    ivs = mon.finish()
    assert causes(ivs) == ["clock_jump_back", "clock_jump_forward"]
    back, fwd = ivs
    assert back.t0_ns == back.t1_ns == t[2000] and back.value == pytest.approx(-20 + 0.005)
    assert (fwd.t0_ns, fwd.t1_ns) == (t[2999], t[3000]) and fwd.value == pytest.approx(3600.005)
    assert flags[2000] == FLAG_CLOCK_JUMP_BACK and flags[3000] == FLAG_CLOCK_JUMP_FORWARD
    assert np.count_nonzero(flags) == 2  # the new clock is followed: no reordering, no rate alarm
    assert mon.n_steps_back == 1 and mon.max_step_back_ns == 20_000_000_000 - P_NS


def test_late_and_duplicate_stamps():
    t, v = imu_stream(400)
    t[100] = t[97]  # one sample late by three periods
    t[200] = t[199]  # a stamp repeated
    mon, flags = monitor_array("imu", CFG, t, v, P_NS)
    ivs = mon.finish()
    assert causes(ivs) == ["reordered", "duplicate"]
    assert flags[100] == FLAG_REORDERED and flags[200] == FLAG_DUPLICATE
    assert np.count_nonzero(flags) == 2  # the sample after the late one is no gap
    assert mon.n_steps_back == 1 and mon.max_step_back_ns == 2 * P_NS  # t[99] -> t[97]


def test_saturation_against_full_scale():
    t, v = imu_stream()
    fs = full_scale()
    v[100:103, 0] = fs[0]
    v[180, 5] = -fs[5]
    v[181, 5] = -0.998 * fs[5]  # under 0.999 of the range
    mon, flags = monitor_array("imu", CFG, t, v, P_NS, fs)
    ivs = mon.finish()
    assert causes(ivs) == ["saturated"]  # within merge_s = 0.5 s: one interval
    assert (ivs[0].t0_ns, ivs[0].t1_ns, ivs[0].n_samples) == (t[100], t[180], 4)
    assert np.flatnonzero(flags & FLAG_SATURATED).tolist() == [100, 101, 102, 180]
    v[600, 0] = fs[0]  # 2.1 s later: a second interval
    assert len(monitor_array("imu", CFG, t, v, P_NS, fs)[0].finish()) == 2
    assert not (monitor_array("imu", CFG, t, v, P_NS)[1] & FLAG_SATURATED).any()  # no full scale: no test


def test_rate_out_of_band_in_whole_windows():
    t = T0 + np.arange(4000, dtype=np.int64) * P_NS  # 20 s at 200 Hz
    keep = np.ones(t.size, bool)
    keep[800:1600:2] = False  # 100 Hz from 4 s to 8 s: windows 2 and 3
    mon, _ = monitor_array("imu", CFG, t[keep], period_ns=P_NS)
    ivs = mon.finish()
    assert causes(ivs) == ["rate_low"]
    assert (ivs[0].t0_ns, ivs[0].t1_ns) == (T0 + 4_000_000_000, T0 + 8_000_000_000)
    assert ivs[0].value == pytest.approx(100.0) and ivs[0].n_samples == 400
    fast = np.sort(np.concatenate([t, t[1200:1600] + P_NS // 2]))  # 400 Hz for 2 s: window 3
    ivs = monitor_array("imu", CFG, fast, period_ns=P_NS)[0].finish()
    assert causes(ivs) == ["rate_high"] and ivs[0].value == pytest.approx(400.0)


def test_no_false_alarm_on_clean_noisy_data():
    t, v = imu_stream(12_000, seed=3, jitter_ns=500_000)  # 60 s, 0.5 ms stamp jitter
    for c in (CFG, *(getattr(HealthConfig(), k) for k in HealthConfig.model_fields)):
        mon, flags = monitor_array("imu", c, t, v, P_NS, full_scale())
        assert mon.finish() == [] and not flags.any()


def test_no_false_alarm_on_quantised_data():
    imu = ImuConfig()
    t, v = imu_stream(12_000, seed=4)
    lsb = full_scale(imu) / 32768  # 16-bit converter over the range
    q = np.round(v / lsb) * lsb
    frames = (T0 + np.arange(1800) * 33_333_333) // 1_000_000 * 1_000_000  # 30 Hz stamped to the ms
    for name in HealthConfig().model_dump():
        c = getattr(HealthConfig(), name)
        mon, flags = monitor_array("imu", c, t, q, P_NS, full_scale(imu))
        assert mon.finish() == [] and not flags.any(), name
        mon, flags = monitor_array("camera", c, frames, period_ns=1e9 / 30)
        assert mon.finish() == [] and not flags.any(), name


def test_values_must_fit_the_channels():
    mon = SourceMonitor("imu", CFG, P_NS, n_channels=6)
    with pytest.raises(MonitorError, match=r"imu: values of shape \(2, 3\), expected \(2, 6\)"):
        mon.feed(np.array([1, 2]), np.zeros((2, 3)))
    with pytest.raises(MonitorError, match="values missing"):
        mon.feed(np.array([1, 2]))
    assert SourceMonitor("enc", CFG, n_channels=1).feed(np.array([1, 2]), np.array([0.0, 1.0])).tolist() == [0, 0]


# ------------------------------------------------------------------ incremental == batch
@st.composite
def streams(draw):
    n = draw(st.integers(1, 120))
    steps = draw(st.lists(st.sampled_from([P_NS, P_NS, P_NS, P_NS, 0, -P_NS, -3 * P_NS, 3 * P_NS, 40 * P_NS,
                                           2 * P_NS, 11_000_000_000, -12_000_000_000, 900_000_000]),
                          min_size=n, max_size=n))
    t = T0 + np.cumsum(np.array(steps, dtype=np.int64))
    vals = draw(st.lists(st.sampled_from([0.0, 1.0, 2.0, 3.0, np.nan, np.inf, 9.0]), min_size=2 * n, max_size=2 * n))
    v = np.array(vals).reshape(n, 2)
    repeat = draw(st.lists(st.booleans(), min_size=n, max_size=n))
    for i in range(1, n):
        if repeat[i]:
            v[i] = v[i - 1]
    cuts = sorted(set(draw(st.lists(st.integers(0, n), max_size=8))))
    return t, v, cuts


SMALL = SourceMonitorConfig(stuck_repeats=2, stuck_channel_repeats=3, rate_window_s=0.1, merge_s=0.01, gap_min_s=0.0)


@settings(max_examples=100, deadline=None)
@given(streams())
def test_incremental_equals_batch(stream):
    t, v, cuts = stream
    whole, flags = monitor_array("s", SMALL, t, v, P_NS, full_scale=8.0)
    ivs = whole.finish()
    mon = SourceMonitor("s", SMALL, P_NS, 8.0, n_channels=2)
    parts = [mon.feed(t[a:b], v[a:b]) for a, b in zip([0, *cuts], [*cuts, t.size])]
    assert np.concatenate(parts).tolist() == flags.tolist()
    assert mon.finish() == ivs
    for attr in ("count", "min_ns", "max_ns", "max_step_ns", "n_steps_back", "max_step_back_ns", "counts"):
        assert getattr(mon, attr) == getattr(whole, attr), attr
    one = SourceMonitor("s", SMALL, P_NS, 8.0, n_channels=2)
    assert [one.update(int(a), b) for a, b in zip(t, v)] == flags.tolist()
    assert one.finish() == ivs
    mixed = SourceMonitor("s", SMALL, P_NS, 8.0, n_channels=2)  # blocks and single samples in turn
    out = []
    for k, (a, b) in enumerate(zip([0, *cuts], [*cuts, t.size])):
        out += (
            mixed.feed(t[a:b], v[a:b]).tolist() if k % 2 else [mixed.update(int(x), y) for x, y in zip(t[a:b], v[a:b])]
        )
    assert out == flags.tolist() and mixed.finish() == ivs
    assert mixed.counts == whole.counts
