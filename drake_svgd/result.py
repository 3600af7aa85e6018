"""SvgdResult: the particles and what happened, with pydrake-like accessors."""
from __future__ import annotations

import copy
import dataclasses
import enum
import json
import os
import pickle
import uuid
import weakref
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Dict, List, Optional

import numpy as np

from .options import SOLVER_NAME

__all__ = ["SvgdStatus", "SvgdResult", "SvgdProgramResult", "svgd_solver_id", "NotKept"]  # noqa: F822  (lazy, __getattr__)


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
    "max_wall_time": "the time budget (max_wall_time) ended",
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
    _names: Optional[tuple] = field(default=None, repr=False)
    _by_name: Dict[str, int] = field(default_factory=dict, repr=False)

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
        """The particle columns of ``variables``: by variable id in the process that ran the
        solve; by name for a result from another process or a file (ids are per process)."""
        arr = np.asarray(variables, dtype=object)
        flat = arr.ravel()
        try:
            ids = [v.get_id() for v in flat]
        except AttributeError:
            raise TypeError("expected pydrake symbolic Variable(s), got "
                            f"{type(flat[0]).__name__}") from None
        if all(i in self._index for i in ids):
            cols = [self._index[i] for i in ids]
        elif self._by_name and all(v.get_name() in self._by_name for v in flat):
            cols = [self._by_name[v.get_name()] for v in flat]
        else:
            raise ValueError("GetParticles/GetSolution: a variable is not a decision variable "
                             "of the solved program") from None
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
        if len(variables) == 0:
            raise ValueError(f"ToMathematicalProgramResult: the program has no decision "
                             f"variables, the result {self.particles.shape[1]}; pass the "
                             "program that was solved")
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
        if not self._index and not self._by_name:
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
    def nonfinite_particles(self) -> np.ndarray:
        """Indices of the particles whose final cost or violation is not finite: the verdict
        reports them infeasible (cost NaN, violation inf) instead of raising."""
        return np.flatnonzero(~(np.isfinite(self.costs) & np.isfinite(self.violations)))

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

    def show_paths_in_meshcat(self, plant, scene_graph, configurations, frame, *,
                              num_shown: int = 8, meshcat=None,
                              path: Optional[str] = None, point=None):
        """The paths of a plant ``frame`` (its origin in the world) along the particles'
        trajectories in Meshcat
        (:func:`drake_svgd.pictures.show_particle_paths_in_meshcat`): ``configurations``
        maps the particles (n, d) to joint configurations (n, T, num_positions), e.g.
        :func:`drake_svgd.pictures.kinematic_trajectory_configurations`; the best path, with
        the robot ghosted at its end, and ``num_shown - 1`` far from each other; ``point``
        (3,) in ``frame`` is drawn instead of its origin; ``path`` writes the scene as a
        static HTML page. Returns the Meshcat."""
        from .pictures import show_particle_paths_in_meshcat
        return show_particle_paths_in_meshcat(self, plant, scene_graph, configurations,
                                              frame, num_shown=num_shown, meshcat=meshcat,
                                              path=path, point=point)

    def summary(self) -> str:
        notes = []
        if self.num_restored:
            notes.append(f"{self.num_restored} restored after SVGD (moved at most "
                         f"{self.max_restoration_displacement:.3g})")
        if self.num_rejected_steps:
            notes.append(f"{self.num_rejected_steps} rejected steps")
        if self.num_nonfinite:
            notes.append(f"{self.num_nonfinite} particle-steps held back at non-finite values")
        if self.nonfinite_particles.size:
            notes.append(f"{self.nonfinite_particles.size} particles end at non-finite "
                         f"values (reported infeasible)")
        if self.num_redrawn:
            notes.append(f"{self.num_redrawn} initial particles moved off non-finite values")
        extra = "".join(f", {note}" for note in notes)
        return (f"SVGD {self.status.value}: {self.message}; {len(self.costs)} particles, "
                f"{self.num_gradient_steps} gradient steps, {self.num_outer_iterations} outer "
                f"iterations{extra}, {self.wall_time:.2f} s")

    # --- results you can keep ------------------------------------------------------------
    @property
    def variable_names(self) -> Optional[tuple]:
        """The decision variables' names, in particle-column order (None if unknown)."""
        if self.decision_variables is not None:
            return tuple(v.get_name() for v in self.decision_variables)
        return self._names

    def __getstate__(self) -> dict:
        """What a pickle keeps (see :func:`_portable`): the arrays and reports; the variables
        by name and id; the program only as a key to this process's live results, so a copy
        made here refers to the same program while the original result exists."""
        state = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                 if f.name not in _PROCESS_ONLY}
        for name in ("options", "recipe", "history", "restoration"):
            state[name] = _portable(state[name])
        state["_names"] = self.variable_names
        # Variable ids of this process, by column (a copy of a copy keeps them too).
        state["_ids"] = (tuple(int(i) for i in sorted(self._index, key=self._index.get))
                         if self._index else None)
        state["_origin"] = _origin()
        state["_live"] = _register_live(self)
        return state

    def __setstate__(self, state: dict) -> None:
        state = dict(state)
        ids, origin, key = state.pop("_ids"), state.pop("_origin"), state.pop("_live")
        for f in dataclasses.fields(self):
            if f.name not in state:
                object.__setattr__(self, f.name, f.default_factory() if callable(
                    f.default_factory) else f.default)
        for name, value in state.items():
            object.__setattr__(self, name, value)
        here = origin == _origin()
        live = _LIVE.get(key) if here else None
        if live is not None:
            self._live = live
            self.decision_variables, self._problem, self._trust = (
                live.decision_variables, live.problem, live.trust)
        if here and ids is not None:
            self._index = {i: k for k, i in enumerate(ids)}
        elif self._names is not None:
            self._by_name = _unique_names(self._names)

    def __deepcopy__(self, memo) -> "SvgdResult":
        """An independent copy of the arrays, history and reports; the options, recipe,
        variables and program (objects the result does not own) shared by reference."""
        new = object.__new__(type(self))
        new.__dict__.update(self.__dict__)
        memo[id(self)] = new
        for name in ("particles", "costs", "violations", "history", "restoration", "_index",
                     "_by_name"):
            object.__setattr__(new, name, copy.deepcopy(getattr(self, name), memo))
        return new

    def save(self, path) -> None:
        """Write the result to ``path`` (a ``.npz`` file, numpy's own format; read it back with
        :meth:`SvgdResult.load`, no pickle involved).

        Arrays: ``particles`` (n, d), ``costs`` (n,), ``violations`` (n,), ``variable_names``
        (d,), for a run with ``record_particles``, ``history_particles_<k>`` for history
        entry k, and ``finish_chains_<k>`` for the Metropolis chains of finish report k.
        ``meta``: one JSON string with ``format`` ("drake_svgd.SvgdResult"), ``version``,
        the scalars (``tolerance``, ``status``, ``stop_reason``, counts, ``wall_time``),
        ``options`` and ``recipe`` (their fields; an object is written as
        ``{"__object__": repr}``), ``history`` and ``restoration`` (numbers, strings, lists).
        The program and its variables are not written: the loaded result finds particles by
        variable name.
        """
        arrays = {"particles": np.asarray(self.particles, float),
                  "costs": np.asarray(self.costs, float),
                  "violations": np.asarray(self.violations, float)}
        names = self.variable_names
        if names is not None:
            arrays["variable_names"] = np.array(names, dtype=str)
        history = []
        for k, entry in enumerate(self.history or []):
            entry = dict(entry)
            if "particles" in entry:
                arrays[f"history_particles_{k}"] = np.asarray(entry.pop("particles"), float)
            history.append(entry)
        meta = {"format": _FORMAT, "version": _FORMAT_VERSION,
                "status": self.status.value, "history": history,
                **{name: getattr(self, name) for name in _SAVED_SCALARS},
                "options": self.options, "recipe": self.recipe,
                "restoration": _chains_to_arrays(self.restoration, arrays),
                "check": _check_data(self.check)}
        arrays["meta"] = np.array(json.dumps(_json_data(meta)))
        with open(path, "wb") as f:
            np.savez_compressed(f, **arrays)

    @classmethod
    def load(cls, path) -> "SvgdResult":
        """A result written by :meth:`save`. Its particles are found by variable name
        (``GetParticles(x)``, ``ToMathematicalProgramResult(prog)`` with the program
        rebuilt); options and recipe are rebuilt from their fields, an object that was not
        plain data standing as a :class:`NotKept`; ``trust()`` needs the run and raises."""
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
        try:
            meta = json.loads(str(arrays.pop("meta")))
        except (KeyError, ValueError) as exc:
            raise ValueError(f"{path} is not a saved SvgdResult (no readable `meta`)") from exc
        if meta.get("format") != _FORMAT or meta.get("version") != _FORMAT_VERSION:
            raise ValueError(f"{path} is not a saved SvgdResult of format {_FORMAT} version "
                             f"{_FORMAT_VERSION}; got {meta.get('format')!r} version "
                             f"{meta.get('version')!r}")
        history = [_from_json(e) for e in meta["history"]]
        for k, entry in enumerate(history):
            if f"history_particles_{k}" in arrays:
                entry["particles"] = arrays[f"history_particles_{k}"]
        restoration = _chains_from_arrays(_from_json(meta["restoration"]), arrays)
        names = arrays.get("variable_names")
        names = None if names is None else tuple(str(v) for v in names)
        return cls(particles=arrays["particles"], costs=arrays["costs"],
                   violations=arrays["violations"], status=SvgdStatus(meta["status"]),
                   history=history, options=_from_json(meta["options"]),
                   recipe=_from_json(meta["recipe"]),
                   restoration=restoration,
                   check=_check_from_data(meta.get("check")), _names=names,
                   _by_name={} if names is None else _unique_names(names),
                   **{name: meta[name] for name in _SAVED_SCALARS})


