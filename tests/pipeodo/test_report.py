"""Field report: renders from a small summary, its PNGs exist and open, missing inputs are said."""

import base64
import re

import numpy as np
import pytest

from pipeodo.services.report.html import diameter_mismatch, render_report
from pipeodo.services.report.plots import plot_diameter_oor, plot_oor_heatmap, plot_plan_elevation


def _summary(**kw):
    s = {
        "log": "runs/gas-main",
        "duration_s": 812.5,
        "sensors": {
            "imu": {"verdict": "ok", "rate_hz": 200.0, "expected_hz": 200.0},
            "camera": {"verdict": "degraded", "notes": ["fogged 300.0-360.0 s"]},
            "lidar": {"verdict": "ok", "rate_hz": 10.0},
            "encoders": {"verdict": "ok"},
            "gps": {"verdict": "ok"},
        },
        "distance": {"encoder_m": 150.9, "estimate_m": 150.2},
        "diameter_mm": 305.1,
        "nominal_diameter_mm": 304.8,
        "ovality_pct": 1.5,
        "elbows": [{"chainage_m": 117.04, "angle_deg": 45.2, "turn": "left", "confidence": 1.0}],
        "defects": [
            {
                "kind": "dislocation",
                "chainage_m": 102.41,
                "size_mm": 18.0,
                "diameter_step_mm": 18.0,
                "lateral_offset_mm": 4.0,
                "confidence": 1.0,
            },
            {
                "kind": "bump",
                "chainage_m": 102.47,
                "size_mm": 19.0,
                "angle_deg": 300.0,
                "length_m": 0.08,
                "confidence": 0.99,
            },
        ],
        "intervals": [{"source": "camera", "start_s": 300.0, "end_s": 360.0, "cause": "fog"}],
        "georef": {"n_markers": 2, "yaw_deg": 15.0, "residual_m": 0.0, "scale_check": 1.001},
    }
    s.update(kw)
    return s


def _synthetic_arrays():
    s = np.arange(0.5, 151.0, 0.02)
    heading = np.where(s < 117.04, 0.0, np.radians(45.0))
    p = np.cumsum(np.stack([np.cos(heading), np.sin(heading), np.full_like(s, -0.005)], 1), 0) * 0.02
    ang = (np.arange(72) + 0.5) * 5.0
    oor = 1.5 * np.cos(2 * np.radians(ang))[None] + 0.05 * np.random.default_rng(0).standard_normal((s.size, 72))
    near = np.abs(s - 102.47) < 0.04
    oor[np.ix_(near, (np.abs(ang - 300) < 25))] -= 12.0
    diam = 304.8 + np.where((s > 102.41) & (s < 106.07), 18.0, 0.0)
    return s, p, ang, oor, diam


@pytest.fixture(scope="module")
def pngs(tmp_path_factory):
    d = tmp_path_factory.mktemp("report")
    s, p, ang, oor, diam = _synthetic_arrays()
    summ = _summary()
    return d, {
        "Plan and elevation": plot_plan_elevation(d / "path.png", s, p, summ["elbows"], summ["defects"]),
        "Diameter and OOR": plot_diameter_oor(
            d / "diameter.png", s, diam, 304.8, np.full(s.size, 1.5), np.abs(oor).max(1), summ["defects"]
        ),
        "Unrolled OOR": plot_oor_heatmap(d / "oor_map.png", s, ang, oor),
    }


def test_pngs_exist_and_open(pngs):
    from matplotlib import image

    d, plots = pngs
    for p in plots.values():
        assert p.exists()
        img = image.imread(p)
        assert img.ndim == 3 and img.shape[0] > 300 and img.shape[1] > 700
        assert img[..., :3].std() > 0.05  # not a blank canvas


def test_report_renders_self_contained_with_units(pngs, tmp_path):
    d, plots = pngs
    out = render_report(_summary(), plots, tmp_path / "report.html")
    text = out.read_text()
    assert text.startswith("<!DOCTYPE html>")
    imgs = re.findall(r'src="data:image/png;base64,([^"]+)"', text)
    assert len(imgs) == 3 and base64.b64decode(imgs[0])[:8] == b"\x89PNG\r\n\x1a\n"
    # verdicts come before distance, which comes before the diameter
    assert text.index("DEGRADED") < text.index("<h2>Distance") < text.index("<h2>Diameter")
    assert "117.04" in text and "384.0" in text  # elbow chainage in m and ft
    assert "336.0" in text  # dislocation at 336 ft
    assert "MISMATCH" not in text and "matches the records" in text
    assert "10 o'clock" in text  # bump at 300 deg


def test_diameter_mismatch_banner_18_against_24_inches(tmp_path):
    summ = _summary(diameter_mm=457.2, nominal_diameter_mm=609.6)
    assert diameter_mismatch(summ) is True
    text = render_report(summ, {}, tmp_path / "r.html").read_text()
    assert 'class="banner">DIAMETER MISMATCH: measured 18.0 in' in text and "records say 24.0 in" in text


def test_missing_camera_lidar_gps_is_said_not_failed(tmp_path):
    summ = {
        "log": "runs/imu-only",
        "sensors": {
            "imu": {"verdict": "ok"},
            "encoders": {"verdict": "ok"},
            "camera": {"verdict": "missing"},
            "lidar": {"verdict": "missing"},
        },
        "missing": ["gps"],
        "distance": {"encoder_m": 20.0, "estimate_m": None},
        "nominal_diameter_mm": 304.8,
        "elbows": [],
    }
    plots = {
        "Diameter and OOR": plot_diameter_oor(tmp_path / "d.png", [], [], 304.8),
        "Unrolled OOR": plot_oor_heatmap(tmp_path / "h.png", [], [], np.zeros((0, 72))),
    }
    assert all(v is None for v in plots.values())
    text = render_report(summ, plots, tmp_path / "r.html").read_text()
    assert "Missing in this log: gps, camera, lidar" in text
    assert "No diameter measured" in text and "defects not evaluated" in text
    assert "Not available (missing inputs): Diameter and OOR, Unrolled OOR" in text
    assert "Not georeferenced" in text
    assert diameter_mismatch(summ) is None


def test_linked_images_and_escaping(pngs, tmp_path):
    d, plots = pngs
    out = render_report(_summary(log="<run&1>"), plots, d / "linked.html", embed=False)
    text = out.read_text()
    assert 'src="path.png"' in text and "&lt;run&amp;1&gt;" in text
