"""SvgdSolver.Solve, the front door: against SNOPT/IPOPT at large alpha, against exact samples
at alpha = 1, bad input, seeds and initial guesses.

The reference programs and their hand-derived optima live in ``reference_programs.py``.
"""
import functools

import numpy as np
import pytest
from pydrake.solvers import IpoptSolver, MathematicalProgram, SnoptSolver
from reference_programs import (
    REFERENCE_BUILDERS,
    emd,
    equality_program,
    gaussian_on_line_program,
    inequality_program,
    python_constraint_program,
    sample_disk_linear_cost,
    sample_gaussian_on_line,
)

from drake_svgd.options import SvgdOptions
from drake_svgd.result import SvgdStatus
from drake_svgd.solver import SvgdSolver
from drake_svgd.stein.finish import InteriorStart, Restore
from drake_svgd.stein.formulations import AugmentedLagrangian, make_formulation
from drake_svgd.stein.methods import RECIPES

FEASIBILITY_TOLERANCE = 1e-6  # never loosened: every particle must pass CheckSatisfied at this

# --- SNOPT / IPOPT comparison at large alpha --------------------------------------------
#
# alpha = 1e3. The Gibbs law exp(-alpha f) has spread 1/sqrt(alpha kappa) along the free
# directions at the optimum (kappa = curvature along the feasible set, 1..4 here: 0.016..0.032)
# and 1/(alpha |grad f . n|) into the set (~4e-4). That is tight enough that the best particle
# says something about the optimum, yet the target is still a distribution (a larger alpha
# only stiffens the particles' ODE and costs steps).
ALPHA = 1e3

# The best particle's excess cost alpha (f_best - f*) is at most 1 (``COST_EXCESS``): for an
# exact sample alpha (f - f*) is, near x*, Gamma(k/2 + m) with k free quadratic directions and
# m active linear ones (k/2 + m <= 2 here), so P(alpha (f - f*) > 1) <= 2/e ≈ 0.74 per point
# and P(no point of n >= 20 below 1) <= 0.74^20 ≈ 2e-3 (<= 1e-5 for k/2 + m <= 1.5, which is
# every program but bounds_only, whose SVGD particles pile into the corner anyway).
# The distance follows from the growth of f away from x* (Reference.gibbs_radius):
# alpha (f - f*) <= 1 keeps a point within sqrt(2/(alpha kappa)) + 1/(alpha slope) of x*.
COST_EXCESS = 1.0

# Per solver: how far Drake's own answer may sit from the exact optimum (x: Euclidean norm;
# cost: absolute). Measured on these programs (Drake 1.51.1, default settings, start 0.5):
# SNOPT within 2e-7 in x and 5e-9 in f, IPOPT within 1.5e-8 in x and 8e-8 in f; the table
# keeps a 50x margin over the worst measurement. ``cost_below`` is how far a particle that is
# feasible only to 1e-6 may undercut f*: |lambda| * 1e-6 with multipliers |lambda| <= 3 here,
# plus the solver's cost error.
TOLERANCES = {
    "SNOPT": {"x": 1e-5, "cost": 1e-6, "cost_below": 1e-5},
    "IPOPT": {"x": 1e-5, "cost": 5e-6, "cost_below": 1e-5},
}
SOLVERS = {"SNOPT": SnoptSolver, "IPOPT": IpoptSolver}

# SVGD settings per program (everything else from BASE_OPTIONS). The augmented Lagrangian's
# initial penalty 10 (default 1) reaches feasibility 1e-6 inside the budget at alpha = 1e3,
# where the cost term is 1e3 times stronger than at alpha = 1. The Python-function program
# goes through the per-particle AutoDiff loop (~5 ms per evaluation of 20 particles), so it
# gets fewer particles.
BASE_OPTIONS = dict(alpha=ALPHA, num_particles=30, seed=0,
                    formulation=AugmentedLagrangian(initial_penalty=10.0))
