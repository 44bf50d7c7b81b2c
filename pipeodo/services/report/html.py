"""report.html from a run summary: self-contained (PNG plots embedded as base64), one page that a
tired operator at the manhole reads top-down:

1. verdict per sensor (OK / DEGRADED / FAILED / MISSING, with the reason) and what is missing;
2. distance by encoder and by estimate (m and ft);
3. diameter measured against the records, with a big banner when they disagree by more than
   the tolerance (e.g. 18 against 24 inches);
4. elbows and defects with chainage in metres and feet;
5. health intervals (fog, gaps, ...), plots, georeference and the files written.

The summary is the same dict as summary.json (keys below); every key is optional, so a log
without camera, LiDAR or GPS still renders and says what is missing::

    log, duration_s, generated_utc,
    sensors: {name: {verdict, notes: [str], rate_hz, expected_hz}},
    missing: [str],
    distance: {encoder_m, estimate_m},
    diameter_mm, nominal_diameter_mm, diameter_tolerance_mm (default 25.4),
    ovality_pct, oor_max_pct,
    elbows: [{chainage_m, angle_deg, confidence, turn}],
    defects: [{kind, chainage_m, size_mm, angle_deg, confidence, ...}],
    intervals: [{source, start_s, end_s, cause, start_chainage_m, end_chainage_m}] (chainage optional),
    georef: {...} | None, outputs: {name: path}, notes: [str]
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import math
from pathlib import Path

from pipeodo.core.units import M_PER_FT, MM_PER_IN

_VERDICTS = {
    "ok": ("OK", "#1b7f3b"),
    "good": ("OK", "#1b7f3b"),
    "warn": ("DEGRADED", "#b36b00"),
    "degraded": ("DEGRADED", "#b36b00"),
    "fail": ("FAILED", "#b00020"),
    "failed": ("FAILED", "#b00020"),
    "bad": ("FAILED", "#b00020"),
    "missing": ("MISSING", "#555555"),
}

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,Arial,sans-serif;font-size:18px;margin:1.5em auto;
  max-width:1100px;color:#111;line-height:1.4}
h1{font-size:1.8em;margin:0 0 .2em}
h2{font-size:1.35em;border-bottom:2px solid #ddd;padding-bottom:.2em;margin-top:1.4em}
table{border-collapse:collapse;margin:.5em 0;width:100%} th,td{border:1px solid #ccc;padding:.35em .6em;text-align:left}
th{background:#f2f2f2} td.num{text-align:right;font-variant-numeric:tabular-nums}
.badge{display:inline-block;color:#fff;font-weight:700;padding:.15em .6em;border-radius:.3em;min-width:6.5em;
  text-align:center}
.banner{font-size:2em;font-weight:800;color:#fff;background:#b00020;padding:.5em .7em;border-radius:.3em;margin:.6em 0}
.okbanner{font-size:1.4em;font-weight:700;color:#fff;background:#1b7f3b;padding:.4em .7em;border-radius:.3em;
  margin:.6em 0}
.missing{font-size:1.2em;font-weight:700;background:#fff3cd;border:2px solid #b36b00;padding:.5em .7em;
  border-radius:.3em}
.big{font-size:1.5em;font-weight:700} .muted{color:#666} img{max-width:100%;border:1px solid #ddd;margin:.4em 0}
"""


def _e(x) -> str:
    return html.escape(str(x), quote=True)


def _num(x, nd: int = 2, unit: str = "") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "&mdash;"
    return f"{float(x):.{nd}f}{unit}"


def _badge(verdict: str) -> str:
    label, colour = _VERDICTS.get(str(verdict).lower(), (str(verdict).upper(), "#555555"))
    return f'<span class="badge" style="background:{colour}">{_e(label)}</span>'


def diameter_mismatch(summary: dict) -> bool | None:
    """True when the measured diameter differs from the nominal by more than the tolerance."""
    d, n = summary.get("diameter_mm"), summary.get("nominal_diameter_mm")
    if d is None or n is None or not (math.isfinite(float(d)) and math.isfinite(float(n))):
        return None
    return abs(float(d) - float(n)) > float(summary.get("diameter_tolerance_mm", MM_PER_IN))


