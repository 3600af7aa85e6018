"""The driver: ``init``, ``build_step`` and ``run``, a short loop over the parts.

A :class:`Parts` names what a method is made of (``stein.methods`` builds them by name):
the direction (Q or p, ``stein.directions``), the formulation L_theta, the kernel, the step
rule, the preconditioner, the inner-loop stopping test, the box (``stein.box``) and the
parts that move the particles once as the penalty schedule reaches its limit. One step
(paper Alg. 1 line 6, Alg. 2 line 5):

1. the geometry at the particles: U_i = alpha f + L_theta - log|det m'| (the paper's
   line-search objective), its gradient through the box map, the kernel;
2. phi from the direction, then the metric, solved without the coordinates the box holds
   (on a bound the direction pushes through, or pushed through one by the step rule's first
   trial: those go to the bound at that trial);
3. the step rule moves the particles along phi, testing trial points on sum_i U_i;
4. the accepted particles' evaluation with gradients for the next step (the accepted
   trial's own when the problem's gradients come free with its values), and what the
   metric learns from the step.

A non-finite value or gradient is a fault of that particle only: a trial point where the
objective is not finite is rejected for that particle, and a particle whose accepted point
has a non-finite gradient goes back to where it was; both are counted. The inner loop ends
when the stopping test has seen ``inner_patience`` quiet steps (after ``inner_min_steps``),
when a step is rejected, or at ``inner_max_steps``; then theta is updated (per particle in
Q, pooled in p), and when that update brings the schedule to its limit the ``at_cap`` parts
move the particles first. The run ends when the stopping part says so (``phase_tolerance``,
``stop_at_limit``) or at a budget. Observers (:class:`RecordParticles`, :class:`Progress`,
:class:`OnStep`) see the run; they never change it.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any, Callable, List, NamedTuple, Optional, Sequence

import numpy as np

from .base import (
    Direction,
    Geometry,
    Observer,
    Preconditioner,
    SteinState,
    StepInfo,
    StepRule,
    StoppingTest,
)
from .box import Clip, InequalityBox, make_box
from .directions import DIRECTIONS
from .kernels import Kernel, KernelEvaluation
from .preconditioners import CurvatureContext, Identity
from .problem import BatchedProblem, Evaluation, max_violation
from .stopping import DisplacementTest

__all__ = ["METHODS", "Parts", "Budget", "DriverOutput", "init", "build_step", "run",
           "InequalityBox", "nonfinite_rows", "RecordParticles", "Progress", "OnStep"]

METHODS = tuple(DIRECTIONS)


class Parts(NamedTuple):
    """What a method is made of (``stein.methods`` builds them by name)."""

    direction: Direction
    formulation: Any
    kernel: Kernel
    step_rule: StepRule
    preconditioner: Preconditioner = Identity()
    stopping: StoppingTest = DisplacementTest()
    box: Any = Clip()
    at_cap: tuple = ()               # parts moving the particles as the schedule saturates


class Budget(NamedTuple):
    max_steps: int = 5000
    max_outer_iterations: int = 50
    inner_max_steps: int = 200
    inner_min_steps: int = 10
    inner_patience: int = 3
    max_wall_time: Optional[float] = None     # seconds from the start of ``run``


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


# ------------------------------------------------------------------------------ observers
@dataclass
class RecordParticles:
    """Keep a copy of the particles in every history entry (and an entry at step 0)."""

    def start(self, state: SteinState) -> bool:
        return True

    def step(self, state: SteinState, info: StepInfo, fresh: bool) -> None:
        pass

    def outer(self, state: SteinState, entry: dict) -> None:
        entry["particles"] = np.array(state.points, copy=True)


@dataclass
class Progress:
    """``callback({"steps", "step_size", "feasible"})`` every ``every`` steps (a bar)."""

    callback: Callable[[dict], None]
    tolerance: float = 1e-6
    every: int = 10

    def start(self, state: SteinState) -> bool:
        return False

    def step(self, state: SteinState, info: StepInfo, fresh: bool) -> None:
        if fresh and state.num_steps % self.every == 0:
            violation = max_violation(state.evaluation, state.points, -np.inf, np.inf)
            self.callback({"steps": state.num_steps, "step_size": info.step_size,
                           "feasible": float(np.mean(violation <= self.tolerance))})

    def outer(self, state: SteinState, entry: dict) -> None:
        pass


@dataclass
class OnStep:
    """``callback(points, evaluation)`` after every step whose evaluation is fresh."""

    callback: Callable[[np.ndarray, Evaluation], None]

    def start(self, state: SteinState) -> bool:
        return False

    def step(self, state: SteinState, info: StepInfo, fresh: bool) -> None:
        if fresh:
            self.callback(state.points, state.evaluation)

    def outer(self, state: SteinState, entry: dict) -> None:
        pass


# ------------------------------------------------------------------------- the run's space
class _ParticleSpace:
    """Evaluates the problem at particles x through the box handler y = m(x); with a
    stochastic objective (``before_step``) it redraws the objective before each step."""

    def __init__(self, problem: BatchedProblem, box, before_step=None):
        self.problem = problem
        self.box = box
        self.before_step = before_step
        self.num_evaluations = 0

    @property
    def redraws(self) -> bool:
        return self.before_step is not None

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

    def __init__(self, problem: BatchedProblem, parts: Parts, alpha: float, n: int,
                 before_step=None):
        self.user_problem = problem
        self.problem, self.box = make_box(parts.box).bind(problem)
        self.parts = parts
        self.alpha = alpha
        self.space = _ParticleSpace(self.problem, self.box, before_step)
        self.num_sets = n if parts.direction.per_particle_parameters else 1
        parts.preconditioner.check(self.problem.num_vars)

    def violation(self, E: Evaluation, Y: np.ndarray) -> np.ndarray:
        return max_violation(E, Y, self.problem.lower, self.problem.upper)

    def potential(self, E: Evaluation, log_det: np.ndarray, params):
        """Per-particle objective U_i and the formulation's residual derivatives."""
        L, dL_dh, dL_dg = self.parts.formulation.evaluate(params, E.equalities, E.inequalities)
        with np.errstate(invalid="ignore"):
            U = self.alpha * E.cost + L - log_det
        return U, dL_dh, dL_dg


