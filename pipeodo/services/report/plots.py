"""PNG plots for the field report (matplotlib, Agg canvas, imported lazily; no pyplot state).

Every plot has axes with units, a legend where there is more than one thing drawn, chainage in
metres with a secondary axis in feet, and returns the path of the PNG written (or ``None`` when
there is nothing to draw: the report then says what is missing).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from pipeodo.core.units import M_PER_FT, MM_PER_IN

logger = logging.getLogger(__name__)

_DPI = 110


def _figure(w_in: float, h_in: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w_in, h_in), dpi=_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _feet_axis(ax) -> None:
    sec = ax.secondary_xaxis("top", functions=(lambda m: m / M_PER_FT, lambda ft: ft * M_PER_FT))
    sec.set_xlabel("chainage [ft]")


def _items(items: Iterable) -> list[dict]:
    out = []
    for it in items or ():
        out.append(dict(it) if isinstance(it, dict) else it.to_dict())  # mapping.profile_types Elbow, Defect
    return out


def plot_plan_elevation(path, chainage_m, p_xyz, elbows=(), defects=(), frame: str = "local frame W") -> Path | None:
    """Plan (x-y, equal scale) and elevation (z against chainage) of the path, elbows and defects marked."""
    s = np.asarray(chainage_m, dtype=np.float64)
    p = np.asarray(p_xyz, dtype=np.float64).reshape(-1, 3)
    if s.size < 2:
        return None
    elbows, defects = _items(elbows), _items(defects)
    fig = _figure(10.0, 7.0)
    ax1, ax2 = fig.subplots(2, 1, height_ratios=[3, 2])
    ax1.plot(p[:, 0], p[:, 1], "-", color="0.2", lw=1.5, label="path")
    ax1.plot(p[0, 0], p[0, 1], "o", color="tab:green", ms=8, label="start")
    ax1.plot(p[-1, 0], p[-1, 1], "s", color="tab:red", ms=8, label="end")

    def at(ch):
        return np.array([np.interp(ch, s, p[:, i]) for i in range(3)])

    for k, e in enumerate(elbows):
        q = at(float(e["chainage_m"]))
        ax1.plot(q[0], q[1], "^", color="tab:blue", ms=10, label="elbow" if k == 0 else None)
        ax1.annotate(
            f"{float(e['angle_deg']):.0f}\N{DEGREE SIGN} @ {float(e['chainage_m']):.1f} m",
            q[:2],
            textcoords="offset points",
            xytext=(8, 6),
            fontsize=9,
        )
    for k, d in enumerate(defects):
        q = at(float(d["chainage_m"]))
        ax1.plot(q[0], q[1], "X", color="tab:orange", ms=9, label="defect" if k == 0 else None)
    ax1.set_aspect("equal", adjustable="datalim")
    ax1.set_xlabel(f"x [m] ({frame})")
    ax1.set_ylabel(f"y [m] ({frame})")
    ax1.set_title("Plan view of the path")
    ax1.grid(True, alpha=0.3)
    ax1.legend(loc="best", fontsize=9)
    ax2.plot(s, p[:, 2], "-", color="0.2", lw=1.5, label="height z")
    for k, e in enumerate(elbows):
        ax2.axvline(float(e["chainage_m"]), color="tab:blue", ls="--", lw=1, label="elbow" if k == 0 else None)
    for k, d in enumerate(defects):
        ax2.axvline(float(d["chainage_m"]), color="tab:orange", ls=":", lw=1.2, label="defect" if k == 0 else None)
    ax2.set_xlabel("chainage [m]")
    ax2.set_ylabel("height z [m]")
    ax2.set_title("Elevation along the path")
    ax2.grid(True, alpha=0.3)
    ax2.legend(loc="best", fontsize=9)
    _feet_axis(ax2)
    fig.savefig(path)
    return Path(path)


def plot_diameter_oor(
    path,
    chainage_m,
    diameter_mm,
    nominal_diameter_mm: float | None,
    ovality_pct=None,
    oor_max_pct=None,
    defects=(),
    tolerance_mm: float = MM_PER_IN,
    blind_spans=(),
) -> Path | None:
    """Mean diameter against chainage with the nominal and its tolerance band; ovality and OOR below.
    ``blind_spans``: (start_m, end_m, label) stretches without measurement (fog, lost laser), shaded."""
    s = np.asarray(chainage_m, dtype=np.float64)
    if s.size == 0:
        return None
    d = np.asarray(diameter_mm, dtype=np.float64)
    defects = _items(defects)
    fig = _figure(10.0, 6.5)
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    ax1.plot(s, d, ".", ms=3, color="tab:blue", label="measured mean diameter", zorder=3)
    fin = d[np.isfinite(d)]
    lo, hi = (float(fin.min()), float(fin.max())) if fin.size else (np.nan, np.nan)
    if nominal_diameter_mm:
        ax1.axhline(
            nominal_diameter_mm,
            color="k",
            lw=1.0,
            ls="--",
            label=f"nominal {nominal_diameter_mm:.1f} mm ({nominal_diameter_mm / 25.4:.1f} in)",
            zorder=2,
        )
        ax1.axhspan(
            nominal_diameter_mm - tolerance_mm,
            nominal_diameter_mm + tolerance_mm,
            color="0.9",
            label=f"records +- {tolerance_mm:.1f} mm",
            zorder=1,
        )
        lo, hi = np.nanmin([lo, nominal_diameter_mm]), np.nanmax([hi, nominal_diameter_mm])
    if np.isfinite(lo) and np.isfinite(hi):
        pad = max(0.15 * (hi - lo), 3.0)
        ax1.set_ylim(lo - pad, hi + pad)
    for k, df in enumerate(defects):
        ax1.axvline(float(df["chainage_m"]), color="tab:orange", ls=":", lw=1.2, label="defect" if k == 0 else None)
    seen = set()
    for a, b, label in blind_spans:
        for ax in (ax1, ax2):
            colour = "tab:olive" if "fog" in label else "tab:purple"
            ax.axvspan(
                float(a),
                float(b),
                color=colour,
                alpha=0.15,
                lw=0,
                zorder=0,
                label=label if (ax is ax1 and label not in seen) else None,
            )
        seen.add(label)
    ax1.set_ylabel("diameter [mm]")
    ax1.set_title("Diameter along the pipe")
    ax1.grid(True, alpha=0.3)
    ax1.legend(loc="best", fontsize=9)
    _feet_axis(ax1)
    drew = False
    if ovality_pct is not None:
        ax2.plot(
            s,
            np.asarray(ovality_pct, float),
            ".",
            ms=3,
            color="tab:purple",
            label="ovality (Dmax - Dmin) / D_nom",
            zorder=3,
        )
        drew = True
    if oor_max_pct is not None:
        ax2.plot(
            s,
            np.asarray(oor_max_pct, float),
            "x",
            ms=3,
            color="tab:red",
            alpha=0.5,
            label="max |OOR| per ring (% of R_nom)",
            zorder=2,
        )
        drew = True
    ax2.set_xlabel("chainage [m]")
    ax2.set_ylabel("percent of nominal [%]")
    ax2.set_title("Out-of-roundness")
    ax2.grid(True, alpha=0.3)
    if drew:
        ax2.legend(loc="best", fontsize=9)
    fig.savefig(path)
    return Path(path)


def plot_oor_heatmap(
    path, chainage_m, angle_deg, oor_grid_pct, defects=(), max_columns: int = 1500, fill_m: float = 0.06
) -> Path | None:
    """Unrolled pipe: OOR (percent of nominal radius) over chainage (x) and clock position (y).

    The rings are binned on a uniform chainage grid (at most ``max_columns`` columns) keeping, per
    bin and sector, the value of largest magnitude, so a short dent or bump stays visible; empty
    bins stay blank; defects with an angle are circled."""
    s = np.asarray(chainage_m, dtype=np.float64)
    g = np.asarray(oor_grid_pct, dtype=np.float64)
    a = np.asarray(angle_deg, dtype=np.float64)
    if s.size < 2 or g.size == 0:
        return None
    order = np.argsort(s, kind="stable")
    s, g = s[order], g[order]
    # always on a uniform chainage grid (rings are not evenly spaced: acceleration, stops); at most
    # max_columns columns, no finer than the median ring spacing
    ds = np.diff(s)
    ds = float(np.median(ds[ds > 0])) if np.any(ds > 0) else 1.0
    n_cols = int(min(max_columns, max(2, np.ceil((s[-1] - s[0]) / ds))))
    edges = np.linspace(s[0], s[-1], n_cols + 1)
    idx = np.clip(np.searchsorted(edges, s, side="right") - 1, 0, n_cols - 1)
    mag = np.where(np.isfinite(g), np.abs(g), -1.0)
    # per bin and sector the row of largest |OOR|: sort rows by (bin, magnitude), take the last
    out = np.full((n_cols, g.shape[1]), np.nan)
    for k in range(g.shape[1]):  # per sector (<= a few hundred), vectorised over rows
        o = np.lexsort((mag[:, k], idx))
        last = np.r_[idx[o][1:] != idx[o][:-1], True]
        out[idx[o][last], k] = g[o[last], k]
    s, g = 0.5 * (edges[:-1] + edges[1:]), out
    # rings are denser where the check refined (full rate around defects) than elsewhere (every
    # 4th frame): an empty bin shorter than ``fill_m`` of chainage takes the ring before it, so the
    # coarse stretches do not show as stripes; longer gaps (fog, lost laser) stay blank
    have = np.isfinite(g).any(axis=1)
    if have.any():
        col = np.where(have, np.arange(n_cols), -1)
        prev = np.maximum.accumulate(col)
        gap_m = (np.arange(n_cols) - prev) * (edges[1] - edges[0])
        fill = ~have & (prev >= 0) & (gap_m <= fill_m)
        g[fill] = g[prev[fill]]
    finite = g[np.isfinite(g)]
    # colour range: the bulk of the wall (99.9th percentile) unless local extremes are far beyond
    # it, then up to 5x that, so a dent stands out darker than the ovality
    p999 = float(np.percentile(np.abs(finite), 99.9)) if finite.size else 1.0
    lim = max(min(float(np.abs(finite).max()) if finite.size else 1.0, 5.0 * p999), p999, 0.5)
    fig = _figure(11.0, 4.5)
    ax = fig.subplots()
    step = float(np.median(np.diff(a))) if a.size > 1 else 360.0
    im = ax.imshow(
        g.T,
        aspect="auto",
        origin="lower",
        cmap="RdBu_r",
        vmin=-lim,
        vmax=lim,
        extent=(s[0], s[-1], a[0] - 0.5 * step, a[-1] + 0.5 * step),
        interpolation="nearest",
    )
    labelled = set()
    for d in _items(defects):
        if d.get("angle_deg") is not None and d.get("kind") != "dislocation":
            lab = None if "local" in labelled else "dent / bump (circled)"
            labelled.add("local")
            ax.plot(float(d["chainage_m"]), float(d["angle_deg"]), "o", mfc="none", mec="k", ms=14, mew=1.5, label=lab)
        else:
            lab = None if "line" in labelled else "dislocation"
            labelled.add("line")
            ax.axvline(float(d["chainage_m"]), color="k", ls=":", lw=1.2, label=lab)
    if labelled:
        ax.legend(loc="upper right", fontsize=9, framealpha=0.9)
    ax.set_yticks([0, 90, 180, 270, 360])
    ax.set_yticklabels(["12 (crown)", "3 (right)", "6 (invert)", "9 (left)", "12"])
    ax.set_xlabel("chainage [m]")
    ax.set_ylabel("clock position, looking downstream")
    ax.set_title("Unrolled pipe: out-of-roundness (red = outward, blue = inward)")
    cb = fig.colorbar(im, ax=ax)
    cb.set_label("OOR [% of nominal radius]")
    _feet_axis(ax)
    fig.savefig(path)
    return Path(path)
