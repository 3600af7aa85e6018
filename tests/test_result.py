"""SvgdResult: pydrake-like accessors, the best particle, status/message, history, and the
conversion to a pydrake MathematicalProgramResult."""
import pathlib

import numpy as np
import pytest
from pydrake.solvers import MathematicalProgram, MathematicalProgramResult, SolutionResult
from pydrake.symbolic import Variable
from reference_programs import bounds_only_program, equality_program, inequality_program

from drake_svgd.options import SOLVER_NAME, SvgdOptions
from drake_svgd.result import NotKept, SvgdResult, SvgdStatus
from drake_svgd.solver import SvgdSolver
from drake_svgd.stein.formulations import AugmentedLagrangian

N = 20


@pytest.fixture(scope="module")
def run():
    """A short Q run on the 3-variable equality program that ends with some, not all,
    particles feasible (so the best particle has infeasible competitors)."""
    ref = equality_program()
    result = SvgdSolver().Solve(ref.prog, None, SvgdOptions(
        num_particles=N, method="Q", alpha=10.0, seed=0, max_steps=800,
        formulation=AugmentedLagrangian(initial_penalty=10.0)))
    return ref, result


def _crafted(costs, violations, tolerance=1e-6, x=None):
    n = len(costs)
    X = np.arange(2 * n, dtype=float).reshape(n, 2)
    return SvgdResult(particles=X, costs=np.asarray(costs, float),
                      violations=np.asarray(violations, float), tolerance=tolerance,
                      num_gradient_steps=0, num_outer_iterations=0,
                      status=SvgdStatus.FEASIBLE_NOT_CONVERGED, history=[], wall_time=0.0,
                      options=None, decision_variables=x)


# --- accessors ----------------------------------------------------------------------

def test_get_particles_shapes(run):
    ref, result = run
    assert result.GetParticles().shape == (N, 3)
    assert result.GetParticles(ref.x).shape == (N, 3)
    assert result.GetParticles(ref.x[0]).shape == (N,)
    assert result.GetParticles(ref.x[[2, 0]]).shape == (N, 2)
    np.testing.assert_array_equal(result.GetParticles(ref.x[[2, 0]]),
                                  result.GetParticles()[:, [2, 0]])
    M = np.array([[ref.x[0], ref.x[1]], [ref.x[2], ref.x[0]]])
    assert result.GetParticles(M).shape == (N, 2, 2)


def test_get_particles_returns_a_copy(run):
    ref, result = run
    X = result.GetParticles(ref.x)
    X[:] = 1e9
    assert np.all(result.GetParticles(ref.x) < 1e9)


def test_get_solution_types(run):
    ref, result = run
    value = result.GetSolution(ref.x[0])
    assert isinstance(value, float)
    assert result.GetSolution(ref.x).shape == (3,)
    assert result.GetSolution(ref.x[1]) == result.GetSolution(ref.x)[1]
    np.testing.assert_array_equal(result.GetSolution(), result.GetSolution(ref.x))


def test_foreign_variable_raises(run):
    _, result = run
    with pytest.raises(ValueError, match=r"a variable is not a decision variable of the "
                                         r"solved program"):
        result.GetSolution(Variable("stranger"))
    other = MathematicalProgram().NewContinuousVariables(3, "x")   # same names, other ids
    with pytest.raises(ValueError, match=r"not a decision variable"):
        result.GetParticles(other)


def test_non_variable_raises(run):
    _, result = run
    with pytest.raises(TypeError, match=r"expected pydrake symbolic Variable\(s\), got float"):
        result.GetSolution(np.array([1.0]))


# --- best particle ------------------------------------------------------------------

def test_best_is_the_lowest_cost_feasible_particle():
    # Particle 0 is cheapest but infeasible (1e-3 > 1e-6); of the feasible 1, 2, 3 the
    # cheapest is 2.
    r = _crafted(costs=[-5.0, 1.0, 0.5, 2.0], violations=[1e-3, 0.0, 1e-6, 0.0])
    assert r.best_index == 2
    assert r.get_optimal_cost() == 0.5
    np.testing.assert_array_equal(r.GetSolution(), r.particles[2])


