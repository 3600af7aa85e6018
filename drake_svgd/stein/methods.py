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
from typing import Any, Tuple

import numpy as np

from .box import make_box
from .directions import DIRECTIONS
from .drivers import Budget, Parts
from .exact import MetropolisMoves
from .finish import FeasibleStart, Reseed, Restore, with_alpha
from .formulations import AugmentedLagrangian, PerAlpha, make_formulation
from .kernels import IndependentKernel, RBFKernel
from .preconditioners import ConstantMetric, GaussNewton, Identity, SecantCurvature
from .step_size import BacktrackingLineSearch, make_step_rule
from .stopping import DisplacementTest, RelativeStationarityTest, StationarityTest

__all__ = ["Recipe", "RECIPES", "get_recipe", "for_problem"]


@dataclass(frozen=True)
class Recipe:
    """A method: which parts (see the module docstring), each a configured object or a name.

    ``formulation`` (a schedule given in units of alpha with ``PerAlpha``: the penalty keeps
    its ratio to alpha f whatever alpha is); ``box`` (``stein.box``); ``start``, ``at_cap``
    and ``finish``: parts moving the particles before SVGD, once when the schedule reaches
    its limit, and after SVGD (``stein.finish``, ``stein.exact``); ``budget``: the run's
    step and iteration budgets (``drivers.Budget``). Switching the formulation by name
    keeps the schedule (``replace(formulation="quadratic_penalty")``).
    """

    name: str
    direction: str = "Q"
    formulation: Any = "augmented_lagrangian"
    kernel: Any = "rbf"
    step_rule: Any = "line_search"
    preconditioner: Any = None          # None, a (d, d) SPD matrix, or a preconditioner object
    stopping: Any = DisplacementTest()
    box: Any = "project"
    start: Tuple[Any, ...] = ()
    at_cap: Tuple[Any, ...] = ()
    finish: Tuple[Any, ...] = ()
    budget: Budget = field(default_factory=Budget)
    description: str = ""

    def __post_init__(self):
        if self.direction not in DIRECTIONS:
            raise ValueError(f"`direction` must be one of {tuple(DIRECTIONS)}, got "
                             f"{self.direction!r}")

    def replace(self, **changes) -> "Recipe":
        """A copy with ``changes``; a formulation named anew keeps this one's schedule."""
        new = changes.get("formulation")
        if isinstance(new, str) and not isinstance(self.formulation, str):
            changes["formulation"] = _renamed(self.formulation, new)
        return dataclasses.replace(self, **changes)

    def parts(self, alpha: float) -> Parts:
        """The objects the driver runs, for a run at ``alpha``."""
        if any(isinstance(v, str) and v == "auto" for v in (self.preconditioner, self.stopping)):
            # Not resolved for a problem (``for_problem``): the problem-free choice.
            return for_problem(self, None).parts(alpha)
        formulation = make_formulation(self.formulation)
        missing = [m for m in ("init", "evaluate", "update", "summary", "saturated",
                               "at_alpha") if not callable(getattr(formulation, m, None))]
        if missing:
            raise ValueError(f"`formulation` object {type(formulation).__name__} lacks "
                             f"{', '.join(missing)}(): a formulation needs init, evaluate, "
                             "update, summary, saturated and at_alpha (see "
                             "stein.formulations)")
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
        return Parts(direction=DIRECTIONS[self.direction](),
                     formulation=formulation.at_alpha(alpha),
                     kernel=_make_kernel(self.kernel), step_rule=make_step_rule(self.step_rule),
                     preconditioner=preconditioner, stopping=stopping,
                     box=make_box(self.box), at_cap=with_alpha(self.at_cap, alpha))


def _renamed(formulation, name: str):
    """The formulation ``name`` with the schedule of ``formulation`` (the fields both have)."""
    schedule = {k: v for k, v in getattr(formulation, "schedule", dict)().items()}
    cls_fields = make_formulation(name).schedule()
    return make_formulation(name, **{k: v for k, v in schedule.items() if k in cls_fields})


def _make_kernel(kernel):
    if kernel == "rbf":
        return RBFKernel()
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
_CAPPED_P = Recipe("capped_p", direction="p", box="inequalities",
                   formulation=AugmentedLagrangian(max_penalty=PerAlpha(100.0)),
                   stopping=DisplacementTest(phase_tolerance=1e-2, stop_at_limit=True),
                   finish=(Restore(),),
                   description="p method with a capped penalty, bounds as rows, then "
                               "restoration")

