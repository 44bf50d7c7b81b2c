"""The shared least-squares machinery of the fits (mapping.least_squares)."""

import numpy as np
import pytest

from mapping.least_squares import FitError, check_plane_xy, gauss_newton, lsq_cov


def test_gauss_newton_solves_a_line_fit_and_counts_its_steps():
    rng = np.random.default_rng(1)
    x = np.linspace(0.0, 1.0, 50)
    y = 2.0 * x - 0.5 + 1e-3 * rng.standard_normal(x.size)
    res = gauss_newton(lambda p: p[0] * x + p[1] - y, np.zeros(2))
    ref = np.polyfit(x, y, 1)
    assert np.allclose(res.x, ref, atol=1e-9)
    assert 1 <= res.iterations <= 20
    cov, rms = lsq_cov(res, x.size, res.fun)
    assert cov.shape == (2, 2) and np.all(np.diag(cov) > 0)
    assert rms == pytest.approx(np.sqrt(np.mean(res.fun**2)))


def test_check_plane_xy_names_what_is_wrong():
    with pytest.raises(FitError, match=r"expected \(N, 2\)"):
        check_plane_xy(np.zeros((4, 3)), 3)
    with pytest.raises(FitError, match="at least 5 points"):
        check_plane_xy(np.zeros((4, 2)), 5)
    with pytest.raises(FitError, match="NaN or inf"):
        check_plane_xy(np.array([[0.0, np.nan]]), 1)


def test_the_ring_fit_module_keeps_the_names_its_callers_import():
    import mapping.circle_fit as cf
    import mapping.least_squares as ls

    assert cf.gauss_newton is ls.gauss_newton and cf.FitError is ls.FitError