def init(problem: BatchedProblem, X0: np.ndarray, parts: Parts, alpha: float,
         params=None, rng: Optional[np.random.Generator] = None, before_step=None):
    """The first state, and the run's shared pieces.

    Initial particles where the problem is not finite are moved: first by a small jitter,
    then onto a finite particle (with a jitter), so one bad draw never ends the run; if no
    particle is finite the problem is not finite anywhere it was drawn and that is an error.
    """
    n = X0.shape[0]
    run_ = _Run(problem, parts, alpha, n, before_step)
    box = run_.box
    X = box.project(box.to_particles(np.asarray(X0, float)))
    Y, E = run_.space.evaluate(X, gradients=True)
    X, Y, E, num_redrawn = _redraw_nonfinite(run_, X, Y, E, rng)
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
                       num_steps=0, curvature=parts.preconditioner.init(*X.shape))
    return state, run_, num_redrawn


def _redraw_nonfinite(run_: _Run, X, Y, E, rng):
    bad = nonfinite_rows(E)
    num_redrawn = int(bad.sum())
    if not bad.any():
        return X, Y, E, 0
    n, box = X.shape[0], run_.box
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
        _, E_try = run_.space.evaluate(X_try, gradients=True)
        fixed = bad & ~nonfinite_rows(E_try)
        X[fixed] = X_try[fixed]
        E = E.where(fixed, E_try)
        Y = box.to_problem(X)
        bad &= ~fixed
        if not bad.any():
            return X, Y, E, num_redrawn
    raise FloatingPointError(f"{describe_nonfinite(E, bad)}, and moving those initial "
                             "particles (jitter, then onto finite neighbours) did not help")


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


#: Each particle moves at most this many kernel length scales in a per-particle trial.
TRUST_RADIUS = 0.2


# ----------------------------------------------------------------------------- the step
def _geometry(run_: _Run, state: SteinState, E: Evaluation):
    """U, grad U and the kernel at the particles (step 1); particles whose potential is not
    finite (a barrier at its edge) are held."""
    parts, box, X = run_.parts, run_.box, state.particles
    log_det, grad_log_det = box.log_det(X)
    U, dL_dh, dL_dg = run_.potential(E, log_det, state.params)
    dy_dx = box.derivative(X)
    df = E.cost_gradient * dy_dx
    Jh, Jg = box.through(E.equality_jacobian, dy_dx), box.through(E.inequality_jacobian,
                                                                   dy_dx)
    with np.errstate(invalid="ignore"):
        grad_L = np.einsum("nm,nmd->nd", dL_dh, Jh) + np.einsum("nm,nmd->nd", dL_dg, Jg)
        grad_U = run_.alpha * df + grad_L - grad_log_det
    held = ~(np.isfinite(U) & np.isfinite(grad_U).all(axis=1))
    if held.any():
        grad_L[held], grad_U[held], df[held] = 0.0, 0.0, 0.0
    geometry = Geometry(run_.alpha * df, grad_L, grad_U, dy_dx, Jh, Jg,
                        _kernel_evaluation(parts.kernel, X))
    return U, df, grad_U, held, geometry


