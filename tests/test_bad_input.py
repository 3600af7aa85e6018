"""Bad input: each case pins the error type and its wording, a warning, or an honest status.

No silent wrong answer: a program, an option or a call that cannot be honoured raises,
naming the binding, option or variable; a run that did not succeed says so.
"""
import functools
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pydrake.symbolic as sym
import pytest
from pydrake.solvers import CommonSolverOption, MathematicalProgram, SolutionResult, SolverOptions

from drake_svgd import SvgdOptions, SvgdSolver
from drake_svgd.evaluators import (
    AddVectorizedConstraint,
    AddVectorizedCost,
    attach_vectorized_evaluator,
    make_kernel,
)
from drake_svgd.parallel import ExecutorEvaluation
from drake_svgd.program import ProgramAdapter

QUICK = dict(num_particles=6, max_steps=10, seed=0)


def disk_program():
    """f = x0 + x1 on the disk x0² + x1² <= 2 in the box [-2, 2]²."""
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(2, "x")
    prog.AddLinearCost(x[0] + x[1])
    prog.AddConstraint(x[0] ** 2 + x[1] ** 2 <= 2.0).evaluator().set_description("disk")
    prog.AddBoundingBoxConstraint(-2.0, 2.0, x)
    return prog, x


def _disk_factory(weight: float = 1.0):
    """A picklable factory: the disk as a Python function (``weight`` changes the function)."""
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(2, "x")
    prog.AddLinearCost(x[0] + x[1])
    prog.AddConstraint(lambda z: np.array([z[0] ** 2 + weight * z[1] ** 2]), [-np.inf],
                       [2.0], vars=x, description="disk")
    prog.AddBoundingBoxConstraint(-2.0, 2.0, x)
    return prog


@pytest.fixture(scope="module")
def short_run():
    prog, x = disk_program()
    return prog, x, SvgdSolver().Solve(prog, None, SvgdOptions(method="Q", **QUICK))


# --- the program: what the adapter refuses -------------------------------------------------

def test_adapter_of_something_else():
    with pytest.raises(TypeError, match="ProgramAdapter expects a MathematicalProgram; got dict"):
        ProgramAdapter({})


def test_binary_variable():
    prog = MathematicalProgram()
    prog.NewBinaryVariables(1, "b")
    with pytest.raises(ValueError, match=r"decision variable b\(0\) \(index 0\) has type BINARY"):
        ProgramAdapter(prog)


def test_empty_box():
    prog, x = disk_program()
    prog.AddBoundingBoxConstraint(3.0, 4.0, x[1])
    with pytest.raises(ValueError, match=r"bounding boxes on variable x\(1\) \(index 1\) "
                                         r"intersect to lower=3.0 > upper=2.0"):
        ProgramAdapter(prog)


@pytest.mark.parametrize("lb, ub", [(1.0, 0.0), (-np.inf, -np.inf), (np.inf, np.inf)],
                         ids=["lb>ub", "-inf=-inf", "inf=inf"])
def test_infeasible_row_bounds(lb, ub):
    prog, x = disk_program()
    prog.AddLinearConstraint(np.array([[1.0, 1.0]]), [lb], [ub], x)
    with pytest.raises(ValueError, match=r"constraint LinearConstraint\[0\] '' row 0: bounds "
                                         r"lb=.* ub=.* are infeasible"):
        ProgramAdapter(prog)


def test_box_near_the_largest_float():
    prog, x = disk_program()
    prog.AddBoundingBoxConstraint(-1e308, 1e308, prog.NewContinuousVariables(1, "y"))
    with pytest.raises(ValueError, match=r"the box of y\(0\) \(index 2\) is \[-1e\+308, "
                                         r"1e\+308\]: its width overflows float64"):
        SvgdSolver().Solve(prog, None, SvgdOptions(**QUICK))


def test_improper_target_through_the_solver():
    prog, x = disk_program()
    prog.NewContinuousVariables(1, "free")
    with pytest.raises(ValueError, match=r"improper target: decision variable\(s\) free\(0\) "
                                         r"are unbounded and appear in no cost and no "
                                         r"constraint"):
        SvgdSolver().Solve(prog, None, SvgdOptions(**QUICK))


