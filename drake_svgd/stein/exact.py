r"""Metropolis-adjusted constrained moves: SVGD particles turned into an asymptotically exact
sample of p(x) ∝ exp(-alpha f(x)) on {h(x) = 0, g(x) <= 0, lower <= x <= upper}.

SVGD with a finite set of particles is biased (its variance shrinks with the dimension).
A few Markov moves per particle that leave the target invariant, started from the SVGD set,
remove that bias as the number of moves grows, whatever the start; the better the start, the
fewer moves it takes. All particles move at once (one batched evaluation per stage).

The move, with ``J(x)`` the equality Jacobian (m, d) and ``s`` a particle's step size:

* **On an equality set** (Zappa, Holmes-Cerfon & Goodman 2018, "Monte Carlo on manifolds:
  sampling densities and integrating functions", Alg. 1): a Gaussian tangent step
  ``v ~ N(0, s^2 I)`` in the null space of ``J(x)``, projected back onto ``{h = 0}`` by
  Newton along the row space of ``J(x)`` (:func:`project_along_normals`):
  ``y = x + v + J(x)^T a`` with ``h(y) = 0``. The reverse tangent step ``v'`` is the part
  of ``x - y`` tangent at ``y``. The move is accepted with probability

  .. math:: \min\left(1, \frac{p(y)\, q(v' \mid y)}{p(x)\, q(v \mid x)}\right),
     \qquad q(v \mid x) \propto e^{-|v|^2 / 2 s^2},

  densities relative to the surface measure; the two proposal densities differ because the
  tangent spaces at x and y differ. An accepted move stands only if projecting ``y + v'``
  along ``J(y)`` returns to ``x`` (the projection can have several solutions, and without
  this check the chain would not be reversible).
* **Without equalities**: a Gaussian random walk ``y = x + s xi``, or the Metropolis-adjusted
  Langevin move ``y = x - (s^2 / 2) alpha grad f(x) + s xi`` with its asymmetric proposal
  densities in the ratio (``proposal="langevin"``, the default there: its step shrinks like
  ``d^(-1/6)`` instead of ``d^(-1/2)``).
* **Inequalities by rejection**: a proposal with ``g(y) > 0``, outside the box (with
  equalities), or a non-finite value has target density 0 and is rejected.
* **Fixed variables** (lower = upper, e.g. a trajectory's initial state) are constants of
  the chain: no step, drift or normal direction along them.

The first step is grown on trial proposals while the set accepts more than the goal (a set
piled at one point has no spread to scale it from). The step is then adapted during a
burn-in (Robbins-Monro on log s toward a target acceptance probability, using each move's
acceptance probability rather than its 0/1 outcome, which is less noisy; one step shared by
all particles by default) and then fixed: only the fixed-step moves leave the target
exactly invariant, so the sample is asymptotically exact in the number of moves after
burn-in.

Without equalities a proposal that leaves the box is folded back into it once per face
(:func:`reflect_into_box`), and the ratio uses the folded proposal density
(:func:`log_folded_density`, the Gaussian summed over the points that fold onto the same
place); a proposal that would need a second fold is rejected. The fold keeps detailed
balance, and a particle on a face moves as freely as one inside, where rejection at the
face would leave the particles SVGD's projection stacked there nearly still.

The core works on a :class:`ConstrainedTarget` (three batched callables), built from a
:class:`~drake_svgd.stein.problem.BatchedProblem` by :func:`target_from_problem` or from
plain callables by :func:`target_from_callables`; :class:`MetropolisMoves` is the finish part
(``SvgdOptions(finish=(..., MetropolisMoves(alpha=...)))``).
"""
from __future__ import annotations

import inspect
from dataclasses import dataclass
from typing import Callable, NamedTuple, Optional, Tuple

import numpy as np

from .discrepancy import DRIFT_LIMIT, MIXING_LIMIT, STUCK_LIMIT, move_trust
from .linalg import solve_batched
from .modes import ModeJumps
from .problem import BatchedProblem, max_violation

__all__ = [
    "PROPOSALS",
    "ADAPTATIONS",
    "Point",
    "ConstrainedTarget",
    "ChainState",
    "MoveInfo",
    "ChainRun",
    "tangent_part",
    "project_along_normals",
    "target_from_problem",
    "target_from_callables",
    "initial_step_size",
    "init_chains",
    "metropolis_move",
    "adapt_step_size",
    "run_chains",
    "MetropolisMoves",
]

PROPOSALS = ("auto", "random_walk", "langevin")
ADAPTATIONS = ("jump_distance", "shared", "per_particle")
#: The fixed-step draws :class:`MetropolisMoves` keeps of each chain (evenly thinned beyond
#: that): its report's ``"chains"``, which ``SvgdResult.to_inference_data`` reads.
MAX_RECORDED_DRAWS = 100


# ------------------------------------------------------------------------------ geometry
def tangent_part(J: np.ndarray, V: np.ndarray) -> np.ndarray:
    """``V`` minus its component in the row space of ``J`` (batched): the part of each row of
    ``V`` (n, d) tangent to ``{h = 0}`` where ``J`` (n, m, d) is the Jacobian of ``h``."""
    if J.shape[1] == 0:
        return V.copy()
    G = J @ np.transpose(J, (0, 2, 1))
    b = np.einsum("nmd,nd->nm", J, V)[..., None]
    try:
        c = np.linalg.solve(G, b)[..., 0]
    except np.linalg.LinAlgError:      # a rank-deficient Jacobian somewhere in the batch
        c = (np.linalg.pinv(G) @ b)[..., 0]
    return V - np.einsum("nmd,nm->nd", J, c)


def project_along_normals(equalities: Callable, Y0: np.ndarray, N: np.ndarray,
                          tolerance: float, max_iterations: int,
                          values: Optional[Callable] = None) -> Tuple[np.ndarray, np.ndarray]:
    """Newton on ``h(Y0 + a N) = 0`` over ``a`` (n, m), the normal basis ``N`` (n, m, d) held
    fixed (the projection of Zappa et al.; with ``N`` the Jacobian at the start point).

    ``equalities(Z) -> (h (n, m), J (n, m, d))``. With ``values(Z) -> h`` the iteration is
    the chord method: the Newton matrix ``J N^T`` is kept while max |h| falls at least
    fourfold per iteration, and later iterates need only h (an evaluation without
    gradients); when it falls slower (a long step on a curved set) the matrix is formed
    again at the current point. Both converge to the same root. Returns the points (n, d)
    and whether each reached ``max |h| <= tolerance`` within ``max_iterations`` (rows that
    diverge, to ``|h| >= 1e3``, whose smallest max |h| has not halved in four iterations, or
    whose Newton matrix is singular stop early and are reported False).
    """
    n = Y0.shape[0]
    a = np.zeros((n, N.shape[1]))
    Y = np.array(Y0, dtype=float)
    ok = np.zeros(n, dtype=bool)
    active = np.arange(n)
    A = np.zeros((n, N.shape[1], N.shape[1])) if values is not None else None
    previous = np.full(n, np.inf)
    best = np.full(n, np.inf)
    since = np.zeros(n, dtype=int)
    refresh = True
    for _ in range(max_iterations):
        Ya = Y0[active] + np.einsum("nm,nmd->nd", a[active], N[active])
        with np.errstate(invalid="ignore", over="ignore"):
            if refresh:
                h, J = equalities(Ya)
            else:
                h = values(Ya)
        Y[active] = Ya
        size = np.max(np.abs(h), axis=1, initial=0.0)
        done = size <= tolerance
        ok[active[done]] = True
        # Four iterations without halving the smallest |h| so far: no root along the normals
        # (a tangent step longer than the set's curvature allows); reported False.
        halved = size < 0.5 * best[active]
        since[active] = np.where(halved, 0, since[active] + 1)
        best[active] = np.minimum(best[active], size)
        keep = ~done & np.isfinite(size) & (size < 1e3) & (since[active] < 4)
        active, h, size = active[keep], h[keep], size[keep]
        if not active.size:
            break
        if refresh:
            M = J[keep] @ np.transpose(N[active], (0, 2, 1))
            solvable = np.isfinite(M).all(axis=(1, 2)) & (np.abs(np.linalg.det(M)) > 1e-300)
            active, M, h, size = active[solvable], M[solvable], h[solvable], size[solvable]
            if A is not None:
                A[active] = M
        else:
            M = A[active]
        if not active.size:
            break
        a[active] -= solve_batched(M, h)
        # Newton every iteration without ``values``; with it, only where the chord is slow.
        refresh = A is None or bool(np.any(size > 0.25 * previous[active]))
        previous[active] = size
    return Y, ok


