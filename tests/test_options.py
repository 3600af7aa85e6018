"""SvgdOptions: validation, immutability, and reading pydrake SolverOptions."""
import dataclasses

import numpy as np
import pytest
from pydrake.solvers import SnoptSolver, SolverOptions
from reference_programs import inequality_program

from drake_svgd.options import METHODS, SvgdOptions
from drake_svgd.solver import SvgdSolver
from drake_svgd.stein.box import Sin
from drake_svgd.stein.finish import Reseed, Restore
from drake_svgd.stein.formulations import AugmentedLagrangian, PerAlpha, QuadraticPenalty
from drake_svgd.stein.methods import RECIPES, Recipe
from drake_svgd.stein.stopping import StationarityTest


def test_defaults_come_from_the_recipe():
    o = SvgdOptions()
    assert o.method == "hybrid" and o.method in METHODS
    assert o.formulation is None
    assert isinstance(o.recipe.formulation, AugmentedLagrangian)
    assert o.tolerance == 1e-6
    # The default keeps bounds hard by projection (a cost falling outside the box cannot
    # pull particles out); the capped p method treats them as rows; p maps them with tanh.
    assert o.recipe.box == "project"
    assert SvgdOptions(method="capped_p").recipe.box == "inequalities"
    assert SvgdOptions(method="p").recipe.box == "tanh"
    assert SvgdOptions(method="Q").recipe.box == "project"
    assert SvgdOptions(method=RECIPES["p"].replace(box=Sin())).recipe.box == Sin()


def test_methods_are_data():
    assert set(METHODS) <= set(RECIPES)
    for m in RECIPES:
        assert SvgdOptions(method=m).recipe is RECIPES[m]
    cap = AugmentedLagrangian(max_penalty=PerAlpha(10.0))
    custom = RECIPES["hybrid"].replace(name="mine", formulation=cap)
    assert SvgdOptions(method=custom).recipe.formulation.max_penalty == PerAlpha(10.0)


def test_settings_of_the_options_and_the_recipe_number_at_most_30():
    # One way to say each thing: a part is its configured object (no parallel parameter
    # mappings), and the options and the recipe together stay small.
    names = [f.name for f in dataclasses.fields(SvgdOptions)] + [
        f.name for f in dataclasses.fields(Recipe)]
    assert len(names) <= 30, names
    assert not any(n.endswith("_parameters") for n in names)


def test_the_default_penalty_runs_in_two_stages_relative_to_alpha():
    # The hybrid's schedule is in units of alpha: alpha, then at once its cap 100 alpha
    # (one outer update saturates the schedule); a formulation the user configures wins.
    formulation = RECIPES["hybrid"].parts(2.0).formulation
    assert (formulation.initial_penalty, formulation.penalty_growth,
            formulation.max_penalty) == (2.0, 100.0, 200.0)
    params = formulation.init(1, 1, 0)
    assert not formulation.saturated(params)
    assert formulation.saturated(formulation.update(params, np.zeros((1, 1)), np.zeros((1, 0))))
    mine = RECIPES["hybrid"].replace(formulation=AugmentedLagrangian(
        initial_penalty=PerAlpha(1.0), penalty_growth=4.0, max_penalty=PerAlpha(100.0)))
    assert mine.parts(2.0).formulation.penalty_growth == 4.0


def test_a_formulation_named_anew_keeps_the_schedule():
    # The hybrid with the quadratic penalty: the same two stages, in units of alpha.
    qp = RECIPES["hybrid"].replace(formulation="quadratic_penalty").parts(3.0).formulation
    assert isinstance(qp, QuadraticPenalty)
    assert (qp.initial_penalty, qp.penalty_growth, qp.max_penalty) == (3.0, 100.0, 300.0)
    via_options = SvgdOptions(formulation="quadratic_penalty").recipe.parts(3.0).formulation
    assert via_options == qp


def test_fields_given_replace_the_recipes():
    o = SvgdOptions(method="hybrid", formulation="quadratic_penalty", max_steps=7,
                    finish=(Restore(), Reseed()), stopping=StationarityTest(1e-2))
    r = o.recipe
    assert isinstance(r.formulation, QuadraticPenalty)
    assert (r.budget.max_steps, r.stopping.tolerance) == (7, 1e-2)
    assert [p.name for p in r.finish] == ["restore", "reseed"]
    # Untouched fields stay.
    assert r.budget._replace(max_steps=0) == RECIPES["hybrid"].budget._replace(max_steps=0)
    assert r.start == RECIPES["hybrid"].start