def test_psd_2x2_names_the_rotated_lorentz_cone():
    prog, x = disk_program()
    y = prog.NewContinuousVariables(3, "y")
    prog.AddPositiveSemidefiniteConstraint(np.array([[y[0], y[1]], [y[1], y[2]]]))
    with pytest.raises(NotImplementedError,
                       match=r"prog.AddRotatedLorentzConeConstraint\(\[a, c, b\]\)"):
        ProgramAdapter(prog)


def test_linear_matrix_inequality():
    prog, x = disk_program()
    prog.AddLinearMatrixInequalityConstraint([np.eye(2)] * 3, x)
    with pytest.raises(NotImplementedError, match=r"LinearMatrixInequalityConstraint\[0\] '' "
                                                  r"\(evaluator .*\) is not supported"):
        ProgramAdapter(prog)


def test_linear_complementarity():
    prog, x = disk_program()
    prog.AddLinearComplementarityConstraint(np.eye(2), np.zeros(2), x)
    with pytest.raises(NotImplementedError, match=r"LinearComplementarityConstraint\[0\]"):
        ProgramAdapter(prog)


def test_exponential_cone_where_it_is_undefined():
    # z1 = 0: z1 exp(z2 / z1) has no value; the adapter names the binding and the particle.
    prog, x = disk_program()
    b = prog.AddExponentialConeConstraint(np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]),
                                          np.array([2.0, 0.0, 0.5]), x)
    b.evaluator().set_description("cone")
    adapter = ProgramAdapter(prog)
    with pytest.raises(FloatingPointError, match=r"binding ExponentialConeConstraint\[0\] "
                                                 r"'cone' .* non-finite value .* at particle 1"):
        adapter.evaluate(np.array([[0.1, 0.2], [0.1, 0.0]]))


# --- the adapter's calls ----------------------------------------------------------------

def test_particles_of_the_wrong_shape():
    prog, _ = disk_program()
    with pytest.raises(ValueError, match=r"X must have shape \(n, 2\) .*received \(3,\)"):
        ProgramAdapter(prog).evaluate(np.zeros(3))


def test_non_finite_particle_is_named():
    prog, _ = disk_program()
    X = np.zeros((3, 2))
    X[2, 1] = np.inf
    with pytest.raises(ValueError, match=r"X\[2, 1\] \(particle 2, variable x\(1\)\) is inf"):
        ProgramAdapter(prog).evaluate(X)


def test_negative_feasibility_tolerance():
    prog, _ = disk_program()
    with pytest.raises(ValueError, match="tol must be >= 0; received -1"):
        ProgramAdapter(prog).check_satisfied(np.zeros((1, 2)), tol=-1.0)


@pytest.mark.filterwarnings("ignore:invalid value encountered in log")
def test_nan_from_a_python_cost_ends_the_run_naming_it():
    prog, x = disk_program()
    prog.AddCost(lambda z: np.log(z[0] - 5.0), vars=x[:1], description="log")
    with pytest.raises(FloatingPointError, match=r"binding PyFunctionCost\[0\] 'log' .*"
                                                 r"non-finite value nan at particle 0"):
        SvgdSolver().Solve(prog, None, SvgdOptions(**QUICK))


def test_python_constraint_that_raises_is_named_with_its_particle():
    prog, x = disk_program()

    def picky(z):
        if not all(abs(float(getattr(v, "value", lambda v=v: v)())) < 1.5 for v in z):
            raise ValueError("outside the table")
        return np.array([z[0] * z[1]])
    prog.AddConstraint(picky, [-1.0], [1.0], vars=x, description="picky")
    X = np.array([[0.0, 0.0], [0.5, 0.5], [1.9, 0.0]])
    with pytest.raises(ValueError, match=r"binding PyFunctionConstraint\[0\] 'picky' "
                                         r"\(generic path\) raised at particle 2: ValueError: "
                                         r"outside the table"):
        ProgramAdapter(prog).evaluate(X)


def test_abs_at_its_kink_is_a_subgradient_not_an_error():
    prog, x = disk_program()
    # floor keeps the compiled path away: Drake's AutoDiff of abs fails at x0 == x1.
    prog.AddCost(sym.abs(x[0] - x[1]) + sym.floor(x[0] + 3.0))
    X = np.array([[0.5, 0.5]])
    adapter = ProgramAdapter(prog)
    k = [i for i, name in enumerate(adapter.cost_names) if name.startswith("ExpressionCost")]
    values, J = adapter.evaluate_binding(k[0], X, cost=True)
    assert values[0, 0] == 3.0 and abs(J[0, 0, 0]) <= 1.0 and np.isfinite(J).all()


