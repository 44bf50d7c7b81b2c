"""Axis-anchored ring registration: take the trajectory's lateral wander out of the ring map.

A ring's centre c_i (where the pipe axis crosses the laser plane, in W: ``Profile.centre_W``) is,
on a perfect trajectory, a point of the pipe axis. On an estimated trajectory

    c_i = a(s_i) + e(t_i)

the true axis plus the estimate's position error across the pipe, which wanders by millimetres
over metres (IMU + CAN on the gas main: pitch noise of ~1 mrad integrated at 0.2 m/s gives
1.6 mm rms vertically within a 12-ft section, against 0.03 mm for the rings themselves). Every
point of the ring carries the same error, so the map's wall is bent by it.

The axis of a straight run of pipe is straight over a few pipe sections. So each straight piece
(between elbows, axis steps at joints and long gaps without rings) gets a local-linear fit
a^(s) of its ring centres over +-``half_width_m`` of chainage (tricube weights; bisquare
robustness weights against rings whose centre a deposit or a dent has pulled), and each ring is
moved across the pipe by

    delta_i = (a^(s_i) - c_i) minus its component along the pipe axis.

What stays from the trajectory: the axis path on scales longer than the window (a local-linear fit
reproduces a constant curvature, so a sag or a long-radius bend keeps its shape), the steps
between pieces (a dislocated joint keeps its offset in the map), the elbows (delta is
interpolated across them: the rings are not cross-sections there). What goes: the estimate's
lateral wander on shorter scales. Measured on a 10-minute gas-main log with the IMU + CAN
trajectory (docs/profile.md): ring map per 12-ft section 2.63 mm as registered -> 0.30 mm (mean of
the 30 sections; median 1.01 -> 0.15 mm, the true trajectory gives 0.13 mm).

Pure numpy, no I/O: :func:`fit_axis_anchor` gives an :class:`AxisAnchor` (the correction as a
function of chainage); :func:`mapping.ring_map.shift_ply` applies it to a written ring map.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeodo.core.errors import PipeodoError


class AxisAnchorError(PipeodoError):
    """Axis-anchor input is unusable (shapes, non-finite values, bad parameters)."""


@dataclass(frozen=True, slots=True)
class AnchorParams:
    """half_width_m: chainage half-width of the local-linear axis fit (tricube support).
    grid_m: spacing of the fit's evaluation grid (the correction is linear in between).
    min_rings: a piece with fewer rings is left as registered.
    max_gap_m: a stretch longer than this without rings (fog, laser lost) splits a piece.
    max_step_m: a step across the pipe of the ring centre relative to the body, between two
        adjacent ``jump_window_m`` windows, above this is a step of the axis (a joint offset):
        the pieces on either side are fitted apart and the step stays in the map.
    jump_step_m: a step of the ring centres in W above this with no such step relative to the
        body is a jump of the trajectory (an estimate correcting itself at a stop: 0.25 m in
        5 s on the gas main with IMU + CAN); the piece after it is moved to continue the axis.
        Well above the estimate's own millimetre jitter, which the fit smooths.
    jump_margin_m: widening of both kinds of span; their rings are placed by interpolation."""

    half_width_m: float = 10.0
    grid_m: float = 0.05
    min_rings: int = 10
    max_gap_m: float = 5.0
    robust_iterations: int = 2
    robust_c_m: float = 0.02
    max_step_m: float = 0.002
    jump_step_m: float = 0.01
    jump_window_m: float = 0.25
    jump_margin_m: float = 0.1

    def __post_init__(self) -> None:
        for name in ("half_width_m", "grid_m", "max_gap_m", "robust_c_m", "max_step_m", "jump_step_m", "jump_window_m"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise AxisAnchorError(f"AnchorParams.{name}: expected a positive number of metres, got {v}")
        if self.min_rings < 3 or self.robust_iterations < 0:
            raise AxisAnchorError(
                "AnchorParams: min_rings >= 3 and robust_iterations >= 0 (got "
                f"{self.min_rings}, {self.robust_iterations})"
            )


@dataclass(frozen=True, eq=False)
class AxisAnchor:
    """The lateral correction delta(s) to add to a ring (or a map point) at chainage s.

    chainage_m: (G,) increasing knots; delta_W: (G, 3) metres in W; linear in between, the end
    values held beyond the ends. ``pieces``: axis fits made (straight pieces; pieces joined across
    a trajectory jump share one); ``rings_moved``: rings that
    got a correction; ``rms_m`` / ``max_m``: size of the corrections over those rings."""

    chainage_m: np.ndarray
    delta_W: np.ndarray
    pieces: int
    rings_moved: int
    rms_m: float
    max_m: float

    def at(self, chainage_m) -> np.ndarray:
        s = np.asarray(chainage_m, dtype=np.float64).reshape(-1)
        if self.chainage_m.size == 0:
            return np.zeros((s.size, 3))
        return _interp3(s, self.chainage_m, self.delta_W)

    def summary(self) -> dict:
        return {
            "pieces": self.pieces,
            "rings_moved": self.rings_moved,
            "rms_correction_mm": self.rms_m * 1e3,
            "max_correction_mm": self.max_m * 1e3,
        }


def _local_linear(s: np.ndarray, c: np.ndarray, w_robust: np.ndarray, grid: np.ndarray, h: float) -> np.ndarray:
    """(G, 3) local-linear fit of c(s) at the grid points (tricube kernel of half-width h)."""
    out = np.empty((grid.size, 3))
    lo = np.searchsorted(s, grid - h, side="left")
    hi = np.searchsorted(s, grid + h, side="right")
    for g, (a, b) in enumerate(zip(lo, hi)):
        ds = s[a:b] - grid[g]
        w = (1.0 - np.minimum(np.abs(ds) / h, 1.0) ** 3) ** 3 * w_robust[a:b]
        sw, swd, swdd = w.sum(), w @ ds, w @ (ds * ds)
        wc = w @ c[a:b]
        det = sw * swdd - swd * swd
        if sw <= 0:
            out[g] = np.nan
        elif det <= 1e-12 * max(sw * swdd, 1e-300):  # all rings at one chainage (a stop): the mean
            out[g] = wc / sw
        else:
            out[g] = (swdd * wc - swd * ((w * ds) @ c[a:b])) / det
    return out


def _lateral_steps(
    s: np.ndarray, v: np.ndarray, ax: np.ndarray, w: float, grid: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(grid points kept, (G, 3) step across the pipe of the mean of v over [g, g + w) minus the
    mean over [g - w, g)) for the grid points with rings on both sides."""
    cs = np.vstack([np.zeros(3), np.cumsum(v, axis=0)])
    i0, i1, i2 = (np.searchsorted(s, grid + k * w, side="left") for k in (-1, 0, 1))
    n_l, n_r = i1 - i0, i2 - i1
    ok = (n_l > 0) & (n_r > 0)
    i0, i1, i2, n_l, n_r = i0[ok], i1[ok], i2[ok], n_l[ok], n_r[ok]
    d = (cs[i2] - cs[i1]) / n_r[:, None] - (cs[i1] - cs[i0]) / n_l[:, None]
    a = ax[np.minimum(i1, s.size - 1)]
    return grid[ok], d - np.sum(d * a, axis=1, keepdims=True) * a