def free_coordinates(target: "ConstrainedTarget") -> Optional[np.ndarray]:
    """(d,) 1.0 where the box leaves a coordinate free, 0.0 where lower = upper (None: all
    free). A move leaves fixed variables where they are: a step along them leaves the box
    and would be rejected every time."""
    if target.free is not None:
        return None if np.all(target.free > 0) else np.asarray(target.free, float)
    if target.lower is None or target.upper is None:
        return None
    fixed = np.asarray(target.lower) >= np.asarray(target.upper)
    return (~fixed).astype(float) if fixed.any() else None


def _masked(J: np.ndarray, free: Optional[np.ndarray]) -> np.ndarray:
    return J if free is None else J * free


def reflect_into_box(Z: np.ndarray, lower: np.ndarray, upper: np.ndarray
                     ) -> Tuple[np.ndarray, np.ndarray]:
    """Each coordinate of ``Z`` (n, d) folded once at the face it crossed (``z < l`` to
    ``2 l - z``, ``z > u`` to ``2 u - z``), and whether each row then lies in the box (a row
    that would need a second fold, ``z`` outside ``[2 l - u, 2 u - l]``, is not)."""
    with np.errstate(invalid="ignore", over="ignore"):
        Y = np.where(Z < lower, 2.0 * lower - Z, np.where(Z > upper, 2.0 * upper - Z, Z))
        inside = np.all((Y >= lower) & (Y <= upper), axis=1)
    return Y, inside


def log_folded_density(Y: np.ndarray, M: np.ndarray, s: np.ndarray, lower: np.ndarray,
                       upper: np.ndarray) -> np.ndarray:
    """log of the density at ``Y`` (n, d) of ``N(M, s^2 I)`` folded once into the box (up to
    a constant shared by every row with the same ``s``): per coordinate, the Gaussian summed
    over the points that fold onto ``y``, which are ``y``, ``2 l - y`` and ``2 u - y`` (the
    last two where the face is finite)."""
    s2 = 2.0 * s[:, None] ** 2
    terms = [-(Y - M) ** 2 / s2]
    with np.errstate(invalid="ignore", over="ignore"):
        for face in (lower, upper):
            finite = np.broadcast_to(np.isfinite(face), Y.shape)
            image = np.where(finite, 2.0 * np.where(np.isfinite(face), face, 0.0) - Y, 0.0)
            terms.append(np.where(finite, -(image - M) ** 2 / s2, -np.inf))
    return np.sum(np.logaddexp.reduce(np.stack(terms), axis=0), axis=1)


# -------------------------------------------------------------------------------- target
class Point(NamedTuple):
    """What a move needs at ``n`` points: cost f (n,), its gradient (n, d) or None, the
    equality residuals (n, m) and Jacobian (n, m, d), and whether each point is in the
    support (inequalities, box, finite values)."""

    cost: np.ndarray
    gradient: Optional[np.ndarray]
    equalities: np.ndarray
    jacobian: np.ndarray
    allowed: np.ndarray


class ConstrainedTarget(NamedTuple):
    """The batched callables a move needs.

    ``point(Z) -> Point``; ``equalities(Z) -> (h (n, m), J (n, m, d))`` (the projection's
    Newton steps need only these); ``violation(Z) -> (n,)`` the max constraint violation
    (which start points are eligible); ``num_vars``, ``num_equalities``; ``has_gradient``
    when ``point`` returns the cost gradient (for the Langevin proposal); ``lower`` and
    ``upper`` (d,) the box, at which a move without equalities reflects (None: the box is
    left to ``point``'s rejection); ``equality_values(Z) -> h`` (optional) the residuals
    alone, cheaper than ``equalities``: the projections then take chord steps;
    ``point_without_gradient(Z)`` (optional) a ``Point`` without the cost gradient, for
    chains whose proposal does not use it (the random walk); ``free`` (d,) 1.0 on the
    coordinates a move may change (None: from the box, where lower < upper);
    ``linear_equalities`` when {h = 0} is affine (the Langevin move then stays on it
    without a projection); ``values(Z) -> (cost (n,), allowed (n,))`` (optional) without any
    derivative, for a proposal that is mostly rejected (a mode jump).
    """

    point: Callable[[np.ndarray], Point]
    equalities: Callable[[np.ndarray], Tuple[np.ndarray, np.ndarray]]
    violation: Callable[[np.ndarray], np.ndarray]
    num_vars: int
    num_equalities: int
    has_gradient: bool
    lower: Optional[np.ndarray] = None
    upper: Optional[np.ndarray] = None
    equality_values: Optional[Callable[[np.ndarray], np.ndarray]] = None
    point_without_gradient: Optional[Callable[[np.ndarray], Point]] = None
    free: Optional[np.ndarray] = None
    linear_equalities: bool = False
    values: Optional[Callable[[np.ndarray], Tuple[np.ndarray, np.ndarray]]] = None


def target_from_problem(problem: BatchedProblem) -> ConstrainedTarget:
    """A :class:`ConstrainedTarget` from a :class:`BatchedProblem` (one ``evaluate`` with
    gradients per stage; a point is allowed when ``g <= 0``, inside the box and finite)."""
    lower = np.asarray(problem.lower, float)
    upper = np.asarray(problem.upper, float)
    d = int(problem.num_vars)

    def allowed_at(Z, E):
        g = E.inequalities
        ok = (np.isfinite(E.cost) & np.all(np.isfinite(E.equalities), axis=1)
              & np.all(np.isfinite(E.equality_jacobian), axis=(1, 2))
              & np.all(g <= 0.0, axis=1) & np.all((Z >= lower) & (Z <= upper), axis=1))
        if E.cost_gradient is not None:
            ok &= np.all(np.isfinite(E.cost_gradient), axis=1)
        return ok

    def point(Z):
        with np.errstate(invalid="ignore", over="ignore"):
            E = problem.evaluate(Z, gradients=True)
            return Point(E.cost, E.cost_gradient, E.equalities, E.equality_jacobian,
                         allowed_at(Z, E))

    # A Drake adapter can leave out the Jacobians a projected random walk does not use, and
    # evaluate the equality bindings alone for a projection.
    partial = "jacobians" in inspect.signature(problem.evaluate).parameters
    only_equalities = getattr(problem, "evaluate_equalities", None)

    def point_without_gradient(Z):
        with np.errstate(invalid="ignore", over="ignore"):
            E = problem.evaluate(Z, gradients=True, jacobians="equalities")
            return Point(E.cost, None, E.equalities, E.equality_jacobian, allowed_at(Z, E))

    def equalities(Z):
        if only_equalities is not None:
            return only_equalities(Z, gradients=True)
        E = problem.evaluate(Z, gradients=True)
        return E.equalities, E.equality_jacobian

    def equality_values(Z):
        if only_equalities is not None:
            return only_equalities(Z)
        return problem.evaluate(Z, gradients=False).equalities

    def violation(Z):
        with np.errstate(invalid="ignore", over="ignore"):
            E = problem.evaluate(Z, gradients=False)
            v = max_violation(E, Z, lower, upper)
            v = np.where(np.isfinite(E.cost), v, np.inf)
        return np.where(np.isfinite(v), v, np.inf)

    def values(Z):
        with np.errstate(invalid="ignore", over="ignore"):
            E = problem.evaluate(Z, gradients=False)
            ok = (np.isfinite(E.cost) & np.all(np.isfinite(E.equalities), axis=1)
                  & np.all(E.inequalities <= 0.0, axis=1)
                  & np.all((Z >= lower) & (Z <= upper), axis=1))
        return E.cost, ok

    return ConstrainedTarget(point, equalities, violation, d, int(problem.num_equalities),
                             True, lower, upper, equality_values,
                             point_without_gradient if partial else None,
                             linear_equalities=bool(getattr(problem, "linear_equalities",
                                                            False)),
                             values=values)


def target_from_callables(equalities: Callable, cost: Callable, allowed: Callable,
                          num_vars: int, num_equalities: int) -> ConstrainedTarget:
    """A :class:`ConstrainedTarget` from ``equalities(Z) -> (h, J)``, ``cost(Z) -> f`` (n,)
    and ``allowed(Z) -> bool (n,)`` (inequalities and bounds); no cost gradient, so the
    random-walk proposal only. The violation is ``max |h|``, infinite where not allowed."""
    def point(Z):
        with np.errstate(invalid="ignore", over="ignore"):
            h, J = equalities(Z)
            f = np.asarray(cost(Z), dtype=float)
            ok = np.asarray(allowed(Z), dtype=bool) & np.isfinite(f)
        return Point(f, None, h, J, ok)

    def violation(Z):
        h, _ = equalities(Z)
        v = np.max(np.abs(h), axis=1, initial=0.0)
        return np.where(np.asarray(allowed(Z), dtype=bool) & np.isfinite(v), v, np.inf)

    return ConstrainedTarget(point, equalities, violation, int(num_vars),
                             int(num_equalities), False)