STEPS = {"hybrid": 1500, "Q": 2000, "p": 1500}
PROGRAM_OPTIONS = {"python_constraint": dict(num_particles=20)}
# (program, method) pairs compared against the solvers: hybrid and Q on every program, p on
# the bounds-only one (the p method's shared multipliers leave a few particles just outside
# nonlinear constraints at 1e-6 within this budget; that is what the hybrid's restoration is
# for, see SvgdOptions.METHODS).
CASES = ([(name, m) for name in REFERENCE_BUILDERS for m in ("hybrid", "Q")]
         + [("bounds_only", "p")])


def _solver(name):
    solver = SOLVERS[name]()
    if not solver.available():
        pytest.skip(f"{name} is not available in this pydrake build")
    if not solver.enabled():
        pytest.skip(f"{name} is available but not enabled (license/environment)")
    return solver


@functools.lru_cache(maxsize=None)
def reference_solution(program, solver_name):
    ref = REFERENCE_BUILDERS[program]()
    result = _solver(solver_name).Solve(ref.prog, np.full(len(ref.x), 0.5))
    assert result.is_success(), f"{solver_name} failed on {program}: {result.get_solution_result()}"
    return result.GetSolution(ref.x), result.get_optimal_cost()


@functools.lru_cache(maxsize=None)
def svgd_run(program, method):
    """One SVGD run per (program, method), shared by the SNOPT and IPOPT comparisons."""
    ref = REFERENCE_BUILDERS[program]()
    options = SvgdOptions(method=method, max_steps=STEPS[method],
                          **{**BASE_OPTIONS, **PROGRAM_OPTIONS.get(program, {})})
    return ref, SvgdSolver().Solve(ref.prog, None, options)


def particles_satisfying(ref, X, tol=FEASIBILITY_TOLERANCE):
    return np.array([ref.prog.CheckSatisfied(ref.prog.GetAllConstraints(), x, tol) for x in X])


@pytest.mark.parametrize("solver_name", sorted(SOLVERS))
@pytest.mark.parametrize("program", sorted(REFERENCE_BUILDERS))
def test_reference_solver_finds_the_hand_derived_optimum(program, solver_name):
    """Checks the references themselves: SNOPT/IPOPT agree with the optimum in the docstring."""
    ref = REFERENCE_BUILDERS[program]()
    x, f = reference_solution(program, solver_name)
    tol = TOLERANCES[solver_name]
    assert np.linalg.norm(x - ref.x_star) <= tol["x"]
    assert abs(f - ref.f_star) <= tol["cost"]


@pytest.mark.parametrize("solver_name", sorted(SOLVERS))
@pytest.mark.parametrize("program, method", CASES)
def test_best_particle_matches_solver_and_every_particle_is_feasible(program, method,
                                                                     solver_name):
    x_solver, f_solver = reference_solution(program, solver_name)
    ref, result = svgd_run(program, method)
    tol = TOLERANCES[solver_name]
    X = result.GetParticles(ref.x)

    ok = particles_satisfying(ref, X)
    assert ok.all(), (f"{(~ok).sum()} of {len(ok)} particles fail CheckSatisfied at "
                      f"{FEASIBILITY_TOLERANCE}; max violation {result.violations.max():.3g}; "
                      f"{result.message}")
    x_best = result.GetSolution(ref.x)
    f_best = result.get_optimal_cost()
    assert f_best >= f_solver - tol["cost_below"]
    assert ALPHA * (f_best - f_solver) <= COST_EXCESS + ALPHA * tol["cost"]
    radius = ref.gibbs_radius(ALPHA, COST_EXCESS) + tol["x"]
    assert np.linalg.norm(x_best - x_solver) <= radius, (
        f"best particle {x_best} is {np.linalg.norm(x_best - x_solver):.3g} from "
        f"{solver_name}'s {x_solver}; allowed {radius:.3g}")


