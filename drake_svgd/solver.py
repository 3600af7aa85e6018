"""SvgdSolver: the front door. A MathematicalProgram in, a distribution of particles out.

Why not a subclass of pydrake's ``SolverInterface``: that interface's ``Solve`` must return a
``MathematicalProgramResult``, which has no place for particles, per-particle violations or a
history; a subclass would hand the user the one thing SVGD is not about (a single point) and
hide the rest. ``SvgdSolver`` mirrors the interface's names instead (``id()``,
``solver_id()``, ``available()``, ``enabled()``, ``Solve(prog, initial_guess,
solver_options)``), reads pydrake ``SolverOptions`` keyed by ``SvgdSolver.id()``, and
``SvgdResult.ToMathematicalProgramResult(prog)`` gives a real pydrake result for the best
particle when one is needed downstream.
"""
from __future__ import annotations

import contextlib
import functools
import time
from typing import Optional, Union

import numpy as np

from .options import SOLVER_NAME, SvgdOptions
from .result import SvgdResult, SvgdStatus
from .stein.drivers import nonfinite_rows, run
from .stein.finish import apply_all, with_alpha
from .stein.initial import initial_particles
from .stein.kernels import _single_threaded_blas
from .stein.methods import for_problem
from .stein.problem import BatchedProblem, max_violation

__all__ = ["SvgdSolver", "sample"]


def _check_interior(problem, X, formulation, names):
    """A log barrier has no value outside its inequalities: say which rows, and the fix."""
    if not getattr(formulation, "needs_interior_start", False) or problem.num_inequalities == 0:
        return
    outside = problem.evaluate(X, gradients=False).inequalities >= 0
    if not outside.any():
        return
    rows = np.unique(np.argwhere(outside)[:, 1])
    row_names = [names[r] if names is not None and r < len(names) else f"row {r}"
                 for r in rows[:3]]
    raise ValueError(
        f"log_barrier needs every particle strictly inside the inequalities, but "
        f"{int(outside.any(axis=1).sum())} of {X.shape[0]} initial particles are not "
        f"(violated: {', '.join(row_names)}); pass feasible `initial_guess` particles, set "
        "`start=(InteriorStart(),)`, or use formulation='relaxed_log_barrier'")


def sample(problem: BatchedProblem, initial_guess=None,
           options: Optional[SvgdOptions] = None, *, program_guess=None,
           inequality_names=None, decision_variables=None) -> SvgdResult:
    """Run constrained SVGD on any :class:`BatchedProblem` (no Drake needed)."""
    options = options or SvgdOptions()
    start = time.perf_counter()
    rng = np.random.default_rng(options.seed)
    recipe = for_problem(options.recipe, problem)
    parts = recipe.parts(options.alpha, resample=options.before_step)
    X0 = initial_particles(np.asarray(problem.lower, float), np.asarray(problem.upper, float),
                           initial_guess, options.num_particles, rng, options.initial_std,
                           program_guess)
    # One BLAS thread for the run: its products and solves are small and batched (a
    # kernel tile, a metric or Newton matrix per particle), and a threaded BLAS on a shared
    # small machine spends more on its threads than on them (bench_drake_programs).
    with _run_mode(problem, X0, options.alpha), _single_threaded_blas():
        particles, out, moves = _run_phases(problem, X0, options, recipe, parts, rng,
                                            inequality_names)
    # The verdict: exact values, in this process, from the user's own program.
    evaluate_here = getattr(problem, "evaluate_here", problem.evaluate)
    evaluation = evaluate_here(particles, gradients=False)
    violation = max_violation(evaluation, particles, problem.lower, problem.upper)
    all_feasible = bool(np.all(violation <= options.tolerance))
    if all_feasible and out.inner_converged:
        status = SvgdStatus.SUCCESS
    elif all_feasible:
        status = SvgdStatus.FEASIBLE_NOT_CONVERGED
    else:
        status = SvgdStatus.INFEASIBLE_PARTICLES
    return SvgdResult(
        particles=particles, costs=evaluation.cost.copy(), violations=violation,
        tolerance=options.tolerance, num_gradient_steps=out.num_steps,
        num_outer_iterations=out.num_outer_iterations, status=status, history=out.history,
        wall_time=time.perf_counter() - start, options=options,
        decision_variables=decision_variables, num_evaluations=out.num_evaluations,
        restoration=moves, stop_reason=out.stop_reason,
        num_rejected_steps=out.num_rejected_steps, num_nonfinite=out.num_nonfinite,
        num_redrawn=out.num_redrawn, recipe=recipe,
        _trust=functools.partial(_trust, problem, particles, options.alpha), _problem=problem)