# -------------------------------------------------------------------- chain coordinates
class ChainMetric(NamedTuple):
    """The linear coordinates z a chain moves in: ``x = origin + z L^T`` with ``L`` (d, d)
    invertible and the identity on fixed coordinates; ``diagonal`` when ``L`` is."""

    origin: np.ndarray
    L: np.ndarray
    L_inverse: np.ndarray
    diagonal: bool

    def to_chain(self, X: np.ndarray) -> np.ndarray:
        return (np.asarray(X, float) - self.origin) @ self.L_inverse.T

    def to_problem(self, Z: np.ndarray) -> np.ndarray:
        return self.origin + np.asarray(Z, float) @ self.L.T


def _folds_at_box(target: ConstrainedTarget, free_idx: np.ndarray) -> bool:
    if target.num_equalities or target.lower is None or target.upper is None:
        return False
    return bool(np.any(np.isfinite(np.asarray(target.lower)[free_idx]))
                or np.any(np.isfinite(np.asarray(target.upper)[free_idx])))


def chain_metric(target: ConstrainedTarget, X: np.ndarray,
                 labels: Optional[np.ndarray] = None,
                 cost_hessian: Optional[np.ndarray] = None,
                 alpha: float = 1.0) -> ChainMetric:
    """Coordinates in which the target is close to isotropic, so one step size fits every
    direction (a stiff direction does not set the step of a wide one).

    With a constant cost Hessian (linear and quadratic costs) positive definite on the
    tangent space of an affine (or absent) equality set, L^T (alpha H) L is the identity
    there: the chain sees a standard Gaussian for a Gaussian target. Otherwise L L^T is the
    particles' covariance pooled within their modes (``labels``), shrunk toward its
    diagonal by d / n (a covariance of few particles in many directions). Where a move
    without equalities folds at the box's faces (:func:`reflect_into_box`, coordinate by
    coordinate), only the diagonal.
    """
    X = np.asarray(X, float)
    n, d = X.shape
    free = free_coordinates(target)
    free_idx = np.arange(d) if free is None else np.flatnonzero(free > 0)
    origin = X.mean(axis=0) if n else np.zeros(d)
    L = np.eye(d)
    if free_idx.size == 0 or n == 0:
        return ChainMetric(origin, L, L.copy(), True)
    fold = _folds_at_box(target, free_idx)
    flat = target.num_equalities == 0 or target.linear_equalities
    Lf = None
    if cost_hessian is not None and flat:
        Lf = _hessian_coordinates(target, X, np.asarray(cost_hessian, float), alpha,
                                  free_idx, fold)
    if Lf is None:
        Xf = X[:, free_idx]
        labels = np.zeros(n, dtype=int) if labels is None else np.asarray(labels)
        centred = Xf.copy()
        for c in np.unique(labels):
            rows = labels == c
            centred[rows] -= Xf[rows].mean(axis=0)
        dof = max(n - np.unique(labels).size, 1)
        S = centred.T @ centred / dof
        size = 1.0 + float(np.mean(np.abs(Xf)))
        variance = np.diag(S).copy()
        tiny = variance <= 1e-16 * size ** 2
        # A coordinate without spread takes the others' median scale; a set without any
        # keeps the problem's coordinates (the step search then finds the scale).
        fallback = float(np.median(variance[~tiny])) if (~tiny).any() else 1.0
        variance[tiny] = fallback
        if fold:
            Lf = np.diag(np.sqrt(variance))
        else:
            shrink = min(1.0, free_idx.size / max(n, 1))
            S = (1.0 - shrink) * S + shrink * np.diag(np.diag(S))
            S[np.diag_indices_from(S)] = np.where(tiny, fallback, np.diag(S))
            S += 1e-9 * float(np.trace(S)) / free_idx.size * np.eye(free_idx.size)
            Lf = np.linalg.cholesky(S)
    L[np.ix_(free_idx, free_idx)] = Lf
    diagonal = bool(np.all(Lf == np.diag(np.diag(Lf))))
    return ChainMetric(origin, L, np.linalg.inv(L), diagonal)


def _hessian_coordinates(target, X, H, alpha, free_idx, fold) -> Optional[np.ndarray]:
    """L on the free coordinates from the cost Hessian (see :func:`chain_metric`), or None
    when it is not positive definite on the tangent space."""
    Hf = alpha * H[np.ix_(free_idx, free_idx)]
    df = free_idx.size
    if target.num_equalities:
        _, J = target.equalities(X[:1])
        _, s, Vt = np.linalg.svd(np.asarray(J)[0][:, free_idx])
        rank = int(np.sum(s > 1e-10 * max(float(s[0]) if s.size else 0.0, 1e-300)))
        T, normal = Vt[rank:].T, Vt[:rank].T
    else:
        T, normal = np.eye(df), np.zeros((df, 0))
    if T.shape[1] == 0:
        return None
    Ht = T.T @ Hf @ T
    Ht = 0.5 * (Ht + Ht.T)
    eigenvalues = np.linalg.eigvalsh(Ht)
    if not (np.all(np.isfinite(eigenvalues))
            and eigenvalues[0] > 1e-12 * max(1.0, float(np.abs(eigenvalues).max()))):
        return None
    C = np.linalg.inv(Ht)
    C = 0.5 * (C + C.T)
    if fold:
        return np.diag(np.sqrt(np.diag(T @ C @ T.T)))
    normal_scale = float(np.median(np.sqrt(np.diag(C))))
    return np.hstack([T @ np.linalg.cholesky(C), normal * normal_scale])


def in_chain_coordinates(target: ConstrainedTarget, metric: ChainMetric,
                         alpha: float) -> ConstrainedTarget:
    """The target in the coordinates of ``metric``: z with x = origin + z L^T.

    Gradients and Jacobians pick up L; the box is kept (scaled) when L is diagonal and left
    to the points' support otherwise. On a curved equality set a linear map stretches the
    surface measure by a factor that varies along the set, sqrt(det(J J^T) / det(J_z
    J_z^T)) up to a constant (J = J(x), J_z = J L): it enters the cost as -log(factor) /
    alpha, so a chain exact for the target in z is exact for the target in x.
    """
    L, origin = metric.L, metric.origin
    free = free_coordinates(target)
    d = target.num_vars
    curved = target.num_equalities > 0 and not target.linear_equalities

    def convert(P: Point) -> Point:
        Jz = P.jacobian @ L
        cost = P.cost
        if curved:
            Jx_f, Jz_f = _masked(P.jacobian, free), _masked(Jz, free)
            with np.errstate(invalid="ignore", over="ignore"):
                _, ld_x = np.linalg.slogdet(Jx_f @ np.swapaxes(Jx_f, 1, 2))
                _, ld_z = np.linalg.slogdet(Jz_f @ np.swapaxes(Jz_f, 1, 2))
            cost = cost - 0.5 * (ld_x - ld_z) / alpha
        gradient = None if P.gradient is None else P.gradient @ L
        return Point(cost, gradient, P.equalities, Jz, P.allowed)

    def point(Z):
        return convert(target.point(metric.to_problem(Z)))

    point_without_gradient = None
    if target.point_without_gradient is not None:
        def point_without_gradient(Z):
            return convert(target.point_without_gradient(metric.to_problem(Z)))

    def equalities(Z):
        h, J = target.equalities(metric.to_problem(Z))
        return h, J @ L

    equality_values = None
    if target.equality_values is not None:
        def equality_values(Z):
            return target.equality_values(metric.to_problem(Z))

    def violation(Z):
        return target.violation(metric.to_problem(Z))

    values = None
    if target.values is not None and not curved:
        def values(Z):
            return target.values(metric.to_problem(Z))

    lower = upper = None
    if metric.diagonal and target.lower is not None and target.upper is not None:
        scale = np.diag(L)
        with np.errstate(invalid="ignore"):
            lower = (np.asarray(target.lower, float) - origin) / scale
            upper = (np.asarray(target.upper, float) - origin) / scale
    return ConstrainedTarget(point, equalities, violation, d, target.num_equalities,
                             target.has_gradient, lower, upper, equality_values,
                             point_without_gradient, np.ones(d) if free is None else free,
                             target.linear_equalities, values)


# ------------------------------------------------------------------------------- chains
class ChainState(NamedTuple):
    """What the next move needs: the particles (n, d), the :class:`Point` there, and each
    particle's step size (n,)."""

    X: np.ndarray
    point: Point
    step: np.ndarray


