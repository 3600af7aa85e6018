"""SvgdResult: the particles and what happened, with pydrake-like accessors."""
from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

import numpy as np

from .options import SOLVER_NAME

__all__ = ["SvgdStatus", "SvgdResult", "SvgdProgramResult", "svgd_solver_id"]  # noqa: F822  (lazy, __getattr__)


class SvgdStatus(enum.Enum):
    SUCCESS = "success"
    FEASIBLE_UNTRUSTED = "feasible_untrusted"
    FEASIBLE_NOT_CONVERGED = "feasible_not_converged"
    INFEASIBLE_PARTICLES = "infeasible_particles"


_MESSAGES = {
    SvgdStatus.SUCCESS: "every particle is feasible to the tolerance, the run converged and "
                        "the sample passed its check ({check})",
    SvgdStatus.FEASIBLE_UNTRUSTED: "every particle is feasible to the tolerance and the run "
                                   "converged, but the sample failed its check: {reasons}",
    SvgdStatus.FEASIBLE_NOT_CONVERGED: "every particle is feasible to the tolerance, but "
                                       "{ended} before the inner loop converged",
    SvgdStatus.INFEASIBLE_PARTICLES: "{ended} with {num_infeasible} of "
                                     "{num_particles} particles violating the constraints "
                                     "(max violation {max_violation:.3g} > tolerance "
                                     "{tolerance:.3g})",
}

#: How the SVGD phase ended (``SvgdResult.stop_reason``), in words.
_ENDINGS = {
    "converged": "the SVGD phase converged",
    "max_steps": "the step budget (max_steps) ended",
    "max_outer_iterations": "the outer-iteration budget (max_outer_iterations) ended",
    "saturated": "the penalty schedule reached its cap",
}


#: The pydrake ``SolutionResult`` name of each status: a result is a success only when
#: Drake would call it one.
_SOLUTION_RESULTS = {
    SvgdStatus.SUCCESS: "kSolutionFound",
    # More moves (or particles) are what an untrusted sample needs: the iterations ran out
    # before the distribution passed its check.
    SvgdStatus.FEASIBLE_UNTRUSTED: "kIterationLimit",
    SvgdStatus.FEASIBLE_NOT_CONVERGED: "kIterationLimit",
    SvgdStatus.INFEASIBLE_PARTICLES: "kInfeasibleConstraints",
}


_SOLVER_ID = None


def svgd_solver_id():
    """The one ``SolverId(SOLVER_NAME)`` of the process.

    Drake's ``SolverId`` compares a serial number given at construction, not the name, so
    two ``SolverId("SVGD")`` objects are unequal; Drake's own solvers keep one static id
    each, and so does SVGD.
    """
    global _SOLVER_ID
    if _SOLVER_ID is None:
        from pydrake.solvers import SolverId
        _SOLVER_ID = SolverId(SOLVER_NAME)
    return _SOLVER_ID


def _check_words(check) -> str:
    """The check in a few words: its moves and, with several modes, their shares."""
    if check is None:
        return "none made"
    words = f"{check.num_moves} exact moves kept the set's law"
    modes = getattr(check, "modes", None)
    if modes is not None:
        words += f", {modes.num_modes} modes' shares match their masses"
    return words


def _pinned_result(variables, x, result=None):
    """A pydrake result over ``variables`` holding ``x``, without ``set_x_val`` on a fresh one.

    ``set_x_val`` on a default-constructed ``MathematicalProgramResult`` ends the process in
    Drake 1.51 (its decision-variable index is unset). Solving the program ``variables = x``
    (Drake picks its linear-system solver) sets that index; ``result`` (a subclass
    instance, for instance) is filled in place when given.
    """
    from pydrake.solvers import (
        ChooseBestSolver,
        MakeSolver,
        MathematicalProgram,
        MathematicalProgramResult,
    )
    pinned = MathematicalProgram()
    pinned.AddDecisionVariables(variables)
    pinned.AddLinearEqualityConstraint(np.eye(len(variables)), x, variables)
    solver = MakeSolver(ChooseBestSolver(pinned))
    result = MathematicalProgramResult() if result is None else result
    solver.Solve(pinned, None, None, result)
    result.set_x_val(np.asarray(x, float))
    return result