# --- persistence helpers ---------------------------------------------------------------------

def _chains_to_arrays(restoration, arrays: dict):
    """``restoration`` with each finish report's Metropolis ``"chains"`` moved to
    ``arrays["finish_chains_<k>"]`` (report k), so they are saved as arrays, not JSON."""
    if not restoration or not restoration.get("finish"):
        return restoration
    finish = []
    for k, report in enumerate(restoration["finish"]):
        if isinstance(report, dict) and "chains" in report:
            report = dict(report)
            arrays[f"finish_chains_{k}"] = np.asarray(report.pop("chains"), float)
        finish.append(report)
    return {**restoration, "finish": finish}


def _chains_from_arrays(restoration, arrays: dict):
    """The inverse of :func:`_chains_to_arrays` on a loaded ``restoration``."""
    for k, report in enumerate((restoration or {}).get("finish", [])):
        if f"finish_chains_{k}" in arrays:
            report["chains"] = arrays[f"finish_chains_{k}"]
    return restoration


def _check_data(check) -> Optional[dict]:
    """The check (a ``MoveTrust``, its ``ModeCheck`` inside) as plain data."""
    if check is None:
        return None
    data = {k: (np.asarray(v).tolist() if isinstance(v, np.ndarray) else v)
            for k, v in check._asdict().items() if k != "modes"}
    data["reasons"] = list(check.reasons)
    modes = getattr(check, "modes", None)
    if modes is not None:
        data["modes"] = {k: (np.asarray(v).tolist() if isinstance(v, np.ndarray) else
                             list(v) if isinstance(v, tuple) else v)
                         for k, v in modes._asdict().items()}
    return data


