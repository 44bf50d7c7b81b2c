"""Shi-Tomasi corners and pyramidal Lucas-Kanade tracking (OpenCV) on consecutive visual frames.

:class:`KltTracker` keeps the previous grey frame and its corners; ``step(gray)`` tracks them
into the new frame with a forward-backward check (a track is kept when tracking it back lands
within ``fb_max_px`` of where it started), refines each track under an affine photometric model
(:func:`refine_photometric`: LED falloff and vignetting break LK's brightness constancy),
tops the set up with new corners away from the
surviving ones when it falls below ``min_tracks``, and returns the matched pairs.
Grey images are (H, W) uint8; :func:`to_gray` converts BGR frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeodo.core.errors import PipeodoError


@dataclass(frozen=True, slots=True)
class KltParams:
    max_corners: int = 300
    quality_level: float = 0.01
    min_distance_px: float = 8.0
    block_size: int = 7
    win_px: int = 21
    pyramid_levels: int = 3
    max_iterations: int = 30
    epsilon: float = 0.01
    fb_max_px: float = 1.0
    min_tracks: int = 150
    photometric_refine: bool = True  # affine photometric refinement after LK (see refine_photometric)
    refine_half_px: int = 7
    refine_gradients: bool = True  # gain and bias each with an x/y gradient (False: gain + bias only)

    @property
    def refine_sigma_px(self) -> float:
        """Std of the refinement's Gaussian window (px): the tracker reports the patch's weighted mean motion."""
        return 0.6 * self.refine_half_px


@dataclass(frozen=True, slots=True)
class FlowPair:
    uv0: np.ndarray  # (N, 2) float64 positions in the previous frame
    uv1: np.ndarray  # (N, 2) float64 positions in the current frame


def to_gray(img: np.ndarray) -> np.ndarray:
    import cv2

    img = np.asarray(img)
    if img.ndim == 2:
        return img if img.dtype == np.uint8 else np.clip(img, 0, 255).astype(np.uint8)
    if img.ndim == 3 and img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    raise PipeodoError(f"KLT: expected an (H, W) grey or (H, W, 3) BGR visual frame, got shape {img.shape}")


def detect_corners(
    gray: np.ndarray, params: KltParams = KltParams(), mask: np.ndarray | None = None, n: int | None = None
) -> np.ndarray:
    """Shi-Tomasi corners (N, 2) float32 (``n`` at most, default ``params.max_corners``)."""
    import cv2

    pts = cv2.goodFeaturesToTrack(
        to_gray(gray),
        maxCorners=int(n or params.max_corners),
        qualityLevel=params.quality_level,
        minDistance=params.min_distance_px,
        mask=mask,
        blockSize=params.block_size,
    )
    return np.zeros((0, 2), np.float32) if pts is None else pts.reshape(-1, 2).astype(np.float32)


def track(
    gray0: np.ndarray, gray1: np.ndarray, pts0: np.ndarray, params: KltParams = KltParams()
) -> tuple[np.ndarray, np.ndarray]:
    """Track (N, 2) points from gray0 into gray1 -> ((N, 2) positions, (N,) bool ok after the FB check)."""
    import cv2

    pts0 = np.asarray(pts0, np.float32).reshape(-1, 1, 2)
    if len(pts0) == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, bool)
    lk = dict(
        winSize=(params.win_px, params.win_px),
        maxLevel=params.pyramid_levels - 1,
        criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, params.max_iterations, params.epsilon),
    )
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(gray0, gray1, pts0, None, **lk)
    p0b, st2, _ = cv2.calcOpticalFlowPyrLK(gray1, gray0, p1, None, **lk)
    fb = np.linalg.norm((p0b - pts0).reshape(-1, 2), axis=1)
    h, w = gray1.shape[:2]
    p1 = p1.reshape(-1, 2)
    inside = (p1[:, 0] >= 0) & (p1[:, 0] <= w - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= h - 1)
    ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < params.fb_max_px) & inside
    return p1, ok


def refine_photometric(
    gray0: np.ndarray, gray1: np.ndarray, p0: np.ndarray, p1: np.ndarray, half: int = 7, iterations: int = 6,
    gradients: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Refine tracked positions under an affine photometric model (vectorised over features).

    Pyramidal LK assumes brightness constancy; a crawler's own LEDs break it: a wall patch
    brightens as the camera approaches it (~1/range^2), vignetting darkens it as it moves
    outwards, and the brightness *gradient* across the patch changes with both. LK alone reads
    the simulator's flow ~9 % short; a gain + bias model ~0.9 % short on half-resolution frames
    (15-px window), growing with the window: an unmodelled change of the gain across the patch,
    ``c . x T(x)``, correlates with the template's gradient (``sum x T T' = -sum T^2 / 2``) and
    is absorbed as a shift. So each feature's (2 x half + 1)^2 template is matched in frame 1 by
    Gauss-Newton on

        I1(p1 + x + d) = (a + a_x x + a_y y) T0(p0 + x) + b + b_x x + b_y y

    over ``(d, a, a_x, a_y, b, b_x, b_y)`` (``gradients=False``: gain and bias only, the earlier
    model, kept for comparison in tools/visual_speed_bias.py), Gaussian weighted (sigma 0.6 half; offsets scaled by
    ``half`` in the columns for conditioning). On the simulator's frames this leaves the speed
    within 0.1 % (tools/visual_speed_bias.py), against -0.9 % with gain + bias only.
    Returns ((N, 2) refined positions, (N,) bool converged: small last step, sane gain).
    """
    import cv2

    p0 = np.asarray(p0, np.float64).reshape(-1, 2)
    p1 = np.asarray(p1, np.float64).reshape(-1, 2).copy()
    n = len(p0)
    if n == 0:
        return p1, np.zeros(0, bool)
    g0 = gray0.astype(np.float32)
    g1 = gray1.astype(np.float32)
    # one sampled (2 half + 3)^2 patch per feature and iteration; gradients by central
    # differences inside it (bilinear samples on a unit grid)
    o = np.arange(-half - 1, half + 2, dtype=np.float32)
    ox, oy = np.meshgrid(o, o)
    size = o.size
    oi = np.arange(-half, half + 1, dtype=np.float32)
    wx, wy = (a.ravel() for a in np.meshgrid(oi, oi))
    w = np.exp(-0.5 * (wx**2 + wy**2) / (0.6 * half) ** 2).astype(np.float32)  # sigma = KltParams.refine_sigma_px
    m = w.size

    def patches(img, p):  # (n, size, size) float32 bilinear samples around each p
        q = p.astype(np.float32)
        mx = (q[:, 0, None, None] + ox[None]).reshape(n * size, size)
        my = (q[:, 1, None, None] + oy[None]).reshape(n * size, size)
        return cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).reshape(n, size, size)

    def grads(Pt, out):  # central differences inside the sampled patches -> (n, m, 2)
        out[:, :, 0] = (0.5 * (Pt[:, 1:-1, 2:] - Pt[:, 1:-1, :-2])).reshape(n, m)
        out[:, :, 1] = (0.5 * (Pt[:, 2:, 1:-1] - Pt[:, :-2, 1:-1])).reshape(n, m)
        return out

    P0 = patches(g0, p0)
    T = P0[:, 1:-1, 1:-1].reshape(n, m)
    GT = grads(P0, np.empty((n, m, 2), np.float32))
    xs, ys = wx / half, wy / half
    # columns [Gx, Gy | -T, -x T, -y T, -1, -x, -y] times (dx, dy | a, a_x, a_y, b, b_x, b_y) = -I;
    # the photometric block of the normal equations is the same in every iteration
    cols = (
        [-T, -T * xs, -T * ys, -np.ones_like(T), -np.broadcast_to(xs, T.shape), -np.broadcast_to(ys, T.shape)]
        if gradients
        else [-T, -np.ones_like(T)]
    )
    P = np.stack(cols, axis=2).astype(np.float32)
    k = 2 + P.shape[2]
    PwT = (P * w[None, :, None]).transpose(0, 2, 1).copy()
    H = np.empty((n, k, k))
    H[:, 2:, 2:] = np.matmul(PwT, P)
    step = np.zeros(n)
    gain = np.ones(n)
    eye = 1e-9 * np.eye(k)
    G = np.empty((n, m, 2), np.float32)
    g = np.empty((n, k, 1))
    for _ in range(iterations):
        P1 = patches(g1, p1)
        I = P1[:, 1:-1, 1:-1].reshape(n, m, 1)
        grads(P1, G)
        G += gain.astype(np.float32)[:, None, None] * GT  # ESM: the mean of the current and the (gain-scaled)
        G *= 0.5  # template gradient converges faster than either
        GwT = (G * w[None, :, None]).transpose(0, 2, 1)
        H[:, :2, :2] = np.matmul(GwT, G)
        H[:, :2, 2:] = np.matmul(GwT, P)
        H[:, 2:, :2] = H[:, :2, 2:].transpose(0, 2, 1)
        g[:, :2] = np.matmul(GwT, I)
        g[:, 2:] = np.matmul(PwT, I)
        u = np.linalg.solve(H + eye, -g)[..., 0]
        d = np.clip(u[:, :2], -2.0, 2.0)
        p1 += d
        step = np.linalg.norm(d, axis=1)
        gain = u[:, 2]
        if np.percentile(step, 95) < 0.01:
            break
    ok = (step < 0.05) & (gain > 0.5) & (gain < 2.0)
    return p1, ok


