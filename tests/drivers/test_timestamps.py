"""FIFO timestamp reconstruction against a synthetic sensor clock with drift and read jitter."""

import numpy as np
import pytest

from drivers.i2c.timestamps import FifoTimestamper


def simulate_reads(odr_hz, ppm, duration_s, poll_s, jitter_s, rng, t0_s=100.0, drop=None):
    """Yield (t_read_ns, n_new, n_lost_true, true sample times ns) for a sensor sampling from t0."""
    T = 1.0 / (odr_hz * (1 + ppm * 1e-6))
    t = t0_s
    k_next = 0
    end = t0_s + duration_s
    while t < end:
        t += poll_s + rng.exponential(jitter_s)
        k_latest = int(np.floor((t - t0_s) / T)) - 1  # samples k produced at t0 + (k + 1) T
        n_new = k_latest - k_next + 1
        lost = 0
        if drop is not None and drop[0] <= t < drop[0] + drop[1]:
            continue  # the host stalls: nothing read
        if drop is not None and k_next > 0 and t >= drop[0] + drop[1] and not drop[2]:
            lost = max(0, n_new - drop[3])  # FIFO held only drop[3] samples
            n_new -= lost
            drop[2] = True
        times = t0_s + (np.arange(k_next + lost, k_latest + 1) + 1) * T
        yield int(t * 1e9), n_new, lost, (times * 1e9).astype(np.int64)
        k_next = k_latest + 1


def test_tracks_oscillator_error_and_jitter():
    rng = np.random.default_rng(1)
    ts = FifoTimestamper(200.0)
    errs = []
    for t_read, n, lost, truth in simulate_reads(200.0, 800.0, 30.0, 0.02, 0.001, rng):
        out = ts.update(t_read, n, lost)
        assert len(out) == n and np.all(out <= t_read)
        errs.append((t_read, out - truth))
    late = np.concatenate([e for t, e in errs if t > errs[0][0] + 10e9])
    true_rate = 200.0 * (1 + 800e-6)
    assert ts.rate_hz == pytest.approx(true_rate, rel=30e-6)
    # error is the constant phase/latency bias (below one period) with sub-0.3 ms scatter
    assert np.abs(late).max() < 0.5 / 200 * 1e9
    assert np.std(late) < 0.3e6
    all_out = np.concatenate([e for _, e in errs])
    assert all_out.size == sum(len(e) for _, e in errs)