class MoveInfo(NamedTuple):
    """What one move reports: accepted (n,) bool, the acceptance probability (n,) (0 for a
    proposal outside the support or whose projection failed), the distance moved (n,), the
    moves the Metropolis test accepted but the reverse-projection check rejected (n,), and
    the distance to each proposal (n,)."""

    accepted: np.ndarray
    probability: np.ndarray
    distance: np.ndarray
    reverse_rejected: np.ndarray
    proposal_distance: Optional[np.ndarray] = None


def _take(point: Point, rows) -> Point:
    return Point(*(None if a is None else a[rows] for a in point))


def _put(point: Point, rows, other: Point) -> Point:
    out = []
    for a, b in zip(point, other):
        if a is None:
            out.append(None)
        else:
            a = a.copy()
            a[rows] = b
            out.append(a)
    return Point(*out)


def _rejected_point(n: int, d: int, m: int, with_gradient: bool) -> Point:
    return Point(np.full(n, np.inf), np.zeros((n, d)) if with_gradient else None,
                 np.zeros((n, m)), np.zeros((n, m, d)), np.zeros(n, dtype=bool))


def _resolve_proposal(proposal: str, target: ConstrainedTarget) -> str:
    if proposal not in PROPOSALS:
        raise ValueError(f"`proposal` must be one of {PROPOSALS}, got {proposal!r}")
    flat = target.num_equalities == 0 or target.linear_equalities
    if proposal == "auto":
        return "langevin" if flat and target.has_gradient else "random_walk"
    if proposal == "langevin" and not flat:
        raise ValueError("`proposal`='langevin' is for targets without equality constraints "
                         f"or with linear ones; this one has {target.num_equalities} "
                         "nonlinear equality rows (use 'random_walk', the projected move on "
                         "{h = 0})")
    if proposal == "langevin" and not target.has_gradient:
        raise ValueError("`proposal`='langevin' needs the cost gradient, which this target "
                         "does not give (use 'random_walk')")
    return proposal


def initial_step_size(X: np.ndarray, num_tangent: int, proposal: str) -> float:
    """A first step size from the particles' spread: the median per-coordinate standard
    deviation times the Gaussian-target optimum of the proposal (about 2.38 / sqrt(k) for a
    random walk in k tangent dimensions, 1.65 k^(-1/6) for Langevin; Roberts & Rosenthal
    2001); a tenth of the particles' size when they coincide. The burn-in corrects it."""
    k = max(int(num_tangent), 1)
    scale = float(np.median(np.std(X, axis=0))) if X.shape[0] > 1 else 0.0
    size = 1.0 + float(np.median(np.abs(X))) if X.size else 1.0
    if not (np.isfinite(scale) and scale > 1e-8 * size):
        scale = 0.1 * size       # the particles coincide: no spread to learn from
    factor = 1.65 * k ** (-1.0 / 6.0) if proposal == "langevin" else 2.38 / np.sqrt(k)
    return scale * factor


def init_chains(target: ConstrainedTarget, X: np.ndarray, step,
                with_gradient: bool = True) -> ChainState:
    """The state at ``X`` (rows assumed in the support, equalities satisfied to the
    projection tolerance) with step sizes ``step`` (scalar or (n,)); ``with_gradient=False``
    leaves the cost gradient out where the target can (a random-walk chain), and the
    chain's later points then leave it out too."""
    X = np.array(X, dtype=float)
    step = np.broadcast_to(np.asarray(step, dtype=float), (X.shape[0],)).copy()
    point = (target.point_without_gradient
             if not with_gradient and target.point_without_gradient is not None
             else target.point)
    return ChainState(X, point(X), step)


def metropolis_move(target: ConstrainedTarget, state: ChainState, alpha: float,
                    rng: np.random.Generator, proposal: str = "random_walk",
                    projection_tolerance: float = 1e-10, max_newton: int = 30,
                    reverse_tolerance: float = 1e-3, active: Optional[np.ndarray] = None,
                    reflect: bool = True) -> Tuple[ChainState, MoveInfo]:
    """One Metropolis-adjusted move of every particle (see the module docstring).

    ``proposal`` is ``"random_walk"`` or ``"langevin"`` (resolved, not ``"auto"``);
    ``reverse_tolerance`` is the reverse projection's allowed miss of the start point, in
    units of the particle's step size; ``active`` (n,) bool marks the particles that move
    (the others are left as they are); ``reflect`` folds a proposal without equalities back
    into the target's box (:func:`reflect_into_box`, with the folded proposal density in the
    ratio) instead of rejecting it. The random draws are the same whatever ``active`` is, so
    a seeded ``rng`` gives the same chain.
    """
    X, P, s = state.X, state.point, state.step
    n, d = X.shape
    m = P.equalities.shape[1]
    xi = rng.standard_normal((n, d))
    free = free_coordinates(target)
    if free is not None:
        # The chain lives on the free coordinates: no step, drift or normal along a fixed one.
        xi = xi * free
    gradient = P.gradient if free is None or P.gradient is None else P.gradient * free
    normals = P.jacobian if free is None else P.jacobian * free
    log_u = np.log(rng.uniform(size=n))
    active = np.ones(n, dtype=bool) if active is None else np.asarray(active, dtype=bool)
    s2 = s[:, None] ** 2
    box = (reflect and not m and target.lower is not None
           and bool(np.any(np.isfinite(target.lower)) or np.any(np.isfinite(target.upper))))
    if proposal == "langevin":
        if m:
            # On an affine set the drift and the noise are tangent, and the proposal stays
            # on it: a Gaussian on the set, no projection.
            gradient = tangent_part(normals, gradient)
            xi = tangent_part(normals, xi)
        with np.errstate(invalid="ignore", over="ignore"):
            mean_x = X - 0.5 * s2 * alpha * gradient
            Y = mean_x + s[:, None] * xi
        ok = active.copy()
    else:
        mean_x = X
        V = s[:, None] * xi
        Y, ok = X + V, active.copy()
    if box:
        Y, inside = reflect_into_box(Y, target.lower, target.upper)
        ok &= inside
    elif proposal != "langevin":
        if m:
            rows = np.flatnonzero(active)
            V[rows] = tangent_part(normals[rows], V[rows])
            Y_rows, ok_rows = project_along_normals(target.equalities, X[rows] + V[rows],
                                                    normals[rows], projection_tolerance,
                                                    max_newton, target.equality_values)
            Y[rows], ok[rows] = Y_rows, ok_rows
    rows = np.flatnonzero(ok)
    Q = _rejected_point(n, d, m, P.gradient is not None)
    point = (target.point if P.gradient is not None or target.point_without_gradient is None
             else target.point_without_gradient)
    if rows.size:
        Q = _put(Q, rows, point(Y[rows]))
    ok &= Q.allowed
    with np.errstate(invalid="ignore", over="ignore"):
        if proposal == "langevin":
            grad_y = Q.gradient if free is None else Q.gradient * free
            if m:
                grad_y = tangent_part(normals, np.where(ok[:, None], grad_y, 0.0))
            mean_y = Y - 0.5 * s2 * alpha * np.where(ok[:, None], grad_y, 0.0)
        else:
            mean_y = Y
        if box:
            log_q = (log_folded_density(X, mean_y, s, target.lower, target.upper)
                     - log_folded_density(Y, mean_x, s, target.lower, target.upper))
            W = None
        elif proposal == "langevin":
            log_q = (np.sum((Y - mean_x) ** 2, 1) - np.sum((X - mean_y) ** 2, 1)) / (2 * s2[:, 0])
            W = None
        else:
            W = X - Y
            if m and rows.size:
                good = np.flatnonzero(ok)
                W[good] = tangent_part(_masked(Q.jacobian[good], free), W[good])
            log_q = (np.sum(V ** 2, 1) - np.sum(W ** 2, 1)) / (2 * s2[:, 0])
        log_ratio = -alpha * (Q.cost - P.cost) + log_q
    log_ratio = np.where(ok & np.isfinite(log_ratio), log_ratio, -np.inf)
    probability = np.exp(np.minimum(log_ratio, 0.0))
    accept = ok & (log_u < log_ratio)
    reverse_rejected = np.zeros(n, dtype=bool)
    if m and proposal != "langevin" and accept.any():
        idx = np.flatnonzero(accept)
        back, ok_back = project_along_normals(target.equalities, Y[idx] + W[idx],
                                              _masked(Q.jacobian[idx], free),
                                              projection_tolerance,
                                              max_newton, target.equality_values)
        miss = np.max(np.abs(back - X[idx]), axis=1)
        returned = ok_back & (miss <= reverse_tolerance * s[idx])
        accept[idx[~returned]] = False
        probability[idx[~returned]] = 0.0
        reverse_rejected[idx[~returned]] = True
    X_new = np.where(accept[:, None], Y, X)
    P_new = _put(P, accept, _take(Q, accept)) if accept.any() else P
    reach = np.where(ok, np.linalg.norm(np.nan_to_num(Y - X), axis=1), 0.0)
    distance = np.where(accept, reach, 0.0)
    return ChainState(X_new, P_new, s), MoveInfo(accept, probability, distance,
                                                 reverse_rejected, reach)