def _step_spans(
    s: np.ndarray, c: np.ndarray, q: np.ndarray | None, ax: np.ndarray, params: AnchorParams
) -> list[tuple[float, float, str]]:
    """Spans (lo, hi, kind) of steps across the pipe between adjacent ``jump_window_m`` windows,
    widened by ``jump_margin_m`` and merged:

    * "step": the axis itself steps (a joint offset): the ring centre relative to the body,
      q = centre - body position, steps by more than ``max_step_m``. q is what the laser measures
      against the body, so the estimate's own jitter does not enter it;
    * "jump": the ring centre in W steps by more than ``jump_step_m`` but q by less than half of
      that: the *trajectory* jumped (a filter correcting itself at a stop or after wheel slip).

    Without q, a step of the centres above ``jump_step_m`` is taken as a step of the axis."""
    w = params.jump_window_m
    if s.size < 4 or s[-1] - s[0] < 2 * w:
        return []
    g, dc = _lateral_steps(s, c, ax, w, np.arange(s[0] + w, s[-1] - w, params.grid_m))
    size_c = np.linalg.norm(dc, axis=1)
    if q is None:
        kind = np.where(size_c > params.jump_step_m, 2, 0)
    else:
        size_q = np.linalg.norm(_lateral_steps(s, q, ax, w, g)[1], axis=1)
        kind = np.where(
            size_q > params.max_step_m, 2, np.where((size_c > params.jump_step_m) & (size_q < 0.5 * size_c), 1, 0)
        )
    out: list[list] = []
    for k in np.flatnonzero(kind):
        lo, hi = g[k] - w - params.jump_margin_m, g[k] + w + params.jump_margin_m
        if out and lo <= out[-1][1]:
            out[-1][1] = max(out[-1][1], hi)
            out[-1][2] = max(out[-1][2], int(kind[k]))
        else:
            out.append([lo, hi, int(kind[k])])
    return [(float(lo), float(hi), "step" if k == 2 else "jump") for lo, hi, k in out]


