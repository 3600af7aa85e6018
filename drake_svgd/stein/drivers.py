"""The Q and p drivers: one Stein step shared by both, inner and outer loops.

With U_i = alpha f(y_i) + L_theta(y_i) - log|det m'(x_i)| (y = m(x) the box map; the
log-determinant is 0 under projection), both methods move particles along

* Q method (paper Alg. 1): phi_i = stein(K, -alpha grad f)_i - grad L_theta_i(x_i);
  theta is per particle and the box is a projection after each step;
* p method (paper Alg. 2): phi_i = stein(K, -grad U)_i; theta is shared by all particles
  (pooled over particles in the outer update) and the box is a map m or inequality rows;

where stein(K, G) = (K G + repulsion) / n. The line search objective is sum_i U_i in both.
The inner loop runs until the RMS displacement of ``inner_patience`` consecutive steps falls
below ``inner_tolerance`` times the particles' RMS spread (at least ``inner_min_steps``,
at most ``inner_max_steps``; a step that no step size passes ends it unconverged); then
theta is updated. The run succeeds when, at the end of an inner loop, every particle is feasible
to ``tolerance`` and that inner loop converged.

Opt-in (``cost_hessian``): a per-particle Gauss-Newton metric A_i = alpha D_i C D_i +
J_i^T diag(L'') J_i (C the cost's Hessian, D_i the box map's derivative, J_i the residual
Jacobians, L'' the formulation's curvature in each residual; in the p method smoothed over
neighbours by the kernel) replaces the constant preconditioner: phi_i <- A_i^-1 phi_i. A
stiff penalty then costs no more steps than a soft one (the stiff normal direction gets a
Newton step), and since every A_i is invertible the fixed points phi = 0 of the particle
system are unchanged. Opt-in
(``stationarity_tolerance``): the inner loop converges when the mean over particles of
phi_i . r_i (r_i the direction before A_i^-1 or P; with the Gauss-Newton metric the squared
Newton decrement, in units of U) stays below it for ``inner_patience`` steps: a test on the
direction, not on the step, so a small step from a grown penalty does not fake convergence
and no collapsed-step guard is needed.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable, List, NamedTuple, Optional

import numpy as np

from .box import Projection, make_box_handler
from .kernels import Kernel, _single_threaded_blas, stein_direction
from .problem import BatchedProblem, Evaluation, max_violation

__all__ = ["METHODS", "SteinSettings", "DriverOutput", "run_driver", "InequalityBox"]

METHODS = ("Q", "p")


@dataclass(frozen=True)
class SteinSettings:
    """Plain settings of a driver run (validated by ``SvgdOptions``)."""

    method: str = "Q"
    alpha: float = 1.0
    tolerance: float = 1e-6
    max_steps: int = 5000
    max_outer_iterations: int = 50
    inner_max_steps: int = 200
    inner_min_steps: int = 10
    inner_patience: int = 3
    collapsed_step_ratio: float = 1e-2
    inner_tolerance: float = 1e-4
    pooling: str = "min"
    box: str = "project"
    include_log_det: bool = True
    record_particles: bool = False
    preconditioner: Optional[np.ndarray] = None
    trust_radius: float = 0.2
    stop_when_saturated: bool = False
    before_step: Optional[Callable[[int], None]] = None
    cost_hessian: Optional[np.ndarray] = None
    stationarity_tolerance: Optional[float] = None


class StepRecord(NamedTuple):
    """What one Stein step reports (info, never needed by the next step)."""

    step_size: float
    num_trials: int
    accepted: bool
    displacement: float


@dataclass
class DriverOutput:
    particles: np.ndarray            # (n, d) in the problem space
    evaluation: Evaluation           # at those particles, with gradients
    violation: np.ndarray            # (n,)
    params: Any                      # formulation parameters at the end
    history: List[dict]
    num_steps: int
    num_outer_iterations: int
    inner_converged: bool
    num_evaluations: int
    wall_time: float


class InequalityBox:
    """Wrap a problem so its finite box sides become inequality rows and the box is free.

    Used by the p method with ``box="inequalities"``: the formulation then treats bounds like
    any other inequality.
    """

    def __init__(self, problem: BatchedProblem):
        self.inner = problem
        d = problem.num_vars
        self.num_vars = d
        self.num_equalities = problem.num_equalities
        lo, up = np.asarray(problem.lower, float), np.asarray(problem.upper, float)
        self._lo_idx = np.flatnonzero(np.isfinite(lo))
        self._up_idx = np.flatnonzero(np.isfinite(up))
        self._lo, self._up = lo[self._lo_idx], up[self._up_idx]
        self.num_inequalities = (problem.num_inequalities + self._lo_idx.size
                                 + self._up_idx.size)
        self.lower = np.full(d, -np.inf)
        self.upper = np.full(d, np.inf)
        rows = np.zeros((self._lo_idx.size + self._up_idx.size, d))
        rows[np.arange(self._lo_idx.size), self._lo_idx] = -1.0
        rows[self._lo_idx.size + np.arange(self._up_idx.size), self._up_idx] = 1.0
        self._box_jacobian = rows

    def evaluate(self, X: np.ndarray, gradients: bool = True) -> Evaluation:
        E = self.inner.evaluate(X, gradients)
        g_box = np.concatenate([self._lo - X[:, self._lo_idx], X[:, self._up_idx] - self._up],
                               axis=1)
        g = np.concatenate([E.inequalities, g_box], axis=1)
        Jg = None
        if gradients:
            Jg = np.concatenate([E.inequality_jacobian, np.broadcast_to(
                self._box_jacobian, (X.shape[0],) + self._box_jacobian.shape)], axis=1)
        return Evaluation(E.cost, E.equalities, g, E.cost_gradient, E.equality_jacobian, Jg)


class _ParticleSpace:
    """Evaluates the problem at particles x through the box handler y = m(x)."""

    def __init__(self, problem: BatchedProblem, box):
        self.problem = problem
        self.box = box
        self.num_evaluations = 0

    def evaluate(self, X: np.ndarray, gradients: bool):
        Y = self.box.to_problem(X)
        E = self.problem.evaluate(Y, gradients)
        self.num_evaluations += 1
        if gradients:
            for name, value in (("cost gradient", E.cost_gradient),
                                ("equality Jacobian", E.equality_jacobian),
                                ("inequality Jacobian", E.inequality_jacobian)):
                if not np.all(np.isfinite(value)):
                    bad = np.unique(np.argwhere(~np.isfinite(value))[:, 0])[:5]
                    raise FloatingPointError(
                        f"non-finite {name} at particles {bad.tolist()}: the problem's "
                        "gradients must be finite at every particle")
        if not np.all(np.isfinite(E.cost)):
            bad = np.flatnonzero(~np.isfinite(E.cost))[:5]
            raise FloatingPointError(f"non-finite cost at particles {bad.tolist()}")
        return Y, E


def _particle_gradients(E: Evaluation, dy_dx: np.ndarray):
    """Chain rule through the diagonal box map: d/dx = d/dy * m'(x)."""
    return (E.cost_gradient * dy_dx, E.equality_jacobian * dy_dx[:, None, :],
            E.inequality_jacobian * dy_dx[:, None, :])


