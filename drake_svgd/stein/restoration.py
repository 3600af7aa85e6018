"""Feasibility restoration: Levenberg-Marquardt steps onto the constraint set, per particle.

Used as the log barrier's feasibility phase (every particle strictly inside before the
barrier exists) and as the finishing phase of the ``"hybrid"`` method (the p method's
particles are accurate but a few sit slightly outside; this moves only those, by a
near minimum-norm correction). No kernel and no cost: a particle that is already feasible is
returned bit for bit, so the restoration cannot pile particles onto the boundary.

Particle i minimises its own merit ``||r_i(x)||^2``, with ``r`` the equalities and the
margin-shifted active inequalities ``max(g + margin, 0)``. With the Jacobian ``J = U S V^T``
(thin SVD, batched over particles) the damped step is

    dx = -(J^T J + lambda I)^-1 J^T r = -V diag(s / (s^2 + lambda)) U^T r,

which exists for any shape and rank of J: more rows than variables (an over-determined or
redundant set), a rank-deficient or zero Jacobian (the step then has no component along the
missing directions). The damping adapts per particle in Moré's trust-region form of
Levenberg-Marquardt: each particle has a step bound ``radius`` (infinite at first, so the
first step is the Gauss-Newton minimum-norm correction, damped by ``mu * s_max^2`` only),
and ``lambda`` is the smallest damping whose step fits in it, found on the SVD by bisection
(``||dx(lambda)||`` decreases in lambda). A trial that does not decrease the merit halves
the radius, as does a poor one (gain ratio < 1/4); a good one (> 3/4) doubles it. One SVD
per iteration serves every trial, and trials are evaluated with gradients, so an accepted
one needs no second evaluation. Coordinates at a box bound that the step would push through
are frozen and the step re-solved without them; trial points are clipped into the box.

A non-finite value or Jacobian is the particle's own problem, never the run's: at a trial
point it rejects the trial (larger damping), and so does a non-finite cost or cost gradient
there (the restoration does not use the cost, the parts after it do); at the start the
particle is left where it is and reported (``feasible`` False, infinite violation). An
evaluator that raises ``FloatingPointError`` for non-finite output (the Drake adapter does) is
retried on halves of the batch to find the particles responsible.
"""
from __future__ import annotations

from typing import NamedTuple, Optional, Tuple

import numpy as np

from .problem import BatchedProblem, Evaluation, max_violation

__all__ = ["restore_feasibility", "RestorationInfo"]

# lambda = mu * s_max^2 + _TINY keeps s / (s^2 + lambda) defined when J = 0.
_TINY = np.finfo(float).tiny
_NEWTON_ITERATIONS = 8    # on the secular equation: quadratic convergence from the long side


class RestorationInfo(NamedTuple):
    """What the restoration did.

    Attributes
    ----------
    iterations : int
        Outer iterations (one Jacobian factorisation each).
    num_evaluations : int
        Calls of ``problem.evaluate``.
    max_violation : float
        Largest final violation over all particles (inf if one has a non-finite evaluation).
    num_infeasible : int
        Particles whose final violation exceeds the tolerance.
    displacement : (n,) array
        Euclidean distance between each returned particle and the particle given.
    feasible : (n,) bool array
        Final violation at most the tolerance.
    num_non_finite : int
        Particles left where they are because their evaluation at the start was non-finite.
    """

    iterations: int
    num_evaluations: int
    max_violation: float
    num_infeasible: int
    displacement: Optional[np.ndarray] = None
    feasible: Optional[np.ndarray] = None
    num_non_finite: int = 0


