"""fusion.health stays bounded over long runs and reports what it no longer keeps.

NIS is summarised by running statistics (exact count, mean, band fraction; median from a
histogram), intervals beyond the bound are retired to a sink and to per-cause totals, and
snapshots/restores (the queue's rewind) still roll everything back exactly.
"""

import json

import numpy as np
import pytest
from scipy.stats import chi2

from fusion.health import MAX_INTERVALS, NIS_BINS_PER_DECADE, NIS_WINDOW, Health, NisStats


def test_nis_statistics_bounded_and_exact():
    rng = np.random.default_rng(1)
    v = rng.chisquare(2, 200_000)
    v[::1000] = np.inf  # a diverged update now and then
    h = Health()
    for x in v:
        h.nis_record("nonholonomic", 2, float(x), True)
    st = h.nis["nonholonomic"]
    # the structure does not grow with the number of updates
    assert len(st.last) == NIS_WINDOW and len(st.hist) == len(NisStats(2).hist)
    assert not hasattr(st, "__dict__")  # slots only: nothing else can accumulate
    s = h.nis_summary()["nonholonomic"]
    fin = v[np.isfinite(v)]
    lo, hi = chi2.ppf(0.025, 2), chi2.ppf(0.975, 2)
    assert s["count"] == v.size
    assert s["mean"] == pytest.approx(fin.mean(), rel=1e-12)
    assert s["band_fraction"] == pytest.approx(np.mean((fin >= lo) & (fin <= hi)), rel=1e-12)
    # median from the histogram: within one bin of the exact value
    assert s["median"] == pytest.approx(np.median(fin), rel=10 ** (1 / NIS_BINS_PER_DECADE) - 1)
    assert s["band"] == pytest.approx([lo, hi])


def test_median_edge_cases():
    st = NisStats(1)
    assert st.as_dict()["median"] is None and st.as_dict()["mean"] is None
    for x in (0.0, 0.0, 0.0, 5.0):
        st.add(x)
    assert st.median() == 0.0
    st = NisStats(1)
    for x in (1e9, 2e9, 3e9):
        st.add(x)
    assert st.median() == float("inf")  # beyond the histogram: reported as such, not clipped
    st = NisStats(3)
    st.add(float("nan"))
    assert st.count == 1 and st.n_finite == 0 and st.median() is None


def test_window_is_the_last_values_oldest_first():
    st = NisStats(1)
    for i in range(NIS_WINDOW + 17):
        st.add(float(i))
    assert st.window() == [float(i) for i in range(17, NIS_WINDOW + 17)]
    st2 = NisStats(1)
    for i in range(5):
        st2.add(float(i))
    assert st2.window() == [0.0, 1.0, 2.0, 3.0, 4.0]


def test_self_switching_unchanged_by_running_statistics():
    """The window test reads the ring: a model whose NIS jumps is switched off after the
    same number of values as when the whole list was kept."""
    h = Health()
    for i in range(200):
        h.nis_record("zupt", 3, 3.0, True, t_s=0.01 * i)
    assert h.enabled("zupt", 2.0)
    n_off = None
    for i in range(200, 400):
        h.nis_record("zupt", 3, 30.0, True, t_s=0.01 * i)
        if n_off is None and not h.enabled("zupt", 0.01 * i):
            n_off = i + 1
    # mean of the last 50 exceeds chi2_0.999(150)/50 = 3.9 once 50 * 3.9 < 27 k + 3 (50 - k)
    lim = chi2.ppf(0.999, NIS_WINDOW * 3) / NIS_WINDOW
    k = next(k for k in range(1, NIS_WINDOW + 1) if (30.0 * k + 3.0 * (NIS_WINDOW - k)) / NIS_WINDOW > lim)
    expected = 200 + k
    expected += (-expected) % 10  # the test runs every 10 values
    assert n_off == expected
    assert [iv["cause"] for iv in h.intervals] == ["nis_out_of_band"]