def _spread(X: np.ndarray) -> float:
    s = float(np.sqrt(np.mean(np.sum((X - X.mean(axis=0)) ** 2, axis=1))))
    return s if s > 0 else 1.0


def run_driver(problem: BatchedProblem, X0: np.ndarray, *, settings: SteinSettings,
               formulation, kernel: Kernel, step_rule,
               progress: Optional[Callable[[dict], None]] = None,
               params=None) -> DriverOutput:
    """Run the Q or p method from initial particles ``X0`` (problem space, inside the box).

    ``params`` continues from given formulation parameters instead of ``formulation.init``.
    """
    if settings.method not in METHODS:
        raise ValueError(f"`method` must be one of {METHODS}, got {settings.method!r}")
    start = time.perf_counter()
    is_q = settings.method == "Q"
    n, d = X0.shape
    if settings.box == "inequalities":
        problem = InequalityBox(problem)
        box = Projection(problem.lower, problem.upper)
    else:
        box = make_box_handler(settings.box, problem.lower, problem.upper,
                               settings.include_log_det)
    space = _ParticleSpace(problem, box)
    m_h, m_g = problem.num_equalities, problem.num_inequalities
    if params is None:
        params = formulation.init(n if is_q else 1, m_h, m_g)

    alpha = settings.alpha
    P = P_inv = None
    if settings.preconditioner is not None:
        P = np.asarray(settings.preconditioner, dtype=float)
        if P.shape != (d, d) or not np.allclose(P, P.T) or np.any(np.linalg.eigvalsh(P) <= 0):
            raise ValueError(f"`preconditioner` must be a symmetric positive definite ({d}, {d}) "
                             f"matrix, got shape {P.shape}")
        P_inv = np.linalg.inv(P)
    C = None
    if settings.cost_hessian is not None:
        if P is not None:
            raise ValueError("give either `preconditioner` or `cost_hessian`, not both: the "
                             "Gauss-Newton metric built from `cost_hessian` replaces P")
        C = np.asarray(settings.cost_hessian, dtype=float)
        if C.shape != (d, d) or not np.allclose(C, C.T) or np.any(np.linalg.eigvalsh(C) <= 0):
            raise ValueError(f"`cost_hessian` must be a symmetric positive definite ({d}, {d}) "
                             f"matrix, got shape {C.shape}")
    stat_tol = settings.stationarity_tolerance
    if stat_tol is not None and not (np.isfinite(stat_tol) and stat_tol > 0):
        raise ValueError(f"`stationarity_tolerance` must be positive and finite, got {stat_tol}")
    X = box.project(box.to_particles(np.asarray(X0, float)))
    Y, E = space.evaluate(X, gradients=True)

    def potential(E_, log_det, params_):
        """Per-particle objective U_i and the formulation's residual derivatives."""
        L, dL_dh, dL_dg = formulation.evaluate(params_, E_.equalities, E_.inequalities)
        return alpha * E_.cost + L - log_det, dL_dh, dL_dg

    def objective(X_trial, indices=None):
        Y_t, E_t = space.evaluate(X_trial, gradients=False)
        p = params if indices is None else _take_params(params, indices)
        U_t, _, _ = potential(E_t, box.log_det(X_trial)[0], p)
        return U_t, None

    per_particle = getattr(step_rule, "needs_subset_objective", False)

    step_state = step_rule.init(X)
    # The collapse test compares a step with the largest of the whole run. Measured trade-off:
    # resetting it per inner loop lets Q-AL on the trajectory problem converge (a grown penalty
    # shrinks the step for good reason), but stops the hybrid on the 2D example early (EMD
    # 1.31x the noise floor instead of 0.90x). A step-free stationarity test is the fix.
    largest_step = 0.0
    history: List[dict] = []
    num_steps = 0
    outer = 0
    inner_converged = False
    last_record = StepRecord(float("nan"), 0, False, float("nan"))
    # First gradient step after which every particle was feasible (None: not yet).
    first_feasible = (0 if np.all(max_violation(E, Y, problem.lower, problem.upper)
                                  <= settings.tolerance) else None)
    if settings.record_particles:
        history.append(_history_entry(0, 0, 0, Y, E, box, params, formulation, last_record,
                                      start, True, settings, None, first_feasible))
    stale = False  # E lags X (only with before_step: see below)
    while True:
        inner_steps = 0
        quiet_steps = 0
        inner_converged = False
        while inner_steps < settings.inner_max_steps and num_steps < settings.max_steps:
            if settings.before_step is not None:
                # A stochastic objective (e.g. ICP's fresh point subset) changes here, once per
                # step; the particles are evaluated on the new objective only.
                settings.before_step(num_steps)
                Y, E = space.evaluate(X, gradients=True)
                stale = False
            log_det, grad_log_det = box.log_det(X)
            U, dL_dh, dL_dg = potential(E, log_det, params)
            dy_dx = box.derivative(X)
            df, Jh, Jg = _particle_gradients(E, dy_dx)
            grad_L = (np.einsum("nm,nmd->nd", dL_dh, Jh) + np.einsum("nm,nmd->nd", dL_dg, Jg))
            grad_U = alpha * df + grad_L - grad_log_det
            if not np.all(np.isfinite(grad_U)):
                bad = np.unique(np.argwhere(~np.isfinite(grad_U))[:, 0])[:5]
                raise FloatingPointError(
                    f"non-finite gradient of the {formulation.name} objective at particles "
                    f"{bad.tolist()} (a barrier evaluated outside its domain?)")
            k_eval = kernel(X)
            if is_q:
                phi = stein_direction(k_eval, -alpha * df) - grad_L
            else:
                phi = stein_direction(k_eval, -grad_U)
            raw = phi
            if C is not None:
                phi = _gauss_newton_direction(phi, alpha, C, dy_dx, Jh, Jg, formulation,
                                              params, E, k_eval.matrix, is_q)
            elif P is not None:
                # Matrix-valued kernel k(x, y) P (Wang et al. 2019): the Stein direction and
                # the repulsion both get P, the target stays the same.
                phi = phi @ P
            if isinstance(box, Projection):
                # Projected direction (after P, which could turn it back through the bound):
                # a particle on a bound does not push through it, so the slope and |phi|^2
                # the line search sees match the step it can take.
                phi = np.where(((X <= box.lower) & (phi < 0)) | ((X >= box.upper) & (phi > 0)),
                               0.0, phi)
            # |phi|^2 in the metric of the step (P^-1 with a preconditioner, A_i with the
            # Gauss-Newton metric: phi_i . A_i phi_i = phi_i . raw_i).
            if C is not None:
                phi_norm_sq = np.sum(phi * raw, axis=1)
            else:
                phi_norm_sq = np.sum(phi * (phi if P_inv is None else phi @ P_inv), axis=1)
            stat_i = np.sum(phi * raw, axis=1)
            stationarity = float(np.mean(stat_i))
            slope = np.sum(grad_U * phi, axis=1)
            if not per_particle:
                slope, phi_norm_sq = float(slope.sum()), float(phi_norm_sq.sum())
            max_disp = settings.trust_radius * np.sqrt(k_eval.bandwidth)
            X_new, payload, step_state, info = step_rule.step(
                step_state, X, phi, objective, U, slope, phi_norm_sq, box.project,
                max_displacement=max_disp)
            num_steps += 1
            inner_steps += 1
            displacement = float(np.sqrt(np.mean(np.sum((X_new - X) ** 2, axis=1))))
            last_record = StepRecord(info.step_size, info.num_trials, info.accepted,
                                     displacement)
            if info.accepted:
                X = X_new
                if settings.before_step is None:
                    Y, E = space.evaluate(X, gradients=True)
                else:
                    # The next step draws a new objective first; evaluating on the old one
                    # here would be thrown away.
                    Y, stale = box.to_problem(X), True
            if first_feasible is None and not stale and np.all(
                    max_violation(E, Y, problem.lower, problem.upper) <= settings.tolerance):
                first_feasible = num_steps
            if progress is not None and num_steps % 10 == 0:
                progress({"steps": num_steps, "step_size": info.step_size,
                          "feasible": float(np.mean(max_violation(E, Y, problem.lower,
                                                                  problem.upper)
                                                    <= settings.tolerance))})
            if info.accepted:
                largest_step = max(largest_step, info.step_size)
            # A small displacement means convergence only if the step size has not collapsed
            # (a stiff particle can force a tiny shared step while the others still move).
            if stat_tol is not None:
                # The direction at the step's start point: a step-free stationarity test.
                quiet = info.accepted and stationarity <= stat_tol
            else:
                quiet = (info.accepted and displacement <= settings.inner_tolerance * _spread(X)
                         and info.step_size >= settings.collapsed_step_ratio * largest_step)
            if quiet:
                quiet_steps += 1
            else:
                quiet_steps = 0
            if (inner_steps >= settings.inner_min_steps
                    and quiet_steps >= settings.inner_patience):
                inner_converged = True
                break
            if not info.accepted:
                # No step size passes the test: end this inner loop, not converged, unless
                # the direction already passes the stationarity test (then the decrease a
                # step could make is below the objective's rounding: measured at squared
                # decrements ~1e-12 with a 1e4 penalty).
                inner_converged = stat_tol is not None and stationarity <= stat_tol
                break
        outer += 1
        if stale:
            Y, E = space.evaluate(X, gradients=True)
            stale = False
        violation = max_violation(E, Y, problem.lower, problem.upper)
        all_feasible = bool(np.all(violation <= settings.tolerance))
        history.append(_history_entry(outer, num_steps, inner_steps, Y, E, box, params,
                                      formulation, last_record, start, inner_converged,
                                      settings, violation, first_feasible))
        if (all_feasible and inner_converged) or num_steps >= settings.max_steps \
                or outer >= settings.max_outer_iterations:
            break
        if (settings.stop_when_saturated and inner_converged
                and getattr(formulation, "saturated", lambda _: False)(params)):
            # The schedule is at its limit and the inner loop has converged on it: more
            # outer iterations would repeat the same inner problem.
            break
        params = formulation.update(params, E.equalities, E.inequalities, settings.pooling)
        # Barrier parameters changed: the step state's memory is still a fine first guess
        # (a rejected step leaves it at the last accepted size, see step_size.py).
    if isinstance(problem, InequalityBox):
        E = _strip_box_rows(E, problem)
        problem = problem.inner
    violation = max_violation(E, Y, problem.lower, problem.upper)
    return DriverOutput(particles=Y, evaluation=E, violation=violation, params=params,
                        history=history, num_steps=num_steps, num_outer_iterations=outer,
                        inner_converged=inner_converged, num_evaluations=space.num_evaluations,
                        wall_time=time.perf_counter() - start)