def _residuals(E: Evaluation, margin) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residuals r (n, m), Jacobian J (n, m, d) of the merit, and where both are finite (n,)."""
    g = E.inequalities
    active = g + margin > 0
    r = np.concatenate([E.equalities, np.where(active, g + margin, 0.0)], axis=1)
    J = np.concatenate([E.equality_jacobian,
                        np.where(active[:, :, None], E.inequality_jacobian, 0.0)], axis=1)
    finite = (np.isfinite(E.equalities).all(axis=1) & np.isfinite(g).all(axis=1)
              & np.isfinite(J).all(axis=(1, 2)))
    r[~finite] = 0.0
    J[~finite] = 0.0
    return r, J, finite


def _lands_finite(E: Evaluation) -> np.ndarray:
    """(n,) True where the cost and its gradient are finite too: a trial point that the
    restoration itself does not need the cost of is still refused where the cost is not
    finite, so a particle never lands where the run's next part cannot evaluate it."""
    finite = np.isfinite(E.cost)
    if E.cost_gradient is not None:
        finite &= np.isfinite(E.cost_gradient).all(axis=1)
    return finite


def _violation(E: Evaluation, X: np.ndarray, lower, upper, margin,
               finite: np.ndarray) -> np.ndarray:
    v = max_violation(E, X, lower, upper)
    if np.any(margin > 0) and E.inequalities.shape[1]:
        v = np.maximum(v, (E.inequalities + margin).max(axis=1))
    return np.where(finite, v, np.inf)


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


def _damped_step(U, s, Vt, r, mu, radius):
    """The damped step ``-V diag(s / (s^2 + lambda)) U^T r`` no longer than ``radius``.

    ``lambda >= mu * s_max^2``, raised (per particle) until the step fits: the step length
    ``||p(lambda)|| = ||diag(s / (s^2 + lambda)) U^T r||`` (V has orthonormal columns)
    decreases in lambda. Where it is too long, Newton's method on the secular equation
    ``1 / ||p(lambda)|| = 1 / radius`` (concave in lambda, so iterates from the long side
    rise monotonically to the root; Moré & Sorensen) finds lambda in a few iterations; a
    final factor keeps the step inside the bound.
    """
    c = np.einsum("nmk,nm->nk", U, r)
    s_max = np.max(s, axis=1, initial=0.0)
    lam = mu * s_max ** 2 + _TINY
    sc = s * c

    def length(lam):
        return np.sqrt(np.sum((sc / (s * s + lam[:, None])) ** 2, axis=1))

    long = length(lam) > radius
    if long.any():
        sl, ql, rl = s[long] ** 2, sc[long], radius[long]
        # Each term alone bounds the root from below: |s_k c_k| / (s_k^2 + lambda) <= radius.
        x = np.maximum(lam[long], np.max(np.abs(ql) / rl[:, None] - sl, axis=1))
        for _ in range(_NEWTON_ITERATIONS):
            den = sl + x[:, None]
            q = ql / den
            norm = np.sqrt(np.sum(q * q, axis=1))
            dnorm = np.sum(q * q / den, axis=1) / norm       # -d||p||/d lambda
            # phi = 1/||p|| - 1/radius, phi' = dnorm / ||p||^2.
            x = x + (norm / rl - 1.0) * norm / np.maximum(dnorm, _TINY)
            x = np.maximum(x, lam[long])
        lam[long] = x
        # At the root to rounding; where the iterations stopped short, scale the step in.
        scale = np.minimum(1.0, radius / np.maximum(length(lam), _TINY))
    else:
        scale = np.ones_like(lam)
    coef = c * (s / (s * s + lam[:, None])) * scale[:, None]
    return -np.einsum("nkd,nk->nd", Vt, coef)


def _nan_evaluation(n: int, d: int, m_h: int, m_g: int, gradients: bool) -> Evaluation:
    nan = np.nan
    return Evaluation(
        cost=np.full(n, nan), equalities=np.full((n, m_h), nan),
        inequalities=np.full((n, m_g), nan),
        cost_gradient=np.full((n, d), nan) if gradients else None,
        equality_jacobian=np.full((n, m_h, d), nan) if gradients else None,
        inequality_jacobian=np.full((n, m_g, d), nan) if gradients else None)


def _concat(parts) -> Evaluation:
    def cat(name):
        values = [getattr(p, name) for p in parts]
        return None if values[0] is None else np.concatenate(values, axis=0)
    return Evaluation(cost=cat("cost"), equalities=cat("equalities"),
                      inequalities=cat("inequalities"), cost_gradient=cat("cost_gradient"),
                      equality_jacobian=cat("equality_jacobian"),
                      inequality_jacobian=cat("inequality_jacobian"))


