"""The driver: ``init``, ``build_step`` and ``run``, a short loop over the parts.

A :class:`Parts` names what a method is made of (``stein.methods`` builds them by name):
the direction (Q or p, ``stein.directions``), the formulation L_theta, the kernel, the step
rule, the preconditioner, the inner-loop stopping test and the box handling. One step:

1. the geometry at the particles (gradients through the box map, grad L_theta, the kernel);
2. phi from the direction, then the preconditioner, solved without the coordinates held on
   a projected bound (projected Newton) or pushed through one by the step rule's first
   trial (those go to the bound at that trial); a particle on a bound does not push
   through it;
   a learning preconditioner (secant curvature) observes each accepted step;
3. the step rule moves the particles along phi, testing trial points on
   sum_i U_i (U_i = alpha f + L_theta - log|det m'|, the paper's line-search objective);
4. the accepted particles' evaluation with gradients for the next step: the accepted
   trial's own when the problem's gradients come free with its values, else a new one.

A non-finite value or gradient is a fault of that particle only: a trial point where the
objective is not finite is rejected for that particle (it stays, the others move), and a
particle whose accepted point has a non-finite gradient goes back to where it was. Both are
counted in the step's info. The inner loop ends when the stopping test has seen
``inner_patience`` quiet steps (after ``inner_min_steps``), when a step is rejected, or at
``inner_max_steps``; then theta is updated (per particle in Q, pooled in p). When that update
brings the schedule to its cap (the last stage), the ``at_cap`` parts move the particles
first (e.g. a restoration onto the set: the stiff last stage then starts where its
multipliers are small and the Gauss-Newton metric is close to the Hessian). The run ends
when, at the end of a converged inner loop, every particle is feasible, or at a budget.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any, Callable, List, NamedTuple, Optional

import numpy as np

from .base import Geometry, SteinState, StepInfo
from .box import Projection, make_box_handler
from .directions import DIRECTIONS
from .kernels import Kernel, KernelEvaluation
from .preconditioners import CurvatureContext, Identity
from .problem import BatchedProblem, Evaluation, max_violation
from .stopping import DisplacementTest

__all__ = ["METHODS", "Parts", "Budget", "DriverOutput", "init", "build_step", "run",
           "InequalityBox", "nonfinite_rows"]

METHODS = tuple(DIRECTIONS)


class Parts(NamedTuple):
    """What a method is made of (objects; ``stein.methods`` builds them by name)."""

    direction: Any
    formulation: Any
    kernel: Kernel
    step_rule: Any
    preconditioner: Any = Identity()
    stopping: Any = DisplacementTest()
    box: str = "project"
    include_log_det: bool = True
    pooling: str = "min"
    stop_when_saturated: bool = False
    trust_radius: float = 0.2
    resample: Optional[Callable[[int], None]] = None   # a stochastic objective's redraw
    at_cap: tuple = ()               # parts moving the particles as the schedule saturates


class Budget(NamedTuple):
    max_steps: int = 5000
    max_outer_iterations: int = 50
    inner_max_steps: int = 200
    inner_min_steps: int = 10
    inner_patience: int = 3
    max_wall_time: Optional[float] = None    # seconds from the run's start; None: no limit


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
    stop_reason: str = "converged"   # "converged", "max_steps", "max_outer_iterations",
                                     # "saturated", "max_wall_time"
    num_rejected_steps: int = 0
    num_nonfinite: int = 0           # particle-steps held back by a non-finite value
    num_redrawn: int = 0             # initial particles moved off a non-finite point
    at_cap_reports: List[dict] = dataclasses.field(default_factory=list)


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
        self.gradients_are_free = bool(getattr(problem, "gradients_are_free", False))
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

    def strip(self, E: Evaluation) -> Evaluation:
        """The inner problem's rows of an evaluation of this one."""
        m = self.inner.num_inequalities
        return Evaluation(E.cost, E.equalities, E.inequalities[:, :m], E.cost_gradient,
                          E.equality_jacobian,
                          None if E.inequality_jacobian is None else E.inequality_jacobian[:, :m])


def nonfinite_rows(E: Evaluation) -> np.ndarray:
    """(n,) True where any value or gradient of a particle is NaN or infinite."""
    bad = ~np.isfinite(E.cost)
    for a in (E.equalities, E.inequalities, E.cost_gradient, E.equality_jacobian,
              E.inequality_jacobian):
        if a is not None and a.size:
            bad |= ~np.isfinite(a.reshape(a.shape[0], -1)).all(axis=1)
    return bad