# --- vectorised evaluators ---------------------------------------------------------------

def test_attach_a_non_callable():
    prog, x = disk_program()
    b = prog.GetAllCosts()[0]
    with pytest.raises(TypeError, match="batch_func must be callable; got int"):
        attach_vectorized_evaluator(b, 3)


def test_batch_func_with_the_wrong_value_shape():
    prog, x = disk_program()
    AddVectorizedConstraint(prog, lambda Z: (Z, np.zeros((Z.shape[0], 1, 2))), [0.0], [1.0],
                            x, description="bad")
    with pytest.raises(ValueError, match=r"batch_func of .*'bad'.* returned values of shape "
                                         r"\(3, 2\); expected \(3, 1\)"):
        ProgramAdapter(prog).evaluate(np.zeros((3, 2)))


def test_batch_func_that_returns_one_array():
    prog, x = disk_program()
    AddVectorizedCost(prog, lambda Z: Z.sum(axis=1), x, description="lonely")
    with pytest.raises(ValueError, match=r"batch_func of .*'lonely'.* must return a tuple "
                                         r"\(values, jacobian\); received ndarray"):
        ProgramAdapter(prog).evaluate(np.zeros((3, 2)))


def test_vectorized_constraint_with_mismatched_bounds():
    prog, x = disk_program()
    with pytest.raises(ValueError, match=r"AddVectorizedConstraint 'two': lb has shape \(2,\) "
                                         r"but ub has shape \(1,\)"):
        AddVectorizedConstraint(prog, lambda Z: None, [0.0, 0.0], [1.0], x, description="two")


def test_kernel_of_a_bounding_box():
    prog, x = disk_program()
    box = [b for b in prog.GetAllConstraints() if "BoundingBox" in type(b.evaluator()).__name__]
    with pytest.raises(ValueError, match="BoundingBoxConstraint belongs in the box"):
        make_kernel(box[0])


# --- the result: honest status and accessors ------------------------------------------------

def test_an_infeasible_run_is_not_a_drake_success():
    prog, x = disk_program()
    prog.AddConstraint(x[0] ** 2 + x[1] == 1.0)
    result = SvgdSolver().Solve(prog, None, SvgdOptions(method="p", num_particles=6,
                                                        max_steps=5, seed=0))
    mpr = result.ToMathematicalProgramResult(prog)
    assert not result.is_success() and not mpr.is_success()
    assert mpr.get_solution_result() == SolutionResult.kInfeasibleConstraints
    assert mpr.get_optimal_cost() == result.get_optimal_cost()
    assert mpr.get_solver_id().name() == "SVGD"


def test_program_result_of_another_size(short_run):
    _, _, result = short_run
    other = MathematicalProgram()
    other.NewContinuousVariables(3, "y")
    with pytest.raises(ValueError, match="program has 3 decision variables, the result 2"):
        result.ToMathematicalProgramResult(other)


def test_suboptimal_solution_out_of_range(short_run):
    prog, x, result = short_run
    mpr = result.ToMathematicalProgramResult(prog)
    with pytest.raises(IndexError, match=r"solution_number -1 is out of range; expected an "
                                         r"int in \[0, 6\)"):
        mpr.GetSuboptimalSolution(x, -1)


def test_solution_of_a_foreign_variable(short_run):
    _, _, result = short_run
    with pytest.raises(ValueError, match="a variable is not a decision variable of the solved "
                                         "program"):
        result.GetSolution(sym.Variable("z"))


def test_solution_of_a_non_variable(short_run):
    _, _, result = short_run
    with pytest.raises(TypeError, match="expected pydrake symbolic Variable"):
        result.GetParticles([1.0, 2.0])


def test_eval_binding_of_a_foreign_binding(short_run):
    _, _, result = short_run
    other = MathematicalProgram()
    y = other.NewContinuousVariables(2, "y")
    b = other.AddLinearConstraint(y[0] + y[1] <= 1.0)
    with pytest.raises(ValueError, match="EvalBinding: binding LinearConstraint '' is not "
                                         "over the solved program's decision variables"):
        result.EvalBinding(b)