def test_best_without_feasible_particles_is_the_least_violating():
    r = _crafted(costs=[-5.0, 1.0, 0.5], violations=[1e-2, 1e-3, 5e-3])
    assert not r.feasible.any()
    assert r.best_index == 1


def test_best_particle_of_a_real_run(run):
    ref, result = run
    feasible = result.feasible
    assert feasible.any()
    i = np.flatnonzero(feasible)[np.argmin(result.costs[feasible])]
    np.testing.assert_array_equal(result.GetSolution(ref.x), result.GetParticles(ref.x)[i])
    # The costs the result reports are the program's costs at the particles.
    X = result.GetParticles(ref.x)
    expected = [sum(ref.prog.EvalBinding(b, x)[0] for b in ref.prog.GetAllCosts()) for x in X]
    np.testing.assert_allclose(result.costs, expected, rtol=1e-12, atol=1e-12)


# --- status, message, violations ------------------------------------------------------

def _check_consistent(ref, result):
    n = len(result.costs)
    X = result.GetParticles(ref.x)
    tol = result.tolerance
    np.testing.assert_array_equal(result.feasible, result.violations <= tol)
    # The violations are the program's: CheckSatisfied agrees wherever the violation is not
    # within rounding of the tolerance.
    clear = np.abs(result.violations - tol) > 1e-3 * tol
    drake_ok = np.array([ref.prog.CheckSatisfied(ref.prog.GetAllConstraints(), x, tol)
                         for x in X])
    np.testing.assert_array_equal(drake_ok[clear], result.feasible[clear])
    assert result.is_success() == (result.status is SvgdStatus.SUCCESS)
    if result.feasible.all():
        assert result.status in (SvgdStatus.SUCCESS, SvgdStatus.FEASIBLE_UNTRUSTED,
                                 SvgdStatus.FEASIBLE_NOT_CONVERGED)
        assert result.message.startswith("every particle is feasible to the tolerance")
        converged = result.history[-1]["inner_converged"]
        assert result.converged == converged
        # A converged feasible run is a success exactly when its check passed.
        assert (not converged) or (result.is_success() == result.check.trusted)
    else:
        assert result.status is SvgdStatus.INFEASIBLE_PARTICLES
        assert not result.is_success()
        k = int((~result.feasible).sum())
        assert f"with {k} of {n} particles violating the constraints" in result.message
        assert f"max violation {result.violations.max():.3g}" in result.message
    assert result.status.value in result.summary()


def test_status_of_a_successful_run():
    # The default at alpha = 1 on the box: p is a product of Exp(4) laws into the corner,
    # which its Metropolis finish samples; the check passes and says what it checked.
    ref = bounds_only_program()
    result = SvgdSolver().Solve(ref.prog, None, SvgdOptions(num_particles=50, alpha=1.0,
                                                            seed=0))
    assert result.status is SvgdStatus.SUCCESS and result.is_success() and result.converged
    assert result.check.trusted and "exact moves kept the set's law" in result.message
    assert result.get_solution_result() == SolutionResult.kSolutionFound
    _check_consistent(ref, result)


def test_a_feasible_converged_set_that_fails_its_check_is_not_a_success():
    # The paper's Q method at alpha = 1e3 projects every particle onto the corner (1, -1):
    # feasible and converged, but 50 coinciding points are no sample of the product of
    # Exp(4000) laws, and the 20 exact moves of the check carry them away.
    ref = bounds_only_program()
    result = SvgdSolver().Solve(ref.prog, None, SvgdOptions(
        num_particles=N, method="Q", alpha=1e3, seed=0, max_steps=2000))
    assert result.status is SvgdStatus.FEASIBLE_UNTRUSTED
    assert not result.is_success() and result.converged and result.feasible.all()
    assert result.get_solution_result() == SolutionResult.kIterationLimit
    assert "failed its check" in result.message and "drifted" in result.message
    assert result.check is result.trust_summary() and not result.check.trusted
    _check_consistent(ref, result)


