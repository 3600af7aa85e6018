"""Preconditioners: phi -> P phi, and the metric in which the step rule measures |phi|^2.

* :class:`Identity`: plain SVGD.
* :class:`ConstantMetric`: a constant SPD matrix P, i.e. the matrix-valued kernel k(x, y) P
  (Wang et al. 2019): the Stein direction and the repulsion both get P, the target stays.
* :class:`GaussNewton`: a per-particle metric A_i = alpha D_i C D_i + J_i^T diag(L'') J_i
  (C the cost's Hessian, D_i the box map's derivative, J_i the residual Jacobians, L'' the
  formulation's curvature in each residual), smoothed over neighbours by the kernel when the
  direction smooths its gradients (p method). A stiff penalty then costs no more steps than a
  soft one, and since every A_i is invertible the fixed points phi = 0 are unchanged.
  The cost part is the constant Hessian of a linear/quadratic cost, or, for any other cost,
  :class:`SecantCurvature`: a per-particle cautious BFGS estimate of alpha D C D built from
  each particle's own steps (the constraint part stays exact).

A preconditioner may carry state across steps: ``init(n, d)`` gives it, ``observe(state, s,
y, moved)`` updates it with each particle's step s and change y of alpha * grad f (particle
space), and ``__call__`` reads it from ``context.state``.
"""
from __future__ import annotations

from typing import NamedTuple, Optional

import numpy as np

from .base import Geometry
from .kernels import _single_threaded_blas
from .linalg import weighted_gram
from .problem import _constant_rows

__all__ = ["Identity", "ConstantMetric", "GaussNewton", "SecantCurvature", "CurvatureContext",
           "gauss_newton_matrix", "gauss_newton_direction", "solve_on_free"]


#: The largest metric a GaussNewton keeps between the two solves of one step.
_MEMO_BYTES = 64 * 2 ** 20
#: Above this size the (n, d, d) metric is formed and solved a block of particles at a time.
_DENSE_BYTES = 128 * 2 ** 20


class CurvatureContext(NamedTuple):
    """What a curvature-aware preconditioner reads besides the geometry."""

    alpha: float
    formulation: object
    params: object
    evaluation: object
    smooth: bool            # average the metric over neighbours (p method)
    state: object = None    # the preconditioner's own state (``init``/``observe``)
    active: object = None   # (n, d) coordinates held on a bound: not part of the solve


def _check_spd(M: np.ndarray, d: int, option: str) -> np.ndarray:
    M = np.asarray(M, dtype=float)
    if M.shape != (d, d) or not np.allclose(M, M.T) or np.any(np.linalg.eigvalsh(M) <= 0):
        raise ValueError(f"`{option}` must be a symmetric positive definite ({d}, {d}) "
                         f"matrix, got shape {M.shape}")
    return M


class _Stateless:
    def init(self, n: int, d: int) -> None:
        return None

    def observe(self, state, s, y, moved):
        return state


class Identity(_Stateless):
    name = "identity"
    coupled = False          # the coordinates' steps stay independent

    def check(self, num_vars: int) -> None:
        return None

    def __call__(self, phi, geometry, context):
        return phi

    def norm_sq(self, phi: np.ndarray, raw: np.ndarray) -> np.ndarray:
        return np.sum(phi * phi, axis=1)


class ConstantMetric(_Stateless):
    name = "constant"
    coupled = True

    def __init__(self, matrix):
        self.matrix = np.asarray(matrix, dtype=float)
        self._inverse: Optional[np.ndarray] = None

    def check(self, num_vars: int) -> None:
        self.matrix = _check_spd(self.matrix, num_vars, "preconditioner")
        self._inverse = np.linalg.inv(self.matrix)

    def __call__(self, phi, geometry, context):
        return phi @ self.matrix

    def norm_sq(self, phi: np.ndarray, raw: np.ndarray) -> np.ndarray:
        return np.sum(phi * (phi @ self._inverse), axis=1)