def _direction(run_: _Run, state: SteinState, E: Evaluation, geometry: Geometry):
    """phi = P(direction) without the coordinates the box holds (step 2): those on a bound
    the direction pushes through, and those the first trial would push through a bound
    (they go to it at that trial: clipped instead, the step would keep the others' motion
    the cut move was to balance, and a particle near a bound would hold everyone's step)."""
    parts, box, X = run_.parts, run_.box, state.particles
    raw = parts.direction(geometry)
    active = box.held(X, raw)
    if active is not None:
        raw = np.where(active, 0.0, raw)
    context = CurvatureContext(run_.alpha, parts.formulation, state.params, E,
                               parts.direction.smooths_curvature, state.curvature, active)
    phi = parts.preconditioner(raw, geometry, context)
    reach = TRUST_RADIUS * np.sqrt(geometry.kernel.bandwidth)
    eps = (parts.step_rule.capped_trial(state.step_state, X, phi, reach)
           if parts.preconditioner.coupled else None)
    cut = None if eps is None else box.to_bounds(X, phi, eps[:, None])
    if cut is not None:
        crossing, to_bound = cut
        fixed = crossing if active is None else active | crossing
        # phi . raw (what the line search and the stopping test read) keeps the moves to
        # the bounds: a particle on its way to one is not converged.
        phi = parts.preconditioner(np.where(fixed, 0.0, raw), geometry,
                                   context._replace(active=fixed))
        phi = np.where(crossing, to_bound, phi)
    return raw, box.projected(X, phi)


def build_step(run_: _Run):
    """``step(state) -> (state, info, quiet)``: one Stein step with the run's parts."""
    parts, box, space = run_.parts, run_.box, run_.space
    free_gradients = bool(getattr(run_.problem, "gradients_are_free", False))

    def step(state: SteinState):
        X, E, params = state.particles, state.evaluation, state.params
        if space.redraws:
            # A stochastic objective changes here, once per step; the particles are
            # evaluated on the new objective only.
            space.before_step(state.num_steps)
            _, E = space.evaluate(X, gradients=True)
        start_violation = run_.violation(E, state.points)
        U, df, grad_U, held, geometry = _geometry(run_, state, E)
        raw, phi = _direction(run_, state, E, geometry)
        phi[held] = 0.0

        def objective(X_trial, indices=None):
            # The trial's evaluation is the payload: with free gradients it is the next
            # step's evaluation when this trial is accepted.
            _, E_t = space.evaluate(X_trial, gradients=free_gradients)
            p = params if indices is None else _take_params(params, indices)
            U_t, _, _ = run_.potential(E_t, box.log_det(X_trial)[0], p)
            return np.where(np.isfinite(U_t), U_t, np.inf), E_t

        X_new, E_trial, step_state, rule_info = parts.step_rule.step(
            state.step_state, X, phi, objective, np.where(held, np.inf, U),
            np.sum(grad_U * phi, axis=1), parts.preconditioner.norm_sq(phi, raw), box.project,
            max_displacement=TRUST_RADIUS * np.sqrt(geometry.kernel.bandwidth))
        moved = np.any(X_new != X, axis=1)
        num_nonfinite, Y_new, curvature = int(held.sum()), state.points, state.curvature
        if not rule_info.accepted:
            X_new = X
        elif space.redraws:
            # The next step draws a new objective first: an evaluation on this one would
            # be thrown away.
            Y_new = box.to_problem(X_new)
        else:
            X_new, Y_new, E, moved, faults = _accepted(run_, X, E, X_new, E_trial, moved,
                                                       free_gradients)
            num_nonfinite += faults
            curvature = _observed(run_, state, X_new, E, df, moved, held)
        info = StepInfo(rule_info.step_size, rule_info.num_trials, rule_info.accepted,
                        float(np.sqrt(np.mean(np.sum((X_new - X) ** 2, axis=1)))),
                        float(np.mean(np.sum(phi * raw, axis=1))), int(moved.sum()),
                        num_nonfinite, float(np.max(start_violation, initial=0.0)),
                        parts.formulation.saturated(params))
        stop_state, quiet = parts.stopping.update(state.stop_state, info, X_new)
        return (SteinState(X_new, Y_new, E, params, step_state, stop_state,
                           state.num_steps + 1, curvature), info, quiet)

    return step