def test_status_of_a_feasible_unconverged_run():
    # The box keeps every particle feasible from the start; an inner loop counts as
    # converged only after Budget.inner_min_steps = 10 steps, so 5 cannot converge.
    ref = bounds_only_program()
    result = SvgdSolver().Solve(ref.prog, None, SvgdOptions(
        num_particles=N, alpha=1e3, seed=0, max_steps=5))
    assert result.status is SvgdStatus.FEASIBLE_NOT_CONVERGED
    _check_consistent(ref, result)


def test_status_of_the_shared_run(run):
    ref, result = run
    assert 0 < result.feasible.sum() < N
    _check_consistent(ref, result)


def test_status_of_an_infeasible_run():
    ref = equality_program()   # 30 steps of the p method cannot reach 1e-6 on two equalities
    result = SvgdSolver().Solve(ref.prog, None, SvgdOptions(
        num_particles=N, method="p", seed=0, max_steps=30))
    assert result.status is SvgdStatus.INFEASIBLE_PARTICLES
    _check_consistent(ref, result)


# --- history --------------------------------------------------------------------------

def test_history_has_one_entry_per_outer_iteration(run):
    _, result = run
    h = result.history
    assert len(h) == result.num_outer_iterations >= 1
    assert [e["outer_iteration"] for e in h] == list(range(1, len(h) + 1))
    steps = [e["gradient_steps"] for e in h]
    assert steps == sorted(steps) and steps[-1] == result.num_gradient_steps
    assert sum(e["inner_steps"] for e in h) == result.num_gradient_steps
    assert h[-1]["max_violation"] == pytest.approx(result.violations.max(), abs=1e-12)
    assert h[-1]["feasible_fraction"] == pytest.approx(result.feasible.mean())
    assert all("particles" not in e for e in h)


def test_history_with_recorded_particles_starts_with_the_initial_state():
    ref = inequality_program()
    result = SvgdSolver().Solve(ref.prog, None, SvgdOptions(
        num_particles=N, seed=0, max_steps=60, method="Q", record_particles=True))
    h = result.history
    assert len(h) == result.num_outer_iterations + 1
    assert h[0]["outer_iteration"] == 0 and h[0]["gradient_steps"] == 0
    assert all(e["particles"].shape == (N, 2) for e in h)
    # Q has no final restoration, so the last entry holds the result's particles.
    np.testing.assert_array_equal(h[-1]["particles"], result.GetParticles())


# --- MathematicalProgramResult -------------------------------------------------------

def test_to_mathematical_program_result(run):
    ref, result = run
    mpr = result.ToMathematicalProgramResult(ref.prog)
    assert isinstance(mpr, MathematicalProgramResult)
    np.testing.assert_array_equal(mpr.GetSolution(ref.x), result.GetSolution(ref.x))
    assert mpr.GetSolution(ref.x[0]) == result.GetSolution(ref.x[0])
    x_best = mpr.GetSolution(ref.prog.decision_variables())
    cost = sum(ref.prog.EvalBinding(b, x_best)[0] for b in ref.prog.GetAllCosts())
    assert cost == pytest.approx(result.get_optimal_cost(), rel=1e-12, abs=1e-12)
    for b in ref.prog.GetAllConstraints():
        np.testing.assert_allclose(mpr.EvalBinding(b), ref.prog.EvalBinding(b, x_best))
    assert ref.prog.CheckSatisfied(ref.prog.GetAllConstraints(), x_best, 1e-6)


def test_to_mathematical_program_result_of_a_different_program(run):
    _, result = run
    other = MathematicalProgram()
    other.NewContinuousVariables(2, "y")
    with pytest.raises(ValueError, match=r"program has 2 decision variables, the result 3"):
        result.ToMathematicalProgramResult(other)