def _check_from_data(data: Optional[dict]):
    """The check rebuilt from :func:`_check_data`."""
    if data is None:
        return None
    from .stein.discrepancy import MoveTrust
    from .stein.modes import ModeCheck
    data = dict(data)
    modes = data.pop("modes", None)
    if modes is not None:
        modes = ModeCheck(**{k: (np.asarray(v, float) if k in ("shares", "masses", "errors")
                                 else tuple(v) if k == "reasons" else v)
                             for k, v in modes.items()})
    data["jump_ratio"] = np.asarray(data["jump_ratio"], float)
    data["reasons"] = tuple(data["reasons"])
    return MoveTrust(**data, modes=modes)


_FORMAT, _FORMAT_VERSION = "drake_svgd.SvgdResult", 1

#: Scalar fields written by ``save`` as they are.
_SAVED_SCALARS = ("tolerance", "num_gradient_steps", "num_outer_iterations", "wall_time",
                  "num_evaluations", "stop_reason", "num_rejected_steps", "num_nonfinite",
                  "num_redrawn")

#: Fields that only mean something in the process that ran the solve.
_PROCESS_ONLY = ("decision_variables", "_index", "_trust", "_problem", "_by_name")

_TOKEN = uuid.uuid4().hex


def _origin() -> tuple:
    """This process: its pid (a forked child has another) and a token (a later process with
    the same pid has another)."""
    return (os.getpid(), _TOKEN)


class _Live:
    """What a result refers to in the process that made it (held by the result; found by
    its copies while the result exists)."""

    __slots__ = ("decision_variables", "problem", "trust", "key", "__weakref__")

    def __init__(self, result: SvgdResult):
        self.decision_variables = result.decision_variables
        self.problem = result._problem
        self.trust = result._trust
        self.key = uuid.uuid4().hex


_LIVE: "weakref.WeakValueDictionary[str, _Live]" = weakref.WeakValueDictionary()


def _register_live(result: SvgdResult) -> str:
    """The key under which this result's live references are found in this process."""
    live = result.__dict__.get("_live")
    if live is None:
        live = _Live(result)
        object.__setattr__(result, "_live", live)
        _LIVE[live.key] = live
    return live.key


def _unique_names(names) -> Dict[str, int]:
    """Name -> column for the names that occur once (a repeated name finds nothing)."""
    counts: Dict[str, int] = {}
    for name in names:
        counts[name] = counts.get(name, 0) + 1
    return {name: k for k, name in enumerate(names) if counts[name] == 1}


