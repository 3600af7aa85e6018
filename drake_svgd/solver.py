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
import threading
import time
from typing import Callable, Optional, Union

import numpy as np

from .options import SOLVER_NAME, SvgdOptions
from .result import SvgdResult, SvgdStatus
from .stein.drivers import OnStep, Progress, RecordParticles, nonfinite_rows, run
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
           inequality_names=None, decision_variables=None,
           before_step: Optional[Callable[[int], None]] = None) -> SvgdResult:
    """Run constrained SVGD on any :class:`BatchedProblem` (no Drake needed).

    ``before_step`` is called instead of ``options.before_step`` (the solver's, which also
    tells an executor's workers to redraw); the result keeps ``options`` as given.
    """
    options = options or SvgdOptions()
    with _process_state_kept():
        return _sample(problem, initial_guess, options, program_guess, inequality_names,
                       decision_variables, before_step)


def _sample(problem, initial_guess, options, program_guess, inequality_names,
            decision_variables, before_step) -> SvgdResult:
    start = time.perf_counter()
    rng = np.random.default_rng(options.seed)
    recipe = for_problem(options.recipe, problem)
    parts = recipe.parts(options.alpha)
    X0 = initial_particles(np.asarray(problem.lower, float), np.asarray(problem.upper, float),
                           initial_guess, options.num_particles, rng, 1.0, program_guess)
    # One BLAS thread for the run: its products and solves are small and batched (a
    # kernel tile, a metric or Newton matrix per particle), and a threaded BLAS on a shared
    # small machine spends more on its threads than on them.
    with _run_mode(problem, X0, options.alpha), _single_threaded_blas():
        particles, out, moves = _run_phases(problem, X0, options, recipe, parts, rng,
                                            inequality_names, start,
                                            before_step or options.before_step)
    costs, violation = _verdict(problem, particles)
    all_feasible = bool(np.all(violation <= options.tolerance))
    check = None
    # A run a budget ended is not converged, even where its last inner loop was.
    converged = out.inner_converged and out.stop_reason not in ("max_steps", "max_wall_time")
    if all_feasible and converged:
        check = _check(problem, particles, options, moves, rng)
        status = SvgdStatus.SUCCESS if check.trusted else SvgdStatus.FEASIBLE_UNTRUSTED
    elif all_feasible:
        status = SvgdStatus.FEASIBLE_NOT_CONVERGED
    else:
        status = SvgdStatus.INFEASIBLE_PARTICLES
    return SvgdResult(
        particles=particles, costs=costs, violations=violation,
        tolerance=options.tolerance, num_gradient_steps=out.num_steps,
        num_outer_iterations=out.num_outer_iterations, status=status, history=out.history,
        wall_time=time.perf_counter() - start, options=options,
        decision_variables=decision_variables, num_evaluations=out.num_evaluations,
        restoration=moves, stop_reason=out.stop_reason,
        num_rejected_steps=out.num_rejected_steps, num_nonfinite=out.num_nonfinite,
        num_redrawn=out.num_redrawn, recipe=recipe, check=check,
        _trust=functools.partial(_trust, problem, particles, options.alpha), _problem=problem)


#: Moves the check makes from particles that no Metropolis finish has moved.
CHECK_MOVES = 20


def _check(problem, particles, options, moves, rng):
    """The verdict on the distribution: the last Metropolis finish's own (the set under its
    fixed-step moves, with the modes' weights), else ``CHECK_MOVES`` such moves made now from
    the particles, on a copy (a set the moves carry elsewhere was not the target's). An
    objective redrawn every step has no fixed target to check against."""
    from .stein.discrepancy import MoveTrust
    from .stein.exact import MetropolisMoves
    if options.before_step is not None:
        d = particles.shape[1]
        return MoveTrust(float("nan"), np.zeros(d), 0.0, 0.0, float("nan"), float("nan"),
                         False, ("the objective is redrawn every step (before_step): there "
                                 "is no fixed target to check the particles against",), 0)
    reports = [r for r in (moves or {}).get("finish", []) if r.get("trust") is not None]
    if reports:
        return reports[-1]["trust"]
    seed = int(rng.integers(2 ** 31))
    _, report = MetropolisMoves(alpha=options.alpha, num_moves=CHECK_MOVES)(
        problem, particles, options.tolerance, np.random.default_rng(seed))
    if report.get("start_trust") is None:
        d = particles.shape[1]
        return MoveTrust(float("nan"), np.zeros(d), 0.0, 1.0, float("nan"), float("nan"),
                         False, ("no particle could be moved to check the set",), 0)
    return report["start_trust"]


