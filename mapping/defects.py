"""Defects along chainage from a :class:`mapping.profile.Profile`: dislocations, dents, bumps.

Everything is scaled by the pipe (nominal diameter D) and by noise measured on the data itself,
so nothing is tuned to one scenario (docs/profile.md):

* The per-ring series (mean diameter, ring centre in W, residual sector grid) are resampled onto a
  uniform chainage grid (median per cell), so a stop, which repeats rings in one place, weighs as
  much as one pass.
* **Dislocations (joint offsets)**: change points of the median-filtered diameter series (kernel
  ``median_window_D x D``, removes bumps and stray rings) and of the lateral position of the ring
  centre (the pipe axis). The scan statistic at every split is the difference of least-squares
  fits over ``scan_window_D x D`` on either side, evaluated at the split (order 0 for the
  diameter, order 2 for the centre so that gentle bends cancel). Its null spread is the robust
  (MAD) spread of the statistic over the whole run, never below the value that the raw series'
  noise implies. A split is a change point where the statistic is a local maximum above the
  Bonferroni threshold for false-alarm probability ``alpha`` over the ``n / window`` independent
  windows of the run and above a physical floor (``min_step_frac x D``); its location is refined
  by the two-segment least-squares split and its size is the difference of medians on either
  side outside the filter's reach.
* **Dents and bumps**: connected regions (chainage x clock angle, wrapping in angle) of the
  3x3-median-filtered residual grid (radius minus each ring's robust harmonic fit) beyond the
  Bonferroni threshold and a floor ``min_height_frac x D/2``. An inward region shorter than D/2
  whose height is at least a tenth of its length is a *bump* (abrupt protrusion: deposit, root,
  intruding gasket); anything else is a *dent* (inward or outward deformation).

Confidence is ``Phi(z - z_threshold)``: 0.5 at the threshold, close to 1 well above it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.special import ndtr, ndtri

from mapping.profile import Profile
from mapping.profile_types import Defect

logger = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class DefectParams:
    """Detection settings, relative to the nominal diameter D where they are lengths."""

    grid_step_m: float | None = None  # chainage cell; None: the median ring spacing (>= 2 mm)
    median_window_D: float = 0.5  # median filter of the diameter series
    scan_window_D: float = 1.0  # half window of the change-point scan (min 0.2 m)
    alpha: float = 1e-3  # false-alarm probability per run and detector
    min_step_frac: float = 0.005  # reporting floor of a diameter step / lateral offset, x D
    min_height_frac: float = 0.01  # reporting floor of a dent / bump height, x D/2
    bump_max_length_D: float = 0.5
    bump_min_slope: float = 0.1  # height / length of a bump
    elbow_heading_deg: float = 3.0  # no centre-offset detection where the path turns more


# ------------------------------------------------------------------------------ chainage grid
@dataclass(frozen=True, slots=True)
class ChainageGrid:
    s_m: np.ndarray  # (n,) cell centres
    cell: np.ndarray  # (M,) cell index of each ring
    step_m: float


def chainage_grid(chainage_m: np.ndarray, step_m: float | None = None) -> ChainageGrid:
    s = np.asarray(chainage_m, dtype=np.float64)
    if step_m is None:
        d = np.diff(np.sort(s))
        d = d[d > 1e-6]
        step_m = max(float(np.median(d)) if d.size else 0.01, 2e-3)
    s0 = float(s.min())
    cell = np.floor((s - s0) / step_m).astype(np.int64)
    n = int(cell.max()) + 1
    return ChainageGrid(s0 + (np.arange(n) + 0.5) * step_m, cell, float(step_m))


def cell_medians(grid: ChainageGrid, values: np.ndarray) -> np.ndarray:
    """(n, C) median of per-ring ``values`` (M,) or (M, C) per chainage cell; NaN where empty."""
    v = np.asarray(values, dtype=np.float64)
    flat = v.ndim == 1
    v = v.reshape(v.shape[0], -1)
    n = grid.s_m.size
    out = np.full((n, v.shape[1]), np.nan)
    for c in range(v.shape[1]):
        col = v[:, c]
        ok = np.isfinite(col)
        cell = grid.cell[ok]
        vals = col[ok]
        if vals.size == 0:
            continue
        order = np.lexsort((vals, cell))
        cs, vs = cell[order], vals[order]
        counts = np.bincount(cs, minlength=n)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        has = counts > 0
        lo = starts[has] + (counts[has] - 1) // 2
        hi = starts[has] + counts[has] // 2
        out[has, c] = 0.5 * (vs[lo] + vs[hi])
    return out[:, 0] if flat else out


def fill_gaps(y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation over NaN cells along axis 0 (per column); returns (filled, valid mask)."""
    y = np.array(y, dtype=np.float64)
    flat = y.ndim == 1
    y2 = y.reshape(y.shape[0], -1)
    valid = np.isfinite(y2)
    x = np.arange(y2.shape[0])
    for c in range(y2.shape[1]):
        ok = valid[:, c]
        if ok.all():
            continue
        y2[:, c] = np.interp(x, x[ok], y2[ok, c]) if ok.any() else 0.0
    return (y2[:, 0], valid[:, 0]) if flat else (y2, valid)