def _accepted(run_: _Run, X, E, X_new, E_trial, moved, free_gradients: bool):
    """The accepted particles' evaluation with gradients (step 4): the trial's own when
    gradients come with values; a particle whose new point is not finite (a NaN gradient at
    exact contact) goes back."""
    if free_gradients and E_trial is not None and E_trial.has_gradients:
        Y_new, E_new = run_.box.to_problem(X_new), E.where(moved, E_trial)
    else:
        Y_new, E_new = run_.space.evaluate(X_new, gradients=True)
    bad = nonfinite_rows(E_new) & moved
    if bad.any():
        X_new = X_new.copy()
        X_new[bad] = X[bad]
        E_new = E_new.where(bad, E)
        Y_new = run_.box.to_problem(X_new)
        moved = moved & ~bad
    return X_new, Y_new, E_new, moved, int(bad.sum())


def _observed(run_: _Run, state: SteinState, X_new, E_new, df, moved, held):
    """The metric's memory after an accepted step: each particle's move and the change of
    alpha grad f. A step near rounding level says nothing about curvature (the change would
    be the gradient's rounding noise over |s|)."""
    X = state.particles
    with np.errstate(invalid="ignore", over="ignore"):
        y = run_.alpha * (E_new.cost_gradient * run_.box.derivative(X_new) - df)
    step = X_new - X
    informative = moved & ~held & (np.linalg.norm(step, axis=1) > 1e-8 * (
        1.0 + np.linalg.norm(X, axis=1)))
    return run_.parts.preconditioner.observe(state.curvature, step, y, informative)


# ------------------------------------------------------------------------------- the run
def run(problem: BatchedProblem, X0: np.ndarray, parts: Parts, *, alpha: float = 1.0,
        tolerance: float = 1e-6, budget: Budget = Budget(), params=None,
        rng: Optional[np.random.Generator] = None,
        observers: Sequence[Observer] = (), before_step=None) -> DriverOutput:
    """Run the method made of ``parts`` from initial particles ``X0`` (problem space).

    ``params`` continues from given formulation parameters instead of ``formulation.init``;
    ``before_step(k)`` redraws a stochastic objective before step k.
    """
    start = time.perf_counter()
    state, run_, num_redrawn = init(problem, X0, parts, alpha, params, rng, before_step)
    loop = _OuterLoop(run_, budget, _phase_tolerance(parts.stopping, tolerance), observers,
                      start)
    state = loop.begin(state)
    while True:
        state = loop.inner(state, loop.step_fn)
        if loop.finished(state):
            break
        state = loop.update(state, rng)
    E = run_.box.user_evaluation(state.evaluation)
    violation = max_violation(E, state.points, run_.user_problem.lower,
                              run_.user_problem.upper)
    return DriverOutput(particles=state.points, evaluation=E, violation=violation,
                        params=state.params, history=loop.history, num_steps=state.num_steps,
                        num_outer_iterations=loop.outer, inner_converged=loop.converged,
                        num_evaluations=run_.space.num_evaluations,
                        wall_time=time.perf_counter() - start, stop_reason=loop.stop_reason,
                        num_rejected_steps=loop.num_rejected,
                        num_nonfinite=loop.num_nonfinite, num_redrawn=num_redrawn,
                        at_cap_reports=loop.at_cap_reports)


def _phase_tolerance(stopping, tolerance: float) -> float:
    return tolerance if stopping.phase_tolerance is None else max(stopping.phase_tolerance,
                                                                  tolerance)