_RUNNING = threading.Lock()
_RUNS = {"count": 0, "limits": None}


@contextlib.contextmanager
def _process_state_kept():
    """The process's BLAS/OpenMP thread limits as they were before the first of the runs
    going on in this process, restored when the last one ends, also on error.

    Why counted over runs and not per run: a run limits BLAS to one thread around its
    kernel tiles (``threadpoolctl``, process-wide for OpenBLAS), and two runs in two
    threads interleave those limits, so the one that exits last would otherwise restore
    the other's limit of one thread for the whole process.
    """
    with _RUNNING:
        if _RUNS["count"] == 0:
            _RUNS["limits"] = _thread_limits()
        _RUNS["count"] += 1
    try:
        yield
    finally:
        with _RUNNING:
            _RUNS["count"] -= 1
            if _RUNS["count"] == 0 and _RUNS["limits"] is not None:
                for library, num_threads in _RUNS["limits"]:
                    if library.get_num_threads() != num_threads:
                        library.set_num_threads(num_threads)
                _RUNS["limits"] = None


_CONTROLLER = []


def _thread_limits():
    """The thread-pool libraries and their thread counts now (None without threadpoolctl).

    The libraries are found once per process (a few milliseconds); reading their counts
    then takes microseconds.
    """
    if not _CONTROLLER:
        try:
            from threadpoolctl import ThreadpoolController
            _CONTROLLER.append(ThreadpoolController())
        except ImportError:  # optional dependency: nothing is limited then
            _CONTROLLER.append(None)
    if _CONTROLLER[0] is None:
        return None
    return [(library, library.get_num_threads())
            for library in _CONTROLLER[0].lib_controllers]


def _verdict(problem, particles: np.ndarray):
    """Exact costs and violations (n,), in this process, from the user's own program.

    A particle whose point or values are not finite is reported (cost NaN, violation inf:
    infeasible), never an exception: the run has finished, and one particle's fault must not
    discard the others.
    """
    n = particles.shape[0]
    costs, violation = np.full(n, np.nan), np.full(n, np.inf)
    rows = np.flatnonzero(np.isfinite(particles).all(axis=1))
    if rows.size:
        evaluate_here = getattr(problem, "evaluate_here", problem.evaluate)
        with _nonfinite_marked(problem), np.errstate(invalid="ignore", over="ignore"):
            E = evaluate_here(particles[rows], gradients=False)
            v = max_violation(E, particles[rows], problem.lower, problem.upper)
        finite = np.isfinite(E.cost) & np.isfinite(v)
        costs[rows] = E.cost
        violation[rows[finite]] = v[finite]
    return costs, violation


@contextlib.contextmanager
def _nonfinite_marked(problem):
    """A Drake adapter leaves non-finite values in its evaluation instead of raising."""
    mode = getattr(problem, "nonfinite", None)
    if mode is None:
        yield
        return
    problem.nonfinite = "mark"
    try:
        yield
    finally:
        problem.nonfinite = mode


def _trust(problem, particles, alpha, curvature=None):
    from .stein.discrepancy import problem_stein_discrepancy
    if curvature is None:
        curvature = _curved(problem, particles)
    return problem_stein_discrepancy(problem, particles, alpha, curvature=curvature)


def _curved(problem, particles) -> bool:
    """Whether the equality set is curved (its Jacobian not constant): the KSD then needs
    the set's mean curvature to pass exact draws."""
    if not problem.num_equalities:
        return False
    linear = getattr(problem, "linear_equalities", None)
    if linear is not None:
        return not linear
    J = problem.evaluate(particles, gradients=True).equality_jacobian
    return not np.allclose(J, J[:1], rtol=1e-9, atol=1e-12)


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


