"""Visual-frame quality: contrast, sharpness, tracked features -> "ok" or "fogged", with hysteresis.

Metrics of a grey frame (:func:`measure`):
* ``contrast``: RMS contrast, the standard deviation of the grey levels over 255 (fog adds a
  uniform veil and scatters light, both lower it);
* ``sharpness``: variance of the Laplacian (Pech-Pacheco et al. 2000) of the frame after a
  2x2 box down-sampling and a Gaussian of 1 px, which keep sensor read noise from counting
  as detail (with 2 DN noise a plain 3x3 Laplacian reads ~80 on a featureless frame);
* ``n_features``: tracks that survived KLT's forward-backward check (from the tracker).

:class:`ImageQualityMonitor` turns them into a state: a frame is *bad* when any metric is below
its ``low`` threshold and *good* when all are above their ``high`` thresholds (high > low:
between them nothing changes). The state goes to "fogged" after ``n_enter`` bad frames in a
row and back to "ok" after ``n_exit`` good frames in a row, so a single dark or blurred
frame does not switch the visual model off and a half-clear lens does not chatter. It keeps
the list of fogged intervals (start and end ``t_ns`` and the metric that failed first) for
the run summary.

Default thresholds, calibrated on simulator frames (``pipeodo.services.sim.camera_render``, 640x480,
12-inch pipes, LED lit): clear frames read contrast 0.05-0.09, sharpness 16-25 and ~280 KLT
tracks of 300; at half fog (contrast loss 0.35, blur 2 px) 0.03-0.055, 3-4 and 210-270 tracks
(still usable: the state holds); in full fog (0.7, 4 px) 0.015-0.025, ~0.3 and 0 tracks.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True, slots=True)
class QualityMetrics:
    contrast: float
    sharpness: float
    n_features: int | None = None


@dataclass(frozen=True, slots=True)
class QualityThresholds:
    contrast_low: float = 0.02
    contrast_high: float = 0.03
    sharpness_low: float = 1.0
    sharpness_high: float = 2.0
    features_low: int = 30
    features_high: int = 60
    n_enter: int = 3
    n_exit: int = 5


@dataclass(slots=True)
class FoggedInterval:
    start_ns: int
    end_ns: int | None  # None while still fogged
    cause: str


def measure(img: np.ndarray, n_features: int | None = None) -> QualityMetrics:
    """Contrast and sharpness of an (H, W) grey or (H, W, 3) BGR frame."""
    import cv2

    from mapping.klt import to_gray

    g = to_gray(img).astype(np.float32)
    small = cv2.resize(g, (g.shape[1] // 2, g.shape[0] // 2), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (0, 0), 1.0)
    lap = cv2.Laplacian(small, cv2.CV_32F, ksize=3)
    return QualityMetrics(float(g.std() / 255.0), float(lap.var()), n_features)


@dataclass
class ImageQualityMonitor:
    thresholds: QualityThresholds = field(default_factory=QualityThresholds)
    fogged: bool = False
    intervals: list[FoggedInterval] = field(default_factory=list)
    _bad_run: int = 0
    _good_run: int = 0
    _first_bad_ns: int = 0
    _cause: str = ""

    def _failing(self, m: QualityMetrics) -> str | None:
        th = self.thresholds
        if m.contrast < th.contrast_low:
            return f"contrast {m.contrast:.3f} < {th.contrast_low}"
        if m.sharpness < th.sharpness_low:
            return f"sharpness {m.sharpness:.1f} < {th.sharpness_low}"
        if m.n_features is not None and m.n_features < th.features_low:
            return f"tracked features {m.n_features} < {th.features_low}"
        return None

    def _clear(self, m: QualityMetrics) -> bool:
        th = self.thresholds
        return (
            m.contrast > th.contrast_high
            and m.sharpness > th.sharpness_high
            and (m.n_features is None or m.n_features > th.features_high)
        )

    def update(self, t_ns: int, m: QualityMetrics) -> bool:
        """Feed one frame's metrics; returns True while the camera is usable ("ok")."""
        cause = self._failing(m)
        if cause is not None:
            if self._bad_run == 0:
                self._first_bad_ns, self._cause = t_ns, cause
            self._bad_run += 1
            self._good_run = 0
        elif self._clear(m):
            self._good_run += 1
            self._bad_run = 0
        else:  # between the thresholds: hold the state, break both runs
            self._bad_run = self._good_run = 0
        if not self.fogged and self._bad_run >= self.thresholds.n_enter:
            self.fogged = True
            self.intervals.append(FoggedInterval(self._first_bad_ns, None, self._cause))
        elif self.fogged and self._good_run >= self.thresholds.n_exit:
            self.fogged = False
            self.intervals[-1].end_ns = t_ns
        return not self.fogged


# Thresholds for :func:`measure` on a half-size decode (JPEG DCT scaling, 320x240 from 640x480:
# :func:`measure_jpeg_half`), the fast path of ``pipeodo check``. Calibrated on simulator frames
# of five scenarios (gas-main-500ft, elbows-12in, stormwater-18in, duct-90, straight-12in; two
# places each, JPEG at the robot's quality) with the renderer's fog model: sharpness reads
# 23-120 clear (23 on the bare duct), 8-38 at half fog (loss 0.35, blur 2 px), 4-18 at
# (0.5, 3 px) and 1.3-5.0 in full fog (0.7, 4 px); contrast varies more between pipes
# (0.10-0.20 clear, 0.03-0.06 in full fog) than with fog, so it keeps the low defaults. KLT
# counts did not separate fog at these rates (70-116 tracks in full fog against 100-130 clear
# between frames 1/15 s apart at half size; ~20 even clear 0.2 s apart), so they are not used.
HALF_SIZE_THRESHOLDS = QualityThresholds(sharpness_low=6.0, sharpness_high=10.0)


def measure_jpeg_half(data: bytes) -> QualityMetrics | None:
    """:func:`measure` of a JPEG visual frame decoded at half size in grey (~3x cheaper than a
    full colour decode); None if the bytes do not decode. Use with :data:`HALF_SIZE_THRESHOLDS`."""
    import cv2

    g = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_REDUCED_GRAYSCALE_2)
    return None if g is None else measure(g)