def _img(path: Path, embed: bool, out_dir: Path, alt: str) -> str:
    if embed:
        data = base64.b64encode(Path(path).read_bytes()).decode("ascii")
        return f'<img alt="{_e(alt)}" src="data:image/png;base64,{data}">'
    try:
        rel = Path(path).resolve().relative_to(out_dir.resolve())
    except ValueError:
        rel = Path(path).resolve()
    return f'<img alt="{_e(alt)}" src="{_e(rel.as_posix())}">'


def _sensors(summary: dict) -> str:
    sensors = summary.get("sensors") or {}
    missing = list(summary.get("missing") or [])
    for name, s in sensors.items():
        if str(s.get("verdict", "")).lower() == "missing" and name not in missing:
            missing.append(name)
    out = ["<h2>Sensors</h2>"]
    if missing:
        out.append(f'<div class="missing">Missing in this log: {_e(", ".join(missing))}. '
                   "The parts of the report that need them are left out.</div>")
    if sensors:
        out.append("<table><tr><th>sensor</th><th>verdict</th><th>rate</th><th>why</th></tr>")
        for name, s in sensors.items():
            rate = s.get("rate_hz")
            exp = s.get("expected_hz")
            rate_txt = _num(rate, 1, " Hz") + (f" (expected {_num(exp, 1, ' Hz')})" if exp else "")
            notes = "; ".join(str(n) for n in (s.get("notes") or []))
            out.append(f"<tr><td class='big'>{_e(name)}</td><td>{_badge(s.get('verdict', 'missing'))}</td>"
                       f"<td class='num'>{rate_txt}</td><td>{_e(notes)}</td></tr>")
        out.append("</table>")
    elif not missing:
        out.append('<p class="muted">No sensor health in this summary.</p>')
    return "\n".join(out)


def _plausibility(summary: dict) -> str:
    """The verdict on the trajectory (pipeodo.app.plausibility): a banner unless ok."""
    pl = summary.get("plausibility")
    if not pl:
        return ""
    if pl.get("status") == "ok":
        return f"<p>Trajectory plausibility: {_badge('ok')} (position {_e(pl.get('position', ''))}).</p>"
    items = "".join(f"<li>{_e(r.get('message', ''))}</li>" for r in pl.get("reasons") or [])
    return (f'<div class="banner">TRAJECTORY {_e(str(pl.get("status", "")).upper())}</div>'
            f"<h2>Plausibility</h2><ul>{items}</ul>")


def _distance(summary: dict) -> str:
    d = summary.get("distance") or {}
    enc, est, wo = d.get("encoder_m"), d.get("estimate_m"), d.get("wheel_odometry_m")
    out = ["<h2>Distance</h2><table><tr><th>source</th><th>metres</th><th>feet</th></tr>"]
    rows = [("encoder", enc)] + ([("wheel odometry", wo)] if wo is not None else []) + [("estimate (odometry)", est)]
    for label, v in rows:
        ft = None if v is None else float(v) / M_PER_FT
        out.append(
            f"<tr><td>{label}</td><td class='num big'>{_num(v, 2, ' m')}</td><td "
            f"class='num'>{_num(ft, 1, ' ft')}</td></tr>"
        )
    out.append("</table>")
    if enc and est:
        out.append(f"<p>Estimate minus encoder: {_num(float(est) - float(enc), 2, ' m')} "
                   f"({_num((float(est) - float(enc)) / float(enc) * 100.0, 2, ' %')}).</p>")
    return "\n".join(out)


