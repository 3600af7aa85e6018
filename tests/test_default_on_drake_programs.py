"""The default on programs built with Drake's own APIs: fast versions of the bench's suite.

``SvgdOptions(num_particles, alpha, seed)`` and nothing else, from the suite's seeded starts
(``drake_svgd.problems.drake_programs``). Every answer is judged by the program itself:
``prog.CheckSatisfied(prog.GetAllConstraints(), x, 1e-6)``, bounding boxes included.
``python bench/bench_drake_programs.py --full`` runs the same programs at n = 20-100 beside
SNOPT and IPOPT.
"""
import numpy as np
import pytest

from drake_svgd import SvgdOptions, SvgdSolver, multistart
from drake_svgd.multistart import count_distinct, program_costs, program_feasible
from drake_svgd.problems.drake_programs import HS71_OPTIMUM, build
from drake_svgd.result import SvgdStatus

needs_snopt = pytest.mark.skipif(not multistart.available("snopt"),
                                 reason="SNOPT is not available in this pydrake build")


def _solve(name: str, n: int, seed: int = 0):
    program = build(name)
    starts = program.draw_starts(n, np.random.default_rng(seed))
    result = SvgdSolver().Solve(program.prog, starts, SvgdOptions(
        num_particles=n, alpha=program.alpha, seed=seed))
    return program, starts, result


# Sizes: the smallest at which each program still has several answers to spread over; the
# pendulum (83 variables, 41 bindings on the AutoDiff path) at 8 particles takes ~3 s.
@pytest.mark.parametrize("name, n", [
    ("ik_shelf", 20), ("ik_shelf_point", 10), ("pendulum_swingup", 8),
    ("acrobot_obstacle", 10), ("point_disc", 10), ("norms_l1_linf", 10),
    ("norm_l2_lorentz", 10), ("circle_linear", 10), ("plane_quadratic", 10)])
def test_every_particle_is_feasible_and_the_run_converges(name, n):
    program, _, result = _solve(name, n)
    feasible = program_feasible(program.prog, result.particles, 1e-6)
    assert feasible.all(), (f"{int((~feasible).sum())} of {n} particles fail CheckSatisfied "
                            f"at 1e-6; {result.summary()}")
    assert result.converged, result.summary()
    # The verdict is the program's own: the result's feasibility agrees with it.
    np.testing.assert_array_equal(result.feasible, feasible)
    # Success is a claim about the distribution: it stands exactly when the check passed.
    # Where 25 local moves cannot cross a set of answers this far apart at this n (the IK
    # and trajectory programs), the check cannot vouch for it and says why.
    assert result.is_success() == result.check.trusted
    if not result.is_success():
        assert result.status is SvgdStatus.FEASIBLE_UNTRUSTED
        assert result.check.reasons and "failed its check" in result.message


@pytest.mark.parametrize("name", ["norms_l1_linf", "norm_l2_lorentz", "circle_linear",
                                  "plane_quadratic"])
def test_the_check_passes_where_the_moves_cross_the_set(name):
    # Small sets of answers (norm balls, a circle, a plane) at n = 10: the last 25 moves
    # took every coordinate at least 30 % of the way to independence and kept the moments.
    _, _, result = _solve(name, 10)
    assert result.status is SvgdStatus.SUCCESS, result.summary()


@needs_snopt
@pytest.mark.parametrize("name", ["ik_shelf", "acrobot_obstacle"])
def test_more_feasible_and_more_distinct_answers_than_snopt_from_the_same_starts(name):
    # IK with clearance and KinematicTrajectoryOptimization with clearance, n = 20: SNOPT
    # from each start gives 16 / 19 feasible and 10 / 12 distinct answers (deterministic
    # from these starts); the default every particle feasible and 16 / 19 distinct.
    program, starts, result = _solve(name, 20)
    snopt = multistart.solve_from_starts(program.prog, starts, "snopt", tolerance=1e-6)
    ours = program_feasible(program.prog, result.particles, 1e-6)
    theirs = program_feasible(program.prog, snopt.solutions, 1e-6)
    assert ours.sum() >= theirs.sum() and ours.all()
    assert (count_distinct(result.particles[ours], program.distinct_tolerance)
            > count_distinct(snopt.solutions[theirs], program.distinct_tolerance))


def test_hs71_particles_stay_in_the_box_and_the_best_is_at_the_optimum_at_every_seed():
    # HS71 at alpha = 200: a cost that falls outside the box [1, 5]^4, the optimum 17.014 on
    # its face x1 = 1. The target concentrates there (alpha (f - f*) ~ Gamma, mean ~1 per
    # free dimension: f - f* ~ 0.01), so the best of 20 particles is within 0.1 % of it at
    # each seed, as SNOPT's best from the same starts is; every particle stays in the box (to
    # the feasibility tolerance 1e-6: the moves' projections onto the equality set may end a
    # hair outside a face the particle sits on).
    # (Seeds 1-4 failed this, 17.15-19.05, while a particle pushing a coordinate through a
    # bound set the shared step: both stages ended on the stall rule at steps of 1e-4-1e-6.)
    for seed in range(4):
        program, _, result = _solve("hs71", 20, seed=seed)
        X = result.particles
        assert np.all((X >= 1.0 - 1e-6) & (X <= 5.0 + 1e-6))
        best = program_costs(program.prog, X).min()
        assert best <= HS71_OPTIMUM * 1.001, f"seed {seed}: best particle {best:.4f}"


@pytest.mark.slow
def test_the_cartpole_ends_feasible_and_converged(full_size):
    # DirectCollocation of Drake's cart-pole (185 variables; its dynamics through
    # MultibodyPlant's AutoDiff make one evaluation of 4 particles ~0.1 s): every particle
    # feasible by the program's own check and the run converged.
    if not full_size:
        pytest.skip("the cart-pole takes a minute or more: --full")
    program, _, result = _solve("cartpole_swingup", 4)
    feasible = program_feasible(program.prog, result.particles, 1e-6)
    assert feasible.all(), result.summary()
    assert result.status is SvgdStatus.SUCCESS, result.summary()