def _make_program_result_class():
    from pydrake.solvers import MathematicalProgramResult

    class SvgdProgramResult(MathematicalProgramResult):
        """A pydrake ``MathematicalProgramResult`` of an SVGD run (see
        :meth:`SvgdResult.ToMathematicalProgramResult`).

        pydrake binds no setter for the optimal cost, the solver id or the solution pool,
        so those accessors are answered here from the SVGD result: ``get_optimal_cost``
        is the best particle's cost, ``get_solver_id`` is ``SolverId("SVGD")``, and the
        particles are the suboptimal solutions (``GetSuboptimalSolution(var, k)`` is
        particle ``k``, ``get_suboptimal_objective(k)`` its cost). ``is_success`` and
        ``get_solution_result`` are Drake's own, set from the SVGD status. C++ code that
        receives this object sees the best particle and the status, not these overrides.
        """

        def _attach(self, optimal_cost, particles, costs, index):
            self._svgd_cost = float(optimal_cost)
            self._svgd_particles = np.array(particles, float)
            self._svgd_costs = np.array(costs, float)
            self._svgd_index = index

        def get_optimal_cost(self):
            return self._svgd_cost

        def get_solver_id(self):
            return svgd_solver_id()

        def num_suboptimal_solution(self):
            return int(self._svgd_particles.shape[0])

        def _check_number(self, solution_number):
            n = self.num_suboptimal_solution()
            if not (isinstance(solution_number, (int, np.integer))
                    and 0 <= solution_number < n):
                raise IndexError(f"solution_number {solution_number!r} is out of range; "
                                 f"expected an int in [0, {n}) (one per particle)")

        def GetSuboptimalSolution(self, var, solution_number):
            self._check_number(solution_number)
            row = self._svgd_particles[solution_number]
            arr = np.asarray(var, dtype=object)
            try:
                cols = [self._svgd_index[v.get_id()] for v in arr.ravel()]
            except KeyError:
                raise ValueError("GetSuboptimalSolution: a variable is not a decision "
                                 "variable of the program") from None
            if arr.shape == ():
                return float(row[cols[0]])
            return row[cols].reshape(arr.shape)

        def get_suboptimal_objective(self, solution_number):
            self._check_number(solution_number)
            return float(self._svgd_costs[solution_number])

    return SvgdProgramResult


_PROGRAM_RESULT_CLASS = None


def __getattr__(name):
    # The subclass needs pydrake; built on first use so ``import drake_svgd.result`` stays
    # light.
    if name == "SvgdProgramResult":
        global _PROGRAM_RESULT_CLASS
        if _PROGRAM_RESULT_CLASS is None:
            _PROGRAM_RESULT_CLASS = _make_program_result_class()
        return _PROGRAM_RESULT_CLASS
    raise AttributeError(name)