@pytest.mark.parametrize("field, value, match", [
    ("num_particles", 0, r"`num_particles` must be a positive int, got 0"),
    ("num_particles", 2.0, r"`num_particles` must be a positive int, got 2.0"),
    ("num_particles", True, r"`num_particles` must be a positive int, got True"),
    ("alpha", -1.0, r"`alpha` must be a positive finite number, got -1.0"),
    ("alpha", np.inf, r"`alpha` must be a positive finite number, got inf"),
    ("alpha", np.nan, r"`alpha` must be a positive finite number, got nan"),
    ("tolerance", 0.0, r"`tolerance` must be a positive finite number, got 0.0"),
    ("max_steps", 0, r"`max_steps` must be a positive int, got 0"),
    ("seed", 1.0, r"`seed` must be a non-negative int or None, got 1.0"),
    ("seed", -1, r"`seed` must be a non-negative int or None, got -1"),
    ("method", "Q_method", r"`method` must be one of \('hybrid', 'Q', 'p'"),
    ("kernel", "RBF", r"`kernel` must be one of \('rbf', 'independent'\) or a kernel object"),
    ("finish", Restore(), r"`finish` must be a tuple of parts"),
    ("verbose", "yes", r"`verbose` must be True or False, got 'yes'"),
    ("max_wall_time", 0, r"`max_wall_time` must be a positive finite number of seconds or "
                         r"None, got 0"),
    ("max_wall_time", np.inf, r"`max_wall_time` must be a positive finite number .* got inf"),
    ("max_wall_time", "60", r"`max_wall_time` must be a positive finite number .* got '60'"),
])
def test_bad_values_raise_naming_the_option(field, value, match):
    with pytest.raises(ValueError, match=match):
        SvgdOptions(**{field: value})


@pytest.mark.parametrize("field, replacement", [
    ("formulation_parameters", r"a configured object, e\.g\. "
                               r"formulation=AugmentedLagrangian\(initial_penalty"),
    ("restore_infeasible", r"finish=\(Restore\(\),\)"),
    ("cost_hessian", r"preconditioner=GaussNewton\(cost_hessian\)"),
    ("stationarity_tolerance", r"stopping=StationarityTest"),
    ("hybrid_max_penalty", r"formulation=AugmentedLagrangian\(max_penalty=PerAlpha"),
    ("max_outer_iterations", r"method=RECIPES\[name\]\.replace\(budget=Budget\("),
    ("box", r"method=RECIPES\[name\]\.replace\(box=\.\.\.\)"),
    ("initial_std", r"initial_guess=<an \(n, d\) array of initial particles>"),
    ("executor", r"SvgdSolver\(executor=\.\.\., program_factory=\.\.\.\)"),
])
def test_removed_fields_name_their_replacement(field, replacement):
    with pytest.raises(TypeError, match=rf"no field `{field}` any more; use {replacement}"):
        SvgdOptions(**{field: 1})


def test_unknown_field_raises():
    with pytest.raises(TypeError, match=r"unknown field `num_particle`; known: \[.*'alpha'"):
        SvgdOptions(num_particle=3)


@pytest.mark.parametrize("spelling", ["time_limit", "max_time", "max_cpu_time", "timeout"])
def test_other_solvers_spellings_of_a_time_limit_name_max_wall_time(spelling):
    with pytest.raises(TypeError, match=rf"unknown field `{spelling}` \(a time budget is "
                                        r"`max_wall_time`, in seconds\)"):
        SvgdOptions(**{spelling: 10.0})
    opts = SolverOptions()
    opts.SetOption(SvgdSolver.id(), spelling, 10.0)
    with pytest.raises(ValueError, match=r"in SolverOptions \(a time budget is `max_wall_time`"):
        SvgdOptions.from_solver_options(opts)


def test_max_wall_time_through_solver_options():
    opts = SolverOptions()
    opts.SetOption(SvgdSolver.id(), "max_wall_time", 2)
    assert SvgdOptions.from_solver_options(opts).max_wall_time == 2
    opts.SetOption(SvgdSolver.id(), "max_wall_time", 0.5)
    assert SvgdOptions.from_solver_options(opts) == SvgdOptions(max_wall_time=0.5)


def test_frozen_and_replace():
    o = SvgdOptions(num_particles=10)
    with pytest.raises(dataclasses.FrozenInstanceError):
        o.num_particles = 11
    o2 = o.replace(num_particles=11)
    assert (o.num_particles, o2.num_particles) == (10, 11)
    with pytest.raises(ValueError, match=r"`num_particles` must be a positive int"):
        o.replace(num_particles=0)   # replace validates too


# --- SolverOptions ----------------------------------------------------------------------

def test_from_solver_options_reads_only_svgd_entries():
    opts = SolverOptions()
    opts.SetOption(SvgdSolver.id(), "num_particles", 20)
    opts.SetOption(SvgdSolver.id(), "alpha", 3)            # int for a float field
    opts.SetOption(SvgdSolver.id(), "method", "Q")
    opts.SetOption(SvgdSolver.id(), "record_particles", 1)  # int for a bool field
    opts.SetOption(SnoptSolver.id(), "Major iterations limit", 7)   # another solver's
    o = SvgdOptions.from_solver_options(opts)
    assert o == SvgdOptions(num_particles=20, alpha=3.0, method="Q", record_particles=True)
    assert isinstance(o.alpha, float) and o.record_particles is True