def test_intervals_bounded_retired_to_sink_and_totals(tmp_path):
    path = tmp_path / "intervals.jsonl"
    f = open(path, "w")
    h = Health(interval_sink=lambda iv: f.write(json.dumps(iv) + "\n"), max_intervals=MAX_INTERVALS)
    h.intervals_file = str(path)
    n = 5 * MAX_INTERVALS + 123
    for i in range(n):
        h.interval("imu", "gap" if i % 3 else "stuck", 2.0 * i, 2.0 * i + 0.5)
        assert len(h.intervals) <= MAX_INTERVALS
    f.close()
    s = h.summary()
    kept, retired = s["intervals"], s["intervals_retired"]
    assert retired["count"] == h.n_intervals_retired == n - len(kept)
    on_disk = [json.loads(line) for line in path.read_text().splitlines()]
    assert len(on_disk) == retired["count"]
    # nothing lost: the file then the list are every interval, in order
    allv = on_disk + kept
    assert [iv["t0_s"] for iv in allv] == [2.0 * i for i in range(n)]
    by = retired["by_cause"]
    assert by["imu:gap"]["count"] + by["imu:stuck"]["count"] == retired["count"]
    assert by["imu:gap"]["total_s"] == pytest.approx(0.5 * by["imu:gap"]["count"])
    assert by["imu:stuck"]["first_t0_s"] == 0.0
    assert str(path) in retired["note"] and retired["file"] == str(path)


def test_interval_retirement_without_sink_still_counts():
    h = Health(max_intervals=16)
    for i in range(100):
        h.interval("encoder:wheel", "slip", float(i), i + 0.5)
    s = h.summary()
    assert len(s["intervals"]) <= 16
    assert s["intervals_retired"]["count"] + len(s["intervals"]) == 100
    assert s["intervals_retired"]["file"] is None
    with pytest.raises(ValueError, match="max_intervals=4: expected at least 16"):
        Health(max_intervals=4)


def test_unbounded_by_default_for_a_replay():
    h = Health()
    for i in range(3 * MAX_INTERVALS):
        h.interval("imu", "gap", float(i), i + 0.5)
    assert len(h.intervals) == 3 * MAX_INTERVALS and "intervals_retired" not in h.summary()


def test_snapshot_restore_rolls_back_nis_and_intervals_across_retirement():
    h = Health(max_intervals=16)
    for i in range(40):
        h.interval("imu", "gap", float(i), i + 0.5)
        h.nis_record("encoder:wheel", 1, 1.0 + 0.01 * i, True)
    snap = h.snapshot()
    ref = (h.summary(), h.nis["encoder:wheel"].window())
    # what a replay would undo: more NIS, an extension of the last interval, new intervals that
    # push older ones out of memory
    for _ in range(40, 60):
        h.nis_record("encoder:wheel", 1, 50.0, False)
        h.nis_record("zaru", 3, 2.0, True)
    h.interval("imu", "gap", 39.2, 39.9)  # extends the last one in place
    for i in range(60, 64):
        h.interval("imu", "gap", float(i), i + 0.5)
    h.restore(snap)
    got = h.summary()
    assert got["nis"] == ref[0]["nis"] and "zaru" not in got["nis"]
    assert h.nis["encoder:wheel"].window() == ref[1]
    assert got["fused"] == ref[0]["fused"] and got["rejected"] == ref[0]["rejected"]
    assert got["intervals"][-1] == {"source": "imu", "cause": "gap", "t0_s": 39.0, "t1_s": 39.5}
    # the restore does not alias the snapshot: a second replay from it gives the same again
    h.interval("imu", "gap", 39.2, 39.9)
    h.restore(snap)
    assert h.summary()["intervals"][-1]["t1_s"] == 39.5
    # retired + kept is the absolute count the snapshot was taken at
    assert h.n_intervals_retired + len(h.intervals) == 40


def test_a_rewind_keeps_input_intervals_and_drops_replayed_ones():
    """IMU gaps are recorded as the samples arrive and are not replayed by a rewind of the
    filter; measurement intervals are (the queue applies the measurements again)."""
    from fusion.health import Health

    h = Health()
    h.interval("zupt", "still", 0.0, 1.0)
    snap = h.snapshot()
    h.interval("imu", "gap", 2.0, 2.1, input=True)
    h.interval("encoder:wheel", "slip", 2.5, 3.0)
    h.restore(snap)
    assert [(iv["source"], iv["cause"]) for iv in h.intervals] == [("zupt", "still"), ("imu", "gap")]
    h.interval("encoder:wheel", "slip", 2.5, 3.0)  # the replay records it again
    h.restore(snap)  # a second rewind to the same snapshot keeps the gap once
    assert [(iv["source"], iv["cause"]) for iv in h.intervals] == [("zupt", "still"), ("imu", "gap")]