def _lateral(d: np.ndarray, ax: np.ndarray) -> np.ndarray:
    return d - np.sum(d * ax, axis=-1, keepdims=True) * ax


def _fit_piece(sp: np.ndarray, cp: np.ndarray, ap: np.ndarray, params: AnchorParams) -> tuple[np.ndarray, np.ndarray]:
    """(grid, (G, 3) robust local-linear axis fit) of one straight piece."""
    grid = np.arange(sp[0], sp[-1] + params.grid_m, params.grid_m)
    w_rob = np.ones(sp.size)
    for it in range(params.robust_iterations + 1):
        fit = _local_linear(sp, cp, w_rob, grid, params.half_width_m)
        good = np.isfinite(fit).all(axis=1)
        grid, fit = grid[good], fit[good]
        if it == params.robust_iterations:
            break
        d = _lateral(_interp3(sp, grid, fit) - cp, ap)
        u = np.linalg.norm(d, axis=1) / params.robust_c_m
        w_rob = np.where(u < 1.0, (1.0 - u * u) ** 2, 0.0)
        if not w_rob.any():
            break
    return grid, fit


def _interp3(x: np.ndarray, xp: np.ndarray, fp: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(x, xp, fp[:, k]) for k in range(3)], axis=1)


def _extrapolate(grid: np.ndarray, fit: np.ndarray, x: float, end: bool, span_m: float = 1.0) -> np.ndarray:
    """The fit continued as a straight line from its first (end=False) or last metre to x."""
    if grid.size < 2:
        return fit[-1 if end else 0].copy()
    n = grid.size
    if end:
        j0, j1 = min(int(np.searchsorted(grid, grid[-1] - span_m)), n - 2), n - 1
    else:
        j0, j1 = 0, max(min(int(np.searchsorted(grid, grid[0] + span_m)), n - 1), 1)
    slope = (fit[j1] - fit[j0]) / max(grid[j1] - grid[j0], 1e-9)
    ref = grid.size - 1 if end else 0
    return fit[ref] + slope * (x - grid[ref])


def fit_axis_anchor(
    chainage_m, centre_W, axis_W, body_W=None, breaks_m=(), skip_spans_m=(), params: AnchorParams = AnchorParams()
) -> AxisAnchor:
    """Fit the correction from M rings: chainage (M,), centre in W (M, 3), unit pipe axis in W
    (M, 3), body position at the ring time in W (M, 3) or None. ``breaks_m``: chainages where the
    axis steps (confirmed dislocations); ``skip_spans_m``: (start, end) chainage spans left to
    interpolation (elbows). Steps of the ring centres the fit finds itself are breaks too, unless
    ``body_W`` shows the trajectory jumped there: then the pieces after it are moved to continue
    the axis before it (the map stays continuous where the estimate corrected itself)."""
    s, c, ax, q = _sorted_rings(chainage_m, centre_W, axis_W, body_W)
    seps = _separators(s, c, q, ax, breaks_m, skip_spans_m, params)
    in_span = np.zeros(s.size, dtype=bool)
    for _, lo, hi in seps:
        in_span |= (s >= lo) & (s <= hi)
    cuts = np.array(sorted({x for _, lo, hi in seps for x in (lo, hi)}))
    piece = np.searchsorted(cuts, s, side="right") if cuts.size else np.zeros(s.size, dtype=np.int64)
    pieces, n_groups = _group_pieces(s, c, ax, piece, in_span, seps, params)
    delta, moved = _group_corrections(s, c, ax, in_span, pieces, params)
    if not moved.any():
        return AxisAnchor(np.zeros(0), np.zeros((0, 3)), 0, 0, 0.0, 0.0)
    # the correction as a function of chainage: mean per grid cell of the moved rings (a stop puts
    # many rings at one chainage); a cell never straddles a cut, so steps stay steps; rings in
    # elbows and at axis steps get what the knots around them give
    sm, dm = s[moved], delta[moved]
    cell = np.floor((sm - sm[0]) / params.grid_m).astype(np.int64)
    key = cell * (piece.max() + 1) + piece[moved]
    _, inv = np.unique(key, return_inverse=True)
    n = np.bincount(inv)
    knot_s = np.bincount(inv, weights=sm) / n
    knot_d = np.stack([np.bincount(inv, weights=dm[:, k]) / n for k in range(3)], axis=1)
    o = np.argsort(knot_s, kind="stable")
    norms = np.linalg.norm(dm, axis=1)
    return AxisAnchor(
        knot_s[o], knot_d[o], n_groups, int(moved.sum()), float(np.sqrt(np.mean(norms**2))), float(norms.max())
    )


