"""Scale-out over a concurrent.futures.Executor: a real process pool and a real Dask cluster.

The claim pinned here is exactness: chunks are evaluated by the same code on the same
floats, so a parallel run with the same seed gives bit-for-bit the serial particles
(``np.array_equal``, no tolerance). Speed is measured in ``bench/bench_parallel.py``.
"""
import functools
import os
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest
from pydrake.solvers import MathematicalProgram

from drake_svgd import SvgdOptions, SvgdSolver
from drake_svgd.parallel import ExecutorEvaluation
from drake_svgd.program import ProgramAdapter

_MAIN_PID = os.getpid()


def python_function_program(extra_variable: bool = False, extra_constraint: bool = False,
                            disk_weight: float = 1.0):
    """Cost and constraint as Python functions: the per-particle AutoDiff (generic) path."""
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(3 if extra_variable else 2, "x")
    prog.AddCost(lambda z: z[0] + z[1] + 0.1 * (z[0] * z[1]) ** 2, vars=x[:2],
                 description="f")
    prog.AddConstraint(lambda z: np.array([z[0] ** 2 + disk_weight * z[1] ** 2]), [-np.inf],
                       [2.0], vars=x[:2], description="disk")
    if extra_constraint:
        prog.AddConstraint(lambda z: np.array([z[0] - z[1]]), [-1.0], [1.0], vars=x[:2],
                           description="band")
    prog.AddConstraint(x[0] + x[1] <= 3.0)  # a vectorised (linear) binding stays local
    prog.AddBoundingBoxConstraint(-2, 2, x)
    return prog


def _options(**changes):
    return SvgdOptions(num_particles=30, max_steps=12, seed=3, **changes)


@pytest.fixture(scope="module")
def pool():
    with ProcessPoolExecutor(max_workers=2) as executor:
        yield executor


@pytest.fixture(scope="module")
def serial_result():
    return SvgdSolver().Solve(python_function_program(), None, _options())


def test_process_pool_gives_the_serial_particles(pool, serial_result):
    solver = SvgdSolver(executor=pool, program_factory=python_function_program)
    result = solver.Solve(python_function_program(), None, _options())
    assert result.num_gradient_steps == serial_result.num_gradient_steps
    assert np.array_equal(result.particles, serial_result.particles)