def _trust(problem, particles, alpha, curvature=False):
    from .stein.discrepancy import problem_stein_discrepancy
    return problem_stein_discrepancy(problem, particles, alpha, curvature=curvature)


@contextlib.contextmanager
def _run_mode(problem, X0, alpha: float):
    """How a program is evaluated while particles move (Drake adapters; others untouched).

    A binding not finite at any initial particle is an error naming it; elsewhere a
    non-finite value is that particle's fault, handled by the driver. Cost constants are
    left out (they do not change exp(-alpha f) and cost a line search its resolution), and
    norm-cost kinks are smoothed by 1e-3 / alpha (the density changes by at most e^1e-3).
    """
    mode = getattr(problem, "nonfinite", None)
    if mode is None:
        yield
        return
    problem.nonfinite = "mark"
    try:
        if nonfinite_rows(problem.evaluate(X0, gradients=True)).all():
            problem.nonfinite = "raise"
            problem.evaluate(X0[:1], gradients=True)     # raises, naming the binding
        problem.nonfinite = "mark"
        problem.include_cost_constant(False)
        problem.smooth_costs(1e-3 / alpha)
        yield
    finally:
        problem.nonfinite = mode
        problem.include_cost_constant(True)
        problem.smooth_costs(0.0)


def _run_phases(problem, X0, options, recipe, parts, rng, inequality_names):
    """Start parts, the SVGD run, finish parts; the particles, the run, their reports."""
    X0, start_reports = apply_all(with_alpha(recipe.start, options.alpha), problem, X0,
                                  options.tolerance, rng)
    _check_interior(problem, X0, parts.formulation, inequality_names)
    phase_tolerance = (options.tolerance if recipe.phase_tolerance is None
                       else max(recipe.phase_tolerance, options.tolerance))
    bar = None
    progress = None
    if options.verbose:
        from tqdm.auto import tqdm
        bar = tqdm(total=recipe.max_steps, desc=f"SVGD {recipe.name}", unit="step")

        def progress(info):
            bar.n = info["steps"]
            bar.set_postfix(feasible=f"{info['feasible']:.3f}", step=f"{info['step_size']:.2g}")
    smooth_cones = getattr(problem, "smooth_cones", None)
    try:
        if smooth_cones is not None:
            # Only while SVGD moves the particles: the finish parts restore and move them on
            # the exact cones.
            smooth_cones(1e-3)
        out = run(problem, X0, parts, alpha=options.alpha, tolerance=phase_tolerance,
                  budget=recipe.budget(), record_particles=options.record_particles,
                  progress=progress, rng=rng, on_step=getattr(problem, "visualize", None))
    finally:
        if smooth_cones is not None:
            smooth_cones(0.0)
        if bar is not None:
            bar.close()
    particles, finish_reports = apply_all(with_alpha(recipe.finish, options.alpha), problem,
                                          out.particles, options.tolerance, rng)
    moves = None
    if start_reports or finish_reports or out.at_cap_reports:
        moves = {"start": start_reports, "finish": finish_reports}
        if out.at_cap_reports:
            moves["at_cap"] = out.at_cap_reports
    return particles, out, moves