# No particle is stranded: for an exact sample, alpha (f - f*) per point is ~Gamma(k/2 + m)
# with k/2 + m <= 2 (see COST_EXCESS), so P(alpha (f - f*) > 25) <= 26 e^-25 ≈ 4e-10 and for
# 30 particles <= 1e-8. A particle beyond that was left behind by the run (e.g. stuck where
# the box map saturates, or where a projected step cannot move), whatever the best one does.
STRANDED_EXCESS = 25.0


@pytest.mark.parametrize("program, method", CASES)
def test_no_particle_is_stranded_far_from_the_optimum(program, method):
    ref, result = svgd_run(program, method)
    excess = ALPHA * (result.costs - ref.f_star)
    far = np.flatnonzero(excess > STRANDED_EXCESS)
    assert far.size == 0, (
        f"{far.size} of {len(excess)} particles have alpha (f - f*) > {STRANDED_EXCESS} "
        f"(max {excess.max():.3g}), e.g. at {result.particles[far[:3]].round(3).tolist()}")

def test_a_flat_cost_on_a_half_line_neither_piles_particles_on_its_bound_nor_throws_them():
    # exp(-x) on x >= 0: the cost is linear, so no curvature bounds the shared step; the
    # step rule's per-particle cap does. (Without it, with every coordinate that crosses the
    # bound sent onto it at the first trial: at seed 4, 200 particles, 85 % sat on x = 0
    # after 9 steps and one at x = 1e17.) For an exact set of 200: no draw on the bound,
    # P(max > 30) = 200 e^-30 < 1e-10, and the mean within 0.15 of 1 (two standard errors
    # of a 200-mean are 0.14; this seed's is 1.03).
    from drake_svgd.problems.exact_targets import make_exact_target

    built = make_exact_target("half_line_exponential").build()
    prog = built[0] if isinstance(built, tuple) else built
    result = SvgdSolver().Solve(prog, None, SvgdOptions(num_particles=200, alpha=1.0,
                                                        seed=4))
    x = result.particles[:, 0]
    assert np.all(x > 0.0) and x.max() < 30.0
    assert abs(x.mean() - 1.0) < 0.15


# --- statistical tests: particles against exact samples ----------------------------------
#
# alpha = 1, fixed seeds. Statistic: mean EMD (Euclidean cost, uniform weights) from the
# particles to 20 independent exact samples of the same size (with 5, the statistic of exact
# sets averaged 0.91x or 1.13x the floor depending on the seed of those 5). Noise floor:
# mean EMD between two independent exact samples of that size, over 40 pairs. Size and
# margin per target, from the statistic of 60 exact sets (measured with these seeds):
# * disk, 100 particles: exact sets average 0.96x the floor, 99 % below 1.21x; margin 1.25x
#   rejects the Q method's known boundary bias (1.6x, the paper's Fig. 2: "the p method has
#   substantially lower distance than the Q method") and exact sets of the wrong temperature
#   (alpha = 2: all above 1.3x).
# * line, 300 particles: a 1-D Gaussian's EMD varies more: exact sets average 1.04x, 99 %
#   below 1.53x; margin 1.6x; alpha = 2 sets all score above 2.0x. (At 100 particles exact
#   sets exceed 1.25x 9-20 % of the time and alpha = 2 sets overlap them: no margin works.)
# The default's Metropolis finish makes its particles i.i.d.-like, so it is held to what an
# exact sample does, not to SVGD's more-even-than-random spread.
STAT_REFERENCES = 20


def _disk(size, rng):
    return sample_disk_linear_cost(1.0, size, rng)


def _line(size, rng):
    return sample_gaussian_on_line(1.0, size, rng)


STAT_TARGETS = {
    "disk": (inequality_program, _disk, 100, 1.25),
    "line": (gaussian_on_line_program, _line, 300, 1.6),
}