def describe_nonfinite(E: Evaluation, rows: np.ndarray) -> str:
    """'non-finite cost gradient at particles [1]': the first quantity that is not finite."""
    for label, a in (("cost", E.cost), ("cost gradient", E.cost_gradient),
                     ("equality", E.equalities), ("equality Jacobian", E.equality_jacobian),
                     ("inequality", E.inequalities),
                     ("inequality Jacobian", E.inequality_jacobian)):
        if a is None or not a.size:
            continue
        where = ~np.isfinite(a.reshape(a.shape[0], -1)).all(axis=1) & rows
        if where.any():
            return f"non-finite {label} at particles {np.flatnonzero(where)[:5].tolist()}"
    return f"non-finite values at particles {np.flatnonzero(rows)[:5].tolist()}"


class _ParticleSpace:
    """Evaluates the problem at particles x through the box handler y = m(x)."""

    def __init__(self, problem: BatchedProblem, box):
        self.problem = problem
        self.box = box
        self.num_evaluations = 0

    def evaluate(self, X: np.ndarray, gradients: bool):
        Y = self.box.to_problem(X)
        with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
            E = self.problem.evaluate(Y, gradients)
        self.num_evaluations += 1
        return Y, E


def _take_params(params, indices):
    """Parameters of a subset of particles (shared parameter sets pass through)."""
    return type(params)(*[a[indices] if a.shape[0] > 1 else a for a in params])


class _Run:
    """The pieces a run shares between ``init``, the step and the outer loop."""

    def __init__(self, problem: BatchedProblem, parts: Parts, alpha: float, n: int):
        if parts.box == "inequalities":
            problem = InequalityBox(problem)
            self.box = Projection(problem.lower, problem.upper)
        else:
            self.box = make_box_handler(parts.box, problem.lower, problem.upper,
                                        parts.include_log_det)
        self.problem = problem
        self.parts = parts
        self.alpha = alpha
        self.space = _ParticleSpace(problem, self.box)
        self.num_sets = n if parts.direction.per_particle_parameters else 1
        parts.preconditioner.check(problem.num_vars)

    def violation(self, E: Evaluation, Y: np.ndarray) -> np.ndarray:
        return max_violation(E, Y, self.problem.lower, self.problem.upper)

    def potential(self, E: Evaluation, log_det: np.ndarray, params):
        """Per-particle objective U_i and the formulation's residual derivatives."""
        L, dL_dh, dL_dg = self.parts.formulation.evaluate(params, E.equalities, E.inequalities)
        with np.errstate(invalid="ignore"):
            U = self.alpha * E.cost + L - log_det
        return U, dL_dh, dL_dg


def init(problem: BatchedProblem, X0: np.ndarray, parts: Parts, alpha: float,
         params=None, rng: Optional[np.random.Generator] = None):
    """The first state, and the run's shared pieces.

    Initial particles where the problem is not finite are moved: first by a small jitter,
    then onto a finite particle (with a jitter), so one bad draw never ends the run; if no
    particle is finite the problem is not finite anywhere it was drawn and that is an error.
    """
    n = X0.shape[0]
    run_ = _Run(problem, parts, alpha, n)
    box = run_.box
    X = box.project(box.to_particles(np.asarray(X0, float)))
    Y, E = run_.space.evaluate(X, gradients=True)
    bad = nonfinite_rows(E)
    num_redrawn = int(bad.sum())
    if bad.any():
        rng = rng if rng is not None else np.random.default_rng(0)
        if bad.all():
            raise FloatingPointError(
                f"{describe_nonfinite(E, bad)}: the problem is not finite at any of the {n} "
                "initial particles; check the bindings' domains or pass `initial_guess` "
                "particles where they are finite")
        for attempt in range(6):
            scale = (1e-6 * 10.0 ** attempt) * (1.0 + np.abs(X[bad]))
            source = X[bad] if attempt < 3 else X[rng.choice(np.flatnonzero(~bad), bad.sum())]
            X_try = X.copy()
            X_try[bad] = box.project(source + scale * rng.standard_normal(source.shape))
            Y_try, E_try = run_.space.evaluate(X_try, gradients=True)
            fixed = bad & ~nonfinite_rows(E_try)
            X[fixed] = X_try[fixed]
            E = E.where(fixed, E_try)
            Y = box.to_problem(X)
            bad &= ~fixed
            if not bad.any():
                break
        if bad.any():
            raise FloatingPointError(f"{describe_nonfinite(E, bad)}, and moving those initial "
                                     "particles (jitter, then onto finite neighbours) did not "
                                     "help")
    if params is None:
        params = parts.formulation.init(run_.num_sets, run_.problem.num_equalities,
                                        run_.problem.num_inequalities)
    U = run_.potential(E, box.log_det(X)[0], params)[0]
    if not np.all(np.isfinite(U)):
        bad = np.flatnonzero(~np.isfinite(U))[:5]
        raise FloatingPointError(
            f"the {parts.formulation.name} objective is not finite at initial particles "
            f"{bad.tolist()} (a barrier evaluated outside its domain?)")
    state = SteinState(particles=X, points=Y, evaluation=E, params=params,
                       step_state=parts.step_rule.init(X), stop_state=parts.stopping.init(),
                       num_steps=0, curvature=_preconditioner_init(parts.preconditioner, X))
    return state, run_, num_redrawn


