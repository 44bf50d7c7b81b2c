"""Axis-anchored ring registration: wander out, joint steps and pipe shape kept, trajectory jumps out."""

import numpy as np
import pytest

from mapping.axis_anchor import AnchorParams, AxisAnchorError, fit_axis_anchor
from mapping.ring_map import RingMapError, RingMapWriter, read_ply, shift_ply

AXIS = np.array([1.0, 0.0, 0.0])
Q_B = np.array([0.25, 0.0, 0.03])  # ring centre relative to the body: laser 0.25 m ahead, axis 30 mm up


def _run(length_m=60.0, step_m=0.025):
    s = np.arange(0.0, length_m, step_m)
    return s, np.tile(AXIS, (s.size, 1))


def _wander(s):
    """The estimate's error across the pipe: millimetres over metres (y and z)."""
    return np.stack(
        [np.zeros_like(s), 3e-3 * np.sin(2 * np.pi * s / 6.5), 2e-3 * np.sin(2 * np.pi * s / 9.0 + 1.0)], axis=1
    )


def _corrected(s, c, ax, body, **kw):
    an = fit_axis_anchor(s, c, ax, body, **kw)
    return c + an.at(s), an


def test_wander_goes_and_a_sag_keeps_its_shape():
    s, ax = _run()
    kappa = 1e-4  # a 10 km radius sag: 45 mm over the 60 m run
    a = np.stack([s, np.zeros_like(s), 0.5 * kappa * (s - 30.0) ** 2], axis=1)
    c = a + _wander(s)
    body = c - Q_B
    out, an = _corrected(s, c, ax, body)
    def worst_in_a_section(err):
        """Largest residual of err about a straight line fitted per 12-ft pipe section (what a
        rigid registration of each section cannot take out), over the inner 40 m."""
        worst = 0.0
        for a0 in np.arange(10.0, 50.0 - 3.6576, 3.6576):
            m = (s >= a0) & (s < a0 + 3.6576)
            A = np.stack([np.ones(m.sum()), s[m]], axis=1)
            res = err[m] - A @ np.linalg.lstsq(A, err[m], rcond=None)[0]
            worst = max(worst, float(np.abs(res).max()))
        return worst

    assert worst_in_a_section((c - a)[:, 1:]) > 1e-3  # there was wander to take out
    assert worst_in_a_section((out - a)[:, 1:]) < 1e-4  # 0.1 mm (the map budget: 0.5 mm)
    # what is left over longer distances: an offset (the local-linear fit's curvature bias for the
    # sag) and a slow ripple of the 9-m wave, a fraction of a millimetre
    inner = (s > 10) & (s < 50)
    assert np.abs((out - a)[inner, 1:]).max() < 1.5e-3
    # corrections are across the pipe only
    np.testing.assert_allclose(an.at(s)[:, 0], 0.0, atol=1e-12)
    assert an.rings_moved == s.size and an.pieces == 1


def test_a_joint_offset_stays_and_a_trajectory_jump_goes():
    s, ax = _run()
    a = np.stack([s, np.zeros_like(s), np.zeros_like(s)], axis=1)
    a[s >= 20.0, 1] += 5e-3  # the next pipe section sits 5 mm to the side (joint offset)
    jump = np.where(s >= 40.0, 0.04, 0.0)  # the estimate corrects itself by 40 mm at 40 m
    e = _wander(s) * 0.3
    e[:, 2] += jump
    c = a + e
    body = np.stack([s, np.zeros_like(s), np.zeros_like(s)], axis=1) - Q_B + e  # the body does not step at the joint
    out, an = _corrected(s, c, ax, body)

    def step_at(x, k):
        left, right = (s > x - 1.5) & (s < x - 0.7), (s > x + 0.7) & (s < x + 1.5)
        return out[right, k].mean() - out[left, k].mean()

    # the joint offset is in the map (to the fits' end effects: a local-linear fit has a one-sided
    # window at a piece end, so the wander is taken out less well there)
    assert step_at(20.0, 1) == pytest.approx(5e-3, abs=1e-3)
    assert abs(step_at(40.0, 2)) < 5e-4  # the 40-mm trajectory jump is not (0.5 mm left)
    # the same data without body positions: the jump cannot be told from an axis step and stays
    out2, _ = _corrected(s, c, ax, None)
    left, right = (s > 38.5) & (s < 39.3), (s > 40.7) & (s < 41.5)
    assert out2[right, 2].mean() - out2[left, 2].mean() == pytest.approx(0.04, abs=1e-3)


def test_elbow_spans_and_breaks_are_not_fitted_across():
    s, ax = _run(30.0)
    a = np.stack([s, np.zeros_like(s), np.zeros_like(s)], axis=1)
    a[(s > 14.0) & (s < 16.0), 1] += 0.02  # whatever the rings show inside the span stays theirs
    c = a + _wander(s)
    out, an = _corrected(s, c, ax, c - Q_B, skip_spans_m=[(14.0, 16.0)], breaks_m=[22.0])
    inside = (s > 14.2) & (s < 15.8)
    assert np.abs(out[inside, 1] - a[inside, 1]).min() < 5e-3 and out[inside, 1].mean() > 0.015
    assert an.pieces == 3


def test_bad_input_is_refused_with_the_shapes():
    s, ax = _run(5.0)
    with pytest.raises(AxisAnchorError, match="expected chainage"):
        fit_axis_anchor(s, np.zeros((3, 3)), ax)
    with pytest.raises(AxisAnchorError, match="half_width_m"):
        AnchorParams(half_width_m=0.0)
    # non-finite rings are ignored, too few rings leave the map as it is
    c = np.tile([0.0, 0.0, 0.0], (s.size, 1)) + np.stack([s, 0 * s, 0 * s], 1)
    c[3] = np.nan
    an = fit_axis_anchor(s[:5], c[:5], ax[:5])
    assert an.rings_moved == 0 and np.all(an.at([1.0, 2.0]) == 0.0)


def test_shift_ply_moves_vertices_by_chainage_in_place(tmp_path):
    path = tmp_path / "m.ply"
    with RingMapWriter(path, voxel_m=0.01) as w:
        for k in range(50):
            th = np.linspace(0, 2 * np.pi, 36, endpoint=False)
            pts = np.stack([np.full_like(th, 0.02 * k), 0.15 * np.cos(th), 0.15 * np.sin(th)], axis=1)
            w.add(pts, 0.02 * k)
    before = read_ply(path)
    n = shift_ply(path, lambda ch: np.stack([0 * ch, 0 * ch, 1e-3 * ch], axis=1), chunk=100)
    after = read_ply(path)
    assert n == before.size
    np.testing.assert_allclose(after["z"], before["z"] + 1e-3 * before["chainage"], atol=1e-6)
    np.testing.assert_array_equal(after["x"], before["x"])
    with pytest.raises(RingMapError, match="shift_at returned"):
        shift_ply(path, lambda ch: np.zeros((1, 3)))