# --- program factories and executors --------------------------------------------------------

def test_factory_with_another_function():
    with ThreadPoolExecutor(1) as pool:
        solver = SvgdSolver(executor=pool, max_workers=2,
                            program_factory=functools.partial(_disk_factory, 3.0))
        with pytest.raises(ValueError, match=r"constraint binding PyFunctionConstraint\[0\] "
                                             r"'disk' values differ at probe point 0"):
            solver.Solve(_disk_factory(), None, SvgdOptions(**QUICK))


def test_factory_returning_something_else():
    with ThreadPoolExecutor(1) as pool:
        with pytest.raises(TypeError, match="must return a MathematicalProgram .* it returned "
                                            "list"):
            SvgdSolver(executor=pool, program_factory=list).Solve(
                _disk_factory(), None, SvgdOptions(**QUICK))


def test_executor_evaluation_arguments():
    with pytest.raises(TypeError, match="`executor` must be a concurrent.futures.Executor"):
        ExecutorEvaluation(None, _disk_factory)
    with ThreadPoolExecutor(1) as pool:
        with pytest.raises(ValueError, match="an `executor` needs a `program_factory`"):
            ExecutorEvaluation(pool, None)
        with pytest.raises(ValueError, match="`max_workers` must be a positive int, got 0"):
            ExecutorEvaluation(pool, _disk_factory, max_workers=0)
        with pytest.raises(RuntimeError, match=r"attach\(adapter\) must be called first"):
            ExecutorEvaluation(pool, _disk_factory).evaluate(np.zeros((4, 2)), False)


# --- options and the front door (already right) ------------------------------------------

@pytest.mark.parametrize("changes, match", [
    ({"method": "R"}, r"`method` must be one of \('hybrid', 'Q', 'p'.*\) or a Recipe, got 'R'"),
    ({"alpha": 0.0}, "`alpha` must be a positive finite number, got 0.0"),
    ({"tolerance": float("nan")}, "`tolerance` must be a positive finite number, got nan"),
    ({"max_steps": 0}, "`max_steps` must be a positive int, got 0"),
    ({"kernel": "gauss"}, "`kernel` must be one of"),
    ({"finish": "restore"}, "`finish` must be a tuple of parts"),
    ({"verbose": 1}, "`verbose` must be True or False, got 1"),
], ids=["method", "alpha", "tolerance", "max_steps", "kernel", "finish", "verbose"])
def test_option_values(changes, match):
    with pytest.raises(ValueError, match=match):
        SvgdOptions(**changes)


def test_a_recipe_box_that_is_no_box_part():
    from drake_svgd.stein.methods import RECIPES
    with pytest.raises(ValueError, match=r"unknown `box` 'clip'; expected one of \('project'"):
        RECIPES["p"].replace(box="clip").parts(1.0)
    with pytest.raises(ValueError, match=r"`box` must be one of .* or a box part with "
                                         r"bind\(problem\), got int"):
        RECIPES["p"].replace(box=3).parts(1.0)


def test_unknown_solver_option():
    options = SolverOptions()
    options.SetOption(SvgdSolver.id(), "num_particle", 10)
    with pytest.raises(ValueError, match=r"unknown SVGD option\(s\) \['num_particle'\]"):
        SvgdSolver().Solve(disk_program()[0], None, options)


def test_solver_options_of_another_type():
    with pytest.raises(TypeError, match="`solver_options` must be SvgdOptions, pydrake "
                                        "SolverOptions or None, got dict"):
        SvgdSolver().Solve(disk_program()[0], None, {"num_particles": 3})


@pytest.mark.parametrize("guess, match", [
    (np.zeros(3), r"`initial_guess` vector must have length 2 .* got shape \(3,\)"),
    (np.zeros((4, 3)), r"`initial_guess` particles must have shape \(n, 2\), got \(4, 3\)"),
    (np.zeros((2, 2, 2)), "`initial_guess` must be None, a vector of length 2 or an"),
    (np.array([[0.0, np.nan]]), "`initial_guess` particles contain NaN or inf"),
], ids=["vector", "columns", "3d", "nan"])
def test_initial_guess_shapes(guess, match):
    with pytest.raises(ValueError, match=match):
        SvgdSolver().Solve(disk_program()[0], guess, SvgdOptions(**QUICK))