class SvgdSolver:
    """Constrained Stein variational gradient descent for a pydrake MathematicalProgram.

    ``SvgdSolver().Solve(prog, initial_guess=None, solver_options=SvgdOptions(...))``
    returns an :class:`SvgdResult` with particles spread like exp(-alpha f) on the feasible
    set of ``prog``.

    Parameters
    ----------
    executor : concurrent.futures.Executor, optional
        Evaluate the per-particle (AutoDiff / Python-function) bindings in parallel over
        it (``ProcessPoolExecutor``, ``distributed.Client.get_executor()``; not shut down
        here). Everything vectorised stays in this process.
    program_factory : callable, optional
        Picklable, no arguments, returns the program being solved (or an object with a
        ``prog``): a MathematicalProgram cannot be pickled, so each worker builds its own
        copy, checked against the solved one. Required with ``executor``.
    max_workers : int or pydrake ``Parallelism``, optional
        The most processes evaluating at once, this one included (default: the pool's
        size plus this process).

    Why here and not in :class:`SvgdOptions`: the options describe the algorithm and stay
    plain data (comparable, replaceable, readable from pydrake ``SolverOptions``); how the
    program is evaluated is a property of the machine the solver object runs on, set once
    and used for every ``Solve``, and changes no particle (a parallel run gives the serial
    particles bit for bit). An ``ExecutorEvaluation`` is built per ``Solve`` because it is
    checked against, and bound to, that one program.
    """

    def __init__(self, executor=None, program_factory=None, max_workers=None):
        if executor is not None and not callable(getattr(executor, "submit", None)):
            raise ValueError(f"`executor` must be a concurrent.futures.Executor (with "
                             f"submit()), got {type(executor).__name__}")
        if executor is not None and program_factory is None:
            raise ValueError("`executor` needs `program_factory`: a MathematicalProgram "
                             "cannot be pickled, so each worker builds its own copy from a "
                             "picklable callable that returns it")
        if program_factory is not None and not callable(program_factory):
            raise ValueError(f"`program_factory` must be callable, got "
                             f"{type(program_factory).__name__}")
        if program_factory is not None and executor is None:
            raise ValueError("`program_factory` is only used with `executor`; pass an "
                             "executor or drop the factory")
        if callable(getattr(max_workers, "num_threads", None)):
            # pydrake.common.Parallelism, Drake's own governor: take its thread count.
            max_workers = int(max_workers.num_threads())
        if max_workers is not None and not (
                isinstance(max_workers, int) and not isinstance(max_workers, bool)
                and max_workers >= 1):
            raise ValueError(f"`max_workers` must be a positive int or None, got "
                             f"{max_workers!r}")
        self.executor = executor
        self.program_factory = program_factory
        self.max_workers = max_workers

    @staticmethod
    def id():
        """The ``SolverId`` that keys this solver's entries in pydrake ``SolverOptions``
        (one object: Drake compares solver ids by construction, not by name)."""
        from .result import svgd_solver_id
        return svgd_solver_id()

    def solver_id(self):
        return self.id()

    def SolverName(self) -> str:
        return SOLVER_NAME

    def available(self) -> bool:
        return True

    def enabled(self) -> bool:
        return True

    def Solve(self, prog, initial_guess=None,
              solver_options: Union[SvgdOptions, "SolverOptions", None] = None  # noqa: F821
              ) -> SvgdResult:
        """Sample the program's constrained Gibbs distribution.

        Parameters
        ----------
        prog : pydrake.solvers.MathematicalProgram
            The source of truth: costs, constraints and bounds are all read from it.
        initial_guess : None, (d,) or (n, d) array
            None: draw particles (uniform in finite bounds, Gaussian around the program's
            initial guess elsewhere); a vector: the centre of a Gaussian draw; an array:
            the initial particles themselves.
        solver_options : SvgdOptions, pydrake SolverOptions (keyed by ``SvgdSolver.id()``),
            or None for the defaults.
        """
        from .program import ProgramAdapter
        options = self._options(solver_options, prog)
        parallel = None
        if self.executor is not None:
            from .parallel import ExecutorEvaluation
            parallel = ExecutorEvaluation(self.executor, self.program_factory,
                                          self.max_workers)
        adapter = ProgramAdapter(prog, parallel=parallel)
        return sample(adapter, initial_guess, options, program_guess=adapter.initial_guess,
                      inequality_names=getattr(adapter, "inequality_names", None),
                      decision_variables=prog.decision_variables())

    @staticmethod
    def _options(solver_options, prog=None) -> SvgdOptions:
        """The run's options, merged as Drake's ``Solve`` does: the program's stored options
        (``prog.SetSolverOption(SvgdSolver.id(), ...)``), overridden by the ones passed in
        (for an ``SvgdOptions``, the fields it changes from their defaults)."""
        from pydrake.solvers import SolverOptions
        stored = prog.solver_options() if prog is not None else SolverOptions()
        if solver_options is None:
            return SvgdOptions.from_solver_options(stored)
        if isinstance(solver_options, SvgdOptions):
            if not stored.options:
                return solver_options
            return SvgdOptions.from_solver_options(stored).replace(
                **solver_options.changed_fields())
        if hasattr(solver_options, "options") and hasattr(solver_options, "SetOption"):
            merged = SolverOptions()
            for source in (stored, solver_options):
                for solver_name, entries in source.options.items():
                    for key, value in entries.items():
                        if solver_name == "Drake":
                            from pydrake.solvers import CommonSolverOption
                            option = getattr(CommonSolverOption, key, None)
                            if option is not None:
                                merged.SetOption(option, value)
                            continue
                        from pydrake.solvers import SolverId
                        merged.SetOption(SolverId(solver_name), key, value)
            return SvgdOptions.from_solver_options(merged)
        raise TypeError("`solver_options` must be SvgdOptions, pydrake SolverOptions or None, "
                        f"got {type(solver_options).__name__}")
