"""Laser-ring extraction in a profiling frame (LED off, ring laser on).

1. Red dominance ``D = R - max(G, B)`` (clipped at 0): white or grey ambient light (daylight
   at a pipe end, reflections of other lamps) has R ~ G ~ B and vanishes; a red laser stands
   out. An absolute floor (``min_dominance``) and a noise gate from the frame itself (median
   + ``k_mad`` robust sigma of the sampled dominance) decide what counts as stripe.
2. ``n_bins`` radial scan lines from the image centre (the principal point, where the pipe
   axis is seen when the crawler runs along it), sampled by bilinear interpolation
   (``cv2.remap``, all bins in one call): every pixel first (peak and noise gate), then every
   ``step_px`` within +- 2 stripe widths of each bin's peak.
3. One peak per bin: the strongest sample; the stripe centre is the centre of mass of the
   profile above half of the peak height within +- 2 stripe widths (unbiased for a symmetric
   stripe, robust to a saturated, flat-topped stripe, unlike a 3-point Gaussian fit).
   A bin without a sample above the gate gives no point.

The ring seen by the fisheye is star-shaped around the centre as long as the camera is inside
the pipe, so every radial line crosses it once; extra crossings (reflections) lose against
the direct stripe or are removed by the robust ring fit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeodo.core.errors import PipeodoError


@dataclass(frozen=True, slots=True)
class RingPixels:
    uv: np.ndarray  # (N, 2) sub-pixel stripe centres (u, v)
    angle_rad: np.ndarray  # (N,) bin angle around the centre (atan2(v - cy, u - cx))
    strength: np.ndarray  # (N,) peak red dominance, DN
    width_px: np.ndarray  # (N,) full width at half maximum along the scan line, px


def red_dominance(img_bgr: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 BGR -> (H, W) uint8 ``R - max(G, B)`` saturated at 0."""
    import cv2

    img = np.asarray(img_bgr)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise PipeodoError(
            f"ring extraction: expected an (H, W, 3) uint8 BGR profiling frame, got shape {img.shape} {img.dtype}"
        )
    b, g, r = cv2.split(img)
    return cv2.subtract(r, cv2.max(b, g))


def _sample(D: np.ndarray, cx: float, cy: float, ca: np.ndarray, sa: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Bilinear samples of D along radial lines: (bins, len(radii)) or per-bin radii (bins, m)."""
    import cv2

    rr = radii if radii.ndim == 2 else radii[None, :]
    mx = (cx + ca[:, None] * rr).astype(np.float32)
    my = (cy + sa[:, None] * rr).astype(np.float32)
    return cv2.remap(D, mx, my, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)


def extract_ring(
    img_bgr: np.ndarray,
    centre: tuple[float, float],
    n_bins: int = 720,
    r_min_px: float = 15.0,
    r_max_px: float | None = None,
    step_px: float = 0.25,
    stripe_width_px: float = 2.5,
    min_dominance: float = 25.0,
    k_mad: float = 8.0,
    coarse_bin_step: int = 2,
    coarse_step_px: float = 1.0,
) -> RingPixels:
    """Sub-pixel ring pixels of one profiling frame (see module docstring).

    Two passes: a coarse scan every pixel finds the peak of each bin and the noise gate, a
    fine scan every ``step_px`` within +- 2 stripe widths of it gives the centre of mass.
    ``coarse_bin_step`` / ``coarse_step_px``: the coarse scan's bin and radius steps (the fast
    path of ``pipeodo check`` uses 4 and 2 px: a quarter of the samples; the fine window, +- 2
    stripe widths + 1 px, still contains the peak, so the fine result is unchanged).
    """
    D = red_dominance(img_bgr).astype(np.float32)
    h, w = D.shape
    cx, cy = float(centre[0]), float(centre[1])
    if r_max_px is None:
        r_max_px = float(np.hypot(max(cx, w - 1 - cx), max(cy, h - 1 - cy)))
    ang = np.arange(n_bins) * (2 * np.pi / n_bins)
    ca, sa = np.cos(ang), np.sin(ang)
    coarse_r = np.arange(r_min_px, r_max_px, float(coarse_step_px))
    # coarse pass on every other bin: the ring radius changes little over two bins and the
    # fine window (+- 2 stripe widths + 1 px) absorbs it
    cb = max(1, int(coarse_bin_step))
    coarse = _sample(D, cx, cy, ca[::cb], sa[::cb], coarse_r)
    flat = coarse.ravel()
    sub = flat[:: max(1, flat.size // 20000)]
    med = float(np.median(sub))
    gate = max(min_dominance, med + k_mad * 1.4826 * float(np.median(np.abs(sub - med))))
    kc = np.argmax(coarse, axis=1)
    k = np.repeat(kc, cb)[:n_bins]
    half = 2.0 * stripe_width_px + 1.0
    offs = np.arange(-half, half + 1e-9, step_px)
    radii = coarse_r[k][:, None] + offs[None, :]
    prof = _sample(D, cx, cy, ca, sa, radii).astype(np.float64)
    peak = prof.max(axis=1)
    wts = np.clip(prof - 0.5 * peak[:, None], 0, None)
    sw = wts.sum(axis=1)
    ok = (peak > gate) & (sw > 0)
    r_sub = (wts * radii).sum(axis=1) / np.where(sw > 0, sw, 1.0)
    fwhm = (prof > 0.5 * peak[:, None]).sum(axis=1) * step_px
    uv = np.column_stack([cx + ca * r_sub, cy + sa * r_sub])
    return RingPixels(uv[ok], ang[ok], peak[ok], fwhm[ok])
