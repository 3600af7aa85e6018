"""Methods and presets as data: each is a :class:`Recipe`, a named composition of parts.

A recipe says which direction (Q or p), formulation, kernel, step rule, preconditioner,
stopping test and box handling a run uses, its budgets, and what moves the particles before
and after SVGD (``stein.finish``). ``Recipe.parts(alpha, num_vars)`` builds the objects the
driver runs; ``RECIPES`` holds the named ones, so tests and benchmarks can parametrise over
them and a new behaviour is a new recipe, never a flag in the driver.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Mapping, Optional, Tuple

import numpy as np

from .directions import DIRECTIONS
from .drivers import Budget, Parts
from .exact import MetropolisMoves
from .finish import FeasibleStart, Reseed, Restore, with_alpha
from .formulations import make_formulation
from .kernels import IndependentKernel, RBFKernel
from .preconditioners import ConstantMetric, GaussNewton, Identity, SecantCurvature
from .step_size import make_step_rule
from .stopping import DisplacementTest, RelativeStationarityTest, StationarityTest

__all__ = ["Recipe", "RECIPES", "get_recipe", "for_problem"]


def _frozen(mapping: Optional[Mapping]) -> Mapping:
    return MappingProxyType(dict(mapping or {}))


@dataclass(frozen=True)
class Recipe:
    """A method: which parts, with which parameters (see the module docstring).

    ``penalty_cap`` caps a penalty formulation's weight at ``penalty_cap * alpha`` (the
    violation left at the cap scales with alpha / penalty) and ``penalty_start`` starts it
    at ``penalty_start * alpha`` (the penalty keeps its ratio to alpha f whatever alpha is),
    ``penalty_growth`` is its factor per outer iteration;
    ``phase_tolerance`` is the feasibility tolerance that ends the SVGD phase (the finish
    parts then bring every particle to the run's tolerance); ``stop_when_saturated`` ends
    the run once the penalty schedule is at its cap and an inner loop has converged on it.
    ``start``, ``at_cap`` and ``finish`` are parts (``stein.finish``) moving the particles
    before SVGD, once when the schedule reaches its cap, and after SVGD.
    """

    name: str
    direction: str = "Q"
    formulation: Any = "augmented_lagrangian"
    formulation_parameters: Mapping = field(default_factory=dict)
    penalty_cap: Optional[float] = None
    penalty_start: Optional[float] = None
    penalty_growth: Optional[float] = None
    pooling: str = "min"
    kernel: Any = "rbf"
    bandwidth_factor: float = 1.0
    step_rule: Any = "line_search"
    step_parameters: Mapping = field(default_factory=dict)
    preconditioner: Any = None          # None, a (d, d) SPD matrix, or a preconditioner object
    stopping: Any = DisplacementTest()
    box: str = "project"
    include_log_det: bool = True
    phase_tolerance: Optional[float] = None
    stop_when_saturated: bool = False
    start: Tuple[Any, ...] = ()
    at_cap: Tuple[Any, ...] = ()
    finish: Tuple[Any, ...] = ()
    max_steps: int = 5000
    max_outer_iterations: int = 50
    inner_max_steps: int = 200
    description: str = ""

    def __post_init__(self):
        object.__setattr__(self, "formulation_parameters", _frozen(self.formulation_parameters))
        object.__setattr__(self, "step_parameters", _frozen(self.step_parameters))
        if self.direction not in DIRECTIONS:
            raise ValueError(f"`direction` must be one of {tuple(DIRECTIONS)}, got "
                             f"{self.direction!r}")

    def replace(self, **changes) -> "Recipe":
        return dataclasses.replace(self, **changes)

    def parts(self, alpha: float, resample=None) -> Parts:
        if any(isinstance(v, str) and v == "auto" for v in (self.preconditioner, self.stopping)):
            # Not resolved for a problem (``for_problem``): the problem-free choice.
            return for_problem(self, None).parts(alpha, resample)
        parameters = dict(self.formulation_parameters)
        if (self.penalty_cap is not None and isinstance(self.formulation, str)
                and "max_penalty" not in parameters):
            parameters["max_penalty"] = self.penalty_cap * alpha
        if (self.penalty_start is not None and isinstance(self.formulation, str)
                and "initial_penalty" not in parameters):
            parameters["initial_penalty"] = self.penalty_start * alpha
        if (self.penalty_growth is not None and isinstance(self.formulation, str)
                and "penalty_growth" not in parameters):
            parameters["penalty_growth"] = self.penalty_growth
        formulation = make_formulation(self.formulation, **parameters)
        missing = [m for m in ("init", "evaluate", "update", "summary")
                   if not callable(getattr(formulation, m, None))]
        if missing:
            raise ValueError(f"`formulation` object {type(formulation).__name__} lacks "
                             f"{', '.join(missing)}(): a formulation needs init, evaluate, "
                             "update and summary (see stein.formulations)")
        if self.preconditioner is None:
            preconditioner = Identity()
        elif hasattr(self.preconditioner, "norm_sq"):
            preconditioner = self.preconditioner
        else:
            preconditioner = ConstantMetric(self.preconditioner)
        stopping = self.stopping
        if not all(callable(getattr(stopping, m, None))
                   for m in ("init", "update", "converged_when_rejected")):
            raise ValueError(f"`stopping` must have init(), update() and "
                             f"converged_when_rejected() (e.g. StationarityTest()), got "
                             f"{stopping!r}")
        return Parts(direction=DIRECTIONS[self.direction](), formulation=formulation,
                     kernel=_make_kernel(self.kernel, self.bandwidth_factor),
                     step_rule=make_step_rule(self.step_rule, **self.step_parameters),
                     preconditioner=preconditioner, stopping=stopping, box=self.box,
                     include_log_det=self.include_log_det, pooling=self.pooling,
                     stop_when_saturated=self.stop_when_saturated, resample=resample,
                     at_cap=with_alpha(self.at_cap, alpha))

    def budget(self) -> Budget:
        return Budget(self.max_steps, self.max_outer_iterations, self.inner_max_steps)


def _make_kernel(kernel, bandwidth_factor: float):
    if kernel == "rbf":
        return RBFKernel(bandwidth_factor=bandwidth_factor)
    if kernel == "independent":
        return IndependentKernel()
    if not callable(kernel):
        raise ValueError(f"`kernel` object must be callable as kernel(X), got "
                         f"{type(kernel).__name__}")
    return kernel


def _schedule(initial_penalty: float, max_penalty: float, growth: float = 4.0) -> dict:
    """A penalty formulation's schedule: from ``initial_penalty``, x ``growth`` per outer
    iteration, capped at ``max_penalty``."""
    return {"initial_penalty": initial_penalty, "penalty_growth": growth,
            "max_penalty": max_penalty}


#: The p method with its shared penalty capped at 100 alpha, until its inner loop converges
#: at the cap or every particle is within 1e-2; then the particles left outside are
#: restored. The cap keeps the stiffness that sets the one shared step small, so the
#: particles keep moving.
_CAPPED_P = Recipe("capped_p", direction="p", box="inequalities", penalty_cap=100.0,
                   phase_tolerance=1e-2, stop_when_saturated=True, finish=(Restore(),),
                   description="p method with a capped penalty, bounds as rows, then "
                               "restoration")

RECIPES = {
    # The default: the capped p method in two stages (the penalty at alpha while the
    # particles spread, then at its cap 100 alpha: at a fixed ratio to alpha f, so a large
    # alpha does not throw the particles out of the set and onto a corner of the box, where
    # coinciding particles stay together; the stages between only cost inner loops), the
    # particles restored onto the set as the cap starts (the stiff stage then starts where
    # its multipliers are small and the Gauss-Newton metric is close to the Hessian, instead
    # of pulling particles in from far off under steps the metric's missing constraint
    # curvature keeps small), with
    # hard bounds (projection: a cost that falls
    # outside the box cannot pull particles out of it), a start on the feasible set when
    # (almost) no initial particle is feasible, each particle stepping along its Gauss-Newton
    # metric (the cost's exact Hessian where every cost is linear or quadratic with a positive
    # definite Hessian, a per-particle secant estimate otherwise; the constraints' part exact)
    # with the inner loop stopping on the Newton decrement (``for_problem`` resolves both
    # "auto"s), and a finish that restores the particles left outside, re-seeds the ones
    # restoration cannot reach (reported in the result), and makes 50 Metropolis-adjusted
    # constrained moves per particle: they dissolve what the projections stacked on bounds
    # and boundaries and undo SVGD's under-spread in higher dimension, and never leave a
    # particle infeasible.
    "hybrid": _CAPPED_P.replace(
        name="hybrid", box="project", penalty_start=1.0, penalty_growth=100.0,
        kernel=RBFKernel(normalization="row"),
        start=(FeasibleStart(),), at_cap=(Restore(),), preconditioner="auto",
        # Growth 1.5 per step (not 2): with a Newton-like metric the accepted size settles,
        # and a trial at twice it is rejected every other step. Each particle moves at most
        # the particles' RMS spread in a trial: what bounds the step on a flat cost once
        # coordinates pushed through a bound go to it.
        step_parameters={"growth": 1.5, "particle_cap": 1.0},
        stopping="auto", finish=(Restore(), Reseed(), MetropolisMoves(num_moves=50)),
        description="the default: capped p method in two stages (penalty alpha, then "
                    "100 alpha from a restoration), hard bounds, feasible start where "
                    "needed, Gauss-Newton metric (exact or secant cost curvature), Newton-"
                    "decrement test, restoration, re-seeding, 50 Metropolis-adjusted "
                    "constrained moves"),
    "Q": Recipe("Q", direction="Q", description="paper Alg. 1: per-particle parameters, the "
                "box by projection"),
    "p": Recipe("p", direction="p", box="tanh", description="paper Alg. 2: shared parameters "
                "(pooled by min), the box by a tanh map"),
    "capped_p": _CAPPED_P,
    # Presets: the settings the robotics experiments converged with (each experiment's
    # module says why). A preset's formulation parameters stay when only the formulation's
    # name changes: ``RECIPES[name].replace(formulation="quadratic_penalty")``.
    #
    # A stiff constant-Hessian cost (trajectories): each particle steps along its
    # Gauss-Newton metric, so a penalty grown to 1e10 costs no more steps than 0.1, and the
    # inner loop stops on the squared Newton decrement, which a small step cannot fake.
    "gauss_newton": Recipe(
        "gauss_newton", direction="Q", box="project", stopping=StationarityTest(1e-3),
        formulation_parameters=_schedule(0.1, 1e10), inner_max_steps=200,
        description="Q, Gauss-Newton metric, stationarity test 1e-3, penalty 0.1 x4 to 1e10; "
                    "needs preconditioner=GaussNewton(cost_hessian)"),
    # Equality manifolds in joint space (arm IK): one step per particle (a stiff particle
    # does not set everyone's), short inner loops under a fast penalty schedule, a
    # row-normalised kernel (a particle's own cost pull is not divided by n); two outer
    # iterations after the cap the particles no longer move, the rare one caught in a
    # local conflict of the constraints is restored by Gauss-Newton, and 50 Metropolis-
    # adjusted moves on the manifold restore the spread the joint-space kernel cannot give
    # (a narrow direction, e.g. the end effector's yaw, collapses under a bandwidth set by
    # the arm's self-motion).
    "manifold": Recipe(
        "manifold", direction="Q", step_rule="per_particle_line_search",
        kernel=RBFKernel(bandwidth_factor=0.3, normalization="row"),
        formulation_parameters=_schedule(10.0, 1e8), inner_max_steps=20,
        max_outer_iterations=15, finish=(Restore(), MetropolisMoves(num_moves=50)),
        description="Q, per-particle line search, row-normalised RBF x0.3, penalty 10 x4 to "
                    "1e8 every 20 steps, 15 outer iterations, then restoration and 50 "
                    "Metropolis-adjusted moves"),
    # The p method on such a manifold: the row-normalised kernel with a local bandwidth, so
    # a particle's own constraint pull is not divided by n and its neighbours' differently
    # oriented constraint gradients barely mix in.
    "manifold_p": Recipe(
        "manifold_p", direction="p", box="tanh", step_rule="per_particle_line_search",
        kernel=RBFKernel(bandwidth_factor=0.05, normalization="row"),
        formulation_parameters=_schedule(10.0, 1e8), inner_max_steps=20,
        description="p, per-particle line search, row-normalised RBF x0.05, penalty 10 x4 to "
                    "1e8 every 20 steps"),
    # An objective redrawn before every step (``before_step``: a point subset, Stein ICP):
    # a line search would compare different functions, so Adam; the penalty grows by the
    # step count (x4 every 15 steps), not by an inner convergence test that noise rarely
    # passes. An experiment passes its own annealed Adam and kernel (e.g. SE3Kernel).
    "stochastic": Recipe(
        "stochastic", direction="Q", step_rule="adam",
        formulation_parameters=_schedule(1.0, 1e8), inner_max_steps=15,
        max_outer_iterations=10_000,
        description="Q, Adam, penalty 1 x4 to 1e8 every 15 steps, for objectives redrawn "
                    "every step"),
}


# The hybrid on such a manifold: its p phase with the per-particle steps, the short inner
# loops and a local bandwidth, the penalty from 10 under the hybrid's cap.
RECIPES["manifold_hybrid"] = RECIPES["capped_p"].replace(
    name="manifold_hybrid", step_rule="per_particle_line_search", bandwidth_factor=0.05,
    formulation_parameters={"initial_penalty": 10.0}, inner_max_steps=20,
    finish=(Restore(), MetropolisMoves(num_moves=50)),
    description="hybrid, per-particle line search, local RBF x0.05, penalty from 10 (cap 100 "
                "alpha) every 20 steps, then restoration and 50 Metropolis-adjusted moves")


def for_problem(recipe: Recipe, problem) -> Recipe:
    """Resolve the recipe's ``"auto"`` parts for ``problem``.

    ``preconditioner="auto"``: the Gauss-Newton metric, its cost part the problem's constant
    cost Hessian when it has one (every cost linear or quadratic) and it is positive
    definite, otherwise a per-particle secant estimate (:class:`SecantCurvature`).
    ``stopping="auto"``: the Newton-decrement test ``StationarityTest(1e-2)`` with that
    metric (a squared decrement in units of U = alpha f + L: the mean particle's predicted
    gain is 0.005 nats, far below a sample's spread in log density; an inner loop also ends
    when the decrement has not halved in 25 steps, and before the penalty's cap at 3e-2:
    that stage only explores, and its end is restored onto the set), the scale-free
    ``RelativeStationarityTest(1e-6)`` with any other preconditioner.
    """
    preconditioner = recipe.preconditioner
    if isinstance(preconditioner, str) and preconditioner == "auto":
        hessian = getattr(problem, "constant_cost_hessian", None)
        H = hessian() if callable(hessian) else None
        if H is not None and np.all(np.isfinite(H)) and np.allclose(H, H.T) \
                and np.linalg.eigvalsh(H)[0] > 1e-12 * max(1.0, float(np.abs(H).max())):
            preconditioner = GaussNewton(H)
        else:
            preconditioner = GaussNewton(SecantCurvature())
    stopping = recipe.stopping
    if isinstance(stopping, str) and stopping == "auto":
        stopping = (StationarityTest(1e-1, stall_steps=25, early_tolerance=3e-1)
                    if isinstance(preconditioner, GaussNewton)
                    else RelativeStationarityTest(1e-6))
    if preconditioner is recipe.preconditioner and stopping is recipe.stopping:
        return recipe
    return recipe.replace(preconditioner=preconditioner, stopping=stopping)


def get_recipe(method) -> Recipe:
    """``RECIPES[method]`` or a :class:`Recipe` itself."""
    if isinstance(method, Recipe):
        return method
    try:
        return RECIPES[method]
    except (KeyError, TypeError):
        raise ValueError(f"`method` must be one of {tuple(RECIPES)} or a Recipe, got "
                         f"{method!r}") from None