# --- a pydrake result that tells the truth ---------------------------------------------

@pytest.fixture(scope="module")
def infeasible_run():
    """30 steps of the p method on two equalities: no particle reaches 1e-6."""
    ref = equality_program()
    result = SvgdSolver().Solve(ref.prog, None, SvgdOptions(
        num_particles=N, method="p", seed=0, max_steps=30))
    assert not result.feasible.any()
    return ref, result


def test_program_result_of_an_infeasible_run_is_not_a_success(infeasible_run):
    ref, result = infeasible_run
    mpr = result.ToMathematicalProgramResult(ref.prog)
    assert not mpr.is_success()
    assert mpr.get_solution_result() == SolutionResult.kInfeasibleConstraints
    assert result.get_solution_result() == SolutionResult.kInfeasibleConstraints


def test_program_result_status_follows_the_svgd_status():
    # One table: success -> found, feasible but unconverged -> iteration limit.
    x = equality_program().x
    for status, expected in ((SvgdStatus.SUCCESS, SolutionResult.kSolutionFound),
                             (SvgdStatus.FEASIBLE_NOT_CONVERGED,
                              SolutionResult.kIterationLimit),
                             (SvgdStatus.INFEASIBLE_PARTICLES,
                              SolutionResult.kInfeasibleConstraints)):
        crafted = _crafted([1.0, 2.0, 3.0], [0.0, 0.0, 0.0], x=x[:2])
        crafted.status = status
        assert crafted.get_solution_result() == expected
        assert crafted.is_success() == (expected == SolutionResult.kSolutionFound)


def test_program_result_cost_is_the_best_particles(run):
    ref, result = run
    mpr = result.ToMathematicalProgramResult(ref.prog)
    assert result.get_optimal_cost() != 0.0
    assert mpr.get_optimal_cost() == result.get_optimal_cost()


def test_program_result_solver_id_is_svgd(run):
    ref, result = run
    mpr = result.ToMathematicalProgramResult(ref.prog)
    # Drake's SolverId compares a per-construction serial number, not the name: one
    # id object for the whole process keeps results comparable with each other.
    assert mpr.get_solver_id().name() == SvgdSolver.id().name() == SOLVER_NAME == "SVGD"
    assert mpr.get_solver_id() == result.get_solver_id() == result.get_solver_id()


def test_solver_id_is_one_object():
    # Drake compares SolverIds by construction: SvgdSolver.id() is one object.
    assert SvgdSolver.id() == SvgdSolver.id() == _crafted([1.0], [0.0]).get_solver_id()


def test_program_result_carries_every_particle_as_a_suboptimal_solution(run):
    ref, result = run
    mpr = result.ToMathematicalProgramResult(ref.prog)
    assert mpr.num_suboptimal_solution() == N
    X = result.GetParticles(ref.x)
    for k in (0, 7, N - 1):
        np.testing.assert_array_equal(mpr.GetSuboptimalSolution(ref.x, k), X[k])
        assert mpr.GetSuboptimalSolution(ref.x[1], k) == X[k, 1]
        assert mpr.get_suboptimal_objective(k) == result.costs[k]
    with pytest.raises(IndexError, match=rf"solution_number 20 .*\[0, {N}\)"):
        mpr.GetSuboptimalSolution(ref.x, N)


def test_program_result_in_another_variable_order(run):
    # A program over the same variables declared in another order: columns follow names.
    ref, result = run
    other = MathematicalProgram()
    other.AddDecisionVariables(ref.x[[2, 0, 1]])
    mpr = result.ToMathematicalProgramResult(other)
    np.testing.assert_array_equal(mpr.GetSolution(ref.x), result.GetSolution(ref.x))
    np.testing.assert_array_equal(mpr.GetSuboptimalSolution(ref.x, 3),
                                  result.GetParticles(ref.x)[3])