def _evaluate(problem: BatchedProblem, Z: np.ndarray) -> Evaluation:
    """``problem.evaluate(Z)``; a ``FloatingPointError`` marks the particles responsible NaN.

    Bisection: k bad particles among n cost O(k log n) extra calls, none if all are finite.
    """
    try:
        return problem.evaluate(Z, gradients=True)
    except FloatingPointError:
        if Z.shape[0] == 1:
            return _nan_evaluation(1, Z.shape[1], problem.num_equalities,
                                   problem.num_inequalities, True)
        half = Z.shape[0] // 2
        return _concat([_evaluate(problem, Z[:half]), _evaluate(problem, Z[half:])])


def restore_feasibility(problem: BatchedProblem, X: np.ndarray, tolerance: float,
                        margin=0.0, max_iterations: int = 50,
                        damping: float = 1e-12, max_backtracks: int = 12,
                        stall_iterations: Optional[int] = 10):
    """Move infeasible particles onto the feasible set; feasible ones are returned as given.

    Parameters
    ----------
    problem : BatchedProblem
    X : (n, d) particles, normally inside the box. A particle that is not feasible as given
        (box excess included) starts from its point clipped into the box.
    tolerance : a particle is done when its max violation is at most this.
    margin : float or (n,) array: aim inequalities at ``g <= -margin`` (a strictly interior
        target for barriers; per particle, e.g. its own violation to mirror it inside).
    max_iterations : outer iterations (Jacobian factorisations) at most.
    damping : the smallest relative damping ``mu`` (``lambda >= mu * s_max^2``); near 0 the
        first step is the Gauss-Newton minimum-norm correction.
    max_backtracks : rejected trials (each halving the step bound) per particle and
        iteration before the particle stops (it is then reported infeasible).
    stall_iterations : a particle whose merit has not halved in this many iterations stops
        (a local minimum of the merit off the feasible set, where more iterations only
        creep; the caller re-seeds it). None: only ``max_iterations`` stops it.

    Returns
    -------
    X_new : (n, d), a new array. Particles with violation <= ``tolerance`` at the start, and
        particles whose start evaluation is non-finite, are bitwise the input rows.
    info : RestorationInfo
    """
    lower, upper = problem.lower, problem.upper
    X_in = np.array(X, dtype=float)
    margins = np.broadcast_to(np.asarray(margin, dtype=float), (X_in.shape[0],))[:, None]
    X_out = X_in.copy()
    n = X_in.shape[0]
    X0 = np.clip(X_in, lower, upper)
    box_excess = np.maximum(np.maximum(X_in - upper, lower - X_in).max(axis=1, initial=0.0),
                            0.0)
    start_ok = np.isfinite(X_in).all(axis=1)

    evaluations = 0
    violation = np.full(n, np.inf)
    m, d = problem.num_equalities + problem.num_inequalities, X_in.shape[1]
    todo = np.flatnonzero(start_ok)
    r, J = np.zeros((0, m)), np.zeros((0, m, d))
    if todo.size:
        E = _evaluate(problem, X0[todo])
        evaluations += 1
        r, J, finite = _residuals(E, margins[todo])
        v = _violation(E, X0[todo], lower, upper, margins[todo], finite)
        start_ok[todo] = finite
        # Feasible as given (box excess included): returned bit for bit. The others start
        # from the clipped point, where their violation is measured.
        as_given = np.maximum(v, box_excess[todo]) <= tolerance
        violation[todo] = np.where(as_given, np.maximum(v, box_excess[todo]), v)
        clipped = todo[finite & ~as_given]
        X_out[clipped] = X0[clipped]
        moving = finite & (v > tolerance)
        todo, r, J = todo[moving], r[moving], J[moving]
    Xa = X0[todo]
    merit = np.einsum("nm,nm->n", r, r)
    mu = np.full(todo.size, float(damping))
    radius = np.full(todo.size, np.inf)
    reference, since = merit.copy(), np.zeros(todo.size, dtype=int)

    iteration = 0
    while todo.size and iteration < max_iterations:
        iteration += 1
        U, s, Vt = _thin_svd(J)
        step = _damped_step(U, s, Vt, r, mu, radius)
        # Freeze coordinates that sit on a bound and would be pushed through it, re-solve.
        blocked = ((Xa <= lower) & (step < 0)) | ((Xa >= upper) & (step > 0))
        rows = np.flatnonzero(blocked.any(axis=1))
        if rows.size:
            Ub, sb, Vtb = _thin_svd(J[rows] * (~blocked[rows])[:, None, :])
            U, s, Vt = U.copy(), s.copy(), Vt.copy()
            U[rows], s[rows], Vt[rows] = Ub, sb, Vtb
        pending = np.ones(todo.size, dtype=bool)
        stalled = np.zeros(todo.size, dtype=bool)
        for _ in range(max_backtracks):
            p = np.flatnonzero(pending)
            step = _damped_step(U[p], s[p], Vt[p], r[p], mu[p], radius[p])
            step[blocked[p] | ~np.isfinite(step).all(axis=1, keepdims=True)] = 0.0
            Z = np.clip(Xa[p] + step, lower, upper)
            moved = np.sqrt(np.sum((Z - Xa[p]) ** 2, axis=1))
            # No move at all (a zero Jacobian, or every free coordinate frozen): nothing
            # to try, the particle stops here without another evaluation.
            still = moved == 0.0
            stalled[p[still]] = True
            pending[p[still]] = False
            p, Z, moved = p[~still], Z[~still], moved[~still]
            if not p.size:
                break
            E = _evaluate(problem, Z)
            evaluations += 1
            rz, Jz, finite = _residuals(E, margins[todo[p]])
            finite &= _lands_finite(E)
            merit_z = np.where(finite, np.einsum("nm,nm->n", rz, rz), np.inf)
            better = merit_z < merit[p]
            # Gain ratio: actual over predicted decrease of the merit along the move made.
            linear = r[p] + np.einsum("nmd,nd->nm", J[p], Z - Xa[p])
            predicted = merit[p] - np.einsum("nm,nm->n", linear, linear)
            with np.errstate(divide="ignore", invalid="ignore"):
                rho = np.where(predicted > 0, (merit[p] - merit_z) / predicted, 0.0)
            a, b = p[better], p[~better]
            Xa[a], r[a], J[a], merit[a] = Z[better], rz[better], Jz[better], merit_z[better]
            violation[todo[a]] = _violation(E, Z, lower, upper, margins[todo[p]],
                                            finite)[better]
            good = rho[better] > 0.75
            poor = rho[better] < 0.25
            radius[a] = np.where(good, np.maximum(radius[a], 2.0 * moved[better]),
                                 np.where(poor, 0.5 * moved[better], radius[a]))
            radius[b] = 0.5 * moved[~better]
            pending[a] = False
            if not pending.any():
                break
        X_out[todo] = Xa
        halved = merit < 0.5 * reference
        reference = np.where(halved, merit, reference)
        since = np.where(halved, 0, since + 1)
        keep = (violation[todo] > tolerance) & ~pending & ~stalled
        if stall_iterations is not None:
            keep &= since < stall_iterations
        todo, Xa, r, J = todo[keep], Xa[keep], r[keep], J[keep]
        merit, mu, radius = merit[keep], mu[keep], radius[keep]
        reference, since = reference[keep], since[keep]

    feasible = violation <= tolerance
    displacement = np.sqrt(np.sum((X_out - X_in) ** 2, axis=1))
    displacement[~start_ok] = 0.0
    return X_out, RestorationInfo(
        iterations=iteration, num_evaluations=evaluations,
        max_violation=float(violation.max(initial=0.0)),
        num_infeasible=int(np.sum(~feasible)), displacement=displacement,
        feasible=feasible, num_non_finite=int(np.sum(~start_ok)))
