"""Image quality: fog lowers contrast and sharpness; the monitor switches with hysteresis."""

import cv2
import numpy as np

from mapping.image_quality import ImageQualityMonitor, QualityMetrics, QualityThresholds, measure


def _scene(rng):
    img = cv2.GaussianBlur(rng.normal(0, 1, (240, 320)).astype(np.float32), (0, 0), 1.5)
    return np.clip(110 + 40 * img / img.std(), 0, 255).astype(np.uint8)


def _fog(img, density, rng):
    """Fog: scattered light veil (airlight) + forward-scatter blur + sensor noise."""
    veil = (1 - density) * cv2.GaussianBlur(img.astype(np.float32), (0, 0), 1 + 6 * density) + density * 200.0
    return np.clip(veil + rng.normal(0, 1.0, img.shape), 0, 255).astype(np.uint8)


def test_fog_lowers_contrast_and_sharpness_monotonically():
    rng = np.random.default_rng(0)
    img = _scene(rng)
    ms = [measure(_fog(img, d, rng)) for d in (0.0, 0.3, 0.6, 0.9)]
    c = [m.contrast for m in ms]
    s = [m.sharpness for m in ms]
    assert all(a > b for a, b in zip(c, c[1:])) and all(a > b for a, b in zip(s, s[1:]))
    th = QualityThresholds()
    assert ms[0].contrast > th.contrast_high and ms[0].sharpness > th.sharpness_high
    assert ms[-1].contrast < th.contrast_low and ms[-1].sharpness < th.sharpness_low
    bgr = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    assert measure(bgr) == measure(img)


def test_hysteresis_and_intervals():
    mon = ImageQualityMonitor(QualityThresholds(n_enter=3, n_exit=4))
    good = QualityMetrics(0.2, 100.0, 200)
    bad = QualityMetrics(0.01, 100.0, 200)
    mid = QualityMetrics(0.025, 100.0, 200)  # between low and high
    seq = [good] * 3 + [bad] + [good] + [bad] * 3 + [mid] * 5 + [good] * 3 + [bad] + [good] * 4 + [good]
    states = [mon.update(i * 1000, m) for i, m in enumerate(seq)]
    # a single bad frame does not switch; three in a row do (from the first bad frame at t=5000)
    assert states[:7] == [True] * 7 and states[7] is False
    # mid values hold the state; 3 good + 1 bad do not clear; 4 good in a row do
    assert not any(states[8:20])
    assert states[20] is True and states[21] is True
    assert len(mon.intervals) == 1
    iv = mon.intervals[0]
    assert iv.start_ns == 5000 and iv.end_ns == 20000 and iv.cause == "contrast 0.010 < 0.02"


def test_feature_count_alone_can_fog():
    mon = ImageQualityMonitor(QualityThresholds(n_enter=2))
    for i in range(2):
        mon.update(i, QualityMetrics(0.2, 100.0, 3))
    assert mon.fogged and mon.intervals[0].cause == "tracked features 3 < 30"