def test_program_result_of_foreign_variables_raises(run):
    _, result = run
    other = MathematicalProgram()
    other.NewContinuousVariables(3, "y")
    with pytest.raises(ValueError, match="not a decision variable of the solved program"):
        result.ToMathematicalProgramResult(other)


def test_infeasible_constraint_names_per_particle(infeasible_run):
    ref, result = infeasible_run
    names = result.GetInfeasibleConstraintNames(ref.prog)
    assert isinstance(names, list) and len(names) == N
    X = result.GetParticles(ref.prog.decision_variables())
    for k in (0, 5, N - 1):
        # Drake's own names for one point: a result holding particle k.
        one = _drake_result_at(ref.prog, X[k])
        assert names[k] == one.GetInfeasibleConstraintNames(ref.prog)
    assert any("parabola" in name for name in names[0])


def test_infeasible_constraint_names_with_a_tolerance(run):
    ref, result = run
    loose = result.GetInfeasibleConstraintNames(ref.prog, tol=1e3)
    assert loose == [[] for _ in range(N)]
    tight = result.GetInfeasibleConstraintNames(ref.prog, tol=1e-6)
    # A particle is flagged feasible exactly when Drake names no constraint at 1e-6.
    assert [not t for t in tight] == list(result.feasible)


def test_eval_binding_over_particles(run):
    ref, result = run
    X = result.GetParticles(ref.prog.decision_variables())
    for b in list(ref.prog.GetAllConstraints()) + list(ref.prog.GetAllCosts()):
        values = result.EvalBinding(b)
        m = b.evaluator().num_outputs()
        assert values.shape == (N, m)
        expected = np.array([ref.prog.EvalBinding(b, x) for x in X]).reshape(N, m)
        np.testing.assert_allclose(values, expected, rtol=0, atol=1e-12)


def test_result_does_not_import_the_solver():
    # solver.py imports result.py; the solver id comes from options.SOLVER_NAME instead.
    src = (pathlib.Path(__file__).parents[1] / "drake_svgd" / "result.py").read_text()
    assert "from .solver" not in src and "drake_svgd.solver" not in src
    assert _crafted([1.0], [0.0]).get_solver_id().name() == SOLVER_NAME


def _drake_result_at(prog, x):
    """A pydrake result holding ``x``: Drake's linear-system solve of ``x = value``."""
    from pydrake.solvers import Solve
    pinned = MathematicalProgram()
    v = prog.decision_variables()
    pinned.AddDecisionVariables(v)
    pinned.AddLinearEqualityConstraint(np.eye(len(v)), x, v)
    return Solve(pinned)


# ------------------------------------------------------------------- the trust summary
def _solve_exact_target(name, finish=None, preconditioner=None, step_rule=None,
                        **parameters):
    from drake_svgd.problems.exact_targets import make_exact_target
    target = make_exact_target(name, **parameters)
    prog, _ = target.build()
    return SvgdSolver().Solve(prog, None, SvgdOptions(num_particles=100, alpha=target.alpha,
                                                      seed=0, finish=finish,
                                                      preconditioner=preconditioner,
                                                      step_rule=step_rule))


@pytest.mark.parametrize("name, parameters", [("gaussian", {"num_vars": 10}),
                                              ("half_line_exponential", {})])
def test_trust_summary_flags_the_svgd_phase_alone_and_passes_the_default(name, parameters):
    from drake_svgd.stein.finish import Reseed, Restore
    from drake_svgd.stein.preconditioners import Identity

    # Plain SVGD steps (no metric, the plain shared line search) without the Metropolis
    # finish collapse N(0, I) in d = 10 to a variance of 0.45 and pile every Exp(1) particle
    # on x = 0: 20 exact moves from those sets carry the spread 11 and infinitely many
    # standard errors away (limit 4; seed 0).
    phase = _solve_exact_target(name, finish=(Restore(), Reseed()), preconditioner=Identity(),
                                step_rule="line_search", **parameters)
    trust = phase.trust_summary()
    assert not trust.trusted and any("drifted" in r for r in trust.reasons)
    # The default's own Metropolis finish gives its summary for free; its final set kept
    # its moments under the last 25 moves within 1.8 standard errors (seed 0).
    result = _solve_exact_target(name, **parameters)
    assert result.restoration["finish"][-1]["trust"] is result.trust_summary()
    assert result.trust_summary().trusted and "passed its check" in result.summary()
    assert result.trust_summary().effective_size > 50