def _saturation(formulation) -> Callable:
    """``formulation.saturated``; a formulation without a schedule is always at its limit."""
    return getattr(formulation, "saturated", None) or (lambda _params: True)


def _preconditioner_init(preconditioner, X: np.ndarray):
    init_ = getattr(preconditioner, "init", None)
    return init_(*X.shape) if callable(init_) else None


def _kernel_evaluation(kernel, X: np.ndarray):
    """``kernel(X)``, checked to be a KernelEvaluation (a user's kernel object)."""
    k_eval = kernel(X)
    # A KernelEvaluation passes without hasattr: a fused evaluation's matrix and repulsion
    # are lazy properties, and looking them up would run their n^2 passes every step.
    if not isinstance(k_eval, KernelEvaluation) and not (
            hasattr(k_eval, "repulsion") and hasattr(k_eval, "bandwidth")
            and (hasattr(k_eval, "matrix") or hasattr(k_eval, "direction"))):
        raise TypeError(f"`kernel` must return a KernelEvaluation (matrix, repulsion, "
                        f"bandwidth), got {type(k_eval).__name__}")
    return k_eval


def build_step(run_: _Run):
    """``step(state) -> (state, info)``: one Stein step with the run's parts."""
    parts, box, space, alpha = run_.parts, run_.box, run_.space, run_.alpha
    free_gradients = bool(getattr(run_.problem, "gradients_are_free", False))
    observe = getattr(parts.preconditioner, "observe", None)
    # With a metric that couples the coordinates (not the identity) and a step rule that
    # bounds each particle's move, see ``step``.
    first_trial = (getattr(parts.step_rule, "first_trial", None)
                   if not isinstance(parts.preconditioner, Identity)
                   and getattr(parts.step_rule, "caps_particles", False) else None)
    saturated = _saturation(parts.formulation)

    def step(state: SteinState):
        X, E, params = state.particles, state.evaluation, state.params
        if parts.resample is not None:
            # A stochastic objective changes here, once per step; the particles are
            # evaluated on the new objective only.
            parts.resample(state.num_steps)
            _, E = space.evaluate(X, gradients=True)
        start_violation = run_.violation(E, state.points)
        log_det, grad_log_det = box.log_det(X)
        U, dL_dh, dL_dg = run_.potential(E, log_det, params)
        dy_dx = box.derivative(X)
        df = E.cost_gradient * dy_dx
        if type(box) is Projection:
            # dy/dx is one: the product would be a copy of each (n, m, d) Jacobian with the
            # same values.
            Jh, Jg = E.equality_jacobian, E.inequality_jacobian
        else:
            Jh = E.equality_jacobian * dy_dx[:, None, :]
            Jg = E.inequality_jacobian * dy_dx[:, None, :]
        with np.errstate(invalid="ignore"):
            grad_L = np.einsum("nm,nmd->nd", dL_dh, Jh) + np.einsum("nm,nmd->nd", dL_dg, Jg)
            grad_U = alpha * df + grad_L - grad_log_det
        # A particle whose potential is not finite here (a barrier at its edge) holds still.
        held = ~(np.isfinite(U) & np.isfinite(grad_U).all(axis=1))
        if held.any():
            grad_L[held], grad_U[held], df[held] = 0.0, 0.0, 0.0
        geometry = Geometry(alpha * df, grad_L, grad_U, dy_dx, Jh, Jg,
                            _kernel_evaluation(parts.kernel, X))
        raw = parts.direction(geometry)
        active = None
        if type(box) is Projection:
            # Coordinates on a bound that the direction pushes through (a fixed variable,
            # lower = upper, always): the metric is solved on the others only (projected
            # Newton), so the direction stays one of descent.
            active = ((X <= box.lower) & (raw < 0)) | ((X >= box.upper) & (raw > 0))
            raw = np.where(active, 0.0, raw)
        context = CurvatureContext(alpha, parts.formulation, params, E,
                                   parts.direction.smooths_curvature, state.curvature,
                                   active)
        phi = parts.preconditioner(raw, geometry, context)
        if type(box) is Projection and first_trial is not None:
            # A coordinate the first trial would push through a bound goes to the bound at
            # that trial, and the metric is re-solved on the others: clipped instead, the
            # step would keep the others' motion that the cut move was to balance (a
            # particle near a bound leaves a constraint, and the shared step shrinks to
            # what that one particle allows). The step rule's per-particle cap, not the
            # clip's lost decrease, then bounds the step on a flat cost.
            eps = first_trial(state.step_state, X, phi, parts.trust_radius
                              * np.sqrt(geometry.kernel.bandwidth))[:, None]
            with np.errstate(invalid="ignore", over="ignore"):
                trial = X + eps * phi
            below = (phi < 0) & (trial < box.lower)
            above = (phi > 0) & (trial > box.upper)
            crossing = below | above
            if crossing.any():
                fixed = crossing if active is None else active | crossing
                context = context._replace(active=fixed)
                # phi . raw (the squared decrement the line search and the stopping test
                # read) keeps the moves to the bounds: a particle still on its way to one is
                # not converged, and its curvature allowance covers its own move.
                phi = parts.preconditioner(np.where(fixed, 0.0, raw), geometry, context)
                with np.errstate(invalid="ignore", over="ignore"):
                    to_bound = (np.where(below, box.lower, box.upper) - X) / eps
                phi = np.where(crossing, to_bound, phi)
        if type(box) is Projection:
            # Projected direction (after P, which could turn it back through the bound): a
            # particle on a bound does not push through it, so the slope and |phi|^2 the
            # line search sees match the step it can take.
            phi = np.where(((X <= box.lower) & (phi < 0)) | ((X >= box.upper) & (phi > 0)),
                           0.0, phi)
        phi[held] = 0.0
        phi_norm_sq = parts.preconditioner.norm_sq(phi, raw)
        stationarity = float(np.mean(np.sum(phi * raw, axis=1)))
        slope = np.sum(grad_U * phi, axis=1)

        def objective(X_trial, indices=None):
            # The trial's evaluation is the payload: with free gradients it is the next
            # step's evaluation when this trial is accepted.
            _, E_t = space.evaluate(X_trial, gradients=free_gradients)
            p = params if indices is None else _take_params(params, indices)
            U_t, _, _ = run_.potential(E_t, box.log_det(X_trial)[0], p)
            return np.where(np.isfinite(U_t), U_t, np.inf), E_t

        max_disp = parts.trust_radius * np.sqrt(geometry.kernel.bandwidth)
        X_new, E_trial, step_state, rule_info = parts.step_rule.step(
            state.step_state, X, phi, objective, np.where(held, np.inf, U), slope,
            phi_norm_sq, box.project, max_displacement=max_disp)
        moved = np.any(X_new != X, axis=1)
        num_nonfinite = int(held.sum())
        Y_new = state.points
        curvature = state.curvature
        if rule_info.accepted:
            if parts.resample is None:
                if E_trial is not None and E_trial.has_gradients:
                    Y_new, E_new = box.to_problem(X_new), E.where(moved, E_trial)
                else:
                    Y_new, E_new = space.evaluate(X_new, gradients=True)
                bad = nonfinite_rows(E_new) & moved
                if bad.any():     # e.g. a NaN gradient at exact contact: go back
                    X_new = X_new.copy()
                    X_new[bad] = X[bad]
                    E_new = E_new.where(bad, E)
                    Y_new = box.to_problem(X_new)
                    moved &= ~bad
                    num_nonfinite += int(bad.sum())
                if curvature is not None and callable(observe):
                    with np.errstate(invalid="ignore", over="ignore"):
                        y = alpha * (E_new.cost_gradient * box.derivative(X_new) - df)
                    step = X_new - X
                    # A step near rounding level says nothing about curvature (y would be
                    # the gradient's rounding noise over |s|).
                    informative = moved & ~held & (np.linalg.norm(step, axis=1) > 1e-8 * (
                        1.0 + np.linalg.norm(X, axis=1)))
                    curvature = observe(curvature, step, y, informative)
                E = E_new
            else:
                # The next step draws a new objective first; evaluating on the old one here
                # would be thrown away.
                Y_new = box.to_problem(X_new)
        else:
            X_new = X
        displacement = float(np.sqrt(np.mean(np.sum((X_new - X) ** 2, axis=1))))
        info = StepInfo(rule_info.step_size, rule_info.num_trials, rule_info.accepted,
                        displacement, stationarity, int(moved.sum()), num_nonfinite,
                        float(np.max(start_violation, initial=0.0)), saturated(params))
        stop_state, quiet = parts.stopping.update(state.stop_state, info, X_new)
        new_state = SteinState(X_new, Y_new, E, params, step_state, stop_state,
                               state.num_steps + 1, curvature)
        return new_state, info, quiet

    return step