def test_log_barrier_from_outside_names_the_constraint():
    prog, _ = disk_program()
    with pytest.raises(ValueError, match=r"log_barrier needs every particle strictly inside .*"
                                         r"violated: QuadraticConstraint\[0\] 'disk' upper"):
        SvgdSolver().Solve(prog, np.array([[1.9, 1.9], [1.8, 1.9], [1.9, 1.7]]), SvgdOptions(
            formulation="log_barrier", **QUICK))


# --- options and the solver's front door -----------------------------------------------


def test_negative_seed_names_the_option():
    with pytest.raises(ValueError, match="`seed` must be a non-negative int or None, got -1"):
        SvgdOptions(seed=-1)


def test_bool_is_not_a_particle_count():
    with pytest.raises(ValueError, match="`num_particles` must be a positive int, got True"):
        SvgdOptions(num_particles=True)


def test_nan_in_a_guess_vector_is_named_as_the_guess():
    # Today: "X[0, 0] (particle 0, ...)", a particle the user never gave.
    with pytest.raises(ValueError, match=r"`initial_guess` entry 0 is NaN"):
        SvgdSolver().Solve(disk_program()[0], np.array([np.nan, 0.0]), SvgdOptions(**QUICK))


def test_solver_options_string_false_is_not_true():
    options = SolverOptions()
    options.SetOption(SvgdSolver.id(), "record_particles", "False")
    assert SvgdOptions.from_solver_options(options).record_particles is False


def test_non_scalar_field_through_solver_options():
    options = SolverOptions()
    options.SetOption(SvgdSolver.id(), "formulation_parameters", "initial_penalty=10")
    with pytest.raises(ValueError, match="`formulation_parameters` .* SolverOptions"):
        SvgdOptions.from_solver_options(options)


def test_program_solver_options_are_read():
    prog, _ = disk_program()
    prog.SetSolverOption(SvgdSolver.id(), "num_particles", 7)
    prog.SetSolverOption(SvgdSolver.id(), "max_steps", 5)
    result = SvgdSolver().Solve(prog, None, None)
    assert result.particles.shape == (7, 2)


def test_print_to_console_turns_verbose_on():
    options = SolverOptions()
    options.SetOption(CommonSolverOption.kPrintToConsole, 1)
    assert SvgdOptions.from_solver_options(options).verbose is True


def test_constant_cost_offset_does_not_change_the_run():
    # exp(-alpha (f + c)) is the same distribution for any constant c; 1e15 leaves ~0.1 of
    # float64 resolution on f and stalls a line search that compares totals. Same seed,
    # same 30 particles: means agree to 0.05 (the spread is about 0.5).
    def program(offset):
        prog = MathematicalProgram()
        x = prog.NewContinuousVariables(2, "x")
        prog.AddQuadraticCost(x[0] ** 2 + x[1] ** 2 + offset)
        prog.AddConstraint(x[0] + x[1] >= 0.5)
        prog.AddBoundingBoxConstraint(-2.0, 2.0, x)
        return prog
    options = SvgdOptions(num_particles=30, seed=0, max_steps=400, method="Q")
    plain = SvgdSolver().Solve(program(0.0), None, options)
    shifted = SvgdSolver().Solve(program(1e15), None, options)
    assert shifted.num_gradient_steps == plain.num_gradient_steps
    np.testing.assert_allclose(shifted.GetParticles().mean(axis=0),
                               plain.GetParticles().mean(axis=0), atol=0.05)


def test_formulation_object_without_its_methods():
    with pytest.raises(ValueError, match="`formulation`"):
        SvgdSolver().Solve(disk_program()[0], None, SvgdOptions(formulation=object(), **QUICK))


def test_kernel_returning_the_wrong_type():
    with pytest.raises((ValueError, TypeError), match="`kernel`"):
        SvgdSolver().Solve(disk_program()[0], None, SvgdOptions(
            kernel=lambda X: np.ones(len(X)), **QUICK))


def test_visualization_callback_is_called():
    prog, x = disk_program()
    seen = []
    prog.AddVisualizationCallback(lambda v: seen.append(np.array(v)), x)
    SvgdSolver().Solve(prog, None, SvgdOptions(**QUICK))
    assert seen