def emd_statistic(X, sampler, seed):
    rng = np.random.default_rng(seed)
    return float(np.mean([emd(X, sampler(len(X), rng)) for _ in range(STAT_REFERENCES)]))


@functools.lru_cache(maxsize=None)
def noise_floor(target, seed=2024):
    _, sampler, size, _ = STAT_TARGETS[target]
    rng = np.random.default_rng(seed)
    return float(np.mean([emd(sampler(size, rng), sampler(size, rng)) for _ in range(40)]))


def test_emd_margin_rejects_a_wrong_distribution():
    """The margin has power: exact draws at alpha = 2 fail the alpha = 1 test on both
    targets, while fresh exact alpha = 1 draws pass it."""
    rng = np.random.default_rng(7)
    for target, wrong in (("disk", lambda k, r: sample_disk_linear_cost(2.0, k, r)),
                          ("line", lambda k, r: sample_gaussian_on_line(2.0, k, r))):
        _, sampler, size, margin = STAT_TARGETS[target]
        floor = noise_floor(target)
        assert emd_statistic(sampler(size, rng), sampler, 11) <= margin * floor
        assert emd_statistic(wrong(size, rng), sampler, 11) > margin * floor


@pytest.mark.slow
@pytest.mark.parametrize("target, method", [("disk", "hybrid"), ("disk", "p"),
                                            ("line", "hybrid"), ("line", "Q"), ("line", "p")])
def test_particles_match_exact_sample_in_emd(target, method):
    builder, sampler, size, margin = STAT_TARGETS[target]
    ref = builder()
    result = SvgdSolver().Solve(ref.prog, None, SvgdOptions(
        num_particles=size, alpha=1.0, method=method, seed=3, max_steps=1500))
    X = result.GetParticles(ref.x)
    statistic = emd_statistic(X, sampler, seed=5)
    floor = noise_floor(target)
    assert statistic <= margin * floor, (
        f"EMD {statistic:.4f} vs noise floor {floor:.4f} (ratio {statistic / floor:.2f})")
    if method != "p":  # the p method alone need not finish exactly feasible
        assert particles_satisfying(ref, X).all()


# --- bad input: a clear error naming the problem -----------------------------------------

SMALL = SvgdOptions(num_particles=8, max_steps=5, seed=0)


@pytest.fixture
def disk():
    return inequality_program()


def test_unknown_option_name_via_solver_options(disk):
    from pydrake.solvers import SolverOptions
    opts = SolverOptions()
    opts.SetOption(SvgdSolver.id(), "num_particle", 20)
    with pytest.raises(ValueError, match=r"unknown SVGD option\(s\) \['num_particle'\]"):
        SvgdSolver().Solve(disk.prog, None, opts)


@pytest.mark.parametrize("field, value, match", [
    ("method", "q", r"`method` must be one of \('hybrid', 'Q', 'p'.*\) or a Recipe, "
                    r"got 'q'"),
    ("kernel", "gauss", r"`kernel` must be one of \('rbf', 'independent'\).*got 'gauss'"),
])
def test_bad_names_in_options(field, value, match):
    with pytest.raises(ValueError, match=match):
        SvgdOptions(**{field: value})


def test_bad_box_name_in_a_recipe(disk):
    recipe = RECIPES["hybrid"].replace(box="clip")
    with pytest.raises(ValueError, match=r"unknown `box` 'clip'; expected one of "
                                         r"\('project', 'reflect', 'tanh'"):
        SvgdSolver().Solve(disk.prog, None, SMALL.replace(method=recipe))


def test_bad_formulation_name(disk):
    with pytest.raises(ValueError, match=r"unknown `formulation` 'augmented_lagrange'; "
                                         r"expected one of .*'augmented_lagrangian'"):
        SvgdSolver().Solve(disk.prog, None, SMALL.replace(formulation="augmented_lagrange"))