def test_times_strictly_increasing_and_continuous():
    rng = np.random.default_rng(2)
    ts = FifoTimestamper(400.0)
    out = np.concatenate([ts.update(t, n, l) for t, n, l, _ in simulate_reads(400.0, -500.0, 10.0, 0.013, 0.002, rng)])
    d = np.diff(out)
    assert np.all(d > 0)
    late = d[len(d) // 2 :]
    assert np.median(late) == pytest.approx(1e9 / (400 * (1 - 500e-6)), rel=1e-3)


@pytest.mark.parametrize("hold", [0, 30])
def test_unknown_overflow_gap_estimated_from_host_time(hold):
    """The host stalls 0.5 s; the FIFO kept `hold` samples; the rest was lost (count unknown)."""
    rng = np.random.default_rng(3)
    ts = FifoTimestamper(200.0)
    drop = [10.0 + 100.0, 0.5, False, hold]
    true_lost = None
    after = []
    for t_read, n, lost, truth in simulate_reads(200.0, 300.0, 14.0, 0.02, 0.0005, rng, drop=drop):
        out = ts.update(t_read, n, None if lost else 0)
        if lost:
            true_lost = lost
        if true_lost is not None:
            after.append(out - truth)
    assert true_lost is not None and true_lost > 60
    assert ts.stats.lost_estimated == true_lost
    err = np.concatenate(after[3:])
    assert np.abs(err).max() < 0.5 / 200 * 1e9


def test_known_lost_samples_shift_times():
    ts = FifoTimestamper(100.0)
    t0 = 10**12
    a = ts.update(t0, 5, 0)
    b = ts.update(t0 + 200_000_000, 5, 15)
    assert np.allclose(np.diff(a), 1e7)
    assert (b[0] - a[-1]) == pytest.approx(16 * 1e7, abs=0.25e7)
    assert np.allclose(np.diff(b), 1e7)
    assert ts.stats.lost_reported == 15


def test_gap_estimate_corrected_after_a_latency_spike():
    """The host stamp of the first read after an unknown gap is 3 periods late (preempted between
    the count read and the clock read): the gap estimate overshoots, the following reads fix it."""
    T = 0.005
    ts = FifoTimestamper(1 / T)
    rng = np.random.default_rng(5)
    k_next, t = 0, 50.0
    out_k, out_t = [], []
    for i in range(400):
        t += 0.02 + rng.uniform(0, 0.0005) + (0.3 if i == 200 else 0.0)  # the host stalls before read 200
        k_latest = int(np.floor((t - 50.0) / T)) - 1
        n = k_latest - k_next + 1
        lost = 37 if i == 200 else 0
        t_read = t + (3 * T if i == 200 else 0.0)
        res = ts.update(int(round(t_read * 1e9)), n - lost, None if lost else 0)
        out_k.append(np.arange(k_next + lost, k_latest + 1))
        out_t.append(res)
        k_next = k_latest + 1
    k = np.concatenate(out_k[210:])
    tt = np.concatenate(out_t[210:]) * 1e-9
    err = tt - (50.0 + (k + 1) * T)
    assert np.abs(err).max() < 0.5 * T
    assert ts.stats.gap_corrections >= 1
    assert ts.stats.lost_estimated == 37


@pytest.mark.parametrize("dither", [0.0, 0.25])
def test_phase_bias_needs_phase_diversity(dither):
    """Reads locked to 4 sample periods see one phase (0.7 T after a sample): a constant bias
    the envelope cannot see. Dithered reads (as ImuSource schedules them) see every phase."""
    T = 0.005
    ts = FifoTimestamper(1 / T)
    rng = np.random.default_rng(9)
    t0 = 7.0  # sample k is produced at t0 + (k + 1) T
    t, k_next, errs = t0 + 0.7 * T, 0, []
    for _i in range(600):
        t += 4 * T * (1 + dither * rng.uniform(-1, 1))
        k_latest = int(np.floor((t - t0) / T)) - 1
        out = ts.update(int(round(t * 1e9)), k_latest - k_next + 1)
        errs.append(out * 1e-9 - (t0 + (np.arange(k_next, k_latest + 1) + 1) * T))
        k_next = k_latest + 1
    e = np.concatenate(errs[300:])
    if dither:
        assert np.abs(e).max() < 0.15 * T
    else:
        assert np.abs(e.mean() - 0.7 * T) < 0.05 * T  # locked: late by the unseen phase


def test_tracks_a_drifting_oscillator():
    """The sensor clock wanders by +-800 ppm over a minute (temperature): the window follows it."""
    T0 = 0.005
    n = 60 * 200
    k = np.arange(n)
    ppm = 800e-6 * np.sin(2 * np.pi * k * T0 / 60.0)
    t_samples = 3.0 + np.cumsum(T0 * (1 + ppm))  # true production times
    ts = FifoTimestamper(1 / T0)
    rng = np.random.default_rng(11)
    t, k_next, errs = 3.0, 0, []
    while True:
        t += 0.02 * (1 + 0.25 * rng.uniform(-1, 1)) + rng.exponential(0.0005)
        k_latest = int(np.searchsorted(t_samples, t, side="right")) - 1
        if k_latest >= n - 1:
            break
        out = ts.update(int(round(t * 1e9)), k_latest - k_next + 1)
        errs.append((out - np.round(t_samples[k_next : k_latest + 1] * 1e9)) * 1e-9)
        k_next = k_latest + 1
    e = np.concatenate(errs[200:])
    assert np.abs(e).max() < 0.3 * T0
    assert np.sqrt(np.mean(e**2)) < 0.1 * T0