def search_step_size(target: ConstrainedTarget, state: ChainState, alpha: float,
                     rng: np.random.Generator, proposal: str, target_acceptance: float,
                     active: Optional[np.ndarray] = None, reflect: bool = True,
                     max_doublings: int = 12, **move_options) -> Tuple[float, int]:
    """A first step size shared by every particle, grown before the moves on trial
    proposals that move nothing: doubled while the particles' mean acceptance probability
    stays above ``target_acceptance`` (the doubling half of Hoffman & Gelman 2014, Alg. 4,
    pooled over the particles); the geometric mean of the last two tried.

    A set that has collapsed (SVGD's under-spread in dimension, a pile on a face) gives a
    first step from too little spread, which the burn-in's shrinking gains grow too slowly;
    a step 2^k too short costs k + 1 batched evaluations here. It halves the step only
    while almost nothing would move (mean acceptance below a tenth of the goal: a set
    coinciding at a point where the target is concentrated far below that spread), not
    down to the goal: particles on an inequality's face reject half the proposals at any
    step, and halving for them would stop every chain; a step a little too long is left to
    the burn-in. Returns the step and the number of trials."""
    active = (np.ones(state.X.shape[0], dtype=bool) if active is None
              else np.asarray(active, dtype=bool))
    step = float(np.median(state.step[active]))
    shrinking = None
    for tries in range(1, max_doublings + 1):
        _, info = metropolis_move(target, state._replace(step=np.full_like(state.step, step)),
                                  alpha, rng, proposal, active=active, reflect=reflect,
                                  **move_options)
        accepted = float(np.mean(info.probability[active]))
        if shrinking is None:
            shrinking = accepted < 0.1 * target_acceptance
        if shrinking:
            if accepted >= 0.1 * target_acceptance:
                return step, tries
            step *= 0.5
            continue
        if not accepted > target_acceptance:
            return (float(step / np.sqrt(2.0)) if tries > 1 else step), tries
        step *= 2.0
    return (step if shrinking else step / 2.0), max_doublings


#: The split of the jump-distance adaptation: half the particles try the step times
#: e^0.25, half divided by it.
_SPLIT = 0.25


def adapt_to_jump_distance(step: float, gain_signs: np.ndarray, probability: np.ndarray,
                           proposal_distance: np.ndarray, iteration: int,
                           rate: float = 2.0) -> float:
    """One Robbins-Monro step on log s toward the largest expected squared jump
    sum_i prob_i |y_i - x_i|^2 (Pasarica & Gelman 2010): the particles with ``gain_signs``
    +1 tried s e^0.25, those with -1 tried s e^-0.25, and log s moves toward the better
    half by at most ``rate / sqrt(t + 1)`` times the split (halved when no proposal of either
    half was accepted). Unlike a target acceptance rate
    it does not ask every particle to accept equally: particles on an inequality's face or
    in a corner, which reject about half of all proposals at any step, do not shrink the
    step of the rest to nothing (the optimum it finds on a smooth target is the usual one,
    about 0.23 acceptance for a random walk and 0.57 for Langevin)."""
    jump = probability * proposal_distance ** 2
    up, down = gain_signs > 0, gain_signs < 0
    if not (up.any() and down.any()):
        return step
    a, b = float(np.mean(jump[up])), float(np.mean(jump[down]))
    if not (np.isfinite(a) and np.isfinite(b)):
        return step
    if a + b <= 0.0:
        return 0.5 * step          # nothing moved at either size: no slope to follow
    return float(step * np.exp(_SPLIT * rate / np.sqrt(iteration + 1.0) * (a - b) / (a + b)))


def adapt_step_size(step: np.ndarray, probability: np.ndarray, target_acceptance: float,
                    iteration: int, rate: float = 2.0) -> np.ndarray:
    """Robbins-Monro on log s per particle: ``log s += rate (prob - target) / sqrt(t + 1)``
    at move t (a particle that accepts more than the target lengthens its step). A move
    changes a step by at most a factor ``exp(rate)``, and the gains shrink, so a first step
    off by a factor 10 is corrected within about ten moves."""
    gain = rate / np.sqrt(iteration + 1.0)
    return step * np.exp(gain * (probability - target_acceptance))


class ChainRun(NamedTuple):
    """What :func:`run_chains` returns: the final state, the recorded particles
    ``(num_records, n, d)`` (the start first; empty when not recording), the acceptance
    rate over the burn-in and over the fixed-step moves (NaN when there were none), each
    particle's number of accepted fixed-step moves (n,), the mean distance of an accepted
    move, how many moves the reverse-projection check rejected, the particles when the
    fixed-step moves began (n, d), and each particle's accepted burn-in moves (n,)."""

    state: ChainState
    samples: np.ndarray
    burn_in_acceptance: float
    acceptance: float
    num_accepted: np.ndarray
    mean_accepted_distance: float
    num_reverse_rejected: int
    start_of_sampling: Optional[np.ndarray] = None
    num_accepted_burn_in: Optional[np.ndarray] = None
    jumps: Optional["JumpRecord"] = None


class JumpRecord(NamedTuple):
    """The mode jumps of a :func:`run_chains` call: their acceptance rate, and for the
    jumps after the burn-in each proposal's log importance weight and mode (flattened over
    particles and moves), and each particle's mode at the end."""

    acceptance: float
    log_weights: np.ndarray
    proposal_modes: np.ndarray
    final_modes: np.ndarray
    num_accepted: np.ndarray


def run_chains(target: ConstrainedTarget, state: ChainState, alpha: float, num_moves: int,
               rng: np.random.Generator, burn_in: int = 0, proposal: str = "random_walk",
               target_acceptance: float = 0.4, projection_tolerance: float = 1e-10,
               max_newton: int = 30, active: Optional[np.ndarray] = None,
               record_every: Optional[int] = None, reflect: bool = True,
               adaptation: str = "shared", jumps=None,
               adaptation_offset: int = 0) -> ChainRun:
    """``num_moves`` moves of every chain, the step size adapted during the first ``burn_in``
    of them (:func:`adapt_step_size`) and fixed after; ``record_every`` k keeps the particles
    every k moves (and the start); ``reflect`` as in :func:`metropolis_move`.

    ``adaptation="jump_distance"`` adapts one step for all chains toward the largest
    expected squared jump (:func:`adapt_to_jump_distance`). ``"shared"`` adapts one step
    for all chains on their mean acceptance probability, so a chain's step barely depends
    on where that chain is (each burn-in move then nearly keeps the target).
    ``"per_particle"`` adapts each chain's step on its own acceptance: from a collapsed set
    the chains near the centre take longer steps and the set spreads out sooner, but a
    chain in a region of low acceptance (near a face, in a tail) keeps a shorter step
    after the burn-in and lags behind.

    ``jumps`` (a ``modes.ModeMixture``) adds after every move a jump of every chain between
    the modes (``modes.jump``), the mixture held fixed; ``adaptation_offset`` is the number
    of adapting moves made before this call (the Robbins-Monro gain goes on from there)."""
    if adaptation not in ADAPTATIONS:
        raise ValueError(f"`adaptation` must be one of {ADAPTATIONS}, got {adaptation!r}")
    if not (isinstance(num_moves, (int, np.integer)) and num_moves >= 0):
        raise ValueError(f"`num_moves` must be an int >= 0, got {num_moves!r}")
    if not (isinstance(burn_in, (int, np.integer)) and 0 <= burn_in <= num_moves):
        raise ValueError(f"`burn_in` must be an int in [0, num_moves={num_moves}], got "
                         f"{burn_in!r}")
    n = state.X.shape[0]
    active = np.ones(n, dtype=bool) if active is None else np.asarray(active, dtype=bool)
    samples = [state.X.copy()] if record_every else []
    burn_rate, rate, distances = [], [], []
    num_accepted = np.zeros(n, dtype=int)
    num_accepted_burn_in = np.zeros(n, dtype=int)
    num_reverse_rejected = 0
    start_of_sampling = state.X.copy()
    tally = None if jumps is None else _JumpTally(target, jumps, state, active,
                                                  projection_tolerance, max_newton)
    for t in range(num_moves):
        if t == burn_in:
            start_of_sampling = state.X.copy()
        adapting = t < burn_in
        split = adapting and adaptation == "jump_distance"
        if split:
            signs = np.where(rng.uniform(size=n) < 0.5, -1.0, 1.0)
            shared = float(np.median(state.step[active])) if active.any() else 1.0
            state = state._replace(step=np.where(active, shared * np.exp(_SPLIT * signs),
                                                 state.step))
        state, info = metropolis_move(target, state, alpha, rng, proposal,
                                      projection_tolerance, max_newton, active=active,
                                      reflect=reflect)
        moved = info.accepted[active]
        (burn_rate if adapting else rate).append(moved.mean() if moved.size else np.nan)
        if adapting:
            iteration = t + adaptation_offset
            step = (np.where(active, adapt_to_jump_distance(
                shared, signs[active], info.probability[active],
                info.proposal_distance[active], iteration), state.step) if split
                else _adapted_by_acceptance(state.step, info.probability, active, adaptation,
                                            target_acceptance, iteration))
            state = state._replace(step=step)
            num_accepted_burn_in += info.accepted
        else:
            num_accepted += info.accepted
        distances.append(info.distance[info.accepted])
        num_reverse_rejected += int(info.reverse_rejected.sum())
        if tally is not None:
            state = tally.jump(state, info.accepted, alpha, rng, record=not adapting)
        if record_every and (t + 1) % record_every == 0:
            samples.append(state.X.copy())
    accepted_distances = np.concatenate(distances) if distances else np.zeros(0)
    return ChainRun(state, np.array(samples),
                    float(np.mean(burn_rate)) if burn_rate else float("nan"),
                    float(np.mean(rate)) if rate else float("nan"), num_accepted,
                    float(accepted_distances.mean()) if accepted_distances.size else 0.0,
                    num_reverse_rejected,
                    start_of_sampling if burn_in < num_moves else state.X.copy(),
                    num_accepted_burn_in, None if tally is None else tally.record(state))