def test_dask_local_cluster_gives_the_serial_particles(serial_result):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(processes=True, n_workers=2, threads_per_worker=1,
                                  dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        solver = SvgdSolver(executor=client.get_executor(),
                            program_factory=python_function_program)
        result = solver.Solve(python_function_program(), None, _options())
    assert np.array_equal(result.particles, serial_result.particles)


def test_chunks_reassemble_in_particle_order(pool):
    # 3 chunks of 17 particles (5, 6, 6), the last evaluated in this process: uneven
    # splits must still line up row by row.
    prog = python_function_program(extra_constraint=True)
    serial = ProgramAdapter(prog)
    parallel = ExecutorEvaluation(pool, functools.partial(python_function_program,
                                                          extra_constraint=True),
                                  max_workers=3)
    adapter = ProgramAdapter(prog, parallel=parallel)
    X = np.random.default_rng(0).uniform(-2, 2, size=(17, 2))
    for gradients in (True, False):
        a, b = serial.evaluate(X, gradients), adapter.evaluate(X, gradients)
        for field in ("cost", "equalities", "inequalities", "cost_gradient",
                      "equality_jacobian", "inequality_jacobian"):
            ref, got = getattr(a, field), getattr(b, field)
            assert (ref is None and got is None) or np.array_equal(ref, got), field
    assert parallel.num_submitted == 4      # 2 of 3 chunks sent per evaluation, two evaluations
    # Only the two Python-function constraints and the cost travel; the linear row stays.
    assert parallel.cost_indices == [0] and parallel.constraint_indices == [0, 1]


def test_governor_bounds_the_chunks(pool):
    prog = python_function_program()
    one = ExecutorEvaluation(pool, python_function_program, max_workers=1)
    ProgramAdapter(prog, parallel=one).evaluate(np.zeros((10, 2)))
    assert one.num_submitted == 0           # one worker allowed: evaluated in this process
    # Never more chunks than particles allow (min_chunk = 2 particles per chunk).
    many = ExecutorEvaluation(pool, python_function_program, max_workers=8)
    ProgramAdapter(prog, parallel=many).evaluate(np.zeros((6, 2)))
    assert many.num_submitted == 2          # 3 chunks, this process takes one


def test_arm_problem_factory_with_prog_attribute(pool):
    from drake_svgd.problems.arm_ik import make_arm_ik_problem
    factory = functools.partial(make_arm_ik_problem, vectorized=False)
    problem = factory()
    serial = ProgramAdapter(problem.prog)
    adapter = ProgramAdapter(problem.prog, parallel=ExecutorEvaluation(pool, factory))
    Q = problem.random_q(6, seed=1)
    a, b = serial.evaluate(Q), adapter.evaluate(Q)
    assert np.array_equal(a.inequalities, b.inequalities)
    assert np.array_equal(a.inequality_jacobian, b.inequality_jacobian)
    assert np.array_equal(a.cost_gradient, b.cost_gradient)


def test_drake_parallelism_is_accepted_as_the_governor(pool):
    from pydrake.common import Parallelism
    solver = SvgdSolver(executor=pool, program_factory=python_function_program,
                        max_workers=Parallelism(3))
    assert solver.max_workers == 3


def test_executor_without_factory_raises(pool):
    with pytest.raises(ValueError, match="`executor` needs `program_factory`"):
        SvgdSolver(executor=pool)


def test_factory_without_executor_raises():
    with pytest.raises(ValueError, match="`program_factory` is only used with `executor`"):
        SvgdSolver(program_factory=python_function_program)


def test_non_executor_raises():
    with pytest.raises(ValueError, match=r"`executor` must be a concurrent.futures.Executor"):
        SvgdSolver(executor=object(), program_factory=python_function_program)


def test_bad_max_workers_raises(pool):
    with pytest.raises(ValueError, match="`max_workers` must be a positive int"):
        SvgdSolver(executor=pool, program_factory=python_function_program, max_workers=0)


@pytest.mark.parametrize("field", ["executor", "program_factory", "max_workers"])
def test_execution_settings_are_no_options(field):
    # They moved to the solver object; the old option names the replacement.
    with pytest.raises(TypeError, match=rf"no field `{field}` any more; use "
                                        r"SvgdSolver\(executor=\.\.\., program_factory="):
        SvgdOptions(**{field: None})


def test_factory_with_other_variables_raises(pool):
    solver = SvgdSolver(executor=pool, program_factory=functools.partial(
        python_function_program, extra_variable=True))
    with pytest.raises(ValueError, match="does not match.*number of decision variables: "
                                         "the program has 2, the factory's has 3"):
        solver.Solve(python_function_program(), None, _options())


def test_factory_with_other_bindings_raises(pool):
    solver = SvgdSolver(executor=pool, program_factory=functools.partial(
        python_function_program, extra_constraint=True))
    with pytest.raises(ValueError, match="does not match.*constraint bindings: the program "
                                         "has 2, the factory's has 3"):
        solver.Solve(python_function_program(), None, _options())


def worker_dependent_program():
    """The same structure everywhere, but another disk in every process but the caller's."""
    return python_function_program(disk_weight=1.0 if os.getpid() == _MAIN_PID else 2.0)


def test_factory_with_another_function_raises(pool):
    # Same variables, bindings, order and paths; only the disk's Python function differs.
    # The structural check passes, the values at the probe points do not.
    solver = SvgdSolver(executor=pool, program_factory=functools.partial(
        python_function_program, disk_weight=2.0))
    with pytest.raises(ValueError, match=r"does not match.*constraint binding "
                                         r"\S+\[0\] 'disk'.*differ.*probe point"):
        solver.Solve(python_function_program(), None, _options())


def test_factory_that_differs_in_a_worker_raises(pool):
    # The caller's copy matches; the worker's does not: caught in the worker.
    solver = SvgdSolver(executor=pool, program_factory=worker_dependent_program)
    with pytest.raises(ValueError, match=r"\(in a worker process\).*'disk'.*probe point"):
        solver.Solve(python_function_program(), None, _options())


def test_probe_points_are_inside_the_box_and_deterministic():
    from drake_svgd.parallel import probe_points
    prog = python_function_program()
    prog.AddBoundingBoxConstraint(0.5, 0.6, prog.decision_variables()[1])
    adapter = ProgramAdapter(prog)
    P = probe_points(adapter)
    assert P.shape[1] == 2 and P.shape[0] >= 2
    assert np.all((P >= adapter.lower) & (P <= adapter.upper))
    np.testing.assert_array_equal(P, probe_points(ProgramAdapter(prog)))
    assert len(np.unique(P, axis=0)) == P.shape[0]


def test_factory_returning_something_else_raises(pool):
    solver = SvgdSolver(executor=pool, program_factory=dict)
    with pytest.raises(TypeError, match="must return a MathematicalProgram.*returned dict"):
        solver.Solve(python_function_program(), None, _options())


def test_unpicklable_factory_raises(pool):
    local_factory = lambda: python_function_program()  # noqa: E731  pickle cannot send it
    solver = SvgdSolver(executor=pool, program_factory=local_factory)
    with pytest.raises(TypeError, match="could not be sent to the executor's workers"):
        solver.Solve(python_function_program(), None, _options())