@dataclass
class SvgdResult:
    """Particles in the program's decision-variable order and a report of the run.

    Attributes
    ----------
    particles : (n, d) array
    costs : (n,) cost f of each particle
    violations : (n,) max constraint violation of each particle (box included)
    feasible : (n,) bool, violation <= tolerance
    num_gradient_steps, num_outer_iterations : int
    status : SvgdStatus
    message : str
    history : list of dict, one per outer iteration (feasible fraction, max violation,
        step size, formulation parameters, ...)
    restoration : dict or None, the final Gauss-Newton restoration (hybrid, or
        ``restore_infeasible``): ``num_restored`` particles it started on, ``num_infeasible``
        left after it, ``iterations``, ``num_evaluations``, ``max_violation``; nested under
        ``"finish"`` beside ``"feasibility_phase"`` when a barrier's phase ran.
    num_restored : int, ``restoration["num_restored"]`` (0 without a restoration)
    recipe : the ``Recipe`` the run used, its "auto" parts resolved for this program (which
        metric and which stopping test)
    check : the verdict on the distribution (a ``MoveTrust`` from exact Metropolis moves,
        with the modes' weights where the particles found several), or None when the run
        did not get that far (some particle infeasible, or not converged)
    """

    particles: np.ndarray
    costs: np.ndarray
    violations: np.ndarray
    tolerance: float
    num_gradient_steps: int
    num_outer_iterations: int
    status: SvgdStatus
    history: List[Dict[str, Any]]
    wall_time: float
    options: Any
    decision_variables: Optional[np.ndarray] = None
    num_evaluations: int = 0
    restoration: Optional[Dict[str, Any]] = None
    stop_reason: str = "converged"
    num_rejected_steps: int = 0
    num_nonfinite: int = 0
    num_redrawn: int = 0
    recipe: Any = None
    check: Any = None
    _index: Dict[int, int] = field(default_factory=dict, repr=False)
    _trust: Any = field(default=None, repr=False)
    _problem: Any = field(default=None, repr=False)

    def __post_init__(self):
        if self.decision_variables is not None and not self._index:
            self._index = {v.get_id(): i for i, v in enumerate(self.decision_variables)}

    # --- what happened -------------------------------------------------------------------
    @property
    def feasible(self) -> np.ndarray:
        return self.violations <= self.tolerance

    @property
    def message(self) -> str:
        check = self.check
        return _MESSAGES[self.status].format(
            ended=_ENDINGS.get(self.stop_reason, self.stop_reason),
            num_infeasible=int(np.sum(~self.feasible)), num_particles=len(self.costs),
            max_violation=float(np.max(self.violations, initial=0.0)),
            tolerance=self.tolerance,
            check=_check_words(check),
            reasons="; ".join(getattr(check, "reasons", ()) or ("no check was made",)))

    def is_success(self) -> bool:
        """True when every particle is feasible, the run converged and the particles passed
        the check of the distribution (``check``: exact moves kept their law, and the
        modes' shares match their masses); a promise about the sample, not only about
        feasibility."""
        return self.status is SvgdStatus.SUCCESS

    @property
    def converged(self) -> bool:
        """Every particle is feasible and the run converged (whatever the check of the
        distribution said): the paper's notion of a finished run."""
        return self.status in (SvgdStatus.SUCCESS, SvgdStatus.FEASIBLE_UNTRUSTED)

    def get_solution_result(self):
        """The pydrake ``SolutionResult`` of the status (one table, ``_SOLUTION_RESULTS``).

        Every particle feasible, converged and the sample checked: ``kSolutionFound``;
        feasible but the step budget ended first, or the sample failed its check:
        ``kIterationLimit``; some particle infeasible: ``kInfeasibleConstraints``.
        """
        from pydrake.solvers import SolutionResult
        return getattr(SolutionResult, _SOLUTION_RESULTS[self.status])

    def get_solver_id(self):
        """``SolverId("SVGD")``, the id that keys SVGD's entries in ``SolverOptions``."""
        return svgd_solver_id()

    @property
    def best_index(self) -> int:
        """Index of the lowest-cost feasible particle (lowest violation if none is)."""
        feasible = self.feasible
        if feasible.any():
            return int(np.flatnonzero(feasible)[np.argmin(self.costs[feasible])])
        return int(np.argmin(self.violations))

    def get_optimal_cost(self) -> float:
        """Cost of the best particle (see ``best_index``)."""
        return float(self.costs[self.best_index])

    # --- particles by variable -----------------------------------------------------------
    def _columns(self, variables):
        arr = np.asarray(variables, dtype=object)
        try:
            cols = [self._index[v.get_id()] for v in arr.ravel()]
        except KeyError:
            raise ValueError("GetParticles/GetSolution: a variable is not a decision variable "
                             "of the solved program") from None
        except AttributeError:
            raise TypeError("expected pydrake symbolic Variable(s), got "
                            f"{type(arr.ravel()[0]).__name__}") from None
        return arr.shape, np.array(cols, dtype=int)

    def GetParticles(self, variables=None) -> np.ndarray:
        """Particles for ``variables``: (n,) for one Variable, (n, *shape) for an array."""
        if variables is None:
            return self.particles.copy()
        shape, cols = self._columns(variables)
        return self.particles[:, cols].reshape((self.particles.shape[0],) + shape)

    def GetSolution(self, variables=None):
        """The best particle's value (like pydrake: a float for one Variable)."""
        best = self.particles[self.best_index]
        if variables is None:
            return best.copy()
        shape, cols = self._columns(variables)
        if shape == ():
            return float(best[cols[0]])
        return best[cols].reshape(shape)

    def ToMathematicalProgramResult(self, prog):
        """A pydrake ``MathematicalProgramResult`` (an :class:`SvgdProgramResult`) of the run.

        It holds the best particle (``GetSolution``, ``EvalBinding``,
        ``GetInfeasibleConstraintNames`` work as for any Drake solver), Drake's
        ``SolutionResult`` of the SVGD status (``is_success()`` is False unless every
        particle is feasible and the run converged; ``kInfeasibleConstraints`` when some
        particle is not feasible), the best particle's cost, ``SolverId("SVGD")``, and every
        particle as a suboptimal solution in particle order. ``prog``'s decision variables
        may come in any order; they must be the solved program's.
        """
        from pydrake.solvers import SolutionResult
        variables = prog.decision_variables()
        if len(variables) != self.particles.shape[1]:
            raise ValueError(f"program has {len(variables)} decision variables, the result "
                             f"{self.particles.shape[1]}")
        X = self._particles_for(variables)
        best = self.best_index
        cls = __getattr__("SvgdProgramResult")
        result = _pinned_result(variables, X[best], cls())
        result.set_solution_result(getattr(SolutionResult, _SOLUTION_RESULTS[self.status]))
        result._attach(self.costs[best], X, self.costs,
                       {v.get_id(): i for i, v in enumerate(variables)})
        return result

    def _particles_for(self, variables) -> np.ndarray:
        """(n, len(variables)) particles in the columns of ``variables``."""
        if not self._index:
            return self.particles.copy()
        _, cols = self._columns(variables)
        return self.particles[:, cols]

    def GetInfeasibleConstraintNames(self, prog, tol: Optional[float] = None) -> List[List[str]]:
        """Drake's ``GetInfeasibleConstraintNames(prog, tol)`` for each particle.

        Returns a list of n lists of names, as
        ``MathematicalProgramResult.GetInfeasibleConstraintNames`` gives them for one point
        (Drake's own code, run on a result holding each particle in turn). A reporting
        path: one Drake call per particle.
        """
        variables = prog.decision_variables()
        X = self._particles_for(variables)
        holder = _pinned_result(variables, X[0])
        names = []
        for x in X:
            holder.set_x_val(x)
            names.append(list(holder.GetInfeasibleConstraintNames(prog, tol)))
        return names

    def EvalBinding(self, binding) -> np.ndarray:
        """The binding's evaluator output at every particle, (n, m).

        Row k is Drake's ``EvalBinding(binding)`` of a result holding particle k.
        """
        if self.decision_variables is None:
            raise ValueError("EvalBinding needs the result's decision variables (set by "
                             "SvgdSolver().Solve)")
        if any(v.get_id() not in self._index for v in binding.variables()):
            ev = binding.evaluator()
            raise ValueError(f"EvalBinding: binding {type(ev).__name__} "
                             f"'{ev.get_description()}' is not over the solved program's "
                             "decision variables")
        variables = self.decision_variables
        holder = _pinned_result(variables, self.particles[0])
        m = binding.evaluator().num_outputs()
        out = np.empty((self.particles.shape[0], m))
        for k, x in enumerate(self.particles):
            holder.set_x_val(x)
            out[k] = np.asarray(holder.EvalBinding(binding), float).reshape(m)
        return out

    @property
    def num_restored(self) -> int:
        """Particles the finishing moves (restoration, re-seeding) started on after SVGD."""
        reports = (self.restoration or {}).get("finish", [])
        return int(sum(r.get("num_restored", 0) + r.get("num_reseeded", 0)
                       for r in reports))

    @property
    def max_restoration_displacement(self) -> float:
        """The farthest a finishing move took a particle from where SVGD left it."""
        reports = (self.restoration or {}).get("finish", [])
        return float(max((r.get("max_displacement", 0.0) for r in reports), default=0.0))

    def trust(self, curvature: Optional[bool] = None):
        """How far the particles are from the target: the kernelized Stein discrepancy in
        the tangent space of the constraints (``stein.discrepancy``), computed on request.

        ``ratio`` about 1 reads as i.i.d. exact draws, well above 1 as a wrong set (e.g. a
        collapsed spread or a pile-up on a bound); ``trusted`` is the bootstrap test at the
        1 % level. It sees the shape of the set within each mode, not the modes' weights
        (the score is right on each mode): ``check`` and ``trust_summary()`` see those.
        ``curvature``: add the mean curvature of a curved equality set (2 d more
        evaluations; exact draws on a circle fail without it); by default exactly when
        the equality set is curved (its Jacobian not constant).
        """
        if self._trust is None:
            raise ValueError("this result was built without its problem; trust() needs the "
                             "run that made it")
        return self._trust(curvature=curvature)

    def trust_summary(self, num_moves: int = 20, seed: int = 0):
        """A cheap verdict on the particles from exact moves
        (:class:`~drake_svgd.stein.discrepancy.MoveTrust`, rule in
        :func:`~drake_svgd.stein.discrepancy.move_trust`).

        When the run ended with Metropolis-adjusted moves (the default's finish), free: the
        final set under the fixed-step moves the finish already made (acceptance, squared
        jump against the spread per coordinate, effective size, particles that never moved,
        drift of the moments). Otherwise ``num_moves`` such moves from the result's
        particles are made now, on a copy (about ``num_moves`` batched evaluations of the
        program with gradients, seeded by ``seed``), and judge the particles as they are:
        a set the moves carry elsewhere was not the target's.
        """
        if self.check is not None:
            return self.check
        reports = [r for r in (self.restoration or {}).get("finish", [])
                   if r.get("trust") is not None]
        if reports:
            return reports[-1]["trust"]
        if self._problem is None:
            raise ValueError("this result was built without its problem; trust_summary() "
                             "needs the run that made it")
        from .stein.exact import MetropolisMoves
        _, report = MetropolisMoves(alpha=self.options.alpha, num_moves=num_moves)(
            self._problem, self.particles, self.tolerance, np.random.default_rng(seed))
        if report.get("start_trust") is None:
            from .stein.discrepancy import move_trust
            return move_trust(self.particles, self.particles, np.zeros(len(self.costs)),
                              float("nan"), 0)
        return report["start_trust"]

    # --- diagnostics and pictures (drake_svgd.inference_data, drake_svgd.pictures) -------
    def to_inference_data(self):
        """An ArviZ ``InferenceData``: the draws under the program's variable names, the
        Metropolis finish's chains as chains (so ``arviz.summary`` reports effective sizes),
        cost, violation and ``lp`` as sample statistics
        (:func:`drake_svgd.inference_data.to_inference_data`). Needs the ``diagnostics``
        extra (ArviZ)."""
        from .inference_data import to_inference_data
        return to_inference_data(self)

    def plot(self, variables=None, *, max_variables: int = 4, path: Optional[str] = None):
        """The particles' pair plot, a matplotlib ``Figure``
        (:func:`drake_svgd.pictures.pair_plot`): the first ``max_variables`` variables, or
        ``variables`` (pydrake Variables, or names such as ``"q(2)"`` or ``"q"``); ``path``
        writes a PNG."""
        from .pictures import pair_plot
        return pair_plot(self, variables, max_variables=max_variables, path=path)

    def show_in_meshcat(self, plant, scene_graph, *, positions=None, meshcat=None,
                        num_shown: int = 8, opacity: float = 0.35,
                        path: Optional[str] = None):
        """Ghosted robot configurations of the particles in Meshcat
        (:func:`drake_svgd.pictures.show_particles_in_meshcat`) for a program over a
        MultibodyPlant's positions: ``plant`` and the ``scene_graph`` it is registered
        with, ``positions`` the program's variables for them (all decision variables by
        default); the best particle and ``num_shown - 1`` far from each other; ``path``
        writes the scene as a static HTML page. Returns the Meshcat."""
        from .pictures import show_particles_in_meshcat
        return show_particles_in_meshcat(self, plant, scene_graph, positions=positions,
                                         meshcat=meshcat, num_shown=num_shown,
                                         opacity=opacity, path=path)

    def summary(self) -> str:
        notes = []
        if self.num_restored:
            notes.append(f"{self.num_restored} restored after SVGD (moved at most "
                         f"{self.max_restoration_displacement:.3g})")
        if self.num_rejected_steps:
            notes.append(f"{self.num_rejected_steps} rejected steps")
        if self.num_nonfinite:
            notes.append(f"{self.num_nonfinite} particle-steps held back at non-finite values")
        if self.num_redrawn:
            notes.append(f"{self.num_redrawn} initial particles moved off non-finite values")
        extra = "".join(f", {note}" for note in notes)
        return (f"SVGD {self.status.value}: {self.message}; {len(self.costs)} particles, "
                f"{self.num_gradient_steps} gradient steps, {self.num_outer_iterations} outer "
                f"iterations{extra}, {self.wall_time:.2f} s")