class SecantCurvature:
    """Per-particle cautious BFGS estimate B_i of alpha * Hessian(f) in particle space.

    Each accepted step gives particle i a pair (s_i, y_i): its move and the change of
    alpha * grad f. Until its first usable pair the cost part is the identity (the plain
    SVGD step where the constraints give no curvature; a linear cost never gives a pair);
    the first pair sets B_i = (s^T y / s^T s) I, the curvature along the step; later ones
    make the BFGS update. A pair is used only when y is within ``arccos(cosine)`` of s
    (s^T y >= cosine |s| |y|): then the curvature the update adds, |y|^2 / s^T y, is at most
    |y| / (cosine |s|) <= |Hessian| / cosine, so B_i stays positive definite and bounded on a
    nonconvex cost (Powell's damping instead lets it grow without bound where the Hessian is
    strongly indefinite). Only the cost is estimated: the penalty's Gauss-Newton part is
    exact at every step.
    """

    name = "secant"

    def __init__(self, cosine: float = 0.1):
        if not 0.0 < cosine < 1.0:
            raise ValueError(f"`cosine` must be in (0, 1), got {cosine}")
        self.cosine = cosine

    def init(self, n: int, d: int) -> np.ndarray:
        return np.zeros((n, d, d))

    @staticmethod
    def cost_part(B: np.ndarray) -> np.ndarray:
        """The metric's cost part: B_i, or I for a particle without a pair yet (B_i = 0)."""
        empty = ~np.any(B.reshape(B.shape[0], -1) != 0, axis=1)
        if not empty.any():
            return B
        return np.where(empty[:, None, None], np.eye(B.shape[1])[None], B)

    def observe(self, B: np.ndarray, s: np.ndarray, y: np.ndarray, moved: np.ndarray
                ) -> np.ndarray:
        d = s.shape[1]
        with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
            Bs = np.einsum("nij,nj->ni", B, s)
            sBs = np.sum(s * Bs, axis=1)
            sy = np.sum(s * y, axis=1)
            ss = np.sum(s * s, axis=1)
            yy = np.sum(y * y, axis=1)
            usable = (moved & np.isfinite(sy) & np.isfinite(yy) & (ss > 0)
                      & (sy >= self.cosine * np.sqrt(ss * yy)) & (sy > 0))
            later = np.flatnonzero(usable & (sBs > 0))
            first = np.flatnonzero(usable & ~(sBs > 0))
            # Only the rows that take a pair are formed (one (n, d, d) copy per step); a row
            # whose update is not finite keeps its B.
            B_new = B.copy()
            if later.size:
                yl, bl = y[later], Bs[later]
                Bl = (B[later] + yl[:, :, None] * yl[:, None, :] / sy[later, None, None]
                      - bl[:, :, None] * bl[:, None, :] / sBs[later, None, None])
                Bl = 0.5 * (Bl + np.swapaxes(Bl, 1, 2))
                ok = np.isfinite(Bl.reshape(later.size, -1)).all(axis=1)
                B_new[later[ok]] = Bl[ok]
            if first.size:
                scale = sy[first] / ss[first]
                ok = np.isfinite(scale)
                B_new[first[ok]] = scale[ok, None, None] * np.eye(d)[None]
        return B_new