def _adapted_by_acceptance(step, probability, active, adaptation, target_acceptance,
                           iteration):
    """The steps after one burn-in move adapted on the acceptance: the particles' mean
    (``"shared"``) or each one's own (``"per_particle"``)."""
    if adaptation == "shared" and active.any():
        probability = np.full(step.shape[0], np.mean(probability[active]))
    return np.where(active, adapt_step_size(step, probability, target_acceptance, iteration),
                    step)


class _JumpTally:
    """The mode jumps of a :func:`run_chains` call: log Q at the chains (kept current after
    their local moves), the jumps, and what the check needs of them."""

    def __init__(self, target, mixture, state, active, projection_tolerance, max_newton):
        self.target, self.mixture, self.active = target, mixture, active
        self.options = (projection_tolerance, max_newton)
        n = state.X.shape[0]
        self.log_q = np.full(n, -np.inf)
        self.log_q[active] = self._density(state, np.flatnonzero(active))[0]
        self.weights, self.modes = [], []
        self.tried = self.taken = 0
        self.accepted = np.zeros(n, dtype=int)

    def _density(self, state, rows):
        from .modes import log_mode_density
        return log_mode_density(self.target, self.mixture, state.X[rows],
                                state.point.jacobian[rows] if self.target.num_equalities
                                else None, None, *self.options)

    def jump(self, state, moved, alpha, rng, record: bool):
        from .modes import jump
        changed = np.flatnonzero(moved & self.active)
        if changed.size:
            self.log_q[changed] = self._density(state, changed)[0]
        state, self.log_q, info = jump(self.target, state, self.mixture, self.log_q, alpha,
                                       rng, self.active, *self.options)
        self.tried += int(self.active.sum())
        self.taken += int(info.accepted[self.active].sum())
        self.accepted += info.accepted
        if record:
            self.weights.append(info.log_weights[self.active])
            self.modes.append(info.modes[self.active])
        return state

    def record(self, state) -> JumpRecord:
        final_modes = np.full(state.X.shape[0], -1)
        if self.active.any():
            final_modes[self.active] = self._density(state, np.flatnonzero(self.active))[1]
        return JumpRecord(self.taken / self.tried if self.tried else float("nan"),
                          np.concatenate(self.weights) if self.weights else np.zeros(0),
                          np.concatenate(self.modes) if self.modes else np.zeros(0, int),
                          final_modes, self.accepted)