@pytest.mark.parametrize("text, value", [("False", False), ("false", False), ("0", False),
                                         ("True", True), ("1", True)])
def test_from_solver_options_reads_boolean_strings(text, value):
    opts = SolverOptions()
    opts.SetOption(SvgdSolver.id(), "verbose", text)
    assert SvgdOptions.from_solver_options(opts).verbose is value


def test_from_solver_options_rejects_a_non_boolean_string():
    opts = SolverOptions()
    opts.SetOption(SvgdSolver.id(), "verbose", "maybe")
    with pytest.raises(ValueError, match=r"entry `verbose` must be a boolean .* got 'maybe'"):
        SvgdOptions.from_solver_options(opts)


def test_from_solver_options_empty_gives_defaults():
    assert SvgdOptions.from_solver_options(SolverOptions()) == SvgdOptions()


def test_from_solver_options_unknown_name_raises():
    opts = SolverOptions()
    opts.SetOption(SvgdSolver.id(), "num_particle", 20)
    opts.SetOption(SvgdSolver.id(), "Alpha", 2.0)
    with pytest.raises(ValueError, match=r"unknown SVGD option\(s\) \['Alpha', 'num_particle'\] "
                                         r"in SolverOptions; known: \[.*'num_particles'"):
        SvgdOptions.from_solver_options(opts)


def test_from_solver_options_validates_values():
    opts = SolverOptions()
    opts.SetOption(SvgdSolver.id(), "method", "X")
    with pytest.raises(ValueError, match=r"`method` must be one of"):
        SvgdOptions.from_solver_options(opts)


def test_solver_options_path_gives_the_same_result_as_svgd_options():
    ref = inequality_program()
    values = dict(num_particles=20, alpha=5.0, seed=3, method="Q", max_steps=80,
                  tolerance=1e-5, formulation="quadratic_penalty")
    opts = SolverOptions()
    for key, value in values.items():
        opts.SetOption(SvgdSolver.id(), key, value)
    a = SvgdSolver().Solve(ref.prog, None, opts)
    b = SvgdSolver().Solve(ref.prog, None, SvgdOptions(**values))
    assert a.options == b.options
    assert np.array_equal(a.GetParticles(), b.GetParticles())
    assert a.num_gradient_steps == b.num_gradient_steps



def test_the_default_takes_the_gauss_newton_metric_where_the_cost_gives_one():
    # A quadratic cost with Hessian 2 I: the metric is GaussNewton(2 I); a linear cost has
    # no positive definite Hessian, and a problem without the hook (CallbackProblem) none
    # that it reports: the secant estimate. The inner test is the Newton decrement with
    # either metric, the scale-free relative test with the user's own preconditioner, and
    # a user's stopping test is kept.
    from pydrake.solvers import MathematicalProgram

    from drake_svgd.program import ProgramAdapter
    from drake_svgd.stein.methods import for_problem
    from drake_svgd.stein.preconditioners import GaussNewton, Identity, SecantCurvature
    from drake_svgd.stein.problem import CallbackProblem
    from drake_svgd.stein.stopping import DisplacementTest, RelativeStationarityTest

    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(2, "x")
    prog.AddQuadraticCost(x[0] ** 2 + x[1] ** 2 + x[0])
    recipe = for_problem(RECIPES["hybrid"], ProgramAdapter(prog))
    assert isinstance(recipe.preconditioner, GaussNewton)
    np.testing.assert_array_equal(recipe.preconditioner.cost_hessian, 2.0 * np.eye(2))
    assert isinstance(recipe.stopping, StationarityTest)

    linear = MathematicalProgram()
    y = linear.NewContinuousVariables(2, "y")
    linear.AddLinearCost(y[0] + y[1])
    linear.AddBoundingBoxConstraint(-1, 1, y)
    plain = CallbackProblem(2, lambda X: (np.sum(X, axis=1), np.ones_like(X)))
    for problem in (ProgramAdapter(linear), plain):
        recipe = for_problem(RECIPES["hybrid"], problem)
        assert isinstance(recipe.preconditioner.secant, SecantCurvature)
        assert isinstance(recipe.stopping, StationarityTest)
    own = for_problem(RECIPES["hybrid"].replace(preconditioner=Identity()), plain)
    assert isinstance(own.stopping, RelativeStationarityTest)
    kept = SvgdOptions(stopping=DisplacementTest(1e-5)).recipe
    assert for_problem(kept, plain).stopping == DisplacementTest(1e-5)