class GaussNewton:
    """phi_i <- M_i^-1 phi_i with M_i the Gauss-Newton linearisation of phi_i (batched).

    M_j = alpha D_j C D_j + J_j^T diag(L''_j) J_j is particle j's Gauss-Newton Hessian of U_j
    (``cost_hessian`` C constant, or a :class:`SecantCurvature` estimate of its cost part).
    The Q method uses M_i (its penalty gradient is its own). In the p method every gradient
    passes through the kernel, so phi_i moves by -(1/n) sum_j k_ij M_j delta when particle i
    and its neighbours move by delta: that smoothed matrix is the metric (M_i alone lets a
    neighbour's stiff penalty throw particles out). The Q method's cost part is not smoothed:
    its line-search objective U_i is not, and the longer smoothed step overshoots.
    """

    name = "gauss_newton"
    coupled = True           # a coordinate held at a bound changes the others' steps

    def __init__(self, cost_hessian):
        # The last metric, with the objects it was built from: a step solves twice at one
        # point (again without the coordinates its first trial pushes through a bound), and
        # the second solve reuses the matrix. The references keep those objects alive, so
        # an identity match is a match of the step's inputs; the results do not change.
        # Kept only up to _MEMO_BYTES (a finished run's recipe holds it), never pickled.
        self._memo = None
        if isinstance(cost_hessian, SecantCurvature):
            self.secant: Optional[SecantCurvature] = cost_hessian
            self.cost_hessian = None
        else:
            self.secant = None
            self.cost_hessian = np.asarray(cost_hessian, dtype=float)

    def __getstate__(self):
        return {**self.__dict__, "_memo": None}

    def check(self, num_vars: int) -> None:
        if self.secant is None:
            self.cost_hessian = _check_spd(self.cost_hessian, num_vars, "cost_hessian")

    def init(self, n: int, d: int):
        return None if self.secant is None else self.secant.init(n, d)

    def observe(self, state, s, y, moved):
        return state if self.secant is None else self.secant.observe(state, s, y, moved)

    def __call__(self, phi, geometry: Geometry, context: CurvatureContext):
        n, d = phi.shape
        # Small products: a threaded BLAS on a loaded 2-core machine spends more on its
        # threads than on them, so one thread (as the kernel's tiles).
        with _single_threaded_blas():
            if n * d * d * 8 > _DENSE_BYTES:
                return self._by_blocks(phi, geometry, context)
            key = (geometry, context.evaluation, context.params, context.state)
            memo = self._memo
            if memo is not None and all(a is b for a, b in zip(memo[0], key)) \
                    and memo[1] == (context.alpha, context.smooth):
                M = memo[2]
            else:
                M = gauss_newton_matrix(
                    self._cost_part(geometry, context, slice(None)),
                    geometry.equality_jacobian, geometry.inequality_jacobian,
                    context.formulation, context.params, context.evaluation,
                    geometry.kernel, not context.smooth)
                self._memo = ((key, (context.alpha, context.smooth), M)
                              if M.nbytes <= _MEMO_BYTES else None)
            return solve_on_free(M, phi, context.active)

    def _cost_part(self, geometry: Geometry, context: CurvatureContext, rows) -> np.ndarray:
        """alpha D C D (constant C) or the secant estimate, for the particles ``rows``."""
        if self.secant is None:
            D = geometry.map_derivative[rows]
            return context.alpha * D[:, :, None] * self.cost_hessian[None] * D[:, None, :]
        return self.secant.cost_part(context.state[rows])

    def _by_blocks(self, phi, geometry: Geometry, context: CurvatureContext) -> np.ndarray:
        """The dense path's solve with no (n, d, d) array: the metric of one block of
        particles at a time (``_DENSE_BYTES`` each) is formed and solved.

        Where every particle's cost part is one matrix (a constant Hessian, the box map's
        derivative one) and the constraint Jacobians are constant (linear rows), the
        smoothed metric is ``alpha C m_i / n + J^T diag((K w)_i / n) J`` with the kernel's
        row sums ``m = K 1`` and kernel-averaged curvatures ``K w``: one kernel pass over
        (n, 1 + rows), not over (n, d^2). Otherwise block (I, J) of the kernel is formed and
        ``M_I += K_IJ A_J``, with ``A_J`` formed again for each block I.
        """
        n, d = phi.shape
        E, Jh, Jg = context.evaluation, geometry.equality_jacobian, geometry.inequality_jacobian
        kh, kg = residual_curvature(context.formulation, context.params, E)
        wh, wg = np.maximum(kh, 0.0), np.maximum(kg, 0.0)
        size = max(1, _DENSE_BYTES // (8 * d * d))
        blocks = [slice(i, min(i + size, n)) for i in range(0, n, size)]
        active = context.active
        out = np.empty_like(phi)

        def own(rows):      # A_j for the particles ``rows``
            A = np.array(self._cost_part(geometry, context, rows), dtype=float, copy=True)
            for w, J in ((wh, Jh), (wg, Jg)):
                if J.shape[1]:
                    A += weighted_gram(J[rows], w[rows])
            return A

        constant = (self.secant is None and np.all(geometry.map_derivative == 1.0)
                    and all(J.shape[1] == 0 or _constant_rows(J) for J in (Jh, Jg)))
        if context.smooth and constant:
            W = np.concatenate([np.ones((n, 1)), wh, wg], axis=1)
            KW = _product(geometry.kernel)(W) / n
            mass, KW = KW[:, 0], KW[:, 1:]
            J = np.concatenate([Jh[0], Jg[0]], axis=0)
        for rows in blocks:
            if not context.smooth:
                M = own(rows)
            elif constant:
                c = rows.stop - rows.start
                M = context.alpha * mass[rows, None, None] * self.cost_hessian[None]
                if J.shape[0]:
                    M += weighted_gram(np.broadcast_to(J, (c,) + J.shape), KW[rows])
            else:
                M = np.zeros((rows.stop - rows.start, d, d))
                flat = M.reshape(M.shape[0], -1)
                for cols in blocks:
                    A = own(cols)
                    flat += geometry.kernel.block(rows, cols) @ A.reshape(A.shape[0], -1)
                M /= n
            _add_ridge(M)
            out[rows] = solve_on_free(M, phi[rows], None if active is None else active[rows])
        return out

    def norm_sq(self, phi: np.ndarray, raw: np.ndarray) -> np.ndarray:
        # phi_i . A_i phi_i = phi_i . raw_i
        return np.sum(phi * raw, axis=1)


def residual_curvature(formulation, params, E, delta: float = 1e-7):
    """Elementwise second derivative of L in each residual, by a central difference of dL.

    L is a sum over residual rows in every formulation, so one perturbation of all rows at
    once gives every row's curvature (exact for the piecewise quadratic penalties away
    from a kink).
    """
    h, g = E.equalities, E.inequalities
    _, dh_p, dg_p = formulation.evaluate(params, h + delta, g + delta)
    _, dh_m, dg_m = formulation.evaluate(params, h - delta, g - delta)
    kh = np.broadcast_to((dh_p - dh_m) / (2 * delta), h.shape)
    kg = np.broadcast_to((dg_p - dg_m) / (2 * delta), g.shape)
    return np.nan_to_num(kh, posinf=0.0, neginf=0.0), np.nan_to_num(kg, posinf=0.0, neginf=0.0)


def gauss_newton_matrix(A_cost, Jh, Jg, formulation, params, E, K, is_q) -> np.ndarray:
    """The metric M (n, d, d) of :class:`GaussNewton`: ``A_cost + J^T diag(L'') J`` per
    particle (the products over the Jacobians' nonzeros, ``stein.linalg.weighted_gram``),
    smoothed over neighbours by the kernel unless ``is_q``, with a tiny ridge.

    ``K``: a kernel evaluation (its ``apply`` passes over the kernel's tiles, no n x n
    matrix) or a matrix."""
    n, d = A_cost.shape[0], A_cost.shape[-1]
    kh, kg = residual_curvature(formulation, params, E)
    A = np.array(A_cost, dtype=float, copy=True)
    for k, J in ((kh, Jh), (kg, Jg)):
        if J.shape[1]:
            A += weighted_gram(J, np.maximum(k, 0.0))
    if is_q:
        M = A
    else:       # (1/n) sum_j k_ij A_j
        M = _product(K)(A.reshape(n, -1)).reshape(n, d, d)
        M /= n
    return _add_ridge(M)


def _product(K):
    """``B -> K @ B``: a kernel evaluation's ``apply`` (over the kernel's tiles, no n x n
    matrix) or a matrix's product."""
    return K.apply if hasattr(K, "apply") else (lambda B: np.asarray(K @ B, dtype=float))


def _add_ridge(M: np.ndarray) -> np.ndarray:
    """A tiny ridge (in place) keeps M_i invertible where a box map saturates (D_i -> 0); a
    particle with no curvature at all takes a plain step (M_i = I)."""
    n, d = M.shape[0], M.shape[-1]
    diagonal = M.reshape(n, -1)[:, ::d + 1]
    largest = np.max(np.abs(diagonal), axis=1, initial=0.0)
    diagonal += np.where(largest > 0, 1e-12 * largest, 1.0)[:, None]
    M.reshape(n, -1)[:, ::d + 1] = diagonal
    return M


def solve_on_free(M: np.ndarray, phi: np.ndarray, active=None) -> np.ndarray:
    """``M_i^-1 phi_i`` (n, d) on the coordinates not marked ``active`` (n, d); those get
    0 (projected Newton)."""
    n, d = phi.shape
    if active is not None and active.any():
        free = ~active
        scale = np.max(np.abs(np.diagonal(M, axis1=1, axis2=2)), axis=1)
        M = M * (free[:, :, None] & free[:, None, :])
        idx = np.nonzero(active)
        M[idx[0], idx[1], idx[1]] = scale[idx[0]]
        phi = np.where(active, 0.0, phi)
    return np.linalg.solve(M, phi[..., None])[..., 0]


def gauss_newton_direction(phi, A_cost, Jh, Jg, formulation, params, E, K, is_q,
                           active=None):
    """M^-1 phi, batched, with the cost part ``A_cost`` (n, d, d) given; see
    :class:`GaussNewton` (``is_q``: no smoothing over neighbours). Coordinates marked
    ``active`` (n, d) are left out of the solve and get 0."""
    M = gauss_newton_matrix(A_cost, Jh, Jg, formulation, params, E, K, is_q)
    return solve_on_free(M, phi, active)