# ------------------------------------------------------------------------------ change-point scan
def edge_filters(n: int, order: int) -> tuple[np.ndarray, np.ndarray]:
    """Coefficients giving, from n samples at x = 0.5, 1.5, ... (cells beyond a split at x = 0),
    the least-squares polynomial's value and slope (per cell) at the split."""
    x = np.arange(n) + 0.5
    V = x[:, None] ** np.arange(order + 1)[None]
    P = np.linalg.pinv(V)
    return P[0], (P[1] if order >= 1 else np.zeros(n))


def split_scan(y: np.ndarray, n: int, order: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scan statistic at every split i (between cells i-1 and i): right-fit minus left-fit value.

    y: (N,) or (N, C) gap-free. Returns (delta (N, C), slope_left (N, C), slope_right (N, C)); NaN
    where a window leaves the series."""
    y2 = np.asarray(y, dtype=np.float64).reshape(len(y), -1)
    N, C = y2.shape
    val, slope = edge_filters(n, order)
    delta = np.full((N, C), np.nan)
    sl = np.full((N, C), np.nan)
    sr = np.full((N, C), np.nan)
    if N < 2 * n:
        return delta, sl, sr
    win = np.lib.stride_tricks.sliding_window_view(y2, n, axis=0)  # (N-n+1, C, n): y[i:i+n]
    right_val = win @ val  # value at the left edge of window i from y[i..i+n-1]
    right_slope = win @ slope
    left_val = win @ val[::-1]  # value at the right edge of window i from y[i..i+n-1] mirrored
    left_slope = -(win @ slope[::-1])
    i = np.arange(n, N - n + 1)
    delta[i] = right_val[i] - left_val[i - n]
    sr[i] = right_slope[i]
    sl[i] = left_slope[i - n]
    return delta, sl, sr


def _robust_sigma(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    if x.size == 0:
        return float("nan")
    return float(1.4826 * np.median(np.abs(x - np.median(x))))


def _peaks(z: np.ndarray, thr: float, sep: int) -> list[int]:
    """Local maxima of z above thr, strongest first, at least ``sep`` cells apart."""
    zz = np.where(np.isfinite(z), z, -np.inf)
    cand = np.flatnonzero(zz > thr)
    picked: list[int] = []
    for i in cand[np.argsort(-zz[cand], kind="stable")]:
        if all(abs(int(i) - j) >= sep for j in picked):
            picked.append(int(i))
    return picked


def _refine_split(y: np.ndarray, i: int, n: int) -> int:
    """Split in [i - n/2, i + n/2] minimising the two-segment (piecewise constant) SSE over +-n cells."""
    N = y.shape[0]
    a, b = max(0, i - n), min(N, i + n)
    seg = y[a:b].reshape(b - a, -1)
    seg = seg - seg.mean(axis=0)
    cs = np.cumsum(seg, axis=0)
    cs2 = np.cumsum(seg * seg, axis=0)
    m = b - a
    k = np.arange(1, m)
    left = (cs2[k - 1] - cs[k - 1] ** 2 / k[:, None]).sum(axis=1)
    right = ((cs2[-1] - cs2[k - 1]) - (cs[-1] - cs[k - 1]) ** 2 / (m - k)[:, None]).sum(axis=1)
    sse = left + right
    lo, hi = max(1, i - a - n // 2), min(m - 1, i - a + n // 2 + 1)
    return a + lo + int(np.argmin(sse[lo - 1 : hi - 1]))


def _bonferroni_z(alpha: float, n_tests: float) -> float:
    return float(ndtri(1.0 - alpha / (2.0 * max(n_tests, 1.0))))


# ------------------------------------------------------------------------------ dislocations
def detect_dislocations(profile: Profile, params: DefectParams = DefectParams()) -> list[Defect]:
    """Joint offsets: steps of the mean diameter and/or lateral steps of the pipe axis."""
    D = profile.nominal_diameter_m
    if len(profile) < 8:
        return []
    g = chainage_grid(profile.chainage_m, params.grid_step_m)
    N = g.s_m.size
    n = max(3, int(round(max(params.scan_window_D * D, 0.2) / g.step_m)))
    k = max(3, int(round(params.median_window_D * D / g.step_m)) | 1)
    if N < 2 * n + 2:
        return []
    diam_raw, valid = fill_gaps(cell_medians(g, profile.diameter_m))
    diam = ndimage.median_filter(diam_raw, size=k, mode="nearest")
    n_eff = N / n
    # --- diameter steps (order 0)
    dd, _, _ = split_scan(diam, n, 0)
    dd = dd[:, 0]
    val0, _ = edge_filters(n, 0)
    sig_raw = _robust_sigma(np.diff(diam_raw[valid])) / np.sqrt(2.0) if valid.sum() > 3 else 0.0
    # null spread of the statistic: its robust spread over the run, between the white-noise value
    # the raw series implies and 3x that (a short run whose step covers most windows would
    # otherwise hide its own step; correlated noise raises it up to the cap)
    th_d = sig_raw * np.sqrt(2.0) * float(np.linalg.norm(val0))
    sig_d = max(min(_robust_sigma(dd), 3.0 * th_d), th_d, 1e-6)
    z_d = np.abs(dd) / sig_d
    thr_d = max(_bonferroni_z(params.alpha, n_eff), params.min_step_frac * D / sig_d)
    # --- lateral steps of the axis (order 2 on W coordinates, along-path component removed)
    cen, _ = fill_gaps(cell_medians(g, profile.centre_W))
    dc, _, _ = split_scan(cen, n, 2)
    _, sl, sr = split_scan(cen, n, 1)  # path directions either side (order 1: least noisy)
    with np.errstate(all="ignore"):
        tl = sl / np.linalg.norm(sl, axis=1, keepdims=True)
        tr = sr / np.linalg.norm(sr, axis=1, keepdims=True)
        t = tl + tr
        t = t / np.linalg.norm(t, axis=1, keepdims=True)
        lat = dc - np.sum(dc * t, axis=1, keepdims=True) * t
        turn = np.degrees(np.arccos(np.clip(np.sum(tl * tr, axis=1), -1.0, 1.0)))
    straight = ndimage.minimum_filter1d(np.nan_to_num(turn, nan=180.0) < params.elbow_heading_deg, size=2 * n + 1) > 0
    lat_mag = np.linalg.norm(lat, axis=1)
    lat_mag[~straight] = np.nan
    med = np.nanmedian(lat_mag) if np.isfinite(lat_mag).any() else np.nan
    val2, _ = edge_filters(n, 2)
    sig_c = np.array([_robust_sigma(np.diff(cen[:, i])) for i in range(3)]) / np.sqrt(2.0)
    th_l = float(np.sqrt(np.mean(sig_c**2))) * np.sqrt(2.0) * float(np.linalg.norm(val2))
    sig_l = max(min(float(med) / 1.1774 if np.isfinite(med) else 0.0, 3.0 * th_l), th_l, 1e-6)
    z_l = lat_mag / sig_l
    thr_l = max(float(np.sqrt(-2.0 * np.log(params.alpha / max(n_eff, 1.0)))), params.min_step_frac * D / sig_l)
    # --- change points: either statistic, merged within a window
    cands = [(i, z_d[i] - thr_d) for i in _peaks(z_d, thr_d, n)]
    cands += [(i, z_l[i] - thr_l) for i in _peaks(z_l, thr_l, n)]
    cands.sort(key=lambda c: -c[1])
    picked: list[int] = []
    for i, _ in cands:
        if all(abs(i - j) >= n for j in picked):
            picked.append(i)
    out: list[Defect] = []
    guard = k // 2 + 1
    ring_idx = np.arange(len(profile))
    for i in sorted(picked):
        j = _refine_split(diam_raw, i, n) if z_d[i] >= thr_d else i
        lo, hi = max(0, j - n), min(N, j + n)
        before = diam_raw[lo : max(lo + 1, j - guard)][valid[lo : max(lo + 1, j - guard)]]
        after = diam_raw[min(hi - 1, j + guard) : hi][valid[min(hi - 1, j + guard) : hi]]
        step = float(np.median(after) - np.median(before)) if before.size and after.size else float(dd[j])
        off = lat[j] if np.isfinite(lat[j]).all() else np.zeros(3)
        s_split = float(g.s_m[j] - 0.5 * g.step_m)
        r = int(ring_idx[np.argmin(np.abs(profile.chainage_m - s_split))])
        off_mag = float(np.linalg.norm(off)) if straight[j] else float("nan")
        ang = (
            float(np.degrees(np.arctan2(off @ profile.right_W[r], off @ profile.up_W[r])) % 360.0)
            if off_mag > 0
            else None
        )
        zz = max(z_d[j] - thr_d, (z_l[j] - thr_l) if np.isfinite(z_l[j]) else -np.inf)
        out.append(
            Defect(
                kind="dislocation",
                chainage_m=s_split,
                size_mm=1e3 * max(abs(step), off_mag if np.isfinite(off_mag) else 0.0),
                confidence=float(ndtr(zz)),
                angle_deg=ang,
                diameter_step_mm=1e3 * step,
                lateral_offset_mm=1e3 * off_mag if np.isfinite(off_mag) else None,
                z_score=float(max(z_d[j], z_l[j] if np.isfinite(z_l[j]) else 0.0)),
            )
        )
    return out


# ------------------------------------------------------------------------------ dents and bumps
def _label_wrapped(mask: np.ndarray) -> tuple[np.ndarray, int]:
    """8-connected labels of a (rows x angle) mask, connected across the angle wrap."""
    lab, n = ndimage.label(mask, structure=np.ones((3, 3), dtype=bool))
    if n == 0:
        return lab, 0
    parent = np.arange(n + 1)

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    first, last = lab[:, 0], lab[:, -1]
    for dr in (-1, 0, 1):
        a = first
        b = np.roll(last, dr)
        if dr == 1:
            b[0] = 0
        elif dr == -1:
            b[-1] = 0
        both = (a > 0) & (b > 0)
        for x, y in zip(a[both], b[both]):
            rx, ry = find(int(x)), find(int(y))
            if rx != ry:
                parent[max(rx, ry)] = min(rx, ry)
    roots = np.array([find(i) for i in range(n + 1)])
    uniq, new = np.unique(roots, return_inverse=True)
    return new[lab], int(uniq.size - 1)


def detect_local_deviations(profile: Profile, params: DefectParams = DefectParams()) -> list[Defect]:
    """Dents (inward / outward) and inward bumps from the residual sector grid."""
    D = profile.nominal_diameter_m
    if len(profile) < 3:
        return []
    g = chainage_grid(profile.chainage_m, params.grid_step_m)
    G, valid = fill_gaps(cell_medians(g, profile.residual_grid_m))
    K = G.shape[1]
    Gp = np.pad(np.pad(G, ((0, 0), (1, 1)), mode="wrap"), ((1, 1), (0, 0)), mode="edge")
    F = ndimage.median_filter(Gp, size=(3, 3))[1:-1, 1:-1]
    sig = max(_robust_sigma(F[valid]), _robust_sigma(G[valid]) / 3.0, 1e-6)
    thr = max(_bonferroni_z(params.alpha, F.size / 9.0) * sig, params.min_height_frac * 0.5 * D)
    out: list[Defect] = []
    ang = profile.sector_angle_rad
    for sign, direction in ((-1.0, "inward"), (1.0, "outward")):
        mask = (sign * F > thr) & valid
        lab, nlab = _label_wrapped(mask)
        if nlab == 0:
            continue
        for lbl in range(1, nlab + 1):
            rows, cols = np.nonzero(lab == lbl)
            if rows.size < 2:
                continue
            h_cells = sign * G[rows, cols]
            height = float(h_cells.max())
            w = np.maximum(sign * F[rows, cols], 1e-12)
            s_c = float(np.sum(w * g.s_m[rows]) / np.sum(w))
            length = float((rows.max() - rows.min() + 1) * g.step_m)
            a_c = float(np.degrees(np.angle(np.sum(w * np.exp(1j * ang[cols])))) % 360.0)
            width = float(np.unique(cols).size * 360.0 / K)
            z = height / sig
            if (
                direction == "inward"
                and length < params.bump_max_length_D * D
                and height >= params.bump_min_slope * length
            ):
                kind = "bump"
            else:
                kind = "dent"
            out.append(
                Defect(
                    kind=kind,
                    chainage_m=s_c,
                    size_mm=1e3 * height,
                    confidence=float(ndtr(z - thr / sig)),
                    angle_deg=a_c,
                    length_m=length,
                    angular_width_deg=width,
                    direction=direction,
                    z_score=float(z),
                )
            )
    out.sort(key=lambda d: d.chainage_m)
    return out


def detect_defects(profile: Profile, params: DefectParams = DefectParams()) -> list[Defect]:
    """All defects of a profile, sorted by chainage."""
    out = detect_dislocations(profile, params) + detect_local_deviations(profile, params)
    out.sort(key=lambda d: d.chainage_m)
    logger.info("defects: %d found (%s)", len(out), ", ".join(f"{d.kind}@{d.chainage_m:.2f}m" for d in out))
    return out


# ------------------------------------------------------------------------------ coarse-to-fine
def refinement_windows(
    profile: Profile, defects: list[Defect], params: DefectParams = DefectParams(), pad_s: float = 0.2
) -> list[tuple[int, int]]:
    """Time windows (t0_ns, t1_ns), merged, around each defect found on a coarse (decimated)
    profile: every ring within the change-point scan's reach (``max(scan_window_D D, 0.2 m)``
    plus half a diameter) of the defect, padded by ``pad_s`` seconds. A full-rate pass over
    these windows gives :func:`refine_defects` the rings it needs to size short defects."""
    if not defects or len(profile) == 0:
        return []
    D = profile.nominal_diameter_m
    reach = max(params.scan_window_D * D, 0.2) + 0.5 * D
    s, t = profile.chainage_m, profile.t_ns
    wins = []
    for d in defects:
        near = np.abs(s - d.chainage_m) <= reach
        if near.any():
            wins.append((int(t[near].min() - pad_s * 1e9), int(t[near].max() + pad_s * 1e9)))
    wins.sort()
    merged: list[list[int]] = []
    for a, b in wins:
        if merged and a <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], b)
        else:
            merged.append([a, b])
    return [(a, b) for a, b in merged]


def refine_defects(
    profile: Profile, coarse: list[Defect], windows: list[tuple[int, int]], params: DefectParams = DefectParams()
) -> list[Defect]:
    """Coarse-to-fine: re-measure each coarse defect on the full-rate rings of its window.

    ``profile`` holds the coarse rings plus the full-rate rings of ``windows`` (from
    :func:`refinement_windows`). Detection stays the coarse pass's (its false-alarm rate over
    the whole run): a coarse defect is replaced by the same-kind defect found on its window's
    sub-profile nearest to it within half a diameter (0.1 m at least; for dents and bumps the
    highest such piece: a 3x3-median region can split in two at full rate); without a match it
    is kept as it was."""
    from mapping.profile import profile_subset

    D = profile.nominal_diameter_m
    tol = max(0.5 * D, 0.1)
    out = list(coarse)
    for a, b in windows:
        sel = (profile.t_ns >= a) & (profile.t_ns <= b)
        if sel.sum() < 10:
            continue
        sub = profile_subset(profile, sel)
        s_lo, s_hi = float(sub.chainage_m.min()), float(sub.chainage_m.max())
        fine = detect_defects(sub, params)
        for i, c in enumerate(out):
            if not (s_lo <= c.chainage_m <= s_hi):
                continue
            cand = [f for f in fine if f.kind == c.kind and abs(f.chainage_m - c.chainage_m) <= tol]
            if cand and c.kind == "dislocation":
                out[i] = min(cand, key=lambda f: abs(f.chainage_m - c.chainage_m))
            elif cand:  # a dent or bump seen as pieces at full rate: one object, its height the largest
                out[i] = max(cand, key=lambda f: f.size_mm)
    uniq: list[Defect] = []
    for d in sorted(out, key=lambda d: d.chainage_m):  # coarse pieces refined onto one object
        if not any(u.kind == d.kind and u.chainage_m == d.chainage_m and u.size_mm == d.size_mm for u in uniq):
            uniq.append(d)
    return uniq


def outside_elbows(defects: list[Defect], elbows, diameter_m: float) -> tuple[list[Defect], list[Defect]]:
    """Split defects into (kept, in_elbows): inside a bend, from its start to its end
    chainage widened by one diameter either side, the laser plane cuts the pipe obliquely and
    its axis curves, so the rings are not cross-sections and their diameter and residuals are
    not measurements of the wall (the simulator's 45-degree elbow reads as 20-25 mm
    'dislocations' and 9 mm 'dents'). ``elbows``: :class:`Elbow` or dicts with start_m/end_m."""
    spans = []
    for e in elbows or []:
        a = e["start_m"] if isinstance(e, dict) else e.start_m
        b = e["end_m"] if isinstance(e, dict) else e.end_m
        spans.append((min(a, b) - diameter_m, max(a, b) + diameter_m))
    keep, drop = [], []
    for d in defects:
        (drop if any(a <= d.chainage_m <= b for a, b in spans) else keep).append(d)
    return keep, drop