def test_trust_summary_needs_the_problem():
    result = _crafted([0.0, 1.0], [0.0, 0.0])
    with pytest.raises(ValueError, match="trust_summary\\(\\) needs the run"):
        result.trust_summary()


# ------------------------------------------------------------- results you can keep
@pytest.fixture(scope="module")
def kept_run():
    """A default run with recorded particles and an object option (a lambda before_step)."""
    ref = inequality_program()
    options = SvgdOptions(num_particles=12, seed=1, max_steps=15, record_particles=True,
                          before_step=lambda step: None)
    return ref, SvgdSolver().Solve(ref.prog, None, options)


def _same_report(a, b):
    assert a.status is b.status and a.stop_reason == b.stop_reason
    np.testing.assert_array_equal(a.particles, b.particles)
    np.testing.assert_array_equal(a.costs, b.costs)
    np.testing.assert_array_equal(a.violations, b.violations)
    assert a.summary() == b.summary()


def test_a_result_pickles_with_its_variables_and_program_while_they_exist(kept_run):
    import pickle
    ref, result = kept_run
    copy_ = pickle.loads(pickle.dumps(result))
    _same_report(copy_, result)
    # In this process the variables are the same objects and the problem the same one, so
    # everything that needs the run still works.
    assert copy_.decision_variables is result.decision_variables
    np.testing.assert_array_equal(copy_.GetParticles(ref.x), result.GetParticles(ref.x))
    assert copy_.trust().ratio == result.trust().ratio
    # An object option that cannot be pickled is kept by description and says so if used.
    assert copy_.options.num_particles == 12 and copy_.options.seed == 1
    with pytest.raises(TypeError, match="<lambda>.* was not kept with the result"):
        copy_.options.before_step(0)
    assert copy_.recipe.name == result.recipe.name


def test_a_pickled_result_finds_variables_by_id_after_the_original_is_gone():
    import gc
    import pickle
    ref = inequality_program()
    blob = pickle.dumps(SvgdSolver().Solve(ref.prog, None, SvgdOptions(
        num_particles=6, seed=0, max_steps=5)))
    gc.collect()
    copy_ = pickle.loads(blob)
    assert copy_.decision_variables is None
    assert copy_.GetParticles(ref.x).shape == (6, len(ref.x))
    with pytest.raises(ValueError, match="built without its problem"):
        copy_.trust()


def test_a_deep_copy_owns_its_arrays_and_shares_the_program(kept_run):
    import copy
    ref, result = kept_run
    twin = copy.deepcopy(result)
    _same_report(twin, result)
    twin.particles[0, 0] += 1.0
    twin.history[0]["particles"][0, 0] += 1.0
    assert twin.particles[0, 0] != result.particles[0, 0]
    assert twin.history[0]["particles"][0, 0] != result.history[0]["particles"][0, 0]
    assert twin.options is result.options and twin._problem is result._problem