def _sorted_rings(chainage_m, centre_W, axis_W, body_W):
    """The finite rings sorted by chainage: (s, centre, unit axis, centre - body or None)."""
    s = np.asarray(chainage_m, dtype=np.float64).reshape(-1)
    c = np.asarray(centre_W, dtype=np.float64)
    ax = np.asarray(axis_W, dtype=np.float64)
    M = s.size
    b = None if body_W is None else np.asarray(body_W, dtype=np.float64)
    if c.shape != (M, 3) or ax.shape != (M, 3) or (b is not None and b.shape != (M, 3)):
        raise AxisAnchorError(
            "fit_axis_anchor: expected chainage (M,), centre_W, axis_W and body_W "
            f"(M, 3); got {s.shape}, {c.shape}, {ax.shape}, "
            f"{None if b is None else b.shape}"
        )
    ok = (
        np.isfinite(s)
        & np.isfinite(c).all(axis=1)
        & np.isfinite(ax).all(axis=1)
        & (np.isfinite(b).all(axis=1) if b is not None else True)
    )
    order = np.argsort(s[ok], kind="stable")
    s, c, ax = s[ok][order], c[ok][order], ax[ok][order]
    q = None if b is None else c - b[ok][order]
    ax = ax / np.maximum(np.linalg.norm(ax, axis=1, keepdims=True), 1e-12)
    return s, c, ax, q


def _separators(s, c, q, ax, breaks_m, skip_spans_m, params: AnchorParams) -> list[tuple[str, float, float]]:
    """Spans between straight pieces: ("elbow" | "step" | "jump" | "break" | "gap", lo, hi)."""
    seps = [("elbow", float(min(x, y)), float(max(x, y))) for x, y in skip_spans_m]
    seps += [(kind, lo, hi) for lo, hi, kind in _step_spans(s, c, q, ax, params)]
    seps += [("break", float(x), float(x)) for x in breaks_m if np.isfinite(x)]
    if s.size > 1:
        for i in np.flatnonzero(np.diff(s) > params.max_gap_m):
            seps.append(("gap", float(s[i]) + 1e-9, float(s[i + 1]) - 1e-9))
    return seps


def _group_pieces(s, c, ax, piece, in_span, seps, params: AnchorParams):
    """Pass 1: each piece on its own; a piece separated from the one before only by trajectory
    jumps joins its group, moved across the pipe by the jump (its own fit carried to the previous
    one's across the jump span). Returns ([(ring indices, group, offset (3,))], number of groups)."""
    pieces = []
    prev = None  # (last s, grid, fit in the group's frame)
    offset = np.zeros(3)
    group = -1
    for p in np.unique(piece[~in_span]):
        m = np.flatnonzero((piece == p) & ~in_span)
        if m.size < params.min_rings:
            continue
        grid, fit = _fit_piece(s[m], c[m], ax[m], params)
        joined = False
        if prev is not None:
            lo, hi = prev[0], s[m[0]]
            between = [kind for kind, a0, b0 in seps if b0 >= lo and a0 <= hi]
            if between and all(k == "jump" for k in between):
                x = 0.5 * (lo + hi)
                d = _extrapolate(prev[1], prev[2], x, True) - (_extrapolate(grid, fit, x, False) + offset)
                offset = offset + _lateral(d, ax[m[0]])
                joined = True
        if not joined:
            group += 1
        pieces.append((m, group, offset.copy()))
        prev = (s[m[-1]], grid, fit + offset)
    return pieces, group + 1


def _group_corrections(s, c, ax, in_span, pieces, params: AnchorParams) -> tuple[np.ndarray, np.ndarray]:
    """Pass 2: one fit per group over its pieces' centres moved by their offsets, so a short piece
    between two jumps is fitted with its neighbours; the jump spans' rings go onto that axis.
    Returns (lateral correction (M, 3), which rings got one (M,))."""
    delta = np.zeros((s.size, 3))
    moved = np.zeros(s.size, dtype=bool)
    for gid in sorted({gp for _, gp, _ in pieces}):
        members = [(m, o) for m, gp, o in pieces if gp == gid]
        idx = np.concatenate([m for m, _ in members])
        c_g = np.concatenate([c[m] + o for m, o in members])
        grid, fit = _fit_piece(s[idx], c_g, ax[idx], params)
        delta[idx] = _lateral(_interp3(s[idx], grid, fit) - c[idx], ax[idx])
        moved[idx] = True
        if len(members) > 1:
            lo, hi = s[members[0][0][0]], s[members[-1][0][-1]]
            js = np.flatnonzero(in_span & (s > lo) & (s < hi) & ~moved)
            delta[js] = _lateral(_interp3(s[js], grid, fit) - c[js], ax[js])
            moved[js] = True
    return delta, moved