def _residual_curvature(formulation, params, E: Evaluation, delta: float = 1e-7):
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


def _gauss_newton_direction(phi, alpha, C, dy_dx, Jh, Jg, formulation, params, E, K, is_q):
    # Small products: threaded BLAS made K @ (n, d^2) 12x slower here (7.6 vs 0.6 ms, n = 20,
    # d = 40, loaded 2-core machine), so one thread (as the kernel's tiles).
    with _single_threaded_blas():
        return _gauss_newton_direction_body(phi, alpha, C, dy_dx, Jh, Jg, formulation, params,
                                            E, K, is_q)


def _gauss_newton_direction_body(phi, alpha, C, dy_dx, Jh, Jg, formulation, params, E, K,
                                 is_q):
    """phi_i <- M_i^-1 phi_i with M_i the Gauss-Newton linearisation of phi_i (batched).

    M_j = alpha D_j C D_j + J_j^T diag(L''_j) J_j is particle j's Gauss-Newton Hessian of U_j.
    The Q method uses M_i (its penalty gradient is its own). In the p method every gradient
    passes through the kernel, so phi_i moves by -(1/n) sum_j k_ij M_j delta when particle i
    and its neighbours move by delta: that smoothed matrix is the metric (with M_i alone, a
    neighbour's stiff penalty threw particles out: costs rose from 0.15 to 131).
    """
    n, d = phi.shape
    kh, kg = _residual_curvature(formulation, params, E)
    A_cost = alpha * dy_dx[:, :, None] * C[None] * dy_dx[:, None, :]
    A_pen = np.zeros((n, d, d))
    for k, J in ((kh, Jh), (kg, Jg)):
        if J.shape[1]:
            A_pen += np.swapaxes(J * np.maximum(k, 0.0)[:, :, None], 1, 2) @ J

    def smooth(A):  # (1/n) sum_j k_ij A_j; K may be sparse (the independent kernel)
        return np.asarray(K @ A.reshape(n, -1), dtype=float).reshape(n, d, d) / n

    # Measured (trajectory, 20 particles, seed 1000): smoothing the cost curvature in the Q
    # method as well left Q-AL unconverged at 5000 steps and Q-QP took 1706; with the
    # particle's own curvature they took 1420 and 1135. The Q direction's cost part is
    # smoothed but the line search's objective U_i is not, so the longer step overshoots.
    M = A_cost + A_pen if is_q else smooth(A_cost + A_pen)
    # A tiny ridge keeps M_i invertible where a box map saturates (D_i -> 0).
    ridge = 1e-12 * np.max(np.abs(np.diagonal(M, axis1=1, axis2=2)), axis=1)
    M += (ridge + 1e-300)[:, None, None] * np.eye(d)[None]
    return np.linalg.solve(M, phi[..., None])[..., 0]