def test_bad_step_rule_name(disk):
    with pytest.raises(ValueError, match=r"unknown `step_rule` 'newton'"):
        SvgdSolver().Solve(disk.prog, None, SMALL.replace(step_rule="newton"))


def test_bad_formulation_parameter():
    with pytest.raises(ValueError, match=r"bad parameters for `formulation` "
                                         r"'augmented_lagrangian'.*'foo'"):
        make_formulation("augmented_lagrangian", foo=1)


@pytest.mark.parametrize("box", ["project", "reflect", "tanh", "sigmoid", "sin"])
def test_q_direction_keeps_any_box_part(box):
    # A cost pulling every particle out of the box [-1, 1]^2: whichever part keeps the
    # bounds, no particle may end outside them.
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(2, "x")
    prog.AddQuadraticCost(((x[0] - 3) ** 2 + (x[1] + 3) ** 2))
    prog.AddBoundingBoxConstraint(-1, 1, x)
    result = SvgdSolver().Solve(prog, None, SvgdOptions(
        num_particles=20, seed=0, max_steps=100, method=RECIPES["Q"].replace(box=box)))
    X = result.particles
    assert np.all(np.isfinite(X))
    assert np.all(X >= -1 - 1e-9) and np.all(X <= 1 + 1e-9), (X.min(0), X.max(0))
    # and the pull shows: the particles gather at the corner (1, -1)
    assert X[:, 0].mean() > 0.3 and X[:, 1].mean() < -0.3, X.mean(0)


@pytest.mark.parametrize("guess, match", [
    (np.zeros(3), r"`initial_guess` vector must have length 2 .* got shape \(3,\)"),
    (np.zeros((4, 3)), r"`initial_guess` particles must have shape \(n, 2\), got \(4, 3\)"),
    (np.zeros((4, 2, 1)), r"`initial_guess` must be None, a vector of length 2 or an \(n, 2\) "
                          r"array, got an array with 3 dimensions"),
])
def test_initial_guess_of_wrong_shape(disk, guess, match):
    with pytest.raises(ValueError, match=match):
        SvgdSolver().Solve(disk.prog, guess, SMALL)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_initial_particles(disk, bad):
    X = np.zeros((4, 2))
    X[2, 1] = bad
    with pytest.raises(ValueError, match=r"`initial_guess` particles contain NaN or inf"):
        SvgdSolver().Solve(disk.prog, X, SMALL)


def test_non_finite_initial_guess_vector(disk):
    with pytest.raises(ValueError, match=r"`initial_guess` entry 0 is NaN"):
        SvgdSolver().Solve(disk.prog, np.array([np.nan, 0.0]), SMALL)


def test_log_barrier_started_infeasible_names_the_constraint(disk):
    # Uniform draws in the box [-2, 2]^2: about 1 - pi*2/16 ≈ 61% land outside the disk.
    options = SMALL.replace(num_particles=20, formulation="log_barrier")
    with pytest.raises(ValueError, match=r"log_barrier needs every particle strictly inside "
                                         r"the inequalities, but \d+ of 20 initial particles "
                                         r"are not \(violated: QuadraticConstraint\[0\] 'disk' "
                                         r"upper\).*start=\(InteriorStart\(\),\)"):
        SvgdSolver().Solve(disk.prog, None, options)


def test_log_barrier_feasibility_phase_fixes_an_infeasible_start(disk):
    options = SMALL.replace(num_particles=20, formulation="log_barrier", max_steps=50,
                            start=(InteriorStart(),))
    result = SvgdSolver().Solve(disk.prog, None, options)
    X = result.GetParticles(disk.x)
    assert particles_satisfying(disk, X).all()
    # The barrier kept them strictly inside.
    assert np.all(np.sum(X ** 2, axis=1) < 2.0)
    assert result.restoration["start"][0]["num_infeasible"] == 0
    assert result.restoration["start"][0]["num_moved"] > 0


