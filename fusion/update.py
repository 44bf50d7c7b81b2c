"""The one shared unscented update of the error state.

Every measurement model supplies a compiled residual function over all sigma points at once,
``Y[i] = z (-) h(x (+) X[i])`` (shape (2n+1, m); manifold minus where the measurement lives on
a manifold), and its noise R. The update is then model-independent:

    y     = sum_i Wm_i Y_i                       innovation (residual of the mean prediction)
    S     = sum_i Wc_i (Y_i - y)(Y_i - y)^T + R
    P_xz  = -sum_i Wc_i X_i (Y_i - y)^T          (X is zero-mean; z - h flips the sign)
    NIS   = y^T S^-1 y,  gated against chi2.ppf(gate_probability, m)
    K     = P_xz S^-1,   dx = K y,   P <- P - K S K^T   (symmetrised)

then ``x <- x (+) dx`` and the covariance is re-centred (:func:`fusion.state.reset_covariance`).
Joseph form needs an explicit H, which the unscented update does not have; instead P is
symmetrised and its diagonal checked, and a non-SPD result is projected back
(:func:`fusion.sigma_points.make_spd`), which is counted in the health stats.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numba import njit
from scipy.stats import chi2

from fusion.sigma_points import MerweWeights, make_spd, sigma_points
from fusion.state import plus_inplace, reset_covariance


@lru_cache(maxsize=64)
def gate_threshold(m: int, probability: float) -> float:
    """chi-square quantile for an m-dimensional innovation."""
    return float(chi2.ppf(probability, m))


@lru_cache(maxsize=64)
def nis_band(m: int, probability: float = 0.95) -> tuple[float, float]:
    """Two-sided band for a single NIS value of dimension m."""
    a = (1.0 - probability) / 2.0
    return float(chi2.ppf(a, m)), float(chi2.ppf(1.0 - a, m))


@njit(cache=True)
def _apply_gain(x, P, Pxz, S, Si, y, n, n_enc, n_clones, dx_out):
    """K = Pxz S^-1; x (+)= K y on the manifold; P -= K S K^T, symmetrised, reset to the new
    tangent space. Returns False when a diagonal entry is no longer positive (caller repairs)."""
    K = Pxz @ Si
    dx = K @ y
    KSK = K @ S @ K.T
    spd_ok = True
    for i in range(n):
        for j in range(n):
            P[i, j] -= KSK[i, j]
    for i in range(n):
        if not (P[i, i] > 0.0):
            spd_ok = False
        for j in range(i + 1, n):
            s = 0.5 * (P[i, j] + P[j, i])
            P[i, j] = s
            P[j, i] = s
    dx_out[:] = dx
    plus_inplace(x, dx, n_enc, n_clones)
    reset_covariance(P, dx)
    return spd_ok


@njit(cache=True)
def _innovation(X, Y, Wm, Wc, Rm):
    """Weighted mean residual y, its covariance S (+ R, symmetrised) and the cross covariance
    Pxz of the error-state sigma points X with the residuals Y (Y = z (-) h, hence the sign)."""
    N, m = Y.shape
    n = X.shape[1]
    y = np.zeros(m)
    for i in range(N):
        for a in range(m):
            y[a] += Wm[i] * Y[i, a]
    S = Rm.copy()
    Pxz = np.zeros((n, m))
    for i in range(N):
        for a in range(m):
            da = Y[i, a] - y[a]
            w = Wc[i] * da
            for b in range(m):
                S[a, b] += w * (Y[i, b] - y[b])
            for j in range(n):
                Pxz[j, a] -= w * X[i, j]
    for a in range(m):
        for b in range(a + 1, m):
            s = 0.5 * (S[a, b] + S[b, a])
            S[a, b] = s
            S[b, a] = s
    return y, S, Pxz


@njit(cache=True)
def ukf_correct(x, P, X, Y, Wm, Wc, Rm, gate, force, n_enc, n_clones, dx_out):
    """Unscented correction in place. Returns (nis, accepted, spd_ok)."""
    y, S, Pxz = _innovation(X, Y, Wm, Wc, Rm)
    n = X.shape[1]
    m = Y.shape[1]
    Si = np.linalg.inv(S)
    nis = 0.0
    for a in range(m):
        for b in range(m):
            nis += y[a] * Si[a, b] * y[b]
    if not np.isfinite(nis):
        return nis, False, True
    if nis > gate and not force:
        return nis, False, True
    spd_ok = _apply_gain(x, P, Pxz, S, Si, y, n, n_enc, n_clones, dx_out)
    return nis, True, spd_ok


@dataclass(slots=True)
class UpdateResult:
    nis: float
    accepted: bool
    dim: int
    spd_repaired: bool = False


def unscented_update(
    x: np.ndarray,
    P: np.ndarray,
    weights: MerweWeights,
    n_enc: int,
    n_clones: int,
    residual_fn,
    z: np.ndarray,
    R: np.ndarray,
    gate: float,
    params: np.ndarray,
    force: bool = False,
) -> UpdateResult:
    """Apply one measurement to (x, P) in place.

    residual_fn(x, X, z, params) -> Y (2n+1, m), compiled; gate: chi-square threshold (NIS above
    it rejects the measurement unless ``force``).
    """
    X = sigma_points(P, weights)
    Y = residual_fn(x, X, z, params)
    dx = np.empty(P.shape[0])
    nis, ok, spd_ok = ukf_correct(x, P, X, Y, weights.Wm, weights.Wc, R, gate, force, n_enc, n_clones, dx)
    repaired = False
    if ok and not spd_ok:
        P[:, :] = make_spd(P)
        repaired = True
    return UpdateResult(float(nis), bool(ok), int(Y.shape[1]), repaired)


@njit(cache=True)
def ukf_correct_blocks(x, P, X, Y, Wm, Wc, Rm, blocks, gates, n_enc, n_clones, dx_out, nis_out):
    """Joint correction of stacked measurements (columns of Y split at ``blocks``).

    The marginal NIS of each block ``y_b^T S_bb^-1 y_b`` is written to ``nis_out`` and gated
    against ``gates[b]``; only if every block passes is the joint update applied (the caller
    falls back to per-model updates otherwise). Returns (accepted, spd_ok).
    """
    y, S, Pxz = _innovation(X, Y, Wm, Wc, Rm)
    n = X.shape[1]
    ok = True
    for k in range(blocks.shape[0] - 1):
        a0, a1 = blocks[k], blocks[k + 1]
        Sb = S[a0:a1, a0:a1].copy()
        yb = y[a0:a1].copy()
        v = yb @ np.linalg.solve(Sb, yb)
        nis_out[k] = v
        if not (v <= gates[k]):
            ok = False
    if not ok:
        return False, True
    Si = np.linalg.inv(S)
    spd_ok = _apply_gain(x, P, Pxz, S, Si, y, n, n_enc, n_clones, dx_out)
    return True, spd_ok


def stacked_update(x, P, weights, n_enc, n_clones, parts, gate_probability):
    """Try one joint update of several models' measurements.

    parts: [(residual_fn, z, R, params), ...]. Returns the list of per-model NIS if the joint
    update was applied, or None (nothing changed) if any model's marginal NIS failed its gate.
    """
    X = sigma_points(P, weights)
    Ys = [fn(x, X, z, prm) for fn, z, R, prm in parts]
    dims = [Yk.shape[1] for Yk in Ys]
    m = sum(dims)
    Y = np.concatenate(Ys, axis=1)
    Rm = np.zeros((m, m))
    blocks = np.zeros(len(parts) + 1, dtype=np.int64)
    gates = np.empty(len(parts))
    a = 0
    for k, ((_fn, _z, R, _prm), d) in enumerate(zip(parts, dims)):
        Rm[a:a + d, a:a + d] = R
        a += d
        blocks[k + 1] = a
        gates[k] = gate_threshold(d, gate_probability)
    dx = np.empty(P.shape[0])
    nis = np.empty(len(parts))
    ok, spd_ok = ukf_correct_blocks(x, P, X, Y, weights.Wm, weights.Wc, Rm, blocks, gates, n_enc, n_clones, dx, nis)
    if not ok:
        return None
    if not spd_ok:
        P[:, :] = make_spd(P)
    return [float(v) for v in nis]