def run(problem: BatchedProblem, X0: np.ndarray, parts: Parts, *, alpha: float = 1.0,
        tolerance: float = 1e-6, budget: Budget = Budget(), record_particles: bool = False,
        progress: Optional[Callable[[dict], None]] = None, params=None,
        rng: Optional[np.random.Generator] = None,
        on_step: Optional[Callable[[np.ndarray, Evaluation], None]] = None) -> DriverOutput:
    """Run the method made of ``parts`` from initial particles ``X0`` (problem space).

    ``params`` continues from given formulation parameters instead of ``formulation.init``;
    ``on_step(points, evaluation)`` is called after every step whose evaluation is fresh.
    """
    start = time.perf_counter()
    state, run_, num_redrawn = init(problem, X0, parts, alpha, params, rng)
    step = build_step(run_)
    fresh = True                     # the state's evaluation is at its particles
    history: List[dict] = []
    first_feasible = None
    last = StepInfo(float("nan"), 0, False, float("nan"), float("nan"), 0, 0, float("nan"))
    num_rejected = num_nonfinite = 0
    at_cap_reports: List[dict] = []
    saturated = _saturation(parts.formulation)

    def all_feasible(s: SteinState) -> bool:
        return bool(np.all(run_.violation(s.evaluation, s.points) <= tolerance))

    def out_of_time() -> bool:
        return (budget.max_wall_time is not None
                and time.perf_counter() - start >= budget.max_wall_time)

    if all_feasible(state):
        first_feasible = 0
    if record_particles:
        history.append(_history_entry(0, 0, state, run_, last, start, True, tolerance,
                                      record_particles, first_feasible))
    outer = 0
    stop_reason = "converged"
    while True:
        inner_steps = quiet_steps = 0
        inner_converged = False
        while inner_steps < budget.inner_max_steps and state.num_steps < budget.max_steps:
            state, last, quiet = step(state)
            inner_steps += 1
            fresh = parts.resample is None or not last.accepted
            num_nonfinite += last.num_nonfinite
            if on_step is not None and fresh:
                on_step(state.points, state.evaluation)
            if first_feasible is None:
                if fresh and all_feasible(state):
                    first_feasible = state.num_steps
                elif last.max_violation <= tolerance:    # the particles the step started at
                    first_feasible = state.num_steps - 1
            if progress is not None and fresh and state.num_steps % 10 == 0:
                progress({"steps": state.num_steps, "step_size": last.step_size,
                          "feasible": float(np.mean(run_.violation(state.evaluation,
                                                                   state.points)
                                                    <= tolerance))})
            quiet_steps = quiet_steps + 1 if quiet else 0
            if inner_steps >= budget.inner_min_steps and quiet_steps >= budget.inner_patience:
                inner_converged = True
                break
            if not last.accepted:
                # No step size passes the test: end this inner loop.
                num_rejected += 1
                inner_converged = parts.stopping.converged_when_rejected(last)
                break
            if out_of_time():
                break
        outer += 1
        if not fresh:
            Y, E = run_.space.evaluate(state.particles, gradients=True)
            state = state._replace(points=Y, evaluation=E)
            fresh = True
            if first_feasible is None and all_feasible(state):
                first_feasible = state.num_steps
        violation = run_.violation(state.evaluation, state.points)
        history.append(_history_entry(outer, inner_steps, state, run_, last, start,
                                      inner_converged, tolerance, record_particles,
                                      first_feasible, violation))
        if inner_converged and np.all(violation <= tolerance):
            stop_reason = "converged"
            break
        if state.num_steps >= budget.max_steps:
            stop_reason = "max_steps"
            break
        if out_of_time():
            stop_reason = "max_wall_time"
            break
        if outer >= budget.max_outer_iterations:
            stop_reason = "max_outer_iterations"
            break
        if (parts.stop_when_saturated and inner_converged
                and getattr(parts.formulation, "saturated", lambda _: False)(state.params)):
            # The schedule is at its limit and the inner loop has converged on it: more
            # outer iterations would repeat the same inner problem.
            stop_reason = "saturated"
            break
        E = state.evaluation
        was_saturated = saturated(state.params)
        state = state._replace(params=parts.formulation.update(
            state.params, E.equalities, E.inequalities, parts.pooling))
        if parts.at_cap and not was_saturated and saturated(state.params):
            state, reports = _apply_at_cap(run_, state, tolerance, rng)
            at_cap_reports.extend(reports)
    E, problem_ = state.evaluation, run_.problem
    if isinstance(problem_, InequalityBox):
        E, problem_ = problem_.strip(E), problem_.inner
    violation = max_violation(E, state.points, problem_.lower, problem_.upper)
    return DriverOutput(particles=state.points, evaluation=E, violation=violation,
                        params=state.params, history=history, num_steps=state.num_steps,
                        num_outer_iterations=outer, inner_converged=inner_converged,
                        num_evaluations=run_.space.num_evaluations,
                        wall_time=time.perf_counter() - start, stop_reason=stop_reason,
                        num_rejected_steps=num_rejected, num_nonfinite=num_nonfinite,
                        num_redrawn=num_redrawn, at_cap_reports=at_cap_reports)