def _take_params(params, indices):
    """Parameters of a subset of particles (shared parameter sets pass through)."""
    return type(params)(*[a[indices] if a.shape[0] > 1 else a for a in params])


def _strip_box_rows(E: Evaluation, wrapped: InequalityBox) -> Evaluation:
    m = wrapped.inner.num_inequalities
    return Evaluation(E.cost, E.equalities, E.inequalities[:, :m], E.cost_gradient,
                      E.equality_jacobian,
                      None if E.inequality_jacobian is None else E.inequality_jacobian[:, :m])


def _history_entry(outer, steps, inner_steps, Y, E, box, params, formulation, record, start,
                   inner_converged, settings, violation=None, first_feasible=None):
    if violation is None:
        violation = max_violation(E, Y, box.lower, box.upper)
    entry = {
        "outer_iteration": outer,
        "gradient_steps": steps,
        "inner_steps": inner_steps,
        "inner_converged": bool(inner_converged),
        "feasible_fraction": float(np.mean(violation <= settings.tolerance)),
        "max_violation": float(np.max(violation, initial=0.0)),
        "mean_cost": float(np.mean(E.cost)),
        "step_size": float(record.step_size),
        "wall_time": time.perf_counter() - start,
        "parameters": formulation.summary(params),
        "first_feasible_step": first_feasible,
    }
    if settings.record_particles:
        entry["particles"] = np.array(Y, copy=True)
    return entry