# ---------------------------------------------------------------------------- finish part
@dataclass(frozen=True)
class MetropolisMoves:
    """Finish part: ``num_moves`` Metropolis-adjusted constrained moves of every particle
    toward exp(-alpha f) on the feasible set (see the module docstring).

    Parameters
    ----------
    alpha : float, optional
        The target's inverse temperature; None (default): the run's ``SvgdOptions.alpha``,
        which ``SvgdSolver`` fills in.
    num_moves : int
        Moves per particle, burn-in included.
    burn_in : int, optional
        The first moves, during which each particle's step size adapts toward
        ``target_acceptance``; ``num_moves // 2`` by default. Only the moves after it leave
        the target exactly invariant.
    proposal : str
        ``"auto"`` (Langevin without equalities, the projected random walk with them),
        ``"random_walk"`` or ``"langevin"``.
    target_acceptance : float, optional
        0.4 for the random walk and 0.55 for Langevin by default (near their optima for a
        Gaussian target in a few to many dimensions, 0.23-0.44 and 0.57).
    step_size : float, optional
        The first step size of every particle; by default from the particles' spread
        (:func:`initial_step_size`), then doubled on trial proposals while the mean
        acceptance probability stays above ``target_acceptance`` (``search_step``,
        :func:`search_step_size`).
    search_step : bool
        Grow the first step by that search (only without ``step_size``).
    adaptation : str
        ``"jump_distance"`` (one step for all particles, adapted during the burn-in toward
        the largest expected squared jump, :func:`adapt_to_jump_distance`), ``"shared"``
        (one step adapted on the particles' mean acceptance toward
        ``target_acceptance``) or ``"per_particle"`` (each particle's on its own); see
        :func:`run_chains`.
    reflect : bool
        Without equalities, fold a proposal that leaves the box back into it (with the folded
        proposal density in the ratio, so the move stays exact) instead of rejecting it: a
        particle on a face then moves as freely as one inside. With equalities the box is by
        rejection.
    projection_tolerance : float, optional
        ``max |h|`` the projection's Newton iterations reach; ``1e-3 * tolerance`` (at least
        1e-12) by default, so a moved particle satisfies the equalities well within the
        run's tolerance.

    max_sampling_factor : int
        While the fixed-step moves have not mixed (the smallest jump ratio below
        ``discrepancy.MIXING_LIMIT`` or more than ``STUCK_LIMIT`` of the particles never
        moved, the set not drifting) and the rate so far says this many times the first
        number of moves would, as many again are run with the same kernel: a set in a tight
        corner of the feasible set gets the moves it needs, a set that mixes, or that could
        not in the budget, pays nothing more. 1 never extends.

    A particle whose start violates the constraints by more than the run's tolerance, or
    that cannot be put on ``{h = 0}`` to the projection tolerance, is left where it is and
    counted in the report; a particle is never left less feasible than the tolerance.

    The report's ``"chains"`` (n, draws, d) are each particle's states after its fixed-step
    moves (at most ``MAX_RECORDED_DRAWS``, evenly thinned beyond that): the Markov chains
    ``SvgdResult.to_inference_data`` hands to ArviZ.
    """

    alpha: Optional[float] = None
    num_moves: int = 20
    burn_in: Optional[int] = None
    proposal: str = "auto"
    target_acceptance: Optional[float] = None
    step_size: Optional[float] = None
    projection_tolerance: Optional[float] = None
    max_newton: int = 30
    reflect: bool = True
    search_step: bool = True
    adaptation: str = "jump_distance"
    jumps: Optional[ModeJumps] = ModeJumps()
    max_sampling_factor: int = 4
    name = "metropolis"

    def __post_init__(self):
        if self.alpha is not None and not (np.isfinite(self.alpha) and self.alpha > 0):
            raise ValueError(f"`alpha` of MetropolisMoves must be positive, got {self.alpha!r}")
        if not (isinstance(self.num_moves, (int, np.integer)) and self.num_moves >= 0):
            raise ValueError(f"`num_moves` of MetropolisMoves must be an int >= 0, got "
                             f"{self.num_moves!r}")
        if self.burn_in is not None and not (isinstance(self.burn_in, (int, np.integer))
                                             and 0 <= self.burn_in <= self.num_moves):
            raise ValueError(f"`burn_in` of MetropolisMoves must be an int in [0, num_moves="
                             f"{self.num_moves}], got {self.burn_in!r}")
        if self.proposal not in PROPOSALS:
            raise ValueError(f"`proposal` of MetropolisMoves must be one of {PROPOSALS}, got "
                             f"{self.proposal!r}")
        if self.target_acceptance is not None and not 0 < self.target_acceptance < 1:
            raise ValueError(f"`target_acceptance` of MetropolisMoves must be in (0, 1), got "
                             f"{self.target_acceptance!r}")
        if self.adaptation not in ADAPTATIONS:
            raise ValueError(f"`adaptation` of MetropolisMoves must be one of {ADAPTATIONS}, "
                             f"got {self.adaptation!r}")
        if self.step_size is not None and not (np.isfinite(self.step_size)
                                               and self.step_size > 0):
            raise ValueError(f"`step_size` of MetropolisMoves must be positive, got "
                             f"{self.step_size!r}")
        if not (isinstance(self.max_sampling_factor, (int, np.integer))
                and self.max_sampling_factor >= 1):
            raise ValueError(f"`max_sampling_factor` of MetropolisMoves must be an int >= 1, "
                             f"got {self.max_sampling_factor!r}")

    def __call__(self, problem, X, tolerance, rng=None):
        rng = rng if rng is not None else np.random.default_rng(0)
        X = np.asarray(X, dtype=float)
        # A proposal where the program has no finite value is rejected, not an error (the
        # Drake adapter raises on non-finite values unless told to mark them).
        mode = getattr(problem, "nonfinite", None)
        if mode is not None:
            problem.nonfinite = "mark"
        try:
            return self._run(problem, X, tolerance, rng)
        finally:
            if mode is not None:
                problem.nonfinite = mode

    def _run(self, problem, X, tolerance, rng):
        if self.alpha is None:
            raise ValueError("MetropolisMoves needs `alpha` (SvgdSolver fills in the run's; "
                             "called directly, pass MetropolisMoves(alpha=...))")
        n, d = X.shape
        target = target_from_problem(problem)
        proposal = _resolve_proposal(self.proposal, target)
        projection_tolerance = (self.projection_tolerance if self.projection_tolerance
                                is not None else max(1e-3 * tolerance, 1e-12))
        eligible = target.violation(X) <= tolerance
        num_infeasible_start = int(n - eligible.sum())
        start = X.copy()
        num_off_manifold = 0
        if target.num_equalities and eligible.any():
            # The chain lives on {h = 0} to the projection tolerance: put the starts there
            # (a move of the order of the run's tolerance).
            rows = np.flatnonzero(eligible)
            _, J = target.equalities(X[rows])
            polished, ok = project_along_normals(target.equalities, X[rows],
                                                 _masked(J, free_coordinates(target)),
                                                 projection_tolerance, self.max_newton)
            ok &= target.violation(polished) <= tolerance
            start[rows[ok]] = polished[ok]
            eligible[rows[~ok]] = False
            num_off_manifold = int((~ok).sum())
        report = {"name": self.name, "proposal": proposal, "num_moves": int(self.num_moves),
                  "num_infeasible_start": num_infeasible_start,
                  "num_off_manifold": num_off_manifold}
        if not eligible.any() or self.num_moves == 0:
            return X.copy(), {**report, "chains": np.zeros((n, 0, d)), "num_moved": 0,
                              "acceptance_rate": float("nan"),
                              "burn_in_acceptance_rate": float("nan"),
                              "mean_move_distance": 0.0, "max_move_distance": 0.0,
                              "median_step_size": float("nan"), "num_modes": 1}
        burn_in = self.num_moves // 2 if self.burn_in is None else int(self.burn_in)
        accept_goal = (self.target_acceptance if self.target_acceptance is not None
                       else 0.55 if proposal == "langevin" else 0.4)
        hessian = getattr(problem, "constant_cost_hessian", None)
        hessian = hessian() if callable(hessian) else None
        # Two stretches: the first half of the burn-in in coordinates and modes fitted to
        # the start, the rest in coordinates and modes fitted to where it ended (held
        # fixed from there: only moves with fixed parts leave the target invariant).
        first_stretch = burn_in // 2 if burn_in >= 4 else 0
        rows = np.flatnonzero(eligible)
        current, step, num_trials, offset = start, None, 0, 0
        stretches = []
        unjumped = 0       # modes between which no jump was accepted in the first stretch
        for length, adapting in ((first_stretch, first_stretch),
                                 (int(self.num_moves) - first_stretch, burn_in - first_stretch)):
            if length == 0:
                continue
            chain, metric, mixture = self._parts(target, current[rows], hessian)
            if stretches and mixture is not None and stretches[-1][0].jumps is not None \
                    and stretches[-1][0].jumps.acceptance == 0.0:
                # A mixture none of whose proposals was accepted cannot move mass between
                # the modes, nor weigh them: its jumps would only cost evaluations.
                unjumped, mixture = mixture.num_modes, None
            Z = metric.to_chain(current)
            state = init_chains(chain, Z, 1.0, with_gradient=proposal == "langevin")
            free = free_coordinates(chain)
            num_free = d if free is None else int(free.sum())
            if self.step_size is not None and step is None:
                step = float(self.step_size)
            elif self.step_size is None:
                # In coordinates fitted to the set the first step follows from its spread
                # again; the search then grows it (a set still far from the target's
                # concentration gives the first stretch a step that is too long).
                step = initial_step_size(Z[rows] if free is None else Z[rows][:, free > 0],
                                         num_free - target.num_equalities, proposal)
            else:
                step *= stretches[-1][1].scale_ratio(metric, free)
            if self.step_size is None and self.search_step:
                step, trials = search_step_size(
                    chain, state._replace(step=np.full(n, step)), self.alpha, rng, proposal,
                    accept_goal, active=eligible, reflect=self.reflect,
                    projection_tolerance=projection_tolerance, max_newton=self.max_newton)
                num_trials += trials
            if not stretches:
                first_step = step
            state = state._replace(step=np.full(n, step))
            run = run_chains(chain, state, self.alpha, length, rng, burn_in=adapting,
                             proposal=proposal, target_acceptance=accept_goal,
                             projection_tolerance=projection_tolerance,
                             max_newton=self.max_newton, active=eligible, reflect=self.reflect,
                             adaptation=self.adaptation, jumps=mixture,
                             adaptation_offset=offset,
                             record_every=_record_every(length - adapting))
            offset += adapting
            step = float(np.median(run.state.step[eligible]))
            current = np.where(eligible[:, None], metric.to_problem(run.state.X), current)
            stretches.append((run, _MetricScale(metric), mixture))
        run, scale, mixture = stretches[-1]
        metric = scale.metric
        sampling = int(self.num_moves) - burn_in
        run, extra = self._extended(chain, run, metric, mixture, sampling, eligible, rng,
                                    proposal, accept_goal, projection_tolerance)
        if extra:
            stretches[-1] = (run, scale, mixture)
            current = np.where(eligible[:, None], metric.to_problem(run.state.X), current)
        num_moves = int(self.num_moves) + extra
        sampling += extra
        X_new = np.where(eligible[:, None], current, X)
        # Every accepted point is in the support; this guards the contract regardless.
        worse = target.violation(X_new) > np.maximum(tolerance, target.violation(X))
        X_new[worse] = X[worse]
        moved = np.linalg.norm(X_new - X, axis=1)
        keep = eligible & ~worse
        jumped = (run.jumps.num_accepted if run.jumps is not None else np.zeros(n, int))
        accepted = np.where(keep, run.num_accepted + (jumped if sampling else 0), 0)
        local_all = sum(r.num_accepted + r.num_accepted_burn_in for r, _, _ in stretches)
        accepted_all = np.where(keep, local_all + sum(
            r.jumps.num_accepted if r.jumps is not None else 0 for r, _, _ in stretches), 0)
        all_rate = (np.sum(np.where(keep, local_all, 0))
                    / max(eligible.sum() * num_moves, 1))
        first = np.where(keep[:, None], metric.to_problem(run.start_of_sampling), X)
        modes = start_modes = None
        if mixture is not None and run.jumps is not None and sampling:
            from .modes import log_mode_density, mode_check
            modes = mode_check(run.jumps.final_modes[keep], run.jumps.log_weights,
                               run.jumps.proposal_modes, mixture.num_modes,
                               run.jumps.acceptance)
            # The particles as they were given, against the same masses: a set whose
            # shares the jumps had to change was not the target's.
            chain = in_chain_coordinates(target, metric, self.alpha)
            given = log_mode_density(chain, mixture, metric.to_chain(X[keep]))[1]
            start_modes = mode_check(given, run.jumps.log_weights, run.jumps.proposal_modes,
                                     mixture.num_modes, run.jumps.acceptance)
        elif unjumped:
            from .modes import unchecked_modes
            modes = start_modes = unchecked_modes(unjumped)
        chains = _fixed_step_draws(run.samples, burn_in - first_stretch,
                                   _record_every(int(self.num_moves) - burn_in), metric, keep,
                                   X)
        return X_new, {**report,
                       "chains": chains,
                       # The final set under the fixed-step moves, and the set they started
                       # from under all of them (stein.discrepancy.move_trust).
                       "trust": move_trust(first, X_new, accepted, run.acceptance, sampling,
                                           modes),
                       "start_trust": move_trust(X, X_new, accepted_all, float(all_rate),
                                                 num_moves, start_modes),
                       "num_extra_moves": extra,
                       "num_moved": int(np.sum(moved > 0)),
                       "acceptance_rate": run.acceptance,
                       "burn_in_acceptance_rate": _mean_of_finite(
                           [r.burn_in_acceptance for r, _, _ in stretches]),
                       "mean_move_distance": float(moved[eligible].mean()),
                       "max_move_distance": float(moved.max()),
                       "mean_accepted_step": run.mean_accepted_distance,
                       "median_step_size": float(np.median(run.state.step[eligible])),
                       "first_step_size": float(first_step),
                       "num_step_trials": num_trials,
                       "num_reverse_rejected": int(sum(r.num_reverse_rejected
                                                       for r, _, _ in stretches)),
                       "num_reverted": int(worse.sum()),
                       "num_modes": (unjumped or 1) if mixture is None else mixture.num_modes,
                       "jump_acceptance_rate": (float("nan") if run.jumps is None
                                                else run.jumps.acceptance),
                       "modes": modes,
                       "chain_metric": "diagonal" if metric.diagonal else "full"}

    def _extended(self, chain, run: ChainRun, metric, mixture, sampling: int,
                  eligible: np.ndarray, rng, proposal: str, accept_goal: float,
                  projection_tolerance: float) -> Tuple[ChainRun, int]:
        """``run`` continued with the same fixed kernel, ``sampling`` moves at a time, while
        its fixed-step moves have not mixed and the set has not drifted (see
        ``max_sampling_factor``); returns the continued run and the moves added."""
        extra, stuck_before = 0, np.inf
        rows = np.flatnonzero(eligible)
        every = _record_every(sampling)
        while sampling and extra + sampling < self.max_sampling_factor * sampling:
            total = sampling + extra
            accepted = run.num_accepted + (run.jumps.num_accepted if run.jumps is not None
                                           else 0)
            trust = move_trust(metric.to_problem(run.start_of_sampling[rows]),
                               metric.to_problem(run.state.X[rows]), accepted[rows],
                               run.acceptance, total)
            # Whether the budget can mix the set at the rate seen so far: a jump ratio
            # grows about linearly in the moves while it is small, a stuck fraction s
            # falls to about s^k over k times the moves; one that did not fall will not.
            room = self.max_sampling_factor * sampling / total
            smallest = float(np.min(trust.jump_ratio, initial=1.0))
            jumps_short = smallest < MIXING_LIMIT
            stuck_short = trust.never_moved > STUCK_LIMIT
            if (not (jumps_short or stuck_short)
                    or trust.mean_drift >= DRIFT_LIMIT or trust.spread_drift >= DRIFT_LIMIT
                    or (jumps_short and smallest * room < MIXING_LIMIT)
                    or (stuck_short and (trust.never_moved ** room > STUCK_LIMIT
                                         or trust.never_moved >= stuck_before))):
                break
            stuck_before = trust.never_moved
            more = run_chains(chain, run.state, self.alpha, sampling, rng, burn_in=0,
                              proposal=proposal, target_acceptance=accept_goal,
                              projection_tolerance=projection_tolerance,
                              max_newton=self.max_newton, active=eligible,
                              reflect=self.reflect, adaptation=self.adaptation,
                              jumps=mixture, record_every=every)
            run = _continued(run, more, total, sampling)
            extra += sampling
        return run, extra

    def _parts(self, target: ConstrainedTarget, X: np.ndarray, hessian):
        """The chain's coordinates, the target in them and the mode mixture, fitted to the
        eligible particles ``X``."""
        free = free_coordinates(target)
        labels = (self.jumps.labels(X, free) if self.jumps is not None
                  else np.zeros(X.shape[0], dtype=int))
        metric = chain_metric(target, X, labels, hessian, self.alpha)
        chain = in_chain_coordinates(target, metric, self.alpha)
        mixture = None
        if self.jumps is not None and labels.max(initial=0) > 0:
            mixture = self.jumps.fit(chain, metric.to_chain(X), labels)
        return chain, metric, mixture


