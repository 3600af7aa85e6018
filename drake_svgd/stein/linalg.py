"""Batched linear algebra for the solves of a step: damped least squares and metrics.

Every function works on all particles at once (arrays with a leading particle axis) and
runs its products on one BLAS thread: the matrices are small (tens to a few hundred rows),
and a threaded BLAS on a shared small machine spends more on its threads than on such a
product (the kernel's tiles are run the same way, ``kernels._single_threaded_blas``).

Damped least squares (the Levenberg-Marquardt restoration)
-------------------------------------------------------
Particle i's step for ``min |r_i + J_i p|^2 + lambda |p|^2`` is

    p = -(J^T J + lambda I)^-1 J^T r = -J^T (J J^T + lambda I)^-1 r,

solved in the smaller of the two spaces (m rows or d variables) with its Gram matrix: for
a trajectory program m is a few hundred and d a little more, and one solve with the m x m
Gram matrix is a fraction of a thin SVD of the (m, d) Jacobian. A step bound ``radius``
that the step exceeds is met by Newton's method on the secular equation
``1 / |p(lambda)| = 1 / radius`` (Moré & Sorensen) on the Gram matrix's eigen-decomposition
(its eigenvalues are the Jacobian's squared singular values), for those particles only.

Sparse Jacobians
----------------
:func:`weighted_gram` forms ``J^T diag(w) J`` for every particle from the nonzero pattern of
J (the union over particles): a collocation row touches a dozen of a trajectory's
hundreds of variables, so the products of the nonzeros are a small fraction of the dense
product. Results equal the dense product to rounding (the same terms, summed in another
order).
"""
from __future__ import annotations

from typing import NamedTuple, Optional

import numpy as np
import scipy.sparse

from .kernels import _single_threaded_blas

__all__ = ["DampedSystem", "damped_system", "damped_step", "weighted_gram", "solve_batched",
           "NEWTON_ITERATIONS", "PIVOT"]

#: Newton iterations on the secular equation: quadratic convergence from the long side.
NEWTON_ITERATIONS = 8
_TINY = np.finfo(float).tiny


class DampedSystem(NamedTuple):
    """``min |r + J p|^2 + lambda |p|^2`` for each particle, ready to be solved for any
    lambda: the Gram matrix of the smaller space and its right-hand side, or, for a particle
    whose Gram matrix is numerically rank-deficient, the SVD of its Jacobian."""

    J: np.ndarray          # (n, m, d)
    rhs: np.ndarray        # (n, k): r (row space) or J^T r (variable space)
    gram: np.ndarray       # (n, k, k): J J^T or J^T J, exact zero rows set to ``scale``
    rows: bool             # solved in the row space (m <= d)
    scale: np.ndarray      # (n,) trace of the Gram matrix: at least the largest s^2
    deficient: np.ndarray  # (n,) bool: solved by the SVD below instead
    U: np.ndarray          # (n, m, k), s (n, k), Vt (n, k, d): the deficient rows' SVD
    s: np.ndarray
    Vt: np.ndarray
    r: np.ndarray          # (n, m)

    def take(self, index) -> "DampedSystem":
        """The system of the particles ``index``."""
        return DampedSystem(*(f if isinstance(f, bool) else f[index] for f in self))


#: A Gram matrix whose Cholesky pivot falls below this times its diagonal entry is
#: numerically rank-deficient: solving with it would lose about eps / PIVOT of the step's
#: accuracy, so that particle is solved by the SVD of its Jacobian.
PIVOT = 1e-8


def damped_system(J: np.ndarray, r: np.ndarray) -> DampedSystem:
    """The damped least-squares system of residuals ``r`` (n, m), Jacobian ``J`` (n, m, d).

    A row (row space) or variable (variable space) that is exactly zero in J adds nothing
    to the step: its Gram diagonal is set to ``scale`` (its right-hand side is then the
    residual of a row with no Jacobian, or 0), so it neither counts as rank deficiency nor
    moves the step.
    """
    n, m, d = J.shape
    k = min(m, d)
    with _single_threaded_blas():
        if m <= d:
            gram = J @ np.swapaxes(J, 1, 2)
            rhs = np.array(r, dtype=float)
        else:
            gram = np.swapaxes(J, 1, 2) @ J
            rhs = np.einsum("nmd,nm->nd", J, r)
        scale = np.trace(gram, axis1=1, axis2=2)
        diagonal = gram.reshape(n, -1)[:, ::k + 1]
        empty = diagonal == 0.0
        diagonal[empty] = np.broadcast_to(np.where(scale > 0, scale, 1.0)[:, None],
                                          empty.shape)[empty]
        gram.reshape(n, -1)[:, ::k + 1] = diagonal
        deficient = _rank_deficient(gram)
        U, s, Vt = np.zeros((n, m, k)), np.zeros((n, k)), np.zeros((n, k, d))
        if deficient.any():
            U[deficient], s[deficient], Vt[deficient] = _thin_svd(J[deficient])
    return DampedSystem(J, rhs, gram, m <= d, scale, deficient, U, s, Vt,
                        np.asarray(r, dtype=float))