def _diameter(summary: dict) -> str:
    d, n = summary.get("diameter_mm"), summary.get("nominal_diameter_mm")
    tol = float(summary.get("diameter_tolerance_mm", MM_PER_IN))
    out = ["<h2>Diameter</h2>"]
    if d is None:
        out.append('<p class="missing">No diameter measured (no laser rings in this log).</p>')
        if n is not None:
            out.append(f"<p>Records say {_num(n, 1, ' mm')} ({_num(float(n) / MM_PER_IN, 1, ' in')}).</p>")
        return "\n".join(out)
    mism = diameter_mismatch(summary)
    if mism:
        out.append(f'<div class="banner">DIAMETER MISMATCH: measured {float(d) / MM_PER_IN:.1f} in '
                   f"({float(d):.0f} mm), records say {float(n) / MM_PER_IN:.1f} in ({float(n):.0f} mm)</div>")
    elif mism is False:
        out.append(f'<div class="okbanner">Diameter matches the records: {float(d) / MM_PER_IN:.1f} in '
                   f"({float(d):.1f} mm, records {float(n):.1f} mm)</div>")
    out.append("<table><tr><th></th><th>mm</th><th>inches</th></tr>")
    out.append(
        "<tr><td>measured (median mean diameter)</td><td class='num "
        f"big'>{_num(d, 1)}</td><td "
        f"class='num'>{_num(float(d) / MM_PER_IN, 2)}</td></tr>"
    )
    if n is not None:
        out.append(
            f"<tr><td>nominal (robot TOML)</td><td class='num'>{_num(n, 1)}</td><td "
            f"class='num'>{_num(float(n) / MM_PER_IN, 2)}</td></tr>"
        )
        out.append(
            f"<tr><td>tolerance</td><td class='num'>&plusmn;{_num(tol, 1)}</td><td "
            f"class='num'>&plusmn;{_num(tol / MM_PER_IN, 2)}</td></tr>"
        )
    out.append("</table>")
    extra = []
    if summary.get("ovality_pct") is not None:
        extra.append(f"median ovality {_num(summary['ovality_pct'], 2, ' %')}")
    if summary.get("oor_max_pct") is not None:
        extra.append(f"largest |OOR| {_num(summary['oor_max_pct'], 2, ' %')} of the nominal radius")
    if extra:
        out.append(f"<p>{_e(', '.join(extra))} (API 579-1 definitions, see docs/profile.md).</p>")
    return "\n".join(out)


def _clock(deg) -> str:
    if deg is None:
        return "&mdash;"
    h = (float(deg) / 30.0) % 12.0
    hh = int(round(h)) % 12
    return f"{_num(deg, 0, '&deg;')} ({12 if hh == 0 else hh} o'clock)"


def _elbows_defects(summary: dict) -> str:
    out = ["<h2>Elbows</h2>"]
    elbows = summary.get("elbows")
    trusted = (summary.get("plausibility") or {}).get("geometry_trusted", True)
    if elbows is None and not trusted:
        out.append('<p class="missing">Elbows not reported: the trajectory is not trusted (see Plausibility).</p>')
    elif elbows is None:
        out.append('<p class="muted">No trajectory: elbows not evaluated.</p>')
    elif not elbows:
        out.append("<p>No elbows found (straight run).</p>")
    else:
        out.append(
            "<table><tr><th>#</th><th>chainage [m]</th><th>chainage "
            "[ft]</th><th>angle</th><th>turn</th><th>confidence</th></tr>"
        )
        for i, e in enumerate(elbows, 1):
            s = float(e["chainage_m"])
            out.append(
                f"<tr><td>{i}</td><td class='num big'>{_num(s, 2)}</td><td class='num'>{_num(s / M_PER_FT, 1)}</td>"
                f"<td class='num big'>{_num(e.get('angle_deg'), 1, '&deg;')}</td><td>{_e(e.get('turn', ''))}</td>"
                f"<td class='num'>{_num(e.get('confidence'), 2)}</td></tr>"
            )
        out.append("</table>")
    out.append("<h2>Defects</h2>")
    defects = summary.get("defects")
    if defects is None:
        out.append('<p class="muted">No laser rings: defects not evaluated.</p>')
    elif not defects:
        out.append("<p>No defects found.</p>")
    else:
        out.append(
            "<table><tr><th>#</th><th>kind</th><th>chainage [m]</th><th>chainage "
            "[ft]</th><th>size</th><th>position</th><th>detail</th><th>confidence</th></tr>"
        )
        for i, d in enumerate(defects, 1):
            s = float(d["chainage_m"]) if d.get("chainage_m") is not None else None
            detail = []
            if d.get("diameter_step_mm") is not None:
                detail.append(f"diameter step {float(d['diameter_step_mm']):+.1f} mm")
            if d.get("lateral_offset_mm") is not None:
                detail.append(f"lateral offset {float(d['lateral_offset_mm']):.1f} mm")
            if d.get("length_m") is not None:
                detail.append(f"length {float(d['length_m']) * 100:.0f} cm")
            if d.get("direction"):
                detail.append(str(d["direction"]))
            out.append(
                f"<tr><td>{i}</td><td class='big'>{_e(d.get('kind', '?'))}</td><td class='num big'>{_num(s, 2)}</td>"
                f"<td class='num'>{_num(None if s is None else s / M_PER_FT, 1)}</td><td class='num "
                f"big'>{_num(d.get('size_mm'), 1, ' mm')}</td>"
                f"<td>{_clock(d.get('angle_deg'))}</td><td>{_e(', '.join(detail))}</td>"
                f"<td class='num'>{_num(d.get('confidence'), 2)}</td></tr>"
            )
        out.append("</table>")
    return "\n".join(out)


