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

__all__ = ["Identity", "ConstantMetric", "GaussNewton", "SecantCurvature", "CurvatureContext"]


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
        if isinstance(cost_hessian, SecantCurvature):
            self.secant: Optional[SecantCurvature] = cost_hessian
            self.cost_hessian = None
        else:
            self.secant = None
            self.cost_hessian = np.asarray(cost_hessian, dtype=float)

    def check(self, num_vars: int) -> None:
        if self.secant is None:
            self.cost_hessian = _check_spd(self.cost_hessian, num_vars, "cost_hessian")

    def init(self, n: int, d: int):
        return None if self.secant is None else self.secant.init(n, d)

    def observe(self, state, s, y, moved):
        return state if self.secant is None else self.secant.observe(state, s, y, moved)

    def __call__(self, phi, geometry: Geometry, context: CurvatureContext):
        # Small products: threaded BLAS made K @ (n, d^2) an order of magnitude slower on a
        # loaded 2-core machine, so one thread (as the kernel's tiles).
        if self.secant is None:
            d = geometry.map_derivative
            A_cost = context.alpha * d[:, :, None] * self.cost_hessian[None] * d[:, None, :]
        else:
            A_cost = self.secant.cost_part(context.state)
        with _single_threaded_blas():
            return gauss_newton_direction(
                phi, A_cost, geometry.equality_jacobian, geometry.inequality_jacobian,
                context.formulation, context.params, context.evaluation,
                geometry.kernel.matrix, not context.smooth, context.active)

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


def gauss_newton_direction(phi, A_cost, Jh, Jg, formulation, params, E, K, is_q,
                           active=None):
    """M^-1 phi, batched, with the cost part ``A_cost`` (n, d, d) given; see
    :class:`GaussNewton` (``is_q``: no smoothing over neighbours). Coordinates marked
    ``active`` (n, d) are left out of the solve and get 0."""
    n, d = phi.shape
    kh, kg = residual_curvature(formulation, params, E)
    A_pen = np.zeros((n, d, d))
    for k, J in ((kh, Jh), (kg, Jg)):
        if J.shape[1]:
            A_pen += np.swapaxes(J * np.maximum(k, 0.0)[:, :, None], 1, 2) @ J

    def smooth(A):  # (1/n) sum_j k_ij A_j; K may be sparse (the independent kernel)
        return np.asarray(K @ A.reshape(n, -1), dtype=float).reshape(n, d, d) / n

    M = A_cost + A_pen if is_q else smooth(A_cost + A_pen)
    # A tiny ridge keeps M_i invertible where a box map saturates (D_i -> 0); a particle
    # with no curvature at all takes a plain step (M_i = I).
    largest = np.max(np.abs(np.diagonal(M, axis1=1, axis2=2)), axis=1)
    ridge = np.where(largest > 0, 1e-12 * largest, 1.0)
    M += ridge[:, None, None] * np.eye(d)[None]
    if active is not None and active.any():
        free = ~active
        scale = np.max(np.abs(np.diagonal(M, axis1=1, axis2=2)), axis=1)
        M = M * (free[:, :, None] & free[:, None, :])
        idx = np.nonzero(active)
        M[idx[0], idx[1], idx[1]] = scale[idx[0]]
        phi = np.where(active, 0.0, phi)
    return np.linalg.solve(M, phi[..., None])[..., 0]