def _apply_at_cap(run_: _Run, state: SteinState, tolerance: float, rng):
    """The ``at_cap`` parts on the state's points; a fresh step and stopping state.

    A particle the parts move to a point where the problem is not finite (or outside the
    box map's range) stays where it was.
    """
    parts, box = run_.parts, run_.box
    Y, reports = state.points, []
    for part in parts.at_cap:
        Y, report = part(run_.problem, Y, tolerance, rng)
        reports.append(report)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        X = box.project(box.to_particles(np.asarray(Y, float)))
    Y, E = run_.space.evaluate(X, gradients=True)
    bad = nonfinite_rows(E) | ~np.isfinite(X).all(axis=1)
    if bad.any():
        X[bad] = state.particles[bad]
        E = E.where(bad, state.evaluation)
        Y = box.to_problem(X)
    # The step size and the inner test's history were measured at other points.
    return state._replace(particles=X, points=Y, evaluation=E,
                          step_state=parts.step_rule.init(X),
                          stop_state=parts.stopping.init()), reports


def _history_entry(outer, inner_steps, state, run_, info, start, inner_converged, tolerance,
                   record_particles, first_feasible=None, violation=None):
    if violation is None:
        violation = run_.violation(state.evaluation, state.points)
    entry = {
        "outer_iteration": outer,
        "gradient_steps": state.num_steps,
        "inner_steps": inner_steps,
        "inner_converged": bool(inner_converged),
        "feasible_fraction": float(np.mean(violation <= tolerance)),
        "max_violation": float(np.max(violation, initial=0.0)),
        "mean_cost": float(np.mean(state.evaluation.cost)),
        "step_size": float(info.step_size),
        "wall_time": time.perf_counter() - start,
        "parameters": run_.parts.formulation.summary(state.params),
        "first_feasible_step": first_feasible,
    }
    if record_particles:
        entry["particles"] = np.array(state.points, copy=True)
    return entry
