"""Merwe scaled sigma points in the tangent space of the error state.

The error state is zero-mean between updates (each update injects its mean into the nominal
state and resets), so the sigma points are ``0`` and ``+-`` the columns of
``L = chol((n + lambda) P)``: an array ``X`` of shape ``(2n + 1, n)``; the nominal state is
perturbed with ``plus`` by each row. Weights are van der Merwe's scaled unscented transform
(the same as filterpy's ``MerweScaledSigmaPoints``; checked in tests/fusion).

Default ``alpha = 1, beta = 2, kappa = 0``: points at ``+-sqrt(n)`` sigma, ``W0_m = 0`` and
all covariance weights non-negative, so the predicted measurement covariance is positive
semi-definite by construction. The small-alpha choice (1e-3) gives a central weight of about
``-1/alpha^2`` and loses digits in float64 for no gain here: the models are smooth and the
errors small.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit


@dataclass(frozen=True, slots=True)
class MerweWeights:
    n: int
    alpha: float
    beta: float
    kappa: float
    lam: float
    Wm: np.ndarray
    Wc: np.ndarray

    @property
    def spread(self) -> float:
        """n + lambda: the factor of P whose Cholesky factor gives the offsets."""
        return self.n + self.lam


def merwe_weights(n: int, alpha: float = 1.0, beta: float = 2.0, kappa: float = 0.0) -> MerweWeights:
    lam = alpha * alpha * (n + kappa) - n
    c = 0.5 / (n + lam)
    Wm = np.full(2 * n + 1, c)
    Wc = np.full(2 * n + 1, c)
    Wm[0] = lam / (n + lam)
    Wc[0] = lam / (n + lam) + (1.0 - alpha * alpha + beta)
    return MerweWeights(n, alpha, beta, kappa, lam, Wm, Wc)


@njit(cache=True)
def sigma_offsets(P, spread, X):
    """Fill X (2n+1, n) with 0, +cols, -cols of chol(spread * P). Returns False if P is not SPD."""
    n = P.shape[0]
    L = np.zeros((n, n))
    # Cholesky (lower), written out so that a non-SPD P returns False instead of raising
    for j in range(n):
        s = spread * P[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not (s > 0.0):
            return False
        d = np.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, n):
            s = spread * P[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / d
    for j in range(n):
        X[0, j] = 0.0
    for i in range(n):
        for j in range(n):
            X[1 + i, j] = L[j, i]
            X[1 + n + i, j] = -L[j, i]
    return True


def make_spd(P: np.ndarray, floor: float = 1e-15) -> np.ndarray:
    """Nearest symmetric matrix with eigenvalues >= floor * max(1, trace) (used when chol fails)."""
    S = 0.5 * (P + P.T)
    w, V = np.linalg.eigh(S)
    w = np.maximum(w, floor * max(1.0, float(np.trace(S))))
    return (V * w) @ V.T


def sigma_points(P: np.ndarray, weights: MerweWeights) -> np.ndarray:
    """(2n+1, n) tangent-space sigma points of N(0, P); repairs a non-SPD P on the way."""
    n = P.shape[0]
    X = np.empty((2 * n + 1, n))
    spread = weights.n + weights.lam
    if not sigma_offsets(P, spread, X) and not sigma_offsets(make_spd(P), spread, X):
        raise np.linalg.LinAlgError("covariance is not positive definite even after repair")
    return X