def _rank_deficient(gram: np.ndarray) -> np.ndarray:
    """(n,) True where the Gram matrix's Cholesky pivots fall below ``PIVOT`` times their
    diagonal (or it is not positive definite to rounding)."""
    n, k = gram.shape[:2]
    if k == 0:
        return np.zeros(n, dtype=bool)
    diagonal = gram.reshape(n, -1)[:, ::k + 1]
    try:
        L = np.linalg.cholesky(gram)
        pivots = L.reshape(n, -1)[:, ::k + 1] ** 2
        return ~np.all(pivots >= PIVOT * diagonal, axis=1)
    except np.linalg.LinAlgError:
        out = np.zeros(n, dtype=bool)
        for i in range(n):   # only after the batched call failed: find the culprits
            try:
                L = np.linalg.cholesky(gram[i])
                out[i] = not np.all(np.diag(L) ** 2 >= PIVOT * np.diag(gram[i]))
            except np.linalg.LinAlgError:
                out[i] = True
        return out


def _thin_svd(J: np.ndarray):
    """Batched thin SVD; a particle whose SVD fails gets s = 0 (no step, it stalls)."""
    try:
        return np.linalg.svd(J, full_matrices=False)
    except np.linalg.LinAlgError:
        n, m, d = J.shape
        k = min(m, d)
        U, s, Vt = np.zeros((n, m, k)), np.zeros((n, k)), np.zeros((n, k, d))
        for p in range(n):  # only after the batched call failed: find the culprit
            try:
                U[p], s[p], Vt[p] = np.linalg.svd(J[p], full_matrices=False)
            except np.linalg.LinAlgError:
                pass
        return U, s, Vt


def _secular(terms: np.ndarray, s2: np.ndarray, floor: np.ndarray, radius: np.ndarray,
             iterations: int) -> np.ndarray:
    """lambda >= floor with ``|p(lambda)| = radius`` where ``|p(lambda)|^2 = sum_k
    terms_k / (s2_k + lambda)^2``, by Newton's method on ``1 / |p| = 1 / radius`` from
    the long side (concave: the iterates rise monotonically to the root)."""
    # Each term alone bounds the root from below: sqrt(terms_k) / (s2_k + lambda) <= r.
    x = np.maximum(floor, np.max(np.sqrt(terms) / radius[:, None] - s2, axis=1,
                                 initial=-np.inf))
    for _ in range(iterations):
        den = s2 + x[:, None]
        q = terms / den ** 2
        norm = np.sqrt(np.sum(q, axis=1))
        dnorm = np.sum(q / den, axis=1) / np.maximum(norm, _TINY)    # -d|p|/d lambda
        # phi = 1/|p| - 1/radius, phi' = dnorm / |p|^2.
        x = np.maximum(x + (norm / radius - 1.0) * norm / np.maximum(dnorm, _TINY), floor)
    return x