def _ft(x):
    return None if x is None else x / M_PER_FT


def _intervals(summary: dict) -> str:
    iv = summary.get("intervals") or []
    if not iv:
        return ""
    out = ["<h2>Health intervals</h2><table><tr><th>source</th><th>from [s]</th><th>to [s]</th>"
           "<th>from [m]</th><th>to [m]</th><th>from [ft]</th><th>to [ft]</th><th>cause</th></tr>"]
    for r in iv:
        a, b = r.get("start_chainage_m"), r.get("end_chainage_m")
        out.append(
            f"<tr><td>{_e(r.get('source', ''))}</td><td class='num'>{_num(r.get('start_s'), 1)}</td>"
            f"<td class='num'>{_num(r.get('end_s'), 1)}</td><td "
            f"class='num'>{_num(a, 2)}</td><td class='num'>{_num(b, 2)}</td>"
            f"<td class='num'>{_num(_ft(a), 1)}</td><td "
            f"class='num'>{_num(_ft(b), 1)}</td><td>{_e(r.get('cause', ''))}</td></tr>"
        )
    out.append("</table>")
    return "\n".join(out)


def render_report(
    summary: dict, plots: dict | None, out_path, embed: bool = True, title: str = "pipeodo check"
) -> Path:
    """Write report.html. ``plots`` maps a caption to a PNG path (``None`` entries are skipped and
    listed as not available). ``embed`` puts the PNGs in the page (one self-contained file);
    otherwise they are linked relative to the page."""
    out_path = Path(out_path)
    out_dir = out_path.parent
    when = summary.get("generated_utc") or _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{_e(title)}: {_e(summary.get('log', ''))}</title><style>{_CSS}</style></head><body>",
        f"<h1>{_e(title)}</h1>",
        f"<p class='muted'>log <b>{_e(summary.get('log', '?'))}</b> &middot; "
        f"duration {_num(summary.get('duration_s'), 1, ' s')} &middot; "
        f"{_e(when)}</p>",
        _plausibility(summary),
        _sensors(summary),
        _distance(summary),
        _diameter(summary),
        _elbows_defects(summary),
        _intervals(summary),
    ]
    parts.append("<h2>Plots</h2>")
    unavailable = []
    for caption, p in (plots or {}).items():
        if p is None or not Path(p).exists():
            unavailable.append(caption)
            continue
        parts.append(f"<h3>{_e(caption)}</h3>{_img(Path(p), embed, out_dir, caption)}")
    if unavailable:
        parts.append(f"<p class='muted'>Not available (missing inputs): {_e(', '.join(unavailable))}.</p>")
    geo = summary.get("georef")
    parts.append("<h2>Georeference</h2>")
    if geo:
        parts.append(
            f"<p>W &rarr; WGS84 from {_e(geo.get('n_markers', '?'))} GPS markers: "
            f"yaw {_num(geo.get('yaw_deg'), 2, '&deg;')}, "
            f"marker misfit {_num(geo.get('residual_m'), 2, ' m')}, scale check {_num(geo.get('scale_check'), 4)}.</p>"
        )
    else:
        parts.append(
            '<p class="missing">Not georeferenced: the log needs two GPS markers (entry and one along the pipe).</p>'
        )
    outputs = summary.get("outputs") or {}
    if outputs:
        parts.append("<h2>Files</h2><ul>")
        for k, v in outputs.items():
            parts.append(f"<li>{_e(k)}: <code>{_e(v)}</code></li>")
        parts.append("</ul>")
    for n in summary.get("notes") or []:
        parts.append(f"<p class='muted'>{_e(n)}</p>")
    parts.append("</body></html>")
    out_path.write_text("\n".join(parts), encoding="utf-8")
    return out_path
