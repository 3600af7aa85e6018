"""Feasibility restoration: damped Gauss-Newton steps onto the constraint set, per particle.

Used as the log barrier's feasibility phase (every particle strictly inside before the
barrier exists) and as the finishing phase of the ``"hybrid"`` method (the p method's
particles are accurate but a few sit slightly outside; this moves only those, by the
minimum-norm correction). No kernel and no cost: it changes nothing for particles that are
already feasible, so it cannot pile particles onto the boundary.

For particle i with violated rows r (equalities, and inequalities with g > -margin) and
their Jacobian J, the step is the minimum-norm solution of J dx = -r:
dx = -J^T (J J^T + lambda I)^-1 r, computed batched over particles (or through the d x d
normal equations when there are more rows than variables). Coordinates at a box bound whose
step points outward are frozen; each particle backtracks until its violation decreases.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .problem import BatchedProblem, max_violation

__all__ = ["restore_feasibility", "RestorationInfo"]


class RestorationInfo(NamedTuple):
    iterations: int
    num_evaluations: int
    max_violation: float
    num_infeasible: int


def _residuals(evaluation, margin):
    g = evaluation.inequalities
    active = g + margin > 0
    r = np.concatenate([evaluation.equalities, np.where(active, g + margin, 0.0)], axis=1)
    J = np.concatenate([evaluation.equality_jacobian,
                        np.where(active[:, :, None], evaluation.inequality_jacobian, 0.0)],
                       axis=1)
    return r, J


def _min_norm_step(r: np.ndarray, J: np.ndarray, damping: float) -> np.ndarray:
    n, m, d = J.shape
    if m <= d:
        A = J @ np.swapaxes(J, 1, 2) + damping * np.eye(m)
        y = np.linalg.solve(A, r[:, :, None])
        return -(np.swapaxes(J, 1, 2) @ y)[:, :, 0]
    A = np.swapaxes(J, 1, 2) @ J + damping * np.eye(d)
    return -np.linalg.solve(A, (np.swapaxes(J, 1, 2) @ r[:, :, None]))[:, :, 0]


def restore_feasibility(problem: BatchedProblem, X: np.ndarray, tolerance: float,
                        margin: float = 0.0, max_iterations: int = 50,
                        damping: float = 1e-12, max_backtracks: int = 12):
    """Move infeasible particles onto the feasible set; feasible ones are left unchanged.

    Parameters
    ----------
    problem : BatchedProblem
    X : (n, d) particles inside the box.
    tolerance : a particle is done when its max violation is at most this.
    margin : aim inequalities at ``g <= -margin`` (a strictly interior target for barriers).

    Returns
    -------
    X_new : (n, d), a new array.
    info : RestorationInfo
    """
    lower, upper = problem.lower, problem.upper
    X = np.clip(np.array(X, dtype=float), lower, upper)
    evaluations = 0

    def violation_of(E, Z):
        v = max_violation(E, Z, lower, upper)
        if margin > 0 and E.inequalities.shape[1]:
            v = np.maximum(v, (E.inequalities + margin).max(axis=1))
        return v

    # Only the particles still in violation are evaluated again.
    todo = np.arange(X.shape[0])
    Et = problem.evaluate(X, gradients=True)
    evaluations += 1
    vt = violation_of(Et, X)
    worst_feasible = 0.0
    iteration = 0
    while True:
        keep = vt > tolerance
        worst_feasible = max(worst_feasible, float(vt[~keep].max(initial=0.0)))
        todo, vt, Et = todo[keep], vt[keep], _take(Et, keep)
        if not todo.size or iteration >= max_iterations:
            break
        iteration += 1
        Xa = X[todo]
        r, J = _residuals(Et, margin)
        step = _min_norm_step(r, J, damping)
        # Freeze coordinates that sit on a bound and would be pushed through it, re-solve.
        blocked = ((Xa <= lower) & (step < 0)) | ((Xa >= upper) & (step > 0))
        if blocked.any():
            step = _min_norm_step(r, J * (~blocked)[:, None, :], damping)
            step[blocked] = 0.0
        t = np.ones(todo.size)
        accepted = np.zeros(todo.size, dtype=bool)
        for _ in range(max_backtracks):
            pending = np.flatnonzero(~accepted)
            Z = np.clip(Xa[pending] + t[pending, None] * step[pending], lower, upper)
            vz = violation_of(problem.evaluate(Z, gradients=False), Z)
            evaluations += 1
            better = vz < vt[pending]
            Xa[pending[better]] = Z[better]
            accepted[pending[better]] = True
            t[~accepted] *= 0.5
            if accepted.all():
                break
        if not accepted.any():
            break
        X[todo] = Xa
        Et = problem.evaluate(Xa, gradients=True)
        evaluations += 1
        vt = violation_of(Et, Xa)
    return X, RestorationInfo(iteration, evaluations,
                              max(worst_feasible, float(vt.max(initial=0.0))), int(todo.size))


def _take(E, idx):
    from .problem import Evaluation
    return Evaluation(
        cost=E.cost[idx], equalities=E.equalities[idx], inequalities=E.inequalities[idx],
        cost_gradient=None if E.cost_gradient is None else E.cost_gradient[idx],
        equality_jacobian=None if E.equality_jacobian is None else E.equality_jacobian[idx],
        inequality_jacobian=(None if E.inequality_jacobian is None
                             else E.inequality_jacobian[idx]))
