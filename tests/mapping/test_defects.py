"""Defects from geometry: the gas-main dislocation (18 mm step at 102.41 m), a 19 mm bump, clean pipes."""

import numpy as np
import pytest
from test_profile_synth import PipeSpec, make_pipe_run

from mapping.defects import (
    DefectParams,
    chainage_grid,
    cell_medians,
    detect_defects,
    detect_dislocations,
    split_scan,
)
from mapping.profile import compute_profile

D = 0.3048


def _profile(**kw):
    spec = PipeSpec(**{"start_m": 98.0, "end_m": 110.0, "elbow_at_m": None, **kw})
    run = make_pipe_run(spec)
    return compute_profile(run.rings, run.traj, D, start_chainage_m=spec.start_m)


@pytest.fixture(scope="module")
def gas_main_defects():
    # as in gas-main-500ft: the section from 102.41 m is 18 mm wider and shifted 4 mm; the bump
    # (19 mm, 50 deg wide, 8 cm long) sits 6 cm after the joint; noisy rings and poses
    return detect_defects(
        _profile(bump_at_m=102.47, pose_noise_m=1e-3, radial_noise_m=5e-4, centre_noise_m=2e-3, seed=4)
    )


def test_dislocation_at_the_right_chainage_with_its_step(gas_main_defects):
    dis = [d for d in gas_main_defects if d.kind == "dislocation"]
    assert len(dis) == 2  # both ends of the dislocated section
    first, second = sorted(dis, key=lambda d: d.chainage_m)
    assert abs(first.chainage_m - 102.41) < 0.3
    assert abs(first.diameter_step_mm - 18.0) < 2.0
    assert abs(second.chainage_m - (102.41 + 3.6576)) < 0.3
    assert abs(second.diameter_step_mm + 18.0) < 2.0
    assert abs(first.lateral_offset_mm - 4.0) < 1.5
    assert first.confidence > 0.99
    assert abs(first.chainage_ft - first.chainage_m / 0.3048) < 1e-9


def test_bump_height_position_and_length(gas_main_defects):
    bumps = [d for d in gas_main_defects if d.kind == "bump"]
    assert len(bumps) == 1
    b = bumps[0]
    assert abs(b.chainage_m - 102.47) < 0.3
    assert abs(b.size_mm - 19.0) < 3.0
    assert abs(b.angle_deg - 300.0) < 10.0
    assert 0.03 < b.length_m < 0.15
    assert b.direction == "inward"
    assert [d.kind for d in gas_main_defects].count("dent") == 0


@pytest.mark.parametrize("seed", [0, 1])
def test_no_false_defects_on_a_clean_noisy_pipe(seed):
    prof = _profile(
        step_at_m=None, bump_at_m=None, pose_noise_m=1e-3, radial_noise_m=5e-4, centre_noise_m=2e-3, seed=seed
    )
    assert detect_defects(prof) == []


def test_no_false_defects_through_an_elbow():
    spec = PipeSpec(start_m=112.0, end_m=122.0, step_at_m=None, bump_at_m=None, stop_at_m=None, pose_noise_m=5e-4)
    run = make_pipe_run(spec)
    prof = compute_profile(run.rings, run.traj, D, start_chainage_m=112.0)
    assert detect_defects(prof) == []


def test_smooth_outward_dent_is_a_dent_not_a_bump():
    # a 6 mm deep, 0.4 m long outward deformation: negative "bump height" in the generator
    prof = _profile(
        step_at_m=None, bump_at_m=104.0, bump_height_m=-0.006, bump_length_m=0.4, bump_width_deg=80.0, seed=2
    )
    found = detect_defects(prof)
    assert len(found) == 1
    d = found[0]
    assert (d.kind, d.direction) == ("dent", "outward")
    assert abs(d.size_mm - 6.0) < 1.0
    assert abs(d.chainage_m - 104.0) < 0.1


def test_pure_lateral_offset_is_a_dislocation():
    prof = _profile(bump_at_m=None, step_m=0.0, offset_m=0.006, offset_angle_deg=180.0, seed=5)
    dis = detect_dislocations(prof)
    assert len(dis) == 2
    assert abs(dis[0].chainage_m - 102.41) < 0.3
    assert abs(dis[0].lateral_offset_mm - 6.0) < 1.0
    assert abs(dis[0].angle_deg - 180.0) < 15.0
    assert abs(dis[0].diameter_step_mm) < 1.0


def test_split_scan_is_the_difference_of_side_fits():
    y = np.r_[np.zeros(50), np.ones(50)] + 0.01 * np.arange(100)  # step 1 on a slope
    d0, _, _ = split_scan(y, 10, 0)
    d1, sl, sr = split_scan(y, 10, 1)
    assert int(np.nanargmax(d1[:, 0])) == 50
    assert d1[50, 0] == pytest.approx(1.0)
    assert sl[50, 0] == pytest.approx(0.01) and sr[50, 0] == pytest.approx(0.01)
    assert d0[50, 0] == pytest.approx(1.0 + 0.01 * 10)  # order 0 sees the slope too
    assert np.isnan(d0[5, 0])


def test_chainage_grid_medians_weigh_a_stop_like_one_pass():
    s = np.r_[np.arange(0, 1, 0.01), np.full(50, 1.0), np.arange(1.01, 2, 0.01)]
    v = np.where(s >= 1.0, 1.0, 0.0)
    g = chainage_grid(s, 0.01)
    m = cell_medians(g, v)
    assert g.s_m.size == 200 and np.nanmax(m) == 1.0
    assert np.isfinite(m).sum() >= 195
    assert DefectParams().alpha == 1e-3