class NotKept:
    """Stands in, in a pickled, copied or loaded result, for an object that could not be
    kept (a lambda ``before_step``, a part holding a program): its description, and a
    clear error if it is called."""

    def __init__(self, description: str):
        self.description = str(description)

    def __repr__(self) -> str:
        return f"NotKept({self.description!r})"

    def __eq__(self, other) -> bool:
        return isinstance(other, NotKept) and other.description == self.description

    def __hash__(self) -> int:
        return hash(self.description)

    def __call__(self, *args, **kwargs):
        raise TypeError(f"{self.description} was not kept with the result (it could not be "
                        "pickled or saved); pass the object itself again")


class _Rebuild:
    """Pickled as ``function(fields)``: an options or recipe object rebuilt on load."""

    def __init__(self, function, fields: dict):
        self.function, self.fields = function, fields

    def __reduce__(self):
        return (self.function, (self.fields,))


def _options_from_fields(fields: dict):
    """An ``SvgdOptions`` with these field values, not validated again (a field may be a
    :class:`NotKept`)."""
    from .options import SvgdOptions
    options = object.__new__(SvgdOptions)
    for f in dataclasses.fields(SvgdOptions):
        object.__setattr__(options, f.name, fields.get(f.name, f.default))
    return options


def _recipe_from_fields(fields: dict):
    from .stein.methods import Recipe
    return Recipe(**fields)


def _kind(value) -> Optional[str]:
    name = type(value).__name__
    module = type(value).__module__
    if name == "SvgdOptions" and module == "drake_svgd.options":
        return "options"
    if name == "Recipe" and module == "drake_svgd.stein.methods":
        return "recipe"
    return None


def _portable(value):
    """``value`` with everything pickle cannot take replaced: mapping proxies by dicts,
    options and recipes by their rebuild, any other unpicklable object by a NotKept."""
    if value is None or isinstance(value, (bool, int, float, str, np.ndarray, np.generic,
                                           enum.Enum)):
        return value
    kind = _kind(value)
    if kind is not None:
        fields = {f.name: _portable(getattr(value, f.name))
                  for f in dataclasses.fields(value)}
        return _Rebuild(_options_from_fields if kind == "options" else _recipe_from_fields,
                        fields)
    if isinstance(value, (dict, MappingProxyType)):
        return {k: _portable(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_portable(v) for v in value]
    if isinstance(value, tuple) and not hasattr(value, "_fields"):
        return tuple(_portable(v) for v in value)
    try:
        pickle.dumps(value)
    except Exception:  # noqa: BLE001  any reason it cannot travel: keep its description
        return NotKept(repr(value))
    return value


def _json_data(value):
    """``value`` as JSON data: numbers, strings, lists, dicts; a named tuple of the package
    as ``{"__namedtuple__": "module.Name", "fields": {...}}``; options and recipes as
    ``{"__options__" / "__recipe__": fields}``; any other object as ``{"__object__": repr}``."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, enum.Enum):
        return _json_data(value.value)
    if isinstance(value, NotKept):
        return {"__object__": value.description}
    kind = _kind(value)
    if kind is not None:
        return {f"__{kind}__": {f.name: _json_data(getattr(value, f.name))
                                for f in dataclasses.fields(value)}}
    if isinstance(value, (dict, MappingProxyType)):
        return {str(k): _json_data(v) for k, v in value.items()}
    if isinstance(value, tuple) and hasattr(value, "_fields"):
        cls = type(value)
        if cls.__module__.startswith("drake_svgd."):
            return {"__namedtuple__": f"{cls.__module__}.{cls.__qualname__}",
                    "fields": {k: _json_data(v) for k, v in value._asdict().items()}}
    if isinstance(value, (list, tuple)):
        return [_json_data(v) for v in value]
    return {"__object__": repr(value)}


def _from_json(value):
    """The inverse of :func:`_json_data` as far as data goes (lists stay lists; an object
    comes back as a NotKept)."""
    if isinstance(value, list):
        return [_from_json(v) for v in value]
    if not isinstance(value, dict):
        return value
    if set(value) == {"__object__"}:
        return NotKept(value["__object__"])
    if set(value) == {"__options__"}:
        return _options_from_fields(_from_json(value["__options__"]))
    if set(value) == {"__recipe__"}:
        fields = _from_json(value["__recipe__"])
        for name in ("start", "at_cap", "finish"):
            if isinstance(fields.get(name), list):
                fields[name] = tuple(fields[name])
        return _recipe_from_fields(fields)
    if set(value) == {"__namedtuple__", "fields"}:
        import importlib
        module, _, name = value["__namedtuple__"].rpartition(".")
        if module.startswith("drake_svgd."):
            cls = getattr(importlib.import_module(module), name, None)
            if isinstance(cls, type) and issubclass(cls, tuple) and hasattr(cls, "_fields"):
                return cls(**_from_json(value["fields"]))
    return {k: _from_json(v) for k, v in value.items()}