class KltTracker:
    """Stateful frame-to-frame tracker (see module docstring); ``mask`` limits detection."""

    def __init__(self, params: KltParams = KltParams(), mask: np.ndarray | None = None):
        self.params = params
        self.mask = mask
        self._gray: np.ndarray | None = None
        self._pts = np.zeros((0, 2), np.float32)
        self.n_tracked = 0

    def reset(self) -> None:
        self._gray, self._pts, self.n_tracked = None, np.zeros((0, 2), np.float32), 0

    def step(self, img: np.ndarray, detect: bool = True) -> FlowPair | None:
        """Feed the next visual frame; the pairs tracked from the previous frame (None on the first).

        ``detect=False``: no new corners are added to the set (the last frame of a pair)."""
        import cv2

        gray = to_gray(img)
        pair = None
        if self._gray is not None and len(self._pts):
            p1, ok = track(self._gray, gray, self._pts, self.params)
            q0, q1 = self._pts[ok].astype(np.float64), p1[ok].astype(np.float64)
            if self.params.photometric_refine and len(q0):
                q1, good = refine_photometric(self._gray, gray, q0, q1, self.params.refine_half_px,
                                                gradients=self.params.refine_gradients)
                h, w = gray.shape[:2]
                good &= (q1[:, 0] >= 0) & (q1[:, 0] <= w - 1) & (q1[:, 1] >= 0) & (q1[:, 1] <= h - 1)
                q0, q1 = q0[good], q1[good]
            pair = FlowPair(q0, q1)
            self._pts = q1.astype(np.float32)
        self.n_tracked = 0 if pair is None else len(pair.uv0)
        if detect and len(self._pts) < self.params.min_tracks:
            mask = np.full(gray.shape, 255, np.uint8) if self.mask is None else self.mask.copy()
            for u, v in self._pts:
                cv2.circle(mask, (int(round(u)), int(round(v))), int(self.params.min_distance_px), 0, -1)
            new = detect_corners(gray, self.params, mask, self.params.max_corners - len(self._pts))
            self._pts = np.vstack([self._pts, new]) if len(new) else self._pts
        self._gray = gray
        return pair