def test_python_cost_returning_nan_names_the_binding():
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(2, "x")
    prog.AddCost(lambda z: z[0] * np.nan + z[1], vars=x, description="nan_cost")
    with pytest.raises(FloatingPointError, match=r"binding PyFunctionCost\[0\] 'nan_cost' .*"
                                                 r"returned a non-finite value nan"):
        SvgdSolver().Solve(prog, None, SMALL)


def test_binary_variable():
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(2, "x")
    prog.NewBinaryVariables(1, "b")
    prog.AddLinearCost(x[0])
    with pytest.raises(ValueError, match=r"decision variable b\(0\) \(index 2\) has type "
                                         r"BINARY; drake_svgd samples continuous variables"):
        SvgdSolver().Solve(prog, None, SMALL)


def test_psd_constraint():
    prog = MathematicalProgram()
    S = prog.NewSymmetricContinuousVariables(2, "S")
    prog.AddPositiveSemidefiniteConstraint(S)
    with pytest.raises(NotImplementedError, match=r"constraint PositiveSemidefiniteConstraint"
                                                  r"\[0\] .* is not supported"):
        SvgdSolver().Solve(prog, None, SMALL)


def test_solver_options_of_the_wrong_type(disk):
    with pytest.raises(TypeError, match=r"`solver_options` must be SvgdOptions, pydrake "
                                        r"SolverOptions or None, got dict"):
        SvgdSolver().Solve(disk.prog, None, {"num_particles": 3})


# --- seeds and initial guesses ----------------------------------------------------------

QUICK = SvgdOptions(num_particles=20, max_steps=60, seed=0)


def test_same_seed_gives_bitwise_identical_particles(disk):
    a = SvgdSolver().Solve(disk.prog, None, QUICK)
    b = SvgdSolver().Solve(disk.prog, None, QUICK)
    assert np.array_equal(a.GetParticles(), b.GetParticles())
    assert np.array_equal(a.costs, b.costs)
    assert a.num_gradient_steps == b.num_gradient_steps


def test_different_seeds_give_different_particles(disk):
    a = SvgdSolver().Solve(disk.prog, None, QUICK)
    b = SvgdSolver().Solve(disk.prog, None, QUICK.replace(seed=1))
    assert not np.allclose(a.GetParticles(), b.GetParticles())


def test_initial_guess_none_uses_num_particles(disk):
    result = SvgdSolver().Solve(disk.prog, None, QUICK)
    assert result.GetParticles().shape == (20, 2)


def test_initial_guess_none_centres_unbounded_coordinates_on_the_program_guess():
    ref = gaussian_on_line_program()   # no box: the draw is Gaussian around the guess
    ref.prog.SetInitialGuess(ref.x, [5.0, -4.0])
    result = SvgdSolver().Solve(ref.prog, None, QUICK.replace(
        num_particles=400, max_steps=1, record_particles=True))
    X0 = result.history[0]["particles"]
    # Mean of 400 draws of std 1: standard error 0.05 (atol = 4 standard errors).
    np.testing.assert_allclose(X0.mean(axis=0), [5.0, -4.0], atol=0.2)


def test_initial_guess_vector_is_the_centre_of_the_draw():
    prog = MathematicalProgram()   # no box, no constraint: nothing moves the unit draw
    x = prog.NewContinuousVariables(2, "x")
    prog.AddQuadraticCost(x.dot(x))
    result = SvgdSolver().Solve(prog, np.array([0.5, -0.25]), QUICK.replace(
        num_particles=400, max_steps=1, record_particles=True))
    X0 = result.history[0]["particles"]
    assert X0.shape == (400, 2)
    # Standard errors at n = 400: 0.05 for the mean, 0.035 for the std (4 of each).
    np.testing.assert_allclose(X0.mean(axis=0), [0.5, -0.25], atol=0.2)
    np.testing.assert_allclose(X0.std(axis=0), [1.0, 1.0], atol=0.14)