class _OuterLoop:
    """The outer iterations of :func:`run` (paper Algs. 1, 2: lines 4-8) and what they
    report: the inner loop to convergence, the verdict, the formulation's update."""

    def __init__(self, run_: _Run, budget: Budget, tolerance: float,
                 observers: Sequence[Observer], start: float):
        self.run_, self.budget, self.tolerance = run_, budget, tolerance
        self.observers, self.start = tuple(observers), start
        self.history: List[dict] = []
        self.first_feasible: Optional[int] = None
        self.outer = self.num_rejected = self.num_nonfinite = 0
        self.converged, self.stop_reason = False, "converged"
        self.at_cap_reports: List[dict] = []
        self.step_fn = build_step(run_)
        self.last = StepInfo(float("nan"), 0, False, float("nan"), float("nan"), 0, 0,
                             float("nan"))

    def feasible(self, state: SteinState) -> bool:
        return bool(np.all(self.run_.violation(state.evaluation, state.points)
                           <= self.tolerance))

    def out_of_time(self) -> bool:
        limit = self.budget.max_wall_time
        return limit is not None and time.perf_counter() - self.start >= limit

    def begin(self, state: SteinState) -> SteinState:
        if self.feasible(state):
            self.first_feasible = 0
        if any([o.start(state) for o in self.observers]):
            self._entry(state, 0, True)
        return state

    def inner(self, state: SteinState, step) -> SteinState:
        """One inner loop: steps until the stopping test is quiet long enough, a step is
        rejected, or a budget."""
        budget, space = self.budget, self.run_.space
        inner_steps = quiet_steps = 0
        self.converged = False
        while inner_steps < budget.inner_max_steps and state.num_steps < budget.max_steps:
            state, self.last, quiet = step(state)
            inner_steps += 1
            fresh = not space.redraws or not self.last.accepted
            self.num_nonfinite += self.last.num_nonfinite
            for o in self.observers:
                o.step(state, self.last, fresh)
            if self.first_feasible is None:
                if fresh and self.feasible(state):
                    self.first_feasible = state.num_steps
                elif self.last.max_violation <= self.tolerance:   # the step's start
                    self.first_feasible = state.num_steps - 1
            quiet_steps = quiet_steps + 1 if quiet else 0
            if inner_steps >= budget.inner_min_steps and quiet_steps >= budget.inner_patience:
                self.converged = True
                break
            if not self.last.accepted:
                # No step size passes the test: end this inner loop.
                self.num_rejected += 1
                self.converged = self.run_.parts.stopping.converged_when_rejected(self.last)
                break
            if self.out_of_time():
                break
        self.outer += 1
        if space.redraws and self.last.accepted:
            Y, E = space.evaluate(state.particles, gradients=True)
            state = state._replace(points=Y, evaluation=E)
            if self.first_feasible is None and self.feasible(state):
                self.first_feasible = state.num_steps
        self.inner_steps = inner_steps
        return state

    def finished(self, state: SteinState) -> bool:
        """The verdict after an inner loop (and the history entry it makes)."""
        run_, budget = self.run_, self.budget
        violation = run_.violation(state.evaluation, state.points)
        self._entry(state, self.inner_steps, self.converged, violation)
        saturated = run_.parts.formulation.saturated(state.params)
        for reason, ends in (
                ("converged", self.converged and np.all(violation <= self.tolerance)),
                ("max_steps", state.num_steps >= budget.max_steps),
                ("max_wall_time", self.out_of_time()),
                ("max_outer_iterations", self.outer >= budget.max_outer_iterations),
                ("saturated", run_.parts.stopping.stop_at_limit and self.converged
                 and saturated)):
            if ends:
                self.stop_reason = reason
                return True
        return False

    def update(self, state: SteinState, rng) -> SteinState:
        """theta <- update(theta, particles); the ``at_cap`` parts as the schedule reaches its
        limit (a fresh step and stopping state: theirs were measured at other points)."""
        parts = self.run_.parts
        was_saturated = parts.formulation.saturated(state.params)
        E = state.evaluation
        state = state._replace(params=parts.formulation.update(state.params, E.equalities,
                                                               E.inequalities))
        if parts.at_cap and not was_saturated and parts.formulation.saturated(state.params):
            state, reports = _apply_at_cap(self.run_, state, self.tolerance, rng)
            self.at_cap_reports.extend(reports)
        return state

    def _entry(self, state: SteinState, inner_steps: int, inner_converged: bool,
               violation: Optional[np.ndarray] = None) -> None:
        if violation is None:
            violation = self.run_.violation(state.evaluation, state.points)
        entry = {
            "outer_iteration": self.outer,
            "gradient_steps": state.num_steps,
            "inner_steps": inner_steps,
            "inner_converged": bool(inner_converged),
            "feasible_fraction": float(np.mean(violation <= self.tolerance)),
            "max_violation": float(np.max(violation, initial=0.0)),
            "mean_cost": float(np.mean(state.evaluation.cost)),
            "step_size": float(self.last.step_size),
            "wall_time": time.perf_counter() - self.start,
            "parameters": self.run_.parts.formulation.summary(state.params),
            "first_feasible_step": self.first_feasible,
        }
        for o in self.observers:
            o.outer(state, entry)
        self.history.append(entry)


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
    return state._replace(particles=X, points=Y, evaluation=E,
                          step_state=parts.step_rule.init(X),
                          stop_state=parts.stopping.init()), reports
