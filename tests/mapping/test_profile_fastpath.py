"""The fast path of ``pipeodo check``: algebraic ring fit, coarse ring-extraction scan,
coarse-to-fine defect sizing, defects in elbows, out-of-order rings, profile subsets."""

import numpy as np
import pytest
from test_profile_synth import PipeSpec, make_pipe_run

from mapping.circle_fit import fit_ring, fit_ring_fast
from mapping.defects import detect_defects, outside_elbows, refine_defects, refinement_windows
from mapping.profile import compute_profile, profile_subset
from mapping.profile_types import Defect
from mapping.ring_extract import extract_ring

D = 0.3048


def _ellipse(rng, n=600, c=(0.004, -0.003), a=0.1545, b=0.1524, ang=0.4, noise=2e-4, outliers=40):
    t = rng.uniform(0, 2 * np.pi, n)
    ca, sa = np.cos(ang), np.sin(ang)
    x, y = a * np.cos(t), b * np.sin(t)
    xy = np.column_stack([c[0] + ca * x - sa * y, c[1] + sa * x + ca * y]) + noise * rng.standard_normal((n, 2))
    xy[:outliers] = rng.uniform(-0.1, 0.1, (outliers, 2))  # water-line chords, reflections
    return xy


def test_fast_fit_agrees_with_the_geometric_fit():
    rng = np.random.default_rng(3)
    for _ in range(5):
        xy = _ellipse(rng)
        g = fit_ring(xy, rng=np.random.default_rng(0))
        f = fit_ring_fast(xy, rng=np.random.default_rng(0))
        assert np.linalg.norm(f.centre_xy - g.centre_xy) < 5e-5
        assert abs(f.diameter_m - g.diameter_m) < 5e-5
        assert abs(f.diameter_m - (0.1545 + 0.1524)) < 1e-4  # truth
        assert not f.inliers[:40].any() and f.inliers[40:].mean() > 0.97
    assert fit_ring_fast(np.zeros((5, 2))) is None  # too few points


def test_coarse_extraction_scan_gives_the_same_ring():
    rng = np.random.default_rng(1)
    h, w, cx, cy = 480, 640, 321.3, 238.7
    img = rng.integers(0, 30, (h, w, 3)).astype(np.uint8)
    vv, uu = np.mgrid[0:h, 0:w]
    r = np.hypot(uu - cx, (vv - cy) * 1.03)
    stripe = np.exp(-0.5 * ((r - 180.0) / 1.1) ** 2)
    img[..., 2] = np.clip(img[..., 2] + 200 * stripe, 0, 255).astype(np.uint8)
    full = extract_ring(img, (cx, cy))
    fast = extract_ring(img, (cx, cy), coarse_bin_step=4, coarse_step_px=2.0)
    assert full.uv.shape[0] > 700
    np.testing.assert_array_equal(full.angle_rad, fast.angle_rad)
    np.testing.assert_allclose(fast.uv, full.uv, atol=1e-9)


@pytest.fixture(scope="module")
def run():
    # rings at 30 Hz through the gas-main joint: +18 mm step at 102.41 m, 19 mm bump 8 cm long at 102.47 m
    return make_pipe_run(
        PipeSpec(start_m=100.5, end_m=104.5, stop_at_m=None, elbow_at_m=None, bump_at_m=102.47, ring_hz=30.0)
    )


def test_coarse_to_fine_sizes_the_bump_and_reads_only_the_windows(run):
    coarse_rings = run.rings[::4]
    coarse = compute_profile(coarse_rings, run.traj, D, start_chainage_m=100.5)
    found = detect_defects(coarse)
    assert {d.kind for d in found} == {"dislocation", "bump"}
    wins = refinement_windows(coarse, found)
    assert len(wins) == 1  # the step and the bump 6 cm apart: one window
    a, b = wins[0]
    t_all = np.array([r.t_ns for r in run.rings])
    inside = (t_all >= a) & (t_all <= b)
    assert 0.2 < inside.mean() < 0.6  # the full-rate pass reads a part of the run only
    extra = [r for r, k in zip(run.rings, range(len(run.rings))) if inside[k] and k % 4]
    merged = compute_profile(coarse_rings + extra[::-1], run.traj, D, start_chainage_m=100.5)  # out of order on purpose
    assert np.all(np.diff(merged.t_ns) > 0)
    fine = refine_defects(merged, found, wins)
    bump = [d for d in fine if d.kind == "bump"]
    dis = [d for d in fine if d.kind == "dislocation"]
    assert len(bump) == 1 and len(dis) == 1
    assert abs(bump[0].size_mm - 19.0) < 3.0 and abs(bump[0].chainage_m - 102.47) < 0.05
    assert abs(dis[0].diameter_step_mm - 18.0) < 2.0 and abs(dis[0].chainage_m - 102.41) < 0.05


def test_profile_subset_keeps_the_selected_rings(run):
    prof = compute_profile(run.rings[::8], run.traj, D, start_chainage_m=100.5)
    sel = prof.chainage_m > 102.0
    sub = profile_subset(prof, sel)
    assert len(sub) == int(sel.sum())
    np.testing.assert_array_equal(sub.radius_grid_m, prof.radius_grid_m[sel])
    np.testing.assert_array_equal(sub.centre_W, prof.centre_W[sel])
    np.testing.assert_array_equal(sub.sector_angle_rad, prof.sector_angle_rad)


def test_defects_inside_elbows_are_set_aside():
    ds = [Defect("dislocation", 117.03, 22.0, 1.0), Defect("dent", 117.8, 9.0, 1.0), Defect("bump", 110.0, 5.0, 1.0)]
    keep, drop = outside_elbows(ds, [{"start_m": 116.56, "end_m": 117.50}], D)
    assert [d.chainage_m for d in keep] == [110.0]
    assert [d.chainage_m for d in drop] == [117.03, 117.8]  # 117.8: within D past the bend's end
    assert outside_elbows(ds, [], D) == (ds, [])