RECIPES = {
    # The default: the capped p method in two stages (the penalty at alpha while the
    # particles spread, then at its cap 100 alpha: at a fixed ratio to alpha f, a large
    # alpha does not throw the particles out of the set onto a corner of the box), the
    # particles restored onto the set as the cap starts (the stiff stage starts where its
    # multipliers are small and the Gauss-Newton metric is close to the Hessian), hard
    # bounds (projection: a cost that falls outside the box cannot pull particles out of
    # it), a start on the feasible set when (almost) no initial particle is feasible, each
    # particle stepping along its Gauss-Newton metric with the inner loop stopping on the
    # Newton decrement (``for_problem`` resolves both "auto"s), a row-normalised kernel (the
    # metric's kernel average then matches the Hessian the line search sees), and a finish
    # that restores the particles left outside, re-seeds the ones restoration cannot reach
    # and makes 50 Metropolis-adjusted constrained moves with jumps between the modes: they
    # dissolve what the projections stacked on faces, undo SVGD's under-spread, put each
    # mode at its mass, and never leave a particle infeasible.
    "hybrid": _CAPPED_P.replace(
        name="hybrid", box="project",
        formulation=AugmentedLagrangian(initial_penalty=PerAlpha(1.0), penalty_growth=100.0,
                                        max_penalty=PerAlpha(100.0)),
        kernel=RBFKernel(normalization="row"),
        start=(FeasibleStart(),), at_cap=(Restore(),), preconditioner="auto",
        # Growth 1.5 per step (not 2): with a Newton-like metric the accepted size settles,
        # and a trial at twice it is rejected every other step. Each particle moves at most
        # the particles' RMS spread in a trial: what bounds the step on a flat cost once
        # coordinates pushed through a bound go to it.
        step_rule=BacktrackingLineSearch(growth=1.5, particle_cap=1.0),
        stopping="auto", finish=(Restore(), Reseed(), MetropolisMoves(num_moves=50)),
        description="the default: capped p method in two stages (penalty alpha, then "
                    "100 alpha from a restoration), hard bounds, feasible start where "
                    "needed, Gauss-Newton metric (exact or secant cost curvature), Newton-"
                    "decrement test, row-normalised kernel, restoration, re-seeding, 50 "
                    "Metropolis-adjusted constrained moves with mode jumps"),
    "Q": Recipe("Q", direction="Q", description="paper Alg. 1: per-particle parameters, the "
                "box by projection"),
    "p": Recipe("p", direction="p", box="tanh", description="paper Alg. 2: shared parameters "
                "(pooled by min), the box by a tanh map"),
    "capped_p": _CAPPED_P,
    # Presets: the settings the robotics experiments converged with (each experiment's
    # module says why). A preset's schedule stays when only the formulation's name changes:
    # ``RECIPES[name].replace(formulation="quadratic_penalty")``.
    #
    # A stiff constant-Hessian cost (trajectories): each particle steps along its
    # Gauss-Newton metric, so a penalty grown to 1e10 costs no more steps than 0.1, and the
    # inner loop stops on the squared Newton decrement, which a small step cannot fake.
    "gauss_newton": Recipe(
        "gauss_newton", direction="Q", box="project", stopping=StationarityTest(1e-3),
        formulation=AugmentedLagrangian(**_schedule(0.1, 1e10)),
        description="Q, Gauss-Newton metric, stationarity test 1e-3, penalty 0.1 x4 to 1e10; "
                    "needs preconditioner=GaussNewton(cost_hessian)"),
    # Equality manifolds in joint space (arm IK): one step per particle (a stiff particle
    # does not set everyone's), short inner loops under a fast penalty schedule, a
    # row-normalised kernel (a particle's own cost pull is not divided by n); the rare
    # particle caught in a local conflict of the constraints is restored by Gauss-Newton,
    # and 50 Metropolis-adjusted moves on the manifold restore the spread the joint-space
    # kernel cannot give (a narrow direction, e.g. the end effector's yaw, collapses under
    # a bandwidth set by the arm's self-motion).
    "manifold": Recipe(
        "manifold", direction="Q", step_rule="per_particle_line_search",
        kernel=RBFKernel(bandwidth_factor=0.3, normalization="row"),
        formulation=AugmentedLagrangian(**_schedule(10.0, 1e8)),
        budget=Budget(inner_max_steps=20, max_outer_iterations=15),
        finish=(Restore(), MetropolisMoves(num_moves=50)),
        description="Q, per-particle line search, row-normalised RBF x0.3, penalty 10 x4 to "
                    "1e8 every 20 steps, 15 outer iterations, then restoration and 50 "
                    "Metropolis-adjusted moves"),
    # The p method on such a manifold: the row-normalised kernel with a local bandwidth, so
    # a particle's own constraint pull is not divided by n and its neighbours' differently
    # oriented constraint gradients barely mix in.
    "manifold_p": Recipe(
        "manifold_p", direction="p", box="tanh", step_rule="per_particle_line_search",
        kernel=RBFKernel(bandwidth_factor=0.05, normalization="row"),
        formulation=AugmentedLagrangian(**_schedule(10.0, 1e8)),
        budget=Budget(inner_max_steps=20),
        description="p, per-particle line search, row-normalised RBF x0.05, penalty 10 x4 to "
                    "1e8 every 20 steps"),
    # An objective redrawn before every step (``before_step``: a point subset, Stein ICP):
    # a line search would compare different functions, so Adam; the penalty grows by the
    # step count (x4 every 15 steps), not by an inner convergence test that noise rarely
    # passes. An experiment passes its own annealed Adam and kernel (e.g. SE3Kernel).
    "stochastic": Recipe(
        "stochastic", direction="Q", step_rule="adam",
        formulation=AugmentedLagrangian(**_schedule(1.0, 1e8)),
        budget=Budget(inner_max_steps=15, max_outer_iterations=10_000),
        description="Q, Adam, penalty 1 x4 to 1e8 every 15 steps, for objectives redrawn "
                    "every step"),
}


# The hybrid on such a manifold: its p phase with the per-particle steps, the short inner
# loops and a local bandwidth, the penalty from 10 under the hybrid's cap.
RECIPES["manifold_hybrid"] = RECIPES["capped_p"].replace(
    name="manifold_hybrid", step_rule="per_particle_line_search",
    kernel=RBFKernel(bandwidth_factor=0.05),
    formulation=AugmentedLagrangian(initial_penalty=10.0, max_penalty=PerAlpha(100.0)),
    budget=Budget(inner_max_steps=20), finish=(Restore(), MetropolisMoves(num_moves=50)),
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
        # The p phase's own ending (``capped_p``): a looser feasibility tolerance, then the
        # finish, and no more outer iterations once the penalty is at its cap.
        ending = dict(phase_tolerance=1e-2, stop_at_limit=True)
        stopping = (StationarityTest(1e-1, stall_steps=25, early_tolerance=3e-1, **ending)
                    if isinstance(preconditioner, GaussNewton)
                    else RelativeStationarityTest(1e-6, **ending))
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