def _continued(run: ChainRun, more: ChainRun, done: int, added: int) -> ChainRun:
    """``run`` (``done`` fixed-step moves) followed by ``more`` (``added`` of them, no
    burn-in) as one run: counts added, rates weighted by moves, records appended."""
    def weighted(a: float, b: float) -> float:
        return float((a * done + b * added) / (done + added))

    samples = (np.concatenate([run.samples, more.samples[1:]]) if len(run.samples)
               else run.samples)
    jumps = run.jumps
    if jumps is not None and more.jumps is not None:
        jumps = JumpRecord(weighted(jumps.acceptance, more.jumps.acceptance),
                           np.concatenate([jumps.log_weights, more.jumps.log_weights]),
                           np.concatenate([jumps.proposal_modes, more.jumps.proposal_modes]),
                           more.jumps.final_modes, jumps.num_accepted + more.jumps.num_accepted)
    return run._replace(state=more.state, samples=samples,
                        acceptance=weighted(run.acceptance, more.acceptance),
                        num_accepted=run.num_accepted + more.num_accepted,
                        mean_accepted_distance=weighted(run.mean_accepted_distance,
                                                        more.mean_accepted_distance),
                        num_reverse_rejected=run.num_reverse_rejected
                        + more.num_reverse_rejected, jumps=jumps)


def _mean_of_finite(values) -> float:
    values = np.asarray(values, float)
    values = values[np.isfinite(values)]
    return float(values.mean()) if values.size else float("nan")


def _record_every(num_fixed_step_moves: int) -> Optional[int]:
    """Record every k-th move, k the smallest keeping at most ``MAX_RECORDED_DRAWS`` of the
    fixed-step moves; None (no recording) for a stretch without any."""
    if num_fixed_step_moves <= 0:
        return None
    return -(-num_fixed_step_moves // MAX_RECORDED_DRAWS)


def _fixed_step_draws(samples: np.ndarray, burn_in: int, every: Optional[int],
                      metric: ChainMetric, keep: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Each particle's chain after the burn-in, (n, draws, d) in the problem's coordinates.

    ``samples[j]`` of :func:`run_chains` follows move ``j * every - 1`` of the stretch, so
    the draws after the stretch's ``burn_in`` adapting moves start at
    ``j = ceil((burn_in + 1) / every)``. A particle the moves did not keep stays at its
    start ``X`` in every draw. No fixed-step move: (n, 0, d).
    """
    n, d = X.shape
    if every is None:
        return np.zeros((n, 0, d))
    draws = samples[-(-(burn_in + 1) // every):]
    if len(draws) > MAX_RECORDED_DRAWS:      # an extended run: thinned evenly again
        draws = draws[np.linspace(0, len(draws) - 1, MAX_RECORDED_DRAWS).round().astype(int)]
    draws = np.where(keep[None, :, None], metric.to_problem(draws), X[None])
    return np.ascontiguousarray(np.swapaxes(draws, 0, 1))


class _MetricScale(NamedTuple):
    """A chain metric and how a step in its coordinates compares with another's."""

    metric: ChainMetric

    def scale_ratio(self, other: ChainMetric, free: Optional[np.ndarray]) -> float:
        """The factor that keeps a step's length in the problem's coordinates when the chain
        moves from this metric's coordinates to ``other``'s: the ratio of the geometric mean
        scales of the two maps on the free coordinates."""
        idx = (np.arange(other.L.shape[0]) if free is None else np.flatnonzero(free > 0))
        if idx.size == 0:
            return 1.0
        _, old = np.linalg.slogdet(self.metric.L[np.ix_(idx, idx)])
        _, new = np.linalg.slogdet(other.L[np.ix_(idx, idx)])
        ratio = float(np.exp((old - new) / idx.size))
        return ratio if np.isfinite(ratio) and ratio > 0 else 1.0