def _solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``A^-1 b`` batched (A positive definite: checked by ``_rank_deficient``)."""
    try:
        return np.linalg.solve(A, b[..., None])[..., 0]
    except np.linalg.LinAlgError:
        return np.stack([np.linalg.lstsq(A[i], b[i], rcond=None)[0]
                         for i in range(A.shape[0])]) if A.shape[0] else b.copy()


def _step_from(system: DampedSystem, y: np.ndarray) -> np.ndarray:
    if system.rows:
        return -np.einsum("nmd,nm->nd", system.J, y)
    return -y


def _gram_step(system: DampedSystem, mu, radius, iterations: int) -> np.ndarray:
    lam = mu * system.scale + _TINY
    k = system.gram.shape[1]
    A = np.array(system.gram, dtype=float, copy=True)
    A.reshape(A.shape[0], -1)[:, ::k + 1] += lam[:, None]
    p = _step_from(system, _solve(A, system.rhs))
    long = np.sqrt(np.sum(p * p, axis=1)) > radius
    if not long.any():
        return p
    sub = system.take(long)
    s2, Q = np.linalg.eigh(sub.gram)
    s2 = np.maximum(s2, 0.0)
    c = np.einsum("nkj,nk->nj", Q, sub.rhs)
    # |p|^2 = sum_k a_k c_k^2 / (s_k^2 + lambda)^2: a_k = s_k^2 in the row space (the
    # columns of J^T Q have norms s_k), 1 in the variable space.
    terms = (s2 if sub.rows else 1.0) * c * c
    rl = radius[long]
    x = _secular(terms, s2, lam[long], rl, iterations)
    # At the root to rounding; where the iterations stopped short, scale the step in.
    length = np.sqrt(np.sum(terms / (s2 + x[:, None]) ** 2, axis=1))
    scale = np.minimum(1.0, rl / np.maximum(length, _TINY))
    p[long] = _step_from(sub, np.einsum("nkj,nj->nk", Q, c * (scale[:, None]
                                                              / (s2 + x[:, None]))))
    return p


def _svd_step(system: DampedSystem, mu, radius, iterations: int) -> np.ndarray:
    """``-V diag(s / (s^2 + lambda)) U^T r`` with ``lambda >= mu s_max^2``, no longer than
    ``radius``."""
    U, s, Vt = system.U, system.s, system.Vt
    c = np.einsum("nmk,nm->nk", U, system.r)
    s_max = np.max(s, axis=1, initial=0.0)
    lam = mu * s_max ** 2 + _TINY
    terms = (s * c) ** 2
    long = np.sqrt(np.sum(terms / (s * s + lam[:, None]) ** 2, axis=1)) > radius
    scale = np.ones_like(lam)
    if long.any():
        lam[long] = _secular(terms[long], s[long] ** 2, lam[long], radius[long], iterations)
        length = np.sqrt(np.sum(terms / (s * s + lam[:, None]) ** 2, axis=1))
        scale = np.minimum(1.0, radius / np.maximum(length, _TINY))
    coef = c * (s / (s * s + lam[:, None])) * scale[:, None]
    return -np.einsum("nkd,nk->nd", Vt, coef)


def damped_step(system: DampedSystem, mu: np.ndarray, radius: np.ndarray,
                iterations: int = NEWTON_ITERATIONS) -> np.ndarray:
    """The damped step ``p(lambda)`` (n, d) no longer than ``radius`` (n,).

    ``lambda >= mu * scale`` (``scale`` the Gram matrix's trace, at least its largest
    eigenvalue; ``mu s_max^2`` on the SVD), raised per particle until the step fits in
    ``radius`` (``inf``: no bound). The step at the smallest lambda is one solve with the
    Gram matrix; where it is too long, the Gram matrix's eigen-decomposition ``Q diag(s^2)
    Q^T`` gives |p(lambda)| in closed form for Newton's method on the secular equation; a
    final factor keeps the step inside the bound.
    """
    mu = np.broadcast_to(np.asarray(mu, dtype=float), system.scale.shape)
    radius = np.broadcast_to(np.asarray(radius, dtype=float), system.scale.shape)
    n, d = system.J.shape[0], system.J.shape[2]
    p = np.zeros((n, d))
    with _single_threaded_blas():
        good = ~system.deficient
        if good.all():
            return _gram_step(system, mu, radius, iterations)
        if good.any():
            p[good] = _gram_step(system.take(good), mu[good], radius[good], iterations)
        bad = system.deficient
        p[bad] = _svd_step(system.take(bad), mu[bad], radius[bad], iterations)
    return p


def weighted_gram(J: np.ndarray, w: np.ndarray, pattern: Optional[np.ndarray] = None
                  ) -> np.ndarray:
    """``J_i^T diag(w_i) J_i`` (n, d, d) for ``J`` (n, m, d), ``w`` (n, m).

    With a sparse pattern (the rows' nonzero columns, the union over particles) only the
    products of nonzeros are formed and summed into their entries by one sparse product;
    a dense pattern takes the dense batched product.
    """
    n, m, d = J.shape
    if pattern is None:
        pattern = np.any(J != 0.0, axis=0)
    counts = pattern.sum(axis=1)
    if m == 0 or not counts.any():
        return np.zeros((n, d, d))
    width = int(counts.max())
    with _single_threaded_blas():
        if m * width * width * 4 > m * d * d:    # dense enough: one batched product
            return np.swapaxes(J * w[:, :, None], 1, 2) @ J
        # Row r's nonzero columns, padded to ``width`` with a column whose weight is 0.
        order = np.argsort(~pattern, axis=1, kind="stable")[:, :width]
        valid = np.arange(width)[None, :] < counts[:, None]
        cols = np.where(valid, order, 0)
        V = np.take_along_axis(J, np.broadcast_to(cols, (n, m, width)), axis=2)
        V = np.where(valid[None], V, 0.0)
        terms = (V * w[:, :, None])[:, :, :, None] * V[:, :, None, :]   # (n, m, w, w)
        target = (cols[:, :, None] * d + cols[:, None, :]).ravel()
        keep = (valid[:, :, None] & valid[:, None, :]).ravel()
        S = scipy.sparse.csr_matrix((np.ones(int(keep.sum())),
                                     (np.flatnonzero(keep), target[keep])),
                                    shape=(target.size, d * d))
        out = (S.T @ terms.reshape(n, -1).T).T
        return np.asarray(out).reshape(n, d, d)


def solve_batched(M: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``M_i^-1 b_i`` (n, m) for square ``M`` (n, m, m): ``np.linalg.solve``'s LU solve,
    on one BLAS thread (see the module docstring)."""
    with _single_threaded_blas():
        return np.linalg.solve(M, b[..., None])[..., 0]
