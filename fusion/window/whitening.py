"""Input checks and whitening of the window's factors: measurements as finite vectors of the right
size, covariances as square roots of their (pseudo-)informations, and the Huber weights of IRLS.

Every failure raises :class:`FactorError` (a ``PipeodoError``) naming the measurement.
"""

from __future__ import annotations

import numpy as np

from pipeodo.core.errors import PipeodoError


class FactorError(PipeodoError):
    """A factor was given a measurement or covariance of the wrong shape or value."""


def as_vector(x, n: int, what: str) -> np.ndarray:
    """x as n finite floats (any shape of n elements), else FactorError naming ``what``."""
    v = np.asarray(x, dtype=float)
    if v.size != n:
        raise FactorError(f"{what}: expected {n} values, got shape {v.shape}")
    v = v.reshape(n)
    if not np.isfinite(v).all():
        raise FactorError(f"{what}: expected finite values, got {v.tolist()}")
    return v


def as_covariance(C, m: int, what: str) -> np.ndarray:
    C = np.asarray(C, dtype=float)
    if C.shape != (m, m):
        raise FactorError(f"{what}: expected a ({m}, {m}) covariance, got {C.shape}")
    return C


def positive(x, what: str) -> float:
    if not (np.isfinite(x) and x > 0):
        raise FactorError(f"{what}: expected a finite value > 0, got {x!r}")
    return float(x)


def sqrt_information(cov, name: str = "covariance", rel_tol: float = 1e-9) -> np.ndarray:
    """(m', m) W with W^T W = pseudo-inverse of cov, rows spanning the range of cov.

    Eigenvalues below ``rel_tol * max`` are treated as no information along their direction.
    """
    C = np.asarray(cov, dtype=float)
    if C.ndim != 2 or C.shape[0] != C.shape[1]:
        raise FactorError(f"{name}: expected a square matrix, got shape {C.shape}")
    if not np.all(np.isfinite(C)):
        raise FactorError(f"{name}: expected finite values, got {C.tolist()}")
    C = 0.5 * (C + C.T)
    lam, U = np.linalg.eigh(C)
    lmax = lam[-1] if lam.size else 0.0
    if lmax <= 0.0:
        raise FactorError(f"{name}: expected a positive semi-definite matrix with at least one positive eigenvalue, "
                          f"got eigenvalues {lam.tolist()}")
    if lam[0] < -1e-9 * lmax:
        raise FactorError(f"{name}: expected positive semi-definite, got eigenvalue {lam[0]:.3g}")
    keep = lam > rel_tol * lmax
    return (U[:, keep] / np.sqrt(lam[keep])).T


def padded(W: np.ndarray) -> np.ndarray:
    """(1, m, m): the (m', m) square-root information padded with zero rows, as a batch of one."""
    out = np.zeros((1, W.shape[1], W.shape[1]))
    out[0, : W.shape[0]] = W
    return out


def huber_weights(rw: np.ndarray, k: float | None):
    """IRLS weights (n,) and robust cost terms (n,) for whitened residuals rw (n, m).

    Huber: rho(e) = e^2 / 2 for |e| <= k, k |e| - k^2 / 2 beyond; weight min(1, k / |e|).
    """
    e = np.linalg.norm(rw, axis=1)
    if k is None:
        return np.ones_like(e), 0.5 * e * e
    out = e > k
    w = np.where(out, k / np.where(out, e, 1.0), 1.0)
    return w, np.where(out, k * e - 0.5 * k * k, 0.5 * e * e)
