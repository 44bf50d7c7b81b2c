"""Sparse Levenberg-Marquardt over the keyframe window, and the last keyframe's marginal.

Unknowns: the error vector ``dx = [keyframe 0 (15), ..., keyframe K-1 (15), scales (E), axes (4 A)]``
about the current estimate (right perturbation, :meth:`WindowState.plus`). Each iteration stacks the
whitened residuals and Jacobians of all factors into one sparse (scipy.sparse CSC) Jacobian J,
forms ``H = J^T J``, ``g = J^T r`` and solves ``(H + lambda diag(H)) dx = -g`` with a sparse LU
(SuperLU, scipy.sparse.linalg.splu; H is block tridiagonal plus the scale column, so the fill-in
is small). Robust factors (Huber, e.g. encoder increments during wheel slip) are reweighted at
every linearisation (IRLS). A step is accepted when the cost ``1/2 |r|^2`` decreases (lambda / 10), else
rejected (lambda x 10); Gauss-Newton is the limit lambda -> 0. Stops at ``max_iterations`` or
when the step or the relative cost decrease is below tolerance.

Marginal covariance of the last keyframe and the scales (``15 + E`` unknowns, in the order of
:mod:`fusion.state`), permuted last: with ``H = [[A, B], [B^T, C]]``, the Schur complement
``S = C - B^T A^-1 B`` is the information of the marginal, ``Sigma_last = S^-1`` (A is
factorised once, sparse; B has only 15 + E columns).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from fusion.window.factors import Factor, WindowState, huber_weights, make_batches
from pipeodo.core.errors import PipeodoError

log = logging.getLogger(__name__)


class SolverError(PipeodoError):
    """The window's normal equations are singular (a variable no factor constrains)."""


@dataclass(frozen=True, slots=True)
class SolveResult:
    state: WindowState
    cost_initial: float
    cost_final: float
    iterations: int
    converged: bool
    H: sp.csc_matrix  # information matrix J^T J at the solution


def linearise(batches, st: WindowState):
    """(r (M,), J (M, N) sparse CSC, cost) of all whitened factors at st (batches from make_batches).

    Robust factors (``huber``) are reweighted (IRLS: rows scaled by sqrt(weight)); cost is the
    robust cost (sum of Huber terms, 1/2 |r|^2 for plain least squares).
    """
    N = st.dim
    rs, rows, cols, vals = [], [], [], []
    m0 = 0
    total = 0.0
    for b in batches:
        r, blocks = b.evaluate(st)
        W = b.W
        n, m = r.shape
        rw = np.einsum("nij,nj->ni", W, r)
        w, c = huber_weights(rw, b.huber)
        total += float(np.sum(c))
        if b.huber is not None:
            W = W * np.sqrt(w)[:, None, None]
            rw = rw * np.sqrt(w)[:, None]
        rs.append(rw.ravel())
        base = m0 + (np.arange(n) * m)[:, None, None] + np.arange(m)[None, :, None]
        for keys, J in blocks:
            d = J.shape[2]
            off = st.offsets(keys)
            Jw = W @ J
            rows.append(np.broadcast_to(base, Jw.shape).ravel())
            cols.append(np.broadcast_to(off[:, None, None] + np.arange(d)[None, None, :], Jw.shape).ravel())
            vals.append(Jw.ravel())
        m0 += n * m
    r = np.concatenate(rs) if rs else np.zeros(0)
    if rows:
        J = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(m0, N))
        J.eliminate_zeros()
    else:
        J = sp.csc_matrix((m0, N))
    return r, J, total


def _solve(H: sp.csc_matrix, b: np.ndarray) -> np.ndarray:
    try:
        return spla.splu(H, permc_spec="COLAMD").solve(b)
    except RuntimeError as e:  # "Factor is exactly singular"
        raise SolverError(f"window normal equations: expected a non-singular information matrix "
                          f"({H.shape[0]} unknowns), got {e}") from e


def solve(
    factors: list[Factor],
    st0: WindowState,
    max_iterations: int = 10,
    lambda0: float = 1e-4,
    step_tol: float = 1e-8,
    cost_rtol: float = 1e-7,
) -> SolveResult:
    """Levenberg-Marquardt from st0; returns the solution and H = J^T J there."""
    st = st0
    batches = make_batches(factors)
    r, J, c0 = linearise(batches, st)
    c = c0
    lam = lambda0
    it = 0
    converged = False
    N = st.dim
    while it < max_iterations:
        it += 1
        H = (J.T @ J).tocsc()
        g = J.T @ r
        d = H.diagonal()
        D = sp.diags(lam * np.maximum(d, 1e-12) + 1e-12, format="csc")
        dx = _solve((H + D).tocsc(), -g)
        if not np.all(np.isfinite(dx)):
            raise SolverError(f"window step: expected a finite step over {N} unknowns, got non-finite values")
        cand = st.plus(dx)
        r_new, J_new, c_new = linearise(batches, cand)
        if c_new <= c:
            rel = (c - c_new) / max(c, 1e-300)
            st, r, J, c = cand, r_new, J_new, c_new
            lam = max(lam / 10.0, 1e-12)
            if float(np.max(np.abs(dx))) < step_tol or rel < cost_rtol:
                converged = True
                break
        else:
            lam *= 10.0
            if lam > 1e8:
                converged = True  # no descent possible any more: at a minimum to numerical precision
                break
    H = (J.T @ J).tocsc()
    log.debug("window LM: cost %.6g -> %.6g in %d iterations", c0, c, it)
    return SolveResult(st, c0, c, it, converged, H)


def marginal_covariance(H: sp.spmatrix, idx) -> np.ndarray:
    """Covariance of the unknowns idx (in that order): inverse of the Schur complement of the rest."""
    H = sp.csc_matrix(H)
    idx = np.asarray(idx)
    rest = np.setdiff1d(np.arange(H.shape[0]), idx)
    order = np.r_[rest, idx]
    Hp = H[order][:, order]
    return marginal_covariance_last(Hp, idx.shape[0])


def marginal_covariance_last(H: sp.spmatrix, n_last: int) -> np.ndarray:
    """Covariance of the last n_last unknowns: inverse of the Schur complement of the rest."""
    H = sp.csc_matrix(H)
    N = H.shape[0]
    a = N - n_last
    C = H[a:, a:].toarray()
    if a > 0:
        A = H[:a, :a].tocsc()
        B = H[:a, a:].toarray()
        S = C - B.T @ _solve(A, B)
    else:
        S = C
    S = 0.5 * (S + S.T)
    try:
        L = np.linalg.cholesky(S)
    except np.linalg.LinAlgError as e:
        raise SolverError(f"marginal of the last keyframe: expected a positive definite Schur complement "
                          f"({n_last}x{n_last}), got {e}") from e
    Li = np.linalg.solve(L, np.eye(n_last))
    return Li.T @ Li