def _budget(recipe, options, started: float):
    """The recipe's budget, with what is left of ``max_wall_time`` since ``started``."""
    budget = recipe.budget
    if options.max_wall_time is None:
        return budget
    left = options.max_wall_time - (time.perf_counter() - started)
    return budget._replace(max_wall_time=max(left, 0.0))


def _run_phases(problem, X0, options, recipe, parts, rng, inequality_names, started,
                before_step=None):
    """Start parts, the SVGD run, finish parts; the particles, the run, their reports."""
    X0, start_reports = apply_all(with_alpha(recipe.start, options.alpha), problem, X0,
                                  options.tolerance, rng)
    _check_interior(problem, X0, parts.formulation, inequality_names)
    bar = None
    observers = [RecordParticles()] if options.record_particles else []
    if options.verbose:
        from tqdm.auto import tqdm
        bar = tqdm(total=recipe.budget.max_steps, desc=f"SVGD {recipe.name}", unit="step")

        def progress(info):
            bar.n = info["steps"]
            bar.set_postfix(feasible=f"{info['feasible']:.3f}", step=f"{info['step_size']:.2g}")
        observers.append(Progress(progress, options.tolerance))
    visualize = getattr(problem, "visualize", None)
    if visualize is not None:
        observers.append(OnStep(visualize))
    smooth_cones = getattr(problem, "smooth_cones", None)
    try:
        if smooth_cones is not None:
            # Only while SVGD moves the particles: the finish parts restore and move them on
            # the exact cones.
            smooth_cones(1e-3)
        out = run(problem, X0, parts, alpha=options.alpha, tolerance=options.tolerance,
                  budget=_budget(recipe, options, started), rng=rng, observers=observers,
                  before_step=before_step)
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


def _redraw_everywhere(before_step, parallel, step: int) -> None:
    """The user's redraw here, then the workers' (they replay it before their next chunk)."""
    before_step(step)
    parallel.redrawn(step)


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
    worker_timeout : float, optional
        Seconds a worker may take for its chunk beyond the time this process takes for its
        own: then the run ends with a ``parallel.WorkerTimeout`` (a ``TimeoutError``)
        naming the worker, the binding and the particles (a process pool's worker is
        interrupted in the binding; one that cannot be, and a Dask worker's task, is
        abandoned, a process pool's processes ended so the pool can still be shut down).
        Default: 100 times this process's own chunk time, at least 60 s and at most the
        options' ``max_wall_time``.

    With an executor, ``SvgdOptions.before_step`` reaches the workers: it is pickled at
    the start of ``Solve`` and each worker calls its copy for every step, in order, before
    it evaluates (so it must change state that the factory's program reads, e.g. a
    module-level variable, the same at the same step index); the workers' values at the
    probe points are checked against this process's after each redraw.

    Why here and not in :class:`SvgdOptions`: the options describe the algorithm and stay
    plain data (comparable, replaceable, readable from pydrake ``SolverOptions``); how the
    program is evaluated is a property of the machine the solver object runs on, set once
    and used for every ``Solve``, and changes no particle (a parallel run gives the serial
    particles bit for bit). An ``ExecutorEvaluation`` is built per ``Solve`` because it is
    checked against, and bound to, that one program.
    """

    def __init__(self, executor=None, program_factory=None, max_workers=None,
                 worker_timeout: Optional[float] = None):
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
        from .parallel import check_timeout
        check_timeout(worker_timeout)
        if worker_timeout is not None and executor is None:
            raise ValueError("`worker_timeout` is only used with `executor`; pass an "
                             "executor or drop the timeout")
        self.executor = executor
        self.program_factory = program_factory
        self.max_workers = max_workers
        self.worker_timeout = worker_timeout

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
                                          self.max_workers, timeout=self.worker_timeout,
                                          time_budget=options.max_wall_time)
        adapter = ProgramAdapter(prog, parallel=parallel)
        before_step = None
        if parallel is not None and parallel.active and options.before_step is not None:
            parallel.replay_redraws(options.before_step)
            before_step = functools.partial(_redraw_everywhere, options.before_step, parallel)
        return sample(adapter, initial_guess, options, program_guess=adapter.initial_guess,
                      inequality_names=getattr(adapter, "inequality_names", None),
                      decision_variables=prog.decision_variables(), before_step=before_step)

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