def test_save_and_load_give_the_result_back_by_variable_name(kept_run, tmp_path):
    ref, result = kept_run
    path = tmp_path / "run.npz"
    result.save(path)
    loaded = SvgdResult.load(path)
    _same_report(loaded, result)
    assert loaded.variable_names == result.variable_names
    # A program rebuilt the same way has new variables (new ids) with the same names.
    rebuilt = inequality_program()
    np.testing.assert_array_equal(loaded.GetParticles(rebuilt.x),
                                  result.GetParticles(ref.x))
    assert loaded.ToMathematicalProgramResult(rebuilt.prog).GetSolution(rebuilt.x) == \
        pytest.approx(result.GetSolution(ref.x), abs=0)
    for a, b in zip(loaded.history, result.history):
        np.testing.assert_array_equal(a.get("particles", 0), b.get("particles", 0))
        assert a["max_violation"] == b["max_violation"]
    trust = loaded.restoration["finish"][-1]["trust"]
    assert type(trust) is type(result.trust_summary())
    assert trust.trusted == result.trust_summary().trusted
    assert loaded.check is None and result.check is None and loaded.message == result.message
    # Options and recipe: plain fields as they were, objects by description.
    assert loaded.options.seed == 1 and loaded.options.num_particles == 12
    assert (loaded.recipe.name, loaded.recipe.budget) == \
        (result.recipe.name, result.recipe.budget)
    assert loaded.recipe.finish[0] == NotKept(repr(result.recipe.finish[0]))
    with pytest.raises(TypeError, match="<lambda>.* was not kept with the result"):
        loaded.options.before_step(0)


def test_save_and_load_keep_the_check_behind_the_status(tmp_path):
    # A converged default run on two modes: its check (moves and the modes' weights) is
    # what its status says; the loaded result says the same.
    from drake_svgd.problems.exact_targets import make_exact_target
    target = make_exact_target("double_well", num_vars=2, alpha=3.0)
    prog, _ = target.build()
    result = SvgdSolver().Solve(prog, None, SvgdOptions(num_particles=100, alpha=3.0,
                                                        seed=0))
    result.save(tmp_path / "r.npz")
    loaded = SvgdResult.load(tmp_path / "r.npz")
    assert result.check is not None and result.check.modes is not None
    assert loaded.check.trusted == result.check.trusted == loaded.is_success()
    assert loaded.check.reasons == result.check.reasons and loaded.message == result.message
    np.testing.assert_array_equal(loaded.check.modes.shares, result.check.modes.shares)


def test_the_saved_file_is_plain_npz_and_json(kept_run, tmp_path):
    import json
    _, result = kept_run
    path = tmp_path / "run.npz"
    result.save(path)
    with np.load(path, allow_pickle=False) as data:
        meta = json.loads(str(data["meta"]))
        names = [str(v) for v in data["variable_names"]]
        particles = data["particles"]
    assert meta["format"] == "drake_svgd.SvgdResult" and meta["version"] == 1
    assert meta["status"] == result.status.value and meta["options"]["__options__"][
        "num_particles"] == 12
    assert names == list(result.variable_names)
    np.testing.assert_array_equal(particles, result.particles)


def test_loading_something_else_raises(tmp_path):
    path = tmp_path / "other.npz"
    np.savez(path, particles=np.zeros((2, 2)))
    with pytest.raises(ValueError, match="is not a saved SvgdResult"):
        SvgdResult.load(path)


def test_variables_with_a_repeated_name_are_not_found_by_name(tmp_path):
    prog = MathematicalProgram()
    a = prog.NewContinuousVariables(1, "x")
    b = prog.NewContinuousVariables(1, "x")          # the same name twice
    prog.AddQuadraticCost(np.eye(2), np.zeros(2), np.concatenate([a, b]))
    result = SvgdSolver().Solve(prog, None, SvgdOptions(num_particles=4, max_steps=3))
    result.save(tmp_path / "r.npz")
    loaded = SvgdResult.load(tmp_path / "r.npz")
    with pytest.raises(ValueError, match="is not a decision variable of the solved program"):
        loaded.GetParticles(a)


def test_an_empty_program_is_a_clear_error(run):
    with pytest.raises(ValueError, match="the program has no decision variables"):
        SvgdSolver().Solve(MathematicalProgram(), None, SvgdOptions(num_particles=3))
    _, result = run
    with pytest.raises(ValueError, match="ToMathematicalProgramResult: the program has no "
                                         "decision variables"):
        result.ToMathematicalProgramResult(MathematicalProgram())