@pytest.mark.parametrize("method", ["hybrid", "Q", "p"])
def test_initial_guess_array_is_used_as_given(disk, method):
    X0 = np.random.default_rng(5).uniform(-0.5, 0.5, (7, 2))   # inside disk and box
    result = SvgdSolver().Solve(disk.prog, X0, QUICK.replace(
        method=method, max_steps=3, record_particles=True))
    assert result.GetParticles().shape == (7, 2)          # n from the array, not 20
    # Entry 0 of the history holds the initial particles (through the tanh map and back
    # for p/hybrid, hence the rounding tolerance).
    np.testing.assert_allclose(result.history[0]["particles"], X0, rtol=0, atol=1e-12)
    assert X0.shape == (7, 2) and np.all(np.abs(X0) <= 0.5)   # the caller's array untouched


def test_initial_guess_array_run_is_repeatable(disk):
    X0 = np.random.default_rng(5).uniform(-0.5, 0.5, (7, 2))
    a = SvgdSolver().Solve(disk.prog, X0, QUICK)
    b = SvgdSolver().Solve(disk.prog, X0.copy(), QUICK)
    assert np.array_equal(a.GetParticles(), b.GetParticles())


def test_python_constraint_program_uses_the_generic_path():
    from drake_svgd.program import ProgramAdapter
    ref = python_constraint_program()
    kinds = ProgramAdapter(ref.prog).kernel_kinds
    assert [k for name, k in kinds.items() if "'product'" in name] == ["generic"]


def test_solver_interface_names():
    solver = SvgdSolver()
    assert SvgdSolver.id().name() == "SVGD" == solver.SolverName()
    assert solver.solver_id().name() == SvgdSolver.id().name()
    assert solver.available() and solver.enabled()



# --- finish=(Restore(),): the hybrid's Gauss-Newton finish for Q and p -------------------

@pytest.mark.parametrize("method", ["Q", "p"])
def test_restore_finish_makes_every_particle_satisfy_the_program(method):
    # 30 steps of a 20-particle run on the parabola/plane equalities stop with particles
    # still outside (asserted below, so the test fails if the short run ever became feasible).
    ref = equality_program()
    options = SvgdOptions(method=method, num_particles=20, max_steps=30, seed=3)
    plain = SvgdSolver().Solve(ref.prog, None, options)
    left = ~np.array([ref.prog.CheckSatisfied(ref.prog.GetAllConstraints(), x, 1e-6)
                      for x in plain.particles])
    assert left.sum() > 0 and plain.restoration is None and plain.num_restored == 0
    assert plain.status is SvgdStatus.INFEASIBLE_PARTICLES

    result = SvgdSolver().Solve(ref.prog, None, options.replace(finish=(Restore(),)))
    assert all(ref.prog.CheckSatisfied(ref.prog.GetAllConstraints(), x, 1e-6)
               for x in result.particles)
    # Same seed, same run: it restores exactly the particles the plain run left outside,
    # and moves no feasible one.
    assert result.num_restored == int((~plain.feasible).sum()) > 0
    assert result.restoration["finish"][0]["num_infeasible"] == 0
    np.testing.assert_array_equal(result.particles[plain.feasible],
                                  plain.particles[plain.feasible])
    assert f"{result.num_restored} restored after SVGD (moved at most" in result.summary()
    # Feasible now, but the 30-step budget did not let the loops converge: not success.
    assert result.status is SvgdStatus.FEASIBLE_NOT_CONVERGED
    assert result.num_gradient_steps == plain.num_gradient_steps


def test_hybrid_reports_the_particles_it_restored():
    ref = equality_program()
    result = SvgdSolver().Solve(ref.prog, None, SvgdOptions(num_particles=20, max_steps=300))
    report = result.restoration["finish"][0]
    assert report["num_restored"] == result.num_restored
    assert report["num_restored"] >= report["num_infeasible"]
    assert result.max_restoration_displacement == report["max_displacement"]
